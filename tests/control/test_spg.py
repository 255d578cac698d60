"""SPG / ALSPG (anticipatory.control.spg) against cvxpy optima, closed forms, and the per-problem loop."""

import cvxpy as cp
import numpy as np
import pytest
import torch

from anticipatory.control.projections import AffineSlab, Bounds, QuadricShell, SecondOrderCone
from anticipatory.control.spg import (
    Constraint,
    InequalityMode,
    alspg,
    equality_constraint,
    inequality_constraint,
    nonmonotone_line_search,
    spg,
)

DT = torch.float64


def _qp(B, n, seed):
    g = torch.Generator().manual_seed(seed)
    M = torch.randn(B, n, n, generator=g, dtype=DT)
    Q = M @ M.transpose(-1, -2) / n + 0.2 * torch.eye(n, dtype=DT)
    q = torch.randn(B, n, generator=g, dtype=DT)

    def f(x):
        return 0.5 * torch.einsum("...i,...ij,...j->...", x, Q, x) + (q * x).sum(-1)

    return Q, q, f


def _cvx(Q, q, cons):
    x = cp.Variable(Q.shape[0])
    prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(x, Q) + q @ x), cons(x))
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    return x.value


def test_spg_box_qp_vs_cvxpy():
    B, n = 6, 8
    Q, q, f = _qp(B, n, 0)
    res = spg(f, torch.zeros(B, n, dtype=DT), Bounds(-0.4, 0.3), eps=1e-9, max_iter=5000)
    assert res.converged.all()
    assert (res.n_f >= res.iterations).all() and (res.n_j == res.iterations + 2).all()
    for b in range(B):
        ref = _cvx(Q[b].numpy(), q[b].numpy(), lambda x: [x >= -0.4, x <= 0.3])
        np.testing.assert_allclose(res.x[b].numpy(), ref, atol=1e-6)


def test_spg_unconstrained_matches_linear_solve():
    Q, q, f = _qp(3, 5, 1)
    res = spg(f, torch.ones(3, 5, dtype=DT), eps=1e-10, max_iter=5000)
    ref = -np.linalg.solve(Q.numpy(), q.numpy()[..., None])[..., 0]
    np.testing.assert_allclose(res.x.numpy(), ref, atol=1e-8)


def test_line_search_quadratic_interpolation_is_exact_on_quadratics():
    # f(x) = ½ k ‖x‖², d = −∇f = −kx: the full step overshoots (f(x + d) = 9 f(x)); Algorithm 1's
    # interpolation gives the exact line minimiser α* = 1/k = 0.25, inside the safeguard [0.1, 0.9].
    k = 4.0
    x = torch.tensor([[1.0, -2.0]], dtype=DT)

    def fun(z):
        return 0.5 * k * (z * z).sum(-1)

    fx, gx = fun(x), k * x
    d = -gx  # full step lands at −3x
    x_new, f_new, alpha, n_ev, ok = nonmonotone_line_search(fun, x, d, fx, gx, fx.clone())
    assert ok.all() and n_ev.item() == 2
    np.testing.assert_allclose(alpha.numpy(), [1 / k])
    np.testing.assert_allclose(x_new.numpy(), np.zeros((1, 2)), atol=1e-15)  # the exact minimiser


def test_line_search_nonmonotone_accepts_increase_below_fmax():
    x = torch.tensor([[1.0]], dtype=DT)

    def fun(z):
        return (z * z).sum(-1)

    d = torch.tensor([[0.5]], dtype=DT)  # ascent direction, but f_max is large
    gx = 2 * x
    fmax = torch.tensor([10.0], dtype=DT)
    x_new, f_new, alpha, n_ev, ok = nonmonotone_line_search(fun, x, d, fun(x), gx, fmax)
    # accepted at α = 1 since f(1.5) = 2.25 ≤ 10 + 1e-4 · 1 · c
    assert ok.all() and alpha.item() == 1.0 and n_ev.item() == 1


