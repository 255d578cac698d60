"""iLQR (control/ilqr.py) against independent references: numpy Riccati / least squares on an
LQ problem, scipy.optimize on a small nonlinear problem, finite differences of re-solved optima."""

import numpy as np
import pytest
import scipy.optimize
import torch

from anticipatory.control.dynamics import double_integrator, planar_arm_fk
from anticipatory.control.ilqr import ilqr, rollout

D = torch.float64


def _lq_problem(T=15, dt=0.1):
    A, B = double_integrator(2, dt)
    n, m = B.shape
    Q = torch.diag(torch.tensor([1.0, 2.0, 0.1, 0.1], dtype=D))
    QT = 100 * torch.eye(n, dtype=D)
    R = 1e-2 * torch.eye(m, dtype=D)
    xg = torch.tensor([1.0, -0.5, 0.0, 0.0], dtype=D)

    def f(x, u):
        return x @ A.T + u @ B.T

    def lt(x, u, t):
        e = x - xg
        return 0.5 * ((e @ Q) * e).sum(-1) + 0.5 * ((u @ R) * u).sum(-1)

    def lT(x):
        e = x - xg
        return 0.5 * ((e @ QT) * e).sum(-1)

    return A, B, Q, QT, R, xg, f, lt, lT, T


def _numpy_lq_reference(A, B, Q, QT, R, xg, x0, T):
    """Batch least squares (stacked transfer matrices) and the Riccati gains, in numpy."""
    A, B, Q, QT, R, xg, x0 = (np.asarray(v) for v in (A, B, Q, QT, R, xg, x0))
    n, m = B.shape
    # x_t = A^t x0 + sum_{s<t} A^{t-1-s} B u_s  for t = 0..T
    Sx = np.zeros(((T + 1) * n, n))
    Su = np.zeros(((T + 1) * n, T * m))
    for t in range(T + 1):
        Sx[t * n : (t + 1) * n] = np.linalg.matrix_power(A, t)
        for s in range(t):
            Su[t * n : (t + 1) * n, s * m : (s + 1) * m] = np.linalg.matrix_power(A, t - 1 - s) @ B
    Qb = np.zeros(((T + 1) * n, (T + 1) * n))
    for t in range(T):
        Qb[t * n : (t + 1) * n, t * n : (t + 1) * n] = Q
    Qb[T * n :, T * n :] = QT
    Rb = np.kron(np.eye(T), R)
    xgb = np.tile(xg, T + 1)
    H = Su.T @ Qb @ Su + Rb
    g = Su.T @ Qb @ (Sx @ x0 - xgb)
    u = -np.linalg.solve(H, g).reshape(T, m)
    # Riccati recursion for the feedback gains
    P = QT
    K = np.zeros((T, m, n))
    for t in range(T - 1, -1, -1):
        K[t] = -np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        P = Q + A.T @ P @ A + A.T @ P @ B @ K[t]
    return u, K


def test_lq_one_step_exact_vs_numpy():
    A, B, Q, QT, R, xg, f, lt, lT, T = _lq_problem()
    x0 = torch.tensor([0.2, 0.3, -0.1, 0.4], dtype=D)
    u0 = torch.zeros(T, 2, dtype=D)
    res = ilqr(f, lt, lT, x0, u0, mu_init=0.0, mu_min=0.0, tol=1e-10)
    u_ref, K_ref = _numpy_lq_reference(A, B, Q, QT, R, xg, x0, T)
    assert res.converged.item()
    assert res.iterations == 1  # one Newton step solves the LQ problem exactly
    np.testing.assert_allclose(res.u.numpy(), u_ref, atol=1e-9)
    np.testing.assert_allclose(res.K.numpy(), K_ref, atol=1e-8)
    assert res.k.abs().max() < 1e-8  # feedforward vanishes at the optimum
    np.testing.assert_allclose(res.x.numpy(), rollout(f, x0, res.u).numpy(), atol=1e-12)
    assert res.n_j.item() == 2 and res.n_f.item() == 2


