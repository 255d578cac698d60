"""Structured eSLS: the Algorithm 4 solve without ``(N*nx)^2`` matrices (thesis Section 4.3, A.3).

The dense solver (:func:`anticipatory.control.sls.core.sls_feedback`) forms ``Sx`` and ``Φx`` ``(N*nx, N*nx)``
and a dense ``Q``; at 50 Hz over 8 s with the 31-D Panda state of Section 4.4.2 (``N = 401``,
``N*nx = 12431``) each is 1.2 GB in float64. This module uses the block structure instead:

* ``Q`` is only multiplied (a :class:`anticipatory.control.sls.precision.BlockPrecision`: ``O(N nx^2)`` per
  column), ``Su`` ``(N*nx, N*nu)`` is built by the block recursion of Section 2.2.1;
* ``G = Su'Q Sx`` by the backward block-column recursion ``G[:, s] = Y[:, s] + G[:, s+1] A_s`` with
  ``Y = Su'Q`` (``Sx = (I - Z A_d)^{-1}`` is never formed);
* ``Φu`` by the trailing-block solves of (A.22) in chunks of block columns: column block ``s`` only
  involves ``H[s:, s:]`` (lower block-triangularity), so each chunk solves with the trailing part of
  the factor only (about a third of the flops of the full triangular solves);
* ``Φx = Sx (I + Z B_d Φu)`` (from ``Φx = Sx + Su Φu`` and ``Su = Sx Z B_d``) is not formed either:
  with ``M = Φu Z B_d`` ``(N*nu, N*nu)`` (strictly lower block triangular) the push-through identity
  gives ``K = Φu Φx^{-1} = (I + M)^{-1} Φu (I - Z A_d)`` and ``I - K Su = (I + M)^{-1}``, so the
  feedforward ``k = (I - K Su) d_u`` and the adaptation maps ``F_r = (I - K Su) H^{-1}``,
  ``F_u = F_r R`` (Section 4.3.2) are ``(N*nu)``-sized solves. ``F_q q = F_r Su' q`` is applied as
  ``F_r`` times the adjoint recursion ``Su' q`` (``O(N nx^2)``), so the ``(N*nu, N*nx)`` maps
  ``F_q, F_x`` are not stored either.

Largest arrays: ``Su``, ``Su'Q``, ``G``, ``Φu``, ``K`` (each ``(N*nu) x (N*nx)``: 279 MB at
``N = 401``) and ``H``, its factor, ``F_r`` ``(N*nu)^2`` (63 MB). The result equals the dense solver
(tests: to 1e-9 for ``N <= 101``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from anticipatory.control.sls.common import mv
from anticipatory.control.sls.core import trailing_cholesky, trailing_solve
from anticipatory.control.sls.precision import Precision, precision_matmul

__all__ = ["StructuredSolve", "structured_esls", "su_matmul", "su_transpose_matvec", "transfer_su"]


def transfer_su(At: torch.Tensor, Bt: torch.Tensor) -> torch.Tensor:
    """``Su`` ``(N*nx, N*nu)`` of (4.4) from ``A_t`` ``(N-1, nx, nx)``, ``B_t`` ``(N-1, nx, nu)`` (no ``Sx``).

    Row block ``t+1`` is ``A_t`` times row block ``t`` plus ``B_t`` in column block ``t``.
    """
    N, nx, nu = At.shape[0] + 1, Bt.shape[-2], Bt.shape[-1]
    rows = [At.new_zeros(nx, N * nu)]
    for t in range(N - 1):
        nxt = At[t] @ rows[-1]  # (nx, N*nu)
        nxt = torch.cat([nxt[:, : t * nu], nxt[:, t * nu : (t + 1) * nu] + Bt[t], nxt[:, (t + 1) * nu :]], dim=-1)
        rows.append(nxt)
    return torch.cat(rows, dim=0)


def su_transpose_matvec(At: torch.Tensor, Bt: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """``Su' q`` ``(N*nu,)`` for ``q`` ``(N*nx,)`` by the adjoint recursion (``O(N nx^2)``, no ``Su``).

    ``λ_{N-1} = q_{N-1}``, ``λ_t = q_t + A_t' λ_{t+1}``, ``(Su'q)_s = B_s' λ_{s+1}``, ``(Su'q)_{N-1} = 0``.
    """
    N, nx, nu = At.shape[0] + 1, Bt.shape[-2], Bt.shape[-1]
    qb = q.reshape(N, nx)
    lam = qb[N - 1]
    out = [q.new_zeros(nu)]
    for s in range(N - 2, -1, -1):
        out.append(Bt[s].T @ lam)
        lam = qb[s] + At[s].T @ lam
    return torch.cat(out[::-1])


def su_matmul(At: torch.Tensor, Bt: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``Su v`` ``(N*nx,)`` for ``v`` ``(N*nu,)`` by the forward rollout from a zero initial state."""
    N, nx, nu = At.shape[0] + 1, Bt.shape[-2], Bt.shape[-1]
    vb = v.reshape(N, nu)
    xs = [v.new_zeros(nx)]
    for t in range(N - 1):
        xs.append(At[t] @ xs[-1] + Bt[t] @ vb[t])
    return torch.cat(xs)


