"""Gradients of controller solutions against central finite differences of re-solved problems (float64).

The reference is always a finite difference of the *solver's* optimum (re-solved at perturbed
inputs), never the code under test; ``gradcheck`` where the problem is solved exactly in one step.
"""

import math

import pytest
import torch

from anticipatory.control.dynamics import double_integrator, planar_arm_fk, pusher_slider_step
from anticipatory.control.ilqr import ilqr
from anticipatory.control.implicit import (
    GradMode,
    ilqr_differentiable,
    ilqr_implicit,
    shooting_differentiable,
)
from anticipatory.control.lqt import batch_lqt, riccati_lqt
from anticipatory.control.projections import Bounds
from anticipatory.control.shooting import TrajectoryConstraint
from anticipatory.control.sls import QuadraticCost, esls, isls

D = torch.float64
TIGHT = dict(tol=1e-13, rtol=1e-15, max_iter=300)


def _dir_fd(fun, args, v, eps):
    """Central difference of fun along the direction tuple v."""
    up = fun(*[a + eps * d for a, d in zip(args, v)])
    dn = fun(*[a - eps * d for a, d in zip(args, v)])
    return (up - dn) / (2 * eps)


def _check_directional(fun_solve, loss, args, eps=1e-5, rtol=1e-4, seed=0):
    """∇loss·v by autograd through the solution vs a central difference of re-solves."""
    g = torch.Generator().manual_seed(seed)
    leaves = [a.detach().clone().requires_grad_(True) for a in args]
    val = loss(fun_solve(*leaves))
    grads = torch.autograd.grad(val, leaves, allow_unused=True)
    grads = [torch.zeros_like(a) if gi is None else gi for a, gi in zip(leaves, grads)]
    v = [torch.randn(a.shape, generator=g, dtype=D) for a in args]
    ad = sum(float((gi * vi).sum()) for gi, vi in zip(grads, v))

    def f(*a):
        with torch.no_grad():
            return float(loss(fun_solve(*a)))

    fd = _dir_fd(f, [a.detach() for a in args], v, eps)
    assert math.isfinite(ad)
    assert abs(ad - fd) <= rtol * max(1.0, abs(fd)), (ad, fd)
    return ad, fd, grads


# ----------------------------------------------------------------------------- linear controllers
def _lq():
    A, B = double_integrator(1, 0.1)
    return A, B


def test_batch_and_riccati_lqt_gradcheck():
    A, B = _lq()
    T = 3
    x0 = torch.tensor([0.3, -0.2], dtype=D, requires_grad=True)
    xd = torch.randn(T, 2, dtype=D, generator=torch.Generator().manual_seed(1)).requires_grad_(True)
    q = torch.tensor([1.0, 0.1], dtype=D, requires_grad=True)

    def batch(x0, xd, q):
        Q = torch.block_diag(*[torch.diag(q)] * T)
        R = 1e-2 * torch.eye(T, dtype=D)
        return batch_lqt(A, B, x0, xd, Q, R, horizon=T).u

    def ricc(x0, xd, q):
        Qt = torch.diag(q).expand(T, 2, 2)
        Rt = 1e-2 * torch.eye(1, dtype=D).expand(T, 1, 1)
        res = riccati_lqt(A, B, Qt, Rt, xd, horizon=T)
        return res.K, res.k

    assert torch.autograd.gradcheck(batch, (x0, xd, q))
    assert torch.autograd.gradcheck(ricc, (x0, xd, q))


def test_esls_gradcheck():
    A, B = _lq()
    T = 3
    xd = torch.randn(T, 2, dtype=D, generator=torch.Generator().manual_seed(2)).requires_grad_(True)
    q = torch.tensor([1.0, 0.2], dtype=D, requires_grad=True)

    def run(xd, q):
        Q = torch.block_diag(*[torch.diag(q)] * T)
        R = 1e-2 * torch.eye(T, dtype=D)
        res = esls(A, B, Q, R, x_d=xd, horizon=T)
        return res.K, res.k

    assert torch.autograd.gradcheck(run, (xd, q))


