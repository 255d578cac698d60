"""Batched box-constrained QP by projected Newton, for control-bounded DDP (Tassa et al., 2014).

    min_δu ½ δuᵀ H δu + gᵀ δu    s.t.  lo ≤ δu ≤ hi,       H ≻ 0,

solved for every leading index at once (problems × time steps). Each iteration (Bertsekas 1982,
the "boxQP" of Tassa, Mansard & Todorov, ICRA 2014, Alg. 1): the clamped set
``c = {i : δu_i = lo_i, ∂_i > 0} ∪ {i : δu_i = hi_i, ∂_i < 0}`` (``∂ = H δu + g``), a Newton step
in the free subspace, ``Δ_f = −H_ff⁻¹ ∂_f`` (``Δ_c = 0``), and an Armijo search along the projected
path ``clamp(δu + αΔ)``; all step lengths ``α = 2⁻ⁱ`` are evaluated at once. It stops when the
projected gradient is below ``tol·(1 + ‖g‖_∞)``.

:func:`box_qp` returns the solution, the side of each component (−1 at ``lo``, +1 at ``hi``, 0 free)
and the free-subspace Cholesky factor that DDP needs for the gains ``K_f = −H_ff⁻¹ Q_{u_f x}``.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["box_qp", "free_solve"]


def free_solve(H: Tensor, free: Tensor, rhs: Tensor) -> Tensor:
    """``H_ff⁻¹ rhs_f`` with zeros on the clamped rows: ``H (..., m, m)``, ``free (..., m)`` bool,
    ``rhs (..., m, k)`` → ``(..., m, k)``. The clamped rows/columns of H are replaced by identity."""
    f = free.to(H.dtype)
    ff = f.unsqueeze(-1) * f.unsqueeze(-2)  # (..., m, m)
    eye = torch.eye(H.shape[-1], dtype=H.dtype, device=H.device)
    Hf = H * ff + eye * (1 - f).unsqueeze(-1)  # D H D + (I − D)
    L = torch.linalg.cholesky(Hf)
    return torch.cholesky_solve(rhs * f.unsqueeze(-1), L) * f.unsqueeze(-1)


def box_qp(
    H: Tensor,
    g: Tensor,
    lo: Tensor,
    hi: Tensor,
    x0: Tensor | None = None,
    max_iter: int = 50,
    tol: float = 1e-11,
    n_alpha: int = 20,
    armijo: float = 0.1,
) -> tuple[Tensor, Tensor, bool]:
    """Solve the box QPs ``min ½xᵀHx + gᵀx, lo ≤ x ≤ hi`` (batched, ``H`` positive definite).

    Args:
        H: ``(..., m, m)``; g, lo, hi: ``(..., m)`` (``lo ≤ hi``); x0: warm start ``(..., m)`` or None.
        max_iter: projected-Newton iterations; tol: relative projected-gradient tolerance;
        n_alpha: step lengths ``2⁻ⁱ`` tried at once; armijo: sufficient-decrease fraction.

    Returns:
        x ``(..., m)``, side ``(..., m)`` int8 (−1 clamped at lo, +1 at hi, 0 free), and whether every
        QP met the tolerance.
    """
    x = torch.zeros_like(g) if x0 is None else x0
    x = torch.minimum(torch.maximum(x, lo), hi)
    scale = 1 + g.abs().amax(-1, keepdim=True)  # (..., 1)
    alphas = 0.5 ** torch.arange(n_alpha, dtype=g.dtype, device=g.device)  # (n_alpha,)
    view = (n_alpha,) + (1,) * g.ndim

    def value(z: Tensor) -> Tensor:  # (..., m) -> (...)
        return (0.5 * (H @ z.unsqueeze(-1)).squeeze(-1) + g).mul(z).sum(-1)

    done = False
    for _ in range(max_iter):
        grad = (H @ x.unsqueeze(-1)).squeeze(-1) + g
        clamped = ((x <= lo) & (grad > 0)) | ((x >= hi) & (grad < 0))
        free = ~clamped
        pg = (grad * free).abs() / scale
        if bool((pg <= tol).all()):
            done = True
            break
        step = -free_solve(H, free, grad.unsqueeze(-1)).squeeze(-1)  # Newton step in the free subspace
        cand = torch.minimum(torch.maximum(x + alphas.reshape(view) * step, lo), hi)  # (n_alpha, ..., m)
        f0 = value(x)
        fc = value(cand)  # (n_alpha, ...)
        ok = fc - f0 <= armijo * (grad * (cand - x)).sum(-1)  # Armijo on the projected arc
        ok[-1] = True  # the shortest step is always taken (it is a descent step up to round-off)
        first = ok.to(torch.int8).argmax(0)  # first accepted α per QP
        xn = cand.gather(0, first.reshape(1, *first.shape, 1).expand(1, *x.shape)).squeeze(0)
        x = torch.where((pg <= tol).all(-1, keepdim=True), x, xn)
    grad = (H @ x.unsqueeze(-1)).squeeze(-1) + g
    side = torch.zeros(x.shape, dtype=torch.int8, device=x.device)
    side = torch.where((x <= lo) & (grad > 0), torch.ones_like(side).neg(), side)
    side = torch.where((x >= hi) & (grad < 0), torch.ones_like(side), side)
    return x, side, done
