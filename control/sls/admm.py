"""Robust SLS with chance constraints (thesis Section 8.2, Eqs. 8.1-8.5) and the LQT-ADMM baseline.

``sls_admm`` is SLS-ADMM on ``Ψu = [d_u, Φu]`` with the row-wise second-order-cone projection
:func:`project_chance_box`; ``lqt_admm`` the non-robust box-constrained LQT by ADMM.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from anticipatory.control.lqt import riccati_lqt
from anticipatory.control.sls.common import check_stack, stacked_dynamics
from anticipatory.control.sls.core import (
    block_lower_mask,
    feedback_from_responses,
    solve_block_columns,
    stacked_transfer_matrices,
    trailing_cholesky,
)
from anticipatory.control.validation import check_psd, check_same_dtype, check_tensor

__all__ = ["project_chance_box", "sls_admm", "lqt_admm", "RobustSLSResult", "LQTADMMResult"]


def project_chance_box(z0: torch.Tensor, zw: torch.Tensor, lower, upper, kappa: float):
    """Euclidean projection of rows ``(z0, zw)`` onto ``{lower + κ||zw|| <= z0 <= upper - κ||zw||}``.

    The set is the intersection of the two second-order cones of (8.4)-(8.5) in the scaled
    coordinates ``z0 = μ_v'Ψu^i`` and ``zw = Σ_w^{1/2} Ψu^{i,w}`` with ``κ = Ψ^{-1}(η)``. It is
    rotationally symmetric in ``zw``, so the projection keeps the direction of ``zw`` and reduces to
    projecting ``(z0, ρ = ||zw||)`` onto the triangle with vertices ``(lower, 0)``, ``(upper, 0)`` and
    apex ``((lower+upper)/2, (upper-lower)/(2κ))``: the nearest point of its three edges when outside.

    Args:
        z0: ``(*B,)``; zw: ``(*B, m)``; lower, upper: floats or ``(*B,)`` with ``lower < upper``;
        kappa: ``>= 0``.

    Returns:
        ``(z0_proj (*B,), zw_proj (*B, m))``.
    """
    rho = zw.norm(dim=-1)
    lower = torch.as_tensor(lower, dtype=z0.dtype, device=z0.device).expand_as(z0)
    upper = torch.as_tensor(upper, dtype=z0.dtype, device=z0.device).expand_as(z0)
    inside = (z0 + kappa * rho <= upper) & (z0 - kappa * rho >= lower)
    mid = 0.5 * (lower + upper)
    h = (upper - lower) / (2 * kappa) if kappa > 0 else torch.full_like(z0, math.inf)

    def seg(p0, p1, d0, d1):  # nearest point of the segment p + s (d), s in [0, 1]
        v0, v1 = d0 - p0, d1 - p1
        s = (((z0 - p0) * v0 + (rho - p1) * v1) / (v0 * v0 + v1 * v1).clamp_min(1e-300)).clamp(0, 1)
        return p0 + s * v0, p1 + s * v1

    cands = [(z0.clamp(min=lower, max=upper), torch.zeros_like(rho))]  # base edge rho = 0
    if kappa > 0:
        cands.append(seg(upper, torch.zeros_like(rho), mid, h))
        cands.append(seg(lower, torch.zeros_like(rho), mid, h))
    else:  # κ = 0: a slab in z0, rho free
        cands = [(z0.clamp(min=lower, max=upper), rho)]
    best0, best1 = cands[0]
    bestd = (best0 - z0) ** 2 + (best1 - rho) ** 2
    for a, b in cands[1:]:
        d = (a - z0) ** 2 + (b - rho) ** 2
        better = d < bestd
        best0, best1, bestd = (
            torch.where(better, a, best0),
            torch.where(better, b, best1),
            torch.where(better, d, bestd),
        )
    p0 = torch.where(inside, z0, best0)
    prho = torch.where(inside, rho, best1)
    scale = torch.where(rho > 0, prho / rho.clamp_min(1e-300), torch.zeros_like(rho))
    return p0, zw * scale.unsqueeze(-1)


@dataclass(frozen=True)
class RobustSLSResult:
    """SLS-ADMM result: controller ``u = K x + k`` with ``P(b <= u_t <= c) >= η`` row-wise (8.4)-(8.5).

    Attributes:
        K: ``(N*nu, N*nx)``; k: ``(N*nu,)``; d_u: ``(N*nu,)`` mean control plan (``Ψu``'s first column);
        Phi_u: ``(N*nu, N*nx)``; Phi_x: ``(N*nx, N*nx)``; mean_u, std_u: ``(N*nu,)`` predicted mean and
        standard deviation of each control; iterations; converged; primal_residual.
    """

    K: torch.Tensor
    k: torch.Tensor
    d_u: torch.Tensor
    Phi_u: torch.Tensor
    Phi_x: torch.Tensor
    mean_u: torch.Tensor
    std_u: torch.Tensor
    iterations: int
    converged: bool
    primal_residual: float


def sls_admm(
    A: torch.Tensor,
    B: torch.Tensor,
    Q: torch.Tensor,
    R: torch.Tensor,
    x_d: torch.Tensor,
    w_mean: torch.Tensor,
    w_std: torch.Tensor,
    u_min: float,
    u_max: float,
    eta: float = 0.8,
    horizon: int | None = None,
    rho: float = 1.0,
    max_iter: int = 2000,
    tol: float = 1e-7,
) -> RobustSLSResult:
    """Robust SLS with control-bound chance constraints (Section 8.2) solved by ADMM (SLS-ADMM).

    Decision variable ``Ψu = [d̄_u, Φu]`` ``(N*nu, 1 + N*nx)`` (the thesis's ``[d_u' Φu']'`` read as
    a horizontal stack so that ``u = Ψu v`` with ``v = [1; w - μ_w]``); ``Ψx = [Sx μ_w, Sx] + Su Ψu``.
    Expected cost ``E ||Ψx v - x_d||^2_Q + ||Ψu v||^2_R`` with ``Σ_v = blkdiag(0, Σ_w)``, constraints:
    each row ``Ψu^i`` satisfies (8.4) and (8.5), ``b <= μ_v'Ψu^i ± Ψ^{-1}(η) ||Σ_v^{1/2} Ψu^i|| <= c``,
    and ``Φu`` is lower block triangular. ADMM on the scaled copy ``Z = Ψu D``, ``D = Σ_v^{1/2}`` with
    ``D_00 = 1``: the ``Ψu``-update is, column by column, the trailing-block solve of
    :func:`solve_block_columns` with ``H + ρ/2 I`` (the same structure as (A.22)); the ``Z``-update is
    the row-wise projection :func:`project_chance_box`.

    Args:
        A, B: dynamics (``(*, nx, nx)`` with ``horizon=N`` or time-varying ``(N-1, ...)``), unbatched.
        Q: ``(N*nx, N*nx)`` PSD; R: ``(N*nu, N*nu)`` PD; x_d: ``(N, nx)``.
        w_mean: ``(N*nx,)`` mean of ``w`` (its first block is the mean initial state);
        w_std: ``(N*nx,)`` positive standard deviations of ``w`` (diagonal ``Σ_w``).
        u_min, u_max: control bounds; eta: safety probability in ``[0.5, 1)``.
        rho, max_iter, tol: ADMM settings (stop when primal and dual residuals ``< tol`` relative).

    Returns:
        :class:`RobustSLSResult`.
    """
    At, Bt, N = stacked_dynamics(A, B, horizon)
    if At.ndim != 3:
        raise ValueError("sls_admm takes unbatched dynamics")
    nx, nu = Bt.shape[-2], Bt.shape[-1]
    check_stack("Q", Q, N * nx)
    check_stack("R", R, N * nu)
    check_psd("Q", Q)
    check_psd("R", R, strict=True)
    check_tensor("w_mean", w_mean, 1)
    check_tensor("w_std", w_std, 1)
    if w_mean.shape != (N * nx,) or w_std.shape != (N * nx,):
        raise ValueError(f"w_mean and w_std must have shape ({N * nx},)")
    if (w_std <= 0).any():
        raise ValueError("w_std must be positive (diagonal Σ_w)")
    if not (0.5 <= eta < 1.0):
        raise ValueError(f"eta must be in [0.5, 1), got {eta}")
    if not u_min < u_max:
        raise ValueError(f"u_min must be < u_max, got {u_min}, {u_max}")
    kappa = float(torch.distributions.Normal(0.0, 1.0).icdf(torch.tensor(eta, dtype=torch.float64)))
    Sx, Su = stacked_transfer_matrices(At, Bt)
    xd = x_d.reshape(-1)
    SuT_Q = Su.T @ Q
    H = SuT_Q @ Su + R
    eye = torch.eye(N * nu, dtype=H.dtype, device=H.device)
    U = trailing_cholesky(H + 0.5 * rho * eye, "Su'Q Su + R + ρ/2 I")
    # linear terms g_j of each column: mean column  Su'Q (x_d - Sx μ_w); noise columns  -Su'Q Sx[:, j]
    g = torch.cat([(SuT_Q @ (xd - Sx @ w_mean)).unsqueeze(-1), -(SuT_Q @ Sx)], dim=-1)  # (N*nu, 1+N*nx)
    Dg = torch.cat([w_std.new_ones(1), w_std])  # diag of D = Σ_v^{1/2} with the mean column scaled by 1
    col_starts = torch.cat([torch.zeros(1, dtype=torch.long), torch.arange(N * nx) // nx])
    Z = torch.zeros_like(g)
    Lam = torch.zeros_like(g)
    converged, r_norm, iterations = False, math.inf, 0
    for it in range(1, max_iter + 1):
        iterations = it
        # Ψ-update: per column j, (H + ρ/2 I) ψ = g_j + ρ/2 (Z_j - Λ_j)/D_j on the allowed rows
        Psi = solve_block_columns(U, g + 0.5 * rho * (Z - Lam) / Dg, nu, col_starts)
        PD = Psi * Dg
        Z_old = Z
        z0, zw = project_chance_box(PD[:, 0] + Lam[:, 0], PD[:, 1:] + Lam[:, 1:], u_min, u_max, kappa)
        Z = torch.cat([z0.unsqueeze(-1), zw], dim=-1)
        Lam = Lam + PD - Z
        r_norm = float((PD - Z).norm())
        s_norm = float(rho * (Z - Z_old).norm())
        scale = max(1.0, float(PD.norm()), float(Z.norm()))
        if r_norm <= tol * scale and s_norm <= tol * scale:
            converged = True
            break
    # feasible controller from the projected copy Z (rows satisfy (8.4)-(8.5) exactly)
    Psi = Z / Dg
    d_u = Psi[:, 0]
    Phi_u = Psi[:, 1:] * block_lower_mask(N, N, nu, nx, dtype=Psi.dtype)
    Phi_x = Sx + Su @ Phi_u
    K = feedback_from_responses(Phi_x, Phi_u)
    d_x = Su @ d_u + Sx @ w_mean  # mean state plan
    k = d_u - K @ d_x  # u = K (x - d̄_x) + d̄_u
    std_u = (Phi_u * w_std).norm(dim=-1)
    return RobustSLSResult(
        K=K, k=k, d_u=d_u, Phi_u=Phi_u, Phi_x=Phi_x, mean_u=d_u, std_u=std_u, iterations=iterations,
        converged=converged, primal_residual=r_norm,
    )  # fmt: skip


@dataclass(frozen=True)
class LQTADMMResult:
    """LQT-ADMM result: affine feedback ``u_t = K_t x_t + k_t``, ``K (T, nu, nx)``, ``k (T, nu)``.

    Only the nominal controls ``u`` ``(T, nu)`` (from the mean initial state) satisfy the bounds.
    """

    K: torch.Tensor
    k: torch.Tensor
    u: torch.Tensor
    iterations: int
    converged: bool


def lqt_admm(
    A: torch.Tensor,
    B: torch.Tensor,
    Q: torch.Tensor,
    R: torch.Tensor,
    x_d: torch.Tensor,
    x0: torch.Tensor,
    u_min: float,
    u_max: float,
    horizon: int,
    rho: float = 1.0,
    max_iter: int = 2000,
    tol: float = 1e-7,
) -> LQTADMMResult:
    """Non-robust LQT-ADMM baseline (Section 8.2): ``b <= u_t <= c`` on the nominal trajectory only.

    ADMM with the split ``u = z``, ``z`` in the box: the ``u``-update is an LQT with control cost
    ``||u||^2_R + ρ/2 ||u - (z - λ)||^2`` solved by the Riccati recursion
    (:func:`anticipatory.control.lqt.riccati_lqt` with ``R' = R + ρ/2 I`` and ``u_d' = R'^{-1} ρ/2 (z - λ)``); the
    gains of the last update give the feedback controller, which only knows the nominal constraint.

    Args:
        A: ``(nx, nx)``; B: ``(nx, nu)``; Q: ``(T, nx, nx)`` blocks of ``x_1..x_T``; R: ``(T, nu, nu)``;
        x_d: ``(T, nx)``; x0: ``(nx,)`` nominal initial state; horizon: ``T`` (number of controls).

    Returns:
        :class:`LQTADMMResult`.
    """
    for name, t in (("A", A), ("B", B), ("Q", Q), ("R", R), ("x_d", x_d), ("x0", x0)):
        check_tensor(name, t)  # a NaN x0 would otherwise surface as "u_d contains NaN" at iteration 2
    check_same_dtype(A=A, B=B, Q=Q, R=R, x_d=x_d, x0=x0)
    if not (isinstance(horizon, int) and horizon >= 1):
        raise ValueError(f"horizon must be a positive int, got {horizon!r}")
    nx, nu = B.shape[-2], B.shape[-1]
    T = horizon
    for name, t, shape in (("A", A, (nx, nx)), ("Q", Q, (T, nx, nx)), ("R", R, (T, nu, nu)), ("x_d", x_d, (T, nx)),
                           ("x0", x0, (nx,))):  # fmt: skip
        if tuple(t.shape) != shape:
            raise ValueError(f"{name} must have shape {shape}, got {tuple(t.shape)}")
    if not (math.isfinite(u_min) and math.isfinite(u_max) and u_min < u_max):
        raise ValueError(f"u_min must be < u_max (both finite), got {u_min}, {u_max}")
    eye = torch.eye(nu, dtype=R.dtype, device=R.device)
    Rp = R + 0.5 * rho * eye
    z = x0.new_zeros(T, nu)
    lam = x0.new_zeros(T, nu)
    converged, it = False, 0
    for it in range(1, max_iter + 1):
        ud = torch.linalg.solve(Rp, 0.5 * rho * (z - lam).unsqueeze(-1)).squeeze(-1)
        ric = riccati_lqt(A, B, Q, Rp, x_d, ud, horizon=T, validate=(it == 1))
        _, u = ric.rollout(A, B, x0, horizon=T)
        z_old = z
        z = (u + lam).clamp(u_min, u_max)
        lam = lam + u - z
        scale = max(1.0, float(u.norm()))
        if float((u - z).norm()) <= tol * scale and float(rho * (z - z_old).norm()) <= tol * scale:
            converged = True
            break
    return LQTADMMResult(K=ric.K, k=ric.k, u=u, iterations=it, converged=converged)
