"""Differentiating nonlinear optimal-control solutions: iLQR/DDP and SPG/ALSPG shooting.

The solvers (:func:`anticipatory.control.ilqr.ilqr`, :func:`anticipatory.control.shooting.solve_shooting`) return a
numerical
solution. This module re-attaches gradients to it by differentiating the *optimality conditions*
at the solution (implicit function theorem), through a custom :class:`torch.autograd.Function`:
the solver itself is never differentiated, so its iterations, line searches and ``no_grad``
rollouts do not matter, and memory does not grow with the number of iterations.

Differentiable inputs are ``x0`` and every tensor listed in ``params``: the tensors that the
callables (dynamics, costs, constraint functions) close over — references, via-points, cost
weights, model parameters, obstacle positions. Gradients reach them through ``x`` and ``u`` of
the returned :class:`DifferentiableSolution` (``x`` is recomputed by a differentiable rollout of
``u``).

Modes (:class:`GradMode`)
-------------------------
``"implicit"`` (default)
    The exact KKT conditions of the OCP. With ``L = Σ c_t(x_t, u_t) + c_T(x_T) + Σ λ_{t+1}ᵀ
    (f(x_t, u_t) − x_{t+1})`` the KKT matrix is ``[[∇²_zz L, Jᵀ], [J, 0]]``, whose Hessian blocks
    ``∇²_zz (c_t + λ_{t+1}ᵀ f)`` contain the second-order dynamics terms ``λᵀ∇²f`` (computed as
    ``torch.func`` Hessians of ``λᵀ f``: vector-Hessian products). The backward pass solves one
    linear-quadratic problem with this matrix — a Riccati recursion for iLQR (stage-wise costs,
    ``O(T)``), a dense KKT solve in the controls for shooting (general costs and constraints) —
    and maps its solution to the inputs with one double-backward pass.
``"lqr"`` (approximate, documented only for comparison)
    The same, with ``λᵀ∇²f`` dropped from the KKT matrix: the LQR-at-the-fixed-point gradient of
    differentiable-MPC work (Amos et al., 2018). Exact for linear dynamics; on nonlinear ones it is
    biased (measured in ``tests/control/test_implicit.py`` on the damped pendulum).
``"unroll"``
    Backpropagation through a re-run of the solver's iterations from the initial guess (iLQR:
    Gauss–Newton Riccati steps with the solver's backtracking rule, the step sizes chosen on
    detached values; shooting: projected-gradient steps with spectral step lengths, SPG problems
    only). Use it where the implicit assumptions fail (not converged, degenerate active set); its
    gradient is that of the truncated iteration, not of the optimum.

Assumptions of ``"implicit"`` (stated where they matter)
---------------------------------------------------------
* The solution is a converged strict local minimum: the stationarity residual is small and the
  reduced Hessian is positive definite (second-order sufficient condition). The residual is
  returned (``stationarity``); a non-PD reduced Hessian raises ``ValueError``.
* ALSPG: strict complementarity. The active set is read from the multipliers (``|λ| > active_tol``)
  and held fixed; active constraints become equalities. Separable sets (``Bounds``, ``BoxInside``,
  ``ZeroSet`` …, attribute ``separable``) are handled per component; for other sets each point's
  active constraint is ``n̂ᵀ g(x, u) = const`` with the outward normal ``n̂ = λ/‖λ‖``, exact for
  flat faces (polytopes, slabs, rectangle sides) and without the set-curvature term on curved
  boundaries (balls, quadric shells). Set parameters themselves are constants (projections store
  detached tensors); put a differentiable quantity into the constraint function instead (e.g.
  ``g(x, u) = p(x) − c`` with an obstacle centre ``c`` in ``params``). Theorem-1 constraints
  ``max(0, g) = 0`` have no derivative at the kink: write them as ``Constraint(g, Bounds(upper=0))``.
* Control bounds of shooting (``control_set``) must be separable; components at a bound with an
  outward gradient are fixed (zero derivative).

Differentiability of the controllers of :mod:`control`
------------------------------------------------------
============================  ==========================================  =========================
controller                    differentiable inputs                       how
============================  ==========================================  =========================
``batch_lqt``/``riccati_lqt``  A, B, x0, x_d, u_d, Q, R                   autograd (closed form)
``esls``                      A, B, Q, R, x_d, u_d, q, r                  autograd (closed form)
``isls`` (``QuadraticCost``)  x0, Q, q, R, r, tensors in ``f``            autograd through iterates
``ilqr``                      x0, ``params`` (closures)                   :func:`ilqr_differentiable`
``solve_shooting``            x0, ``params`` (closures)                   :func:`shooting_differentiable`
============================  ==========================================  =========================
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor
from torch.func import hessian, jacrev, vmap

from anticipatory.control.ilqr import ilqr as _ilqr
from anticipatory.control.ilqr import rollout as _ilqr_rollout
from anticipatory.control.ilqr import trajectory_cost as _trajectory_cost
from anticipatory.control.options import Option
from anticipatory.control.projections import Projection
from anticipatory.control.shooting import TrajectoryConstraint, linearize, solve_shooting
from anticipatory.control.shooting import rollout as _shooting_rollout

__all__ = [
    "GradMode",
    "DifferentiableSolution",
    "ilqr_differentiable",
    "ilqr_implicit",
    "shooting_differentiable",
    "shooting_implicit",
    "lq_adjoint",
]

Dynamics = Callable[[Tensor, Tensor], Tensor]
RunningCost = Callable[[Tensor, Tensor, Tensor], Tensor]
TerminalCost = Callable[[Tensor], Tensor]


class GradMode(Option):
    """How gradients reach the inputs of a nonlinear OCP solution (see the module docstring)."""

    __option__ = "mode"

    IMPLICIT = "implicit"
    LQR = "lqr"
    UNROLL = "unroll"


@dataclass
class DifferentiableSolution:
    """A solution whose ``x``, ``u`` carry gradients to ``x0`` and ``params``.

    Attributes:
        x: states, graph-connected; iLQR ``(*B, T+1, n)`` (``x_0`` first), shooting ``(*B, T, dx)``
            (``x_1 … x_T``, as :class:`~anticipatory.control.shooting.ShootingResult`).
        u: controls ``(*B, T, m)``, graph-connected.
        K, k: the solver's feedback gains (iLQR, detached; ``None`` for shooting).
        converged: ``(*B,)`` bool, from the solver.
        stationarity: ``(*B,)`` max-norm of the KKT stationarity residual at the solution (the
            implicit gradient is exact only when it is ≈ 0); NaN for ``"unroll"``.
        mode: the :class:`GradMode` used.
        solution: the solver's own result (:class:`~anticipatory.control.ilqr.ILQRResult` or
            :class:`~anticipatory.control.shooting.ShootingResult`).
    """

    x: Tensor
    u: Tensor
    K: Tensor | None
    k: Tensor | None
    converged: Tensor
    stationarity: Tensor
    mode: GradMode
    solution: Any


def _check_params(params: Sequence[Tensor]) -> tuple[Tensor, ...]:
    if isinstance(params, Tensor):
        params = (params,)
    out = tuple(params)
    for i, p in enumerate(out):
        if not isinstance(p, Tensor):
            raise TypeError(f"params[{i}] must be a torch.Tensor, got {type(p).__name__}")
        if not p.is_floating_point():
            raise TypeError(f"params[{i}] must be floating point, got {p.dtype}")
    return out


def _grads(S: Tensor, inputs: Sequence[Tensor]) -> list[Tensor]:
    """∂S/∂inputs for the inputs that need a gradient (zeros where S does not depend on them)."""
    need = [i for i, t in enumerate(inputs) if t.requires_grad]
    out = [torch.zeros_like(t) for t in inputs]
    if need and S.requires_grad:
        g = torch.autograd.grad(S, [inputs[i] for i in need], allow_unused=True)
        for i, gi in zip(need, g):
            if gi is not None:
                out[i] = gi
    return out


# ============================================================================ LQ adjoint
def lq_adjoint(
    A: Tensor, B: Tensor, H: Tensor, HT: Tensor, gx: Tensor, gu: Tensor, name: str = "KKT"
) -> tuple[Tensor, Tensor, Tensor]:
    """Solve the equality-constrained LQ problem of a KKT system by a Riccati recursion.

    ``min_δ ½ Σ_t δz_tᵀ H_t δz_t + ½ δx_Tᵀ H_T δx_T − Σ_t (g_{x,t}ᵀ δx_t + g_{u,t}ᵀ δu_t)``
    s.t. ``δx_{t+1} = A_t δx_t + B_t δu_t``, ``δx_0 = 0``, with ``δz_t = [δx_t; δu_t]``.
    Its stationarity conditions are ``[[H, Jᵀ], [J, 0]] [δz; ν] = [g; 0]`` (``H`` block diagonal in
    time, ``J`` the linearised dynamics), i.e. one solve with the OCP's KKT matrix.

    Args:
        A: ``(N, T, n, n)``; B: ``(N, T, n, m)``; H: ``(N, T, n+m, n+m)``; HT: ``(N, n, n)``;
        gx: ``(N, T+1, n)`` (t = 0 … T); gu: ``(N, T, m)``.

    Returns:
        ``dx (N, T+1, n)`` (``dx_0 = 0``), ``du (N, T, m)``, ``nu (N, T+1, n)``: the multipliers,
        ``ν_0`` of ``δx_0 = 0`` and ``ν_{t+1}`` of step t's dynamics (``ν_t = V_t δx_t + v_t``).
    """
    N, T, n, m = B.shape
    V, v = HT, -gx[:, T]  # value-to-go of the LQ problem: ½ δxᵀVδx + vᵀδx
    Ks, ks, Vs, vs = [], [], [V], [v]
    for t in range(T - 1, -1, -1):
        At, Bt, Ht = A[:, t], B[:, t], H[:, t]
        VA, VB = V @ At, V @ Bt
        Qxx = Ht[:, :n, :n] + At.transpose(-1, -2) @ VA
        Qux = Ht[:, n:, :n] + Bt.transpose(-1, -2) @ VA
        Quu = Ht[:, n:, n:] + Bt.transpose(-1, -2) @ VB
        qx = -gx[:, t] + (At.transpose(-1, -2) @ v.unsqueeze(-1)).squeeze(-1)
        qu = -gu[:, t] + (Bt.transpose(-1, -2) @ v.unsqueeze(-1)).squeeze(-1)
        L, info = torch.linalg.cholesky_ex(0.5 * (Quu + Quu.transpose(-1, -2)))
        if bool((info != 0).any()):
            raise ValueError(
                f"{name}: the reduced Hessian is not positive definite at step {t} (the solution is not a "
                "strict local minimum, or it has not converged); implicit differentiation is not valid here, "
                "use mode='unroll'"
            )
        sol = -torch.cholesky_solve(torch.cat([Qux, qu.unsqueeze(-1)], -1), L)  # [K | k] (N, m, n+1)
        Kt, kt = sol[..., :n], sol[..., n]
        V = Qxx + Qux.transpose(-1, -2) @ Kt
        V = 0.5 * (V + V.transpose(-1, -2))
        v = qx + (Qux.transpose(-1, -2) @ kt.unsqueeze(-1)).squeeze(-1)
        Ks.append(Kt)
        ks.append(kt)
        Vs.append(V)
        vs.append(v)
    Ks, ks, Vs, vs = Ks[::-1], ks[::-1], Vs[::-1], vs[::-1]  # index t = 0 … T (V, v), 0 … T−1 (K, k)
    dx = [gx.new_zeros(N, n)]
    du = []
    for t in range(T):
        dut = (Ks[t] @ dx[-1].unsqueeze(-1)).squeeze(-1) + ks[t]
        du.append(dut)
        dx.append((A[:, t] @ dx[-1].unsqueeze(-1)).squeeze(-1) + (B[:, t] @ dut.unsqueeze(-1)).squeeze(-1))
    dx_t = torch.stack(dx, 1)
    nu = torch.stack([(Vs[t] @ dx[t].unsqueeze(-1)).squeeze(-1) + vs[t] for t in range(T + 1)], 1)
    return dx_t, torch.stack(du, 1), nu


# ============================================================================ iLQR
def _ilqr_terms(dynamics, running_cost, terminal_cost, x, u, terminal_vmap):
    """Jacobians, cost gradients and the costates λ at the trajectory (N, T+1, n), (N, T, m)."""
    N, T, m = u.shape
    n = x.shape[-1]
    xs, us = x[:, :-1].reshape(N * T, n), u.reshape(N * T, m)
    ts = torch.arange(T, device=u.device).repeat(N)
    A, B = vmap(jacrev(dynamics, argnums=(0, 1)))(xs, us)
    A, B = A.reshape(N, T, n, n), B.reshape(N, T, n, m)
    gx, gu = vmap(jacrev(running_cost, argnums=(0, 1)))(xs, us, ts)
    gx, gu = gx.reshape(N, T, n), gu.reshape(N, T, m)
    if terminal_vmap:
        gT = vmap(jacrev(terminal_cost))(x[:, -1])
    else:
        gT = torch.stack([jacrev(terminal_cost)(xi) for xi in x[:, -1]])
    # Costates: λ_T = ∇c_T(x_T), λ_t = ∇_x c_t + A_tᵀ λ_{t+1} (t = T−1 … 1); λ_{t+1} multiplies step t.
    lam = [gT]
    for t in range(T - 1, 0, -1):
        lam.append(gx[:, t] + (A[:, t].transpose(-1, -2) @ lam[-1].unsqueeze(-1)).squeeze(-1))
    lam_next = torch.stack(lam[::-1], 1)  # (N, T, n): λ_{t+1}, t = 0 … T−1
    resid = gu + (B.transpose(-1, -2) @ lam_next.unsqueeze(-1)).squeeze(-1)  # ∇_u L (N, T, m)
    return A, B, lam_next, resid


def _ilqr_hessians(dynamics, running_cost, terminal_cost, x, u, lam_next, second_order, terminal_vmap):
    """H_t = ∇²_zz [c_t + λ_{t+1}ᵀ f] (N, T, n+m, n+m) and H_T = ∇²c_T (N, n, n)."""
    N, T, m = u.shape
    n = x.shape[-1]
    zs = torch.cat([x[:, :-1], u], -1).reshape(N * T, n + m)
    ts = torch.arange(T, device=u.device).repeat(N)
    ls = lam_next.reshape(N * T, n)

    def lag(z, t, lam):  # c_t(z) + λᵀ f(z): its Hessian holds the vector-Hessian product λᵀ∇²f
        val = running_cost(z[:n], z[n:], t)
        if second_order:
            val = val + (lam * dynamics(z[:n], z[n:])).sum()
        return val

    H = vmap(hessian(lag))(zs, ts, ls).reshape(N, T, n + m, n + m)
    if terminal_vmap:
        HT = vmap(hessian(terminal_cost))(x[:, -1])
    else:
        HT = torch.stack([hessian(terminal_cost)(xi) for xi in x[:, -1]])
    return 0.5 * (H + H.transpose(-1, -2)), 0.5 * (HT + HT.transpose(-1, -2))


class _ILQRImplicit(torch.autograd.Function):
    """Outputs ``(x*, u*)`` of a solved OCP; backward differentiates its KKT conditions."""

    @staticmethod
    def forward(ctx, spec: dict, x0: Tensor, *params: Tensor):  # type: ignore[override]
        ctx.spec = spec
        ctx.params = params
        ctx.x0 = x0
        return spec["x"].clone(), spec["u"].clone()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, x_bar: Tensor, u_bar: Tensor):  # type: ignore[override]
        sp = ctx.spec
        f, lt, lT = sp["dynamics"], sp["running_cost"], sp["terminal_cost"]
        x, u = sp["x"], sp["u"]
        N, T, m = u.shape
        n = x.shape[-1]
        x_bar = torch.zeros_like(x) if x_bar is None else x_bar
        u_bar = torch.zeros_like(u) if u_bar is None else u_bar
        A, B, lam_next = sp["A"], sp["B"], sp["lam_next"]
        H, HT = sp["H"], sp["HT"]
        dx, du, nu = lq_adjoint(A, B, H, HT, x_bar, u_bar, name="iLQR KKT")
        inputs = (ctx.x0, *ctx.params)
        with torch.enable_grad():
            x0r = ctx.x0.reshape(N, n)
            xl = x[:, :-1].detach().requires_grad_(True)
            ul = u.detach().requires_grad_(True)
            xT = x[:, -1].detach().requires_grad_(True)
            ts = torch.arange(T, device=u.device).expand(N, T)
            fx = f(xl, ul)  # (N, T, n)
            stage = lt(xl, ul, ts).sum() + (lam_next.detach() * fx).sum()
            gxl, gul = torch.autograd.grad(stage, (xl, ul), create_graph=True)
            gT = torch.autograd.grad(lT(xT).sum(), xT, create_graph=True)[0]
            # S = a_zᵀ ∇_z L + a_νᵀ h  (h: dynamics residuals and x_0 − x0(θ)); θ̄ = −∂S/∂θ.
            S = (
                (gxl * dx[:, :-1]).sum()
                + (gul * du).sum()
                + (gT * dx[:, -1]).sum()
                + (nu[:, 1:] * fx).sum()
                + (nu[:, 0] * x0r).sum()
            )
            grads = _grads(S, inputs)
        return (None, *[-g for g in grads])


def _ilqr_prepare(dynamics, running_cost, terminal_cost, x, u, mode, terminal_vmap):
    with torch.no_grad():
        A, B, lam_next, resid = _ilqr_terms(dynamics, running_cost, terminal_cost, x, u, terminal_vmap)
        H, HT = _ilqr_hessians(
            dynamics, running_cost, terminal_cost, x, u, lam_next, mode is GradMode.IMPLICIT, terminal_vmap
        )
    return {"A": A, "B": B, "lam_next": lam_next, "H": H, "HT": HT, "resid": resid}


def ilqr_implicit(
    dynamics: Dynamics,
    running_cost: RunningCost,
    terminal_cost: TerminalCost,
    x0: Tensor,
    x: Tensor,
    u: Tensor,
    params: Sequence[Tensor] = (),
    mode: GradMode | str = GradMode.IMPLICIT,
    terminal_vmap: bool = True,
) -> tuple[Tensor, Tensor, Tensor]:
    """Attach implicit gradients to a solved OCP ``(x, u)`` (e.g. from :func:`anticipatory.control.ilqr.ilqr`).

    Args:
        dynamics, running_cost, terminal_cost: as for :func:`anticipatory.control.ilqr.ilqr` (stage-wise costs;
            twice differentiable; ``torch.func``-transformable).
        x0: ``(*B, n)`` (may require grad).
        x: ``(*B, T+1, n)``, u: ``(*B, T, m)``: the solution (detached internally).
        params: tensors the callables close over that should receive gradients.
        mode: ``"implicit"`` (exact, with ``λᵀ∇²f``) or ``"lqr"`` (approximate, without it).

    Returns:
        ``x (*B, T+1, n)`` and ``u (*B, T, m)`` graph-connected to ``x0`` and ``params``, and the
        stationarity residual ``max_t ‖∇_{u_t} L‖_∞`` ``(*B,)``.
    """
    mode = GradMode.parse(mode)
    if mode is GradMode.UNROLL:
        raise ValueError("ilqr_implicit attaches implicit gradients; use ilqr_differentiable(mode='unroll')")
    params = _check_params(params)
    batch = x0.shape[:-1]
    n, (T, m) = x0.shape[-1], u.shape[-2:]
    xf = x.detach().reshape(-1, T + 1, n)
    uf = u.detach().reshape(-1, T, m)
    spec = _ilqr_prepare(dynamics, running_cost, terminal_cost, xf, uf, mode, terminal_vmap)
    spec.update(dynamics=dynamics, running_cost=running_cost, terminal_cost=terminal_cost, x=xf, u=uf)
    xo, uo = _ILQRImplicit.apply(spec, x0, *params)
    stat = spec["resid"].abs().amax((-1, -2)).reshape(batch)
    return xo.reshape(*batch, T + 1, n), uo.reshape(*batch, T, m), stat


def _ilqr_unroll(dynamics, running_cost, terminal_cost, x0, u_init, max_iter, tol, mu, max_line_search):
    """Differentiable Gauss–Newton iLQR iterations (step sizes chosen on detached values)."""
    N, T, m = u_init.shape
    n = x0.shape[-1]
    u = u_init
    x = _ilqr_rollout(dynamics, x0, u)
    J = _trajectory_cost(running_cost, terminal_cost, x, u)
    for _ in range(max_iter):
        xs, us = x[:, :-1].reshape(N * T, n), u.reshape(N * T, m)
        ts = torch.arange(T, device=u.device).repeat(N)
        A, B = vmap(jacrev(dynamics, argnums=(0, 1)))(xs, us)
        A, B = A.reshape(N, T, n, n), B.reshape(N, T, n, m)
        gx, gu = vmap(jacrev(running_cost, argnums=(0, 1)))(xs, us, ts)

        def lz(z, t):
            return running_cost(z[:n], z[n:], t)

        H = vmap(hessian(lz))(torch.cat([xs, us], -1), ts).reshape(N, T, n + m, n + m)
        H = H + mu * torch.block_diag(torch.zeros(n, n, dtype=u.dtype, device=u.device),
                                      torch.eye(m, dtype=u.dtype, device=u.device))  # fmt: skip
        gT = vmap(jacrev(terminal_cost))(x[:, -1])
        HT = vmap(hessian(terminal_cost))(x[:, -1])
        g_x = torch.cat([gx.reshape(N, T, n), gT.unsqueeze(1)], 1)
        # Newton/Gauss–Newton step of the LQ model: minimise ½δᵀHδ + gᵀδ, i.e. lq_adjoint with −g.
        dx, du, _ = lq_adjoint(A, B, H, HT, -g_x, -gu.reshape(N, T, m), name="iLQR unroll")
        accepted = False
        alpha = 1.0
        for _ls in range(max_line_search):
            with torch.no_grad():
                uc = u + alpha * du
                xc = _ilqr_rollout(dynamics, x0, uc)
                Jc = _trajectory_cost(running_cost, terminal_cost, xc, uc)
            if bool(torch.isfinite(Jc).all()) and bool((Jc <= J.detach()).all()):
                accepted = True
                break
            alpha *= 0.5
        if not accepted:
            break
        u = u + alpha * du
        x = _ilqr_rollout(dynamics, x0, u)
        J_new = _trajectory_cost(running_cost, terminal_cost, x, u)
        dec = float((J.detach() - J_new.detach()).max())
        J = J_new
        if dec <= tol:
            break
    return x, u


def ilqr_differentiable(
    dynamics: Dynamics,
    running_cost: RunningCost,
    terminal_cost: TerminalCost,
    x0: Tensor,
    u_init: Tensor,
    params: Sequence[Tensor] = (),
    mode: GradMode | str = GradMode.IMPLICIT,
    unroll_iters: int = 50,
    **ilqr_options: Any,
) -> DifferentiableSolution:
    """Solve with :func:`anticipatory.control.ilqr.ilqr` and return a graph-connected solution.

    Gradients of ``x``/``u`` reach ``x0`` and ``params`` by implicit differentiation of the KKT
    conditions with the second-order dynamics terms (``"implicit"``, exact at a converged strict
    local minimum), the same without ``λᵀ∇²f`` (``"lqr"``, approximate), or by unrolling
    ``unroll_iters`` differentiable Gauss–Newton iterations from ``u_init`` (``"unroll"``).

    Args:
        dynamics, running_cost, terminal_cost, x0 ``(*B, n)``, u_init ``(*B, T, m)``: as for
            :func:`anticipatory.control.ilqr.ilqr`.
        params: tensors the callables close over that should receive gradients.
        mode: :class:`GradMode`.
        ilqr_options: forwarded to :func:`anticipatory.control.ilqr.ilqr` (e.g. ``tol``, ``max_iter``). A tight
            ``tol`` (≈1e-10) makes the implicit gradient accurate.

    Returns:
        :class:`DifferentiableSolution` (``x (*B, T+1, n)``, ``u (*B, T, m)``).
    """
    mode = GradMode.parse(mode)
    params = _check_params(params)
    terminal_vmap = bool(ilqr_options.get("terminal_vmap", True))
    res = _ilqr(dynamics, running_cost, terminal_cost, x0.detach(), u_init.detach(), **ilqr_options)
    if mode is GradMode.UNROLL:
        if not isinstance(unroll_iters, int) or unroll_iters < 1:
            raise ValueError(f"unroll_iters must be a positive int, got {unroll_iters!r}")
        batch = x0.shape[:-1]
        n, (T, m) = x0.shape[-1], u_init.shape[-2:]
        x, u = _ilqr_unroll(
            dynamics, running_cost, terminal_cost, x0.reshape(-1, n), u_init.reshape(-1, T, m),
            unroll_iters, float(ilqr_options.get("tol", 1e-6)), float(ilqr_options.get("mu_init", 1e-6)),
            int(ilqr_options.get("max_line_search", 12)),
        )  # fmt: skip
        nan = torch.full(batch, math.nan, dtype=x0.dtype, device=x0.device)
        return DifferentiableSolution(x.reshape(*batch, T + 1, n), u.reshape(*batch, T, m), res.K, res.k,
                                      res.converged, nan, mode, res)  # fmt: skip
    if not bool(res.converged.all()):
        warnings.warn("ilqr did not converge for every problem: the implicit gradient assumes a converged "
                      "solution", RuntimeWarning, stacklevel=2)  # fmt: skip
    x, u, stat = ilqr_implicit(dynamics, running_cost, terminal_cost, x0, res.x, res.u, params, mode, terminal_vmap)
    return DifferentiableSolution(x, u, res.K, res.k, res.converged, stat, mode, res)


# ============================================================================ shooting
def _flat_rows(c: TrajectoryConstraint, lam: Tensor, N: int, active_tol: float):
    """Rows e(x, u) (N, P) of one constraint's active part, the row mask (N, P) and row multipliers."""
    separable = bool(getattr(c.set, "separable", False))
    lam = lam.detach().reshape(N, -1, lam.shape[-1]) if lam.dim() > 1 else lam.detach().reshape(N, -1, 1)
    if separable:
        mask = lam.abs().reshape(N, -1) > active_tol
        normal = None
    else:
        nrm = lam.norm(dim=-1)  # (N, P)
        mask = nrm > active_tol
        normal = lam / nrm.clamp_min(1e-300).unsqueeze(-1)

    def rows(x: Tensor, uu: Tensor) -> Tensor:
        g = c.fun(x, uu)
        g = g.reshape(N, -1, lam.shape[-1])
        if normal is None:
            return g.reshape(N, -1)
        return (normal * g).sum(-1)  # n̂ᵀ g per point (N, P)

    return rows, mask


