"""Helpers shared by the SLS modules: the stacked dynamics and shape checks, the batched mat-vec.

Conventions of :mod:`anticipatory.control.sls.core` (read its docstring): ``N`` stacked time
steps, dynamics for ``t = 0..N-2``.
"""

from __future__ import annotations

import torch

from anticipatory.control.validation import check_dynamics, check_tensor

__all__ = ["mv", "check_stack", "stacked_dynamics"]


def mv(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Batched matrix-vector product ``(*B, n, m) x (*B, m) -> (*B, n)``."""
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def check_stack(name: str, M: torch.Tensor, n: int) -> None:
    """``ValueError`` naming ``name`` unless ``M`` is a finite ``(..., n, n)`` stacked matrix."""
    check_tensor(name, M, 2)
    if M.shape[-2:] != (n, n):
        raise ValueError(f"{name} must have shape (..., {n}, {n}) (stacked over N time steps), got {tuple(M.shape)}")


def stacked_dynamics(
    A: torch.Tensor, B: torch.Tensor, horizon: int | None
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Validate and return ``A_t (*B, N-1, nx, nx)``, ``B_t (*B, N-1, nx, nu)`` and ``N``.

    ``A (*B, N-1, nx, nx)``/``B (*B, N-1, nx, nu)`` with ``horizon=None`` (time-varying), or
    ``(*B, nx, nx)``/``(*B, nx, nu)`` with ``horizon=N`` (time-invariant).
    """
    if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 2):
        raise ValueError(f"horizon must be an int >= 2 (number of stacked time steps N), got {horizon!r}")
    At, Bt, steps = check_dynamics(A, B, None if horizon is None else horizon - 1, horizon_hint="horizon=N")
    return At, Bt, steps + 1
