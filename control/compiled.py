"""Compiled CPU kernels for the per-step recursions of iLQR / control-bounded DDP (issue 12).

On a CPU, a horizon-T solve spends its time in T tiny per-step operations (a Riccati step is a
handful of 14 × 14 products): eager torch pays ~5–10 µs of dispatch per op, the compiled C++ of a
peer such as Crocoddyl ~1 µs per node operation. These kernels run the same recursions, one
machine-code loop over problems × time steps, through `numba <https://numba.pydata.org>`_ (an
optional dependency, the ``fast`` extra): :func:`anticipatory.control.ilqr.ilqr` uses them for its no-grad
iterations on CPU tensors when numba is installed (``recursion="compiled"``, the ``"auto"``
choice on a CPU), and the torch recursions otherwise; a graph-connected pass at the solution always
uses torch.

Kernels (every array float32 or float64, any strides — the constant Jacobians arrive as
stride-0 views):

- :func:`riccati_backward`: the backward pass of iLQR (``Q_uu + μ I`` by Cholesky) and of
  control-bounded DDP (Tassa, Mansard & Todorov 2014: the box QP of :func:`anticipatory.control.boxqp.box_qp`
  per step, free rows of ``K`` from the free block), the same arithmetic as
  ``anticipatory.control.backward_pass.sequential_backward`` (equal to round-off, tested). A batch of unbounded problems
  that share their quadratic terms (``A, B, l_xx, l_ux, l_uu, V_T`` broadcast along the problem
  axis, e.g. one system and cost towards many goals or from many starts) runs the matrix Riccati
  recursion once and only the vector one per problem: the gains ``K`` are the same for all.
- :func:`linear_closed_loop`: the forward pass ``u_t = û_t + α k_t + K_t (x_t − x̂_t)`` (Eq. 6.3),
  clamped into the bounds, through ``x_{t+1} = A x_t + B u_t``, for several step lengths at once.
- :func:`linear_rollout`: the open-loop rollout of the same dynamics.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np

try:  # optional: pip install -e ".[fast]"
    from numba import njit

    HAVE_NUMBA = True
except ImportError:  # pragma: no cover - exercised on installs without the extra
    HAVE_NUMBA = False

    def njit(*args, **kwargs):  # the plain-Python functions stay importable (and testable)
        if args and callable(args[0]):
            return args[0]
        return lambda f: f


__all__ = ["HAVE_NUMBA", "linear_closed_loop", "linear_rollout", "ms_forward", "ready", "riccati_backward", "warm_up"]

_c = np.ascontiguousarray


@njit(cache=True)
def _cholesky(H, L):  # pragma: no cover - compiled
    """Lower Cholesky factor of ``H (m, m)`` into ``L``; False when H is not positive definite."""
    m = H.shape[0]
    for j in range(m):
        s = H[j, j]
        for p in range(j):
            s -= L[j, p] * L[j, p]
        if not s > 0.0:
            return False
        d = np.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, m):
            s = H[i, j]
            for p in range(j):
                s -= L[i, p] * L[j, p]
            L[i, j] = s / d
        for i in range(j):
            L[i, j] = 0.0
    return True


@njit(cache=True)
def _cho_solve(L, R):  # pragma: no cover - compiled
    """``R ← (L Lᵀ)⁻¹ R`` in place, ``R (m, k)``."""
    m, k = R.shape
    for c in range(k):
        for i in range(m):
            s = R[i, c]
            for p in range(i):
                s -= L[i, p] * R[p, c]
            R[i, c] = s / L[i, i]
        for i in range(m - 1, -1, -1):
            s = R[i, c]
            for p in range(i + 1, m):
                s -= L[p, i] * R[p, c]
            R[i, c] = s / L[i, i]


@njit(cache=True)
def _free_solve(H, free, R, Hf, L):  # pragma: no cover - compiled
    """``R ← H_ff⁻¹ R_f`` with zero clamped rows (``anticipatory.control.boxqp.free_solve``); False if not PD."""
    m = H.shape[0]
    for i in range(m):
        for j in range(m):
            if free[i] and free[j]:
                Hf[i, j] = H[i, j]
            elif i == j:
                Hf[i, j] = 1.0
            else:
                Hf[i, j] = 0.0
    for i in range(m):
        if not free[i]:
            for c in range(R.shape[1]):
                R[i, c] = 0.0
    if not _cholesky(Hf, L):
        return False
    _cho_solve(L, R)
    for i in range(m):
        if not free[i]:
            for c in range(R.shape[1]):
                R[i, c] = 0.0
    return True


@njit(cache=True)
def _qp_value(H, g, z):  # pragma: no cover - compiled
    m = z.shape[0]
    v = 0.0
    for i in range(m):
        hz = 0.0
        for j in range(m):
            hz += H[i, j] * z[j]
        v += (0.5 * hz + g[i]) * z[i]
    return v


@njit(cache=True)
def _box_qp(H, g, lo, hi, x, side, max_iter, tol, n_alpha, armijo):  # pragma: no cover - compiled
    """One box QP ``min ½xᵀHx + gᵀx, lo ≤ x ≤ hi`` by projected Newton, as :func:`anticipatory.control.boxqp.box_qp`
    (the same iteration, stopping test and step lengths); ``x`` holds the warm start on entry and
    the solution on exit, ``side`` the clamped sides (−1 lo, +1 hi, 0 free)."""
    m = g.shape[0]
    scale = 0.0
    for i in range(m):
        x[i] = min(max(x[i], lo[i]), hi[i])
        scale = max(scale, abs(g[i]))
    scale += 1.0
    grad = np.empty(m, dtype=g.dtype)
    free = np.empty(m, dtype=np.bool_)
    step = np.empty((m, 1), dtype=g.dtype)
    cand = np.empty(m, dtype=g.dtype)
    Hf = np.empty((m, m), dtype=g.dtype)
    L = np.empty((m, m), dtype=g.dtype)
    for _ in range(max_iter):
        done = True
        for i in range(m):
            s = g[i]
            for j in range(m):
                s += H[i, j] * x[j]
            grad[i] = s
            free[i] = not ((x[i] <= lo[i] and s > 0.0) or (x[i] >= hi[i] and s < 0.0))
            if free[i] and abs(s) / scale > tol:
                done = False
        if done:
            break
        for i in range(m):
            step[i, 0] = grad[i]
        _free_solve(H, free, step, Hf, L)
        f0 = _qp_value(H, g, x)
        a = 1.0
        for ia in range(n_alpha):
            lin = 0.0
            for i in range(m):
                cand[i] = min(max(x[i] - a * step[i, 0], lo[i]), hi[i])
                lin += grad[i] * (cand[i] - x[i])
            if _qp_value(H, g, cand) - f0 <= armijo * lin or ia == n_alpha - 1:
                break
            a *= 0.5
        for i in range(m):
            x[i] = cand[i]
    for i in range(m):
        s = g[i]
        for j in range(m):
            s += H[i, j] * x[j]
        side[i] = -1 if (x[i] <= lo[i] and s > 0.0) else (1 if (x[i] >= hi[i] and s < 0.0) else 0)


@njit(cache=True)
def _q_matrices(V, At, Bt, lxx, lux, luu, VA, VB, Qxx, Qux, Quu):  # pragma: no cover - compiled
    """The matrix blocks of the Q-function: ``Q_xx = l_xx + AᵀVA``, ``Q_ux = l_ux + BᵀVA``,
    ``Q_uu = l_uu + BᵀVB`` (``VA = V A``, ``VB = V B`` kept for the caller)."""
    n, m = Bt.shape
    for i in range(n):
        for j in range(n):
            s = 0.0
            for p in range(n):
                s += V[i, p] * At[p, j]
            VA[i, j] = s
        for j in range(m):
            s = 0.0
            for p in range(n):
                s += V[i, p] * Bt[p, j]
            VB[i, j] = s
    for i in range(n):
        for j in range(n):
            s = lxx[i, j]
            for p in range(n):
                s += At[p, i] * VA[p, j]
            Qxx[i, j] = s
    for i in range(m):
        for j in range(n):
            s = lux[i, j]
            for p in range(n):
                s += Bt[p, i] * VA[p, j]
            Qux[i, j] = s
        for j in range(m):
            s = luu[i, j]
            for p in range(n):
                s += Bt[p, i] * VB[p, j]
            Quu[i, j] = s


@njit(cache=True)
def _riccati(A, B, lx, lu, lxx, lux, luu, vT, VT, mu, bounded, lo, hi, warm, use_warm, gaps, use_gaps,
             K, k, dV, ok, side):  # fmt: skip  # pragma: no cover - compiled
    N, T, n, m = B.shape
    dt = B.dtype
    V = np.empty((n, n), dtype=dt)
    v = np.empty(n, dtype=dt)
    VA = np.empty((n, n), dtype=dt)
    VB = np.empty((n, m), dtype=dt)
    Qxx = np.empty((n, n), dtype=dt)
    Qx = np.empty(n, dtype=dt)
    Qux = np.empty((m, n), dtype=dt)
    Quu = np.empty((m, m), dtype=dt)
    Qu = np.empty(m, dtype=dt)
    H = np.empty((m, m), dtype=dt)
    L = np.empty((m, m), dtype=dt)
    Hf = np.empty((m, m), dtype=dt)
    S = np.empty((m, n + 1), dtype=dt)
    QK = np.empty((m, n + 1), dtype=dt)  # Q_uu [K | k]
    kt = np.empty(m, dtype=dt)
    st = np.empty(m, dtype=np.int8)
    free = np.empty(m, dtype=np.bool_)
    for b in range(N):
        V[:, :] = VT[b]
        v[:] = vT[b]
        good = True
        dV[b, 0] = 0.0
        dV[b, 1] = 0.0
        for t in range(T - 1, -1, -1):
            At, Bt = A[b, t], B[b, t]
            if use_gaps:  # δx_{t+1} = A δx + B δu + d_t: the value gradient at δx_{t+1} is v + V d_t
                for i in range(n):
                    s = 0.0
                    for p in range(n):
                        s += V[i, p] * gaps[b, t, p]
                    VA[0, i] = s  # scratch (overwritten by _q_matrices)
                for i in range(n):
                    v[i] += VA[0, i]
            _q_matrices(V, At, Bt, lxx[b, t], lux[b, t], luu[b, t], VA, VB, Qxx, Qux, Quu)
            for i in range(n):  # Q_x = l_x + Aᵀv
                s = lx[b, t, i]
                for p in range(n):
                    s += At[p, i] * v[p]
                Qx[i] = s
            for i in range(m):  # Q_u = l_u + Bᵀv
                s = lu[b, t, i]
                for p in range(n):
                    s += Bt[p, i] * v[p]
                Qu[i] = s
            for i in range(m):
                for j in range(m):
                    H[i, j] = Quu[i, j] + (mu[b] if i == j else 0.0)
                for j in range(n):
                    S[i, j] = Qux[i, j]
                S[i, n] = Qu[i]
            pd = _cholesky(H, L)
            good = good and pd
            if not bounded:
                if pd:
                    _cho_solve(L, S)  # S = H⁻¹ [Q_ux | Q_u]
                else:
                    S[:, :] = 0.0
                for i in range(m):
                    st[i] = 0
            else:
                for i in range(m):
                    kt[i] = warm[b, t, i] if use_warm else 0.0
                _box_qp(H, Qu, lo[b, t], hi[b, t], kt, st, 50, 1e-11, 20, 0.1)  # box_qp's defaults
                for i in range(m):
                    free[i] = st[i] == 0
                if not _free_solve(H, free, S[:, :n], Hf, L):
                    S[:, :n] = 0.0
                for i in range(m):
                    S[i, n] = -kt[i]
            # [K | k] = −S; value update V = Q_xx + KᵀQ_uu K + KᵀQ_ux + Q_uxᵀK (any K, k)
            for i in range(m):
                for j in range(n + 1):
                    s = 0.0
                    for p in range(m):
                        s += Quu[i, p] * S[p, j]
                    QK[i, j] = s
            for i in range(n):
                s = Qx[i]
                for p in range(m):
                    s += S[p, i] * QK[p, n] - S[p, i] * Qu[p] - Qux[p, i] * S[p, n]
                v[i] = s
                for j in range(n):
                    s = Qxx[i, j]
                    for p in range(m):
                        s += S[p, i] * QK[p, j] - S[p, i] * Qux[p, j] - Qux[p, i] * S[p, j]
                    V[i, j] = s
            for i in range(n):  # symmetrise: over long horizons the round-off's skew part otherwise grows
                for j in range(i):
                    s = 0.5 * (V[i, j] + V[j, i])
                    V[i, j] = s
                    V[j, i] = s
            for i in range(m):
                for j in range(n):
                    K[b, t, i, j] = -S[i, j]
                k[b, t, i] = -S[i, n]
                side[b, t, i] = st[i]
                dV[b, 0] -= S[i, n] * Qu[i]  # kᵀQ_u
                dV[b, 1] += 0.5 * S[i, n] * QK[i, n]  # ½ kᵀQ_uu k
        ok[b] = good


@njit(cache=True)
def _riccati_shared(A, B, lx, lu, lxx, lux, luu, vT, VT, mu, K, k, dV, ok):  # pragma: no cover - compiled
    """:func:`_riccati` without bounds when every problem has the same ``A, B, l_xx, l_ux, l_uu, V_T, μ``
    (only the linear terms differ, e.g. one LQ problem towards many goals): the matrix recursion
    (``V_xx``, ``Q_uu``, ``K``) runs once; the vector one runs for all problems at once as row
    products (``lx (T, N, n)``, ``lu (T, N, m)``, ``k (T, N, m)`` time-major here):

        Q_u = l_u + v B,  v ← l_x + v A + Q_u W_t,  k_t = −Q_u H⁻¹,
        W_t = H⁻¹ (Q_uu H⁻¹ Q_ux − Q_ux) − H⁻¹ Q_ux    (H = Q_uu + μ I, rows = problems),

    the value update ``v = Q_x + KᵀQ_uu k + KᵀQ_u + Q_uxᵀk`` of :func:`_riccati` with ``K = −H⁻¹Q_ux``,
    ``k = −H⁻¹Q_u`` substituted. ``K (1, T, m, n)`` is written once."""
    T, N, n = lx.shape
    m = lu.shape[2]
    dt = lx.dtype
    V = np.empty((n, n), dtype=dt)
    VA = np.empty((n, n), dtype=dt)
    VB = np.empty((n, m), dtype=dt)
    Qxx = np.empty((n, n), dtype=dt)
    Qux = np.empty((m, n), dtype=dt)
    Quu = np.empty((m, m), dtype=dt)
    H = np.empty((m, m), dtype=dt)
    L = np.empty((m, m), dtype=dt)
    S = np.empty((m, n), dtype=dt)
    QK = np.empty((m, n), dtype=dt)
    Hinv = np.empty((m, m), dtype=dt)
    W = np.empty((m, n), dtype=dt)
    At = np.empty((n, n), dtype=dt)
    Bt = np.empty((n, m), dtype=dt)
    v = np.ascontiguousarray(vT)  # (N, n) rows
    QU = np.empty((N, m), dtype=dt)
    good = True
    V[:, :] = VT[0]
    dV[:, :] = 0.0
    for t in range(T - 1, -1, -1):
        At[:, :] = A[0, t]
        Bt[:, :] = B[0, t]
        _q_matrices(V, At, Bt, lxx[0, t], lux[0, t], luu[0, t], VA, VB, Qxx, Qux, Quu)
        for i in range(m):
            for j in range(m):
                H[i, j] = Quu[i, j] + (mu[0] if i == j else 0.0)
                Hinv[i, j] = 1.0 if i == j else 0.0
            for j in range(n):
                S[i, j] = Qux[i, j]
        pd = _cholesky(H, L)
        good = good and pd
        if pd:
            _cho_solve(L, S)  # H⁻¹ Q_ux = −K
            _cho_solve(L, Hinv)
        else:
            S[:, :] = 0.0
            Hinv[:, :] = 0.0
        for i in range(m):
            for j in range(n):
                s = 0.0
                for p in range(m):
                    s += Quu[i, p] * S[p, j]
                QK[i, j] = s - Qux[i, j]  # Q_uu H⁻¹Q_ux − Q_ux
        for i in range(m):
            for j in range(n):
                s = -S[i, j]
                for p in range(m):
                    s += Hinv[i, p] * QK[p, j]
                W[i, j] = s
                K[0, t, i, j] = -S[i, j]
        for i in range(n):
            for j in range(n):
                s = Qxx[i, j]
                for p in range(m):
                    s += S[p, i] * QK[p, j] - Qux[p, i] * S[p, j]  # SᵀQ_uu S − SᵀQ_ux − Q_uxᵀS
                V[i, j] = s
        for i in range(n):  # symmetrise (as in _riccati)
            for j in range(i):
                s = 0.5 * (V[i, j] + V[j, i])
                V[i, j] = s
                V[j, i] = s
        # the vector recursion of every problem (rows)
        QU[:, :] = lu[t] + np.dot(v, Bt)
        kt = -np.dot(QU, Hinv)
        k[t] = kt
        QS = np.dot(kt, Quu)  # (Q_uu k)ᵀ rows
        for b in range(N):
            d1 = 0.0
            d2 = 0.0
            for i in range(m):
                d1 += kt[b, i] * QU[b, i]
                d2 += kt[b, i] * QS[b, i]
            dV[b, 0] += d1
            dV[b, 1] += 0.5 * d2
        v = lx[t] + np.dot(v, At) + np.dot(QU, W)
    for b in range(N):
        ok[b] = good


def _shared(arrays, mu) -> bool:
    """Whether every array is a zero-stride broadcast along its first (problem) axis and μ is common."""
    return all(a.shape[0] == 1 or a.strides[0] == 0 for a in arrays) and bool(np.all(mu == mu[0]))


def riccati_backward(A, B, lx, lu, lxx, lux, luu, vT, VT, mu, lo=None, hi=None, warm=None, gaps=None):
    """Backward pass of iLQR / control-bounded DDP (numpy in, numpy out).

    Args:
        A ``(N, T, n, n)``, B ``(N, T, n, m)``, lx ``(N, T, n)``, lu ``(N, T, m)``, lxx ``(N, T, n, n)``,
        lux ``(N, T, m, n)``, luu ``(N, T, m, m)``, vT ``(N, n)``, VT ``(N, n, n)``, mu ``(N,)``;
        lo, hi: bounds on ``δu`` ``(N, T, m)`` or None (unbounded); warm: box-QP warm start
        ``(N, T, m)`` or None; gaps: ``(N, T, n)`` defects ``d_t = f(x_t, u_t) − x_{t+1}`` of a
        multiple-shooting iterate (the linear model ``δx_{t+1} = A δx_t + B δu_t + d_t``), or None.

    Returns:
        K ``(N, T, m, n)`` (``(1, T, m, n)`` when the problems share their quadratic terms: the same
        gains for all), k ``(N, T, m)``, the predicted decrease terms dV1 ``= Σ_t k_tᵀQ_u`` and dV2
        ``= ½ Σ_t k_tᵀQ_uu k_t`` (``Q_uu`` without μ) ``(N,)``, ok ``(N,)`` bool (``Q_uu + μI ≻ 0``
        at every step), side ``(N, T, m)`` int8 or None.
    """
    N, T, n, m = B.shape
    dt = B.dtype
    shared = lo is None and gaps is None and N > 1 and _shared((A, B, lxx, lux, luu, VT), mu)
    if shared:  # the problem axis is a broadcast: hand the kernel one copy
        A, B, lxx, lux, luu, VT = (_c(v[:1]) for v in (A, B, lxx, lux, luu, VT))
    else:  # one memory layout (C-contiguous) for every call: one compiled specialisation per dtype
        A, B, lx, lu, lxx, lux, luu, vT, VT = (_c(v) for v in (A, B, lx, lu, lxx, lux, luu, vT, VT))
    mu = _c(mu)
    bounded = lo is not None
    if not bounded:
        lo = hi = np.zeros((1, 1, 1), dtype=dt)
    else:
        lo, hi = _c(lo), _c(hi)
    if warm is not None:
        warm = _c(warm)
    use_warm = warm is not None
    if not use_warm:
        warm = np.zeros((1, 1, 1), dtype=dt)
    dV = np.empty((N, 2), dtype=dt)
    ok = np.empty(N, dtype=np.bool_)
    use_gaps = gaps is not None
    gaps = np.zeros((1, 1, 1), dtype=dt) if gaps is None else _c(gaps)
    if shared:
        K = np.empty((1, T, m, n), dtype=dt)
        kt = np.empty((T, N, m), dtype=dt)  # time-major for the row products
        _riccati_shared(A, B, _c(lx.transpose(1, 0, 2)), _c(lu.transpose(1, 0, 2)),
                        lxx, lux, luu, _c(vT), VT, _c(mu.astype(dt)), K, kt, dV, ok)  # fmt: skip
        return K, kt.transpose(1, 0, 2), dV[:, 0], dV[:, 1], ok, None
    K = np.empty((N, T, m, n), dtype=dt)
    k = np.empty((N, T, m), dtype=dt)
    side = np.empty((N, T, m), dtype=np.int8)
    _riccati(A, B, lx, lu, lxx, lux, luu, vT, VT, _c(mu.astype(dt)), bounded, lo, hi, warm, use_warm, gaps, use_gaps,
             K, k, dV, ok, side)  # fmt: skip
    return K, k, dV[:, 0], dV[:, 1], ok, (side if bounded else None)


@njit(cache=True)
def _closed_loop(A, B, x, u, K, k, alpha, bounded, lo, hi, xs, us):  # pragma: no cover - compiled
    S, N = alpha.shape
    shared_K = K.shape[0] == 1
    T, m = u.shape[1], u.shape[2]
    n = x.shape[2]
    dx = np.empty(n, dtype=x.dtype)
    for a in range(S):
        for b in range(N):
            al = alpha[a, b]
            for i in range(n):
                xs[a, b, 0, i] = x[b, 0, i]
            for t in range(T):
                for i in range(n):
                    dx[i] = xs[a, b, t, i] - x[b, t, i]
                for i in range(m):
                    s = u[b, t, i] + al * k[b, t, i]
                    bk = 0 if shared_K else b
                    for j in range(n):
                        s += K[bk, t, i, j] * dx[j]
                    if bounded:
                        s = min(max(s, lo[b, t, i]), hi[b, t, i])
                    us[a, b, t, i] = s
                for i in range(n):
                    s = 0.0
                    for j in range(n):
                        s += A[i, j] * xs[a, b, t, j]
                    for j in range(m):
                        s += B[i, j] * us[a, b, t, j]
                    xs[a, b, t + 1, i] = s


def linear_closed_loop(A, B, x, u, K, k, alpha, lo=None, hi=None):
    """Closed-loop rollouts of Eq. (6.3) through ``x_{t+1} = A x_t + B u_t`` (numpy).

    Args:
        A ``(n, n)``, B ``(n, m)``; nominal x ``(N, T+1, n)``, u ``(N, T, m)``; K ``(N, T, m, n)``,
        k ``(N, T, m)``; alpha ``(S, N)`` step lengths; lo, hi ``(N, T, m)`` control bounds or None.

    Returns:
        x ``(S, N, T+1, n)``, u ``(S, N, T, m)``.
    """
    S, N = alpha.shape
    T, m = u.shape[1:]
    xs = np.empty((S, N, T + 1, x.shape[2]), dtype=x.dtype)
    us = np.empty((S, N, T, m), dtype=x.dtype)
    bounded = lo is not None
    if not bounded:
        lo = hi = np.zeros((1, 1, 1), dtype=x.dtype)
    K = _c(K[:1]) if K.shape[0] == 1 or K.strides[0] == 0 else _c(K)  # gains shared by the problems: one copy
    _closed_loop(_c(A), _c(B), _c(x), _c(u), K, _c(k), _c(alpha.astype(x.dtype)), bounded, _c(lo), _c(hi), xs, us)
    return xs, us


@njit(cache=True)
def _rollout(A, B, x0, u, xs):  # pragma: no cover - compiled
    N, T, m = u.shape
    n = x0.shape[1]
    for b in range(N):
        for i in range(n):
            xs[b, 0, i] = x0[b, i]
        for t in range(T):
            for i in range(n):
                s = 0.0
                for j in range(n):
                    s += A[i, j] * xs[b, t, j]
                for j in range(m):
                    s += B[i, j] * u[b, t, j]
                xs[b, t + 1, i] = s


def linear_rollout(A, B, x0, u):
    """Open-loop rollout ``x_{t+1} = A x_t + B u_t`` (numpy): A ``(n, n)``, B ``(n, m)``, x0 ``(N, n)``,
    u ``(N, T, m)`` → ``(N, T+1, n)``."""
    N, T, _ = u.shape
    xs = np.empty((N, T + 1, x0.shape[1]), dtype=x0.dtype)
    _rollout(_c(A), _c(B), _c(x0), _c(u), xs)
    return xs


@njit(cache=True)
def _ms_forward(A, B, x, u, K, k, gaps, alpha, bounded, lo, hi, lx, lu, lxx, lux, luu, vT, VT,
                xs, us, model):  # fmt: skip  # pragma: no cover - compiled
    S, N = alpha.shape
    T, m = u.shape[1], u.shape[2]
    n = x.shape[2]
    dx = np.empty(n, dtype=x.dtype)
    dn = np.empty(n, dtype=x.dtype)
    du = np.empty(m, dtype=x.dtype)
    for a in range(S):
        for b in range(N):
            al = alpha[a, b]
            for i in range(n):
                dx[i] = 0.0
                xs[a, b, 0, i] = x[b, 0, i]
            q = 0.0
            for t in range(T):
                for i in range(m):
                    s = al * k[b, t, i]
                    for j in range(n):
                        s += K[b, t, i, j] * dx[j]
                    if bounded:
                        s = min(max(u[b, t, i] + s, lo[b, t, i]), hi[b, t, i]) - u[b, t, i]
                    du[i] = s
                    us[a, b, t, i] = u[b, t, i] + s
                # the LQ model's change: l_xᵀδx + l_uᵀδu + ½δxᵀl_xxδx + δuᵀl_uxδx + ½δuᵀl_uuδu
                for i in range(n):
                    s = lx[b, t, i] + 0.5 * _row_dot(lxx[b, t], i, dx, n)
                    q += s * dx[i]
                for i in range(m):
                    s = lu[b, t, i] + 0.5 * _row_dot(luu[b, t], i, du, m) + _row_dot(lux[b, t], i, dx, n)
                    q += s * du[i]
                for i in range(n):
                    s = al * gaps[b, t, i]
                    for j in range(n):
                        s += A[b, t, i, j] * dx[j]
                    for j in range(m):
                        s += B[b, t, i, j] * du[j]
                    dn[i] = s
                for i in range(n):
                    dx[i] = dn[i]
                    xs[a, b, t + 1, i] = x[b, t + 1, i] + dn[i]
            for i in range(n):
                q += (vT[b, i] + 0.5 * _row_dot(VT[b], i, dx, n)) * dx[i]
            model[a, b] = q


@njit(cache=True, inline="always")
def _row_dot(M, i, v, n):  # pragma: no cover - compiled
    """``M[i] · v`` over the first ``n`` entries."""
    s = 0.0
    for j in range(n):
        s += M[i, j] * v[j]
    return s


def ms_forward(A, B, x, u, K, k, gaps, alpha, lx, lu, lxx, lux, luu, vT, VT, lo=None, hi=None):
    """The multiple-shooting step of a Gauss–Newton iterate (numpy): for step lengths ``alpha (S, N)``,
    ``δu_t = α k_t + K_t δx_t`` (clamped so that ``u + δu`` stays in ``[lo, hi]``),
    ``δx_{t+1} = A_t δx_t + B_t δu_t + α d_t`` from ``δx_0 = 0`` (the linearised dynamics closing a
    fraction ``α`` of the defects ``d``), and the LQ model's predicted cost change along it.

    Args:
        A ``(N, T, n, n)``, B ``(N, T, n, m)``; x ``(N, T+1, n)``, u ``(N, T, m)``; K ``(N, T, m, n)``,
        k ``(N, T, m)``; gaps ``(N, T, n)``; alpha ``(S, N)``; the cost expansion lx ``(N, T, n)``,
        lu ``(N, T, m)``, lxx ``(N, T, n, n)``, lux ``(N, T, m, n)``, luu ``(N, T, m, m)``, vT ``(N, n)``,
        VT ``(N, n, n)``; lo, hi ``(N, T, m)`` control bounds or None.

    Returns:
        x ``(S, N, T+1, n)``, u ``(S, N, T, m)``, model ``(S, N)``.
    """
    S, N = alpha.shape
    T, m = u.shape[1:]
    xs = np.empty((S, N, T + 1, x.shape[2]), dtype=x.dtype)
    us = np.empty((S, N, T, m), dtype=x.dtype)
    model = np.empty((S, N), dtype=x.dtype)
    bounded = lo is not None
    if not bounded:
        lo = hi = np.zeros((1, 1, 1), dtype=x.dtype)
    _ms_forward(*(_c(v) for v in (A, B, x, u, K, k, gaps)), _c(alpha.astype(x.dtype)), bounded, _c(lo), _c(hi),
                *(_c(v) for v in (lx, lu, lxx, lux, luu, vT, VT)), xs, us, model)  # fmt: skip
    return xs, us, model


# ============================================================================ cold start (issue 26)
_KERNELS = ("_riccati", "_riccati_shared", "_closed_loop", "_rollout", "_ms_forward")
_state: dict = {"ready": False, "proc": None}


def _cached_on_disk() -> bool:
    """Whether numba's on-disk cache holds machine code of every kernel (its index files exist)."""
    try:  # the index is checked against this file's stamp: an edited source has no valid cache
        return all(bool(globals()[name]._cache._cache_file._load_index()) for name in _KERNELS)
    except Exception:  # no numba, or a numba without this cache layout: treat as not cached
        return False


