"""Tests of control/sls/__init__.py (Chapter 4, Section 8.2) against independent numpy/scipy/cvxpy references."""

import math

import cvxpy as cp
import numpy as np
import pytest
import scipy.optimize
import torch

from anticipatory.control.dynamics import double_integrator
from anticipatory.control.lqt import batch_lqt, block_diag_stack
from anticipatory.control.sls import (
    Correlation,
    QuadraticCost,
    Viapoint,
    block_lower_mask,
    build_precision,
    delay_operator,
    esls,
    feedback_from_responses,
    isls,
    lqt_admm,
    project_chance_box,
    sls_admm,
    sls_feedback,
    stacked_transfer_matrices,
)

D = torch.float64


def _rand_psd(g, n, rank=None, shift=0.0):
    L = torch.randn(n, n if rank is None else rank, generator=g, dtype=D)
    return L @ L.T + shift * torch.eye(n, dtype=D)


def _ltv(g, N, nx, nu):
    A = torch.eye(nx, dtype=D) + 0.2 * torch.randn(N - 1, nx, nx, generator=g, dtype=D)
    B = torch.randn(N - 1, nx, nu, generator=g, dtype=D)
    return A, B


def test_transfer_matrices_equal_dense_inverse():
    g = torch.Generator().manual_seed(0)
    N, nx, nu = 6, 3, 2
    A, B = _ltv(g, N, nx, nu)
    Sx, Su = stacked_transfer_matrices(A, B)
    Z = delay_operator(N, nx).numpy()
    Ad = scipy_block_diag([*A.numpy(), np.zeros((nx, nx))])
    Bd = scipy_block_diag([*B.numpy(), np.zeros((nx, nu))])
    Sx_ref = np.linalg.inv(np.eye(N * nx) - Z @ Ad)  # (4.4) reference by a dense inverse
    np.testing.assert_allclose(Sx.numpy(), Sx_ref, atol=1e-12)
    np.testing.assert_allclose(Su.numpy(), Sx_ref @ Z @ Bd, atol=1e-12)


def scipy_block_diag(blocks):
    import scipy.linalg

    return scipy.linalg.block_diag(*blocks)


def _np_sls_columns(Sx, Su, Q, R, N, nx, nu):
    """Literal column-by-column solve of (A.22)-(A.23) in numpy."""
    Phi_u = np.zeros((N * nu, N * nx))
    for i in range(N):
        rx, ru = slice(i * nx, None), slice(i * nu, None)
        Sui, Qi, Ri = Su[rx, ru], Q[rx, rx], R[ru, ru]
        Phi_u[ru, i * nx : (i + 1) * nx] = -np.linalg.solve(
            Sui.T @ Qi @ Sui + Ri, Sui.T @ Qi @ Sx[rx, i * nx : (i + 1) * nx]
        )
    return Sx + Su @ Phi_u, Phi_u