def test_alspg_ball_slab_equality_vs_cvxpy():
    B, n = 4, 6
    Q, q, f = _qp(B, n, 2)
    g = torch.Generator().manual_seed(3)
    a = torch.randn(n, generator=g, dtype=DT)
    e = torch.randn(n, generator=g, dtype=DT)
    cons = [
        Constraint(lambda x: x, QuadricShell.ball(0.6), "ball"),
        Constraint(lambda x: x, AffineSlab(a, -0.2, 0.1), "slab"),
        equality_constraint(lambda x: (x * e).sum(-1, keepdim=True) - 0.15),
    ]
    res = alspg(f, torch.zeros(B, n, dtype=DT), cons, eps=1e-9, eps_con=1e-8, max_inner=3000)
    assert res.converged.all()
    assert (res.violation <= 1e-8).all()
    an, en = a.numpy(), e.numpy()
    for b in range(B):
        ref = _cvx(
            Q[b].numpy(), q[b].numpy(),
            lambda x: [cp.norm(x) <= 0.6, an @ x >= -0.2, an @ x <= 0.1, en @ x == 0.15],
        )  # fmt: skip
        np.testing.assert_allclose(res.x[b].numpy(), ref, atol=1e-5)


def test_alspg_domain_and_polytope_as_sum_of_halfspaces_vs_cvxpy():
    B, n = 3, 5
    Q, q, f = _qp(B, n, 4)
    g = torch.Generator().manual_seed(5)
    A = torch.randn(4, n, generator=g, dtype=DT)
    b = torch.rand(4, generator=g, dtype=DT) * 0.2
    cons = [Constraint(lambda x: x @ A.T, Bounds(upper=b), "polytope")]  # Section 3.4.1
    res = alspg(f, torch.zeros(B, n, dtype=DT), cons, Bounds(-0.5, 0.5), eps=1e-9, eps_con=1e-8)
    assert res.converged.all()
    for i in range(B):
        ref = _cvx(Q[i].numpy(), q[i].numpy(), lambda x: [A.numpy() @ x <= b.numpy(), cp.abs(x) <= 0.5])
        np.testing.assert_allclose(res.x[i].numpy(), ref, atol=1e-5)


def test_alspg_generic_soc_projection_section_3_4():
    # Projection onto {x : ‖Mx + m‖ ≤ cᵀx + d} with only unit-cone projections (Section 3.4)
    n = 4
    g = torch.Generator().manual_seed(6)
    M = torch.randn(3, n, generator=g, dtype=DT)
    m = torch.randn(3, generator=g, dtype=DT) * 0.1
    c = torch.randn(n, generator=g, dtype=DT)
    d = 1.0
    x0 = 3 * torch.randn(2, n, generator=g, dtype=DT)

    def f(x):
        return ((x - x0) ** 2).sum(-1)

    def gfun(x):
        return torch.cat([x @ M.T + m, (x @ c + d).unsqueeze(-1)], -1)

    res = alspg(f, x0.clone(), [Constraint(gfun, SecondOrderCone())], eps=1e-9, eps_con=1e-8, max_inner=3000)
    assert res.converged.all()
    for i in range(2):
        x = cp.Variable(n)
        cp.Problem(
            cp.Minimize(cp.sum_squares(x - x0[i].numpy())),
            [cp.norm(M.numpy() @ x + m.numpy()) <= c.numpy() @ x + d],
        ).solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
        np.testing.assert_allclose(res.x[i].numpy(), x.value, atol=1e-5)


@pytest.mark.parametrize("mode", ["combined", "separate"])
def test_theorem1_inequalities_vs_cvxpy(mode):
    # Problem 0: no constraint active at the optimum; problem 1: two active. With Theorem 1 the
    # augmented-Lagrangian term λh + ρh²/2 is nonsmooth at active constraints, so SPG stops near (not
    # exactly at) the kink: we check feasibility and near-optimality, not the convergence flag.
    B, n = 2, 4
    Q, q, f = _qp(B, n, 7)
    g = torch.Generator().manual_seed(8)
    G = torch.randn(3, n, generator=g, dtype=DT)
    h = torch.rand(3, generator=g, dtype=DT) * 0.3
    cons = [inequality_constraint(lambda x: x @ G.T - h, mode)]
    res = alspg(f, torch.zeros(B, n, dtype=DT), cons, eps=1e-6, eps_con=1e-6, max_inner=150, max_outer=8,
                max_line_search=20)  # fmt: skip
    refs = np.stack([_cvx(Q[i].numpy(), q[i].numpy(), lambda x: [G.numpy() @ x <= h.numpy()]) for i in range(B)])
    assert res.converged[0]
    assert (res.x @ G.T - h).max() <= 1e-4
    np.testing.assert_allclose(res.f.numpy(), f(torch.tensor(refs)).numpy(), atol=1e-3)
    np.testing.assert_allclose(res.x.numpy(), refs, atol=1e-2)


