"""Linear quadratic tracking (LQT): transfer matrices, batch LQT and Riccati recursions.

Thesis Section 2.2 (Eqs. 2.5-2.7). Everything is torch, batched (leading ``*B`` dimensions
broadcast), differentiable, and follows the dtype/device of the inputs (float64 recommended).

Conventions
-----------
* Dynamics ``x_{t+1} = A_t x_t + B_t u_t`` for ``t = 0..T-1``.
  - time-invariant: ``A`` is ``(*B, nx, nx)``, ``B`` is ``(*B, nx, nu)`` and ``horizon=T`` must be
    given;
  - time-varying: ``A`` is ``(*B, T, nx, nx)``, ``B`` is ``(*B, T, nx, nu)`` and ``horizon`` is left
    ``None`` (``T`` is read from ``A``).
* Stacked vectors as in Eq. (2.5): ``x = [x_1; ...; x_T]`` (``T*nx``) and ``u = [u_0; ...; u_{T-1}]``
  (``T*nu``); with ``include_initial=True`` the state stack also holds ``x_0`` first.
* Batch LQT cost (2.7): ``||x - x_d||^2_Q + ||u - u_d||^2_R`` with *full* stacked precisions
  ``Q`` ``(*B, T*nx, T*nx)`` (off-diagonal blocks allowed, e.g. time correlations (4.13)) and
  ``R`` ``(*B, T*nu, T*nu)``. :func:`block_diag_stack` builds them from per-step blocks.
* Riccati recursion: per-step blocks ``Q_t`` for ``x_1..x_T`` ``(*B, T, nx, nx)`` and ``R_t`` for
  ``u_0..u_{T-1}`` ``(*B, T, nu, nu)``; the policy is ``u_t = K_t x_t + k_t``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from anticipatory.control.validation import (
    check_batch_shapes,
    check_dynamics,
    check_psd,
    check_same_dtype,
    check_tensor,
)

__all__ = [
    "transfer_matrices",
    "block_diag_stack",
    "batch_lqt",
    "BatchLQTResult",
    "riccati_lqt",
    "RiccatiLQTResult",
    "solve_dare",
    "stationary_lqt",
    "StationaryLQTResult",
    "rollout_affine",
]


# --------------------------------------------------------------------------------------------
# validation helpers
# --------------------------------------------------------------------------------------------
_check_tensor = check_tensor


def _control_reference(u_d: torch.Tensor | None, x_d: torch.Tensor, T: int, nu: int) -> torch.Tensor:
    """The control reference ``u_d`` (..., T, nu), zeros when not given; validated."""
    if u_d is None:
        return x_d.new_zeros(*x_d.shape[:-2], T, nu)
    _check_tensor("u_d", u_d, 2)
    if u_d.shape[-2:] != (T, nu):
        raise ValueError(f"u_d must have shape (..., {T}, {nu}), got {tuple(u_d.shape)}")
    return u_d


def _dynamics(
    A: torch.Tensor, B: torch.Tensor, horizon: int | None
) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Validate ``A, B`` and return time-varying views ``(*B, T, nx, nx)``, ``(*B, T, nx, nu)`` and ``T``."""
    if horizon is not None and (isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1):
        raise ValueError(f"horizon must be a positive int, got {horizon!r}")
    return check_dynamics(A, B, horizon, horizon_hint="horizon=T")