def ready(wait: bool = False) -> bool:
    """Whether the kernels can be called without compiling them now (issue 26's cold start).

    Compiling the kernels takes ~25–40 s on 2 cores; numba caches the machine code on disk
    (``cache=True``: next to this file, or numba's user cache directory, or ``NUMBA_CACHE_DIR``), so
    only the first use after an install pays. That first use does not wait: the kernels are compiled
    by a background process (``python -m anticipatory.control.compiled``, on another core), and until
    it has finished ``ready()`` is False and :func:`anticipatory.control.ilqr.ilqr`'s ``"auto"``
    recursion runs the torch recursions instead. ``wait=True`` blocks until the background compile
    is done. With ``ANTICIPATORY_COMPILE=inline`` in the environment the kernels are compiled in
    the calling process on first use instead (the behaviour before issue 26).
    """
    if _state["ready"] or not HAVE_NUMBA:
        return _state["ready"] or HAVE_NUMBA
    if os.environ.get("ANTICIPATORY_COMPILE", "background") == "inline" or _cached_on_disk():
        _state["ready"] = True
        return True
    proc = _state["proc"]
    if proc is None:
        try:
            proc = _state["proc"] = subprocess.Popen(
                [sys.executable, "-m", "anticipatory.control.compiled"], stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
        except OSError:  # cannot start a process: compile in this one
            _state["ready"] = True
            return True
    if proc.poll() is None and not wait:
        return False
    proc.wait()
    _state["ready"] = True  # compiled and cached by the child (or it failed: compile here on first use)
    return True


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel for float64 inputs, with the memory layout
    the wrappers pass (C-contiguous): ``python -m anticipatory.control.compiled`` runs this once after
    an install (~25–40 s on 2 cores; later processes load the cached code in ~1 s)."""
    N, T, n, m = 2, 3, 2, 1
    rng = np.random.default_rng(0)
    A = np.tile(np.eye(n), (N, T, 1, 1)) + 0.1 * rng.normal(size=(N, T, n, n))
    B = rng.normal(size=(N, T, n, m))
    lx, lu, vT = rng.normal(size=(N, T, n)), rng.normal(size=(N, T, m)), rng.normal(size=(N, n))
    lxx, luu, VT = np.tile(np.eye(n), (N, T, 1, 1)), np.tile(np.eye(m), (N, T, 1, 1)), np.tile(np.eye(n), (N, 1, 1))
    lux = np.zeros((N, T, m, n))
    mu = np.zeros(N)
    lo, hi = -np.ones((N, T, m)), np.ones((N, T, m))
    riccati_backward(A, B, lx, lu, lxx, lux, luu, vT, VT, mu)
    riccati_backward(A, B, lx, lu, lxx, lux, luu, vT, VT, mu, lo, hi, np.zeros((N, T, m)), gaps=np.zeros((N, T, n)))
    bc = lambda v: np.broadcast_to(v[:1], v.shape)  # noqa: E731 - shared quadratic terms
    riccati_backward(bc(A), bc(B), lx, lu, bc(lxx), bc(lux), bc(luu), vT, bc(VT), mu)
    x, u = np.zeros((N, T + 1, n)), np.zeros((N, T, m))
    K, k = np.zeros((N, T, m, n)), np.zeros((N, T, m))
    alpha = np.ones((1, N))
    linear_closed_loop(A[0, 0], B[0, 0], x, u, K, k, alpha)
    linear_closed_loop(A[0, 0], B[0, 0], x, u, K, k, alpha, lo, hi)
    linear_rollout(A[0, 0], B[0, 0], x[:, 0], u)
    ms_forward(A, B, x, u, K, k, np.zeros((N, T, n)), alpha, lx, lu, lxx, lux, luu, vT, VT)
    ms_forward(A, B, x, u, K, k, np.zeros((N, T, n)), alpha, lx, lu, lxx, lux, luu, vT, VT, lo, hi)


if __name__ == "__main__":  # python -m anticipatory.control.compiled: compile and cache the kernels
    warm_up()