def _pendulum():
    dt, T = 0.1, 12
    target = 0.8

    def f(x, u):
        th, om = x[..., 0], x[..., 1]
        om_n = om + dt * (-9.81 * torch.sin(th) - 0.2 * om + u[..., 0])
        return torch.stack([th + dt * om, om_n], -1)

    def lt(x, u, t):
        return 0.05 * u[..., 0] ** 2 + 0.1 * (x[..., 0] - target) ** 2

    def lT(x):
        return 10 * (x[..., 0] - target) ** 2 + 1.0 * x[..., 1] ** 2

    def np_cost(u):
        x = np.array([0.0, 0.0])
        c = 0.0
        for t in range(T):
            c += 0.05 * u[t] ** 2 + 0.1 * (x[0] - target) ** 2
            x = np.array([x[0] + dt * x[1], x[1] + dt * (-9.81 * np.sin(x[0]) - 0.2 * x[1] + u[t])])
        return c + 10 * (x[0] - target) ** 2 + 1.0 * x[1] ** 2

    return f, lt, lT, np_cost, T


def test_nonlinear_vs_scipy():
    f, lt, lT, np_cost, T = _pendulum()
    x0 = torch.zeros(2, dtype=D)
    res = ilqr(f, lt, lT, x0, torch.zeros(T, 1, dtype=D), tol=1e-12, max_iter=200)
    ref = scipy.optimize.minimize(np_cost, np.zeros(T), method="BFGS", options={"gtol": 1e-10})
    assert res.converged.item()
    np.testing.assert_allclose(res.cost.item(), ref.fun, rtol=1e-7)
    np.testing.assert_allclose(res.u[:, 0].numpy(), ref.x, atol=1e-4)
    np.testing.assert_allclose(res.cost.item(), np_cost(res.u[:, 0].numpy()), rtol=1e-12)
    costs = torch.stack([h["cost"] for h in res.history])
    assert (costs[1:] <= costs[:-1] + 1e-12).all()  # the line search only accepts decreases


def _arm_problem(T=10, dt=0.1):
    """Linear joint dynamics (double integrator) with a nonlinear planar-arm terminal cost: iLQR is
    then an exact Newton method, so its gains equal the sensitivity of the optimum."""
    A, B = double_integrator(3, dt)
    lengths = [1.0, 0.8, 0.5]
    goal = torch.tensor([1.2, 0.9], dtype=D)

    def f(x, u):
        return x @ A.T + u @ B.T

    def lt(x, u, t):
        return 1e-2 * (u**2).sum(-1) + 1e-3 * (x[..., 3:] ** 2).sum(-1)

    def lT(x):
        return 10 * ((planar_arm_fk(x[..., :3], lengths) - goal) ** 2).sum(-1) + (x[..., 3:] ** 2).sum(-1)

    return f, lt, lT, T


def test_gains_match_finite_differences_of_reoptimised_control():
    f, lt, lT, T = _arm_problem()
    x0 = torch.tensor([0.3, 0.5, 0.2, 0.0, 0.0, 0.0], dtype=D)
    kw = dict(tol=1e-14, rtol=0.0, max_iter=100)
    res = ilqr(f, lt, lT, x0, torch.zeros(T, 3, dtype=D), **kw)
    assert res.converged.item()
    # Restarted at its optimum without Levenberg term, iLQR stops at once and returns the plain
    # (unregularised) gains there.
    res = ilqr(f, lt, lT, x0, res.u, tol=1e-14, mu_init=0.0, mu_min=0.0)
    assert res.converged.item() and res.iterations == 0 and res.n_j.item() == 1
    # Re-solves: exactly one unregularised Newton step from the optimum. Its O(eps^2) error is
    # even in eps and cancels in the central difference; more steps cannot be verified by the
    # line search (cost changes ~1e-20 are below round-off) and would only add noise.
    kw_re = dict(tol=0.0, rtol=0.0, max_iter=1, mu_init=0.0, mu_min=0.0)
    eps = 1e-5
    fd = torch.zeros(3, 6, dtype=D)
    for i in range(6):
        e = torch.zeros(6, dtype=D)
        e[i] = eps
        up = ilqr(f, lt, lT, x0 + e, res.u, **kw_re).u[0]
        dn = ilqr(f, lt, lT, x0 - e, res.u, **kw_re).u[0]
        fd[:, i] = (up - dn) / (2 * eps)
    np.testing.assert_allclose(res.K[0].numpy(), fd.numpy(), rtol=1e-5, atol=1e-6)
    # The closed loop u = u* + K (x - x*) from a perturbed start stays second-order close to the
    # re-optimised trajectory.
    dx = 1e-3 * torch.tensor([1.0, -1.0, 0.5, 0.2, 0.0, -0.3], dtype=D)
    x, cl = x0 + dx, []
    for t in range(T):
        ut = res.u[t] + res.K[t] @ (x - res.x[t]) + res.k[t]
        cl.append(ut)
        x = f(x, ut)
    reopt = ilqr(f, lt, lT, x0 + dx, res.u, **kw_re).u
    err_cl = (torch.stack(cl) - reopt).abs().max()
    err_ol = (res.u - reopt).abs().max()
    assert err_ol > 1e-3  # open loop is first-order off (|dx| ~ 1e-3, gains ~ 1)
    assert err_cl < 1e-2 * err_ol  # the closed loop only second-order


