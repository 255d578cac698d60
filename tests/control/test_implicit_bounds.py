"""Implicit gradients of control-bounded iLQR solutions (issue 26, deliverable 3) against central
finite differences of re-solved problems (float64), and the graph-connected gains ``K``, ``k``.

At a strictly complementary solution the active components have zero derivative and the reduced
KKT system gives the exact gradient; the references are finite differences of the solver's optimum.
"""

import math
import warnings

import pytest
import torch

from anticipatory.control.dynamics import double_integrator
from anticipatory.control.implicit import (
    DegenerateSolutionError,
    GradMode,
    ilqr_differentiable,
    ilqr_implicit,
)

D = torch.float64
TIGHT = dict(tol=1e-16, rtol=0.0, max_iter=400)


def _directional(solve, loss, args, which, v, eps):
    """Autograd ∇loss·v (v on the argument indices ``which``) and the central difference of re-solves."""
    leaves = [a.detach().clone().requires_grad_(True) for a in args]
    grads = torch.autograd.grad(loss(solve(*leaves)), [leaves[i] for i in which])
    ad = sum(float((g * d).sum()) for g, d in zip(grads, v))

    def f(sign):
        moved = [a.detach().clone() for a in args]
        for i, d in zip(which, v):
            moved[i] = moved[i] + sign * eps * d
        with torch.no_grad():
            return float(loss(solve(*moved)))

    return ad, (f(1) - f(-1)) / (2 * eps)


# ----------------------------------------------------------------------------- bounded LQ
A_LQ, B_LQ = double_integrator(2, 0.1)  # 4 states (positions, velocities), 2 controls
T_LQ = 20


def _lq_solve(x0, goal, **kw):
    def f(x, u):
        return x @ A_LQ.T + u @ B_LQ.T

    def lt(x, u, t):
        return 0.5 * ((x[..., :2] - goal) ** 2).sum(-1) + 0.01 * (u**2).sum(-1)

    def lT(x):
        return 10 * ((x[..., :2] - goal) ** 2).sum(-1) + (x[..., 2:] ** 2).sum(-1)

    return ilqr_differentiable(f, lt, lT, x0, torch.zeros(*x0.shape[:-1], T_LQ, 2, dtype=D), params=(goal,),
                               u_lower=-1.0, u_upper=1.0, **TIGHT, **kw)  # fmt: skip


W_LQ = torch.linspace(-1, 1, 2 * T_LQ, dtype=D).reshape(T_LQ, 2)


def _lq_loss(sol):
    return (sol.x**2).sum() + (sol.u * W_LQ).sum()


LQ_ARGS = (torch.tensor([0.0, 0.0, 0.3, -0.2], dtype=D), torch.tensor([1.0, -0.5], dtype=D))


def test_bounded_lq_has_active_and_free_controls():
    with torch.no_grad():
        sol = _lq_solve(*LQ_ARGS)
    at = sol.u.abs() >= 1 - 1e-12
    assert bool(sol.converged) and 0 < float(at.double().mean()) < 0.8
    assert float(sol.stationarity) < 1e-10


@pytest.mark.parametrize("which", [0, 1], ids=["x0", "goal"])
def test_bounded_lq_gradient_matches_finite_differences(which):
    v = [torch.tensor([0.3, -0.5, 0.8, 0.1], dtype=D) if which == 0 else torch.tensor([0.6, 0.9], dtype=D)]
    ad, fd = _directional(_lq_solve, _lq_loss, LQ_ARGS, [which], v, 1e-6)
    assert abs(ad - fd) <= 1e-5 * abs(fd), (ad, fd)


def test_unbounded_gradient_would_be_wrong_here():
    """Ignoring the active bounds (the previous behaviour) is measurably off on this problem: the
    bounded test above can fail."""
    x0, goal = (a.clone().requires_grad_(True) for a in LQ_ARGS)
    with torch.no_grad():
        sol = _lq_solve(x0, goal)
    A, B = A_LQ, B_LQ

    def f(x, u):
        return x @ A.T + u @ B.T

    def lt(x, u, t):
        return 0.5 * ((x[..., :2] - goal) ** 2).sum(-1) + 0.01 * (u**2).sum(-1)

    def lT(x):
        return 10 * ((x[..., :2] - goal) ** 2).sum(-1) + (x[..., 2:] ** 2).sum(-1)

    x, u, _ = ilqr_implicit(f, lt, lT, x0, sol.x, sol.u, params=(goal,), polish=0)  # bounds not given
    g_wrong = torch.autograd.grad((x**2).sum() + (u * W_LQ).sum(), goal)[0]
    sol = _lq_solve(x0, goal)
    g = torch.autograd.grad(_lq_loss(sol), goal)[0]
    assert float((g_wrong - g).norm() / g.norm()) > 1e-2


