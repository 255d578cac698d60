"""The sequential Riccati-like backward pass of iLQR / box-DDP (Eq. 6.3).

Shared by single shooting (:mod:`anticipatory.control.ilqr`) and multiple shooting
(:mod:`anticipatory.control.multiple_shooting`), so that neither imports the other.
"""

from __future__ import annotations

import torch

from anticipatory.control.boxqp import box_qp, free_solve

__all__ = ["sequential_backward"]


def sequential_backward(A, B, lx, lu, lxx, lux, luu, vT, VT, mu, lo=None, hi=None, side=None, warm=None,
                         gaps=None):  # fmt: skip
    """Riccati-like backward pass, one step at a time. Returns K, k, Q_u, Q_uu, ok (N,), side.

    ``gaps (N, T, n)``: defects of a multiple-shooting iterate, ``δx_{t+1} = A δx + B δu + d_t``;
    they enter F̂'s homogeneous column (``F̂ = [[A, d, B], [0, 1, 0]]``).

    Written in homogeneous coordinates ẑ = [δx; 1; δu] to keep the per-step op count low: with
    F̂_t = [[A_t, 0, B_t], [0, 1, 0]] and V̂ = [[V_xx, V_x], [V_xᵀ, ·]], the Q-function is
    Q̂ = l̂_t + F̂_tᵀ V̂ F̂_t, whose blocks are Q_xx, Q_x, Q_ux, Q_u, Q_uu; with S = [−K | −k] the
    value update V̂ = Q̂_aa + SᵀQ_uu S − SᵀQ̂_ua − Q̂_au S (a = [x; 1]) is Tassa's
    V_xx = Q_xx + KᵀQ_uu K + KᵀQ_ux + Q_uxᵀK, V_x = Q_x + KᵀQ_uu k + KᵀQ_u + Q_uxᵀk, valid for any
    (regularised or box-constrained) K, k.
    """
    N, T, n, m = B.shape
    n1 = n + 1
    dt, dev = B.dtype, B.device
    eye = torch.eye(m, dtype=dt, device=dev)
    z1 = B.new_zeros(N, T, 1, n)
    one = torch.ones(N, T, 1, 1, dtype=dt, device=dev)
    # F̂ (N, T, n+1, n+1+m)
    dcol = B.new_zeros(N, T, n, 1) if gaps is None else gaps.unsqueeze(-1)
    Fh = torch.cat([torch.cat([A, dcol, B], -1),
                    torch.cat([z1, one, B.new_zeros(N, T, 1, m)], -1)], -2)  # fmt: skip
    FhT = Fh.mT
    # l̂ (N, T, n+1+m, n+1+m) in the order [x, 1, u]
    lh = torch.cat([torch.cat([lxx, lx.unsqueeze(-1), lux.mT], -1),
                    torch.cat([lx.unsqueeze(-2), one * 0, lu.unsqueeze(-2)], -1),
                    torch.cat([lux, lu.unsqueeze(-1), luu], -1)], -2)  # fmt: skip
    Vh = torch.cat([torch.cat([VT, vT.unsqueeze(-1)], -1),
                    torch.cat([vT.unsqueeze(-2), VT.new_zeros(N, 1, 1)], -1)], -2)  # fmt: skip
    mu_eye = mu[:, None, None] * eye  # Levenberg term μ I
    sols, Quas, Quus, infos, sides = [], [], [], [], []
    for t in range(T - 1, -1, -1):
        Qh = torch.baddbmm(lh[:, t], FhT[:, t], Vh @ Fh[:, t])  # (N, n+1+m, n+1+m)
        Qua = Qh[:, n1:, :n1]  # [Q_ux | Q_u] (N, m, n+1)
        Quu = Qh[:, n1:, n1:]  # (N, m, m)
        if lo is None:
            L, info = torch.linalg.cholesky_ex(Quu + mu_eye)
            S = torch.cholesky_solve(Qua, L)  # −[K | k]; solve, never invert
        else:
            H = Quu + mu_eye
            info = torch.linalg.cholesky_ex(H)[1]
            kt, st, _ = box_qp(H, Qua[..., n], lo[:, t], hi[:, t], None if warm is None else warm[:, t])
            Kt = -free_solve(H, st == 0, Qua[..., :n])  # free rows −H_ff⁻¹ Q_fx, clamped rows 0
            S = -torch.cat([Kt, kt.unsqueeze(-1)], -1)
            sides.append(st)
        G = torch.baddbmm(Qua, Quu, S, beta=-1)  # Q_uu S − Q̂_ua
        Vh = torch.baddbmm(torch.baddbmm(Qh[:, :n1, :n1], S.mT, G), Qua.mT, S, alpha=-1)
        # Symmetrise as the compiled kernels do: over ~1000 steps the skew part of the round-off grows
        # until Q_uu's Cholesky test fails and μ stalls at its ceiling (issue 26).
        Vh = 0.5 * (Vh + Vh.mT)
        sols.append(S)
        Quas.append(Qua)
        Quus.append(Quu)
        infos.append(info)
    sol = -torch.stack(sols[::-1], 1)  # (N, T, m, n+1) = [K | k]
    Qu = torch.stack(Quas[::-1], 1)[..., n]  # (N, T, m)
    Quu = torch.stack(Quus[::-1], 1)
    ok = torch.stack(infos, 1).eq(0).all(1)
    side = torch.stack(sides[::-1], 1) if sides else None
    return sol[..., :n], sol[..., n], Qu, Quu, ok, side