def test_theorem1_equivalence_on_random_points():
    g = torch.Generator().manual_seed(9)
    G = torch.randn(4, 3, generator=g, dtype=DT)
    x = torch.randn(200, 3, generator=g, dtype=DT)

    def ineq(z):
        return z @ G.T - 0.5

    feasible = (ineq(x) <= 0).all(-1)
    assert feasible.any() and (~feasible).any()
    for mode in InequalityMode:
        hx = inequality_constraint(ineq, mode).fun(x)
        assert torch.equal((hx == 0).all(-1), feasible)
    assert inequality_constraint(ineq, "combined").fun(x).shape == (200, 1)
    assert inequality_constraint(ineq, "separate").fun(x).shape == (200, 4)


def test_alspg_batched_equals_loop():
    B, n = 3, 4
    Q, q, f_b = _qp(B, n, 10)
    c = torch.randn(B, n, generator=torch.Generator().manual_seed(11), dtype=DT)
    opts = dict(eps=1e-8, eps_con=1e-8)
    res = alspg(f_b, torch.zeros(B, n, dtype=DT), [Constraint(lambda x: x, QuadricShell.ball(0.5, c))], **opts)
    for i in range(B):

        def fi(x, i=i):
            return 0.5 * torch.einsum("...i,ij,...j->...", x, Q[i], x) + (q[i] * x).sum(-1)

        ri = alspg(fi, torch.zeros(1, n, dtype=DT), [Constraint(lambda x: x, QuadricShell.ball(0.5, c[i]))], **opts)
        torch.testing.assert_close(res.x[i], ri.x[0], atol=1e-10, rtol=0)
        assert res.n_f[i] == ri.n_f[0] and res.n_j[i] == ri.n_j[0]
        assert res.iterations[i] == ri.iterations[0]


def test_spg_batched_equals_loop():
    B, n = 4, 5
    Q, q, f_b = _qp(B, n, 12)
    res = spg(f_b, torch.zeros(B, n, dtype=DT), Bounds(-0.2, 0.2), eps=1e-9)
    for i in range(B):

        def fi(x, i=i):
            return 0.5 * torch.einsum("...i,ij,...j->...", x, Q[i], x) + (q[i] * x).sum(-1)

        ri = spg(fi, torch.zeros(1, n, dtype=DT), Bounds(-0.2, 0.2), eps=1e-9)
        torch.testing.assert_close(res.x[i], ri.x[0], atol=1e-12, rtol=0)
        assert res.iterations[i] == ri.iterations[0] and res.n_f[i] == ri.n_f[0]


def test_nonconvergence_is_reported_not_raised():
    Q, q, f = _qp(2, 6, 13)
    res = spg(f, torch.zeros(2, 6, dtype=DT), max_iter=2, eps=1e-12)
    assert not res.converged.any() and (res.iterations == 2).all()
    res = alspg(f, torch.zeros(2, 6, dtype=DT), [Constraint(lambda x: x, QuadricShell.ball(0.1))], max_outer=1,
                max_inner=2, eps=1e-12)  # fmt: skip
    assert not res.converged.any()


def test_bad_inputs():
    Q, q, f = _qp(1, 3, 14)
    with pytest.raises(ValueError, match="NaN"):
        spg(f, torch.tensor([[0.0, float("nan"), 0.0]], dtype=DT))
    with pytest.raises(ValueError, match="NaN"):
        alspg(f, torch.tensor([[float("inf"), 0.0, 0.0]], dtype=DT))
    with pytest.raises(ValueError, match="NaN/inf at x0"):
        spg(lambda x: x.sum(-1) / 0.0 * 0.0, torch.zeros(1, 3, dtype=DT))
    with pytest.raises(TypeError, match="x0"):
        spg(f, np.zeros((1, 3)))
    with pytest.raises(ValueError, match="combined"):
        inequality_constraint(lambda x: x, "both")
    with pytest.raises(TypeError, match="Constraint"):
        alspg(f, torch.zeros(1, 3, dtype=DT), [lambda x: x])
    with pytest.raises(ValueError, match="eps"):
        spg(f, torch.zeros(1, 3, dtype=DT), eps=0.0)
    with pytest.raises(ValueError, match="one value per problem"):
        alspg(lambda x: x, torch.zeros(1, 3, dtype=DT))


