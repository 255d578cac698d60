"""The result type of :func:`anticipatory.control.ilqr.ilqr` (single and multiple shooting)."""

from __future__ import annotations

from dataclasses import dataclass, field

from torch import Tensor

__all__ = ["ILQRResult"]


@dataclass
class ILQRResult:
    """Result of :func:`ilqr` (``*B`` are the problems' batch dimensions).

    Attributes:
        x: nominal states ``(*B, T+1, n)`` (``x[..., 0, :] = x0``).
        u: nominal controls ``(*B, T, m)``.
        K: feedback gains ``(*B, T, m, n)`` of Eq. (6.3).
        k: feedforward terms ``(*B, T, m)`` of Eq. (6.3) around the returned nominal.
        cost: total cost of the nominal ``(*B,)``.
        converged: ``(*B,)`` bool; a problem that hit ``max_iter`` or the regularisation ceiling
            is reported here, never raised.
        iterations: number of outer iterations run (the batch's maximum).
        n_f: objective evaluations (rollouts) per problem ``(*B,)`` long.
        n_j: derivative evaluations per problem ``(*B,)`` long.
        history: per-iteration records ``{"cost": (*B,), "mu": (*B,), "alpha": (*B,)}``; entry 0 is
            the initial guess (``alpha`` NaN).
        recursion: ``"compiled"``, ``"scan"`` or ``"sequential"``, the backward pass used last.
        defect: ``shooting="multiple"``: the largest defect ``‖f(x_t, u_t) − x_{t+1}‖_∞`` of the
            returned ``x`` ``(*B,)``; None for single shooting (``x`` is a rollout).
    """

    x: Tensor
    u: Tensor
    K: Tensor
    k: Tensor
    cost: Tensor
    converged: Tensor
    iterations: int
    n_f: Tensor
    n_j: Tensor
    history: list[dict[str, Tensor]] = field(default_factory=list)
    recursion: str = "sequential"
    defect: Tensor | None = None
