"""Dynamical systems used by the controllers and experiments.

Discrete-time linear models return ``(A, B)`` with ``x_{t+1} = A x_t + B u_t``.
"""

from __future__ import annotations

import math

import torch

__all__ = ["double_integrator"]


def double_integrator(
    dim: int,
    dt: float,
    order: int = 2,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Discrete chain of ``order`` integrators in ``dim`` dimensions (exact zero-order hold).

    The state is ``[p, ṗ, p̈, ...]`` stacked by derivative order (``order * dim`` entries) and the
    control is the ``order``-th derivative (``dim`` entries); ``order=2`` is the double integrator
    of Sections 2.2 and 4.4.1.

    Returns:
        A: ``(order*dim, order*dim)``; B: ``(order*dim, dim)``.
    """
    if not isinstance(dim, int) or dim < 1:
        raise ValueError(f"dim must be a positive int, got {dim!r}")
    if not isinstance(order, int) or order < 1:
        raise ValueError(f"order must be a positive int, got {order!r}")
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt must be a positive finite float, got {dt!r}")
    eye = torch.eye(dim, dtype=dtype, device=device)
    A1 = torch.zeros(order, order, dtype=dtype, device=device)
    B1 = torch.zeros(order, 1, dtype=dtype, device=device)
    for i in range(order):
        for j in range(i, order):
            A1[i, j] = dt ** (j - i) / math.factorial(j - i)
        B1[i, 0] = dt ** (order - i) / math.factorial(order - i)
    return torch.kron(A1, eye), torch.kron(B1, eye)
