"""Nullspace methods in planning and control (thesis Chapter 5, Appendix A.2 and A.4).

This module is the public face; the code lives in modules named for what they hold:

- :mod:`~anticipatory.control.nullspace.linalg`: :func:`pinv`, :func:`nullspace` (A.4–A.8, 5.8),
  batched and differentiable, with rank thresholds at the round-off of what is decomposed (read
  its docstring: decisions that hold on any BLAS);
- :mod:`~anticipatory.control.nullspace.ik`: :func:`task_priority_step` (5.5–5.6) and
  :func:`hierarchical_ik` (5.3–5.7);
- :mod:`~anticipatory.control.nullspace.lqt`: :func:`nullspace_lqt`, the K-level hierarchical batch
  LQT (5.10–5.13);
- :mod:`~anticipatory.control.nullspace.sls`: :func:`nullspace_sls`, the nullspace SLS feedback
  controller (5.14–5.17) on top of an eSLS primary;
- :mod:`~anticipatory.control.nullspace.bilevel`: :func:`bilevel_hierarchical_ilqr` (5.19–5.26)
  with the merit functions of Section 5.5.

Shapes are batch first; everything follows the inputs' dtype/device.
"""

from __future__ import annotations

from anticipatory.control.lazy_exports import lazy_exports

# Public names and the submodule that defines each (the one table; imported on first use, PEP 562).
_EXPORTS: dict[str, str] = {
    "pinv": ".linalg",
    "nullspace": ".linalg",
    "TaskPriorityStep": ".ik",
    "task_priority_step": ".ik",
    "HierarchicalIKResult": ".ik",
    "hierarchical_ik": ".ik",
    "NullspaceLQTResult": ".lqt",
    "nullspace_lqt": ".lqt",
    "NullspaceSLSResult": ".sls",
    "nullspace_sls": ".sls",
    "BilevelILQRResult": ".bilevel",
    "Merit": ".bilevel",
    "bilevel_hierarchical_ilqr": ".bilevel",
}

__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
