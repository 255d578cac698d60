"""iSLS, Algorithm 5 of the thesis (Section 4.3.3): iterative eSLS on linearised dynamics.

:class:`QuadraticCost` is the exact stacked quadratic cost (dense or block-structured precision);
a callable cost is quadratised by ``torch.func`` with its Hessians projected onto the PSD cone by
:func:`psd_clip`, whose backward pass is the Daleckii-Krein formula (finite at repeated
eigenvalues, where the backward pass of ``torch.linalg.eigh`` returns NaN).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from anticipatory.control.feedback import FeedbackLaw
from anticipatory.control.sls.common import check_stack, mv
from anticipatory.control.sls.esls import ESLSResult, SLSMethod, esls
from anticipatory.control.sls.precision import BlockPrecision, Precision, precision_matmul
from anticipatory.control.validation import check_psd, check_tensor

__all__ = ["QuadraticCost", "isls", "ISLSResult", "psd_clip", "linearize"]


def _qmv(Q: Precision, v: torch.Tensor) -> torch.Tensor:
    """``Q v`` for ``v`` ``(*B, N*nx)`` and a dense or block-structured ``Q``."""
    if isinstance(Q, BlockPrecision):
        flat = v.reshape(-1, v.shape[-1])  # (b, N*nx)
        return Q.matmul(flat.transpose(0, 1)).transpose(0, 1).reshape(v.shape)
    return mv(Q, v)


class _PSDClip(torch.autograd.Function):
    """``V max(Λ, floor) V'`` of a symmetric matrix, with the Daleckii-Krein backward pass."""

    @staticmethod
    def forward(ctx, M: torch.Tensor, floor: float) -> torch.Tensor:
        ev, V = torch.linalg.eigh(0.5 * (M + M.transpose(-1, -2)))
        fv = ev.clamp_min(floor)
        ctx.save_for_backward(ev, V, fv)
        ctx.floor = floor
        return (V * fv.unsqueeze(-2)) @ V.transpose(-1, -2)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        ev, V, fv = ctx.saved_tensors
        # first divided differences of f(λ) = max(λ, floor) (the Loewner matrix): 1 where both
        # eigenvalues are above the floor, 0 where both are below, (f_i - f_j)/(λ_i - λ_j) in between;
        # for equal eigenvalues the derivative f'(λ_i) (this is where eigh's backward divides by 0)
        above = ev > ctx.floor
        d = ev.unsqueeze(-1) - ev.unsqueeze(-2)
        df = fv.unsqueeze(-1) - fv.unsqueeze(-2)
        straddle = above.unsqueeze(-1) != above.unsqueeze(-2)
        ratio = torch.where(straddle, df / torch.where(straddle, d, torch.ones_like(d)), torch.zeros_like(d))
        both = (above.unsqueeze(-1) & above.unsqueeze(-2)).to(ev.dtype)
        L = torch.where(straddle, ratio.clamp(0.0, 1.0), both)
        Gs = 0.5 * (grad + grad.transpose(-1, -2))
        Gt = V.transpose(-1, -2) @ Gs @ V
        return V @ (L * Gt) @ V.transpose(-1, -2), None


def psd_clip(M: torch.Tensor, floor: float = 0.0) -> torch.Tensor:
    """Projection of ``(M + M')/2`` ``(*B, n, n)`` onto ``{X = X', X >= floor I}`` by eigenvalue clipping.

    Differentiable (also at repeated eigenvalues, e.g. the many zero eigenvalues of a cost Hessian
    that only involves a few time steps): the backward pass is ``V (L ∘ V'ḠV) V'`` with the Loewner
    matrix ``L_ij = (f(λ_i) - f(λ_j)) / (λ_i - λ_j)`` of ``f = max(·, floor)`` (``f'(λ_i)`` on ties),
    the Daleckii-Krein formula. Where every eigenvalue exceeds ``floor`` it is the identity map.
    """
    return _PSDClip.apply(M, float(floor))


