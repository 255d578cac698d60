"""Iterative LQR / control-bounded DDP returning the local feedback controller of Eq. (6.3).

Problem (Eqs. 6.1–6.2), batched over independent problems ``*B``::

    min_u  c_T(x_T) + Σ_{t=0}^{T-1} c_t(x_t, u_t)    s.t.  x_{t+1} = f(x_t, u_t),  x_0 given,
           (optionally u_lower ≤ u_t ≤ u_upper).

Each iteration linearises the dynamics (``A_t = ∂f/∂x``, ``B_t = ∂f/∂u``; constant and never
recomputed for :class:`~anticipatory.control.shooting.LinearDynamics`) and takes a second-order expansion of the
costs (``torch.func`` vmapped over time and problems, or the costs' own ``derivatives`` method, see
:class:`QuadraticRunningCost`), runs the Riccati-like backward pass (second-order dynamics terms
dropped: iLQR) and a backtracking forward pass

    u_t = û_t + K_t (x_t - x̂_t) + α k_t,                                          Eq. (6.3)

accepting the first ``α ∈ {1, ½, ¼, …}`` whose actual decrease is at least ``armijo`` times the
predicted one. The control Hessian gets a Levenberg term ``μ I``; ``μ`` grows when the
backward pass meets a non-positive-definite ``Q_uu`` or the line search fails, and shrinks after a
successful step.

Control bounds (control-bounded DDP, Tassa, Mansard & Todorov, ICRA 2014): ``k_t`` solves the box QP
``min ½kᵀQ_uu k + Q_uᵀk, u_lower − û_t ≤ k ≤ u_upper − û_t`` (:func:`anticipatory.control.boxqp.box_qp`), the rows
of ``K_t`` of clamped controls are zero and its free rows are ``−Q_ff⁻¹ Q_fx``; the forward pass
clamps the controls. With ``bounded_start="saturated"`` (the default) the first iteration is a
saturated-LQR step instead: the unconstrained Riccati gains, with the controls clamped inside the
closed-loop rollout, accepted at the longest ``α`` that lowers the cost (else skipped). From zero
controls the box-DDP pass clamps nearly every control of a problem whose unconstrained optimum
violates the bounds, its value functions then carry no feedback, and its first steps pass the
Armijo test only at small ``α``; the saturated closed loop lands near the bounded optimum in one step.
Crocoddyl's BoxFDDP takes the same step while its iterate is flagged infeasible (its usual start).

Recursions (``recursion``): ``"sequential"`` runs the textbook per-step loops; ``"scan"`` the
parallel-in-time ones of :mod:`anticipatory.control.scan` (the Riccati pass by the associative scan of Särkkä &
García-Fernández 2023; with bounds, repeated with the clamped sets fixed until they agree with the
box QPs — then it equals the sequential pass; linear dynamics: closed-loop and open-loop rollouts as
affine scans, all line-search steps at once); ``"auto"`` picks ``"compiled"`` on a CPU with numba
installed, else the scan from :data:`anticipatory.control.scan.SCAN_MIN_HORIZON` steps. Two documented
differences of the scan path: μ is added
to ``l_uu`` (so the value function includes ``½ μ‖δu‖²``; with ``μ = 0`` both are equal to round-off),
and for linear dynamics with bounds the forward pass clamps ``û + α(k + K δx_lin)`` of the
unclamped linear closed loop (then rolls the clamped controls out exactly) instead of clamping
inside the loop. The scan needs ``l_uu + μI ≻ 0``; otherwise that pass falls back to the sequential
one. ``"compiled"`` runs the sequential recursions as machine code (:mod:`anticipatory.control.compiled`, needs
numba: the ``fast`` extra): the backward pass always, the rollouts for linear dynamics (a nonlinear
``dynamics`` callable is still called step by step; ``shooting="multiple"`` avoids that); it is the
``"auto"`` choice on a CPU when numba is installed and the kernels are compiled — there the per-step
cost, not the horizon's depth, is what matters. Cold start (issue 26): the kernels' machine code is
cached on disk by numba; the first ``"auto"`` call after an install does not wait ~30 s for the
compile but runs the torch recursions while a background process compiles and caches the kernels
(:func:`anticipatory.control.compiled.ready`; ``python -m anticipatory.control.compiled`` does it
ahead of time). In the no-grad iterations the derivatives of nonlinear callables come from
:class:`anticipatory.control.nodes.NodeEvaluator` (all nodes in one batched reverse-mode call).

Gradients (issue 15): the iterations run under ``torch.no_grad``. When grad mode is on at the call,
a final pass at the solution recomputes ``x`` (a rollout from the given ``x0`` with the returned
``u``), the cost, and ``K``, ``k`` (derivatives and backward pass) with autograd, so they are
graph-connected to ``x0`` and to tensors the callables close over; ``u`` itself is the solver's
(detached) optimum — differentiate the solution map with :mod:`anticipatory.control.implicit`. Call under
``torch.no_grad()`` to skip that pass.

Counting: ``n_f`` counts objective evaluations (one rollout of ``T`` dynamics steps plus the costs),
``n_j`` derivative evaluations (one set of ``A_t, B_t`` and cost derivatives along a trajectory).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor
from torch.func import jacfwd, jacrev, vmap

from anticipatory.control import compiled
from anticipatory.control.backward_pass import sequential_backward
from anticipatory.control.boxqp import box_qp, free_solve
from anticipatory.control.ilqr_result import ILQRResult
from anticipatory.control.scan import affine_recursion, lqr_backward, use_scan
from anticipatory.control.shooting import LinearDynamics

__all__ = [
    "ILQRResult",
    "QuadraticRunningCost",
    "QuadraticTerminalCost",
    "ilqr",
    "graph_gains",
    "rollout",
    "trajectory_cost",
]

Dynamics = Callable[[Tensor, Tensor], Tensor]
RunningCost = Callable[[Tensor, Tensor, Tensor], Tensor]
TerminalCost = Callable[[Tensor], Tensor]
Jacobians = Callable[[Tensor, Tensor], tuple[Tensor, Tensor]]




class QuadraticRunningCost:
    """``c(x, u) = ½xᵀQx + xᵀN u + ½uᵀRu + qᵀx + rᵀu`` (Crocoddyl's LQR cost) with exact derivatives.

    Args:
        Q: ``(n, n)``; R: ``(m, m)``; N: ``(n, m)`` or None; q: ``(n,)`` or None; r: ``(m,)`` or None.
    """

    def __init__(self, Q: Tensor, R: Tensor, N: Tensor | None = None, q: Tensor | None = None,
                 r: Tensor | None = None) -> None:  # fmt: skip
        n, m = Q.shape[-1], R.shape[-1]
        if Q.shape != (n, n) or R.shape != (m, m):
            raise ValueError(f"Q must be (n, n) and R (m, m), got {tuple(Q.shape)}, {tuple(R.shape)}")
        self.Q, self.R = Q, R
        self._cross = N is not None  # the x–u cross term is skipped when absent (long horizons: big products)
        self.N = Q.new_zeros(n, m) if N is None else N
        self.q = Q.new_zeros(n) if q is None else q
        self.r = R.new_zeros(m) if r is None else r

    def __call__(self, x: Tensor, u: Tensor, t: Tensor | None = None) -> Tensor:
        gx = 0.5 * x @ self.Q + self.q
        if self._cross:
            gx = gx + u @ self.N.mT
        return (gx * x).sum(-1) + ((0.5 * u @ self.R + self.r) * u).sum(-1)

    def total(self, x: Tensor, u: Tensor) -> Tensor:
        """``Σ_t c(x_t, u_t)`` over the time axis: x ``(*B, T, n)``, u ``(*B, T, m)`` → ``(*B,)``.

        Through the Gram matrices ``Σ_t x_t x_tᵀ`` (one batched product, no ``(*B, T, n)``
        temporaries) when the linear terms are constant in time; used by :func:`trajectory_cost`."""
        if any(v.ndim >= 2 and v.shape[-2] != 1 for v in (self.q, self.r)):
            return self(x, u).sum(-1)
        xt = x.transpose(-1, -2)
        quad = (xt @ x * self.Q).sum((-1, -2)) + (u.transpose(-1, -2) @ u * self.R).sum((-1, -2))
        if self._cross:
            quad = quad + 2 * (xt @ u * self.N).sum((-1, -2))
        q = self.q.squeeze(-2) if self.q.ndim >= 2 else self.q  # constant in time: one row
        r = self.r.squeeze(-2) if self.r.ndim >= 2 else self.r
        return 0.5 * quad + (x.sum(-2) * q).sum(-1) + (u.sum(-2) * r).sum(-1)

    def derivatives(self, x: Tensor, u: Tensor, t: Tensor | None = None) -> tuple[Tensor, ...]:
        """``l_x (..., n), l_u (..., m), l_xx (..., n, n), l_ux (..., m, n), l_uu (..., m, m)``."""
        lead = x.shape[:-1]
        n, m = x.shape[-1], u.shape[-1]
        lx = x @ self.Q + self.q
        lu = u @ self.R + self.r
        if self._cross:
            lx = lx + u @ self.N.mT
            lu = lu + x @ self.N
        return (lx, lu, self.Q.expand(*lead, n, n), self.N.mT.expand(*lead, m, n), self.R.expand(*lead, m, m))


class QuadraticTerminalCost:
    """``c_T(x) = ½xᵀQx + qᵀx`` with exact derivatives. Args: Q ``(n, n)``; q ``(n,)`` or None."""

    def __init__(self, Q: Tensor, q: Tensor | None = None) -> None:
        self.Q = Q
        self.q = Q.new_zeros(Q.shape[-1]) if q is None else q

    def __call__(self, x: Tensor) -> Tensor:
        return ((0.5 * x @ self.Q + self.q) * x).sum(-1)

    def derivatives(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """``v_x (..., n)``, ``V_xx (..., n, n)``."""
        return x @ self.Q + self.q, self.Q.expand(*x.shape[:-1], *self.Q.shape)


def rollout(dynamics: Dynamics, x0: Tensor, u: Tensor) -> Tensor:
    """Open-loop rollout ``x_{t+1} = f(x_t, u_t)``.

    Args:
        dynamics: ``f(x (..., n), u (..., m)) -> (..., n)``.
        x0: ``(*B, n)``; u: ``(*B, T, m)``.

    Returns:
        ``(*B, T+1, n)``. For :class:`~anticipatory.control.shooting.LinearDynamics` with a long horizon, an
        affine scan (:func:`anticipatory.control.scan.affine_recursion`).
    """
    if isinstance(dynamics, LinearDynamics) and use_scan(u.shape[-2], u.device):
        A, B = dynamics.mats(x0)
        xs = affine_recursion(A, u @ B.mT, x0)
        return torch.cat([x0.unsqueeze(-2).expand(*xs.shape[:-2], 1, xs.shape[-1]), xs], -2)
    xs = [x0]
    for t in range(u.shape[-2]):
        xs.append(dynamics(xs[-1], u[..., t, :]))
    return torch.stack(xs, dim=-2)


def trajectory_cost(running_cost: RunningCost, terminal_cost: TerminalCost, x: Tensor, u: Tensor) -> Tensor:
    """``c_T(x_T) + Σ_t c_t(x_t, u_t)`` of Eq. (6.1).

    Args:
        running_cost: ``c(x (..., n), u (..., m), t (...) long) -> (...)``.
        terminal_cost: ``c_T(x (..., n)) -> (...)``.
        x: ``(*B, T+1, n)``; u: ``(*B, T, m)``.

    Returns:
        ``(*B,)``.
    """
    if hasattr(running_cost, "total"):  # e.g. QuadraticRunningCost: the time sum without per-step temporaries
        return running_cost.total(x[..., :-1, :], u) + terminal_cost(x[..., -1, :])
    T = u.shape[-2]
    t = torch.arange(T, device=u.device).expand(u.shape[:-1])  # (*B, T)
    return running_cost(x[..., :-1, :], u, t).sum(-1) + terminal_cost(x[..., -1, :])


def _check_inputs(x0: Tensor, u_init: Tensor) -> None:
    for name, v in (("x0", x0), ("u_init", u_init)):
        if not isinstance(v, Tensor):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(v).__name__}")
        if not v.is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got {v.dtype}")
        if not bool(torch.isfinite(v).all()):
            raise ValueError(f"{name} must be finite (no NaN/inf)")
    if x0.ndim < 1:
        raise ValueError(f"x0 must have shape (*B, n), got {tuple(x0.shape)}")
    if u_init.ndim < 2 or u_init.shape[-2] < 1:
        raise ValueError(f"u_init must have shape (*B, T, m) with T >= 1, got {tuple(u_init.shape)}")
    if x0.ndim >= 1 and any(d == 0 for d in x0.shape[:-1]):
        raise ValueError(f"x0 must hold at least one problem: its batch shape *B of (*B, n) is empty, got "
                         f"{tuple(x0.shape)}")  # fmt: skip
    if u_init.shape[:-2] != x0.shape[:-1]:
        raise ValueError(
            f"x0 (*B, n) and u_init (*B, T, m) must share the batch shape *B, got "
            f"{tuple(x0.shape[:-1])} and {tuple(u_init.shape[:-2])}"
        )
    if x0.dtype != u_init.dtype or x0.device != u_init.device:
        raise ValueError("x0 and u_init must have the same dtype and device")


def _bounds(u_lower, u_upper, u_init: Tensor) -> tuple[Tensor, Tensor] | None:
    """Bounds broadcast to ``(*B, T, m)`` (None when both are None)."""
    if u_lower is None and u_upper is None:
        return None
    out = []
    for name, v, inf in (("u_lower", u_lower, -math.inf), ("u_upper", u_upper, math.inf)):
        v = torch.full_like(u_init, inf) if v is None else torch.as_tensor(v, dtype=u_init.dtype, device=u_init.device)
        if torch.isnan(v).any():
            raise ValueError(f"{name} must not contain NaN")
        try:
            v = v.expand_as(u_init)
        except RuntimeError as e:
            raise ValueError(
                f"{name} must broadcast to u_init's shape {tuple(u_init.shape)}, got {tuple(v.shape)}"
            ) from e
        out.append(v)
    if bool((out[0] > out[1]).any()):
        raise ValueError("need u_lower <= u_upper")
    return out[0], out[1]


def ilqr(
    dynamics: Dynamics,
    running_cost: RunningCost,
    terminal_cost: TerminalCost,
    x0: Tensor,
    u_init: Tensor,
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
    *,
    u_lower: Tensor | float | None = None,
    u_upper: Tensor | float | None = None,
    jacobians: Jacobians | None = None,
    recursion: str = "auto",
    line_search: str = "auto",
    bounded_start: str = "saturated",
    shooting: str = "single",
    x_init: Tensor | None = None,
    gap_tol: float = 1e-8,
) -> ILQRResult:
    """Solve Eqs. (6.1)–(6.2) with iLQR (control-bounded DDP with bounds) and return Eq. (6.3).

    Args:
        dynamics: discrete dynamics ``f(x (..., n), u (..., m)) -> (..., n)``; must work on any
            leading batch shape and treat it as independent nodes (row ``i`` of the output depends on
            row ``i`` of the inputs only): the solver's Jacobians come from one batched reverse-mode
            call over all nodes (:class:`~anticipatory.control.nodes.NodeEvaluator`) unless it is a
            :class:`~anticipatory.control.shooting.LinearDynamics` or ``jacobians`` is given; the
            graph-connected pass at the solution vmaps it.
        running_cost: ``c_t(x (..., n), u (..., m), t (...) long) -> (...)``; if it has a method
            ``derivatives(x, u, t) -> (l_x, l_u, l_xx, l_ux, l_uu)`` (e.g.
            :class:`QuadraticRunningCost`), that is used instead of autodiff.
        terminal_cost: ``c_T(x (..., n)) -> (...)``; optional ``derivatives(x) -> (v_x, V_xx)``.
        x0: initial states ``(*B, n)``.
        u_init: initial control guess ``(*B, T, m)`` (clamped into the bounds).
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
            validation in a kinematics library): then they come from batched autograd over all
            problems at once (one gradient, ``n`` Hessian rows).
        u_lower, u_upper: control bounds broadcastable to ``(*B, T, m)`` (scalars allowed), or None.
        jacobians: optional ``(x (*, n), u (*, m)) -> (A (*, n, n), B (*, n, m))``.
        recursion: ``"auto"``, ``"compiled"``, ``"scan"`` or ``"sequential"`` (see the module
            docstring; ``"compiled"`` without numba installed raises ``ValueError``).
        line_search: ``"sequential"`` (one closed-loop rollout per step length, stopping at the
            first accepted), ``"parallel"`` (α = 1 alone, then every shorter step in one rollout of
            ``max_line_search − 1`` times as many problems: for nonlinear dynamics whose rollout
            cost is per-step overhead, e.g. long horizons, this replaces up to ``max_line_search``
            sequential rollouts by two; ``dynamics`` and the costs then see a batch of that size,
            so they must not close over per-problem tensors) or ``"auto"`` (parallel when the
            rollouts are linear scans, else sequential). The accepted step is the same in all
            modes: the longest one that passes the Armijo test.
        bounded_start: with bounds, ``"saturated"`` (first iteration a saturated-LQR step, see the
            module docstring; it counts as an iteration when some problem takes it) or ``"box"``
            (box-DDP from the first iteration). Ignored without bounds.
        shooting: ``"single"`` (the iterations above: a nonlinear rollout per line-search trial) or
            ``"multiple"`` (:mod:`anticipatory.control.multiple_shooting`: states and controls of all
            nodes are the variables, dynamics/costs/derivatives evaluated at all ``(*B, T)`` nodes in
            one batched call, the linear recursions compiled, an FDDP-like regularisation schedule:
            nothing nonlinear is sequential, the fast path for nonlinear torch dynamics on a CPU; needs
            numba). With ``"multiple"`` the callables must treat every leading dimension as a batch of
            independent nodes; ``line_search``, ``recursion``, ``bounded_start`` and ``terminal_vmap``
            do not apply, the result carries ``defect (*B,)``, the largest ``‖f(x_t, u_t) − x_{t+1}‖_∞``.
        x_init: ``(*B, T+1, n)`` initial states for ``"multiple"`` (default: every node at ``x0``).
        gap_tol: ``"multiple"``: largest defect of a converged iterate.

    Returns:
        :class:`ILQRResult`.
    """
    _check_inputs(x0, u_init)
    if line_search not in ("auto", "sequential", "parallel"):
        raise ValueError(f"line_search must be 'auto', 'sequential' or 'parallel', got {line_search!r}")
    if bounded_start not in ("saturated", "box"):
        raise ValueError(f"bounded_start must be 'saturated' or 'box', got {bounded_start!r}")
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
    if shooting not in ("single", "multiple"):
        raise ValueError(f"shooting must be 'single' or 'multiple', got {shooting!r}")
    batch = x0.shape[:-1]
    n, (T, m) = x0.shape[-1], u_init.shape[-2:]
    if shooting == "multiple":
        return _ilqr_multiple(dynamics, running_cost, terminal_cost, x0, u_init, x_init, jacobians, u_lower, u_upper,
                              dict(max_iter=max_iter, tol=tol, rtol=rtol, mu_init=mu_init, mu_min=mu_min,
                                   mu_max=mu_max, mu_factor=mu_factor, armijo=armijo,
                                   max_line_search=max_line_search, gap_tol=gap_tol))  # fmt: skip
    if x_init is not None:
        raise ValueError('x_init is used by shooting="multiple" only')
    use_compiled = _use_compiled(recursion, x0.device)
    scan = False if use_compiled else use_scan(T, x0.device, recursion)
    bounds = _bounds(u_lower, u_upper, u_init)
    if bounds is not None:
        bounds = tuple(b.reshape(-1, T, m) for b in bounds)
    graph = torch.is_grad_enabled()
    p = _Problem(dynamics, running_cost, terminal_cost, jacobians, terminal_vmap, bounds, scan)
    p.compiled = use_compiled
    p.parallel_ls = line_search == "parallel" or (line_search == "auto" and p.linear and p.scan)
    with torch.no_grad():
        res = _solve(p, x0.detach().reshape(-1, n), u_init.detach().reshape(-1, T, m), max_iter, tol, rtol,
                     mu_init, mu_min, mu_max, mu_factor, armijo, max_line_search,
                     bounded_start == "saturated")  # fmt: skip
    if graph:  # graph-connected x, cost, K, k at the solution (issue 15), by torch recursions
        p.compiled = False
        res.x = rollout(dynamics, x0.reshape(-1, n), res.u)
        res.cost = trajectory_cost(running_cost, terminal_cost, res.x, res.u)
        derivs = p.derivatives(res.x, res.u)
        K, k, *_ = p.backward(derivs, res.u, p.final_mu, p.last_side)
        res.K, res.k = K, k
        p.compiled = use_compiled
    res.x = res.x.reshape(*batch, T + 1, n)
    res.u = res.u.reshape(*batch, T, m)
    res.K = res.K.reshape(*batch, T, m, n).contiguous()  # shared gains arrive as a zero-stride view
    res.k = res.k.reshape(*batch, T, m)
    for name in ("cost", "converged", "n_f", "n_j"):
        setattr(res, name, getattr(res, name).reshape(batch))
    res.history = [{key: v.reshape(batch) for key, v in h.items()} for h in res.history]
    return res


def _ilqr_multiple(dynamics, running_cost, terminal_cost, x0, u_init, x_init, jacobians, u_lower, u_upper, opts):
    """:func:`ilqr` with ``shooting="multiple"`` (see :mod:`anticipatory.control.multiple_shooting`)."""
    from anticipatory.control.multiple_shooting import solve_multiple_shooting
    from anticipatory.control.nodes import NodeEvaluator

    if not compiled.HAVE_NUMBA:
        raise ValueError('shooting="multiple" needs numba: pip install -e ".[fast]"')
    use_compiled = compiled.ready()  # a first call after an install: torch recursions while the kernels compile
    if x0.device.type != "cpu":
        raise ValueError(f'shooting="multiple" runs on CPU tensors only, got device {x0.device}')
    if not (math.isfinite(opts["gap_tol"]) and opts["gap_tol"] > 0):
        raise ValueError(f"gap_tol must be a positive finite float, got {opts['gap_tol']!r}")
    batch = x0.shape[:-1]
    n, (T, m) = x0.shape[-1], u_init.shape[-2:]
    if x_init is not None:
        if not isinstance(x_init, Tensor) or x_init.shape != (*batch, T + 1, n):
            raise ValueError(f"x_init must have shape (*B, T+1, n) = {(*batch, T + 1, n)}, got "
                             f"{tuple(getattr(x_init, 'shape', ()))}")  # fmt: skip
        if not bool(torch.isfinite(x_init).all()):
            raise ValueError("x_init must be finite (no NaN/inf)")
        x_init = x_init.detach().reshape(-1, T + 1, n).to(x0.dtype)
    bounds = _bounds(u_lower, u_upper, u_init)
    if bounds is not None:
        bounds = tuple(b.reshape(-1, T, m).contiguous() for b in bounds)
    nodes = NodeEvaluator(dynamics, running_cost, terminal_cost, jacobians)
    with torch.no_grad():
        res = solve_multiple_shooting(nodes, x0.detach().reshape(-1, n), u_init.detach().reshape(-1, T, m), bounds,
                                      x_init, **opts, use_compiled=use_compiled)  # fmt: skip
    if torch.is_grad_enabled():  # graph-connected x, cost, K, k at the solution, as for single shooting
        res.x = rollout(dynamics, x0.reshape(-1, n), res.u)
        res.cost = trajectory_cost(running_cost, terminal_cost, res.x, res.u)
        p = _Problem(dynamics, running_cost, terminal_cost, jacobians, True, bounds, False)
        res.K, res.k, *_ = p.backward(p.derivatives(res.x, res.u), res.u, res.final_mu, res.last_side)
    res.x = res.x.reshape(*batch, T + 1, n)
    res.u = res.u.reshape(*batch, T, m)
    res.K = res.K.reshape(*batch, T, m, n).contiguous()
    res.k = res.k.reshape(*batch, T, m)
    for name in ("cost", "converged", "n_f", "n_j", "defect"):
        setattr(res, name, getattr(res, name).reshape(batch))
    res.history = [{key: v.reshape(batch) for key, v in h.items()} for h in res.history]
    return res


def graph_gains(dynamics: Dynamics, running_cost: RunningCost, terminal_cost: TerminalCost, x: Tensor, u: Tensor,
                mu: Tensor, bounds: tuple[Tensor, Tensor] | None = None, jacobians: Jacobians | None = None,
                terminal_vmap: bool = True) -> tuple[Tensor, Tensor]:  # fmt: skip
    """The gains ``K (N, T, m, n)``, ``k (N, T, m)`` of Eq. (6.3) at a nominal ``x (N, T+1, n)``,
    ``u (N, T, m)`` by :func:`ilqr`'s backward pass in torch (unregularised where ``Q_uu ≻ 0``, else
    with the Levenberg term ``μ (N,)``; ``bounds`` each ``(N, T, m)`` or None), graph-connected to
    ``x``, ``u`` and the tensors the callables close over."""
    p = _Problem(dynamics, running_cost, terminal_cost, jacobians, terminal_vmap, bounds, False)
    derivs = p.derivatives(x, u)
    # μ = 0 where Q_uu ≻ 0: the gains are then a function of the solution alone (the solver's final μ
    # depends on its iteration path, and d/dθ of a path-dependent μ is not defined); else the given μ.
    K, k, _, _, ok = p.backward(derivs, u, torch.zeros_like(mu))
    if not bool(ok.all()):
        K2, k2, *_ = p.backward(derivs, u, torch.where(ok, torch.zeros_like(mu), mu))
        K, k = K2, k2
    return K, k


def _use_compiled(recursion: str, device: torch.device) -> bool:
    """Whether ``recursion`` selects the compiled CPU kernels of :mod:`anticipatory.control.compiled`."""
    if recursion == "compiled":
        if not compiled.HAVE_NUMBA:
            raise ValueError('recursion="compiled" needs numba: pip install -e ".[fast]"')
        if device.type != "cpu":
            raise ValueError(f'recursion="compiled" runs on CPU tensors only, got device {device}')
        return True
    # "auto": the compiled kernels once they are compiled (or cached); a first call after an install
    # runs the torch recursions while a background process compiles them (compiled.ready).
    return recursion in (None, "auto") and device.type == "cpu" and compiled.HAVE_NUMBA and compiled.ready()


def _np(v: Tensor):
    """A numpy view of a CPU tensor (no copy; expanded tensors keep their zero strides)."""
    return v.detach().numpy()


class _Problem:
    """The callables of one :func:`ilqr` call and its derivative / backward / forward passes."""

    def __init__(self, dynamics, running_cost, terminal_cost, jacobians, terminal_vmap, bounds, scan):
        self.f, self.lt, self.lT = dynamics, running_cost, terminal_cost
        self.jacobians, self.terminal_vmap = jacobians, terminal_vmap
        self.linear = isinstance(dynamics, LinearDynamics)
        self.bounds, self.scan = bounds, scan
        self.last_side = None  # clamped sets of the last box-DDP backward pass (warm start)
        self.used = "sequential"
        self.compiled = False
        self._nodes = None

    def rollout(self, x0: Tensor, u: Tensor) -> Tensor:
        """Open-loop rollout ``(N, T+1, n)`` (compiled for linear dynamics)."""
        if self.compiled and self.linear:
            A, B = self.f.mats(x0)
            return torch.from_numpy(compiled.linear_rollout(_np(A), _np(B), _np(x0), _np(u)))
        return rollout(self.f, x0, u)

    # ------------------------------------------------------------------ derivatives
    def derivatives(self, x: Tensor, u: Tensor) -> tuple[Tensor, ...]:
        """A (N,T,n,n), B (N,T,n,m), l_x (N,T,n), l_u (N,T,m), l_xx, l_ux, l_uu, v_T (N,n), V_T (N,n,n)."""
        N, T, m = u.shape
        n = x.shape[-1]
        if not self.linear and not torch.is_grad_enabled():
            # The solver's iterations: every node in one batched call by replicated reverse mode
            # (anticipatory.control.nodes), no torch.func — whose first use costs seconds (issue 26's
            # cold start) and whose per-call overhead dominates small node batches.
            if self._nodes is None:
                from anticipatory.control.nodes import NodeEvaluator

                self._nodes = NodeEvaluator(self.f, self.lt, self.lT, self.jacobians)
            d = self._nodes.derivatives(x, u)
            return d.A, d.B, d.lx, d.lu, d.lxx, d.lux, d.luu, d.vT, d.VT
        xs = x[:, :-1]  # (N, T, n)
        if self.linear:
            A, B = self.f.jacobians(xs, u)  # constant, expanded views
        elif self.jacobians is not None:
            A, B = self.jacobians(xs, u)
        else:
            A, B = vmap(jacrev(self.f, argnums=(0, 1)))(xs.reshape(N * T, n), u.reshape(N * T, m))
            A, B = A.reshape(N, T, n, n), B.reshape(N, T, n, m)
        ts = torch.arange(T, device=u.device).expand(N, T)
        if hasattr(self.lt, "derivatives"):
            lx, lu, lxx, lux, luu = self.lt.derivatives(xs, u, ts)
        else:
            lt = self.lt

            def lz(z, t):  # running cost of z = [x; u] (n+m,)
                return lt(z[:n], z[n:], t)

            def grad_aux(z, t):
                g = jacrev(lz)(z, t)
                return g, g

            zs = torch.cat([xs, u], -1).reshape(N * T, n + m)
            H, g = vmap(jacfwd(grad_aux, has_aux=True))(zs, ts.reshape(-1))  # (NT, n+m, n+m), (NT, n+m)
            H, g = H.reshape(N, T, n + m, n + m), g.reshape(N, T, n + m)
            lx, lu, lxx, lux, luu = g[..., :n], g[..., n:], H[..., :n, :n], H[..., n:, :n], H[..., n:, n:]
        xT = x[:, -1]  # (N, n)
        if hasattr(self.lT, "derivatives"):
            vT, VT = self.lT.derivatives(xT)
        elif self.terminal_vmap:
            VT, vT = vmap(jacfwd(lambda z: (jacrev(self.lT)(z),) * 2, has_aux=True))(xT)
        else:
            vT, VT = _batched_grad_hessian(self.lT, xT)
        return A, B, lx, lu, lxx, lux, luu, vT, VT

    # ------------------------------------------------------------------ backward pass
    def backward(self, derivs, u: Tensor, mu: Tensor, side=None):
        """K (N,T,m,n), k (N,T,m), dV1, dV2 (N,), ok (N,) bool; records the clamped sets."""
        A, B, lx, lu, lxx, lux, luu, vT, VT = derivs
        m = u.shape[-1]
        eye = torch.eye(m, dtype=u.dtype, device=u.device)
        lo = hi = None
        if self.bounds is not None:
            lo, hi = self.bounds[0] - u, self.bounds[1] - u  # bounds on δu (N, T, m)
        if self.compiled:
            warm = _side_start(side, lo, hi)
            arrays = [_np(v) for v in (A, B, lx, lu, lxx, lux, luu, vT, VT, mu)]
            extra = [None if v is None else _np(v.contiguous()) for v in (lo, hi, warm)]
            K, k, dV1, dV2, ok, side_new = (None if v is None else torch.from_numpy(v)
                                            for v in compiled.riccati_backward(*arrays, *extra))  # fmt: skip
            self.used = "compiled"
            self.last_side = side_new
            return K.expand(k.shape[0], *K.shape[1:]), k, dV1, dV2, ok  # K shared: a zero-stride view
        if self.scan:
            luu_r = luu + mu[:, None, None, None] * eye
            pd = torch.linalg.cholesky_ex(luu_r)[1] == 0  # (N, T)
            if bool(pd.all()):
                out = (_scan_backward(A, B, lx, lu, lxx, lux, luu_r, vT, VT) if lo is None
                       else _scan_box_backward(A, B, lx, lu, lxx, lux, luu_r, vT, VT, lo, hi, side,
                                               warm=_side_start(side, lo, hi)))  # fmt: skip
                if out is not None:
                    K, k, Qu, Quu, side_new = out
                    self.used = "scan"
                    self.last_side = side_new
                    return (K, k, *_expected(k, Qu, Quu - mu[:, None, None, None] * eye),
                            torch.linalg.cholesky_ex(Quu)[1].eq(0).all(-1))  # fmt: skip
        self.used = "sequential"
        K, k, Qu, Quu, ok, side_new = sequential_backward(
            A, B, lx, lu, lxx, lux, luu, vT, VT, mu, lo, hi, side, _side_start(side, lo, hi)
        )
        self.last_side = side_new
        return (K, k, *_expected(k, Qu, Quu), ok)

    # ------------------------------------------------------------------ forward pass
    def trial(self, x: Tensor, u: Tensor, K: Tensor, k: Tensor, alpha: Tensor) -> tuple[Tensor, Tensor]:
        """Closed-loop rollouts of Eq. (6.3) for step lengths ``alpha (S, N)``: (S,N,T+1,n), (S,N,T,m)."""
        S = alpha.shape[0]
        if self.linear and self.compiled:
            A, B = self.f.mats(x)
            lo, hi = (None, None) if self.bounds is None else (_np(b.expand_as(u).contiguous()) for b in self.bounds)
            xs, us = compiled.linear_closed_loop(_np(A), _np(B), _np(x), _np(u), _np(K), _np(k), _np(alpha), lo, hi)
            return torch.from_numpy(xs), torch.from_numpy(us)
        if self.linear and self.scan:
            A, B = self.f.mats(x)
            # δx_{t+1} = (A + B K_t) δx_t + B k_t: linear in α without bounds
            dx = affine_recursion(A + B @ K, k @ B.mT)  # (N, T, n), δx_1 … δx_T at α = 1
            dx = torch.cat([torch.zeros_like(x[:, :1]), dx], 1)  # (N, T+1, n)
            du = (K @ dx[:, :-1].unsqueeze(-1)).squeeze(-1) + k  # (N, T, m)
            a = alpha[:, :, None, None]
            if self.bounds is None:
                return x + a * dx, u + a * du
            uc = torch.minimum(torch.maximum(u + a * du, self.bounds[0]), self.bounds[1])  # (S, N, T, m)
            xs = affine_recursion(A, uc @ B.mT, x[:, 0].expand(S, *x[:, 0].shape))
            return torch.cat([x[:, :1].expand(S, *x[:, :1].shape), xs], 2), uc
        if S > 1 and getattr(self, "parallel_ls", False):
            # all step lengths in one rollout of S·N problems (ilqr's line_search="parallel")
            N = x.shape[0]

            def rep(v):
                return v.unsqueeze(0).expand(S, *v.shape).reshape(S * N, *v.shape[1:])

            bounds = None if self.bounds is None else tuple(rep(b.expand(N, *b.shape[1:])) for b in self.bounds)
            xi, ui = _forward(self.f, rep(x), rep(u), rep(K), rep(k), alpha.reshape(S * N), bounds)
            return xi.reshape(S, N, *xi.shape[1:]), ui.reshape(S, N, *ui.shape[1:])
        xs, us = [], []
        for i in range(S):
            xi, ui = _forward(self.f, x, u, K, k, alpha[i], self.bounds)
            xs.append(xi)
            us.append(ui)
        return torch.stack(xs), torch.stack(us)


def _side_start(side: Tensor | None, lo: Tensor | None, hi: Tensor | None) -> Tensor | None:
    """Box-QP warm start from the last clamped sets: the bound where clamped, 0 elsewhere."""
    if side is None or lo is None:
        return None
    return torch.where(side < 0, lo, torch.where(side > 0, hi, torch.zeros_like(lo)))


def _batched_grad_hessian(fun: TerminalCost, x: Tensor) -> tuple[Tensor, Tensor]:
    """Gradient ``(N, n)`` and Hessian ``(N, n, n)`` of independent ``fun(x_i)`` by batched autograd:
    one gradient of ``Σ_i fun(x_i)`` and ``n`` Hessian rows (no loop over problems)."""
    n = x.shape[-1]
    with torch.enable_grad():
        xr = x.detach().requires_grad_(True) if not x.requires_grad else x
        (g,) = torch.autograd.grad(fun(xr).sum(), xr, create_graph=True)
        rows = []
        for j in range(n):
            (h,) = torch.autograd.grad(g[:, j].sum(), xr, retain_graph=True, create_graph=x.requires_grad,
                                       allow_unused=True)  # fmt: skip
            rows.append(torch.zeros_like(x) if h is None else h)
    H = torch.stack(rows, -2)  # (N, n, n)
    if not x.requires_grad:
        g, H = g.detach(), H.detach()
    return g, 0.5 * (H + H.mT)


def _expected(k: Tensor, Qu: Tensor, Quu: Tensor) -> tuple[Tensor, Tensor]:
    """dV1 = Σ kᵀQ_u, dV2 = ½ Σ kᵀQ_uu k (N,)."""
    dV1 = (k * Qu).sum((-1, -2))
    dV2 = 0.5 * ((Quu @ k.unsqueeze(-1)).squeeze(-1) * k).sum((-1, -2))
    return dV1, dV2




def _gains(A, B, lx, lu, lux, luu_r, S, s):
    """Q_uu (regularised), Q_ux, Q_u at every t from the value functions S_{t+1}, s_{t+1}."""
    Sn, sn = S[:, 1:], s[:, 1:]  # (N, T, n, n), (N, T, n)
    SB = Sn @ B  # (N, T, n, m)
    Quu = luu_r + B.mT @ SB
    Qux = lux + SB.mT @ A
    Qu = lu + (sn.unsqueeze(-2) @ B).squeeze(-2)
    return 0.5 * (Quu + Quu.mT), Qux, Qu


def _scan_backward(A, B, lx, lu, lxx, lux, luu_r, vT, VT):
    """Backward pass by the parallel-in-time Riccati scan. Returns K, k, Q_u, Q_uu (regularised), None."""
    S, s = lqr_backward(A, B, lxx, lux, luu_r, lx, lu, VT, vT)
    Quu, Qux, Qu = _gains(A, B, lx, lu, lux, luu_r, S, s)
    L, _ = torch.linalg.cholesky_ex(Quu)
    sol = -torch.cholesky_solve(torch.cat([Qux, Qu.unsqueeze(-1)], -1), L)  # [K | k] (N, T, m, n+1)
    n = A.shape[-1]
    return sol[..., :n], sol[..., n], Qu, Quu, None


def _scan_box_backward(
    A, B, lx, lu, lxx, lux, luu_r, vT, VT, lo, hi, side, max_rounds: int = 30, warm=None, rounds_before_finish: int = 3
):
    """Control-bounded backward pass by scans with the clamped sets fixed, repeated until the box
    QPs at every step reproduce the clamped sets they were computed with.

    With clamped controls fixed, ``δu = D w + u_c`` (``D`` the free-set selector, ``u_c`` the bound
    values), the subproblem is again an LQ problem: ``B' = B D``, ``l_uu' = D l_uu D + (I − D)``,
    ``l_ux' = D l_ux``, ``l_u' = D (l_u + l_uu u_c)``, ``l_x' = l_x + l_uxᵀ u_c``, drift ``B u_c``
    (folded into ``l_x`` of the next step via ``c``). At a consistent clamped set the value
    functions equal those of the sequential box-DDP pass (the box QP's free gradient vanishes), so
    the gains do too. After ``rounds_before_finish`` rounds, the steps up to the latest mismatch
    are finished by the sequential box pass started from the (then exact) value function after it.
    Returns None when the sets do not settle (the caller falls back to the sequential pass).
    """
    N, T, n, m = B.shape
    eye = torch.eye(m, dtype=B.dtype, device=B.device)
    if side is None:
        side = torch.zeros(N, T, m, dtype=torch.int8, device=B.device)
    k = warm
    for r in range(max_rounds):
        free = side == 0
        f = free.to(B.dtype)
        uc = torch.where(side < 0, lo, torch.where(side > 0, hi, torch.zeros_like(lo)))  # (N, T, m)
        uc = torch.where(free, torch.zeros_like(uc), uc)
        Bf = B * f.unsqueeze(-2)  # B D
        luu_f = luu_r * (f.unsqueeze(-1) * f.unsqueeze(-2)) + eye * (1 - f).unsqueeze(-1)
        lux_f = lux * f.unsqueeze(-1)
        lu_f = (lu + (luu_r @ uc.unsqueeze(-1)).squeeze(-1)) * f
        lx_f = lx + (lux.mT @ uc.unsqueeze(-1)).squeeze(-1)
        lxx_f = lxx
        c = (B @ uc.unsqueeze(-1)).squeeze(-1)  # drift of the clamped controls (N, T, n)
        S, s = lqr_backward(A, Bf, lxx_f, lux_f, luu_f, lx_f, lu_f, VT, vT, c=c)
        Quu, Qux, Qu = _gains(A, B, lx, lu, lux, luu_r, S, s)
        k, side_new, _ = box_qp(Quu, Qu, lo, hi, k)
        mismatch = (side_new != side).any(-1).any(0)  # (T,) any problem
        if not bool(mismatch.any()):
            K = -free_solve(Quu, side_new == 0, Qux)
            return K, k, Qu, Quu, side_new
        side = side_new
        if r + 1 >= rounds_before_finish:
            # Every step after the latest mismatch t* is consistent, so V_{t*+1} of this round is
            # exact: finish steps 0 … t* with the sequential box pass from it (μ already in luu_r).
            ts = int(mismatch.nonzero().max()) + 1
            if ts == T:
                return None  # nothing settled: the caller runs the sequential pass
            K = -free_solve(Quu, side_new == 0, Qux)
            Kh, kh, Quh, Quuh, _, sh = sequential_backward(
                A[:, :ts], B[:, :ts], lx[:, :ts], lu[:, :ts], lxx[:, :ts], lux[:, :ts], luu_r[:, :ts],
                s[:, ts], S[:, ts], torch.zeros(N, dtype=B.dtype, device=B.device), lo[:, :ts], hi[:, :ts],
                warm=_side_start(side_new[:, :ts], lo[:, :ts], hi[:, :ts]),
            )  # fmt: skip
            return (torch.cat([Kh, K[:, ts:]], 1), torch.cat([kh, k[:, ts:]], 1), torch.cat([Quh, Qu[:, ts:]], 1),
                    torch.cat([Quuh, Quu[:, ts:]], 1),
                    torch.cat([sh, side_new[:, ts:]], 1))  # fmt: skip
    return None


def _forward(dynamics, x, u, K, k, alpha, bounds=None):
    """Closed-loop rollout of Eq. (6.3) with step ``alpha (N,)`` (controls clamped into the bounds):
    returns x_new (N,T+1,n), u_new (N,T,m)."""
    xs, us = [x[:, 0]], []
    ff = u + alpha[:, None, None] * k  # (N, T, m) û_t + α k_t
    for t in range(u.shape[1]):
        ut = torch.baddbmm(ff[:, t].unsqueeze(-1), K[:, t], (xs[-1] - x[:, t]).unsqueeze(-1)).squeeze(-1)
        if bounds is not None:
            ut = torch.minimum(torch.maximum(ut, bounds[0][:, t]), bounds[1][:, t])
        us.append(ut)
        xs.append(dynamics(xs[-1], ut))
    return torch.stack(xs, 1), torch.stack(us, 1)


def _pick(v: Tensor, first: Tensor) -> Tensor:
    """``v[first[i], i]`` for ``v (S, N, ...)``, ``first (N,)`` long → ``(N, ...)``."""
    idx = first.reshape(1, -1, *([1] * (v.ndim - 2))).expand(1, *v.shape[1:])
    return v.gather(0, idx).squeeze(0)


def _take_first(acc, a, xc, uc, Jc, x, u, J, alpha):
    """Per problem, the first accepted of ``S`` trial steps ``acc (S, N)`` (lengths ``a (S,)``,
    rollouts ``xc, uc``, costs ``Jc``) replaces ``x, u, J, alpha``; also returns ``acc.any(0)``."""
    any_acc, first = acc.any(0), acc.to(torch.int8).argmax(0)
    x = torch.where(any_acc[:, None, None], _pick(xc, first), x)
    u = torch.where(any_acc[:, None, None], _pick(uc, first), u)
    J = torch.where(any_acc, _pick(Jc, first), J)
    return x, u, J, torch.where(any_acc, a[first], alpha), any_acc


def _saturated_step(p: _Problem, x, u, J, mu, alphas):
    """The saturated-LQR first step of box-DDP (module docstring): unconstrained gains, controls
    clamped in the closed-loop rollout, the longest ``α`` that lowers the cost.

    Returns x, u, J (taken where accepted), took (N,) bool, accepted α (N,), n_f, n_j per problem."""
    derivs = p.derivatives(x, u)
    bounds, p.bounds = p.bounds, None
    try:
        K, k, _, _, ok = p.backward(derivs, u, mu)
    finally:
        p.bounds = bounds
    p.last_side = None  # the box pass that follows starts its QPs cold
    N = x.shape[0]
    searching = ok.clone()
    n_f = torch.zeros(N, dtype=torch.long, device=x.device)
    alpha_taken = torch.full((N,), math.nan, dtype=x.dtype, device=x.device)
    # The scan path's bounded linear trial clamps the unclamped closed loop's controls; the
    # saturated step needs the clamps inside the loop, so it rolls out step by step there.
    by_step = p.linear and p.scan and not p.compiled
    chunks = [alphas] if p.linear and p.compiled else [alphas[i : i + 1] for i in range(alphas.numel())]
    for a in chunks:
        a2 = a[:, None].expand(a.shape[0], N)
        if by_step:
            xc, uc = (v.unsqueeze(0) for v in _forward(p.f, x, u, K, k, a2[0], p.bounds))
        else:
            xc, uc = p.trial(x, u, K, k, a2)  # clamps inside the closed loop
        Jc = trajectory_cost(p.lt, p.lT, xc, uc)  # (S, N)
        n_f = n_f + searching.long() * a.shape[0]
        acc = searching & torch.isfinite(Jc) & (Jc < J)
        x, u, J, alpha_taken, any_acc = _take_first(acc, a, xc, uc, Jc, x, u, J, alpha_taken)
        searching = searching & ~any_acc
        if not bool(searching.any()):
            break
    took = ok & ~searching
    return x, u, J, took, alpha_taken, n_f, torch.ones(N, dtype=torch.long, device=x.device)


def _solve(p: _Problem, x0, u, max_iter, tol, rtol, mu_init, mu_min, mu_max, mu_factor, armijo, max_line_search,
           saturated_start=True):  # fmt: skip
    N = x0.shape[0]
    dev, dt = x0.device, x0.dtype
    if p.bounds is not None:
        u = torch.minimum(torch.maximum(u, p.bounds[0]), p.bounds[1])
    long0 = torch.zeros(N, dtype=torch.long, device=dev)
    n_f, n_j = long0.clone(), long0.clone()
    x = p.rollout(x0, u)
    J = trajectory_cost(p.lt, p.lT, x, u)
    n_f = n_f + 1
    if not bool(torch.isfinite(J).all()):
        raise ValueError("the cost of the initial guess is not finite; check x0, u_init and the callables")
    mu = torch.full((N,), mu_init, dtype=dt, device=dev)
    active = torch.ones(N, dtype=torch.bool, device=dev)
    converged = torch.zeros(N, dtype=torch.bool, device=dev)
    small_step = torch.zeros(N, dtype=torch.bool, device=dev)
    nan = torch.full((N,), math.nan, dtype=dt, device=dev)
    history = [{"cost": J.clone(), "mu": mu.clone(), "alpha": nan.clone()}]
    K = k = None
    iterations = 0
    mu_bump = max(mu_min, 1e-8)  # floor of an increased μ, so that μ = 0 can grow
    moved = active.clone()  # problems whose nominal changed since the last linearisation
    derivs = None
    alphas = 0.5 ** torch.arange(max_line_search, dtype=dt, device=dev)  # (S,)
    first_it = 0
    if p.bounds is not None and saturated_start:
        x, u, J, took, a0, df, dj = _saturated_step(p, x, u, J, mu, alphas)
        n_f, n_j = n_f + df, n_j + dj
        if bool(took.any()):
            first_it = iterations = 1
            history.append({"cost": J.clone(), "mu": mu.clone(), "alpha": a0})
    for it in range(first_it, max_iter + 1):
        if bool(moved.any()):
            derivs = p.derivatives(x, u)
            n_j = n_j + moved.long()
        # Backward pass; raise μ where Q_uu + μI is not positive definite.
        while True:
            Kn, kn, dV1, dV2, ok = p.backward(derivs, u, mu, p.last_side)
            bad = active & ~ok
            if not bool(bad.any()):
                break
            mu = torch.where(bad, torch.clamp(mu * mu_factor, min=mu_bump), mu)
            active = active & ~(bad & (mu > mu_max))
            mu = torch.clamp(mu, max=mu_max)
        # Gains around the current nominal (kept for problems that stopped earlier).
        all_active = bool(active.all())
        K = Kn if K is None or all_active else torch.where(active[:, None, None, None], Kn, K)
        k = kn if k is None or all_active else torch.where(active[:, None, None], kn, k)
        expected = -(dV1 + dV2)  # predicted decrease of a full step
        newly = active & ((expected < tol) | small_step)
        converged = converged | newly
        active = active & ~newly
        if not bool(active.any()) or it == max_iter:
            break
        iterations = it + 1
        # Backtracking line search on α, per problem: α = 1 first, the other steps all at once
        # when linear rollouts make them cheap, else one at a time.
        searching = active.clone()
        x_new, u_new, J_new = x, u, J
        accepted_alpha = nan.clone()
        batched = p.parallel_ls
        chunks = [alphas[:1], alphas[1:]] if batched else [alphas[i : i + 1] for i in range(max_line_search)]
        for a in chunks:
            if a.numel() == 0:
                break
            a2 = a[:, None].expand(a.shape[0], N)  # (S, N)
            xc, uc = p.trial(x, u, Kn, kn, a2)
            Jc = trajectory_cost(p.lt, p.lT, xc, uc)  # (S, N)
            n_f = n_f + searching.long() * a.shape[0]
            pred = -(a2 * dV1 + a2**2 * dV2)
            acc = searching & torch.isfinite(Jc) & (J - Jc >= armijo * pred) & (Jc < J)  # (S, N)
            if a.shape[0] == 1 and bool(acc.all()):  # the common case: every problem took this step
                x_new, u_new, J_new, accepted_alpha = xc[0], uc[0], Jc[0], a.expand(N)
                searching = searching & ~acc[0]
                break
            x_new, u_new, J_new, accepted_alpha, any_acc = _take_first(acc, a, xc, uc, Jc, x_new, u_new, J_new,
                                                                       accepted_alpha)  # fmt: skip
            searching = searching & ~any_acc
            if not bool(searching.any()):
                break
        took = active & ~searching
        moved = took
        small_step = took & ((J - J_new) <= rtol * J.abs())
        x, u = x_new, u_new
        J = torch.where(took, J_new, J)
        # Levenberg update: relax after success, stiffen after failure.
        mu = torch.where(took, torch.clamp(mu / mu_factor, min=mu_min), mu)
        failed = active & searching
        mu = torch.where(failed, torch.clamp(mu * mu_factor, min=mu_bump), mu)
        active = active & ~(failed & (mu > mu_max))
        mu = torch.clamp(mu, max=mu_max)
        history.append({"cost": J.clone(), "mu": mu.clone(), "alpha": accepted_alpha})
    p.final_mu = mu
    return ILQRResult(x=x, u=u, K=K, k=k, cost=J, converged=converged, iterations=iterations,
                      n_f=n_f, n_j=n_j, history=history, recursion=p.used)  # fmt: skip
