"""Robot models (thesis Eq. 2.8): any serial-chain URDF, the Franka Panda, a point mass.

This module is the public face; the code lives in modules named for what they hold:

- :mod:`~anticipatory.control.robots.model`: the :class:`RobotModel` protocol, :class:`Pose`,
  :class:`PointMass`;
- :mod:`~anticipatory.control.robots.urdf`: :class:`URDFRobot` (pytorch-kinematics FK, MuJoCo
  ``M``, ``C q̇``, ``g``; the one MuJoCo evaluator);
- :mod:`~anticipatory.control.robots.panda`: :class:`Panda` (a ``URDFRobot``), :class:`EEFrame`,
  ``PANDA_URDF``, :func:`panda_hand_position`;
- :mod:`~anticipatory.control.robots.compiled_kinematics`: batched tree kinematics compiled for
  many-start IK.
"""

from __future__ import annotations

from anticipatory.control.lazy_exports import lazy_exports

# Public names and the submodule that defines each (the one table; imported on first use, PEP 562,
# so that `import anticipatory.control.robots` does not load MuJoCo).
_EXPORTS: dict[str, str] = {
    "RobotModel": ".model",
    "Pose": ".model",
    "PointMass": ".model",
    "URDFRobot": ".urdf",
    "Panda": ".panda",
    "EEFrame": ".panda",
    "PANDA_URDF": ".panda",
    "PANDA_ARM_JOINTS": ".panda",
    "panda_hand_position": ".panda",
    "TreeKinematics": ".compiled_kinematics",
    "forward_kinematics": ".compiled_kinematics",
}

__all__, __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