@dataclass(frozen=True)
class QuadraticCost:
    """Stacked quadratic cost ``x'Qx - 2q'x + u'Ru - 2r'u + const`` (``= ||x - x_d||^2_Q + ||u - u_d||^2_R``).

    Attributes:
        Q: ``(N*nx, N*nx)`` PSD (dense, or a :class:`~anticipatory.control.sls.precision.BlockPrecision`, which
        makes :func:`isls` use the structured solver); q: ``(N*nx,)``; R: ``(N*nu, N*nu)`` PD; r: ``(N*nu,)``;
        const: constant (only changes reported values, e.g. from ``build_precision(return_constant=True)``).
    """

    Q: Precision
    q: torch.Tensor
    R: torch.Tensor
    r: torch.Tensor
    const: float = 0.0

    @staticmethod
    def tracking(Q: Precision, R: torch.Tensor, x_d: torch.Tensor, u_d: torch.Tensor | None = None) -> QuadraticCost:
        """From references ``x_d`` ``(N, nx)`` and ``u_d`` ``(N, nu)``."""
        q = precision_matmul(Q, x_d.reshape(-1))
        r = R @ u_d.reshape(-1) if u_d is not None else R.new_zeros(R.shape[-1])
        return QuadraticCost(Q=Q, q=q, R=R, r=r)

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Value for ``x`` ``(*B, N, nx)``, ``u`` ``(*B, N, nu)``; returns ``(*B,)``."""
        xs = x.reshape(*x.shape[:-2], -1)
        us = u.reshape(*u.shape[:-2], -1)
        quad = (xs * (_qmv(self.Q, xs) - 2 * self.q)).sum(-1) + (us * (mv(self.R, us) - 2 * self.r)).sum(-1)
        return quad + self.const


@dataclass(frozen=True)
class ISLSResult:
    """Result of :func:`isls`.

    The controller is ``u = u_hat + K (x - x_hat) + k`` on the stacked history. ``controller``
    holds the eSLS solve at the final nominal (its ``k`` is the last Newton step, ~0 at
    convergence) with the adaptation maps, so a new target only changes ``k``
    (:meth:`adapt`, Section 4.3.2).

    Attributes:
        x: ``(N, nx)`` nominal states; u: ``(N, nu)`` nominal controls.
        controller: :class:`ESLSResult` of the final linearisation (``F_x, F_u`` included).
        cost: final cost; converged: ``|Δc| <= tol``; iterations; history: costs of accepted iterates
        (monotonically decreasing); n_rollouts: number of nonlinear closed-loop rollouts; times:
        seconds per iteration; Qx, Ru: ``Q x_hat`` and ``R u_hat`` of a :class:`QuadraticCost`;
        q_solve, r_solve: the cost's linear terms at the final solve, so that :meth:`adapt` only
        multiplies the *change* of ``q, r`` (nonzero at a few time steps for a moved target).
    """

    x: torch.Tensor
    u: torch.Tensor
    controller: ESLSResult
    cost: float
    converged: bool
    iterations: int
    history: list[float] = field(default_factory=list)
    n_rollouts: int = 0
    times: list[float] = field(default_factory=list)
    Qx: torch.Tensor | None = None
    Ru: torch.Tensor | None = None
    q_solve: torch.Tensor | None = None
    r_solve: torch.Tensor | None = None

    @property
    def K(self) -> torch.Tensor:
        return self.controller.K

    @property
    def k(self) -> torch.Tensor:
        return self.controller.k

    def adapt(self, cost: QuadraticCost) -> torch.Tensor:
        """Feedforward ``k`` ``(N*nu,)`` for a new quadratic cost with the same ``Q``, ``R`` (new ``q, r``).

        In the increments ``Δx = x - x_hat``: ``q_Δ = q - Q x_hat``, ``r_Δ = r - R u_hat`` and
        ``k = F_q q_Δ + F_r r_Δ`` (Section 4.3.2). Exact for linear dynamics; for nonlinear ones only
        valid near the nominal. ``cost.Q`` and ``cost.R`` must be those of the solve. Computed as
        ``k_solve + F_q (q - q_solve) + F_r (r - r_solve)`` (linearity), so only the time blocks where
        the linear terms changed enter the product.
        """
        if self.q_solve is not None:
            dq, dr = cost.q - self.q_solve, cost.r - self.r_solve
            if not bool(dr.any()):
                dr = None
            return self.controller.k + self.controller.adapt(q=dq, r=dr)
        Qx = _qmv(cost.Q, self.x.reshape(-1)) if self.Qx is None else self.Qx
        Ru = mv(cost.R, self.u.reshape(-1)) if self.Ru is None else self.Ru
        return self.controller.adapt(q=cost.q - Qx, r=cost.r - Ru)

    def rollout(
        self, f: Callable, x0: torch.Tensor, k: torch.Tensor | None = None, w: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Nonlinear closed loop ``u_t = u_hat_t + sum_s K_ts (x_s - x_hat_s) + k_t`` from ``x0`` ``(nx,)``.

        ``w`` ``(N-1, nx)``: additive disturbances. Returns ``x (N, nx)``, ``u (N, nu)``.
        """
        return self.feedback(k).rollout_nonlinear(f, x0, w=w)

    def feedback(self, k: torch.Tensor | None = None) -> FeedbackLaw:
        """The controller ``u = u_hat + K (x - x_hat) + k`` as a
        :class:`~anticipatory.control.feedback.FeedbackLaw` (``k`` overrides the feedforward)."""
        c = self.controller
        return FeedbackLaw(c.K, self.k if k is None else k, c.nx, c.nu, x_ref=self.x, u_ref=self.u)