# ----------------------------------------------------------------------------- bounded pendulum swing-up
T_P, DT_P, U_MAX = 30, 0.15, 2.0


def _pend(target, damp):
    def f(x, u):
        th, om = x[..., 0], x[..., 1]
        om2 = om + DT_P * (-9.81 * torch.sin(th) - damp * om + u[..., 0])
        return torch.stack([th + DT_P * om2, om2], -1)

    def lt(x, u, t):
        return (u**2).sum(-1)

    def lT(x):
        return 100 * (x[..., 0] - target) ** 2 + 10 * x[..., 1] ** 2

    return f, lt, lT


def _pend_solve(x0, target, damp, **kw):
    f, lt, lT = _pend(target, damp)
    return ilqr_differentiable(f, lt, lT, x0, torch.zeros(T_P, 1, dtype=D), params=(target, damp),
                               u_lower=-U_MAX, u_upper=U_MAX, **TIGHT, **kw)  # fmt: skip


def _pend_loss(sol):
    return (sol.x[..., 0] ** 2).sum() + (sol.u**2).sum()


P_ARGS = (torch.tensor([0.0, 0.0], dtype=D), torch.tensor(math.pi, dtype=D), torch.tensor(0.1, dtype=D))


@pytest.mark.slow  # ~5 solves of a 30-step box-DDP swing-up
def test_bounded_pendulum_gradients_match_finite_differences():
    with torch.no_grad():
        sol = _pend_solve(*P_ARGS)
    assert sol.mode is GradMode.IMPLICIT
    frac = float((sol.u.abs() >= U_MAX - 1e-12).double().mean())
    assert 0.3 < frac < 1.0  # saturated for most of the swing, free near its end
    ad, fd = _directional(_pend_solve, _pend_loss, P_ARGS, [0], [torch.tensor([0.3, -0.5], dtype=D)], 1e-6)
    assert abs(ad - fd) <= 1e-5 * abs(fd), ("x0", ad, fd)
    v = [torch.tensor(0.7, dtype=D), torch.tensor(-0.4, dtype=D)]
    ad, fd = _directional(_pend_solve, _pend_loss, P_ARGS, [1, 2], v, 1e-6)
    assert abs(ad - fd) <= 1e-5 * abs(fd), ("goal, damping", ad, fd)


# ----------------------------------------------------------------------------- closed loop through K, k
def _closed_loop_loss(x_start):
    def loss(sol, f):
        x = x_start
        c = x.new_zeros(())
        for t in range(sol.u.shape[-2]):
            u = sol.u[t] + sol.K[t] @ (x - sol.x[t]) + sol.k[t]  # Eq. (6.3)
            x = f(x, u)
            c = c + (x**2).sum() + 0.1 * (u**2).sum()
        return c

    return loss


@pytest.mark.parametrize("bounded", [False, True], ids=["unbounded", "bounded"])
def test_closed_loop_gradient_through_gains(bounded):
    """Damped pendulum: d/dθ of the closed-loop cost from a perturbed start, through x̂, û, K and k."""
    dt, T = 0.1, 12
    kw = dict(u_lower=-6.0, u_upper=6.0) if bounded else {}

    def make(target, damp):
        def f(x, u):
            th, om = x[..., 0], x[..., 1]
            om2 = om + dt * (-9.81 * torch.sin(th) - damp * om + u[..., 0])
            return torch.stack([th + dt * om2, om2], -1)

        def lt(x, u, t):
            return 0.01 * (u**2).sum(-1) + 0.1 * (x[..., 0] - target) ** 2

        def lT(x):
            return 10 * (x[..., 0] - target) ** 2 + x[..., 1] ** 2

        return f, lt, lT

    x0 = torch.tensor([0.3, 0.0], dtype=D)
    loss_cl = _closed_loop_loss(torch.tensor([0.35, -0.1], dtype=D))

    def solve_and_loss(target, damp):
        f, lt, lT = make(target, damp)
        sol = ilqr_differentiable(f, lt, lT, x0, torch.zeros(T, 1, dtype=D), params=(target, damp), **TIGHT, **kw)
        if bounded:
            assert bool((sol.u.abs() >= 6.0 - 1e-12).any()) and bool((sol.u.abs() < 5.0).any())
        return loss_cl(sol, f)

    target = torch.tensor(1.2, dtype=D, requires_grad=True)
    damp = torch.tensor(0.5, dtype=D, requires_grad=True)
    gt, gd = torch.autograd.grad(solve_and_loss(target, damp), (target, damp))
    eps = 1e-6
    with torch.no_grad():
        fd_t = (solve_and_loss(target + eps, damp) - solve_and_loss(target - eps, damp)) / (2 * eps)
        fd_d = (solve_and_loss(target, damp + eps) - solve_and_loss(target, damp - eps)) / (2 * eps)
    assert abs(float(gt) - float(fd_t)) <= 1e-4 * abs(float(fd_t)), (gt, fd_t)
    assert abs(float(gd) - float(fd_d)) <= 1e-4 * abs(float(fd_d)), (gd, fd_d)