def _batched_jac(out: Tensor, inp: Tensor) -> Tensor:
    """Per-problem Jacobian ``(N, P, n)`` of ``out (N, P)`` w.r.t. ``inp (N, n)`` (problems independent)."""
    N, P = out.shape
    if P == 0:
        return inp.new_zeros(N, 0, inp.shape[-1])
    eye = torch.eye(P, dtype=out.dtype, device=out.device)
    cot = eye[:, None, :].expand(P, N, P)  # (P, N, P): row p of every problem
    try:
        (J,) = torch.autograd.grad(out, inp, cot, retain_graph=True, is_grads_batched=True)
    except RuntimeError:  # a callable that vmap cannot batch: one backward per row
        J = torch.stack([torch.autograd.grad(out, inp, cot[p], retain_graph=True)[0] for p in range(P)])
    return J.permute(1, 0, 2)  # (N, P, n)


class _ShootingImplicit(torch.autograd.Function):
    @staticmethod
    def forward(ctx, spec: dict, x0: Tensor, *params: Tensor):  # type: ignore[override]
        ctx.spec, ctx.params, ctx.x0 = spec, params, x0
        return spec["u"].clone()

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, u_bar: Tensor):  # type: ignore[override]
        sp = ctx.spec
        N, nu_ = sp["u"].shape
        a_u = u_bar.new_zeros(N, nu_)
        a_mu = []
        for b in range(N):  # one dense KKT solve per problem (active sets differ)
            free, act = sp["free"][b], sp["active"][b]
            Hf = sp["H"][b][free][:, free]
            E = sp["E"][b][act][:, free]
            nf, na = Hf.shape[0], E.shape[0]
            K = Hf.new_zeros(nf + na, nf + na)
            K[:nf, :nf] = Hf
            K[nf:, :nf] = E
            K[:nf, nf:] = E.T
            rhs = torch.cat([u_bar[b][free], u_bar.new_zeros(na)])
            sol = torch.linalg.solve(K, rhs)
            a_u[b, free] = sol[:nf]
            full = u_bar.new_zeros(sp["E"].shape[1])
            full[act] = sol[nf:]
            a_mu.append(full)
        a_mu_t = torch.stack(a_mu) if a_mu else u_bar.new_zeros(N, 0)
        inputs = (ctx.x0, *ctx.params)
        with torch.enable_grad():
            ul = sp["u"].detach().requires_grad_(True)
            lag, e = sp["lagrangian"](ctx.x0, ul)
            (g,) = torch.autograd.grad(lag.sum(), ul, create_graph=True)
            S = (g * a_u).sum() + (e * a_mu_t).sum()
            grads = _grads(S, inputs)
        return (None, *[-gi for gi in grads])