def test_batched_equals_loop():
    f, lt, lT, np_cost, T = _pendulum()
    x0 = torch.tensor([[0.0, 0.0], [0.3, -0.5], [-0.2, 1.0]], dtype=D)
    u0 = 0.1 * torch.ones(3, T, 1, dtype=D)
    res = ilqr(f, lt, lT, x0, u0, tol=1e-12)
    for i in range(3):
        r = ilqr(f, lt, lT, x0[i], u0[i], tol=1e-12)
        np.testing.assert_allclose(res.u[i].numpy(), r.u.numpy(), atol=1e-9)
        np.testing.assert_allclose(res.K[i].numpy(), r.K.numpy(), atol=1e-7)
        assert res.converged[i] == r.converged
        assert res.n_j[i] == r.n_j and res.n_f[i] == r.n_f
    assert res.x.shape == (3, T + 1, 2) and res.K.shape == (3, T, 1, 2) and res.cost.shape == (3,)


def test_terminal_loop_mode_matches_vmap():
    f, lt, lT, T = _arm_problem(T=5)
    x0 = torch.tensor([[0.3, 0.5, 0.2, 0.0, 0.0, 0.0], [0.1, 0.1, 0.1, 0.0, 0.0, 0.0]], dtype=D)
    a = ilqr(f, lt, lT, x0, torch.zeros(2, T, 3, dtype=D), max_iter=5)
    b = ilqr(f, lt, lT, x0, torch.zeros(2, T, 3, dtype=D), max_iter=5, terminal_vmap=False)
    np.testing.assert_allclose(a.u.numpy(), b.u.numpy(), atol=1e-12)


def test_nonconvergence_reported_not_raised():
    f, lt, lT, np_cost, T = _pendulum()
    res = ilqr(f, lt, lT, torch.zeros(2, dtype=D), torch.zeros(T, 1, dtype=D), max_iter=1, tol=0.0, rtol=0.0)
    assert not res.converged.item()
    assert res.iterations == 1 and len(res.history) == 2


def test_bad_input():
    f, lt, lT, np_cost, T = _pendulum()
    x0, u0 = torch.zeros(2, dtype=D), torch.zeros(T, 1, dtype=D)
    with pytest.raises(ValueError, match="x0 must be finite"):
        ilqr(f, lt, lT, torch.tensor([float("nan"), 0.0], dtype=D), u0)
    with pytest.raises(ValueError, match="u_init must be finite"):
        ilqr(f, lt, lT, x0, u0 * float("nan"))
    with pytest.raises(ValueError, match="batch shape"):
        ilqr(f, lt, lT, torch.zeros(3, 2, dtype=D), u0)
    with pytest.raises(ValueError, match="u_init must have shape"):
        ilqr(f, lt, lT, x0, torch.zeros(T, dtype=D))
    with pytest.raises(TypeError, match="x0 must be a torch.Tensor"):
        ilqr(f, lt, lT, np.zeros(2), u0)
    with pytest.raises(ValueError, match="max_iter"):
        ilqr(f, lt, lT, x0, u0, max_iter=0)
    with pytest.raises(ValueError, match="mu_factor"):
        ilqr(f, lt, lT, x0, u0, mu_factor=1.0)
    with pytest.raises(ValueError, match="cost of the initial guess"):
        ilqr(f, lt, lambda x: x[..., 0] / 0.0 * 0.0, x0, u0)


# ----------------------------------------------------------------------------- issue 12 / 15 paths


