"""Bilevel hierarchical iLQR (thesis Section 5.5, Eqs. 5.19–5.26).

``bilevel_hierarchical_ilqr(g1, g2, u0, R, ...)`` solves ``min ‖g_2‖² + ‖u‖²_R`` subject to
``‖g_1‖²`` minimal by Gauss–Newton nullspace steps (5.21)–(5.26) and a line search on the merit of
Section 5.5 (:class:`Merit`), returning a :class:`BilevelILQRResult`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import torch

from anticipatory.control.nullspace.ik import MAX_PENALTY, value_and_jacobian
from anticipatory.control.nullspace.linalg import (
    matrix_scale,
    nullspace_from_pinv,
    pinv,
    pinv_and_condition,
    quad,
    roundoff_atol,
)
from anticipatory.control.options import Option
from anticipatory.control.validation import check_nonneg, check_psd, check_tensor

__all__ = ["Merit", "BilevelILQRResult", "bilevel_hierarchical_ilqr"]


# ----------------------------------------------------------------------------------------------
# bilevel hierarchical iLQR (5.19–5.26)
# ----------------------------------------------------------------------------------------------


class Merit(Option):
    """Violation term of the line-search merit of :func:`bilevel_hierarchical_ilqr`."""

    __option__ = "merit"

    KKT_L1 = "kkt_l1"  # μ ‖∇g_1ᵀ g_1‖_1, Section 5.5
    PENALTY = "penalty"  # μ ‖g_1‖², the quadratic penalty of Section 5.1



@dataclass
class BilevelILQRResult:
    """Result of :func:`bilevel_hierarchical_ilqr`.

    Attributes:
        u: ``(*B, M)`` stacked controls.
        converged: ``(*B,)`` bool; iterations: Gauss–Newton iterations run.
        n_f, n_j: residual and Jacobian evaluations (batched calls).
        mu: ``(*B,)`` final merit weight.
        primary_cost: ``(*B,)`` ``‖g_1(u)‖²``; secondary_cost: ``(*B,)`` ``‖g_2(u)‖² + ‖u‖²_R``;
        stationarity: ``(*B,)`` the violation term of the merit: ``‖∇g_1ᵀ g_1‖_1`` (the KKT residual
            of the lower level) for ``Merit.KKT_L1``, ``‖g_1‖²`` for ``Merit.PENALTY``.
        history: per iteration the ``(*B,)`` merit values.
        step_sizes: per iteration the ``(*B,)`` accepted step sizes ``α`` (0 where none was accepted).
    """

    u: torch.Tensor
    converged: torch.Tensor
    iterations: int
    n_f: int
    n_j: int
    mu: torch.Tensor
    primary_cost: torch.Tensor
    secondary_cost: torch.Tensor
    stationarity: torch.Tensor
    history: list[torch.Tensor] = field(default_factory=list)
    step_sizes: list[torch.Tensor] = field(default_factory=list)


def bilevel_hierarchical_ilqr(
    g1: Callable[[torch.Tensor], torch.Tensor],
    g2: Callable[[torch.Tensor], torch.Tensor],
    u0: torch.Tensor,
    R: torch.Tensor,
    mu0: float = 1.0,
    damping: float = 0.0,
    rtol: float | None = None,
    max_iter: int = 50,
    tol: float = 1e-9,
    ftol: float = 1e-12,
    max_line_search: int = 30,
    merit: Merit | str = "kkt_l1",
    second_order_correction: bool = True,
    lagrangian_hessian: bool = False,
) -> BilevelILQRResult:
    """Bilevel hierarchical iLQR (Section 5.5).

    Solves (5.19) ``min_u ‖g_2(u)‖² + ‖u‖²_R  s.t. ‖g_1(u)‖² is minimum`` through its single-level
    form (5.20) with the KKT condition ``∇g_1ᵀ g_1 = 0``. Each Gauss–Newton iteration solves
    (5.21) by the nullspace method:

    - (5.22)–(5.23): ``Δu⁽¹⁾ = -∇g_1^† g_1`` and ``N_1 = I - ∇g_1^† ∇g_1``;
    - (5.25): ``y* = -(N_1 (∇g_2ᵀ∇g_2 + R) N_1)^† (∇g_2ᵀ(∇g_2 Δu⁽¹⁾ + g_2) + R (Δu⁽¹⁾ + u_k))``;
    - (5.26): ``Δu* = Δu⁽¹⁾ + N_1 y*``;

    followed by a backtracking line search on the merit function of Section 5.5
    ``M(u) = ‖g_2(u)‖² + ‖u‖²_R + μ ‖∇g_1(u)ᵀ g_1(u)‖_1`` (``merit="kkt_l1"``, accept when ``M`` does
    not increase, as in (5.7)), or on the quadratic-penalty merit of Section 5.1 with ``‖g_1(u)‖²`` in
    place of the KKT residual (``merit="penalty"``). The Gauss–Newton direction always decreases
    ``‖g_1‖²`` to first order, whereas ``‖∇g_1ᵀ g_1‖_1`` also contains the neglected second
    derivatives of ``g_1``, so far from a zero-residual solution the KKT merit can stall (all step
    sizes rejected) where the penalty merit keeps going. μ is raised to the N&W bound below before
    each line search and ``μ ← 10 μ`` when the violation did not decrease or no step was accepted
    (Algorithm 3's heuristic). ``g_i`` are residuals of the trajectory (the dynamics
    ``x = F(x0, u)`` composed inside), so for quadratic costs (5.27)–(5.29) one unit step is exact.

    Args:
        g1, g2: callables ``(*B, M) -> (*B, m_i)``, acting sample-wise.
        u0: ``(*B, M)`` initial controls.
        R: ``(*B, M, M)`` (or ``(M, M)``) positive-definite control precision.
        mu0: initial merit weight (> 0). damping, rtol: pseudoinverse options.
        merit: :class:`Merit` (or its value) selecting the violation term of the merit function.
        second_order_correction: when a trial point is rejected, also try it followed by the
            Gauss–Newton restoration step ``-∇g_1^† g_1`` evaluated there (Nocedal & Wright 18.3)
            before halving the step; it leaves the quadratic case (one exact step) unchanged.
        lagrangian_hessian: add the primary task's curvature ``½ ∇²(λᵀ g_1)`` (least-squares
            multipliers ``λ = −∇g_1^†ᵀ ∇sec``) to the nullspace Hessian of (5.25) — an SQP step on
            (5.19) instead of the thesis's Gauss–Newton step (falls back to (5.25) where the projected
            Hessian is not positive semi-definite). Without it the step ignores how the primary
            task bends inside its nullspace: when the tasks conflict strongly (large λ) the step is too
            long by a large factor and the line search settles at α ≈ 1/32 for every iteration
            (linear convergence: the arm example of ``anticipatory.experiments.nullspace.agents`` needs ~150
            iterations with either merit; with it, about 20). Used only once ``‖g_1‖² ≤ 1e-8 (1 + sec)``
            (the multipliers mean something on the primary's solution set); before, (5.25).
        max_iter, tol, ftol, max_line_search: stopping parameters: converged when an accepted step
            has ``‖u_{k+1} - u_k‖_∞ < tol`` or changes the merit by at most ``ftol (1 + |M|)``.

    Returns:
        :class:`BilevelILQRResult`.
    """
    u0 = check_tensor("u0", u0, 1)
    M_ = u0.shape[-1]
    R = check_tensor("R", R, 2)
    if R.shape[-2:] != (M_, M_):
        raise ValueError(f"R must have shape (*B, {M_}, {M_}), got {tuple(R.shape)}")
    check_psd("R", R, strict=True)
    if not callable(g1) or not callable(g2):
        raise TypeError("g1 and g2 must be callables (*B, M) -> (*B, m)")
    if not (isinstance(mu0, (int, float)) and mu0 > 0 and math.isfinite(mu0)):
        raise ValueError(f"mu0 must be a positive finite float, got {mu0!r}")
    if not (isinstance(max_iter, int) and max_iter >= 1):
        raise ValueError(f"max_iter must be a positive int, got {max_iter!r}")
    damping = check_nonneg("damping", damping)
    ftol = check_nonneg("ftol", ftol)
    merit = Merit.parse(merit)
    batch = u0.shape[:-1]
    n_f = n_j = 0

    def evaluate(u: torch.Tensor):
        r1, J1 = value_and_jacobian(g1, u, "g1")
        r2, J2 = value_and_jacobian(g2, u, "g2")
        for name, r in (("g1", r1), ("g2", r2)):
            if r.shape[:-1] != batch:
                raise ValueError(f"{name} must return shape (*B, m) with B={tuple(batch)}, got {tuple(r.shape)}")
        return r1, J1, r2, J2

    def violation(r1, J1):
        if merit is Merit.KKT_L1:
            return (J1.mT @ r1.unsqueeze(-1)).squeeze(-1).abs().sum(-1)  # ‖∇g_1ᵀ g_1‖_1
        return (r1 * r1).sum(-1)  # ‖g_1‖² (Section 5.1)

    def merit_parts(u, r1, J1, r2):
        sec = (r2 * r2).sum(-1) + quad(u, R.expand(*batch, M_, M_))
        return sec, violation(r1, J1)

    u = u0.clone()
    mu = u0.new_full(batch, float(mu0))
    r1, J1, r2, J2 = evaluate(u)
    n_f += 1
    n_j += 1
    converged = torch.zeros(batch, dtype=torch.bool, device=u.device)
    history: list[torch.Tensor] = []
    it = 0
    step_sizes: list[torch.Tensor] = []
    Rb = R.expand(*batch, M_, M_)
    while it < max_iter:
        it += 1
        J1p, cond1 = pinv_and_condition(J1, damping=damping, rtol=rtol)  # (*B, M, m1), (*B,)
        du1 = -(J1p @ r1.unsqueeze(-1)).squeeze(-1)  # Eq. (5.22)
        N1 = nullspace_from_pinv(J1, J1p)  # (*B, M, M)
        H = N1 @ (J2.mT @ J2 + Rb) @ N1
        sec0, stat0 = merit_parts(u, r1, J1, r2)
        grad_sec = 2.0 * ((J2.mT @ r2.unsqueeze(-1)).squeeze(-1) + (Rb @ u.unsqueeze(-1)).squeeze(-1))  # ∇sec
        if lagrangian_hessian:
            lam = -(J1p.mT @ grad_sec.unsqueeze(-1)).squeeze(-1)  # (*B, m1): ∇sec + ∇g_1ᵀ λ = 0 in least squares

            def lag_grad(v, lam=lam):  # per-sample ∇_u (λᵀ g_1) (g_1 acts sample-wise)
                return torch.func.grad(lambda w: (lam * g1(w)).sum())(v)

            _, Hc = value_and_jacobian(lag_grad, u, "g1")  # (*B, M, M)
            n_j += 1
            Hl = H + N1 @ (0.5 * (Hc + Hc.mT)) @ N1  # the model is in units of sec: ½ ∇²L
            psd = torch.linalg.eigvalsh(Hl).amin(-1) >= -1e-10 * torch.linalg.matrix_norm(Hl, 2).clamp(min=1.0)
            # λ is only meaningful on the primary's solution set: far from it the curvature term can
            # steer to a poor stationary point (measured: a 3-link arm from rest ends at cost 142.7
            # instead of 6.8), so the Gauss–Newton step of (5.25) is kept until ‖g_1‖² is small.
            near = (r1 * r1).sum(-1) <= 1e-8 * (1.0 + sec0)
            H = torch.where((psd & near)[..., None, None], Hl, H)
        g = (J2.mT @ ((J2 @ du1.unsqueeze(-1)).squeeze(-1) + r2).unsqueeze(-1)).squeeze(-1) + (
            Rb @ (du1 + u).unsqueeze(-1)
        ).squeeze(-1)
        # N_1 H N_1 carries the round-off of H and that of N_1 (≲ M ε κ(∇g_1)): threshold at that bound
        atol_H = roundoff_atol(matrix_scale(H) + matrix_scale(J2.mT @ J2 + Rb), M_, u.dtype, cond=cond1)
        Hp = pinv(H, rtol=rtol, atol=atol_H)
        if damping == 0.0:
            Hp = Hp @ N1  # = Hp for the projector N_1; projects g first (see nullspace_lqt)
        y = -(Hp @ g.unsqueeze(-1)).squeeze(-1)  # Eq. (5.25)
        du = du1 + (N1 @ y.unsqueeze(-1)).squeeze(-1)  # Eq. (5.26)
        du = torch.where(converged.unsqueeze(-1), torch.zeros_like(du), du)
        # "ρ chosen large enough" (Section 5.1, [104]): the merit weight must dominate the model
        # change of the upper objective along Δu, μ ≥ (∇secᵀΔu + ΔuᵀHΔu) / (½ pred) with ``pred``
        # the decrease of the violation predicted by the linearisation (Nocedal & Wright, (18.36)).
        J2du = (J2 @ du.unsqueeze(-1)).squeeze(-1)
        model = (grad_sec * du).sum(-1) + (J2du * J2du).sum(-1) + quad(du, Rb)
        pred = stat0 - violation(r1 + (J1 @ du.unsqueeze(-1)).squeeze(-1), J1)
        tiny = torch.finfo(u.dtype).tiny
        need = torch.where(pred > 0, model / (0.5 * pred.clamp(min=tiny)), torch.zeros_like(mu))
        if merit is Merit.KKT_L1:
            # An ℓ1 merit is exact only when μ exceeds the multipliers' ∞-norm (Nocedal & Wright,
            # Theorem 17.3): for (5.20), h(u) = ∇g_1ᵀ g_1 = 0 with ∇h ≈ ∇g_1ᵀ∇g_1 (Gauss–Newton), the
            # least-squares multipliers are ν = −(∇g_1ᵀ∇g_1)^† ∇sec. Near a feasible point the
            # predicted decrease above vanishes, μ stayed small and the merit's minimiser drifted
            # off the constraint: the iterates crawled with α ≈ 1/32 (arm example, 150 iterations).
            nu = (J1p @ (J1p.mT @ grad_sec.unsqueeze(-1))).squeeze(-1)  # (∇g_1ᵀ∇g_1)^† = ∇g_1^† ∇g_1^†ᵀ
            need = torch.maximum(need, 1.1 * nu.abs().amax(-1))
        mu = torch.minimum(torch.maximum(mu, need), mu.new_full((), MAX_PENALTY))
        m0 = sec0 + mu * stat0
        alpha = u.new_ones(batch)
        accepted = converged.clone()
        u_old = u
        nr1, nJ1, nr2, nJ2 = r1, J1, r2, J2

        def take(mask, pt, e):
            nonlocal u, nr1, nr2, nJ1, nJ2
            w = mask.unsqueeze(-1)
            u = torch.where(w, pt, u)
            nr1, nr2 = torch.where(w, e[0], nr1), torch.where(w, e[2], nr2)
            nJ1 = torch.where(w.unsqueeze(-1), e[1], nJ1)
            nJ2 = torch.where(w.unsqueeze(-1), e[3], nJ2)

        def attempt(pt, mu=mu, m0=m0):
            """Evaluate ``pt``, take it where the merit does not increase; the evaluation."""
            nonlocal n_f, n_j, accepted
            e = evaluate(pt)
            n_f += 1
            n_j += 1
            sec_t, stat_t = merit_parts(pt, e[0], e[1], e[2])
            ok = (sec_t + mu * stat_t <= m0 + 1e-12 * m0.abs()) & ~accepted
            take(ok, pt, e)
            accepted = accepted | ok
            return e

        for _ in range(max_line_search):
            trial = u_old + alpha.unsqueeze(-1) * du
            ev = attempt(trial)
            if second_order_correction and not bool(accepted.all()):
                # second-order correction (Nocedal & Wright, Section 18.3): a Gauss–Newton restoration
                # step on g_1 at the trial point repairs the curvature of the primary task that the
                # nullspace step ignored (the Maratos effect), before the step size is reduced.
                soc = -(pinv(ev[1], damping=damping, rtol=rtol) @ ev[0].unsqueeze(-1)).squeeze(-1)
                attempt(trial + soc)
            if bool(accepted.all()):
                break
            alpha = torch.where(accepted, alpha, 0.5 * alpha)
        r1, J1, r2, J2 = nr1, nJ1, nr2, nJ2
        sec, stat = merit_parts(u, r1, J1, r2)
        # μ ← 10 μ when no step size was accepted (the violation term then needs more weight)
        mu = torch.where(~accepted & ~converged, (10.0 * mu).clamp(max=MAX_PENALTY), mu)
        step = (u - u_old).abs().amax(-1)
        m1 = sec + mu * stat
        small_change = (m0 - m1).abs() <= ftol * (1.0 + m0.abs())  # stop on the change in merit
        converged = converged | (accepted & ((step < tol) | small_change))
        history.append(m1.detach())
        step_sizes.append(torch.where(accepted, alpha, torch.zeros_like(alpha)).detach())
        if bool(converged.all()):
            break
    sec, stat = merit_parts(u, r1, J1, r2)
    return BilevelILQRResult(
        u=u,
        converged=converged,
        iterations=it,
        n_f=n_f,
        n_j=n_j,
        mu=mu,
        primary_cost=(r1 * r1).sum(-1),
        secondary_cost=sec,
        stationarity=stat,
        history=history,
        step_sizes=step_sizes,
    )