def shooting_implicit(
    dynamics: Dynamics,
    x0: Tensor,
    u: Tensor,
    cost: Callable[[Tensor, Tensor], Tensor],
    constraints: Sequence[TrajectoryConstraint] = (),
    multipliers: Sequence[Tensor] = (),
    control_set: Projection | None = None,
    params: Sequence[Tensor] = (),
    mode: GradMode | str = GradMode.IMPLICIT,
    active_tol: float = 1e-8,
) -> tuple[Tensor, Tensor, Tensor]:
    """Attach implicit gradients to a direct-shooting solution ``u`` (problem 3.10).

    Differentiates the reduced KKT conditions in the controls: ``∇_u [c(F(x0,u),u) + Σ μ e(u)] = 0``
    on the free components, ``e(u) = 0`` for the active constraints (see the module docstring).
    The Hessian of the reduced objective contains ``λᵀ∇²f`` through the rollout ``F``; ``"lqr"``
    replaces it by the Gauss–Newton-type matrix ``Σ (∂F/∂u)ᵀ ∇²_xx c (∂F/∂u) + …`` obtained with
    the rollout linearised (dynamics treated as affine).

    Args:
        dynamics: ``f((*, dx), (*, du)) -> (*, dx)``; x0: ``(*B, dx)``; u: ``(*B, T, du)`` solution.
        cost: ``c(x (*B, T, dx), u (*B, T, du)) -> (*B,)``.
        constraints, multipliers: the ALSPG constraints and their multipliers
            (``ShootingResult.solver.lam``), one ``(*B, *S_i)`` per constraint.
        control_set: the control bounds (separable), or None.
        params: tensors the callables close over that should receive gradients.
        active_tol: a constraint component is active when ``|λ| > active_tol``.

    Returns:
        ``x (*B, T, dx)`` (x₁ … x_T), ``u (*B, T, du)`` graph-connected, and the stationarity
        residual ``(*B,)`` (max-norm of the reduced Lagrangian gradient on the free components).
    """
    mode = GradMode.parse(mode)
    if mode is GradMode.UNROLL:
        raise ValueError("shooting_implicit attaches implicit gradients; use shooting_differentiable(mode='unroll')")
    params = _check_params(params)
    if len(multipliers) != len(constraints):
        raise ValueError(f"need one multiplier per constraint, got {len(multipliers)} for {len(constraints)}")
    if control_set is not None and not getattr(control_set, "separable", False):
        raise ValueError("control_set must be separable (Bounds, BoxInside) for implicit differentiation")
    batch = x0.shape[:-1]
    dx_, (T, du) = x0.shape[-1], u.shape[-2:]
    N = int(math.prod(batch))
    u_star = u.detach().reshape(N, T * du)
    x0d = x0.detach().reshape(N, dx_)

    def unflat(v: Tensor) -> Tensor:
        return v.reshape(N, T, du)

    rows_masks = [
        _flat_rows(c, lam, N, active_tol) for c, lam in zip(constraints, multipliers)
    ]
    active = (
        torch.cat([m for _, m in rows_masks], 1) if rows_masks else torch.zeros(N, 0, dtype=torch.bool, device=u.device)
    )

    def constraint_rows(x: Tensor, uu: Tensor) -> Tensor:
        if not rows_masks:
            return uu.new_zeros(N, 0)
        return torch.cat([r(x, uu) for r, _ in rows_masks], 1)

    second_order = mode is GradMode.IMPLICIT
    with torch.enable_grad():
        ul = u_star.clone().requires_grad_(True)
        xs = _shooting_rollout(dynamics, x0d, unflat(ul))
        J = cost(xs.reshape(*batch, T, dx_), unflat(ul).reshape(*batch, T, du)).reshape(N)
        e = constraint_rows(xs.reshape(*batch, T, dx_), unflat(ul).reshape(*batch, T, du)).reshape(N, -1)
        (gJ,) = torch.autograd.grad(J.sum(), ul, create_graph=True)
        E = _batched_jac(e, ul).detach()  # (N, P, n_u)
    gJd = gJ.detach()
    # Free components: not at a control bound with an outward-pointing Lagrangian gradient.
    at_lo = at_hi = torch.zeros_like(u_star, dtype=torch.bool)
    if control_set is not None:
        delta = 1e-7 * (1.0 + u_star.abs())
        at_hi = (control_set.project(unflat(u_star + delta)).reshape(N, -1) - u_star) < 0.5 * delta
        at_lo = (u_star - control_set.project(unflat(u_star - delta)).reshape(N, -1)) < 0.5 * delta
    free = ~(at_lo | at_hi)
    mu = u_star.new_zeros(N, E.shape[1])

    def fit_mu(free_mask):
        out = u_star.new_zeros(N, E.shape[1])
        for b in range(N):
            Eb = E[b][active[b]][:, free_mask[b]]  # (na, nf)
            if Eb.shape[0]:
                sol = torch.linalg.lstsq(Eb.T, -gJd[b][free_mask[b]].unsqueeze(-1)).solution.squeeze(-1)
                out[b, active[b]] = sol
        return out

    mu = fit_mu(free)
    gL = gJd + (E * mu.unsqueeze(-1)).sum(1)  # ∇_u L without the bound multipliers (N, n_u)
    tol_g = 1e-9 * (1.0 + gJd.abs().amax(-1, keepdim=True))
    free = ~((at_lo & (gL > tol_g)) | (at_hi & (gL < -tol_g)))
    mu = fit_mu(free)
    gL = gJd + (E * mu.unsqueeze(-1)).sum(1)
    stat = torch.where(free, gL, torch.zeros_like(gL)).abs().amax(-1)
    for b in range(N):
        Eb = E[b][active[b]][:, free[b]]
        if Eb.shape[0] and torch.linalg.matrix_rank(Eb) < Eb.shape[0]:
            raise ValueError("the active constraint Jacobian is rank deficient (a degenerate active set, or a "
                             "Theorem-1 max(0, g) constraint at its kink); implicit differentiation is not valid")

    def lagrangian(x0_in: Tensor, uu: Tensor) -> tuple[Tensor, Tensor]:
        """L(u) = c + μᵀe (N,) and the active-constraint rows e (N, P), x0 possibly with grad."""
        x_ = _shooting_rollout(dynamics, x0_in.reshape(N, dx_), unflat(uu)).reshape(*batch, T, dx_)
        u_ = unflat(uu).reshape(*batch, T, du)
        ee = constraint_rows(x_, u_).reshape(N, -1) * active
        return cost(x_, u_).reshape(N) + (mu * ee).sum(-1), ee

    # Hessian of the Lagrangian in u (N, n_u, n_u) by batched Hessian-vector products.
    with torch.enable_grad():
        ul = u_star.clone().requires_grad_(True)
        if second_order:
            lag, _ = lagrangian(x0d, ul)
        else:  # "lqr": the rollout linearised at the solution, so ∇²F = 0 (no λᵀ∇²f)
            x_prev = torch.cat([x0d.unsqueeze(1), xs.detach()[:, :-1]], 1)
            Aj, Bj = linearize(dynamics, x_prev, unflat(u_star))
            dus = unflat(ul - u_star)
            dxs, ddx = [], x0d.new_zeros(N, dx_)
            for t in range(T):
                ddx = (Aj[:, t] @ ddx.unsqueeze(-1)).squeeze(-1) + (Bj[:, t] @ dus[:, t].unsqueeze(-1)).squeeze(-1)
                dxs.append(ddx)
            x_lin = (xs.detach() + torch.stack(dxs, 1)).reshape(*batch, T, dx_)
            u_ = unflat(ul).reshape(*batch, T, du)
            lag = cost(x_lin, u_).reshape(N) + (mu * (constraint_rows(x_lin, u_).reshape(N, -1) * active)).sum(-1)
        (gl,) = torch.autograd.grad(lag.sum(), ul, create_graph=True)
        H = _batched_jac(gl, ul).detach()
    H = 0.5 * (H + H.transpose(-1, -2))
    for b in range(N):  # second-order sufficient condition on the null space of the active rows
        Hf = H[b][free[b]][:, free[b]]
        Eb = E[b][active[b]][:, free[b]]
        if Eb.shape[0]:
            Z = torch.linalg.svd(Eb, full_matrices=True).Vh[Eb.shape[0]:].T
            Hf = Z.T @ Hf @ Z
        if Hf.numel() and float(torch.linalg.eigvalsh(Hf).min()) <= 0:
            raise ValueError("shooting KKT: the reduced Hessian is not positive definite (not a strict local "
                             "minimum, or not converged); implicit differentiation is not valid, use mode='unroll'")
    spec = {"u": u_star, "H": H, "E": E, "free": free, "active": active, "lagrangian": lagrangian}
    uo = _ShootingImplicit.apply(spec, x0, *params)  # (N, n_u)
    u_out = uo.reshape(*batch, T, du)
    x_out = _shooting_rollout(dynamics, x0, u_out)
    return x_out, u_out, stat.reshape(batch)


