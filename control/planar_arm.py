"""Forward kinematics of a planar serial arm (the 3-DoF arm of Figs. 3.1 and 3.3).

``forward_kinematics(q, lengths)``: joint angles ``q (*B, n)`` (relative angles, radians) and link
lengths ``(n,)`` → positions of the base, every joint and the end effector, ``(*B, n + 1, 2)``;
``end_effector(q, lengths)`` returns the last of them, ``(*B, 2)``. Differentiable in ``q``.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["forward_kinematics", "end_effector", "DEFAULT_LENGTHS"]

DEFAULT_LENGTHS = (2.0, 2.0, 1.0)


def _lengths(q: Tensor, lengths: Tensor | tuple[float, ...]) -> Tensor:
    if not isinstance(q, Tensor) or not q.is_floating_point():
        raise TypeError("q must be a floating-point torch.Tensor of shape (*B, n)")
    ell = torch.as_tensor(lengths, dtype=q.dtype, device=q.device)
    if ell.ndim != 1 or q.ndim < 1 or q.shape[-1] != ell.shape[0]:
        raise ValueError(f"q must have shape (*B, {ell.numel()}) to match lengths, got {tuple(q.shape)}")
    if (ell <= 0).any():
        raise ValueError("lengths must be positive")
    return ell


def forward_kinematics(q: Tensor, lengths: Tensor | tuple[float, ...] = DEFAULT_LENGTHS) -> Tensor:
    """Base, joint and end-effector positions ``(*B, n + 1, 2)`` of the planar arm."""
    ell = _lengths(q, lengths)
    phi = torch.cumsum(q, -1)  # absolute link angles (*B, n)
    steps = ell * torch.stack([torch.cos(phi), torch.sin(phi)], -1).movedim(-1, -2)  # (*B, 2, n)
    pts = torch.cumsum(steps, -1).movedim(-2, -1)  # (*B, n, 2)
    return torch.cat([torch.zeros_like(pts[..., :1, :]), pts], -2)


def end_effector(q: Tensor, lengths: Tensor | tuple[float, ...] = DEFAULT_LENGTHS) -> Tensor:
    """End-effector position ``(*B, 2)``."""
    ell = _lengths(q, lengths)
    phi = torch.cumsum(q, -1)
    return torch.stack([(ell * torch.cos(phi)).sum(-1), (ell * torch.sin(phi)).sum(-1)], -1)
