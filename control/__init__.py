"""Optimization-based controllers: LQT, iLQR, ALSPG, SLS, nullspace hierarchies (torch, batched, differentiable)."""

from __future__ import annotations

from anticipatory.control.lazy_exports import lazy_exports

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

__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
