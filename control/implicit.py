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
  returned (``stationarity``); the solution is first polished by Newton steps on the KKT
  conditions (``polish``). A non-PD reduced Hessian raises :class:`DegenerateSolutionError` (a
  ``ValueError``) in :func:`ilqr_implicit`; :func:`ilqr_differentiable` warns and uses ``"unroll"``.
* iLQR with control bounds: strict complementarity. A control at its bound whose Lagrangian
  gradient points outwards is active and gets a zero derivative; the reduced KKT system of the
  free controls is solved (exact). A control at a bound with a zero multiplier is degenerate: the
  solution map has a kink there (same handling as a non-PD Hessian).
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

from anticipatory.control.ilqr import _bounds as _ilqr_bounds
from anticipatory.control.ilqr import graph_gains as _ilqr_gains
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
    "lq_factor",
    "lq_solve",
    "DegenerateSolutionError",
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
        K, k: the feedback gains of Eq. (6.3) at the solution (iLQR: ``(*B, T, m, n)``, ``(*B, T, m)``,
            graph-connected when grad mode is on; ``None`` for shooting).
        converged: ``(*B,)`` bool, from the solver.
        stationarity: ``(*B,)`` max-norm of the KKT stationarity residual at the solution, over the
            free components (the implicit gradient is exact only when it is ≈ 0); NaN for ``"unroll"``.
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
def _reduce(B: Tensor, H: Tensor, free: Tensor | None) -> tuple[Tensor, Tensor]:
    """Fix the controls with ``free = False`` at zero: ``B D`` and ``H`` with the fixed rows/columns
    of its control block replaced by identity (``D`` the free-set selector, ``free (N, T, m)``)."""
    if free is None:
        return B, H
    n = B.shape[-2]
    f = free.to(B.dtype)
    fz = torch.cat([torch.ones_like(f[..., :1]).expand(*f.shape[:-1], n), f], -1)  # (N, T, n+m)
    Hr = H * (fz.unsqueeze(-1) * fz.unsqueeze(-2))
    eye_u = torch.diag_embed(torch.cat([torch.zeros_like(fz[..., :n]), 1 - f], -1))  # fixed controls: 1
    return B * f.unsqueeze(-2), Hr + eye_u


def lq_factor(A: Tensor, B: Tensor, H: Tensor, HT: Tensor, name: str = "KKT",
              free: Tensor | None = None) -> tuple[Tensor, ...]:  # fmt: skip
    """The right-hand-side-independent half of :func:`lq_adjoint`: the Riccati sweep of the LQ
    problem's Hessian, checking the second-order sufficient condition at every step.

    Args:
        A ``(N, T, n, n)``, B ``(N, T, n, m)``, H ``(N, T, n+m, n+m)``, HT ``(N, n, n)``: as for
        :func:`lq_adjoint`; free: ``(N, T, m)`` bool or None — controls with ``False`` are fixed at
        zero (active bounds), so the factor is that of the reduced KKT system.

    Returns:
        An opaque tuple for :func:`lq_solve`.

    Raises:
        ValueError: the reduced Hessian is not positive definite at some step.
    """
    B, H = _reduce(B, H, free)
    N, T, n, m = B.shape
    V = HT
    Ls, Qus, Vs = [], [], [V]
    for t in range(T - 1, -1, -1):
        At, Bt, Ht = A[:, t], B[:, t], H[:, t]
        VA, VB = V @ At, V @ Bt
        Qxx = Ht[:, :n, :n] + At.mT @ VA
        Qux = Ht[:, n:, :n] + Bt.mT @ VA
        Quu = Ht[:, n:, n:] + Bt.mT @ VB
        L, info = torch.linalg.cholesky_ex(0.5 * (Quu + Quu.mT))
        if bool((info != 0).any()):
            raise ValueError(
                f"{name}: the reduced Hessian is not positive definite at step {t} (the solution is not a "
                "strict local minimum, or it has not converged); implicit differentiation is not valid here, "
                "use mode='unroll'"
            )
        Kt = -torch.cholesky_solve(Qux, L)
        V = Qxx + Qux.mT @ Kt
        V = 0.5 * (V + V.mT)
        Ls.append(L)
        Qus.append(Qux)
        Vs.append(V)
    return A, B, free, Ls[::-1], Qus[::-1], Vs[::-1]