def _lq_classes(T=40):
    from anticipatory.control.ilqr import QuadraticRunningCost, QuadraticTerminalCost
    from anticipatory.control.shooting import LinearDynamics

    A, B, Q, QT, R, xg, f, lt, lT, _ = _lq_problem(T)
    run = QuadraticRunningCost(Q, R, q=-(Q @ xg))
    term = QuadraticTerminalCost(QT, q=-(QT @ xg))
    return A, B, Q, QT, R, xg, LinearDynamics(A, B), run, term


@pytest.mark.parametrize("recursion", ["scan", "sequential", "compiled"])
def test_lq_recursions_equal_numpy(recursion):
    if recursion == "compiled":
        pytest.importorskip("numba")
    T = 40
    A, B, Q, QT, R, xg, f, run, term = _lq_classes(T)
    x0 = torch.tensor([[0.2, 0.3, -0.1, 0.4], [1.0, 0.0, 0.5, -0.2]], dtype=D)
    res = ilqr(f, run, term, x0, torch.zeros(2, T, 2, dtype=D), mu_init=0.0, mu_min=0.0, tol=1e-12,
               recursion=recursion)  # fmt: skip
    assert res.recursion == recursion and res.converged.all()
    for i in range(2):
        u_ref, K_ref = _numpy_lq_reference(A, B, Q, QT, R, xg, x0[i], T)
        np.testing.assert_allclose(res.u[i].numpy(), u_ref, atol=1e-9)
        np.testing.assert_allclose(res.K[i].numpy(), K_ref, atol=1e-8)


def test_scan_equals_sequential_nonlinear_terminal():
    f, lt, lT, T = _arm_problem(T=12)
    x0 = torch.tensor([0.3, 0.5, 0.2, 0.0, 0.0, 0.0], dtype=D)
    kw = dict(tol=1e-14, rtol=0.0, max_iter=50, mu_init=0.0, mu_min=0.0, max_line_search=30)
    a = ilqr(f, lt, lT, x0, torch.zeros(T, 3, dtype=D), recursion="scan", **kw)
    b = ilqr(f, lt, lT, x0, torch.zeros(T, 3, dtype=D), recursion="sequential", **kw)
    assert a.converged and b.converged
    np.testing.assert_allclose(a.u.numpy(), b.u.numpy(), atol=1e-6)  # same optimum (tol-limited)
    # the two backward passes at the same nominal (μ = 0): equal to round-off
    ga = ilqr(f, lt, lT, x0, a.u, recursion="scan", tol=1.0, mu_init=0.0, mu_min=0.0)
    gb = ilqr(f, lt, lT, x0, a.u, recursion="sequential", tol=1.0, mu_init=0.0, mu_min=0.0)
    assert ga.iterations == gb.iterations == 0
    np.testing.assert_allclose(ga.K.detach().numpy(), gb.K.detach().numpy(), atol=1e-10, rtol=1e-10)
    np.testing.assert_allclose(ga.k.detach().numpy(), gb.k.detach().numpy(), atol=1e-12)


def test_quadratic_cost_derivatives_match_autodiff():
    from anticipatory.control.ilqr import _Problem

    A, B, Q, QT, R, xg, f, run, term = _lq_classes(8)
    g = torch.Generator().manual_seed(0)
    x = torch.randn(3, 9, 4, generator=g, dtype=D)
    u = torch.randn(3, 8, 2, generator=g, dtype=D)
    exact = _Problem(f, run, term, None, True, None, False).derivatives(x, u)
    auto = _Problem(f, lambda x, u, t: run(x, u), lambda x: term(x), None, True, None, False).derivatives(x, u)
    for a, b in zip(exact, auto):
        np.testing.assert_allclose(a.numpy(), b.expand_as(a).numpy(), atol=1e-12)


