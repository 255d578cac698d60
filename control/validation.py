"""Argument validation shared by the controllers: clear errors naming the argument."""

from __future__ import annotations

import torch

__all__ = ["check_tensor", "check_same_dtype"]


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


def check_same_dtype(**named: torch.Tensor | None) -> torch.dtype:
    """The common dtype of the named tensors (``None`` entries skipped).

    Raises ``TypeError`` listing every argument's dtype when they differ (torch would otherwise
    raise a raw matmul/solve ``RuntimeError`` deep inside the solver).
    """
    given = {k: t for k, t in named.items() if t is not None}
    dtypes = {t.dtype for t in given.values()}
    if len(dtypes) > 1:
        raise TypeError(", ".join(given) + " must share one dtype, got "
                        + ", ".join(f"{k} {t.dtype}" for k, t in given.items()))  # fmt: skip
    return next(iter(dtypes)) if dtypes else torch.get_default_dtype()
