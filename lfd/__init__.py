"""Learning from demonstration: ProMPs, Bayesian GMM policies, product of experts, active learning."""

from __future__ import annotations

import importlib
from typing import Any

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

__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name], __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