def lq_solve(fac: tuple[Tensor, ...], gx: Tensor, gu: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Solve the LQ problem of :func:`lq_adjoint` for a right-hand side, given :func:`lq_factor`'s
    factor. gx ``(N, T+1, n)``, gu ``(N, T, m)``; returns ``dx, du, nu`` as :func:`lq_adjoint`."""
    A, B, free, Ls, Qus, Vs = fac
    N, T, n, m = B.shape
    if free is not None:
        gu = gu * free.to(gu.dtype)
    v = -gx[:, T]
    ks, vs = [], [v]
    for t in range(T - 1, -1, -1):
        qx = -gx[:, t] + (A[:, t].mT @ v.unsqueeze(-1)).squeeze(-1)
        qu = -gu[:, t] + (B[:, t].mT @ v.unsqueeze(-1)).squeeze(-1)
        kt = -torch.cholesky_solve(qu.unsqueeze(-1), Ls[t]).squeeze(-1)
        v = qx + (Qus[t].mT @ kt.unsqueeze(-1)).squeeze(-1)
        ks.append(kt)
        vs.append(v)
    ks, vs = ks[::-1], vs[::-1]  # index t = 0 … T−1 (k), 0 … T (v)
    dx = [gx.new_zeros(N, n)]
    du = []
    for t in range(T):
        Kt = -torch.cholesky_solve(Qus[t], Ls[t])
        dut = (Kt @ dx[-1].unsqueeze(-1)).squeeze(-1) + ks[t]
        du.append(dut)
        dx.append((A[:, t] @ dx[-1].unsqueeze(-1)).squeeze(-1) + (B[:, t] @ dut.unsqueeze(-1)).squeeze(-1))
    dx_t = torch.stack(dx, 1)
    nu = torch.stack([(Vs[t] @ dx[t].unsqueeze(-1)).squeeze(-1) + vs[t] for t in range(T + 1)], 1)
    du_t = torch.stack(du, 1)
    if free is not None:
        du_t = du_t * free.to(du_t.dtype)  # exactly zero on the fixed controls
    return dx_t, du_t, nu


def lq_adjoint(
    A: Tensor, B: Tensor, H: Tensor, HT: Tensor, gx: Tensor, gu: Tensor, name: str = "KKT",
    free: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:  # fmt: skip
    """Solve the equality-constrained LQ problem of a KKT system by a Riccati recursion.

    ``min_δ ½ Σ_t δz_tᵀ H_t δz_t + ½ δx_Tᵀ H_T δx_T − Σ_t (g_{x,t}ᵀ δx_t + g_{u,t}ᵀ δu_t)``
    s.t. ``δx_{t+1} = A_t δx_t + B_t δu_t``, ``δx_0 = 0``, with ``δz_t = [δx_t; δu_t]``
    (and ``δu_{t,i} = 0`` where ``free[t, i]`` is False: the active control bounds).
    Its stationarity conditions are ``[[H, Jᵀ], [J, 0]] [δz; ν] = [g; 0]`` (``H`` block diagonal in
    time, ``J`` the linearised dynamics), i.e. one solve with the OCP's (reduced) KKT matrix.

    Args:
        A: ``(N, T, n, n)``; B: ``(N, T, n, m)``; H: ``(N, T, n+m, n+m)``; HT: ``(N, n, n)``;
        gx: ``(N, T+1, n)`` (t = 0 … T); gu: ``(N, T, m)``; free: ``(N, T, m)`` bool or None.

    Returns:
        ``dx (N, T+1, n)`` (``dx_0 = 0``), ``du (N, T, m)``, ``nu (N, T+1, n)``: the multipliers,
        ``ν_0`` of ``δx_0 = 0`` and ``ν_{t+1}`` of step t's dynamics (``ν_t = V_t δx_t + v_t``).
    """
    return lq_solve(lq_factor(A, B, H, HT, name, free), gx, gu)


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
    return A, B, lam_next, resid, torch.cat([gx, gT.unsqueeze(1)], 1), gu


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
        lam_next = sp["lam_next"]
        # The reduced KKT system (active bounds fixed, their multipliers θ-independent: they drop out).
        dx, du, nu = lq_solve(sp["fac"], x_bar, u_bar)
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


class DegenerateSolutionError(ValueError):
    """The implicit gradient does not exist or is not exact at this solution (a control at a bound
    with a zero multiplier, or a non-positive-definite reduced Hessian). A ``ValueError``;
    :func:`ilqr_differentiable` catches it, warns and falls back to ``mode="unroll"``."""


def _active_bounds(u, resid, lo, hi, bound_tol, active_tol):
    """Free mask ``(N, T, m)`` and the degenerate mask (at a bound, multiplier ≈ 0) of a solution.

    A component is at its lower bound when ``u ≤ lo + bound_tol·(1 + |lo|)`` (upper alike). At a
    strictly complementary KKT point the Lagrangian gradient ``∇_u L = resid`` points outwards there
    (``> 0`` at ``lo``, ``< 0`` at ``hi``) by more than ``active_tol·(1 + max|resid|)``; such a
    component is fixed (zero derivative). At a bound with ``|resid|`` below that: degenerate (weakly
    active: the solution map has a kink). At a bound with the gradient pointing inwards: the solution
    is not a KKT point for that component; it is left free (its residual shows in ``stationarity``).
    """
    at_lo = torch.zeros_like(u, dtype=torch.bool) if lo is None else u <= lo + bound_tol * (1 + lo.abs())
    at_hi = torch.zeros_like(u, dtype=torch.bool) if hi is None else u >= hi - bound_tol * (1 + hi.abs())
    scale = active_tol * (1 + resid.abs().amax((-1, -2), keepdim=True))
    fixed = (at_lo & (resid > scale)) | (at_hi & (resid < -scale))
    degenerate = (at_lo | at_hi) & (resid.abs() <= scale)
    return ~fixed, degenerate


def _ilqr_prepare(dynamics, running_cost, terminal_cost, x, u, mode, terminal_vmap, bounds=None,
                  bound_tol=1e-9, active_tol=1e-6):  # fmt: skip
    with torch.no_grad():
        A, B, lam_next, resid, g_x, g_u = _ilqr_terms(dynamics, running_cost, terminal_cost, x, u, terminal_vmap)
        H, HT = _ilqr_hessians(
            dynamics, running_cost, terminal_cost, x, u, lam_next, mode is GradMode.IMPLICIT, terminal_vmap
        )
        free = None
        stat = resid.abs().amax((-1, -2))
        if bounds is not None:
            free, degenerate = _active_bounds(u, resid, bounds[0], bounds[1], bound_tol, active_tol)
            if bool(degenerate.any()):
                idx = degenerate.nonzero()[0].tolist()
                raise DegenerateSolutionError(
                    f"iLQR KKT: {int(degenerate.sum())} control component(s) sit at a bound with a zero "
                    f"multiplier (first: problem {idx[0]}, step {idx[1]}, control {idx[2]}): the solution is "
                    "not strictly complementary and its derivative does not exist there; use mode='unroll' "
                    "(ilqr_differentiable falls back to it), or move the bound off the unconstrained optimum"
                )
            stat = torch.where(free, resid, torch.zeros_like(resid)).abs().amax((-1, -2))
        try:
            fac = lq_factor(A, B, H, HT, name="iLQR KKT", free=free)
        except ValueError as e:
            raise DegenerateSolutionError(str(e)) from None
    return {"A": A, "B": B, "lam_next": lam_next, "H": H, "HT": HT, "resid": resid, "free": free, "fac": fac,
            "stat": stat, "g_x": g_x, "g_u": g_u}  # fmt: skip


def _newton_polish(dynamics, running_cost, terminal_cost, x0, x, u, mode, terminal_vmap, bounds, bound_tol,
                   active_tol, steps):  # fmt: skip
    """Up to ``steps`` Newton (SQP) steps on the KKT conditions with the active bounds fixed, from a
    solver's solution ``x (N, T+1, n)``, ``u (N, T, m)``; returns ``x, u`` and the spec at them.

    The solver stops on its cost decrease, which round-off limits to a stationarity of about
    ``sqrt(eps·|J|·‖H‖)`` (≈1e-7 on a swing-up); the implicit gradient's error is of that order. One
    step of Newton's method on the stationarity conditions (the reduced KKT matrix the gradient uses
    anyway, ``λᵀ∇²f`` included) brings it to round-off. A step is kept only when it lowers the
    stationarity and keeps every free control inside its bounds (the active set unchanged)."""
    spec = _ilqr_prepare(dynamics, running_cost, terminal_cost, x, u, mode, terminal_vmap, bounds, bound_tol,
                         active_tol)  # fmt: skip
    if mode is not GradMode.IMPLICIT:
        return x, u, spec
    with torch.no_grad():
        for _ in range(steps):
            if float(spec["stat"].max()) <= 1e-13 * (1 + float(spec["g_u"].abs().max())):
                break
            _, du, _ = lq_solve(spec["fac"], -spec["g_x"], -spec["g_u"])  # Newton: min ½δᵀHδ + ∇cᵀδ
            u_new = u + du
            keep = torch.isfinite(du).all(-1).all(-1)  # (N,)
            if bounds is not None:
                keep = keep & ~((u_new < bounds[0]) | (u_new > bounds[1])).any(-1).any(-1)
            x_new = _ilqr_rollout(dynamics, x0, u_new)
            try:
                spec_new = _ilqr_prepare(dynamics, running_cost, terminal_cost, x_new, u_new, mode, terminal_vmap,
                                         bounds, bound_tol, active_tol)  # fmt: skip
            except DegenerateSolutionError:
                break
            keep = keep & (spec_new["stat"] < spec["stat"])
            if spec["free"] is not None:
                keep = keep & (spec_new["free"] == spec["free"]).all(-1).all(-1)
            if not bool(keep.any()):
                break
            if bool(keep.all()):
                x, u, spec = x_new, u_new, spec_new
                continue
            x = torch.where(keep[:, None, None], x_new, x)
            u = torch.where(keep[:, None, None], u_new, u)
            spec = _ilqr_prepare(dynamics, running_cost, terminal_cost, x, u, mode, terminal_vmap, bounds, bound_tol,
                                 active_tol)  # fmt: skip
    return x, u, spec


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
    *,
    u_lower: Tensor | float | None = None,
    u_upper: Tensor | float | None = None,
    bound_tol: float = 1e-9,
    active_tol: float = 1e-6,
    polish: int = 3,
) -> tuple[Tensor, Tensor, Tensor]:
    """Attach implicit gradients to a solved OCP ``(x, u)`` (e.g. from :func:`anticipatory.control.ilqr.ilqr`).

    With control bounds, the components at an active bound (at the bound, Lagrangian gradient
    pointing outwards) are fixed — their derivative is zero — and the reduced KKT system of the
    free components is solved: exact at a strictly complementary solution.

    Args:
        dynamics, running_cost, terminal_cost: as for :func:`anticipatory.control.ilqr.ilqr` (stage-wise costs;
            twice differentiable; ``torch.func``-transformable).
        x0: ``(*B, n)`` (may require grad).
        x: ``(*B, T+1, n)``, u: ``(*B, T, m)``: the solution (detached internally).
        params: tensors the callables close over that should receive gradients.
        mode: ``"implicit"`` (exact, with ``λᵀ∇²f``) or ``"lqr"`` (approximate, without it).
        u_lower, u_upper: the solve's control bounds, broadcastable to ``(*B, T, m)``, or None.
        bound_tol: a control within ``bound_tol·(1 + |bound|)`` of a bound is at it.
        active_tol: a bound is active when its multiplier ``|∇_u L|`` exceeds ``active_tol·(1 + max|∇_u L|)``;
            at a bound with a smaller one the solution is degenerate.
        polish: at most this many Newton steps on the KKT conditions (active set fixed) refine the
            given solution before differentiating (``"implicit"`` only; a step is kept only where it
            lowers the stationarity): the solver stops at a stationarity of ≈1e-7, limited by
            round-off in its cost comparisons, the gradient's error is of that order; ``0`` to skip.

    Returns:
        ``x (*B, T+1, n)`` and ``u (*B, T, m)`` (the polished solution) graph-connected to ``x0`` and
        ``params``, and the stationarity residual ``max ‖∇_u L‖_∞`` over the free components ``(*B,)``.

    Raises:
        DegenerateSolutionError (a ``ValueError``): a control at a bound with a zero multiplier, or
            the reduced Hessian is not positive definite; the message says what to do.
    """
    mode = GradMode.parse(mode)
    if mode is GradMode.UNROLL:
        raise ValueError("ilqr_implicit attaches implicit gradients; use ilqr_differentiable(mode='unroll')")
    params = _check_params(params)
    batch = x0.shape[:-1]
    n, (T, m) = x0.shape[-1], u.shape[-2:]
    xf = x.detach().reshape(-1, T + 1, n)
    uf = u.detach().reshape(-1, T, m)
    bounds = _ilqr_bounds(u_lower, u_upper, u.detach())
    if bounds is not None:
        bounds = tuple(b.reshape(-1, T, m) for b in bounds)
    xf, uf, spec = _newton_polish(dynamics, running_cost, terminal_cost, x0.detach().reshape(-1, n), xf, uf, mode,
                                  terminal_vmap, bounds, bound_tol, active_tol, polish)  # fmt: skip
    spec.update(dynamics=dynamics, running_cost=running_cost, terminal_cost=terminal_cost, x=xf, u=uf)
    xo, uo = _ILQRImplicit.apply(spec, x0, *params)
    stat = spec["stat"].reshape(batch)
    return xo.reshape(*batch, T + 1, n), uo.reshape(*batch, T, m), stat


def _clamp_graph(v: Tensor, lo: Tensor, hi: Tensor) -> Tensor:
    """``clamp(v, lo, hi)`` whose derivative is exactly zero at (and beyond) a bound."""
    return torch.where(v >= hi, hi, torch.where(v <= lo, lo, v))


def _ilqr_unroll(dynamics, running_cost, terminal_cost, x0, u_init, max_iter, tol, mu, max_line_search,
                 bounds=None, active_tol=1e-6):  # fmt: skip
    """Differentiable Gauss–Newton iLQR iterations (step sizes chosen on detached values).

    With ``bounds (lo, hi)`` each ``(N, T, m)``: projected Newton steps — the controls at a bound
    whose reduced gradient points outwards are fixed in the step (reduced LQ problem), the others
    step and are clamped (derivative zero where clamped)."""
    N, T, m = u_init.shape
    n = x0.shape[-1]
    u = u_init if bounds is None else _clamp_graph(u_init, *bounds)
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
        gu = gu.reshape(N, T, m)
        free = None
        if bounds is not None:
            with torch.no_grad():  # costates → reduced gradient ∇_u J = l_u + Bᵀλ_{t+1}
                lam = [gT.detach()]
                for t in range(T - 1, 0, -1):
                    lam.append(g_x[:, t].detach() + (A[:, t].detach().mT @ lam[-1].unsqueeze(-1)).squeeze(-1))
                lam_next = torch.stack(lam[::-1], 1)
                resid = gu.detach() + (B.detach().mT @ lam_next.unsqueeze(-1)).squeeze(-1)
                free, _ = _active_bounds(u.detach(), resid, bounds[0], bounds[1], 1e-9, active_tol)
        # Newton/Gauss–Newton step of the LQ model: minimise ½δᵀHδ + gᵀδ, i.e. lq_adjoint with −g.
        dx, du, _ = lq_adjoint(A, B, H, HT, -g_x, -gu, name="iLQR unroll", free=free)
        accepted = False
        alpha = 1.0
        for _ls in range(max_line_search):
            with torch.no_grad():
                uc = u + alpha * du
                if bounds is not None:
                    uc = _clamp_graph(uc, *bounds)
                xc = _ilqr_rollout(dynamics, x0, uc)
                Jc = _trajectory_cost(running_cost, terminal_cost, xc, uc)
            if bool(torch.isfinite(Jc).all()) and bool((Jc <= J.detach()).all()):
                accepted = True
                break
            alpha *= 0.5
        if not accepted:
            break
        u = u + alpha * du
        if bounds is not None:
            u = _clamp_graph(u, *bounds)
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
    active_tol: float = 1e-6,
    polish: int = 3,
    **ilqr_options: Any,
) -> DifferentiableSolution:
    """Solve with :func:`anticipatory.control.ilqr.ilqr` and return a graph-connected solution.

    Gradients of ``x``/``u`` reach ``x0`` and ``params`` by implicit differentiation of the KKT
    conditions with the second-order dynamics terms (``"implicit"``, exact at a converged strict
    local minimum; with control bounds the active components are fixed and the reduced KKT system
    is solved, exact at a strictly complementary solution), the same without ``λᵀ∇²f`` (``"lqr"``,
    approximate), or by unrolling ``unroll_iters`` differentiable (projected) Gauss–Newton
    iterations from ``u_init`` (``"unroll"``).

    Where the implicit gradient does not exist or is not exact — a control at a bound with a zero
    multiplier (not strictly complementary), or a reduced Hessian that is not positive definite —
    a ``RuntimeWarning`` says so and the gradient falls back to ``"unroll"`` (``sol.mode`` tells
    which was used); :func:`ilqr_implicit` raises :class:`DegenerateSolutionError` instead.

    The feedback gains ``K``, ``k`` are recomputed at the returned ``x``, ``u`` with autograd (the
    solver's backward pass, its final ``μ``), so they are graph-connected too and the closed loop
    ``u = û + K(x − x̂) + k`` of Eq. (6.3) is differentiable in ``x0`` and ``params``.

    Args:
        dynamics, running_cost, terminal_cost, x0 ``(*B, n)``, u_init ``(*B, T, m)``: as for
            :func:`anticipatory.control.ilqr.ilqr`.
        params: tensors the callables close over that should receive gradients.
        mode: :class:`GradMode`.
        active_tol, polish: see :func:`ilqr_implicit` (``polish`` Newton steps refine the solver's
            solution before it is differentiated and returned; ``0`` returns the solver's own).
        ilqr_options: forwarded to :func:`anticipatory.control.ilqr.ilqr` (e.g. ``tol``, ``max_iter``,
            ``u_lower``, ``u_upper``). A tight ``tol`` (≈1e-10) makes the implicit gradient accurate.

    Returns:
        :class:`DifferentiableSolution` (``x (*B, T+1, n)``, ``u (*B, T, m)``, ``K (*B, T, m, n)``,
        ``k (*B, T, m)``).
    """
    mode = GradMode.parse(mode)
    params = _check_params(params)
    terminal_vmap = bool(ilqr_options.get("terminal_vmap", True))
    with torch.no_grad():
        res = _ilqr(dynamics, running_cost, terminal_cost, x0.detach(), u_init.detach(), **ilqr_options)
    batch = x0.shape[:-1]
    n, (T, m) = x0.shape[-1], u_init.shape[-2:]
    u_lower, u_upper = ilqr_options.get("u_lower"), ilqr_options.get("u_upper")
    bounds = _ilqr_bounds(u_lower, u_upper, u_init.detach())
    if bounds is not None:
        bounds = tuple(b.reshape(-1, T, m) for b in bounds)
    stat = None
    if mode is not GradMode.UNROLL:
        if not bool(res.converged.all()):
            warnings.warn("ilqr did not converge for every problem: the implicit gradient assumes a converged "
                          "solution", RuntimeWarning, stacklevel=2)  # fmt: skip
        try:
            x, u, stat = ilqr_implicit(dynamics, running_cost, terminal_cost, x0, res.x, res.u, params, mode,
                                       terminal_vmap, u_lower=u_lower, u_upper=u_upper,
                                       active_tol=active_tol, polish=polish)  # fmt: skip
        except DegenerateSolutionError as e:
            warnings.warn(f"{e}. Falling back to mode='unroll' for this gradient.", RuntimeWarning, stacklevel=2)
            mode = GradMode.UNROLL
    if mode is GradMode.UNROLL:
        if not isinstance(unroll_iters, int) or unroll_iters < 1:
            raise ValueError(f"unroll_iters must be a positive int, got {unroll_iters!r}")
        x, u = _ilqr_unroll(
            dynamics, running_cost, terminal_cost, x0.reshape(-1, n), u_init.reshape(-1, T, m),
            unroll_iters, float(ilqr_options.get("tol", 1e-6)), float(ilqr_options.get("mu_init", 1e-6)),
            int(ilqr_options.get("max_line_search", 12)), bounds, active_tol,
        )  # fmt: skip
        x, u = x.reshape(*batch, T + 1, n), u.reshape(*batch, T, m)
        stat = torch.full(batch, math.nan, dtype=x0.dtype, device=x0.device)
    mu = res.history[-1]["mu"].reshape(-1)
    # The gains at the returned (polished) solution, graph-connected in grad mode.
    K, k = _ilqr_gains(dynamics, running_cost, terminal_cost, x.reshape(-1, T + 1, n), u.reshape(-1, T, m), mu,
                       bounds, ilqr_options.get("jacobians"), terminal_vmap)  # fmt: skip
    K, k = K.reshape(*batch, T, m, n), k.reshape(*batch, T, m)
    return DifferentiableSolution(x, u, K, k, res.converged, stat, mode, res)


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
