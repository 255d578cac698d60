"""Learning from demonstration: ProMPs, Bayesian GMM policies, product of experts, active learning."""

from __future__ import annotations

from anticipatory.control.lazy_exports import lazy_exports

# Public names and the submodule that defines each; imported lazily (PEP 562) so that
# `import anticipatory.lfd` stays cheap and heavy back-ends (MuJoCo, PyBullet, scikit-learn) load on use.
_EXPORTS: dict[str, str] = {
    "Gaussian": ".distributions",
    "GaussianMixture": ".distributions",
    "StudentTMixture": ".distributions",
    "renyi2_entropy": ".entropy",
    "chernoff_entropy_lower_bound": ".entropy",
    "chernoff_divergence": ".entropy",
    "RBFBasis": ".basis",
    "ProMP": ".promp",
    "WeightModel": ".promp",
    "BayesianGMM": ".bgmm",
    "WeightPrior": ".bgmm",
    "BGMMPolicy": ".policies",
    "ActionMode": ".policies",
    "PoEPolicy": ".poe",
    "LQTExpert": ".poe",
    "ProbabilisticImpedanceController": ".impedance",
    "OriginalProMPController": ".impedance",
    "StiffController": ".impedance",
    "InformationDensity": ".active",
    "VariationalGMM": ".active",
    "fit_reverse_kl": ".active",
    "uncertainty_maps": ".active",
    "ActiveLearningSession": ".context_active",
    "Task": ".context_active",
    "ContextSpace": ".context_active",
    "Strategy": ".context_active",
}

__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