def _shooting_unroll(dynamics, x0, u0, cost, control_set, iters, eps):
    """Differentiable projected-gradient iterations with spectral (Barzilai–Borwein) steps."""
    with torch.enable_grad():  # the unrolled iterations need autograd even when called under no_grad
        return _shooting_unroll_steps(dynamics, x0, u0, cost, control_set, iters, eps)


def _shooting_unroll_steps(dynamics, x0, u0, cost, control_set, iters, eps):
    proj = (lambda v: v) if control_set is None else control_set.project
    u = proj(u0)

    def J_and_grad(v, create_graph):
        x = _shooting_rollout(dynamics, x0, v)
        J = cost(x, v)
        (g,) = torch.autograd.grad(J.sum(), v, create_graph=create_graph)
        return J, g

    if not u.requires_grad:
        u = u.clone().requires_grad_(True)
    J, g = J_and_grad(u, True)
    lam = 1.0 / max(float(g.detach().abs().max()), 1e-12)
    for _ in range(iters):
        step = lam
        for _ls in range(40):  # monotone Armijo backtracking on detached values
            with torch.no_grad():
                uc = proj(u - step * g)
                Jc = cost(_shooting_rollout(dynamics, x0, uc), uc)
                dec = ((g * (u - uc)).sum((-1, -2)))
            if bool((Jc <= J.detach() - 1e-4 * dec).all()):
                break
            step *= 0.5
        u_new = proj(u - step * g)
        s = (u_new - u).detach()
        J_new, g_new = J_and_grad(u_new, True)
        y = (g_new - g).detach()
        sy = float((s * y).sum())
        lam = min(max(float((s * s).sum()) / sy, 1e-10), 1e10) if sy > 0 else 1e10
        u, J, g = u_new, J_new, g_new
        pg = (proj(u - g) - u).detach().abs().max()
        if float(pg) <= eps:
            break
    return u


