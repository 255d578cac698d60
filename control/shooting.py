"""Direct-shooting optimal control with SPG/ALSPG (Section 3.3.4, Eqs. 3.9–3.12).

Problem (3.9) is reduced to the controls only (3.10):

    min_{u ∈ C_u} c(F(x₀, u), u)  s.t.  hᵢ(F(x₀, u), u) ∈ Cᵢ,

with F(x₀, u) = [x₁, …, x_T] the rollout of x_{t+1} = f(x_t, u_t). The gradient of every term needs
only products ∇_u F(x₀, u)ᵀ y, computed by the backward recursion of (3.11–3.12)
(:func:`adjoint_vjp`) from the per-step Jacobians A_t = ∂f/∂x_t, B_t = ∂f/∂u_t — the big
``(T·dx) × (T·du)`` matrix is never formed.

API
---
- ``rollout(dynamics, x0, u) -> x``: ``x0 (*B, dx)``, ``u (*B, T, du)`` → states ``(*B, T, dx)``
  (x₁ … x_T).
- ``linearize(dynamics, x_prev, u, jacobians=None) -> (A, B)``: ``(*B, T, dx, dx)``,
  ``(*B, T, dx, du)`` at (x_t, u_t), t = 0 … T−1, by ``torch.func.vmap(jacrev(f))`` unless a
  ``jacobians(x, u) -> (A, B)`` callable is given.
- ``adjoint_vjp(A, B, y) -> z``: ∇_u F(x₀, u)ᵀ y for ``y (*B, T, dx)`` (cotangent of x₁ … x_T),
  ``z (*B, T, du)``.
- ``TrajectoryConstraint(fun, set)``: hᵢ(x, u) with ``x (*B, T, dx)``, ``u (*B, T, du)`` →
  ``(*B, *S)`` constrained to the projection set Cᵢ (acting on the last dimension).
- ``solve_shooting(dynamics, x0, u0, cost, constraints=(), control_set=None, ...)`` →
  :class:`ShootingResult` (``u``, ``x``, the solver result, ``converged``, ``n_f``, ``n_j``). Uses
  SPG (Algorithm 2) when there are no constraints, ALSPG (Algorithm 3) otherwise; ``scaling=
  "gauss_newton"`` preconditions SPG with :func:`gauss_newton_diagonal` (box control sets only).

``dynamics(x, u)`` must accept any leading batch dimensions, ``(*, dx), (*, du) -> (*, dx)``
(write it with ``[..., i]`` indexing so that ``torch.func.vmap`` can map it).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from torch import Tensor
from torch.func import jacrev, vmap

from anticipatory.control.projections import Bounds, BoxInside, Projection
from anticipatory.control.scan import affine_recursion, use_scan
from anticipatory.control.spg import ALSPGResult, Constraint, SPGResult, alspg, spg

__all__ = [
    "rollout",
    "linearize",
    "adjoint_vjp",
    "TrajectoryConstraint",
    "ShootingResult",
    "solve_shooting",
    "gauss_newton_diagonal",
    "linear_dynamics",
    "LinearDynamics",
]

Dynamics = Callable[[Tensor, Tensor], Tensor]
Jacobians = Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]


def _check_traj(x0: Tensor, u: Tensor) -> None:
    for name, t in (("x0", x0), ("u", u)):
        if not isinstance(t, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        if not t.is_floating_point():
            raise TypeError(f"{name} must be floating point, got {t.dtype}")
    if x0.ndim < 1:
        raise ValueError(f"x0 must have shape (*B, dx), got {tuple(x0.shape)}")
    if u.ndim < 2 or u.shape[:-2] != x0.shape[:-1]:
        raise ValueError(
            f"u must have shape (*B, T, du) with *B = {tuple(x0.shape[:-1])}, got {tuple(u.shape)}"
        )
    if not (torch.isfinite(x0).all() and torch.isfinite(u).all()):
        raise ValueError("x0 and u must be finite")


class LinearDynamics:
    """x_{t+1} = A x_t + B u_t as a callable ``f(x (*, dx), u (*, du)) -> (*, dx)``.

    Solvers recognise it: its Jacobians are the constant ``A``, ``B`` (never recomputed), and the
    rollouts/adjoints/closed-loop passes are linear recursions (:mod:`anticipatory.control.scan`). ``A``, ``B``
    may require grad (the results are then differentiable in them).

    Args:
        A: ``(dx, dx)``; B: ``(dx, du)``.
    """

    def __init__(self, A: Tensor, B: Tensor) -> None:
        for name, v in (("A", A), ("B", B)):
            if not isinstance(v, Tensor) or not v.is_floating_point():
                raise TypeError(f"{name} must be a floating-point torch.Tensor")
        if A.ndim != 2 or A.shape[0] != A.shape[1] or B.ndim != 2 or B.shape[0] != A.shape[0]:
            raise ValueError(f"A must be (dx, dx) and B (dx, du), got {tuple(A.shape)}, {tuple(B.shape)}")
        self.A, self.B = A, B

    def mats(self, like: Tensor) -> tuple[Tensor, Tensor]:
        """``A``, ``B`` in the dtype/device of ``like``."""
        return self.A.to(like), self.B.to(like)

    def __call__(self, x: Tensor, u: Tensor) -> Tensor:
        A, B = self.mats(x)
        return x @ A.mT + u @ B.mT

    def jacobians(self, x: Tensor, u: Tensor) -> tuple[Tensor, Tensor]:
        """Constant Jacobians expanded (no copy) to ``(*, dx, dx)``, ``(*, dx, du)``."""
        A, B = self.mats(x)
        return A.expand(*x.shape[:-1], *A.shape), B.expand(*x.shape[:-1], *B.shape)


def linear_dynamics(A: Tensor, B: Tensor) -> tuple[LinearDynamics, Jacobians]:
    """x_{t+1} = A x_t + B u_t as a dynamics callable and its constant Jacobians.

    Args:
        A: ``(dx, dx)``; B: ``(dx, du)``.

    Returns:
        ``(f, jacobians)``: a :class:`LinearDynamics` and its ``jacobians`` method.
    """
    f = LinearDynamics(A, B)
    return f, f.jacobians


def rollout(dynamics: Dynamics, x0: Tensor, u: Tensor, recursion: str = "auto") -> Tensor:
    """F(x₀, u) of (3.9): states x₁ … x_T, shape ``(*B, T, dx)`` for ``x0 (*B, dx)``, ``u (*B, T, du)``.

    For :class:`LinearDynamics`, an affine scan (:func:`anticipatory.control.scan.affine_recursion`) when
    ``recursion`` (``"auto"``: by horizon, ``"scan"``, ``"sequential"``) says so.
    """
    if isinstance(dynamics, LinearDynamics) and use_scan(u.shape[-2], u.device, recursion):
        A, B = dynamics.mats(x0)
        return affine_recursion(A, u @ B.mT, x0)
    xs = []
    x = x0
    for t in range(u.shape[-2]):
        x = dynamics(x, u[..., t, :])
        xs.append(x)
    return torch.stack(xs, -2)


def linearize(
    dynamics: Dynamics, x_prev: Tensor, u: Tensor, jacobians: Jacobians | None = None
) -> tuple[Tensor, Tensor]:
    """A_t = ∂f/∂x, B_t = ∂f/∂u at (x_t, u_t): ``(*B, T, dx, dx)``, ``(*B, T, dx, du)``.

    Args:
        x_prev: states x₀ … x_{T−1}, ``(*B, T, dx)``; u: ``(*B, T, du)``.
        jacobians: optional ``(x (*, dx), u (*, du)) -> (A (*, dx, dx), B (*, dx, du))``.
    """
    if jacobians is not None:
        return jacobians(x_prev, u)
    dx, du = x_prev.shape[-1], u.shape[-1]
    lead = x_prev.shape[:-1]
    jac = vmap(jacrev(dynamics, argnums=(0, 1)))
    A, B = jac(x_prev.reshape(-1, dx), u.reshape(-1, du))  # (N, dx, dx), (N, dx, du)
    return A.reshape(*lead, dx, dx), B.reshape(*lead, dx, du)


def adjoint_vjp(A: Tensor, B: Tensor, y: Tensor, recursion: str = "auto") -> Tensor:
    """z = ∇_u F(x₀, u)ᵀ y by the backward recursion of (3.11–3.12), never forming the matrix.

    With λ_{T−1} = y_{T−1}, λ_t = y_t + A_{t+1}ᵀ λ_{t+1} and z_t = B_tᵀ λ_t (y_t is the cotangent of
    x_{t+1}, and A_t, B_t are taken at (x_t, u_t)). The text after (3.12) writes the recursion with
    shifted indices (z̄_{t+1} = y_{t+1} + A_tᵀ z̄_t); the matrix (3.11) fixes the reading used here.

    Args:
        A: ``(*B, T, dx, dx)``; B: ``(*B, T, dx, du)``; y: ``(*B, T, dx)``.
        recursion: ``"auto"`` (scan from :data:`anticipatory.control.scan.SCAN_MIN_HORIZON` steps), ``"scan"`` or
            ``"sequential"``.

    Returns:
        z: ``(*B, T, du)``.
    """
    T = y.shape[-2]
    if A.shape[-3] != T or B.shape[-3] != T:
        raise ValueError(f"A, B and y must share the horizon T = {T}: {tuple(A.shape)}, {tuple(B.shape)}")
    if use_scan(T, y.device, recursion):  # the same recursion as a reversed affine scan (anticipatory.control.scan)
        M = torch.cat([A[..., 1:, :, :].mT, A.new_zeros(A.shape[:-3] + (1,) + A.shape[-2:])], -3)  # A_{t+1}ᵀ
        lam = affine_recursion(M, y, reverse=True)  # (*B, T, dx)
        return (lam.unsqueeze(-2) @ B).squeeze(-2)
    lams = [y[..., T - 1, :]]
    for t in range(T - 2, -1, -1):
        # λ_t = y_t + A_{t+1}ᵀ λ_{t+1}, written as the row vector λ_{t+1}ᵀ A_{t+1}
        lams.append(y[..., t, :] + (lams[-1].unsqueeze(-2) @ A[..., t + 1, :, :]).squeeze(-2))
    lam = torch.stack(lams[::-1], -2)  # (*B, T, dx)
    return (lam.unsqueeze(-2) @ B).squeeze(-2)  # z_t = B_tᵀ λ_t, (*B, T, du)


@dataclass(frozen=True)
class TrajectoryConstraint:
    """hᵢ(x, u) ∈ Cᵢ of (3.10), with ``x (*B, T, dx)`` (x₁ … x_T) and ``u (*B, T, du)``.

    ``fun`` returns ``(*B, *S)``; the set's projection acts on the last dimension (e.g. positions
    ``(*B, T, 2)`` constrained outside a rectangle at every time step).
    """

    fun: Callable[[Tensor, Tensor], Tensor]
    set: Projection
    name: str = ""


@dataclass
class ShootingResult:
    """Result of :func:`solve_shooting`.

    Attributes:
        u: ``(*B, T, du)`` (the solver's optimum, detached); x: ``(*B, T, dx)`` (x₁ … x_T); cost:
        ``(*B,)`` — x and cost come from a final rollout from the given ``x0`` that is graph-connected
        when grad mode is on (to x0 and tensors the callables close over); converged, n_f, n_j:
        ``(*B,)``; solver: the underlying :class:`~anticipatory.control.spg.SPGResult` or
        :class:`~anticipatory.control.spg.ALSPGResult` (decision variable flattened to ``(*B, T·du)``).
    """

    u: Tensor
    x: Tensor
    cost: Tensor
    converged: Tensor
    n_f: Tensor
    n_j: Tensor
    solver: SPGResult | ALSPGResult


def _linearized_rollout(dynamics: Dynamics, x0: Tensor, u: Tensor, jacobians: Jacobians | None):
    """States x₁ … x_T (no grad) and the Jacobians A_t, B_t at (x_t, u_t), t = 0 … T−1."""
    with torch.no_grad():
        xs = rollout(dynamics, x0, u)
    A, B = linearize(dynamics, torch.cat([x0.unsqueeze(-2), xs[..., :-1, :]], -2), u, jacobians)
    return xs, A, B


def gauss_newton_diagonal(
    dynamics: Dynamics,
    x0: Tensor,
    u: Tensor,
    cost: Callable[[Tensor, Tensor], Tensor],
    jacobians: Jacobians | None = None,
) -> Tensor:
    """Diagonal of the Gauss–Newton Hessian of the shooting objective (3.10) at ``u``, ``(*B, T, du)``.

    For a cost that is a sum of per-step terms (block-diagonal Hessian in time: ``H_s = ∂²c/∂x_s²``,
    ``R_t = ∂²c/∂u_t²``), ``∇²_u c(F(x₀, u), u) ≈ Jᵀ blkdiag(H) J + blkdiag(R)`` with ``J = ∇_u F``;
    its diagonal is ``diag(R_t + B_tᵀ N_{t+1} B_t)`` with ``N_T = H_T`` and
    ``N_s = H_s + A_sᵀ N_{s+1} A_s`` (one backward recursion; exact for linear dynamics and a
    quadratic cost). The blocks come from ``dx + du`` Hessian-vector products (a probe ``e_i`` at every
    step at once, valid because the cost is separable in time). Used as ``1 / diag`` for
    :func:`anticipatory.control.spg.spg`'s ``scale`` (a Jacobi-preconditioned SPG: controls early in the horizon
    move many states, so the Hessian's diagonal spans orders of magnitude along the horizon).

    Args:
        dynamics: f; x0 ``(*B, dx)``; u ``(*B, T, du)``; cost ``c(x (*B, T, dx), u (*B, T, du)) -> (*B,)``;
        jacobians: optional analytic Jacobians of f (see :func:`linearize`).
    """
    x0, u = x0.detach(), u.detach()
    xs, A, B = _linearized_rollout(dynamics, x0, u, jacobians)
    dx, du = xs.shape[-1], u.shape[-1]
    with torch.enable_grad():
        xl, ul = xs.clone().requires_grad_(True), u.clone().requires_grad_(True)
        gx, gu = torch.autograd.grad(cost(xl, ul).sum(), (xl, ul), create_graph=True)
        cols = []
        for i in range(dx):  # H_s e_i at every step s
            (h,) = torch.autograd.grad((gx[..., i]).sum(), xl, retain_graph=True, allow_unused=True)
            cols.append(torch.zeros_like(xs) if h is None else h)
        R = []
        for j in range(du):
            h = torch.autograd.grad((gu[..., j]).sum(), ul, retain_graph=True, allow_unused=True)[0]
            R.append(torch.zeros_like(u[..., 0]) if h is None else h[..., j])
    H = torch.stack(cols, -1).detach()  # (*B, T, dx, dx): H[..., s, k, i] = (H_s)_{ki}
    r = torch.stack(R, -1).detach()  # (*B, T, du)
    T = u.shape[-2]
    N = H[..., T - 1, :, :]
    diag = [None] * T
    for t in range(T - 1, -1, -1):
        if t < T - 1:
            N = H[..., t, :, :] + A[..., t + 1, :, :].mT @ N @ A[..., t + 1, :, :]
        Bt = B[..., t, :, :]
        diag[t] = r[..., t, :] + ((N @ Bt) * Bt).sum(-2)
    return torch.stack(diag, -2)


def solve_shooting(
    dynamics: Dynamics,
    x0: Tensor,
    u0: Tensor,
    cost: Callable[[Tensor, Tensor], Tensor],
    constraints: Sequence[TrajectoryConstraint] = (),
    control_set: Projection | None = None,
    jacobians: Jacobians | None = None,
    scaling: str | None = None,
    **solver_options: float,
) -> ShootingResult:
    """Direct-shooting optimal control (3.10) with SPG (unconstrained) or ALSPG (constrained).

    Args:
        dynamics: f, ``(*, dx), (*, du) -> (*, dx)``.
        x0: ``(*B, dx)``; u0: ``(*B, T, du)`` initial controls.
        cost: c(x, u): ``(*B, T, dx), (*B, T, du) -> (*B,)``.
        constraints: :class:`TrajectoryConstraint` list (state/control constraints as projections).
        control_set: C_u, a projection acting on each ``u_t`` (``(*B, T, du)``), or None.
        jacobians: optional analytic Jacobians of f (see :func:`linearize`).
        scaling: None, or ``"gauss_newton"``: SPG in the metric of the inverse Gauss–Newton diagonal at
            ``u0`` (:func:`gauss_newton_diagonal`; for a cost separable in time). Only without
            ``constraints`` (SPG) and with ``control_set`` None or a box
            (:class:`~anticipatory.control.projections.BoxInside`), where the scaled projection stays exact.
        solver_options: forwarded to :func:`anticipatory.control.spg.spg` / :func:`anticipatory.control.spg.alspg`.

    Returns:
        :class:`ShootingResult`.
    """
    _check_traj(x0, u0)
    for i, c in enumerate(constraints):
        if not isinstance(c, TrajectoryConstraint):
            raise TypeError(f"constraints[{i}] must be a TrajectoryConstraint, got {type(c).__name__}")
    x0_in, x0 = x0, x0.detach()  # the solver runs on detached values; the returned x, cost use x0_in
    T, du = u0.shape[-2], u0.shape[-1]

    def unflat(v: Tensor) -> Tensor:
        return v.reshape(*v.shape[:-1], T, du)

    def flat(v: Tensor) -> Tensor:
        return v.reshape(*v.shape[:-2], T * du)

    last: list = [None, None]  # rollout cache: f and every hᵢ of one evaluation share one rollout

    def states(v: Tensor) -> Tensor:
        if last[0] is not v:
            last[0], last[1] = v, rollout(dynamics, x0, unflat(v))
        return last[1]

    def objective(v: Tensor) -> Tensor:
        return cost(states(v), unflat(v))

    def gfun(c: TrajectoryConstraint) -> Callable[[Tensor], Tensor]:
        return lambda v: c.fun(states(v), unflat(v))

    def value_and_vjp(v: Tensor):
        u = unflat(v.detach())
        xs, A, B = _linearized_rollout(dynamics, x0, u, jacobians)  # (*B, T, dx), Jacobians along it
        with torch.enable_grad():
            xl = xs.clone().requires_grad_(True)
            ul = u.clone().requires_grad_(True)
            fx = cost(xl, ul)
            hs = [c.fun(xl, ul) for c in constraints]

        def pullback(cots: list[Tensor]) -> Tensor:
            with torch.enable_grad():
                total = fx.sum() + sum(((h * c.detach()).sum() for h, c in zip(hs, cots)), fx.new_zeros(()))
                gx, gu = torch.autograd.grad(total, (xl, ul), allow_unused=True)
            gx = torch.zeros_like(xs) if gx is None else gx
            gu = torch.zeros_like(u) if gu is None else gu
            # Eq. (3.11–3.12): ∂/∂u of terms through x, plus their direct dependence on u
            return flat(adjoint_vjp(A, B, gx) + gu)

        return fx.detach(), [h.detach() for h in hs], pullback

    proj_u = None
    if control_set is not None:
        cs = control_set

        def proj_u(v: Tensor) -> Tensor:
            return flat(cs.project(unflat(v)))

        proj_u.separable = isinstance(cs, (BoxInside, Bounds))  # a box stays a box when flattened

    if scaling not in (None, "gauss_newton"):
        raise ValueError(f"scaling must be None or 'gauss_newton', got {scaling!r}")
    if scaling is not None and len(constraints) > 0:
        raise ValueError("scaling is available for SPG (no constraints) only")
    v0 = flat(u0.detach())
    if len(constraints) == 0:

        def grad(v: Tensor) -> Tensor:
            return value_and_vjp(v)[2]([])

        if scaling is not None:
            d = gauss_newton_diagonal(dynamics, x0, u0, cost, jacobians)
            d = torch.maximum(d, 1e-12 * d.amax((-1, -2), keepdim=True).clamp(min=1e-300))
            solver_options = {**solver_options, "scale": flat(1.0 / d)}
        res: SPGResult | ALSPGResult = spg(objective, v0, proj_u, grad, **solver_options)
    else:
        cons = [Constraint(gfun(c), c.set, c.name) for c in constraints]
        res = alspg(objective, v0, cons, proj_u, value_and_vjp=value_and_vjp, **solver_options)
    u = unflat(res.x)
    # Final rollout with autograd when grad mode is on (issue 15): x and cost are graph-connected to
    # x0 and to tensors the callables close over, at the solver's (detached) optimum u.
    xs = rollout(dynamics, x0_in, u)
    c_final = cost(xs, u)

    return ShootingResult(u, xs, c_final, res.converged, res.n_f, res.n_j, res)