def test_gains_are_graph_connected():
    f, lt, lT = _pend(torch.tensor(1.0, dtype=D, requires_grad=True), torch.tensor(0.1, dtype=D))
    x0 = torch.tensor([0.1, 0.0], dtype=D, requires_grad=True)
    sol = ilqr_differentiable(f, lt, lT, x0, torch.zeros(8, 1, dtype=D), **TIGHT)
    assert sol.K.requires_grad and sol.k.requires_grad
    with torch.no_grad():
        sol = ilqr_differentiable(f, lt, lT, x0, torch.zeros(8, 1, dtype=D), **TIGHT)
    assert not sol.K.requires_grad


# ----------------------------------------------------------------------------- degenerate cases
def _degenerate():
    """Optimum u* = 1 exactly at the bound u ≤ 1: the bound's multiplier is zero."""
    goal = torch.tensor(1.0, dtype=D, requires_grad=True)

    def f(x, u):
        return x + u

    def lt(x, u, t):
        return ((u - goal) ** 2).sum(-1) + 0.0 * x.sum(-1)

    def lT(x):
        return 0.0 * x.sum(-1)

    return f, lt, lT, goal


def test_degenerate_bound_raises_in_ilqr_implicit():
    f, lt, lT, goal = _degenerate()
    x0 = torch.zeros(1, dtype=D)
    u = torch.ones(3, 1, dtype=D)
    x = torch.arange(4, dtype=D).reshape(4, 1)
    with pytest.raises(DegenerateSolutionError, match="strictly complementary.*mode='unroll'"):
        ilqr_implicit(f, lt, lT, x0, x, u, params=(goal,), u_upper=1.0)
    assert issubclass(DegenerateSolutionError, ValueError)


def test_degenerate_bound_falls_back_to_unroll_with_a_warning():
    f, lt, lT, goal = _degenerate()
    with pytest.warns(RuntimeWarning, match="Falling back to mode='unroll'"):
        sol = ilqr_differentiable(f, lt, lT, torch.zeros(1, dtype=D), torch.zeros(3, 1, dtype=D), params=(goal,),
                                  u_upper=1.0, **TIGHT)  # fmt: skip
    assert sol.mode is GradMode.UNROLL and math.isnan(float(sol.stationarity))
    (g,) = torch.autograd.grad(sol.u.sum(), goal)
    assert math.isfinite(float(g))


def test_non_pd_reduced_hessian_falls_back_with_a_warning():
    """A concave stationary point: ilqr_implicit raises, ilqr_differentiable warns (never a silent number)."""
    def f(x, u):
        return x + u

    def lt(x, u, t):
        return -((u**2).sum(-1))

    def lT(x):
        return 0.0 * x.sum(-1)

    x0 = torch.zeros(1, dtype=D, requires_grad=True)
    with pytest.raises(ValueError, match="not positive definite"):
        ilqr_implicit(f, lt, lT, x0, torch.zeros(4, 1, dtype=D), torch.zeros(3, 1, dtype=D))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ValueError):
            ilqr_differentiable(f, lt, lT, x0, torch.zeros(3, 1, dtype=D), u_lower=-1.0, u_upper=1.0, max_iter=3)


def test_bounded_batched_equals_loop():
    x0s = torch.stack([LQ_ARGS[0], LQ_ARGS[0] + torch.tensor([0.2, -0.1, 0.0, 0.3], dtype=D)])
    x0s.requires_grad_(True)
    goal = LQ_ARGS[1].clone().requires_grad_(True)
    sol = _lq_solve(x0s, goal)
    gx, gg = torch.autograd.grad((sol.x**2).sum() + (sol.u * W_LQ).sum(), (x0s, goal))
    gg_loop = torch.zeros_like(gg)
    for b in range(2):
        xb = x0s[b].detach().clone().requires_grad_(True)
        sb = _lq_solve(xb, goal)
        g = torch.autograd.grad(_lq_loss(sb), (xb, goal))
        torch.testing.assert_close(g[0], gx[b], rtol=1e-7, atol=1e-9)
        gg_loop += g[1]
    torch.testing.assert_close(gg, gg_loop, rtol=1e-7, atol=1e-9)