def _rollout_open(f, x0, u):
    xs = [x0]
    for t in range(u.shape[0] - 1):
        xs.append(f(xs[-1], u[t]))
    return torch.stack(xs)


def linearize(f, x, u):
    """Jacobians ``A_t = df/dx``, ``B_t = df/du`` at ``(x_t, u_t)``, ``t = 0..N-2``, by ``torch.func``.

    ``f`` must map ``(nx,), (nu,) -> (nx,)``; it is vmapped over time. If ``f`` is not vmap-able,
    falls back to reverse mode on the time-batched sum (``f`` must then accept ``(T, nx), (T, nu)``).
    """
    xs, us = x[:-1].detach(), u[:-1].detach()
    try:
        A, B = torch.func.vmap(torch.func.jacrev(f, argnums=(0, 1)))(xs, us)
    except (RuntimeError, NotImplementedError, TypeError):
        A, B = _jacobian_batched(f, xs, us)
    return A, B


def _jacobian_batched(f, xs, us):
    """Per-step Jacobians of a time-batched ``f((T, nx), (T, nu)) -> (T, nx)`` (steps independent)."""
    xs = xs.clone().requires_grad_(True)
    us = us.clone().requires_grad_(True)
    with torch.enable_grad():
        y = f(xs, us)
        rows_x, rows_u = [], []
        for i in range(y.shape[-1]):
            gx, gu = torch.autograd.grad(y[:, i].sum(), (xs, us), retain_graph=True)
            rows_x.append(gx)
            rows_u.append(gu)
    return torch.stack(rows_x, dim=-2).detach(), torch.stack(rows_u, dim=-2).detach()