@pytest.mark.parametrize("start", ["saturated", "box"])
@pytest.mark.parametrize("recursion", ["scan", "compiled", pytest.param("sequential", marks=pytest.mark.slow)])
def test_box_ddp_matches_cvxpy(recursion, start):
    import cvxpy as cp

    if recursion == "compiled":
        pytest.importorskip("numba")
    T = 15
    A, B, Q, QT, R, xg, f, run, term = _lq_classes(T)
    x0 = torch.tensor([0.2, 0.3, -0.1, 0.4], dtype=D)
    umax = 1.5
    res = ilqr(f, run, term, x0, torch.zeros(T, 2, dtype=D), tol=1e-12, rtol=0.0, max_iter=200,
               u_lower=-umax, u_upper=umax, recursion=recursion, bounded_start=start)  # fmt: skip
    assert res.converged
    costs = torch.stack([h["cost"] for h in res.history])
    assert (costs[1:] <= costs[:-1]).all()  # monotone, the saturated step included
    An, Bn, Qn, QTn, Rn, xgn = (v.numpy() for v in (A, B, Q, QT, R, xg))
    X, U = cp.Variable((T + 1, 4)), cp.Variable((T, 2))
    cost = sum(0.5 * cp.quad_form(X[t] - xgn, Qn) + 0.5 * cp.quad_form(U[t], Rn) for t in range(T))
    cost += 0.5 * cp.quad_form(X[T] - xgn, QTn)
    cons = [X[0] == x0.numpy(), cp.abs(U) <= umax] + [X[t + 1] == An @ X[t] + Bn @ U[t] for t in range(T)]
    cp.Problem(cp.Minimize(cost), cons).solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12)
    assert (np.abs(U.value) > umax - 1e-6).sum() >= 3  # bounds active
    np.testing.assert_allclose(res.u.numpy(), U.value, atol=1e-5)
    # clamped controls have zero feedback rows
    at_bound = (res.u.abs() >= umax - 1e-12) & (res.k.abs() < 1e-12)
    assert at_bound.any() and (res.K[at_bound].abs().max() == 0)


@pytest.mark.parametrize("recursion", ["scan", "sequential", "compiled"])
def test_saturated_start_is_the_clamped_numpy_lqr_closed_loop(recursion):
    """bounded_start="saturated": the first iterate is the unconstrained LQR feedback law (numpy's
    Riccati gains around numpy's least-squares optimum) rolled out with the controls clipped."""
    if recursion == "compiled":
        pytest.importorskip("numba")
    T, umax = 30, 1.5
    A, B, Q, QT, R, xg, f, run, term = _lq_classes(T)
    x0 = torch.tensor([0.2, 0.3, -0.1, 0.4], dtype=D)
    u_ref, K_ref = _numpy_lq_reference(A, B, Q, QT, R, xg, x0, T)
    assert np.abs(u_ref).max() > 2 * umax  # the unconstrained optimum violates the bounds
    An, Bn = A.numpy(), B.numpy()
    x_ref = [x0.numpy()]
    for t in range(T):
        x_ref.append(An @ x_ref[-1] + Bn @ u_ref[t])
    x, u_sat = x0.numpy(), np.zeros((T, 2))
    for t in range(T):
        u_sat[t] = np.clip(u_ref[t] + K_ref[t] @ (x - x_ref[t]), -umax, umax)
        x = An @ x + Bn @ u_sat[t]
    res = ilqr(f, run, term, x0, torch.zeros(T, 2, dtype=D), max_iter=1, mu_init=0.0, mu_min=0.0,
               u_lower=-umax, u_upper=umax, recursion=recursion)  # fmt: skip
    assert res.iterations == 1 and res.history[1]["alpha"] == 1.0
    np.testing.assert_allclose(res.u.numpy(), u_sat, atol=1e-9)
    box = ilqr(f, run, term, x0, torch.zeros(T, 2, dtype=D), max_iter=1, mu_init=0.0, mu_min=0.0,
               u_lower=-umax, u_upper=umax, recursion=recursion, bounded_start="box")  # fmt: skip
    assert not np.allclose(box.u.numpy(), u_sat, atol=1e-6)  # the option selects a different first step
    with pytest.raises(ValueError, match="bounded_start"):
        ilqr(f, run, term, x0, torch.zeros(T, 2, dtype=D), bounded_start="clamp")