def _g_from_y(Y: torch.Tensor, At: torch.Tensor) -> torch.Tensor:
    """``G = Y Sx`` ``(m, N*nx)`` by the backward recursion ``G[:, s] = Y[:, s] + G[:, s+1] A_s``."""
    N, nx = At.shape[0] + 1, At.shape[-1]
    cols = [Y[:, (N - 1) * nx :]]
    for s in range(N - 2, -1, -1):
        cols.append(Y[:, s * nx : (s + 1) * nx] + cols[-1] @ At[s])
    return torch.cat(cols[::-1], dim=-1)


def _gram_lower(Su: torch.Tensor, QSu: torch.Tensor, nx: int, nu: int, n_chunks: int) -> torch.Tensor:
    """``Su' (Q Su)`` ``(m, m)`` using that row block ``t`` of ``Su`` is zero from column block ``t`` on.

    The rows of chunk ``[t0, t1)`` only touch the leading ``t1*nu`` columns of ``Su``, so the
    chunk contributes to the leading ``(t1*nu)^2`` block only (about a third of the dense flops).
    """
    N = Su.shape[0] // nx
    m = N * nu
    H = Su.new_zeros(m, m)
    for t0, t1 in _chunks(N, n_chunks):
        c = t1 * nu  # columns >= t1*nu of rows < t1*nx are zero (strictly lower block triangular)
        rows = slice(t0 * nx, t1 * nx)
        blk = Su[rows, :c].transpose(0, 1) @ QSu[rows, :]  # (c, m)
        H = H + torch.nn.functional.pad(blk, (0, 0, 0, m - c))
    return H


