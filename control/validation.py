"""Argument validation shared by the controllers: clear errors naming the argument."""

from __future__ import annotations

import torch

__all__ = ["check_tensor"]


def check_tensor(name: str, t: object, min_ndim: int = 0) -> torch.Tensor:
    """Return ``t`` if it is a finite floating-point tensor with at least ``min_ndim`` dims.

    Raises ``TypeError`` (not a tensor, integer dtype) or ``ValueError`` (too few dims, NaN/inf),
    each naming ``name``.
    """
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.ndim < min_ndim:
        raise ValueError(f"{name} must have at least {min_ndim} dimensions, got shape {tuple(t.shape)}")
    if not (t.is_floating_point() or t.is_complex()):
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {t.dtype}")
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or Inf")
    return t
