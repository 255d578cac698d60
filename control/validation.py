"""Argument validation for :mod:`anticipatory.control` and :mod:`anticipatory.lfd`: one module.

Every check raises ``TypeError`` (wrong kind of object, integer dtype) or ``ValueError`` (shape,
NaN/inf, not PSD, batch shapes that do not broadcast), each naming the argument.

Argument order: the control checks take the name first (``check_tensor(name, t)``,
``check_psd(name, M)``, ``check_nonneg(name, value)``); :func:`check_finite` and
:func:`check_square` keep the value-first order ``(x, name)`` of their callers in :mod:`anticipatory.lfd`.
"""

from __future__ import annotations

import math

import torch

__all__ = [
    "check_tensor",
    "check_same_dtype",
    "check_finite",
    "check_square",
    "check_nonneg",
    "check_psd",
    "check_batch_shapes",
    "check_dynamics",
]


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


def check_finite(x: torch.Tensor, name: str) -> None:
    """Raise ``TypeError`` unless ``x`` is a tensor, ``ValueError`` naming ``name`` if it holds NaN or ±inf."""
    if not torch.is_tensor(x):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} contains NaN or infinite values")


def check_square(A: torch.Tensor, name: str) -> None:
    """Raise ``ValueError`` unless ``A`` is a (batch of) square matrices ``(*B, D, D)``."""
    if A.dim() < 2 or A.shape[-1] != A.shape[-2]:
        raise ValueError(f"{name} must have shape (*B, D, D) (square matrices), got {tuple(A.shape)}")


def check_nonneg(name: str, value: object) -> float:
    """``float(value)`` if it is a finite non-negative real number, else ``ValueError`` naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < 0:
        raise ValueError(f"{name} must be a finite non-negative float, got {value!r}")
    return float(value)


def check_psd(name: str, M: torch.Tensor, strict: bool = False, rtol: float = 1e-9,
              sym_rtol: float = 1e-8) -> None:  # fmt: skip
    """Raise ``ValueError`` unless ``M`` ``(*B, n, n)`` is symmetric PSD (PD if ``strict``).

    Symmetry is checked to the relative tolerance ``sym_rtol`` (of ``max |M|`` per matrix);
    positive (semi)definiteness by a Cholesky factorisation of ``M + jitter I`` with
    ``jitter = rtol · max |diag M|`` for PSD (a singular PSD matrix passes, its round-off negative
    eigenvalues are far below the jitter) and ``0`` for PD, which costs ``O(n^3 / 3)`` and no
    eigen-decomposition. Not differentiable (a check on detached values).
    """
    check_square(M, name)
    with torch.no_grad():
        M = M.detach()
        scale = M.abs().amax(dim=(-2, -1), keepdim=True).clamp_min(torch.finfo(M.dtype).tiny)
        if ((M - M.transpose(-1, -2)).abs() > sym_rtol * scale).any():
            raise ValueError(f"{name} must be symmetric")
        n = M.shape[-1]
        if n == 0:
            return
        eye = torch.eye(n, dtype=M.dtype, device=M.device)
        diag = M.diagonal(dim1=-2, dim2=-1).abs().amax(dim=-1)[..., None, None]
        jitter = 0.0 if strict else rtol * diag.clamp_min(torch.finfo(M.dtype).tiny)
        _, info = torch.linalg.cholesky_ex(0.5 * (M + M.transpose(-1, -2)) + jitter * eye)
        if (info != 0).any():
            kind = "positive definite" if strict else "positive semidefinite"
            raise ValueError(f"{name} must be symmetric {kind} (an indefinite matrix was given)")


def check_batch_shapes(**batch_shapes: torch.Size | tuple[int, ...]) -> torch.Size:
    """The broadcast of the named batch shapes; ``ValueError`` naming the first that does not broadcast.

    Args:
        batch_shapes: ``name=shape`` in the order of the arguments (e.g. ``x0=x0.shape[:-1]``).

    Returns:
        The common batch shape.
    """
    out = torch.Size()
    seen: list[str] = []
    for name, shape in batch_shapes.items():
        try:
            out = torch.broadcast_shapes(out, tuple(shape))
        except RuntimeError:
            prev = ", ".join(f"{k} {tuple(batch_shapes[k])}" for k in seen)
            raise ValueError(f"{name} has batch shape {tuple(shape)}, which does not broadcast with "
                             f"the batch shape {tuple(out)} of {prev}") from None  # fmt: skip
        seen.append(name)
    return out


def check_dynamics(
    A: torch.Tensor, B: torch.Tensor, steps: int | None, horizon_hint: str = "horizon=T"
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Validate linear dynamics ``x_{t+1} = A_t x_t + B_t u_t`` and return time-varying views.

    Args:
        A: ``(*B, nx, nx)`` (time-invariant, ``steps`` given) or ``(*B, T, nx, nx)``.
        B: ``(*B, nx, nu)`` or ``(*B, T, nx, nu)``.
        steps: number of transitions ``T`` for time-invariant dynamics, ``None`` for time-varying.
        horizon_hint: how the caller's user passes ``steps`` (named in the error message).

    Returns:
        ``A_t (*B, T, nx, nx)``, ``B_t (*B, T, nx, nu)`` (expanded to one batch shape) and ``T``.
    """
    check_tensor("A", A, 2)
    check_tensor("B", B, 2)
    if A.shape[-1] != A.shape[-2]:
        raise ValueError(f"A must be square (nx, nx) in its last two dimensions, got {tuple(A.shape)}")
    if B.shape[-2] != A.shape[-1]:
        raise ValueError(
            f"B must have shape (..., nx, nu) with nx = {A.shape[-1]} rows matching A, got {tuple(B.shape)}"
        )
    if steps is None:
        if A.ndim < 3 or B.ndim < 3:
            raise ValueError(
                "time-varying A (..., T, nx, nx) and B (..., T, nx, nu) expected when horizon is None; "
                f"pass {horizon_hint} for time-invariant dynamics"
            )
        T = A.shape[-3]
        if B.shape[-3] != T:
            raise ValueError(f"A and B must have the same number of time steps, got {A.shape[-3]} and {B.shape[-3]}")
        At, Bt = A, B
    else:
        T = steps
        At = A.unsqueeze(-3).expand(*A.shape[:-2], T, *A.shape[-2:])
        Bt = B.unsqueeze(-3).expand(*B.shape[:-2], T, *B.shape[-2:])
    batch = check_batch_shapes(A=At.shape[:-3], B=Bt.shape[:-3])
    return At.expand(*batch, *At.shape[-3:]), Bt.expand(*batch, *Bt.shape[-3:]), T