def _chunks(N: int, n_chunks: int) -> list[tuple[int, int]]:
    n_chunks = max(1, min(N, n_chunks))
    edges = torch.linspace(0, N, n_chunks + 1).round().long().tolist()
    return [(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def _trailing_column_solve(U: torch.Tensor, G: torch.Tensor, nu: int, nx: int, n_chunks: int) -> torch.Tensor:
    """``X[:, j] = H[r_j:, r_j:]^{-1} G[r_j:, j]`` (zero above ``r_j``), column block ``s`` starting at row block ``s``.

    Same result as :func:`anticipatory.control.sls.core.solve_block_columns`; each chunk of column blocks
    ``[s0, s1)`` uses the trailing factor ``U[s0*nu:, s0*nu:]`` only.
    """
    m = U.shape[-1]
    N = m // nu
    out = []
    for s0, s1 in _chunks(N, n_chunks):
        r0 = s0 * nu
        Us = U[r0:, r0:]
        Gs = G[r0:, s0 * nx : s1 * nx]
        Y = torch.linalg.solve_triangular(Us, Gs, upper=True)
        row_blk = torch.arange(r0, m, device=U.device) // nu  # (m - r0,)
        col_blk = torch.arange(s0 * nx, s1 * nx, device=U.device) // nx  # (cols,)
        Y = Y * (row_blk[:, None] >= col_blk[None, :]).to(Y.dtype)
        X = torch.linalg.solve_triangular(Us.transpose(-1, -2), Y, upper=False)
        out.append(torch.cat([X.new_zeros(r0, X.shape[-1]), X], dim=0))
        del Y, X
    return torch.cat(out, dim=-1)


def _lower_column_solve(L: torch.Tensor, P: torch.Tensor, nu: int, nx: int, n_chunks: int) -> torch.Tensor:
    """``L^{-1} P`` for unit lower-triangular ``L`` ``(m, m)`` and lower block-triangular ``P`` ``(m, N*nx)``.

    Column block ``s`` of ``P`` is zero above row block ``s``, hence so is the solution: each chunk
    of column blocks solves with ``L[s0*nu:, s0*nu:]`` only.
    """
    m = L.shape[-1]
    N = m // nu
    out = []
    for s0, s1 in _chunks(N, n_chunks):
        r0 = s0 * nu
        X = torch.linalg.solve_triangular(L[r0:, r0:], P[r0:, s0 * nx : s1 * nx], upper=False, unitriangular=True)
        out.append(torch.cat([X.new_zeros(r0, X.shape[-1]), X], dim=0))
    return torch.cat(out, dim=-1)


@dataclass(frozen=True)
class StructuredSolve:
    """Output of :func:`structured_esls` (shapes with ``m = N*nu``, ``n = N*nx``).

    Attributes:
        K: ``(m, n)``; k: ``(m,)``; d_u: ``(m,)``; d_x: ``(n,)``; Phi_u: ``(m, n)``; Su: ``(n, m)``;
        IM: ``(m, m)`` unit lower triangular ``I + Φu Z B_d`` (``(I - K Su) = IM^{-1}``);
        F_r, F_u: ``(m, m)`` or ``None`` (adaptation maps, Section 4.3.2).
    """

    K: torch.Tensor
    k: torch.Tensor
    d_u: torch.Tensor
    d_x: torch.Tensor
    Phi_u: torch.Tensor
    Su: torch.Tensor
    IM: torch.Tensor
    F_r: torch.Tensor | None
    F_u: torch.Tensor | None


def structured_esls(
    At: torch.Tensor,
    Bt: torch.Tensor,
    Q: Precision,
    R: torch.Tensor,
    q: torch.Tensor,
    r: torch.Tensor,
    adaptation: bool = False,
    n_chunks: int = 16,
) -> StructuredSolve:
    """eSLS (Algorithm 4, (A.22)-(A.27)) exploiting block lower-triangularity; unbatched.

    Args:
        At: ``(N-1, nx, nx)``; Bt: ``(N-1, nx, nu)``; Q: ``(N*nx, N*nx)`` dense or
            :class:`~anticipatory.control.sls.precision.BlockPrecision`; R: ``(N*nu, N*nu)`` PD;
            q: ``(N*nx,)``, r: ``(N*nu,)`` linear terms (cost ``x'Qx - 2q'x + u'Ru - 2r'u``).
        adaptation: also ``F_r = (I - K Su) H^{-1}`` and ``F_u = F_r R``.
        n_chunks: number of column chunks of the trailing solves (memory/flops trade-off).

    Returns:
        :class:`StructuredSolve`.
    """
    N, nx, nu = At.shape[0] + 1, Bt.shape[-2], Bt.shape[-1]
    m = N * nu
    Su = transfer_su(At, Bt)  # (n, m), Eq. (4.4)
    QSu = precision_matmul(Q, Su)  # (n, m)
    H = _gram_lower(Su, QSu, nx, nu, n_chunks) + R  # (m, m): Su'Q Su
    U = trailing_cholesky(H, "Su' Q Su + R")
    G = _g_from_y(QSu.transpose(-1, -2), At)  # (m, n): Su'Q Sx
    del QSu
    Phi_u = -_trailing_column_solve(U, G, nu, nx, n_chunks)  # (A.22) for all block columns
    del G
    Pu = Phi_u.reshape(m, N, nx)  # (m, N, nx)
    # M = Φu Z B_d: column block s is Φu[:, s+1] B_s (s <= N-2); strictly lower block triangular
    M = torch.cat([torch.einsum("msx,sxu->msu", Pu[:, 1:], Bt), Pu.new_zeros(m, 1, nu)], dim=1).reshape(m, m)
    IM = M + torch.eye(m, dtype=M.dtype, device=M.device)
    del M
    # P = Φu (I - Z A_d): column block s is Φu[:, s] - Φu[:, s+1] A_s
    P = (Pu - torch.cat([torch.einsum("msx,sxy->msy", Pu[:, 1:], At), Pu.new_zeros(m, 1, nx)], dim=1)).reshape(
        m, N * nx
    )
    K = _lower_column_solve(IM, P, nu, nx, n_chunks)  # K = (I + M)^{-1} Φu (I - Z A_d) = Φu Φx^{-1}
    del P
    rhs = su_transpose_matvec(At, Bt, q) + r  # Su'q + r
    d_u = trailing_solve(U, rhs.unsqueeze(-1)).squeeze(-1)  # (A.26)
    d_x = mv(Su, d_u)  # (A.27)
    k = torch.linalg.solve_triangular(IM, d_u.unsqueeze(-1), upper=False, unitriangular=True).squeeze(-1)
    F_r = F_u = None
    if adaptation:
        Hinv = trailing_solve(U, torch.eye(m, dtype=U.dtype, device=U.device))
        F_r = torch.linalg.solve_triangular(IM, Hinv, upper=False, unitriangular=True)  # (I - K Su) H^{-1}
        del Hinv
        F_u = F_r @ R
    return StructuredSolve(K=K, k=k, d_u=d_u, d_x=d_x, Phi_u=Phi_u, Su=Su, IM=IM, F_r=F_r, F_u=F_u)