def _isls_problem():
    """Linear dynamics: iSLS's closed loop through its final (K, k) is then the exact optimum
    (its documented differentiability: Gauss-Newton, exact for linear f)."""
    A, B = double_integrator(1, 0.1)
    N = 6

    def f(x, u):
        return x @ A.T + u @ B.T

    return f, N


def _isls_loss(f, x0):
    def loss(res):
        x, u = res.rollout(f, x0)
        return (x**2).sum() + (u**2).sum()

    return loss


def test_isls_quadratic_cost_matches_finite_differences():
    f, N = _isls_problem()
    R = 1e-2 * torch.eye(N, dtype=D)
    x0 = torch.tensor([0.2, 0.0], dtype=D)

    def solve(xd, qw):
        Q = torch.diag(qw.repeat(N))
        return isls(f, x0, torch.zeros(N, 1, dtype=D), QuadraticCost.tracking(Q, R, xd), tol=1e-14, max_iter=20)

    xd = torch.linspace(0.2, 0.8, N, dtype=D)[:, None] * torch.tensor([1.0, 0.0], dtype=D)
    _check_directional(solve, _isls_loss(f, x0), (xd, torch.tensor([1.0, 0.1], dtype=D)), eps=1e-6, rtol=1e-6)


def test_isls_callable_cost_matches_finite_differences():
    f, N = _isls_problem()
    x0 = torch.tensor([0.2, 0.0], dtype=D)

    def solve(target, w):
        def cost(x, u):
            return ((x[:, 0] - target) ** 2).sum() + w * (x[:, 1] ** 2).sum() + 1e-2 * (u**2).sum()

        return isls(f, x0, torch.zeros(N, 1, dtype=D), cost, tol=1e-14, max_iter=20)

    args = (torch.tensor(0.7, dtype=D), torch.tensor(0.1, dtype=D))
    _check_directional(solve, _isls_loss(f, x0), args, eps=1e-6, rtol=1e-6)


# ----------------------------------------------------------------------------- iLQR
def _pendulum(dt=0.05):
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

    return make


def _traj_loss(sol):
    return (sol.x[..., 0] ** 2).sum() + (sol.u**2).sum()


@pytest.mark.parametrize("mode", ["implicit", "unroll"])
def test_ilqr_pendulum_gradients_match_finite_differences(mode):
    make, T = _pendulum(dt=0.1), 12

    def solve(x0, target, damp):
        f, lt, lT = make(target, damp)
        return ilqr_differentiable(f, lt, lT, x0, torch.zeros(T, 1, dtype=D), params=(target, damp), mode=mode,
                                   **TIGHT)  # fmt: skip

    args = (torch.tensor([0.3, 0.0], dtype=D), torch.tensor(1.2, dtype=D), torch.tensor(0.5, dtype=D))
    _check_directional(solve, _traj_loss, args, eps=1e-5, rtol=1e-5)


def test_ilqr_lqr_mode_is_only_approximate_on_the_pendulum():
    """The LQR-at-the-fixed-point gradient (λᵀ∇²f dropped) is biased on nonlinear dynamics: it is a
    documented approximation. Measure its error in x0 and the target against the exact one."""
    make, T = _pendulum(dt=0.08), 15
    x0 = torch.tensor([0.3, 0.0], dtype=D, requires_grad=True)
    target = torch.tensor(1.2, dtype=D, requires_grad=True)
    damp = torch.tensor(0.5, dtype=D)
    f, lt, lT = make(target, damp)
    g = {}
    for mode in ("implicit", "lqr"):
        sol = ilqr_differentiable(f, lt, lT, x0, torch.zeros(T, 1, dtype=D), params=(target,), mode=mode, **TIGHT)
        g[mode] = torch.autograd.grad(_traj_loss(sol), (x0, target))
    err_x0 = float((g["lqr"][0] - g["implicit"][0]).norm() / g["implicit"][0].norm())
    err_t = float(abs(g["lqr"][1] - g["implicit"][1]) / abs(g["implicit"][1]))
    assert err_x0 > 0.02 and err_t > 0.01  # measurably off: not a substitute for "implicit"


