"""Learning from demonstration: ProMPs, Bayesian GMM policies, product of experts, active learning."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# Public names and the submodule that defines each; imported lazily (PEP 562) so that
# `import lfd` stays cheap and heavy back-ends (MuJoCo, PyBullet, scikit-learn) load on use.
_EXPORTS: dict[str, str] = {
    "Gaussian": "lfd.distributions",
    "GaussianMixture": "lfd.distributions",
    "StudentTMixture": "lfd.distributions",
    "renyi2_entropy": "lfd.entropy",
    "chernoff_entropy_lower_bound": "lfd.entropy",
    "chernoff_divergence": "lfd.entropy",
    "RBFBasis": "lfd.basis",
    "ProMP": "lfd.promp",
    "WeightModel": "lfd.promp",
    "BayesianGMM": "lfd.bgmm",
    "WeightPrior": "lfd.bgmm",
    "BGMMPolicy": "lfd.policies",
    "ActionMode": "lfd.policies",
    "PoEPolicy": "lfd.poe",
    "LQTExpert": "lfd.poe",
    "ProbabilisticImpedanceController": "lfd.impedance",
    "OriginalProMPController": "lfd.impedance",
    "StiffController": "lfd.impedance",
    "InformationDensity": "lfd.active",
    "VariationalGMM": "lfd.active",
    "fit_reverse_kl": "lfd.active",
    "uncertainty_maps": "lfd.active",
    "ActiveLearningSession": "lfd.context_active",
    "Task": "lfd.context_active",
    "ContextSpace": "lfd.context_active",
    "Strategy": "lfd.context_active",
}

__all__ = [
    "Gaussian",
    "GaussianMixture",
    "StudentTMixture",
    "renyi2_entropy",
    "chernoff_entropy_lower_bound",
    "chernoff_divergence",
    "RBFBasis",
    "ProMP",
    "WeightModel",
    "BayesianGMM",
    "WeightPrior",
    "BGMMPolicy",
    "ActionMode",
    "PoEPolicy",
    "LQTExpert",
    "ProbabilisticImpedanceController",
    "OriginalProMPController",
    "StiffController",
    "InformationDensity",
    "VariationalGMM",
    "fit_reverse_kl",
    "uncertainty_maps",
    "ActiveLearningSession",
    "Task",
    "ContextSpace",
    "Strategy",
]

if TYPE_CHECKING:  # pragma: no cover
    from lfd.active import InformationDensity, VariationalGMM, fit_reverse_kl, uncertainty_maps
    from lfd.basis import RBFBasis
    from lfd.bgmm import BayesianGMM, WeightPrior
    from lfd.context_active import ActiveLearningSession, ContextSpace, Strategy, Task
    from lfd.distributions import Gaussian, GaussianMixture, StudentTMixture
    from lfd.entropy import chernoff_divergence, chernoff_entropy_lower_bound, renyi2_entropy
    from lfd.impedance import OriginalProMPController, ProbabilisticImpedanceController, StiffController
    from lfd.poe import LQTExpert, PoEPolicy
    from lfd.policies import ActionMode, BGMMPolicy
    from lfd.promp import ProMP, WeightModel


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
