"""Spectral projected gradient (SPG) and augmented-Lagrangian SPG (ALSPG), Chapter 3.

Everything is batched over independent problems: the decision variable has shape ``(*B, n)`` and
every problem keeps its own spectral step, line search, multipliers, penalties, counters and
convergence flag. Problems that have converged are frozen while the others continue.

API
---
``nonmonotone_line_search(fun, x, d, f_x, g_x, f_max, ...)``
    Algorithm 1 (β = 1e−4, safeguarded quadratic interpolation) for a batch of search directions.

``spg(fun, x0, project=None, grad=None, ...) -> SPGResult``
    Algorithm 2: min f(x) s.t. x ∈ C (Eq. 3.2). ``fun(x: (*B, n)) -> (*B,)``; ``project`` is a
    :class:`anticipatory.control.projections.Projection` or a callable ``(*B, n) -> (*B, n)`` (None:
    unconstrained); ``grad(x) -> (*B, n)`` defaults to autograd of ``fun``. Alternating spectral
    steps (3.5), initial-step heuristic, stopping test ‖Π(x − ∇f) − x‖_∞ ≤ ε.

``alspg(fun, x0, constraints=(), domain=None, value_and_vjp=None, ...) -> ALSPGResult``
    Algorithm 3 on problems of the form (3.6): min_{x ∈ D} f(x) s.t. gᵢ(x) ∈ Cᵢ. ``constraints`` is a
    sequence of :class:`Constraint` ``(fun=gᵢ, set=Cᵢ)`` with ``gᵢ(x: (*B, n)) -> (*B, *Sᵢ)`` (the
    set's projection acts on the last dimension). Equality constraints h(x) = 0 are
    :func:`equality_constraint` (a :class:`~anticipatory.control.projections.ZeroSet`); inequalities g(x) ≤ 0 are
    turned into equalities by Theorem 1 with :func:`inequality_constraint` (``InequalityMode``
    ``COMBINED``: one constraint Σᵢ max(0, gᵢ(x)) = 0; ``SEPARATE``: max(0, gᵢ(x)) = 0 for each i, each
    with its own multiplier). The gradient of the augmented Lagrangian (3.7) uses (3.8): no gradient
    of any projection is needed. By default it is obtained by one autograd backward pass of
    f(x) + Σᵢ ⟨gᵢ(x), cᵢ⟩ with the cotangents cᵢ = ρᵢ rᵢ held constant; a problem with a structured
    Jacobian (e.g. the direct-shooting adjoint recursion of :mod:`anticipatory.control.shooting`) passes
    ``value_and_vjp(x) -> (f(x), [gᵢ(x)], pullback)`` with ``pullback(cotangents) = ∇f(x) + Σᵢ Jᵢᵀ cᵢ``.

Counters: ``n_f`` counts evaluations of the objective (for ALSPG: of the augmented Lagrangian,
i.e. of f and every gᵢ together), ``n_j`` counts gradient (Jacobian-transpose product) evaluations.
Non-convergence is reported through ``converged`` (never raised); NaN/inf in ``x0`` or in the
first evaluation raises ``ValueError``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch import Tensor

from anticipatory.control.options import Option
from anticipatory.control.projections import Bounds, BoxInside, Projection, ZeroSet

__all__ = [
    "Constraint",
    "InequalityMode",
    "SPGResult",
    "ALSPGResult",
    "nonmonotone_line_search",
    "spectral_step",
    "spg",
    "alspg",
    "equality_constraint",
    "inequality_constraint",
]

ProjectFn = Callable[[Tensor], Tensor]
ValueAndVJP = Callable[[Tensor], tuple[Tensor, list[Tensor], Callable[[list[Tensor]], Tensor]]]


class InequalityMode(Option):
    """How Theorem 1 turns inequalities gᵢ(x) ≤ 0 into equalities (Section 3.3.3)."""

    __option__ = "mode"

    COMBINED = "combined"  # one equality h(x) = Σᵢ max(0, gᵢ(x)) = 0
    SEPARATE = "separate"  # M equalities hᵢ(x) = max(0, gᵢ(x)) = 0



@dataclass(frozen=True)
class Constraint:
    """A projection constraint g(x) ∈ C of problem (3.6).

    Attributes:
        fun: g, mapping ``x: (*B, n)`` to ``(*B, *S)``; ``set.project`` acts on the last dimension.
        set: the set C (any :class:`~anticipatory.control.projections.Projection`).
        name: label used in the history.
    """

    fun: Callable[[Tensor], Tensor]
    set: Projection
    name: str = ""


def equality_constraint(h: Callable[[Tensor], Tensor], name: str = "eq") -> Constraint:
    """h(x) = 0 as the projection constraint h(x) ∈ {0} (Section 3.3.2)."""
    return Constraint(h, ZeroSet(), name)


def inequality_constraint(
    g: Callable[[Tensor], Tensor],
    mode: InequalityMode | str = InequalityMode.COMBINED,
    name: str = "ineq",
) -> Constraint:
    """Inequalities g(x) ≤ 0 (``g: (*B, n) -> (*B, M)``) as equalities by Theorem 1.

    ``COMBINED``: h(x) = Σᵢ max(0, gᵢ(x)), shape ``(*B, 1)``, one multiplier. ``SEPARATE``:
    hᵢ(x) = max(0, gᵢ(x)), shape ``(*B, M)``, one multiplier per inequality. Both are zero exactly
    when all gᵢ(x) ≤ 0 (Theorem 1); the first is cheaper per iteration, the second keeps each
    constraint's gradient direction (the trade-off of Section 3.3.3).

    Note: with h = max(0, g) the augmented-Lagrangian term ρ/2 (h + λ/ρ)² = λh + ρh²/2 + const is an
    exact, nonsmooth (L1-type) penalty: at an active constraint the subproblem's minimiser sits on
    the kink of h, where SPG reaches a feasible, near-optimal point but may not meet the projected-
    gradient test. The smooth alternative is the projection constraint ``Constraint(g,
    Bounds(upper=0))`` (the standard augmented Lagrangian for inequalities).
    """
    mode = InequalityMode.parse(mode)

    if mode is InequalityMode.COMBINED:

        def h(x: Tensor) -> Tensor:
            return torch.relu(g(x)).sum(-1, keepdim=True)

    else:

        def h(x: Tensor) -> Tensor:
            return torch.relu(g(x))

    return Constraint(h, ZeroSet(), name)


@dataclass
class SPGResult:
    """Result of :func:`spg` (batch shape ``*B``).

    Attributes:
        x: solution ``(*B, n)``; f: objective at x ``(*B,)``; converged: ``(*B,)`` bool (projected
        gradient test met); iterations, n_f, n_j: ``(*B,)`` int64 counters; history: per
        iteration ``{"f": (K, *B), "pg": (K, *B)}`` (values after a problem stops are repeated).
    """

    x: Tensor
    f: Tensor
    converged: Tensor
    iterations: Tensor
    n_f: Tensor
    n_j: Tensor
    history: dict[str, Tensor] = field(default_factory=dict)


@dataclass
class ALSPGResult:
    """Result of :func:`alspg` (batch shape ``*B``).

    Attributes:
        x: ``(*B, n)``; f: objective f(x) ``(*B,)``; converged: ``(*B,)`` (last subproblem converged
        and every constraint violation ‖gᵢ(x) − Πᵢ(gᵢ(x))‖_∞ ≤ ``eps_con``); iterations: outer
        iterations ``(*B,)``; inner_iterations: total SPG iterations ``(*B,)``; n_f, n_j: ``(*B,)``;
        violation: ``(*B, p)`` final per-constraint violation; lam: multipliers, one ``(*B, *Sᵢ)``
        per constraint; rho: ``(*B, p)`` penalties; history: per outer iteration ``{"f": (K, *B),
        "violation": (K, *B, p), "rho": (K, *B, p), "n_f": (K, *B), "n_j": (K, *B)}``.
    """

    x: Tensor
    f: Tensor
    converged: Tensor
    iterations: Tensor
    inner_iterations: Tensor
    n_f: Tensor
    n_j: Tensor
    violation: Tensor
    lam: list[Tensor]
    rho: Tensor
    history: dict[str, Tensor] = field(default_factory=dict)


# ----------------------------------------------------------------------------- validation helpers


def _check_x0(x0: Tensor) -> None:
    if not isinstance(x0, Tensor):
        raise TypeError(f"x0 must be a torch.Tensor, got {type(x0).__name__}")
    if not x0.is_floating_point():
        raise TypeError(f"x0 must be a floating-point tensor, got {x0.dtype}")
    if x0.ndim < 1 or x0.shape[-1] == 0:
        raise ValueError(f"x0 must have shape (*B, n) with n >= 1, got {tuple(x0.shape)}")
    if not torch.isfinite(x0).all():
        raise ValueError("x0 contains NaN or inf")


def _check_positive(**kw: float) -> None:
    for k, v in kw.items():
        if not (v > 0):
            raise ValueError(f"{k} must be > 0, got {v!r}")


def _as_project(project: Projection | ProjectFn | None, name: str) -> ProjectFn:
    if project is None:
        return lambda z: z
    if isinstance(project, Projection):
        return project.project
    if callable(project):
        return project
    raise TypeError(f"{name} must be a Projection, a callable or None, got {type(project).__name__}")


def _bdot(a: Tensor, b: Tensor) -> Tensor:
    """Per-problem inner product over the last dimension: ``(*B, n), (*B, n) -> (*B,)``."""
    return (a * b).sum(-1)


# ----------------------------------------------------------------------------- Algorithm 1


def nonmonotone_line_search(
    fun: Callable[[Tensor], Tensor],
    x: Tensor,
    d: Tensor,
    f_x: Tensor,
    g_x: Tensor,
    f_max: Tensor,
    active: Tensor | None = None,
    beta: float = 1e-4,
    max_steps: int = 60,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """Nonmonotone line search, Algorithm 1, batched.

    Finds α with f(x + αd) ≤ f_max + αβc, c = ∇f(x)ᵀd, starting from α = 1. On failure the trial
    step is replaced by the quadratic-interpolation minimiser ᾱ = −½α²c / (f(x + αd) − f(x) − αc)
    when it lies in [0.1α, 0.9α], else by α/2. Algorithm 1 prints the safeguard as 0.1 ≤ ᾱ ≤ 0.9;
    with α = 1 at the first trial both readings coincide, and we keep the interval relative to the
    current α afterwards (as in Birgin et al.'s SPG2) so that interpolation can also act below 0.1.

    Args:
        fun: ``(*B, n) -> (*B,)``; x, d, g_x: ``(*B, n)``; f_x, f_max: ``(*B,)``; active: ``(*B,)``
            bool, problems to search for (others keep ``x``).

    Returns:
        x_new ``(*B, n)``, f_new ``(*B,)``, alpha ``(*B,)``, n_evals ``(*B,)`` int64,
        success ``(*B,)`` bool (failed problems keep ``x`` and ``f_x``).
    """
    if active is None:
        active = torch.ones(f_x.shape, dtype=torch.bool, device=x.device)
    c = _bdot(g_x, d)
    alpha = torch.ones_like(f_x)
    n_evals = active.long()
    x_t = torch.where(active.unsqueeze(-1), x + d, x)
    f_t = torch.where(active, fun(x_t), f_x)
    searching = active.clone()
    for _ in range(max_steps):
        ok = f_t <= f_max + alpha * beta * c  # False for NaN
        searching = searching & ~ok
        if not bool(searching.any()):
            break
        denom = f_t - f_x - alpha * c
        abar = -0.5 * alpha**2 * c / denom
        safe = torch.isfinite(abar) & (abar >= 0.1 * alpha) & (abar <= 0.9 * alpha)
        alpha = torch.where(searching, torch.where(safe, abar, 0.5 * alpha), alpha)
        x_t = torch.where(searching.unsqueeze(-1), x + alpha.unsqueeze(-1) * d, x_t)
        f_new = fun(x_t)
        f_t = torch.where(searching, f_new, f_t)
        n_evals = n_evals + searching.long()
    failed = searching & ~(f_t <= f_max + alpha * beta * c)
    success = active & ~failed
    x_new = torch.where(success.unsqueeze(-1), x_t, x)
    f_new = torch.where(success, f_t, f_x)
    return x_new, f_new, alpha, n_evals, success


def spectral_step(
    s: Tensor, y: Tensor, gamma_min: float = 1e-10, gamma_max: float = 1e10, scale: Tensor | None = None
) -> Tensor:
    """Alternating spectral step of Algorithm 2 from (3.5), batched: ``(*B, n), (*B, n) -> (*B,)``.

    γ⁽¹⁾ = sᵀs/sᵀy, γ⁽²⁾ = sᵀy/yᵀy; γ = γ⁽²⁾ if γ⁽¹⁾ < 2γ⁽²⁾ else γ⁽¹⁾ − ½γ⁽²⁾. When sᵀy ≤ 0 (no
    positive curvature along s; Algorithm 2 does not say) we take γ_max as in Birgin et al.'s SPG.
    The result is clipped to [γ_min, γ_max]. With a diagonal ``scale`` D ``(*B, n)`` (see
    :func:`spg`) the same steps in the variables ``D^{-1/2} x``: ``sᵀD⁻¹s/sᵀy`` and ``sᵀy/yᵀDy``.
    """
    sts = _bdot(s, s) if scale is None else _bdot(s, s / scale)
    sty = _bdot(s, y)
    yty = _bdot(y, y) if scale is None else _bdot(y, y * scale)
    pos = sty > 0
    safe_sty = torch.where(pos, sty, torch.ones_like(sty))
    g1 = sts / safe_sty
    g2 = sty / torch.where(yty > 0, yty, torch.ones_like(yty))
    gamma = torch.where(g1 < 2 * g2, g2, g1 - 0.5 * g2)
    gamma = torch.where(pos & torch.isfinite(gamma), gamma, torch.full_like(gamma, gamma_max))
    return gamma.clamp(gamma_min, gamma_max)


# ----------------------------------------------------------------------------- Algorithm 2


@dataclass
class _SPGState:
    x: Tensor
    f: Tensor
    converged: Tensor
    iterations: Tensor
    n_f: Tensor
    n_j: Tensor
    f_hist: list[Tensor]
    pg_hist: list[Tensor]


def _spg_core(
    fun: Callable[[Tensor], Tensor],
    grad: Callable[[Tensor], Tensor],
    proj: ProjectFn,
    x0: Tensor,
    active0: Tensor,
    eps: float,
    max_iter: int,
    memory: int,
    beta: float,
    gamma_min: float,
    gamma_max: float,
    gamma_small: float,
    max_ls: int,
    check_first: bool = False,
    scale: Tensor | None = None,
    on_iterate: Callable[[Tensor, Tensor, Tensor], None] | None = None,
) -> _SPGState:
    """Algorithm 2 on a batch; problems with ``active0 == False`` are left untouched; ``scale``: the
    diagonal metric of :func:`spg` (None: Euclidean); ``on_iterate(x, n_f, n_j)``: called after every
    iteration with the iterates and this call's counters."""
    D = 1.0 if scale is None else scale
    bs = x0.shape[:-1]
    zeros = torch.zeros(bs, dtype=torch.long, device=x0.device)
    n_f, n_j, iters = zeros.clone(), zeros.clone(), zeros.clone()
    x = torch.where(active0.unsqueeze(-1), proj(x0), x0)
    fx = fun(x)
    gx = grad(x)
    n_f += active0.long()
    n_j += active0.long()
    if check_first and not (torch.isfinite(fx[active0]).all() and torch.isfinite(gx[active0]).all()):
        raise ValueError("the objective or its gradient is NaN/inf at x0")
    # Initial spectral step heuristic (Section 3.3.1): x̄₀ = x₀ − γ_small ∇f(x₀), one more gradient.
    xb = x - gamma_small * D * gx
    gb = grad(xb)
    n_j += active0.long()
    gamma = spectral_step(xb - x, gb - gx, gamma_min, gamma_max, scale)
    hist = fx.unsqueeze(-1).expand(*bs, memory).clone()  # last M objective values
    active = active0.clone()
    converged = torch.zeros_like(active0)
    f_hist, pg_hist = [], []
    for _ in range(max_iter + 1):
        pg = (proj(x - gx) - x).abs().amax(-1)  # stopping test of Algorithm 2
        newly = active & (pg <= eps)
        converged = converged | newly
        active = active & ~newly
        f_hist.append(fx)
        pg_hist.append(pg)
        if not bool(active.any()) or int(iters.max()) >= max_iter:
            break
        d = proj(x - gamma.unsqueeze(-1) * D * gx) - x  # Eq. (3.4) (in the metric D⁻¹ when scaled)
        x_new, f_new, _, n_ls, ok = nonmonotone_line_search(
            fun, x, d, fx, gx, hist.amax(-1), active, beta, max_ls
        )
        n_f += n_ls
        g_new = grad(x_new)
        n_j += ok.long()
        gamma_new = spectral_step(x_new - x, g_new - gx, gamma_min, gamma_max, scale)
        m = ok.unsqueeze(-1)
        x = torch.where(m, x_new, x)
        gx = torch.where(m, g_new, gx)
        fx = torch.where(ok, f_new, fx)
        gamma = torch.where(ok, gamma_new, gamma)
        hist = torch.where(m, torch.cat([hist[..., 1:], fx.unsqueeze(-1)], -1), hist)
        iters += active.long()
        active = active & ok  # a failed line search stops that problem (not converged)
        if on_iterate is not None:
            on_iterate(x, n_f, n_j)
    return _SPGState(x, fx, converged, iters, n_f, n_j, f_hist, pg_hist)


def _check_scale(scale: Tensor, x0: Tensor, project) -> Tensor:
    """``scale`` broadcast to ``x0``'s shape; positive, finite, and only with a separable projection."""
    if not isinstance(scale, Tensor) or not scale.is_floating_point():
        raise TypeError(f"scale must be a floating-point torch.Tensor, got {type(scale).__name__}")
    if not (project is None or isinstance(project, (BoxInside, Bounds)) or getattr(project, "separable", False)):
        raise ValueError(
            "scale (a diagonal metric) keeps the projection exact only for separable sets: project must be "
            f"None, Bounds, BoxInside or a callable with separable = True, got {type(project).__name__}"
        )
    if not bool(torch.isfinite(scale).all()) or not bool((scale > 0).all()):
        raise ValueError("scale must be positive and finite")
    try:
        return scale.to(x0).expand_as(x0)
    except RuntimeError as e:
        raise ValueError(f"scale must broadcast to x0's shape {tuple(x0.shape)}, got {tuple(scale.shape)}") from e


def _autograd_grad(fun: Callable[[Tensor], Tensor]) -> Callable[[Tensor], Tensor]:
    def grad(x: Tensor) -> Tensor:
        with torch.enable_grad():
            xr = x.detach().requires_grad_(True)
            (g,) = torch.autograd.grad(fun(xr).sum(), xr)  # problems are independent
        return g

    return grad


def spg(
    fun: Callable[[Tensor], Tensor],
    x0: Tensor,
    project: Projection | ProjectFn | None = None,
    grad: Callable[[Tensor], Tensor] | None = None,
    *,
    eps: float = 1e-5,
    max_iter: int = 1000,
    memory: int = 10,
    beta: float = 1e-4,
    gamma_min: float = 1e-10,
    gamma_max: float = 1e10,
    gamma_small: float = 1e-7,
    max_line_search: int = 60,
    scale: Tensor | None = None,
    iterate_callback: Callable[[Tensor, Tensor, Tensor], None] | None = None,
) -> SPGResult:
    """Spectral projected gradient descent, Algorithm 2, on min f(x) s.t. x ∈ C (Eq. 3.2).

    ``scale`` (beyond the thesis, issue 12): a positive diagonal D ``(*B, n)`` (e.g. the inverse of a
    Hessian diagonal, :func:`anticipatory.control.shooting.gauss_newton_diagonal`). Algorithm 2 then runs on
    ``y = D^{-1/2} x``: steps ``Π(x − γ D ∇f) − x`` and the spectral steps of
    :func:`spectral_step` in that metric. The projection stays exact only when C is separable — a
    box, whose projection in any diagonal metric is the same clipping — so ``scale`` needs
    ``project`` to be None, :class:`~anticipatory.control.projections.Bounds`,
    :class:`~anticipatory.control.projections.BoxInside`, or a callable with the
    attribute ``separable = True``; anything else raises ``ValueError``. The stopping test is the
    unscaled one below, so scaled and unscaled runs stop by the same rule.

    Args:
        fun: objective ``(*B, n) -> (*B,)``; each problem's value may depend only on its own row.
        x0: ``(*B, n)`` starting point (projected onto C first).
        project: the set C (Projection or callable ``(*B, n) -> (*B, n)``); None = unconstrained.
        grad: ``(*B, n) -> (*B, n)``; None = autograd of ``fun``.
        eps: tolerance of the projected-gradient stopping test ‖Π(x − ∇f(x)) − x‖_∞ ≤ ε.
        max_iter: iteration limit; memory: M of the nonmonotone line search; beta: its β;
        gamma_min, gamma_max: spectral step safeguards; gamma_small: step of the initial heuristic.
        iterate_callback: optional ``callback(x (*B, n), n_f (*B,), n_j (*B,))`` called after every
            iteration with the current iterates and the counters so far (e.g. to record cost curves
            or to stop by an outside rule by raising; the callback must not modify its arguments).

    Returns:
        :class:`SPGResult`.
    """
    _check_x0(x0)
    _check_positive(eps=eps, memory=memory, beta=beta, gamma_small=gamma_small)
    proj = _as_project(project, "project")
    if scale is not None:
        scale = _check_scale(scale, x0, project)
    g = grad if grad is not None else _autograd_grad(fun)
    active = torch.ones(x0.shape[:-1], dtype=torch.bool, device=x0.device)
    st = _spg_core(
        fun, g, proj, x0.detach(), active, eps, max_iter, int(memory), beta,
        gamma_min, gamma_max, gamma_small, max_line_search, check_first=True, scale=scale,
        on_iterate=iterate_callback,
    )  # fmt: skip
    hist = {"f": torch.stack(st.f_hist), "pg": torch.stack(st.pg_hist)}
    return SPGResult(st.x, st.f, st.converged, st.iterations, st.n_f, st.n_j, hist)


# ----------------------------------------------------------------------------- Algorithm 3


def _flat_norm(t: Tensor, nb: int, ord: float = 2.0) -> Tensor:
    """Norm over all non-batch dimensions: ``(*B, *S) -> (*B,)``."""
    flat = t.reshape(*t.shape[:nb], -1)
    if ord == float("inf"):
        return flat.abs().amax(-1) if flat.shape[-1] else flat.new_zeros(flat.shape[:-1])
    return flat.norm(dim=-1)


def _bcast(v: Tensor, like: Tensor) -> Tensor:
    """Per-problem ``(*B,)`` values reshaped to broadcast with ``(*B, *S)``."""
    return v.reshape(*v.shape, *([1] * (like.ndim - v.ndim)))


def _default_value_and_vjp(
    fun: Callable[[Tensor], Tensor], constraints: Sequence[Constraint]
) -> ValueAndVJP:
    def value_and_vjp(x: Tensor) -> tuple[Tensor, list[Tensor], Callable[[list[Tensor]], Tensor]]:
        with torch.enable_grad():
            xr = x.detach().requires_grad_(True)
            fx = fun(xr)
            gs = [c.fun(xr) for c in constraints]

        def pullback(cots: list[Tensor]) -> Tensor:
            # Eq. (3.8): ∇f + Σ Jᵢᵀ cᵢ with cᵢ held constant (no gradient of the projection).
            with torch.enable_grad():
                total = fx.sum() + sum(((g * c.detach()).sum() for g, c in zip(gs, cots)), fx.new_zeros(()))
                (gr,) = torch.autograd.grad(total, xr, allow_unused=True)
            return torch.zeros_like(xr) if gr is None else gr

        return fx.detach(), [g.detach() for g in gs], pullback

    return value_and_vjp


def alspg(
    fun: Callable[[Tensor], Tensor],
    x0: Tensor,
    constraints: Sequence[Constraint] = (),
    domain: Projection | ProjectFn | None = None,
    *,
    value_and_vjp: ValueAndVJP | None = None,
    eps: float = 1e-5,
    eps_con: float = 1e-5,
    eps_delta: float = 1e-10,
    max_outer: int = 50,
    max_inner: int = 500,
    rho0: float = 0.1,
    rho_factor: float = 10.0,
    rho_max: float = 1e8,
    tau: float = 0.5,
    memory: int = 10,
    beta: float = 1e-4,
    gamma_min: float = 1e-10,
    gamma_max: float = 1e10,
    gamma_small: float = 1e-7,
    max_line_search: int = 60,
    callback: Callable[[int, Tensor], None] | None = None,
    iterate_callback: Callable[[Tensor, Tensor, Tensor], None] | None = None,
) -> ALSPGResult:
    """Augmented-Lagrangian SPG, Algorithm 3, on min_{x∈D} f(x) s.t. gᵢ(x) ∈ Cᵢ (Eq. 3.6).

    Each outer iteration minimises the augmented Lagrangian (3.7)
    L(x) = f(x) + Σᵢ ρᵢ/2 ‖gᵢ(x) + λᵢ/ρᵢ − Πᵢ(gᵢ(x) + λᵢ/ρᵢ)‖² over D with SPG (Algorithm 2), using
    the gradient ∇L = ∇f + Σᵢ ρᵢ ∇gᵢᵀ rᵢ, rᵢ = gᵢ + λᵢ/ρᵢ − Πᵢ(gᵢ + λᵢ/ρᵢ) (from (3.8); the printed
    derivative carries a spurious factor ½, the gradient of ρ/2‖r‖² is ρ∇gᵀr). Then, per constraint,
    λᵢ ← ρᵢ rᵢ and ρᵢ ← 10ρᵢ unless Vᵢ = ‖gᵢ(x) − Πᵢ(gᵢ(x) + λᵢ/ρᵢ)‖ did not increase. Vᵢ is
    evaluated with the multiplier and penalty that defined the subproblem (λ_k, ρ_k); the printed
    V(x_{k+1}, λ_{k+1}, ρ_{k+1}) would make ρ_{k+1} depend on itself. The outer loop of Algorithm 3
    runs "while ‖ΔL‖ > ε"; a problem is declared converged when it is feasible,
    ‖gᵢ(x) − Πᵢ(gᵢ(x))‖_∞ ≤ ``eps_con`` for all i, and either its subproblem met the projected-
    gradient test (ε = ``eps``) or the change ΔL of the subproblem's optimal value between two outer
    iterations is at most ``eps_delta``·(1 + |L|) (the printed test; it also ends problems whose
    subproblem is nonsmooth, e.g. Theorem 1 constraints, where the gradient test cannot be met).

    Args:
        fun: objective ``(*B, n) -> (*B,)``.
        x0: ``(*B, n)``.
        constraints: :class:`Constraint` list (gᵢ: ``(*B, n) -> (*B, *Sᵢ)``, Cᵢ).
        domain: D (Projection or callable ``(*B, n) -> (*B, n)``), None = ℝⁿ.
        value_and_vjp: optional ``x -> (f(x) (*B,), [gᵢ(x)], pullback)``, where
            ``pullback([cᵢ]) = ∇f(x) + Σᵢ ∇gᵢ(x)ᵀ cᵢ`` (shape ``(*B, n)``); default: autograd.
        eps: inner SPG tolerance; eps_con: feasibility tolerance; eps_delta: relative ΔL tolerance;
        max_outer, max_inner: limits;
        rho0: initial penalty (0.1 in Algorithm 3); rho_factor: its growth (10); rho_max: cap;
        tau: ρ is kept when V_new ≤ τ V_old. Algorithm 3 prints τ = 1 (keep ρ whenever V does not
            increase); with ρ₀ = 0.1 the multiplier iteration then contracts only linearly at a
            rate set by the small ρ (measured ~0.77 per outer iteration on the ball/equality QPs
            of the tests), so the default is the τ = 0.5 of Birgin & Martínez's augmented
            Lagrangian [58]; pass ``tau=1.0`` for the literal Algorithm 3.
        callback: called as ``callback(k, x)`` after outer iteration k.
        iterate_callback: optional ``callback(x (*B, n), n_f (*B,), n_j (*B,))`` called after every
            inner SPG iteration with the current iterates and the whole solve's counters so far (the
            iterate is the subproblem's, i.e. what the solver would return if stopped there).

    Returns:
        :class:`ALSPGResult`.
    """
    _check_x0(x0)
    _check_positive(eps=eps, eps_con=eps_con, rho0=rho0, rho_factor=rho_factor, tau=tau, memory=memory)
    if max_outer < 1:
        raise ValueError(f"max_outer must be >= 1, got {max_outer}")
    for i, c in enumerate(constraints):
        if not isinstance(c, Constraint):
            raise TypeError(f"constraints[{i}] must be a Constraint, got {type(c).__name__}")
    proj_d = _as_project(domain, "domain")
    vv = value_and_vjp if value_and_vjp is not None else _default_value_and_vjp(fun, constraints)
    x = proj_d(x0.detach())
    bs = x.shape[:-1]
    nb = len(bs)
    p = len(constraints)
    dev = x.device

    def values(z: Tensor) -> tuple[Tensor, list[Tensor]]:
        with torch.no_grad():
            return fun(z), [c.fun(z) for c in constraints]

    f0, g0 = values(x)
    if f0.shape != bs:
        raise ValueError(f"fun must return shape {tuple(bs)} (one value per problem), got {tuple(f0.shape)}")
    if not torch.isfinite(f0).all() or not all(torch.isfinite(g).all() for g in g0):
        raise ValueError("the objective or a constraint function is NaN/inf at x0")
    for c, g in zip(constraints, g0):
        if g.shape[:nb] != bs:
            raise ValueError(f"constraint {c.name!r} must return shape (*B, ...) with B = {tuple(bs)}")
    lam = [torch.zeros_like(g) for g in g0]
    rho = torch.full((*bs, p), float(rho0), dtype=x.dtype, device=dev)
    v_old = x.new_zeros((*bs, p))
    for i, (c, g) in enumerate(zip(constraints, g0)):
        v_old[..., i] = _flat_norm(g - c.set.project(g), nb)

    zeros = torch.zeros(bs, dtype=torch.long, device=dev)
    n_f, n_j, outer, inner = zeros + 1, zeros.clone(), zeros.clone(), zeros.clone()
    active = torch.ones(bs, dtype=torch.bool, device=dev)
    converged = torch.zeros_like(active)
    l_prev = torch.full(bs, float("inf"), dtype=x.dtype, device=dev)
    hist: dict[str, list[Tensor]] = {"f": [], "violation": [], "rho": [], "n_f": [], "n_j": []}

    def shifted(gs: list[Tensor]) -> list[Tensor]:
        # rᵢ = gᵢ + λᵢ/ρᵢ − Πᵢ(gᵢ + λᵢ/ρᵢ)
        out = []
        for i, (c, g) in enumerate(zip(constraints, gs)):
            v = g + lam[i] / _bcast(rho[..., i], g)
            out.append(v - c.set.project(v))
        return out

    def lagrangian(z: Tensor) -> Tensor:  # Eq. (3.7)
        fz, gs = values(z)
        total = fz
        for i, r in enumerate(shifted(gs)):
            total = total + 0.5 * rho[..., i] * _flat_norm(r, nb) ** 2
        return total

    def lagrangian_grad(z: Tensor) -> Tensor:  # from Eq. (3.8)
        _, gs, pullback = vv(z)
        cots = [_bcast(rho[..., i], r) * r for i, r in enumerate(shifted(gs))]
        return pullback(cots)

    on_iterate = None
    if iterate_callback is not None:

        def on_iterate(z: Tensor, nf: Tensor, nj: Tensor) -> None:
            iterate_callback(z, n_f + nf, n_j + nj)  # n_f, n_j: the counters before this subproblem

    for k in range(max_outer):
        st = _spg_core(
            lagrangian, lagrangian_grad, proj_d, x, active, eps, max_inner, int(memory), beta,
            gamma_min, gamma_max, gamma_small, max_line_search, on_iterate=on_iterate,
        )  # fmt: skip
        x = torch.where(active.unsqueeze(-1), st.x, x)
        n_f, n_j = n_f + st.n_f, n_j + st.n_j
        inner = inner + st.iterations
        outer = outer + active.long()
        fx, gs = values(x)
        n_f = n_f + active.long()
        viol = []
        for i, (c, g) in enumerate(zip(constraints, gs)):
            rho_i = _bcast(rho[..., i], g)
            v = g + lam[i] / rho_i
            pv = c.set.project(v)
            v_new = _flat_norm(g - pv, nb)
            a_g = _bcast(active, g)
            lam[i] = torch.where(a_g, rho_i * (v - pv), lam[i])  # multiplier update of Algorithm 3
            grow = active & ~(v_new <= tau * v_old[..., i])
            rho[..., i] = torch.where(grow, (rho[..., i] * rho_factor).clamp(max=rho_max), rho[..., i])
            v_old[..., i] = torch.where(active, v_new, v_old[..., i])
            viol.append(_flat_norm(g - c.set.project(g), nb, float("inf")))
        violation = torch.stack(viol, -1) if p else x.new_zeros((*bs, 0))
        feasible = (violation <= eps_con).all(-1)
        small_dl = (st.f - l_prev).abs() <= eps_delta * (1 + st.f.abs())
        l_prev = torch.where(active, st.f, l_prev)
        newly = active & (st.converged | small_dl) & feasible
        converged = converged | newly
        active = active & ~newly
        hist["f"].append(fx)
        hist["violation"].append(violation)
        hist["rho"].append(rho.clone())
        hist["n_f"].append(n_f.clone())
        hist["n_j"].append(n_j.clone())
        if callback is not None:
            callback(k, x)
        if not bool(active.any()):
            break
    history = {k: torch.stack(v) for k, v in hist.items()}
    return ALSPGResult(
        x=x, f=fx, converged=converged, iterations=outer, inner_iterations=inner, n_f=n_f, n_j=n_j,
        violation=violation, lam=lam, rho=rho, history=history,
    )  # fmt: skip