def _quadratize(cost, x, u):
    """Stacked quadratic model of ``cost`` at ``(x, u)`` in the increments (4.10)-(4.11).

    Returns ``(Q, q_Δ, R, r_Δ)`` with ``cost(x+Δx, u+Δu) ≈ c + Δx'QΔx - 2q_Δ'Δx + Δu'RΔu - 2r_Δ'Δu``:
    for a :class:`QuadraticCost` this is exact; otherwise ``Q = C_xx / 2``, ``q_Δ = -c_x / 2`` (and
    likewise for ``u``), with ``C_ux = 0`` as in the thesis and the Hessians projected onto the PSD
    cone (eigenvalue clipping, :func:`psd_clip`, differentiable also at repeated eigenvalues) so that
    (4.12) stays convex. Writing the model with linear terms avoids
    the thesis's ``x_d = -C_xx^{-1} c_x``, which needs an invertible ``C_xx``.
    """
    xs, us = x.reshape(-1), u.reshape(-1)
    if isinstance(cost, QuadraticCost):
        return cost.Q, cost.q - _qmv(cost.Q, xs), cost.R, cost.r - mv(cost.R, us)
    N, nx = x.shape
    nu = u.shape[-1]

    def c(xv, uv):
        return cost(xv.reshape(N, nx), uv.reshape(N, nu))

    gx, gu = torch.func.grad(c, argnums=(0, 1))(xs, us)
    Cxx = torch.func.hessian(c, argnums=0)(xs, us)
    Cuu = torch.func.hessian(c, argnums=1)(xs, us)

    Q = 0.5 * psd_clip(Cxx, 0.0)
    R = 0.5 * psd_clip(Cuu, 1e-9 * max(1.0, float(Cuu.detach().diagonal().abs().max())))
    return Q, -0.5 * gx, R, -0.5 * gu


