"""Optimization-based controllers: LQT, iLQR, ALSPG, SLS, nullspace hierarchies (torch, batched, differentiable)."""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# Public names and the submodule that defines each; imported lazily (PEP 562) so that
# `import control` stays cheap and heavy back-ends (MuJoCo, PyBullet, scikit-learn) load on use.
_EXPORTS: dict[str, str] = {
    "transfer_matrices": "control.lqt",
    "batch_lqt": "control.lqt",
    "riccati_lqt": "control.lqt",
    "stationary_lqt": "control.lqt",
    "ilqr": "control.ilqr",
    "Bounds": "control.projections",
    "AffineSlab": "control.projections",
    "QuadricShell": "control.projections",
    "SecondOrderCone": "control.projections",
    "ZeroSet": "control.projections",
    "BoxInside": "control.projections",
    "BoxOutside": "control.projections",
    "PolytopeInside": "control.projections",
    "PolytopeOutside": "control.projections",
    "LinearTransform": "control.projections",
    "spg": "control.spg",
    "alspg": "control.spg",
    "solve_shooting": "control.shooting",
    "esls": "control.sls",
    "isls": "control.sls",
    "sls_feedback": "control.sls",
    "build_precision": "control.sls",
    "Viapoint": "control.sls",
    "Correlation": "control.sls",
    "sls_admm": "control.sls",
    "lqt_admm": "control.sls",
    "pinv": "control.nullspace",
    "nullspace": "control.nullspace",
    "task_priority_step": "control.nullspace",
    "hierarchical_ik": "control.nullspace",
    "nullspace_lqt": "control.nullspace",
    "nullspace_sls": "control.nullspace",
    "bilevel_hierarchical_ilqr": "control.nullspace",
    "double_integrator": "control.dynamics",
    "Panda": "control.robot",
    "PointMass": "control.robot",
    "RobotModel": "control.robot",
}

__all__ = [
    "transfer_matrices",
    "batch_lqt",
    "riccati_lqt",
    "stationary_lqt",
    "ilqr",
    "Bounds",
    "AffineSlab",
    "QuadricShell",
    "SecondOrderCone",
    "ZeroSet",
    "BoxInside",
    "BoxOutside",
    "PolytopeInside",
    "PolytopeOutside",
    "LinearTransform",
    "spg",
    "alspg",
    "solve_shooting",
    "esls",
    "isls",
    "sls_feedback",
    "build_precision",
    "Viapoint",
    "Correlation",
    "sls_admm",
    "lqt_admm",
    "pinv",
    "nullspace",
    "task_priority_step",
    "hierarchical_ik",
    "nullspace_lqt",
    "nullspace_sls",
    "bilevel_hierarchical_ilqr",
    "double_integrator",
    "Panda",
    "PointMass",
    "RobotModel",
]

if TYPE_CHECKING:  # pragma: no cover
    from control.dynamics import double_integrator
    from control.ilqr import ilqr
    from control.lqt import batch_lqt, riccati_lqt, stationary_lqt, transfer_matrices
    from control.nullspace import (
        bilevel_hierarchical_ilqr,
        hierarchical_ik,
        nullspace,
        nullspace_lqt,
        nullspace_sls,
        pinv,
        task_priority_step,
    )
    from control.projections import (
        AffineSlab,
        Bounds,
        BoxInside,
        BoxOutside,
        LinearTransform,
        PolytopeInside,
        PolytopeOutside,
        QuadricShell,
        SecondOrderCone,
        ZeroSet,
    )
    from control.robot import Panda, PointMass, RobotModel
    from control.shooting import solve_shooting
    from control.sls import Correlation, Viapoint, build_precision, esls, isls, lqt_admm, sls_admm, sls_feedback
    from control.spg import alspg, spg


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
