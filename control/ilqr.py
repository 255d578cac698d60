"""Iterative LQR by dynamic programming, returning the local feedback controller of Eq. (6.3).

Problem (Eqs. 6.1–6.2), batched over independent problems ``*B``::

    min_u  c_T(x_T) + Σ_{t=0}^{T-1} c_t(x_t, u_t)    s.t.  x_{t+1} = f(x_t, u_t),  x_0 given.

Each iteration linearises the dynamics (``A_t = ∂f/∂x``, ``B_t = ∂f/∂u``) and takes a second-order
expansion of the costs along the nominal trajectory, all with ``torch.func`` (``jacrev`` /
``hessian``, vmapped over time and problems), runs the Riccati-like backward pass (second-order
dynamics terms dropped: iLQR, not DDP) and a backtracking forward pass

    u_t = û_t + K_t (x_t - x̂_t) + α k_t,                                          Eq. (6.3)

accepting the first ``α ∈ {1, ½, ¼, …}`` whose actual decrease is at least ``armijo`` times the
predicted one. ``Q_uu`` gets a Levenberg term ``μ I``; ``μ`` grows when ``Q_uu + μ I`` is not
positive definite or the line search fails, and shrinks after a successful step.

The returned ``K``, ``k`` come from a backward pass around the returned nominal ``(x, u)``, so
``u_t + K_t (x - x_t) + k_t`` is the local feedback law at the solution (``k ≈ 0`` once converged).

Counting: ``n_f`` counts objective evaluations (one rollout of ``T`` dynamics steps plus the costs),
``n_j`` derivative evaluations (one set of ``A_t, B_t`` and cost derivatives along a trajectory).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch.func import hessian, jacrev, vmap

__all__ = ["ILQRResult", "ilqr", "rollout", "trajectory_cost"]

Dynamics = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
RunningCost = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]
TerminalCost = Callable[[torch.Tensor], torch.Tensor]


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
    """

    x: torch.Tensor
    u: torch.Tensor
    K: torch.Tensor
    k: torch.Tensor
    cost: torch.Tensor
    converged: torch.Tensor
    iterations: int
    n_f: torch.Tensor
    n_j: torch.Tensor
    history: list[dict[str, torch.Tensor]] = field(default_factory=list)