def isls(
    f: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    x0: torch.Tensor,
    u_init: torch.Tensor,
    cost: QuadraticCost | Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    max_iter: int = 50,
    tol: float = 1e-8,
    alphas: Sequence[float] = (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.015625, 0.0078125),
    validate: bool = True,
    method: SLSMethod | str = "auto",
) -> ISLSResult:
    """Iterative system level synthesis, Algorithm 5.

    Each iteration linearises ``f`` around the nominal (``A_t, B_t`` by ``torch.func``), quadratises
    the cost (4.10)-(4.11), solves the eSLS problem (4.12) in ``Δx, Δu`` (:func:`esls` with linear
    terms) and line-searches the feedforward term: the nonlinear closed loop
    ``Δu = K Δx + α k`` is rolled out for ``α`` in ``alphas`` and the first ``α`` that decreases the
    true cost is accepted (the thesis's ``d_u <- α d_u``, equivalently ``k <- α k``). Stops when the
    accepted decrease ``|Δc| <= tol * max(1, |c|)``, when no ``α`` decreases the cost, or after
    ``max_iter`` iterations.

    Args:
        f: one-step dynamics ``x_{t+1} = f(x_t, u_t)``, ``(nx,), (nu,) -> (nx,)`` (vmap-able, or
            also accepting time batches ``(T, nx), (T, nu)``).
        x0: ``(nx,)`` initial state. u_init: ``(N, nu)`` initial controls (``u_{N-1}`` is unused by
            the dynamics).
        cost: :class:`QuadraticCost` (exact quadratic model) or a callable
            ``cost(x (N, nx), u (N, nu)) -> ()`` (derivatives by ``torch.func``).
        max_iter, tol, alphas: stopping and line-search settings.
        method: eSLS solver of each iteration (:func:`anticipatory.control.sls.esls.esls`): ``"structured"`` never
            forms ``(N*nx)^2`` matrices (``"auto"``: structured iff ``cost.Q`` is a
            :class:`~anticipatory.control.sls.precision.BlockPrecision`).

    Returns:
        :class:`ISLSResult` (the final eSLS controller carries ``F_x, F_u`` for fast adaptation).

    Differentiability: the nominal ``x, u`` are detached (the iterations run under ``no_grad``); the
    final controller ``K, k`` is a differentiable function of the cost's tensors (``Q, q, R, r`` of
    a :class:`QuadraticCost`, or tensors a callable cost closes over, through its ``torch.func``
    gradient and Hessian) and of the linearisation. A closed-loop rollout
    (:meth:`ISLSResult.rollout`) from ``x0`` therefore carries gradients with respect to these and
    to ``x0``: at a converged solution ``k`` is the Newton step of the quadratic model (4.12), so
    ``d rollout / dθ`` is the implicit derivative of the optimum *of that model*. It is exact for
    linear dynamics with a cost whose Hessian is PSD and has no ``x``-``u`` cross terms (the model
    (4.10)-(4.11) is then exact to second order); for nonlinear ``f`` it is the Gauss-Newton
    approximation that drops the ``λ'∇²f`` terms, as iLQR's.
    """
    check_tensor("x0", x0, 1)
    check_tensor("u_init", u_init, 2)
    if not callable(f):
        raise TypeError("f must be callable f(x, u) -> x_next")
    if not (isinstance(cost, QuadraticCost) or callable(cost)):
        raise TypeError("cost must be a QuadraticCost or a callable cost(x, u) -> scalar")
    nx = x0.shape[-1]
    N, nu = u_init.shape
    if N < 2:
        raise ValueError("u_init must have at least 2 time steps")
    method = SLSMethod.parse(method, "method")
    if isinstance(cost, QuadraticCost):
        if isinstance(cost.Q, BlockPrecision):
            if cost.Q.shape != (N * nx, N * nx):
                raise ValueError(f"cost.Q must have shape ({N * nx}, {N * nx}), got {tuple(cost.Q.shape)}")
        else:
            check_stack("cost.Q", cost.Q, N * nx)
        check_stack("cost.R", cost.R, N * nu)
        if validate:
            check_psd("cost.Q", cost.Q.diag if isinstance(cost.Q, BlockPrecision) else cost.Q)
            check_psd("cost.R", cost.R, strict=True)

    def total(x, u):
        return float(torch.as_tensor(cost(x, u)).detach())

    u = u_init.detach().clone()
    with torch.no_grad():
        x = _rollout_open(f, x0, u)
    if not torch.isfinite(x).all():
        raise ValueError("the initial rollout of u_init diverged (NaN/Inf states)")
    c = total(x, u)
    history, times = [c], []
    converged, n_roll, iterations = False, 1, 0
    ctrl = None
    for it in range(1, max_iter + 1):
        iterations = it
        t0 = time.perf_counter()
        A, B = linearize(f, x, u)
        Q, q, R, r = _quadratize(cost, x, u)
        ctrl = None  # free the previous controller before the new solve (memory at large N)
        ctrl = esls(A, B, Q, R, q=q, r=r, validate=False, method=method)
        accepted = False
        with torch.no_grad():
            for a in alphas:
                law = FeedbackLaw(ctrl.K, a * ctrl.k, ctrl.nx, ctrl.nu, x_ref=x, u_ref=u, validate=False)
                xn, un = law.rollout_nonlinear(f, x0)
                n_roll += 1
                if not torch.isfinite(xn).all():
                    continue
                cn = total(xn, un)
                if cn < c:
                    accepted = True
                    break
        times.append(time.perf_counter() - t0)
        if not accepted:
            converged = True  # no descent along the Newton direction: a (local) optimum to precision
            break
        dc = c - cn
        x, u, c = xn, un, cn
        history.append(c)
        if dc <= tol * max(1.0, abs(c)):
            converged = True
            break
    # final controller at the returned nominal, with the adaptation maps (Section 4.3.2)
    A, B = linearize(f, x, u)
    Q, q, R, r = _quadratize(cost, x, u)
    ctrl = None
    ctrl = esls(A, B, Q, R, q=q, r=r, adaptation=True, validate=False, method=method)
    return ISLSResult(
        x=x, u=u, controller=ctrl, cost=c, converged=converged, iterations=iterations, history=history,
        n_rollouts=n_roll, times=times, Qx=_qmv(Q, x.reshape(-1)) if isinstance(cost, QuadraticCost) else None,
        Ru=mv(R, u.reshape(-1)) if isinstance(cost, QuadraticCost) else None,
        q_solve=cost.q if isinstance(cost, QuadraticCost) else None,
        r_solve=cost.r if isinstance(cost, QuadraticCost) else None,
    )  # fmt: skip