def test_ilqr_lq_problem_gradcheck_and_modes_agree():
    """Linear dynamics, quadratic costs: iLQR is exact in one step, λᵀ∇²f = 0, so gradcheck applies and
    the implicit, LQR and unrolled gradients coincide."""
    A, B = double_integrator(1, 0.1)
    T = 4

    def f(x, u):
        return x @ A.T + u @ B.T

    def run(x0, goal, mode="implicit"):
        def lt(x, u, t):
            return 0.5 * ((x - goal) ** 2).sum(-1) + 0.05 * (u**2).sum(-1)

        def lT(x):
            return 5.0 * ((x - goal) ** 2).sum(-1)

        sol = ilqr_differentiable(f, lt, lT, x0, torch.zeros(T, 1, dtype=D), params=(goal,), mode=mode,
                                  mu_init=0.0, mu_min=0.0, tol=1e-12)  # fmt: skip
        return sol.x, sol.u

    x0 = torch.tensor([0.4, -0.1], dtype=D, requires_grad=True)
    goal = torch.tensor([1.0, 0.0], dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(run, (x0, goal))
    gs = {}
    for mode in ("implicit", "lqr", "unroll"):
        x, u = run(x0, goal, mode)
        gs[mode] = torch.autograd.grad((x**2).sum() + u.sum(), (x0, goal))
    for mode in ("lqr", "unroll"):
        for a, b in zip(gs[mode], gs["implicit"]):
            torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10)


def test_ilqr_planar_arm_matches_finite_differences():
    """Joint-velocity controlled 3-link planar arm, nonlinear forward-kinematics tracking of a goal."""
    lengths = [1.0, 0.8, 0.5]
    T, dt = 8, 0.15

    def f(x, u):
        return x + dt * u

    def solve(q0, goal):
        def lt(x, u, t):
            return 1e-2 * (u**2).sum(-1) + 0.1 * ((planar_arm_fk(x, lengths) - goal) ** 2).sum(-1)

        def lT(x):
            return 10 * ((planar_arm_fk(x, lengths) - goal) ** 2).sum(-1)

        return ilqr_differentiable(f, lt, lT, q0, torch.zeros(T, 3, dtype=D), params=(goal,), **TIGHT)

    def loss(sol):
        return (sol.x**2).sum() + (sol.u**2).sum()

    args = (torch.tensor([0.3, 0.5, 0.2], dtype=D), torch.tensor([1.2, 0.9], dtype=D))
    _check_directional(solve, loss, args, eps=1e-5, rtol=1e-5)


@pytest.mark.slow  # the hybrid dynamics' first torch.func call compiles for ~30 s; each solve ~1 min on 2 cores
def test_ilqr_pusher_slider_matches_finite_differences():
    """Sticking pusher-slider (Eq. A.3): push the slider to a goal pose; gradients w.r.t. the goal and
    the initial state. The nominal stays in the sticking mode (a smooth piece)."""
    T = 8

    def f(x, u):
        return pusher_slider_step(x, u, dt=0.05)

    def solve(x0, goal):
        def lt(x, u, t):
            return 1e-3 * (u**2).sum(-1) + 1e-2 * (x[..., 4] ** 2)

        def lT(x):
            return 100 * ((x[..., :3] - goal) ** 2).sum(-1) + 0.1 * (x[..., 5:] ** 2).sum(-1)

        return ilqr_differentiable(f, lt, lT, x0, torch.zeros(T, 2, dtype=D), params=(goal,), **TIGHT)

    def loss(sol):
        return (sol.x[..., :3] ** 2).sum() + (sol.u**2).sum()

    x0 = torch.tensor([0.0, 0.0, 0.0, -0.06, 0.0, 0.05, 0.0], dtype=D)
    goal = torch.tensor([0.02, 0.002, 0.01], dtype=D)
    with torch.no_grad():
        sol = solve(x0, goal)
        from anticipatory.control.dynamics import PushMode, pusher_slider_mode

        assert bool((pusher_slider_mode(sol.x[:-1]) == PushMode.STICKING).all())
    _check_directional(solve, loss, (x0, goal), eps=1e-6, rtol=1e-4)


