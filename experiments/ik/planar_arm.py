"""The 3-link planar arm of Figs. 3.1 and 3.3 (shared by the planar IK experiments)."""

from __future__ import annotations

import torch

from anticipatory.control.dynamics import planar_arm_fk

__all__ = ["ARM_LENGTHS", "end_effector", "forward_kinematics"]


ARM_LENGTHS = (2.0, 2.0, 1.0)  # the 3-link arm of Figs. 3.1 and 3.3


def end_effector(q: torch.Tensor) -> torch.Tensor:
    """End-effector position (*B, 2) of the 3-link arm for joint angles q (*B, 3)."""
    return planar_arm_fk(q, ARM_LENGTHS)


def forward_kinematics(q: torch.Tensor) -> torch.Tensor:
    """Base, joint and end-effector positions (*B, 4, 2) of the 3-link arm."""
    return planar_arm_fk(q, ARM_LENGTHS, all_links=True)