def test_returned_solution_is_graph_connected():
    f, lt, lT, np_cost, T = _pendulum()
    x0 = torch.tensor([0.1, 0.0], dtype=D, requires_grad=True)
    res = ilqr(f, lt, lT, x0, torch.zeros(T, 1, dtype=D), tol=1e-14, rtol=0.0, max_iter=200)
    assert res.x.requires_grad and res.cost.requires_grad and res.K.requires_grad
    # Envelope theorem: at an unconstrained optimum, d J*(x0) / d x0 = ∂J(x0, u*) / ∂x0.
    (g,) = torch.autograd.grad(res.cost, x0, retain_graph=True)
    eps, fd = 1e-6, torch.zeros(2, dtype=D)
    for i in range(2):
        e = torch.zeros(2, dtype=D)
        e[i] = eps
        with torch.no_grad():
            up = ilqr(f, lt, lT, x0.detach() + e, res.u.detach(), tol=1e-14, rtol=0.0).cost
            dn = ilqr(f, lt, lT, x0.detach() - e, res.u.detach(), tol=1e-14, rtol=0.0).cost
        fd[i] = (up - dn) / (2 * eps)
    np.testing.assert_allclose(g.numpy(), fd.numpy(), rtol=1e-5, atol=1e-7)
    # the closed loop u + K (x - x̂) + k can be differentiated (no in-place error)
    xs = x0 + 0.01
    loss = 0.0
    for t in range(T):
        ut = res.u[t] + res.K[t] @ (xs - res.x[t]) + res.k[t]
        xs = f(xs, ut)
        loss = loss + (xs**2).sum()
    loss.backward()
    assert torch.isfinite(x0.grad).all()
    with torch.no_grad():
        r2 = ilqr(f, lt, lT, x0, torch.zeros(T, 1, dtype=D))
    assert not r2.x.requires_grad


def test_bounds_validation():
    f, lt, lT, np_cost, T = _pendulum()
    x0, u0 = torch.zeros(2, dtype=D), torch.zeros(T, 1, dtype=D)
    with pytest.raises(ValueError, match="u_lower <= u_upper"):
        ilqr(f, lt, lT, x0, u0, u_lower=1.0, u_upper=-1.0)
    with pytest.raises(ValueError, match="u_lower must broadcast"):
        ilqr(f, lt, lT, x0, u0, u_lower=torch.zeros(3, dtype=D))
    with pytest.raises(ValueError, match="recursion"):
        ilqr(f, lt, lT, x0, u0, recursion="parallel")


def test_parallel_line_search_accepts_the_same_steps_as_sequential():
    # A swing-up (terminal cost only), nonlinear enough that the line search backtracks.
    dt, T = 0.1, 30

    def f(x, u):
        th, om = x[..., 0], x[..., 1]
        return torch.stack([th + dt * om, om + dt * (-9.81 * torch.sin(th) - 0.1 * om + u[..., 0])], -1)

    def lt(x, u, t):
        return 0.01 * u[..., 0] ** 2

    def lT(x):
        return 100 * (x[..., 0] - 3.1) ** 2 + 10 * x[..., 1] ** 2

    x0 = torch.tensor([[0.0, 0.0], [0.3, -0.5], [-0.2, 1.0]], dtype=D)
    u0 = torch.zeros(3, T, 1, dtype=D)
    for bounds in ({}, {"u_lower": -6.0, "u_upper": 6.0}):
        seq = ilqr(f, lt, lT, x0, u0, tol=1e-10, line_search="sequential", **bounds)
        par = ilqr(f, lt, lT, x0, u0, tol=1e-10, line_search="parallel", **bounds)
        np.testing.assert_allclose(par.u.numpy(), seq.u.numpy(), atol=1e-12)
        np.testing.assert_allclose(par.K.numpy(), seq.K.numpy(), atol=1e-10)
        assert par.iterations == seq.iterations
        for hs, hp in zip(seq.history, par.history):
            np.testing.assert_array_equal(hs["alpha"].numpy(), hp["alpha"].numpy())
        assert bool((par.n_f >= seq.n_f).all())  # the parallel search rolls out every shorter step at once
        assert any(bool((h["alpha"] < 1).any()) for h in seq.history[1:])  # backtracking happened
    with pytest.raises(ValueError, match="line_search"):
        ilqr(f, lt, lT, x0, u0, line_search="fast")


def test_empty_batch_is_a_value_error_naming_x0():
    with pytest.raises(ValueError, match="x0 must hold at least one problem"):
        ilqr(lambda x, u: x + u, lambda x, u, t: (u**2).sum(-1), lambda x: (x**2).sum(-1),
             torch.zeros(0, 2, dtype=D), torch.zeros(0, 5, 2, dtype=D))  # fmt: skip