def test_ilqr_batched_equals_loop():
    """A batch of initial states (the closures' tensors are shared: ilqr vmaps the callables per step)."""
    make, T = _pendulum(), 10
    x0 = torch.tensor([[0.3, 0.0], [-0.2, 0.5]], dtype=D, requires_grad=True)
    target = torch.tensor(1.0, dtype=D, requires_grad=True)
    f, lt, lT = make(target, 0.5)
    sol = ilqr_differentiable(f, lt, lT, x0, torch.zeros(2, T, 1, dtype=D), params=(target,), **TIGHT)
    gx, gt = torch.autograd.grad(_traj_loss(sol), (x0, target))
    gt_loop = 0.0
    for b in range(2):
        xb = x0[b].detach().clone().requires_grad_(True)
        sb = ilqr_differentiable(f, lt, lT, xb, torch.zeros(T, 1, dtype=D), params=(target,), **TIGHT)
        g = torch.autograd.grad(_traj_loss(sb), (xb, target))
        torch.testing.assert_close(g[0], gx[b], rtol=1e-7, atol=1e-9)
        gt_loop = gt_loop + g[1]
    torch.testing.assert_close(gt, gt_loop, rtol=1e-7, atol=1e-9)


def test_ilqr_implicit_rejects_a_non_minimum():
    """At a stationary point that is not a minimum (a concave cost), implicit differentiation refuses."""
    def f(x, u):
        return x + u

    def lt(x, u, t):
        return -((u**2).sum(-1))

    def lT(x):
        return 0.0 * x.sum(-1)

    x0 = torch.zeros(1, dtype=D, requires_grad=True)
    x = torch.zeros(4, 1, dtype=D)
    u = torch.zeros(3, 1, dtype=D)
    with pytest.raises(ValueError, match="not positive definite"):  # checked when the gradient is attached
        ilqr_implicit(f, lt, lT, x0, x, u)


def test_bad_arguments():
    make, T = _pendulum(), 5
    f, lt, lT = make(torch.tensor(1.0, dtype=D), 0.5)
    x0 = torch.zeros(2, dtype=D)
    with pytest.raises(ValueError, match="mode must be one of"):
        ilqr_differentiable(f, lt, lT, x0, torch.zeros(T, 1, dtype=D), mode="magic")
    with pytest.raises(TypeError, match=r"params\[0\]"):
        ilqr_differentiable(f, lt, lT, x0, torch.zeros(T, 1, dtype=D), params=[1.0])
    assert GradMode.parse("LQR") is GradMode.LQR


# ----------------------------------------------------------------------------- shooting (SPG / ALSPG)
def _shooting_pendulum(T=12, dt=0.08):
    def make(target, damp, cap):
        def f(x, u):
            th, om = x[..., 0], x[..., 1]
            om2 = om + dt * (-9.81 * torch.sin(th) - damp * om + u[..., 0])
            return torch.stack([th + dt * om2, om2], -1)

        def cost(x, u):
            return (0.01 * (u**2).sum((-1, -2)) + 10 * (x[..., -1, 0] - target) ** 2 + x[..., -1, 1] ** 2
                    + 0.1 * ((x[..., 0] - target) ** 2).sum(-1))  # fmt: skip

        cons = [TrajectoryConstraint(lambda x, u: x[..., 1:2] - cap, Bounds(upper=0.0), "omega")]
        return f, cost, cons

    return make, T


@pytest.mark.parametrize("mode", ["implicit", "unroll"])
def test_spg_shooting_with_control_bounds_matches_finite_differences(mode):
    make, T = _shooting_pendulum()
    box = Bounds(lower=-3.0, upper=3.0)

    def solve(x0, target, damp):
        f, cost, _ = make(target, damp, 0.0)
        return shooting_differentiable(f, x0, torch.zeros(T, 1, dtype=D), cost, control_set=box,
                                       params=(target, damp), mode=mode, eps=1e-11, max_iter=20000)  # fmt: skip

    args = (torch.tensor([0.3, 0.0], dtype=D), torch.tensor(1.2, dtype=D), torch.tensor(0.5, dtype=D))
    with torch.no_grad():
        sol = solve(*args)
    assert bool((sol.u.abs() >= 3.0 - 1e-9).any()), "the test needs an active control bound"
    _check_directional(solve, _traj_loss, args, eps=1e-5, rtol=1e-5)