def test_diagonally_scaled_spg_on_an_ill_conditioned_box_qp():
    """A diagonal metric (issue 12) on a badly scaled box QP: the same solution as cvxpy, far fewer
    iterations than the Euclidean SPG under the same stopping test."""
    g = torch.Generator().manual_seed(3)
    n = 30
    d = torch.logspace(0, 4, n, dtype=DT)  # Hessian diagonal over 4 decades
    M = torch.randn(n, n, generator=g, dtype=DT) * 0.05
    Q = torch.diag(d) + d.sqrt()[:, None] * (M @ M.T) * d.sqrt()[None, :]
    q = torch.randn(n, generator=g, dtype=DT) * d

    def f(x):
        return 0.5 * ((x @ Q) * x).sum(-1) + x @ q

    box = Bounds(-0.5, 0.5)
    plain = spg(f, torch.zeros(n, dtype=DT), box, eps=1e-8, max_iter=20000)
    scaled = spg(f, torch.zeros(n, dtype=DT), box, eps=1e-8, max_iter=20000, scale=1.0 / torch.diagonal(Q))
    ref = _cvx(Q.numpy(), q.numpy(), lambda x: [x >= -0.5, x <= 0.5])
    assert plain.converged and scaled.converged
    np.testing.assert_allclose(scaled.x.numpy(), ref, atol=1e-6)
    np.testing.assert_allclose(plain.x.numpy(), ref, atol=1e-6)
    assert int(scaled.iterations) * 5 < int(plain.iterations)


def test_scale_needs_a_separable_projection():
    def f(x):
        return (x**2).sum(-1)

    with pytest.raises(ValueError, match="separable"):
        spg(f, torch.ones(3, dtype=DT), SecondOrderCone(), scale=torch.ones(3, dtype=DT))
    with pytest.raises(ValueError, match="positive"):
        spg(f, torch.ones(3, dtype=DT), None, scale=-torch.ones(3, dtype=DT))
    with pytest.raises(ValueError, match="broadcast"):
        spg(f, torch.ones(3, dtype=DT), None, scale=torch.ones(4, dtype=DT))


def test_gauss_newton_diagonal_equals_the_exact_hessian_diagonal_of_an_lq_problem():
    from anticipatory.control.projections import BoxInside
    from anticipatory.control.shooting import LinearDynamics, gauss_newton_diagonal, solve_shooting

    g = torch.Generator().manual_seed(4)
    T, n, m = 12, 4, 2
    A = torch.eye(n, dtype=DT) + 0.1 * torch.randn(n, n, generator=g, dtype=DT)
    B = torch.randn(n, m, generator=g, dtype=DT)
    W = torch.rand(T, n, generator=g, dtype=DT) + 0.1  # time-varying diagonal state weights
    goal = torch.randn(n, generator=g, dtype=DT)
    f = LinearDynamics(A, B)
    x0 = torch.randn(n, generator=g, dtype=DT)

    def cost(x, u):
        return 0.5 * (W * (x - goal) ** 2).sum((-1, -2)) + 0.05 * (u**2).sum((-1, -2)) + (x[..., -1, 0] ** 2)

    def obj(v):
        from anticipatory.control.shooting import rollout

        u = v.reshape(T, m)
        return cost(rollout(f, x0, u), u)

    u0 = torch.randn(T, m, generator=g, dtype=DT)
    H = torch.autograd.functional.hessian(obj, u0.reshape(-1))
    np.testing.assert_allclose(gauss_newton_diagonal(f, x0, u0, cost).reshape(-1).numpy(),
                               torch.diagonal(H).numpy(), rtol=1e-10)  # fmt: skip
    # scaled shooting reaches the unscaled optimum
    kw = dict(control_set=BoxInside(0.5), eps=1e-9, max_iter=5000)
    a = solve_shooting(f, x0, torch.zeros(T, m, dtype=DT), cost, **kw)
    b = solve_shooting(f, x0, torch.zeros(T, m, dtype=DT), cost, scaling="gauss_newton", **kw)
    assert a.converged and b.converged
    np.testing.assert_allclose(b.u.numpy(), a.u.numpy(), atol=1e-6)
    with pytest.raises(ValueError, match="scaling"):
        solve_shooting(f, x0, torch.zeros(T, m, dtype=DT), cost, scaling="newton")
