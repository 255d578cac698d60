"""Optimization-based controllers: LQT, iLQR, ALSPG, SLS, nullspace hierarchies (torch, batched, differentiable)."""

from __future__ import annotations

import importlib
from typing import Any

# Public names and the submodule that defines each; imported lazily (PEP 562) so that
# `import anticipatory.control` stays cheap and heavy back-ends (MuJoCo, PyBullet, scikit-learn) load on use.
_EXPORTS: dict[str, str] = {
    "transfer_matrices": ".lqt",
    "batch_lqt": ".lqt",
    "riccati_lqt": ".lqt",
    "stationary_lqt": ".lqt",
    "ilqr": ".ilqr",
    "Bounds": ".projections",
    "AffineSlab": ".projections",
    "QuadricShell": ".projections",
    "SecondOrderCone": ".projections",
    "ZeroSet": ".projections",
    "BoxInside": ".projections",
    "BoxOutside": ".projections",
    "PolytopeInside": ".projections",
    "PolytopeOutside": ".projections",
    "LinearTransform": ".projections",
    "spg": ".spg",
    "alspg": ".spg",
    "solve_shooting": ".shooting",
    "esls": ".sls",
    "isls": ".sls",
    "sls_feedback": ".sls",
    "build_precision": ".sls",
    "Viapoint": ".sls",
    "Correlation": ".sls",
    "sls_admm": ".sls",
    "lqt_admm": ".sls",
    "pinv": ".nullspace",
    "nullspace": ".nullspace",
    "task_priority_step": ".nullspace",
    "hierarchical_ik": ".nullspace",
    "nullspace_lqt": ".nullspace",
    "nullspace_sls": ".nullspace",
    "bilevel_hierarchical_ilqr": ".nullspace",
    "double_integrator": ".dynamics",
    "Panda": ".robots.panda",
    "PointMass": ".robots.panda",
    "RobotModel": ".robots.panda",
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