def shooting_differentiable(
    dynamics: Dynamics,
    x0: Tensor,
    u0: Tensor,
    cost: Callable[[Tensor, Tensor], Tensor],
    constraints: Sequence[TrajectoryConstraint] = (),
    control_set: Projection | None = None,
    params: Sequence[Tensor] = (),
    mode: GradMode | str = GradMode.IMPLICIT,
    active_tol: float = 1e-8,
    unroll_iters: int = 200,
    **solver_options: Any,
) -> DifferentiableSolution:
    """Solve with :func:`anticipatory.control.shooting.solve_shooting` (SPG/ALSPG) and return a graph-connected
    solution (see :func:`shooting_implicit` and the module docstring for the modes).

    ``"unroll"`` runs ``unroll_iters`` differentiable projected-gradient steps from ``u0`` (SPG
    problems only: no ``constraints``).

    Returns:
        :class:`DifferentiableSolution` (``x (*B, T, dx)`` = x₁ … x_T, ``u (*B, T, du)``).
    """
    mode = GradMode.parse(mode)
    params = _check_params(params)
    res = solve_shooting(dynamics, x0.detach(), u0.detach(), cost, constraints, control_set, **solver_options)
    if mode is GradMode.UNROLL:
        if constraints:
            raise ValueError("mode='unroll' supports SPG problems only (no constraints); use 'implicit'")
        u = _shooting_unroll(dynamics, x0, u0.detach(), cost, control_set, unroll_iters,
                             float(solver_options.get("eps", 1e-5)))  # fmt: skip
        x = _shooting_rollout(dynamics, x0, u)
        nan = torch.full(x0.shape[:-1], math.nan, dtype=x0.dtype, device=x0.device)
        return DifferentiableSolution(x, u, None, None, res.converged, nan, mode, res)
    if not bool(res.converged.all()):
        warnings.warn("solve_shooting did not converge for every problem: the implicit gradient assumes a "
                      "converged solution", RuntimeWarning, stacklevel=2)  # fmt: skip
    lam = list(getattr(res.solver, "lam", [])) if constraints else []
    x, u, stat = shooting_implicit(dynamics, x0, res.u, cost, constraints, lam, control_set, params, mode, active_tol)
    return DifferentiableSolution(x, u, None, None, res.converged, stat, mode, res)