def rollout(dynamics: Dynamics, x0: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Open-loop rollout ``x_{t+1} = f(x_t, u_t)``.

    Args:
        dynamics: ``f(x (..., n), u (..., m)) -> (..., n)``.
        x0: ``(*B, n)``; u: ``(*B, T, m)``.

    Returns:
        ``(*B, T+1, n)``.
    """
    xs = [x0]
    for t in range(u.shape[-2]):
        xs.append(dynamics(xs[-1], u[..., t, :]))
    return torch.stack(xs, dim=-2)


def trajectory_cost(
    running_cost: RunningCost, terminal_cost: TerminalCost, x: torch.Tensor, u: torch.Tensor
) -> torch.Tensor:
    """``c_T(x_T) + Σ_t c_t(x_t, u_t)`` of Eq. (6.1).

    Args:
        running_cost: ``c(x (..., n), u (..., m), t (...) long) -> (...)``.
        terminal_cost: ``c_T(x (..., n)) -> (...)``.
        x: ``(*B, T+1, n)``; u: ``(*B, T, m)``.

    Returns:
        ``(*B,)``.
    """
    T = u.shape[-2]
    t = torch.arange(T, device=u.device).expand(u.shape[:-1])  # (*B, T)
    return running_cost(x[..., :-1, :], u, t).sum(-1) + terminal_cost(x[..., -1, :])


def _check_inputs(x0: torch.Tensor, u_init: torch.Tensor) -> None:
    for name, v in (("x0", x0), ("u_init", u_init)):
        if not isinstance(v, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(v).__name__}")
        if not v.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got {v.dtype}")
        if not bool(torch.isfinite(v).all()):
            raise ValueError(f"{name} must be finite (no NaN/inf)")
    if x0.ndim < 1:
        raise ValueError(f"x0 must have shape (*B, n), got {tuple(x0.shape)}")
    if u_init.ndim < 2 or u_init.shape[-2] < 1:
        raise ValueError(f"u_init must have shape (*B, T, m) with T >= 1, got {tuple(u_init.shape)}")
    if u_init.shape[:-2] != x0.shape[:-1]:
        raise ValueError(
            f"x0 (*B, n) and u_init (*B, T, m) must share the batch shape *B, got "
            f"{tuple(x0.shape[:-1])} and {tuple(u_init.shape[:-2])}"
        )
    if x0.dtype != u_init.dtype or x0.device != u_init.device:
        raise ValueError("x0 and u_init must have the same dtype and device")


def ilqr(
    dynamics: Dynamics,
    running_cost: RunningCost,
    terminal_cost: TerminalCost,
    x0: torch.Tensor,
    u_init: torch.Tensor,
    max_iter: int = 100,
    tol: float = 1e-6,
    rtol: float = 1e-8,
    mu_init: float = 1e-6,
    mu_min: float = 1e-9,
    mu_max: float = 1e10,
    mu_factor: float = 10.0,
    armijo: float = 1e-4,
    max_line_search: int = 12,
    terminal_vmap: bool = True,
) -> ILQRResult:
    """Solve Eqs. (6.1)–(6.2) with iLQR and return the feedback controller of Eq. (6.3).

    Args:
        dynamics: discrete dynamics ``f(x (..., n), u (..., m)) -> (..., n)``; must work on any
            leading batch shape (it is vmapped for the Jacobians).
        running_cost: ``c_t(x (..., n), u (..., m), t (...) long) -> (...)``.
        terminal_cost: ``c_T(x (..., n)) -> (...)``.
        x0: initial states ``(*B, n)``.
        u_init: initial control guess ``(*B, T, m)``.
        max_iter: maximum outer iterations.
        tol: converged when the predicted decrease ``-(kᵀQ_u + ½ kᵀQ_uu k)`` summed over time is
            below ``tol``, ...
        rtol: ... or an accepted step decreased the cost by less than ``rtol · |cost|``.
        mu_init, mu_min, mu_max, mu_factor: Levenberg regularisation ``Q_uu + μ I`` and its
            multiplicative update; reaching ``mu_max`` stops that problem (not converged).
        armijo: minimum ratio of actual to predicted decrease in the line search.
        max_line_search: backtracking steps (``α = 2^{-i}``) before the step counts as failed.
        terminal_vmap: compute the terminal-cost derivatives with ``vmap`` over problems; set
            ``False`` when ``terminal_cost`` has data-dependent Python control flow (e.g. input
            validation in a kinematics library), then they are computed per problem in a loop.

    Returns:
        :class:`ILQRResult`.
    """
    _check_inputs(x0, u_init)
    for name, v in (("max_iter", max_iter), ("max_line_search", max_line_search)):
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    for name, v in (("tol", tol), ("rtol", rtol), ("mu_min", mu_min), ("armijo", armijo)):
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{name} must be a non-negative finite float, got {v!r}")
    if not (mu_min <= mu_init <= mu_max):
        raise ValueError(f"need mu_min <= mu_init <= mu_max, got {mu_min}, {mu_init}, {mu_max}")
    if not mu_factor > 1:
        raise ValueError(f"mu_factor must be > 1, got {mu_factor!r}")
    batch = x0.shape[:-1]
    n, (T, m) = x0.shape[-1], u_init.shape[-2:]
    res = _solve(
        dynamics,
        running_cost,
        terminal_cost,
        x0.reshape(-1, n),
        u_init.reshape(-1, T, m),
        max_iter,
        tol,
        rtol,
        mu_init,
        mu_min,
        mu_max,
        mu_factor,
        armijo,
        max_line_search,
        terminal_vmap,
    )
    res.x = res.x.reshape(*batch, T + 1, n)
    res.u = res.u.reshape(*batch, T, m)
    res.K = res.K.reshape(*batch, T, m, n)
    res.k = res.k.reshape(*batch, T, m)
    for name in ("cost", "converged", "n_f", "n_j"):
        setattr(res, name, getattr(res, name).reshape(batch))
    res.history = [{key: v.reshape(batch) for key, v in h.items()} for h in res.history]
    return res


def _derivatives(dynamics, running_cost, terminal_cost, x, u, terminal_vmap):
    """A (N,T,n,n), B (N,T,n,m), cost gradients/Hessians along the trajectory x (N,T+1,n), u (N,T,m)."""
    N, T, m = u.shape
    n = x.shape[-1]
    xs = x[:, :-1].reshape(N * T, n)  # (NT, n)
    us = u.reshape(N * T, m)  # (NT, m)
    ts = torch.arange(T, device=u.device).repeat(N)  # (NT,)
    A, B = vmap(jacrev(dynamics, argnums=(0, 1)))(xs, us)  # (NT, n, n), (NT, n, m)

    def lz(z, t):  # running cost of z = [x; u] (n+m,)
        return running_cost(z[:n], z[n:], t)

    zs = torch.cat([xs, us], dim=-1)  # (NT, n+m)
    lz_grad = vmap(jacrev(lz))(zs, ts)  # (NT, n+m)
    lz_hess = vmap(hessian(lz))(zs, ts)  # (NT, n+m, n+m)
    xT = x[:, -1]  # (N, n)
    if terminal_vmap:
        vT = vmap(jacrev(terminal_cost))(xT)  # (N, n)
        VT = vmap(hessian(terminal_cost))(xT)  # (N, n, n)
    else:
        vT = torch.stack([jacrev(terminal_cost)(xi) for xi in xT])
        VT = torch.stack([hessian(terminal_cost)(xi) for xi in xT])
    return (
        A.reshape(N, T, n, n),
        B.reshape(N, T, n, m),
        lz_grad.reshape(N, T, n + m),
        lz_hess.reshape(N, T, n + m, n + m),
        vT,
        VT,
    )


def _backward(A, B, lg, lH, vT, VT, mu):
    """Riccati-like backward pass. Returns K (N,T,m,n), k (N,T,m), dV1, dV2 (N,), ok (N,) bool.

    Written in homogeneous coordinates ẑ = [δx; 1; δu] to keep the per-step op count low: with
    F̂_t = [[A_t, 0, B_t], [0, 1, 0]] and V̂ = [[V_xx, V_x], [V_xᵀ, 0]], the Q-function is
    Q̂ = l̂_t + F̂_tᵀ V̂ F̂_t, whose blocks are Q_xx, Q_x, Q_ux, Q_u, Q_uu.
    """
    N, T, n, m = B.shape
    dt, dev = B.dtype, B.device
    eye = torch.eye(m, dtype=dt, device=dev)
    # F̂ (N, T, n+1, n+1+m)
    Fh = B.new_zeros(N, T, n + 1, n + 1 + m)
    Fh[..., :n, :n] = A
    Fh[..., :n, n + 1 :] = B
    Fh[..., n, n] = 1.0
    FhT = Fh.transpose(-1, -2)
    # l̂ (N, T, n+1+m, n+1+m) in the order [x, 1, u]
    lh = B.new_zeros(N, T, n + 1 + m, n + 1 + m)
    lh[..., :n, :n] = lH[..., :n, :n]
    lh[..., :n, n + 1 :] = lH[..., :n, n:]
    lh[..., n + 1 :, :n] = lH[..., n:, :n]
    lh[..., n + 1 :, n + 1 :] = lH[..., n:, n:]
    lh[..., :n, n] = lg[..., :n]
    lh[..., n, :n] = lg[..., :n]
    lh[..., n + 1 :, n] = lg[..., n:]
    lh[..., n, n + 1 :] = lg[..., n:]
    ok = torch.ones(N, dtype=torch.bool, device=dev)
    Vh = B.new_zeros(N, n + 1, n + 1)
    Vh[:, :n, :n], Vh[:, :n, n], Vh[:, n, :n] = VT, vT, vT
    mu_eye = mu[:, None, None] * eye  # Levenberg term μ I
    sols, Qus, Quus = [], [], []
    for t in range(T - 1, -1, -1):
        Qh = lh[:, t] + FhT[:, t] @ Vh @ Fh[:, t]  # (N, n+1+m, n+1+m)
        rhs = Qh[:, n + 1 :, : n + 1]  # [Q_ux | Q_u] (N, m, n+1)
        Quu = Qh[:, n + 1 :, n + 1 :]  # (N, m, m)
        L, info = torch.linalg.cholesky_ex(Quu + mu_eye)
        ok &= info == 0
        L = torch.where((info == 0)[:, None, None], L, eye)
        sol = -torch.cholesky_solve(rhs, L)  # [K | k] (N, m, n+1); solve, never invert
        Kt = sol[..., :n]  # (N, m, n)
        W = Quu @ sol + rhs  # [Q_uu K + Q_ux | Q_uu k + Q_u]
        # [V_xx | V_x] = [Q_xx | Q_x] + Kᵀ W + Q_uxᵀ [K | k]
        top = Qh[:, :n, : n + 1] + Kt.transpose(-1, -2) @ W + rhs[..., :n].transpose(-1, -2) @ sol  # (N, n, n+1)
        Vxx = top[..., :n]
        Vh = torch.cat([torch.cat([0.5 * (Vxx + Vxx.transpose(-1, -2)), top[..., n:]], -1),
                        torch.cat([top[..., n:].transpose(-1, -2), Vh[:, n:, n:]], -1)], -2)  # fmt: skip
        sols.append(sol)
        Qus.append(rhs[..., n])
        Quus.append(Quu)
    sol = torch.stack(sols[::-1], 1)  # (N, T, m, n+1)
    K, k = sol[..., :n], sol[..., n]
    Qu, Quu = torch.stack(Qus[::-1], 1), torch.stack(Quus[::-1], 1)  # (N, T, m), (N, T, m, m)
    dV1 = (k * Qu).sum((-1, -2))
    dV2 = 0.5 * (k.unsqueeze(-2) @ Quu @ k.unsqueeze(-1)).squeeze(-1).squeeze(-1).sum(-1)
    return K, k, dV1, dV2, ok


def _forward(dynamics, x, u, K, k, alpha):
    """Closed-loop rollout of Eq. (6.3) with step ``alpha (N,)``: returns x_new (N,T+1,n), u_new (N,T,m)."""
    xs, us = [x[:, 0]], []
    ff = u + alpha[:, None, None] * k  # (N, T, m) û_t + α k_t
    for t in range(u.shape[1]):
        dx = xs[-1] - x[:, t]  # (N, n)
        ut = ff[:, t] + (K[:, t] @ dx.unsqueeze(-1)).squeeze(-1)  # (N, m)
        us.append(ut)
        xs.append(dynamics(xs[-1], ut))
    return torch.stack(xs, 1), torch.stack(us, 1)


def _solve(
    dynamics,
    running_cost,
    terminal_cost,
    x0,
    u,
    max_iter,
    tol,
    rtol,
    mu_init,
    mu_min,
    mu_max,
    mu_factor,
    armijo,
    max_line_search,
    terminal_vmap,
):
    N = x0.shape[0]
    dev = x0.device
    long0 = torch.zeros(N, dtype=torch.long, device=dev)
    n_f, n_j = long0.clone(), long0.clone()
    with torch.no_grad():
        x = rollout(dynamics, x0, u)
        J = trajectory_cost(running_cost, terminal_cost, x, u)
    n_f += 1
    if not bool(torch.isfinite(J).all()):
        raise ValueError("the cost of the initial guess is not finite; check x0, u_init and the callables")
    mu = torch.full((N,), mu_init, dtype=x0.dtype, device=dev)
    active = torch.ones(N, dtype=torch.bool, device=dev)
    converged = torch.zeros(N, dtype=torch.bool, device=dev)
    small_step = torch.zeros(N, dtype=torch.bool, device=dev)
    nan = torch.full((N,), math.nan, dtype=x0.dtype, device=dev)
    history = [{"cost": J.clone(), "mu": mu.clone(), "alpha": nan.clone()}]
    K = k = None
    iterations = 0
    mu_bump = max(mu_min, 1e-8)  # floor of an increased μ, so that μ = 0 can grow
    moved = active.clone()  # problems whose nominal changed since the last linearisation
    derivs = None
    for it in range(max_iter + 1):
        if bool(moved.any()):
            derivs = _derivatives(dynamics, running_cost, terminal_cost, x, u, terminal_vmap)
            n_j += moved.long()
        # Backward pass; raise μ where Q_uu + μI is not positive definite.
        while True:
            Kn, kn, dV1, dV2, ok = _backward(*derivs, mu)
            bad = active & ~ok
            if not bool(bad.any()):
                break
            mu = torch.where(bad, torch.clamp(mu * mu_factor, min=mu_bump), mu)
            dead = bad & (mu > mu_max)
            active &= ~dead
            mu = torch.clamp(mu, max=mu_max)
        # Gains around the current nominal (kept for problems that stopped earlier).
        K = Kn if K is None else torch.where(active[:, None, None, None], Kn, K)
        k = kn if k is None else torch.where(active[:, None, None], kn, k)
        expected = -(dV1 + dV2)  # predicted decrease of a full step
        newly = active & ((expected < tol) | small_step)
        converged |= newly
        active &= ~newly
        if not bool(active.any()) or it == max_iter:
            break
        iterations = it + 1
        # Backtracking line search on α, per problem.
        alpha = torch.ones(N, dtype=x0.dtype, device=dev)
        searching = active.clone()
        x_new, u_new, J_new = x.clone(), u.clone(), J.clone()
        accepted_alpha = nan.clone()
        for _ in range(max_line_search):
            with torch.no_grad():
                xc, uc = _forward(dynamics, x, u, Kn, kn, alpha)
                Jc = trajectory_cost(running_cost, terminal_cost, xc, uc)
            n_f += searching.long()
            pred = -(alpha * dV1 + alpha**2 * dV2)
            accept = searching & torch.isfinite(Jc) & (J - Jc >= armijo * pred) & (Jc < J)
            x_new = torch.where(accept[:, None, None], xc, x_new)
            u_new = torch.where(accept[:, None, None], uc, u_new)
            J_new = torch.where(accept, Jc, J_new)
            accepted_alpha = torch.where(accept, alpha, accepted_alpha)
            searching &= ~accept
            if not bool(searching.any()):
                break
            alpha = torch.where(searching, alpha * 0.5, alpha)
        took = active & ~searching
        moved = took
        small_step = took & ((J - J_new) <= rtol * J.abs())
        x, u = x_new, u_new
        J = torch.where(took, J_new, J)
        # Levenberg update: relax after success, stiffen after failure.
        mu = torch.where(took, torch.clamp(mu / mu_factor, min=mu_min), mu)
        failed = active & searching
        mu = torch.where(failed, torch.clamp(mu * mu_factor, min=mu_bump), mu)
        active &= ~(failed & (mu > mu_max))
        mu = torch.clamp(mu, max=mu_max)
        history.append({"cost": J.clone(), "mu": mu.clone(), "alpha": accepted_alpha})
    return ILQRResult(
        x=x,
        u=u,
        K=K,
        k=k,
        cost=J,
        converged=converged,
        iterations=iterations,
        n_f=n_f,
        n_j=n_j,
        history=history,
    )