# --------------------------------------------------------------------------------------------
# transfer matrices (2.5)
# --------------------------------------------------------------------------------------------
def transfer_matrices(
    A: torch.Tensor, B: torch.Tensor, horizon: int | None = None, include_initial: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """Transfer matrices of Eq. (2.5), ``x = Sx x_0 + Su u``, built by recursion (no products of powers).

    Args:
        A: ``(*B, nx, nx)`` with ``horizon=T`` (time-invariant) or ``(*B, T, nx, nx)`` (time-varying).
        B: ``(*B, nx, nu)`` or ``(*B, T, nx, nu)`` likewise.
        horizon: ``T`` for time-invariant dynamics, ``None`` for time-varying ones.
        include_initial: also stack ``x_0`` first (an identity block row in ``Sx``, zeros in ``Su``).

    Returns:
        Sx: ``(*B, T*nx, nx)`` (``(*B, (T+1)*nx, nx)`` with ``include_initial``);
        Su: ``(*B, T*nx, T*nu)`` (``(*B, (T+1)*nx, T*nu)``), lower block triangular.
    """
    At, Bt, T = _dynamics(A, B, horizon)
    nx, nu = Bt.shape[-2], Bt.shape[-1]
    batch = At.shape[:-3]
    eye = torch.eye(nx, dtype=At.dtype, device=At.device).expand(*batch, nx, nx)
    sx_rows = [eye] if include_initial else []
    su_rows = [At.new_zeros(*batch, nx, T * nu)] if include_initial else []
    sx_prev, su_prev = eye, At.new_zeros(*batch, nx, T * nu)
    for t in range(T):
        # x_{t+1} = A_t x_t + B_t u_t: the previous block row times A_t plus B_t in column t.
        sx_t = At[..., t, :, :] @ sx_prev  # (*B, nx, nx)
        su_t = At[..., t, :, :] @ su_prev  # (*B, nx, T*nu)
        pad_l = su_t.new_zeros(*batch, nx, t * nu)
        pad_r = su_t.new_zeros(*batch, nx, (T - t - 1) * nu)
        su_t = su_t + torch.cat([pad_l, Bt[..., t, :, :], pad_r], dim=-1)
        sx_rows.append(sx_t)
        su_rows.append(su_t)
        sx_prev, su_prev = sx_t, su_t
    return torch.cat(sx_rows, dim=-2), torch.cat(su_rows, dim=-2)


def block_diag_stack(blocks: torch.Tensor) -> torch.Tensor:
    """Block-diagonal stacked matrix from per-step blocks.

    Args:
        blocks: ``(*B, T, n, m)``.

    Returns:
        ``(*B, T*n, T*m)`` with ``blocks[..., t, :, :]`` on the ``t``-th diagonal block.
    """
    _check_tensor("blocks", blocks, 3)
    T, n, m = blocks.shape[-3:]
    eye = torch.eye(T, dtype=blocks.dtype, device=blocks.device)
    # (T, T) x (*B, T, n, m) -> (*B, T, n, T, m): out[t, :, s, :] = delta_ts blocks[t]
    out = torch.einsum("ts,...tnm->...tnsm", eye, blocks)
    return out.reshape(*blocks.shape[:-3], T * n, T * m)


def _chol_solve(name: str, H: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    L, info = torch.linalg.cholesky_ex(H)
    if (info != 0).any():
        raise ValueError(f"{name} is not positive definite; increase the control precision R")
    return torch.cholesky_solve(rhs, L)


# --------------------------------------------------------------------------------------------
# batch LQT (2.6-2.7)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class BatchLQTResult:
    """Solution of batch LQT (2.7).

    Attributes:
        u: ``(*B, T, nu)`` optimal open-loop controls ``u_0..u_{T-1}``.
        x: ``(*B, T+1, nx)`` resulting states ``x_0..x_T``.
        cost: ``(*B,)`` value of ``||x - x_d||^2_Q + ||u - u_d||^2_R``.
        Sx: ``(*B, T*nx, nx)``, Su: ``(*B, T*nx, T*nu)`` transfer matrices (2.5).
    """

    u: torch.Tensor
    x: torch.Tensor
    cost: torch.Tensor
    Sx: torch.Tensor
    Su: torch.Tensor


def batch_lqt(
    A: torch.Tensor,
    B: torch.Tensor,
    x0: torch.Tensor,
    x_d: torch.Tensor,
    Q: torch.Tensor,
    R: torch.Tensor,
    u_d: torch.Tensor | None = None,
    horizon: int | None = None,
    validate: bool = True,
) -> BatchLQTResult:
    """Batch LQT (2.6-2.7): ``u = (Su' Q Su + R)^{-1} (Su' Q (x_d - Sx x_0) + R u_d)``.

    Args:
        A, B: dynamics, see the module docstring (``horizon`` rule).
        x0: ``(*B, nx)`` initial state.
        x_d: ``(*B, T, nx)`` reference for ``x_1..x_T``.
        Q: ``(*B, T*nx, T*nx)`` stacked state precision (symmetric PSD, full blocks allowed).
        R: ``(*B, T*nu, T*nu)`` stacked control precision (symmetric PD).
        u_d: ``(*B, T, nu)`` control reference (zeros if ``None``).
        horizon: ``T`` for time-invariant ``A, B``.
        validate: check symmetry/definiteness of ``Q`` and ``R`` (an ``O(n^3)`` Cholesky).

    Returns:
        :class:`BatchLQTResult`.
    """
    At, Bt, T = _dynamics(A, B, horizon)
    nx, nu = Bt.shape[-2], Bt.shape[-1]
    _check_tensor("x0", x0, 1)
    _check_tensor("x_d", x_d, 2)
    _check_tensor("Q", Q, 2)
    _check_tensor("R", R, 2)
    if x0.shape[-1] != nx:
        raise ValueError(f"x0 must have shape (..., {nx}), got {tuple(x0.shape)}")
    if x_d.shape[-2:] != (T, nx):
        raise ValueError(f"x_d must have shape (..., {T}, {nx}), got {tuple(x_d.shape)}")
    if Q.shape[-2:] != (T * nx, T * nx):
        raise ValueError(
            f"Q must have shape (..., {T * nx}, {T * nx}) (stacked x_1..x_T), got {tuple(Q.shape)}"
        )
    if R.shape[-2:] != (T * nu, T * nu):
        raise ValueError(
            f"R must have shape (..., {T * nu}, {T * nu}) (stacked u_0..u_(T-1)), got {tuple(R.shape)}"
        )
    check_same_dtype(A=At, B=Bt, x0=x0, x_d=x_d, Q=Q, R=R, u_d=u_d)
    u_d = _control_reference(u_d, x_d, T, nu)
    check_batch_shapes(A=At.shape[:-3], x0=x0.shape[:-1], x_d=x_d.shape[:-2], Q=Q.shape[:-2], R=R.shape[:-2],
                       u_d=u_d.shape[:-2])  # fmt: skip
    if validate:
        check_psd("Q", Q)
        check_psd("R", R, strict=True)
    Sx, Su = transfer_matrices(At, Bt)
    xd = x_d.reshape(*x_d.shape[:-2], T * nx)
    ud = u_d.reshape(*u_d.shape[:-2], T * nu)
    SuT_Q = Su.transpose(-1, -2) @ Q  # (*B, T*nu, T*nx)
    H = SuT_Q @ Su + R  # (*B, T*nu, T*nu)
    free = (Sx @ x0.unsqueeze(-1)).squeeze(-1)  # (*B, T*nx): free response Sx x0
    rhs = (SuT_Q @ (xd - free).unsqueeze(-1)).squeeze(-1) + (R @ ud.unsqueeze(-1)).squeeze(-1)
    batch = torch.broadcast_shapes(H.shape[:-2], rhs.shape[:-1])
    u = _chol_solve(
        "Su' Q Su + R", H.expand(*batch, *H.shape[-2:]), rhs.expand(*batch, rhs.shape[-1]).unsqueeze(-1)
    )
    u = u.squeeze(-1)  # (*B, T*nu)
    x = free + (Su @ u.unsqueeze(-1)).squeeze(-1)  # (*B, T*nx), Eq. (2.5)
    ex, eu = x - xd, u - ud
    cost = (ex * (Q @ ex.unsqueeze(-1)).squeeze(-1)).sum(-1) + (eu * (R @ eu.unsqueeze(-1)).squeeze(-1)).sum(
        -1
    )
    x_all = torch.cat([x0.expand(*x.shape[:-1], nx).unsqueeze(-2), x.reshape(*x.shape[:-1], T, nx)], dim=-2)
    return BatchLQTResult(u=u.reshape(*u.shape[:-1], T, nu), x=x_all, cost=cost, Sx=Sx, Su=Su)


# --------------------------------------------------------------------------------------------
# finite-horizon Riccati recursion
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RiccatiLQTResult:
    """Time-varying LQT policy ``u_t = K_t x_t + k_t`` from the backward Riccati recursion.

    The value function is ``V_t(x) = x' P_t x - 2 p_t' x + const``.

    Attributes:
        K: ``(*B, T, nu, nx)`` feedback gains; k: ``(*B, T, nu)`` feedforward terms.
        P: ``(*B, T+1, nx, nx)``; p: ``(*B, T+1, nx)``.
    """

    K: torch.Tensor
    k: torch.Tensor
    P: torch.Tensor
    p: torch.Tensor

    def rollout(self, A: torch.Tensor, B: torch.Tensor, x0: torch.Tensor, horizon: int | None = None):
        """Closed-loop rollout from ``x0`` ``(*B, nx)``; returns ``x (*B, T+1, nx)``, ``u (*B, T, nu)``."""
        return rollout_affine(A, B, x0, self.K, self.k, horizon)


def rollout_affine(
    A: torch.Tensor,
    B: torch.Tensor,
    x0: torch.Tensor,
    K: torch.Tensor,
    k: torch.Tensor,
    horizon: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Roll out ``x_{t+1} = A_t x_t + B_t (K_t x_t + k_t)``.

    Args:
        A, B: dynamics (see module docstring). x0: ``(*B, nx)``.
        K: ``(*B, T, nu, nx)``; k: ``(*B, T, nu)``.

    Returns:
        x: ``(*B, T+1, nx)``; u: ``(*B, T, nu)``.
    """
    At, Bt, T = _dynamics(A, B, horizon)
    xs, us = [x0], []
    x = x0
    for t in range(T):
        u = (K[..., t, :, :] @ x.unsqueeze(-1)).squeeze(-1) + k[..., t, :]
        x = (At[..., t, :, :] @ x.unsqueeze(-1)).squeeze(-1) + (Bt[..., t, :, :] @ u.unsqueeze(-1)).squeeze(
            -1
        )
        xs.append(x)
        us.append(u)
    return torch.stack(xs, dim=-2), torch.stack(us, dim=-2)


def _sym(M: torch.Tensor) -> torch.Tensor:
    return 0.5 * (M + M.transpose(-1, -2))


def riccati_lqt(
    A: torch.Tensor,
    B: torch.Tensor,
    Q: torch.Tensor,
    R: torch.Tensor,
    x_d: torch.Tensor,
    u_d: torch.Tensor | None = None,
    horizon: int | None = None,
    validate: bool = True,
) -> RiccatiLQTResult:
    """Finite-horizon LQT by the backward Riccati recursion (dynamic programming).

    Minimises ``sum_{t=1}^T ||x_t - x_{d,t}||^2_{Q_t} + sum_{t=0}^{T-1} ||u_t - u_{d,t}||^2_{R_t}``
    (the block-diagonal case of (2.6)); the result equals :func:`batch_lqt` with
    ``Q = block_diag_stack(Q)``. With ``H_t = R_t + B_t' P_{t+1} B_t``:
    ``K_t = -H_t^{-1} B_t' P_{t+1} A_t``, ``k_t = H_t^{-1} (B_t' p_{t+1} + R_t u_{d,t})``,
    ``P_t = A_t' P_{t+1} (A_t + B_t K_t) + Q_t``,
    ``p_t = A_t' p_{t+1} + K_t' (B_t' p_{t+1} + R_t u_{d,t}) + Q_t x_{d,t}``
    (``Q_0 = 0``: the initial state is given).

    Args:
        A, B: dynamics (see module docstring).
        Q: ``(*B, T, nx, nx)`` precisions of ``x_1..x_T`` (symmetric PSD).
        R: ``(*B, T, nu, nu)`` precisions of ``u_0..u_{T-1}`` (symmetric PD).
        x_d: ``(*B, T, nx)`` references of ``x_1..x_T``; u_d: ``(*B, T, nu)`` or ``None``.

    Returns:
        :class:`RiccatiLQTResult`.
    """
    At, Bt, T = _dynamics(A, B, horizon)
    nx, nu = Bt.shape[-2], Bt.shape[-1]
    _check_tensor("Q", Q, 3)
    _check_tensor("R", R, 3)
    _check_tensor("x_d", x_d, 2)
    if Q.shape[-3:] != (T, nx, nx):
        raise ValueError(
            f"Q must have shape (..., {T}, {nx}, {nx}) (blocks of x_1..x_T), got {tuple(Q.shape)}"
        )
    if R.shape[-3:] != (T, nu, nu):
        raise ValueError(
            f"R must have shape (..., {T}, {nu}, {nu}) (blocks of u_0..u_(T-1)), got {tuple(R.shape)}"
        )
    if x_d.shape[-2:] != (T, nx):
        raise ValueError(f"x_d must have shape (..., {T}, {nx}), got {tuple(x_d.shape)}")
    u_d = _control_reference(u_d, x_d, T, nu)
    if validate:
        check_psd("Q", Q)
        check_psd("R", R, strict=True)
    batch = check_batch_shapes(A=At.shape[:-3], Q=Q.shape[:-3], R=R.shape[:-3], x_d=x_d.shape[:-2], u_d=u_d.shape[:-2])
    P = Q[..., T - 1, :, :].expand(*batch, nx, nx)
    p = (Q[..., T - 1, :, :] @ x_d[..., T - 1, :].unsqueeze(-1)).squeeze(-1).expand(*batch, nx)
    Ks, ks, Ps, ps = [], [], [P], [p]
    for t in range(T - 1, -1, -1):
        a, b, r = At[..., t, :, :], Bt[..., t, :, :], R[..., t, :, :]
        bT = b.transpose(-1, -2)
        H = r + bT @ P @ b  # (*B, nu, nu)
        h = (bT @ p.unsqueeze(-1)).squeeze(-1) + (r @ u_d[..., t, :].unsqueeze(-1)).squeeze(-1)  # (*B, nu)
        rhs = torch.cat([-(bT @ P @ a), h.unsqueeze(-1)], dim=-1)  # (*B, nu, nx+1)
        sol = _chol_solve("R_t + B_t' P_{t+1} B_t", H, rhs.expand(*batch, nu, nx + 1))
        K, k = sol[..., :nx], sol[..., nx]
        P_new = _sym(a.transpose(-1, -2) @ P @ (a + b @ K))
        p_new = (a.transpose(-1, -2) @ p.unsqueeze(-1)).squeeze(-1) + (
            K.transpose(-1, -2) @ h.unsqueeze(-1)
        ).squeeze(-1)
        if t > 0:  # state cost of x_t (x_0 is given, it has no cost)
            P_new = P_new + Q[..., t - 1, :, :]
            p_new = p_new + (Q[..., t - 1, :, :] @ x_d[..., t - 1, :].unsqueeze(-1)).squeeze(-1)
        P, p = P_new, p_new
        Ks.append(K)
        ks.append(k)
        Ps.append(P)
        ps.append(p)
    return RiccatiLQTResult(
        K=torch.stack(Ks[::-1], dim=-3),
        k=torch.stack(ks[::-1], dim=-2),
        P=torch.stack(Ps[::-1], dim=-3),
        p=torch.stack(ps[::-1], dim=-2),
    )


# --------------------------------------------------------------------------------------------
# infinite horizon
# --------------------------------------------------------------------------------------------
def solve_dare(
    A: torch.Tensor,
    B: torch.Tensor,
    Q: torch.Tensor,
    R: torch.Tensor,
    tol: float = 1e-12,
    max_iter: int = 100,
    validate: bool = True,
) -> torch.Tensor:
    """Stabilising solution ``P`` of ``P = A'PA - A'PB (R + B'PB)^{-1} B'PA + Q``.

    Structure-preserving doubling algorithm (quadratic convergence, batched, differentiable):
    ``A_0 = A, G_0 = B R^{-1} B', H_0 = Q``;
    ``W = I + G_k H_k``, ``A_{k+1} = A_k W^{-1} A_k``, ``G_{k+1} = G_k + A_k W^{-1} G_k A_k'``,
    ``H_{k+1} = H_k + A_k' H_k W^{-1} A_k``; ``H_k -> P``. Requires ``(A, B)`` stabilisable and
    ``(A, Q^{1/2})`` detectable.

    Args:
        A: ``(*B, nx, nx)``; B: ``(*B, nx, nu)``; Q: ``(*B, nx, nx)`` PSD; R: ``(*B, nu, nu)`` PD.

    Returns:
        P: ``(*B, nx, nx)``.

    Raises:
        ValueError: bad shapes, indefinite ``Q``/``R``, or no convergence in ``max_iter``.
    """
    At, Bt, _ = _dynamics(A, B, 1)
    a, b = At[..., 0, :, :], Bt[..., 0, :, :]
    nx, nu = b.shape[-2], b.shape[-1]
    _check_tensor("Q", Q, 2)
    _check_tensor("R", R, 2)
    if Q.shape[-2:] != (nx, nx):
        raise ValueError(f"Q must have shape (..., {nx}, {nx}), got {tuple(Q.shape)}")
    if R.shape[-2:] != (nu, nu):
        raise ValueError(f"R must have shape (..., {nu}, {nu}), got {tuple(R.shape)}")
    if validate:
        check_psd("Q", Q)
        check_psd("R", R, strict=True)
    batch = check_batch_shapes(A=a.shape[:-2], Q=Q.shape[:-2], R=R.shape[:-2])
    eye = torch.eye(nx, dtype=a.dtype, device=a.device)
    Ak = a.expand(*batch, nx, nx)
    Gk = _sym(b @ _chol_solve("R", R, b.transpose(-1, -2))).expand(*batch, nx, nx)
    Hk = Q.expand(*batch, nx, nx)
    for _ in range(max_iter):
        W = eye + Gk @ Hk
        WA = torch.linalg.solve(W, Ak)  # W^{-1} A_k
        WG = torch.linalg.solve(W, Gk)  # W^{-1} G_k
        H_new = _sym(Hk + Ak.transpose(-1, -2) @ Hk @ WA)
        Gk = _sym(Gk + Ak @ WG @ Ak.transpose(-1, -2))
        Ak = Ak @ WA
        done = (H_new - Hk).abs().amax() <= tol * H_new.abs().amax().clamp_min(1.0)
        Hk = H_new
        if bool(done):
            return Hk
    raise ValueError("solve_dare did not converge: (A, B) must be stabilisable and (A, Q^1/2) detectable")


@dataclass(frozen=True)
class StationaryLQTResult:
    """Infinite-horizon tracker ``u = K x + k`` for a constant reference.

    Attributes:
        K: ``(*B, nu, nx)``; k: ``(*B, nu)``; P: ``(*B, nx, nx)`` DARE solution;
        p: ``(*B, nx)`` linear value term (``V(x) = x'Px - 2p'x + const``).
    """

    K: torch.Tensor
    k: torch.Tensor
    P: torch.Tensor
    p: torch.Tensor


def stationary_lqt(
    A: torch.Tensor,
    B: torch.Tensor,
    Q: torch.Tensor,
    R: torch.Tensor,
    x_d: torch.Tensor,
    u_d: torch.Tensor | None = None,
    validate: bool = True,
) -> StationaryLQTResult:
    """Stationary (infinite-horizon) tracker: the fixed point of :func:`riccati_lqt` for constant references.

    ``P`` from :func:`solve_dare`, ``K = -(R + B'PB)^{-1} B'PA``; the linear term solves
    ``p = (A + BK)' p + K' R u_d + Q x_d`` and ``k = (R + B'PB)^{-1} (B'p + R u_d)``.

    Args:
        A: ``(*B, nx, nx)``; B: ``(*B, nx, nu)``; Q: ``(*B, nx, nx)``; R: ``(*B, nu, nu)``;
        x_d: ``(*B, nx)``; u_d: ``(*B, nu)`` or ``None``.

    Returns:
        :class:`StationaryLQTResult`.
    """
    P = solve_dare(A, B, Q, R, validate=validate)
    nx, nu = B.shape[-2], B.shape[-1]
    _check_tensor("x_d", x_d, 1)
    if x_d.shape[-1] != nx:
        raise ValueError(f"x_d must have shape (..., {nx}), got {tuple(x_d.shape)}")
    if u_d is None:
        u_d = x_d.new_zeros(*x_d.shape[:-1], nu)
    elif u_d.shape[-1] != nu:
        raise ValueError(f"u_d must have shape (..., {nu}), got {tuple(u_d.shape)}")
    bT = B.transpose(-1, -2)
    H = R + bT @ P @ B
    K = -_chol_solve("R + B'PB", H, bT @ P @ A)  # (*B, nu, nx)
    Acl = A + B @ K
    eye = torch.eye(nx, dtype=A.dtype, device=A.device)
    Ru = (R @ u_d.unsqueeze(-1)).squeeze(-1)
    rhs = (K.transpose(-1, -2) @ Ru.unsqueeze(-1)).squeeze(-1) + (Q @ x_d.unsqueeze(-1)).squeeze(-1)
    lhs = eye - Acl.transpose(-1, -2)
    batch = torch.broadcast_shapes(lhs.shape[:-2], rhs.shape[:-1])
    p = torch.linalg.solve(lhs.expand(*batch, nx, nx), rhs.expand(*batch, nx).unsqueeze(-1)).squeeze(-1)
    h = (bT @ p.unsqueeze(-1)).squeeze(-1) + Ru
    k = _chol_solve("R + B'PB", H.expand(*batch, nu, nu), h.unsqueeze(-1)).squeeze(-1)
    return StationaryLQTResult(K=K, k=k, P=P, p=p)