def test_alspg_shooting_with_active_state_constraint_matches_finite_differences():
    make, T = _shooting_pendulum()
    box = Bounds(lower=-10.0, upper=10.0)

    def solve(x0, target, cap):
        f, cost, cons = make(target, 0.5, cap)
        return shooting_differentiable(f, x0, torch.zeros(T, 1, dtype=D), cost, cons, control_set=box,
                                       params=(target, cap), eps=1e-10, eps_con=1e-11, max_inner=20000,
                                       max_outer=80)  # fmt: skip

    args = (torch.tensor([0.3, 0.0], dtype=D), torch.tensor(1.2, dtype=D), torch.tensor(0.9, dtype=D))
    with torch.no_grad():
        sol = solve(*args)
    assert bool(sol.converged.all())
    assert float(sol.solution.solver.lam[0].abs().max()) > 1e-3, "the test needs an active state constraint"
    assert float(sol.x[..., 1].max()) == pytest.approx(0.9, abs=1e-8)
    _, _, grads = _check_directional(solve, _traj_loss, args, eps=1e-4, rtol=1e-4)
    assert float(grads[2].abs()) > 1e-3  # the constraint level matters


def test_shooting_implicit_and_ilqr_implicit_agree():
    """The same unconstrained OCP solved by iLQR (Riccati KKT) and SPG (dense reduced KKT)."""
    make, T = _pendulum(dt=0.08), 12
    x0 = torch.tensor([0.3, 0.0], dtype=D, requires_grad=True)
    target = torch.tensor(1.2, dtype=D, requires_grad=True)
    f, lt, lT = make(target, 0.5)

    def cost(x, u):  # x: x_1 … x_T; the running cost at x_0 does not depend on u
        t = torch.arange(T)
        return lt(x[..., :-1, :], u[..., 1:, :], t[1:]).sum(-1) + lt(x0, u[..., 0, :], t[0]) + lT(x[..., -1, :])

    s1 = ilqr_differentiable(f, lt, lT, x0, torch.zeros(T, 1, dtype=D), params=(target,), **TIGHT)
    s2 = shooting_differentiable(f, x0, torch.zeros(T, 1, dtype=D), cost, params=(target,), eps=1e-11,
                                 max_iter=20000)  # fmt: skip
    torch.testing.assert_close(s1.u, s2.u, atol=1e-5, rtol=0)
    g1 = torch.autograd.grad((s1.u**2).sum(), (x0, target))
    g2 = torch.autograd.grad((s2.u**2).sum(), (x0, target))
    for a, b in zip(g1, g2):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)


def test_shooting_unroll_refuses_constraints():
    make, T = _shooting_pendulum()
    f, cost, cons = make(torch.tensor(1.0, dtype=D), 0.5, 0.9)
    with pytest.raises(ValueError, match="SPG problems only"):
        shooting_differentiable(f, torch.zeros(2, dtype=D), torch.zeros(T, 1, dtype=D), cost, cons, mode="unroll",
                                max_inner=50, max_outer=2)  # fmt: skip


def test_ilqr_reference_solution_unchanged():
    """The differentiable wrapper returns the solver's own optimum (values identical)."""
    make, T = _pendulum(), 10
    f, lt, lT = make(torch.tensor(1.0, dtype=D), 0.5)
    x0 = torch.tensor([0.1, 0.0], dtype=D)
    ref = ilqr(f, lt, lT, x0, torch.zeros(T, 1, dtype=D), **TIGHT)
    sol = ilqr_differentiable(f, lt, lT, x0, torch.zeros(T, 1, dtype=D), polish=0, **TIGHT)
    torch.testing.assert_close(sol.u, ref.u, rtol=0, atol=0)
    torch.testing.assert_close(sol.x, ref.x, rtol=0, atol=0)
    # the default polishes it by Newton steps on the KKT conditions: close, and more stationary
    pol = ilqr_differentiable(f, lt, lT, x0, torch.zeros(T, 1, dtype=D), **TIGHT)
    torch.testing.assert_close(pol.u, ref.u, rtol=0, atol=1e-5)
    assert float(pol.stationarity) < min(1e-11, 0.1 * float(sol.stationarity))
