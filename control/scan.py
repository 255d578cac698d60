"""Parallel-in-time (associative-scan) linear recursions over the horizon.

The solvers of :mod:`anticipatory.control.ilqr` and :mod:`anticipatory.control.shooting` run three linear
recursions over
time: the Riccati/LQR backward pass, affine rollouts ``x_{t+1} = M_t x_t + c_t`` (linear dynamics,
the closed-loop forward pass of linear iLQR) and the adjoint recursion of Eqs. (3.11–3.12),
``λ_t = y_t + A_{t+1}ᵀ λ_{t+1}``. Written sequentially, each issues ``O(T)`` tiny tensor ops; as an
associative scan it issues ``O(log T)`` batched ops over the whole horizon (the work stays
``O(T)``), so that a horizon-``T`` solve is a few dozen large batched matrix products — the same
code then runs on a GPU.

- :func:`associative_scan`: inclusive scan of an associative operator over dim ``-3``/``-2``
  (the odd/even recursion of Blelloch; JAX's ``lax.associative_scan`` layout).
- :func:`affine_recursion`: all states of ``x_{t+1} = M_t x_t + c_t`` (forward) or
  ``λ_t = c_t + M_t λ_{t+1}`` (``reverse=True``), by composing affine maps.
- :func:`lqr_backward`: value functions ``V_t(δx) = ½ δxᵀ S_t δx + s_tᵀ δx`` of a time-varying LQ
  problem with cross terms, by the temporal parallelisation of dynamic programming of Särkkä &
  García-Fernández (2023, "Temporal parallelization of dynamic programming and linear quadratic
  control", IEEE TAC 68(2)): the conditional value functions ``V_{k→i}(x_k, x_i)`` are the
  elements ``(A, b, C, η, J)`` of an associative operator (their Lemma 4 / Eq. 31).
- :func:`use_scan`: the automatic choice (sequential below ``SCAN_MIN_HORIZON`` steps).

Every function is a differentiable composition of torch ops (no in-place op on inputs) and is
tested against the sequential recursion to 1e-10 in ``tests/control/test_scan.py``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

__all__ = [
    "SCAN_MIN_HORIZON",
    "use_scan",
    "associative_scan",
    "affine_recursion",
    "lqr_backward",
]

#: Horizon from which the scans are chosen automatically (``benchmarks/bench_ocp.py --scan``
#: measures the crossover; on a CPU the scan wins from a few hundred steps, on a GPU from ~16).
SCAN_MIN_HORIZON = 256


def use_scan(T: int, device: torch.device, mode: str | bool | None = None) -> bool:
    """Whether to use the parallel-in-time path for horizon ``T``.

    Args:
        mode: ``True``/``"scan"`` (always), ``False``/``"sequential"`` (never), ``None``/``"auto"``:
            scan when ``T >= SCAN_MIN_HORIZON`` on a CPU and ``T >= 16`` on an accelerator.
    """
    if mode in (True, "scan"):
        return True
    if mode in (False, "sequential"):
        return False
    if mode not in (None, "auto"):
        raise ValueError(f"recursion must be one of 'auto', 'scan', 'sequential', got {mode!r}")
    return T >= (SCAN_MIN_HORIZON if device.type == "cpu" else 16)


Elems = tuple[Tensor, ...]


def associative_scan(fn: Callable[[Elems, Elems], Elems], elems: Elems, dims: tuple[int, ...]) -> Elems:
    """Inclusive scan ``r_t = e_0 ∘ e_1 ∘ … ∘ e_t`` of an associative ``fn(earlier, later)``.

    Args:
        fn: combines two element tuples (same structure, broadcast over leading dims), the first
            argument earlier in the scan order.
        elems: tuple of tensors sharing a scan dimension of length ``T``.
        dims: per tensor, the (negative) index of its scan dimension, e.g. ``-3`` for
            ``(*B, T, n, n)`` matrices and ``-2`` for ``(*B, T, n)`` vectors.

    Returns:
        The tuple of prefix combinations, same shapes as ``elems``.
    """

    def sl(e: Tensor, d: int, start: int, stop: int | None, step: int = 1) -> Tensor:
        idx = [slice(None)] * e.ndim
        idx[e.ndim + d] = slice(start, stop, step)
        return e[tuple(idx)]

    def scan(es: Elems) -> Elems:
        T = es[0].shape[dims[0]]
        if T < 2:
            return es
        # combine pairs (0,1), (2,3), …; scan the half-length sequence (the odd prefixes)
        reduced = fn(
            tuple(sl(e, d, 0, -1, 2) for e, d in zip(es, dims)), tuple(sl(e, d, 1, None, 2) for e, d in zip(es, dims))
        )
        odd = scan(reduced)
        # even prefixes: odd prefix t-1 combined with element t (t = 2, 4, …)
        if T % 2 == 0:
            even = fn(
                tuple(sl(o, d, 0, -1) for o, d in zip(odd, dims)), tuple(sl(e, d, 2, None, 2) for e, d in zip(es, dims))
            )
        else:
            even = fn(odd, tuple(sl(e, d, 2, None, 2) for e, d in zip(es, dims)))
        even = tuple(torch.cat([sl(e, d, 0, 1), r], d) for e, r, d in zip(es, even, dims))
        out = []
        for ev, od, d in zip(even, odd, dims):  # interleave even/odd along the scan dim
            n_e, n_o = ev.shape[d], od.shape[d]
            if n_e == n_o:
                out.append(torch.stack([ev, od], d).flatten(ev.ndim + d, ev.ndim + d + 1))
            else:  # one more even element
                inter = torch.stack([sl(ev, d, 0, n_o), od], d).flatten(ev.ndim + d, ev.ndim + d + 1)
                out.append(torch.cat([inter, sl(ev, d, n_o, None)], d))
        return tuple(out)

    return scan(tuple(elems))


def _flip(e: Tensor, d: int) -> Tensor:
    return e.flip(e.ndim + d)


def affine_recursion(M: Tensor, c: Tensor, x0: Tensor | None = None, reverse: bool = False) -> Tensor:
    """All states of a linear (affine) recursion by an associative scan of affine maps.

    Forward (``reverse=False``): ``x_{t+1} = M_t x_t + c_t`` from ``x0``; returns ``x_1 … x_T``.
    Reverse: ``λ_t = c_t + M_t λ_{t+1}`` with ``λ_T = x0`` (zero if None); returns ``λ_0 … λ_{T-1}``.

    Args:
        M: ``(*B, T, n, n)`` (broadcastable leading dims, e.g. ``(T, n, n)`` or ``(1, n, n)``
            expanded); c: ``(*B, T, n)``; x0: ``(*B, n)`` or None.

    Returns:
        ``(*B, T, n)``.
    """
    T = c.shape[-2]
    lead = torch.broadcast_shapes(M.shape[:-3], c.shape[:-2])
    M = M.expand(*lead, T, M.shape[-2], M.shape[-1])  # (*B, T, n, n)
    c = c.expand(*lead, T, c.shape[-1])  # (*B, T, n)
    if x0 is not None:
        # fold the initial state into the first map's offset: x_1 = M_0 x0 + c_0 (forward) or
        # λ_{T-1} = c_{T-1} + M_{T-1} λ_T (reverse)
        i = T - 1 if reverse else 0
        first = c[..., i, :] + (M[..., i, :, :] @ x0.unsqueeze(-1)).squeeze(-1)
        c = torch.cat([c[..., :i, :], first.unsqueeze(-2), c[..., i + 1 :, :]], -2)
    if reverse:
        M, c = _flip(M, -3), _flip(c, -2)

    def compose(a: Elems, b: Elems) -> Elems:  # map b after map a: x ↦ M_b (M_a x + c_a) + c_b
        Ma, ca = a
        Mb, cb = b
        return Mb @ Ma, (Mb @ ca.unsqueeze(-1)).squeeze(-1) + cb

    _, out = associative_scan(compose, (M, c), (-3, -2))
    return _flip(out, -2) if reverse else out


def lqr_backward(
    A: Tensor,
    B: Tensor,
    lxx: Tensor,
    lux: Tensor,
    luu: Tensor,
    lx: Tensor,
    lu: Tensor,
    VT: Tensor,
    vT: Tensor,
    c: Tensor | None = None,
) -> tuple[Tensor, Tensor]:
    """Value functions of a time-varying LQ problem by the parallel DP of Särkkä & García-Fernández.

    Problem over ``δx_0 … δx_T``, ``δu_0 … δu_{T-1}`` (the iLQR subproblem)::

        Σ_t ½ δx_tᵀ lxx_t δx_t + δu_tᵀ lux_t δx_t + ½ δu_tᵀ luu_t δu_t + lx_tᵀ δx_t + lu_tᵀ δu_t
            + ½ δx_Tᵀ VT δx_T + vTᵀ δx_T,     δx_{t+1} = A_t δx_t + B_t δu_t (+ c_t).

    The cross term is removed by ``δu = w − luu⁻¹ (lux δx + lu)``, giving dynamics
    ``F = A − B luu⁻¹ lux``, drift ``b = c − B luu⁻¹ lu``, "control covariance" ``C = B luu⁻¹ Bᵀ`` and
    state cost ``J = lxx − luxᵀ luu⁻¹ lux``, ``η = −(lx − luxᵀ luu⁻¹ lu)``. Element ``t`` is the
    conditional value function ``V_{t→t+1}(x_t, x_{t+1})`` ``(F_t, b_t, C_t, η_t, J_t)``, the terminal
    one ``(0, 0, 0, −vT, VT)``, and two consecutive elements combine by (Särkkä & García-Fernández
    2023, Lemma 4)::

        A_ik = A_jk (I + C_ij J_jk)⁻¹ A_ij,      b_ik = A_jk (I + C_ij J_jk)⁻¹ (b_ij + C_ij η_jk) + b_jk,
        C_ik = A_jk (I + C_ij J_jk)⁻¹ C_ij A_jkᵀ + C_jk,
        η_ik = A_ijᵀ (I + J_jk C_ij)⁻¹ (η_jk − J_jk b_ij) + η_ij,
        J_ik = A_ijᵀ (I + J_jk C_ij)⁻¹ J_jk A_ij + J_ij.

    The suffix combinations ``e_t ∘ … ∘ e_T`` (a reversed scan) hold ``S_t = J`` and ``s_t = −η``.
    Only one LU factorisation per combination is needed: ``(I + J C)⁻¹ = ((I + C J)⁻¹)ᵀ`` for
    symmetric ``C``, ``J``.

    Args:
        A: ``(*B, T, n, n)``; B: ``(*B, T, n, m)``; lxx: ``(*B, T, n, n)``; lux: ``(*B, T, m, n)``;
        luu: ``(*B, T, m, m)`` positive definite (the caller checks; regularise it with μI first);
        lx: ``(*B, T, n)``; lu: ``(*B, T, m)``; VT: ``(*B, n, n)``; vT: ``(*B, n)``;
        c: optional dynamics drift ``(*B, T, n)``.

    Returns:
        S ``(*B, T+1, n, n)`` and s ``(*B, T+1, n)``: ``V_t(δx) = ½ δxᵀ S_t δx + s_tᵀ δx + const``,
        ``t = 0 … T`` (``S_T = VT``, ``s_T = vT``).
    """
    n = A.shape[-1]
    L = torch.linalg.cholesky(luu)  # (*B, T, m, m)
    # luu⁻¹ [lux | lu | Bᵀ]  (*B, T, m, n+1+n); solve, never invert
    rhs = torch.cat([lux, lu.unsqueeze(-1), B.mT], -1)
    sol = torch.cholesky_solve(rhs, L)
    Rlux, Rlu, RBt = sol[..., :n], sol[..., n], sol[..., n + 1 :]
    F = A - B @ Rlux  # (*B, T, n, n)
    b = -(B @ Rlu.unsqueeze(-1)).squeeze(-1)  # (*B, T, n)
    if c is not None:
        b = b + c
    C = B @ RBt  # (*B, T, n, n)
    J = lxx - lux.mT @ Rlux
    eta = -(lx - (lux.mT @ Rlu.unsqueeze(-1)).squeeze(-1))
    C = 0.5 * (C + C.mT)
    J = 0.5 * (J + J.mT)
    zero_n = VT.new_zeros(*VT.shape[:-2], 1, n, n)
    F = torch.cat([F, zero_n], -3)
    C = torch.cat([C, zero_n], -3)
    b = torch.cat([b, vT.new_zeros(*vT.shape[:-1], 1, n)], -2)
    J = torch.cat([J, VT.unsqueeze(-3)], -3)
    eta = torch.cat([eta, -vT.unsqueeze(-2)], -2)
    eye = torch.eye(n, dtype=A.dtype, device=A.device)

    def combine(later: Elems, earlier: Elems) -> Elems:
        # scan order is reversed time: `earlier` (in time) is the scan's later argument
        Aij, bij, Cij, eij, Jij = earlier
        Ajk, bjk, Cjk, ejk, Jjk = later
        LU, piv = torch.linalg.lu_factor(eye + Cij @ Jjk)  # I + C_ij J_jk
        # (I + C J)⁻¹ [A_ij | b_ij + C_ij η_jk | C_ij]
        X = torch.linalg.lu_solve(
            LU, piv, torch.cat([Aij, (bij + (Cij @ ejk.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1), Cij], -1)
        )
        # (I + J C)⁻¹ = (I + C J)⁻ᵀ applied to [J_jk A_ij | η_jk − J_jk b_ij]
        Y = torch.linalg.lu_solve(
            LU,
            piv,
            torch.cat([Jjk @ Aij, (ejk - (Jjk @ bij.unsqueeze(-1)).squeeze(-1)).unsqueeze(-1)], -1),
            adjoint=True,
        )
        AX = Ajk @ X  # A_jk (I + C J)⁻¹ [A_ij | b' | C_ij]  (one product for three blocks)
        Aik = AX[..., :n]
        bik = AX[..., n] + bjk
        Cik = AX[..., n + 1 :] @ Ajk.mT + Cjk
        AY = Aij.mT @ Y  # A_ijᵀ (I + J C)⁻¹ [J_jk A_ij | η']
        return Aik, bik, Cik, AY[..., n] + eij, AY[..., :n] + Jij

    elems = (_flip(F, -3), _flip(b, -2), _flip(C, -3), _flip(eta, -2), _flip(J, -3))
    _, _, _, eta_s, J_s = associative_scan(combine, elems, (-3, -2, -3, -2, -3))
    J_s = _flip(J_s, -3)
    return 0.5 * (J_s + J_s.mT), -_flip(eta_s, -2)