def test_sls_feedback_columns_structure_and_K():
    g = torch.Generator().manual_seed(1)
    N, nx, nu = 7, 3, 2
    A, B = _ltv(g, N, nx, nu)
    Sx, Su = stacked_transfer_matrices(A, B)
    Q = _rand_psd(g, N * nx, rank=N * nx // 2)  # full Q: off-diagonal (time-correlation) blocks
    R = _rand_psd(g, N * nu, shift=0.5)
    fb = sls_feedback(Sx, Su, Q, R, nx, nu)
    Phi_x_ref, Phi_u_ref = _np_sls_columns(Sx.numpy(), Su.numpy(), Q.numpy(), R.numpy(), N, nx, nu)
    np.testing.assert_allclose(fb.Phi_u.numpy(), Phi_u_ref, atol=1e-9)
    np.testing.assert_allclose(fb.Phi_x.numpy(), Phi_x_ref, atol=1e-9)
    # (4.4) and lower block-triangularity
    np.testing.assert_allclose(fb.Phi_x.numpy(), (Sx + Su @ fb.Phi_u).numpy(), atol=1e-12)
    upper_x = 1 - block_lower_mask(N, N, nx, nx)
    upper_u = 1 - block_lower_mask(N, N, nu, nx)
    assert (fb.Phi_x * upper_x).abs().max() == 0
    assert (fb.Phi_u * upper_u).abs().max() == 0
    assert (fb.K * upper_u).abs().max() < 1e-12
    # K = Φu Φx^{-1} reproduces Φ: Φx = (I - Z(A_d + B_d K))^{-1} (4.2), Φu = K Φx (4.3)
    K = fb.K.numpy()
    Z = delay_operator(N, nx).numpy()
    Ad = scipy_block_diag([*A.numpy(), np.zeros((nx, nx))])
    Bd = scipy_block_diag([*B.numpy(), np.zeros((nx, nu))])
    Phi_x_cl = np.linalg.inv(np.eye(N * nx) - Z @ (Ad + Bd @ K))
    np.testing.assert_allclose(Phi_x_cl, fb.Phi_x.numpy(), atol=1e-8)
    np.testing.assert_allclose(K @ Phi_x_cl, fb.Phi_u.numpy(), atol=1e-8)
    assert torch.allclose(feedback_from_responses(fb.Phi_x, fb.Phi_u), fb.K)
    # memory: with correlated Q the controller has off-block-diagonal terms
    Kb = K.reshape(N, nu, N, nx).transpose(0, 2, 1, 3)
    assert max(np.abs(Kb[t, s]).max() for t in range(N) for s in range(t)) > 1e-3


def _np_lqr(A, B, Qb, Rb, xd):
    """Independent finite-horizon LQT Riccati recursion (numpy), x_1..x_T costs."""
    T = len(Rb)
    P, p = Qb[-1], Qb[-1] @ xd[-1]
    K, k = [None] * T, [None] * T
    for t in range(T - 1, -1, -1):
        H = Rb[t] + B.T @ P @ B
        K[t] = -np.linalg.solve(H, B.T @ P @ A)
        k[t] = np.linalg.solve(H, B.T @ p)
        Pn, pn = A.T @ P @ (A + B @ K[t]), A.T @ p + K[t].T @ (B.T @ p)
        if t > 0:
            Pn, pn = Pn + Qb[t - 1], pn + Qb[t - 1] @ xd[t - 1]
        P, p = Pn, pn
    return np.array(K), np.array(k)


def test_esls_block_diagonal_equals_riccati_and_batch_lqt():
    g = torch.Generator().manual_seed(2)
    A, B = double_integrator(2, 0.1)
    N, nx, nu = 12, 4, 2
    Qb = torch.stack([torch.diag(torch.rand(nx, generator=g, dtype=D)) for _ in range(N)])
    Rb = 0.1 * torch.eye(nu, dtype=D).expand(N, nu, nu)
    x_d = torch.randn(N, nx, generator=g, dtype=D)
    res = esls(A, B, block_diag_stack(Qb), block_diag_stack(Rb), x_d=x_d, horizon=N)
    K_np, k_np = _np_lqr(A.numpy(), B.numpy(), Qb[1:].numpy(), Rb[:-1].numpy(), x_d[1:].numpy())
    Kb = res.K_blocks()
    for t in range(N - 1):
        np.testing.assert_allclose(Kb[t, t].numpy(), K_np[t], atol=1e-10)
        for s in range(t):
            assert Kb[t, s].abs().max() < 1e-10  # no memory needed for block-diagonal Q
    np.testing.assert_allclose(res.k.reshape(N, nu)[:-1].numpy(), k_np, atol=1e-10)
    x0 = torch.randn(nx, generator=g, dtype=D)
    x, u = res.rollout(A, B, x0, horizon=N)
    bl = batch_lqt(A, B, x0, x_d[1:], block_diag_stack(Qb[1:]), block_diag_stack(Rb[:-1]), horizon=N - 1)
    np.testing.assert_allclose(x.numpy(), bl.x.numpy(), atol=1e-10)
    np.testing.assert_allclose(u[:-1].numpy(), bl.u.numpy(), atol=1e-10)


def test_esls_correlated_closed_loop_is_batch_optimum_and_batched():
    g = torch.Generator().manual_seed(3)
    N, nx, nu = 8, 2, 1
    A, B = _ltv(g, N, nx, nu)
    Q = _rand_psd(g, N * nx, rank=6)
    R = block_diag_stack(torch.stack([_rand_psd(g, nu, shift=0.2) for _ in range(N)]))
    x_d = torch.randn(3, N, nx, generator=g, dtype=D)
    x0 = torch.randn(3, nx, generator=g, dtype=D)
    res = esls(A, B, Q, R, x_d=x_d)
    x, u = res.rollout(A, B, x0)
    # independent optimum: the least-squares problem over u with full Q (numpy), per sample
    Sx, Su = stacked_transfer_matrices(A, B)
    for i in range(3):
        H = Su.numpy().T @ Q.numpy() @ Su.numpy() + R.numpy()
        rhs = Su.numpy().T @ Q.numpy() @ (x_d[i].numpy().ravel() - Sx.numpy()[:, :nx] @ x0[i].numpy())
        np.testing.assert_allclose(u[i].numpy().ravel(), np.linalg.solve(H, rhs), atol=1e-9)
        single = esls(A, B, Q, R, x_d=x_d[i])
        np.testing.assert_allclose(single.k.numpy(), res.k[i].numpy(), atol=1e-12)


def test_adaptation_equals_resolve():
    g = torch.Generator().manual_seed(4)
    A, B = double_integrator(3, 0.05)
    N = 30
    Q, _ = build_precision(
        N,
        6,
        [
            Viapoint(10, torch.zeros(6, dtype=D), 1e3 * torch.eye(6, dtype=D)),
            Correlation(10, 29, torch.diag(torch.tensor([1e3] * 3 + [0.0] * 3, dtype=D))),
        ],
    )
    Q = Q + 1e-3 * torch.eye(N * 6, dtype=D)
    R = 1e-2 * torch.eye(N * 3, dtype=D)
    x_d = torch.randn(N, 6, generator=g, dtype=D)
    u_d = torch.randn(N, 3, generator=g, dtype=D)
    res = esls(A, B, Q, R, x_d=x_d, u_d=u_d, horizon=N, adaptation=True)
    x_d2 = x_d.clone()
    x_d2[10] += torch.randn(6, generator=g, dtype=D)
    u_d2 = torch.randn(N, 3, generator=g, dtype=D)
    ref = esls(A, B, Q, R, x_d=x_d2, u_d=u_d2, horizon=N)
    np.testing.assert_allclose(res.adapt(x_d=x_d2, u_d=u_d2).numpy(), ref.k.numpy(), atol=1e-8)
    np.testing.assert_allclose(ref.K.numpy(), res.K.numpy(), atol=1e-12)  # K does not depend on x_d


def test_build_precision_matches_explicit_cost():
    g = torch.Generator().manual_seed(5)
    N, nx = 5, 3
    C = torch.randn(nx, nx, generator=g, dtype=D)
    c = torch.randn(nx, generator=g, dtype=D)
    Qc = _rand_psd(g, nx)
    Qv = _rand_psd(g, nx)
    tgt = torch.randn(nx, generator=g, dtype=D)
    Q, q, k0 = build_precision(N, nx, [Correlation(1, 4, Qc, C, c), Viapoint(1, tgt, Qv)], return_constant=True)
    x = torch.randn(N, nx, generator=g, dtype=D)
    e = C @ x[1] + c - x[4]
    explicit = e @ Qc @ e + (x[1] - tgt) @ Qv @ (x[1] - tgt)
    const = c @ Qc @ c + tgt @ Qv @ tgt
    xs = x.reshape(-1)
    assert float(xs @ Q @ xs - 2 * q @ xs + const) == pytest.approx(float(explicit), rel=1e-10)
    assert float(k0) == pytest.approx(float(const), rel=1e-12)


def _pendulum(x, u, dt=0.1):
    return torch.stack([x[0] + dt * x[1], x[1] + dt * (-2.0 * torch.sin(x[0]) - 0.1 * x[1] + u[0])])


def test_isls_matches_scipy_and_cost_decreases():
    N, nx, nu = 15, 2, 1
    target = torch.tensor([1.2, 0.0], dtype=D)
    Q, q = build_precision(
        N,
        nx,
        [
            Viapoint(N - 1, target, 100 * torch.eye(nx, dtype=D)),
            Viapoint(7, torch.tensor([0.5, 0.0], dtype=D), torch.diag(torch.tensor([10.0, 0.0], dtype=D))),
        ],
    )
    R = 0.1 * torch.eye(N * nu, dtype=D)
    cost = QuadraticCost(Q=Q, q=q, R=R, r=torch.zeros(N * nu, dtype=D))
    x0 = torch.tensor([0.0, 0.0], dtype=D)
    res = isls(_pendulum, x0, torch.zeros(N, nu, dtype=D), cost, tol=1e-12, max_iter=100)
    assert res.converged
    assert all(b < a for a, b in zip(res.history, res.history[1:]))

    def J(uv):
        u = torch.tensor(uv, dtype=D, requires_grad=True).reshape(N, nu)
        xs = [x0]
        for t in range(N - 1):
            xs.append(_pendulum(xs[-1], u[t]))
        c = cost(torch.stack(xs), u)
        (gr,) = torch.autograd.grad(c, u)
        return float(c.detach()), gr.reshape(-1).numpy()

    ref = scipy.optimize.minimize(J, np.zeros(N * nu), jac=True, method="BFGS", options={"gtol": 1e-10})
    assert res.cost == pytest.approx(ref.fun, rel=1e-7)
    np.testing.assert_allclose(res.u.reshape(-1).numpy(), ref.x, atol=1e-4)
    # the returned controller rolled out from x0 reproduces the nominal (k ~ 0 at convergence)
    xr, ur = res.rollout(_pendulum, x0)
    np.testing.assert_allclose(xr.numpy(), res.x.numpy(), atol=1e-5)


def test_isls_nonquadratic_callable_cost():
    N, nu = 10, 1
    x0 = torch.tensor([0.0, 0.0], dtype=D)

    def cost(x, u):  # non-quadratic: quartic final-position term + log-cosh control cost
        return (
            50 * (x[-1, 0] - 0.8) ** 4 + 10 * (x[-1, 0] - 0.8) ** 2 + 5 * x[-1, 1] ** 2 + torch.log(torch.cosh(u)).sum()
        )

    res = isls(_pendulum, x0, torch.zeros(N, nu, dtype=D), cost, tol=1e-12, max_iter=100)
    assert all(b < a for a, b in zip(res.history, res.history[1:]))

    def J(uv):
        u = torch.tensor(uv, dtype=D).reshape(N, nu)
        xs = [x0]
        for t in range(N - 1):
            xs.append(_pendulum(xs[-1], u[t]))
        return float(cost(torch.stack(xs), u))

    ref = scipy.optimize.minimize(
        J, np.zeros(N), method="Powell", options={"xtol": 1e-10, "ftol": 1e-12, "maxfev": 200000}
    )
    assert res.cost <= ref.fun + 1e-6


def test_gradcheck_esls_wrt_reference_and_precision():
    A, B = double_integrator(1, 0.2)
    N, nx, nu = 4, 2, 1
    g = torch.Generator().manual_seed(6)
    x_d = torch.randn(N, nx, generator=g, dtype=D, requires_grad=True)
    L = (0.5 * torch.randn(N * nx, 2, generator=g, dtype=D)).requires_grad_()  # low-rank correlations
    R = 0.3 * torch.eye(N * nu, dtype=D)
    eye = torch.eye(N * nx, dtype=D)

    def f(x_d, L):
        r = esls(A, B, L @ L.T + eye, R, x_d=x_d, horizon=N, validate=False)
        return r.K, r.k

    assert torch.autograd.gradcheck(f, (x_d, L))


def test_project_chance_box_vs_cvxpy():
    g = torch.Generator().manual_seed(7)
    z0 = 3 * torch.randn(40, generator=g, dtype=D)
    zw = 2 * torch.randn(40, 3, generator=g, dtype=D)
    kappa = 0.84
    p0, pw = project_chance_box(z0, zw, -1.0, 2.0, kappa)
    for i in range(40):
        a, b = cp.Variable(), cp.Variable(3)
        prob = cp.Problem(
            cp.Minimize(cp.sum_squares(a - z0[i].item()) + cp.sum_squares(b - zw[i].numpy())),
            [a + kappa * cp.norm(b) <= 2.0, a - kappa * cp.norm(b) >= -1.0],
        )
        prob.solve(solver=cp.CLARABEL)
        assert abs(p0[i].item() - a.value) < 1e-5
        np.testing.assert_allclose(pw[i].numpy(), b.value, atol=1e-5)


def _robust_problem(N=6):
    A, B = double_integrator(1, 0.25)
    nx, nu = 2, 1
    Q, q = build_precision(N, nx, [Viapoint(N - 1, torch.tensor([0.5, 0.0], dtype=D), 1e3 * torch.eye(nx, dtype=D))])
    Q = Q + 1e-2 * torch.eye(N * nx, dtype=D)
    x_d = torch.linalg.solve(Q, q).reshape(N, nx)
    R = 1e-2 * torch.eye(N * nu, dtype=D)
    w_mean = torch.zeros(N * nx, dtype=D)
    w_std = torch.full((N * nx,), 1e-2, dtype=D)
    w_std[0] = 0.1
    return A, B, Q, R, x_d, w_mean, w_std, N, nx, nu


def test_sls_admm_vs_cvxpy_robust_socp():
    A, B, Q, R, x_d, w_mean, w_std, N, nx, nu = _robust_problem()
    res = sls_admm(A, B, Q, R, x_d, w_mean, w_std, -1.5, 1.5, eta=0.8, horizon=N, rho=1.0, max_iter=20000, tol=1e-9)
    assert res.converged
    kappa = 0.8416212335729143
    # rows satisfy (8.4)-(8.5)
    assert (res.mean_u + kappa * res.std_u <= 1.5 + 1e-6).all()
    assert (res.mean_u - kappa * res.std_u >= -1.5 - 1e-6).all()
    # cvxpy reference of the same SOCP
    Sx, Su = stacked_transfer_matrices(A, B, horizon=N)
    Sx, Su, Qn, Rn = Sx.numpy(), Su.numpy(), Q.numpy(), R.numpy()
    mask = block_lower_mask(N, N, nu, nx).numpy()
    dbar = cp.Variable(N * nu)
    Phi = cp.Variable((N * nu, N * nx))
    Lq, Lr = np.linalg.cholesky(Qn).T, np.linalg.cholesky(Rn).T
    s = w_std.numpy()
    obj = cp.sum_squares(Lq @ (Su @ dbar - x_d.numpy().ravel())) + cp.sum_squares(Lr @ dbar)
    obj += cp.sum_squares(Lq @ (Sx + Su @ Phi) @ np.diag(s)) + cp.sum_squares(Lr @ Phi @ np.diag(s))
    cons = [cp.multiply(1 - mask, Phi) == 0]
    for i in range(N * nu):
        nrm = cp.norm(cp.multiply(Phi[i, :], s))
        cons += [dbar[i] + kappa * nrm <= 1.5, dbar[i] - kappa * nrm >= -1.5]
    prob = cp.Problem(cp.Minimize(obj), cons)
    prob.solve(solver=cp.CLARABEL)
    Phi_x = Sx + Su @ res.Phi_u.numpy()
    ours = (
        np.sum((Lq @ (Su @ res.d_u.numpy() - x_d.numpy().ravel())) ** 2)
        + np.sum((Lr @ res.d_u.numpy()) ** 2)
        + np.sum((Lq @ Phi_x @ np.diag(s)) ** 2)
        + np.sum((Lr @ res.Phi_u.numpy() @ np.diag(s)) ** 2)
    )
    assert ours == pytest.approx(prob.value, rel=1e-4)
    np.testing.assert_allclose(res.d_u.numpy(), dbar.value, atol=1e-3)
    # the constraint is active, i.e. the test is not vacuous
    assert float((res.mean_u + kappa * res.std_u).abs().max()) > 1.499
    unconstrained = esls(A, B, Q, R, x_d=x_d, horizon=N)
    assert float(unconstrained.d_u.abs().max()) > 1.6


def test_lqt_admm_vs_cvxpy_box_qp():
    A, B = double_integrator(1, 0.25)
    T = 5
    Qb = torch.zeros(T, 2, 2, dtype=D)
    Qb[-1] = 1e3 * torch.eye(2, dtype=D)
    Rb = 1e-2 * torch.eye(1, dtype=D).expand(T, 1, 1)
    x_d = torch.tensor([0.5, 0.0], dtype=D).expand(T, 2)
    x0 = torch.zeros(2, dtype=D)
    res = lqt_admm(A, B, Qb, Rb, x_d, x0, -1.0, 1.0, horizon=T, rho=10.0, max_iter=20000, tol=1e-10)
    bl = batch_lqt(A, B, x0, x_d, block_diag_stack(Qb), block_diag_stack(Rb), horizon=T)
    Sx, Su = bl.Sx.numpy(), bl.Su.numpy()
    u = cp.Variable(T)
    e = Sx @ x0.numpy() + Su @ u - x_d.numpy().ravel()
    prob = cp.Problem(
        cp.Minimize(cp.quad_form(e, block_diag_stack(Qb).numpy()) + 1e-2 * cp.sum_squares(u)), [u <= 1, u >= -1]
    )
    prob.solve(solver=cp.CLARABEL)
    np.testing.assert_allclose(res.u.reshape(-1).numpy(), u.value, atol=1e-4)
    assert float(res.u.abs().max()) <= 1.0 + 1e-6 and float(bl.u.abs().max()) > 1.2  # the bound matters


def test_bad_input():
    A, B = double_integrator(1, 0.1)
    N = 4
    Q = torch.eye(N * 2, dtype=D)
    R = torch.eye(N, dtype=D)
    x_d = torch.zeros(N, 2, dtype=D)
    with pytest.raises(ValueError, match="A must be square"):
        esls(torch.zeros(2, 3, dtype=D), B, Q, R, x_d=x_d, horizon=N)
    with pytest.raises(ValueError, match="B must have shape"):
        esls(A, torch.zeros(3, 1, dtype=D), Q, R, x_d=x_d, horizon=N)
    with pytest.raises(ValueError, match="Q must have shape"):
        esls(A, B, torch.eye(3, dtype=D), R, x_d=x_d, horizon=N)
    with pytest.raises(ValueError, match="R must have shape"):
        esls(A, B, Q, torch.eye(3, dtype=D), x_d=x_d, horizon=N)
    Qbad = Q.clone()
    Qbad[1, 1] = -2.0
    with pytest.raises(ValueError, match="Q must be symmetric positive semidefinite"):
        esls(A, B, Qbad, R, x_d=x_d, horizon=N)
    with pytest.raises(ValueError, match="R must be symmetric positive definite"):
        esls(A, B, Q, -R, x_d=x_d, horizon=N)
    with pytest.raises(ValueError, match="exactly one of x_d"):
        esls(A, B, Q, R, horizon=N)
    with pytest.raises(ValueError, match="x_d must have shape"):
        esls(A, B, Q, R, x_d=torch.zeros(N + 1, 2, dtype=D), horizon=N)
    with pytest.raises(ValueError, match="adaptation=True"):
        esls(A, B, Q, R, x_d=x_d, horizon=N).adapt(x_d=x_d)
    with pytest.raises(ValueError, match="time index"):
        build_precision(N, 2, [Viapoint(N, torch.zeros(2, dtype=D), torch.eye(2, dtype=D))])
    with pytest.raises(TypeError, match="Viapoint or a Correlation"):
        build_precision(N, 2, ["x"])
    with pytest.raises(ValueError, match="eta must be"):
        sls_admm(
            A, B, Q, R, x_d, torch.zeros(N * 2, dtype=D), torch.ones(N * 2, dtype=D), -1.0, 1.0, eta=0.3, horizon=N
        )
    with pytest.raises(ValueError, match="w_std must be positive"):
        sls_admm(A, B, Q, R, x_d, torch.zeros(N * 2, dtype=D), torch.zeros(N * 2, dtype=D), -1.0, 1.0, horizon=N)
    with pytest.raises(TypeError, match="cost must be"):
        isls(_pendulum, torch.zeros(2, dtype=D), torch.zeros(N, 1, dtype=D), cost=3)
    assert math.isfinite(float(Q.sum()))


def test_isls_adapt_linear_case_equals_resolve():
    A, B = double_integrator(1, 0.1)
    N = 12

    def f(x, u):
        return x @ A.T + u @ B.T

    def cost_for(target):
        Q, q = build_precision(N, 2, [Viapoint(N - 1, target, 1e2 * torch.eye(2, dtype=D))])
        return QuadraticCost(Q=Q, q=q, R=1e-2 * torch.eye(N, dtype=D), r=torch.zeros(N, dtype=D))

    x0 = torch.tensor([0.3, 0.0], dtype=D)
    res = isls(f, x0, torch.zeros(N, 1, dtype=D), cost_for(torch.tensor([1.0, 0.0], dtype=D)), tol=1e-12)
    new = cost_for(torch.tensor([-0.5, 0.2], dtype=D))
    x_ad, u_ad = res.rollout(f, x0, k=res.adapt(new))
    ref = isls(f, x0, torch.zeros(N, 1, dtype=D), new, tol=1e-12)
    np.testing.assert_allclose(x_ad.numpy(), ref.x.numpy(), atol=1e-9)
    np.testing.assert_allclose(u_ad[:-1].numpy(), ref.u[:-1].numpy(), atol=1e-8)
