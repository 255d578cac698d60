"""Direct shooting (anticipatory.control.shooting): adjoint recursion vs autograd, optimum vs closed forms/cvxpy."""

import cvxpy as cp
import numpy as np
import pytest
import torch

from anticipatory.control.dynamics import double_integrator
from anticipatory.control.projections import Bounds, QuadricShell
from anticipatory.control.shooting import (
    TrajectoryConstraint,
    adjoint_vjp,
    linear_dynamics,
    linearize,
    rollout,
    solve_shooting,
)

DT = torch.float64


def _pendulum_like(x, u):
    # nonlinear, batch-agnostic dynamics (*, 2), (*, 2) -> (*, 2)
    return torch.stack(
        [
            x[..., 0] + 0.1 * torch.sin(x[..., 1]) + 0.1 * u[..., 0] * x[..., 1],
            x[..., 1] + 0.1 * torch.cos(x[..., 0]) * u[..., 1] + 0.05 * u[..., 0] ** 2,
        ],
        -1,
    )


def test_adjoint_recursion_matches_autograd_vjp():
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(3, 2, generator=g, dtype=DT)
    u = torch.randn(3, 9, 2, generator=g, dtype=DT, requires_grad=True)
    xs = rollout(_pendulum_like, x0, u)
    y = torch.randn(xs.shape, generator=g, dtype=DT)
    (ref,) = torch.autograd.grad((xs * y).sum(), u)
    x_prev = torch.cat([x0.unsqueeze(-2), xs[..., :-1, :]], -2).detach()
    A, B = linearize(_pendulum_like, x_prev, u.detach())
    torch.testing.assert_close(adjoint_vjp(A, B, y), ref, atol=1e-12, rtol=0)


def test_adjoint_equals_dense_transfer_matrix_product():
    # (3.11): for linear dynamics ∇_u F = S_u (lower block-triangular of A^(t-s) B), built densely here
    Ad, Bd = double_integrator(2, 0.1)
    T, dx, du = 6, 4, 2
    Su = np.zeros((T * dx, T * du))
    for t in range(T):
        for s in range(t + 1):
            Su[t * dx : (t + 1) * dx, s * du : (s + 1) * du] = np.linalg.matrix_power(Ad.numpy(), t - s) @ Bd.numpy()
    y = torch.randn(2, T, dx, dtype=DT, generator=torch.Generator().manual_seed(1))
    A = Ad.expand(2, T, dx, dx)
    B = Bd.expand(2, T, dx, du)
    z = adjoint_vjp(A, B, y)
    ref = (Su.T @ y.reshape(2, -1).numpy().T).T.reshape(2, T, du)
    np.testing.assert_allclose(z.numpy(), ref, atol=1e-12)


def test_gradcheck_rollout_and_adjoint():
    g = torch.Generator().manual_seed(2)
    x0 = torch.randn(2, 2, generator=g, dtype=DT, requires_grad=True)
    u = torch.randn(2, 4, 2, generator=g, dtype=DT, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: rollout(_pendulum_like, a, b), (x0, u))
    A = torch.randn(2, 4, 2, 2, generator=g, dtype=DT, requires_grad=True)
    B = torch.randn(2, 4, 2, 3, generator=g, dtype=DT, requires_grad=True)
    y = torch.randn(2, 4, 2, generator=g, dtype=DT, requires_grad=True)
    assert torch.autograd.gradcheck(adjoint_vjp, (A, B, y))


def _reach_problem(T=20):
    Ad, Bd = double_integrator(2, 0.1)
    f, jac = linear_dynamics(Ad, Bd)
    xg = torch.tensor([1.0, -0.5, 0.0, 0.0], dtype=DT)

    def cost(x, u):
        return ((x[..., -1, :] - xg) ** 2).sum(-1) + 1e-3 * (u**2).sum((-1, -2))

    return Ad, Bd, f, jac, xg, cost


def _cvx_reach(Ad, Bd, x0, xg, T, extra=lambda U, X: []):
    U = cp.Variable((T, 2))
    xs, x = [], x0
    for t in range(T):
        x = Ad @ x + Bd @ U[t]
        xs.append(x)
    prob = cp.Problem(cp.Minimize(cp.sum_squares(xs[-1] - xg) + 1e-3 * cp.sum_squares(U)), extra(U, xs))
    prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    return U.value


def test_spg_shooting_unconstrained_vs_cvxpy_and_autograd_jacobians():
    T = 20
    Ad, Bd, f, jac, xg, cost = _reach_problem(T)
    x0 = torch.zeros(2, 4, dtype=DT)
    x0[1, :2] = torch.tensor([0.3, 0.2], dtype=DT)
    u0 = torch.zeros(2, T, 2, dtype=DT)
    res = solve_shooting(f, x0, u0, cost, jacobians=jac, eps=1e-9, max_iter=5000)
    res_ad = solve_shooting(f, x0, u0, cost, eps=1e-9, max_iter=5000)  # Jacobians by torch.func
    assert res.converged.all()
    torch.testing.assert_close(res.u, res_ad.u, atol=1e-10, rtol=0)
    for b in range(2):
        ref = _cvx_reach(Ad.numpy(), Bd.numpy(), x0[b].numpy(), xg.numpy(), T)
        np.testing.assert_allclose(res.u[b].numpy(), ref, atol=1e-5)


def test_alspg_shooting_with_control_bounds_and_state_ball_vs_cvxpy():
    T = 15
    Ad, Bd, f, jac, xg, cost = _reach_problem(T)
    x0 = torch.zeros(1, 4, dtype=DT)
    cons = [TrajectoryConstraint(lambda x, u: x[..., 2:], QuadricShell.ball(1.2), "velocity")]
    res = solve_shooting(f, x0, torch.zeros(1, T, 2, dtype=DT), cost, cons, Bounds(-8.0, 8.0), jac,
                         eps=1e-8, eps_con=1e-8, max_inner=3000)  # fmt: skip
    assert res.converged.all()
    ref = _cvx_reach(
        Ad.numpy(), Bd.numpy(), x0[0].numpy(), xg.numpy(), T,
        lambda U, X: [cp.abs(U) <= 8.0] + [cp.norm(x[2:]) <= 1.2 for x in X],
    )  # fmt: skip
    np.testing.assert_allclose(res.u[0].numpy(), ref, atol=1e-4)
    assert (res.x[..., 2:].norm(dim=-1) <= 1.2 + 1e-7).all()


def test_bad_inputs():
    _, _, f, jac, _, cost = _reach_problem()
    with pytest.raises(ValueError, match="u must have shape"):
        solve_shooting(f, torch.zeros(2, 4, dtype=DT), torch.zeros(3, 5, 2, dtype=DT), cost)
    with pytest.raises(ValueError, match="finite"):
        solve_shooting(f, torch.full((1, 4), float("nan"), dtype=DT), torch.zeros(1, 5, 2, dtype=DT), cost)
    with pytest.raises(TypeError, match="TrajectoryConstraint"):
        solve_shooting(f, torch.zeros(1, 4, dtype=DT), torch.zeros(1, 5, 2, dtype=DT), cost, [lambda x, u: x])
    with pytest.raises(ValueError, match="horizon"):
        adjoint_vjp(torch.zeros(3, 2, 2), torch.zeros(3, 2, 1), torch.zeros(4, 2))


def test_scan_paths_equal_sequential():
    from anticipatory.control.shooting import LinearDynamics

    g = torch.Generator().manual_seed(4)
    T, dx, du = 37, 4, 2
    A = torch.eye(dx, dtype=DT) + 0.1 * torch.randn(3, T, dx, dx, generator=g, dtype=DT)
    B = torch.randn(3, T, dx, du, generator=g, dtype=DT)
    y = torch.randn(3, T, dx, generator=g, dtype=DT)
    np.testing.assert_allclose(adjoint_vjp(A, B, y, "scan").numpy(), adjoint_vjp(A, B, y, "sequential").numpy(),
                               rtol=1e-10, atol=1e-10)  # fmt: skip
    Ad, Bd = double_integrator(2, 0.1)
    f = LinearDynamics(Ad, Bd)
    x0 = torch.randn(3, dx, generator=g, dtype=DT)
    u = torch.randn(3, T, du, generator=g, dtype=DT)
    xs, x = [], x0.numpy()
    for t in range(T):
        x = x @ Ad.numpy().T + u[:, t].numpy() @ Bd.numpy().T
        xs.append(x)
    ref = torch.as_tensor(np.stack(xs, 1))
    for rec in ("scan", "sequential"):
        np.testing.assert_allclose(rollout(f, x0, u, rec).numpy(), ref.numpy(), atol=1e-10)


def test_solution_graph_connected_to_x0():
    Ad, Bd = double_integrator(1, 0.1)
    f, jac = linear_dynamics(Ad, Bd)
    x0 = torch.tensor([0.5, 0.0], dtype=DT, requires_grad=True)

    def cost(x, u):
        return (x**2).sum((-1, -2)) + 0.1 * (u**2).sum((-1, -2))

    res = solve_shooting(f, x0, torch.zeros(10, 1, dtype=DT), cost, jacobians=jac, eps=1e-10)
    assert res.x.requires_grad and res.cost.requires_grad and not res.u.requires_grad
    # envelope theorem at the unconstrained optimum: dJ*/dx0 = ∂J(x0, u*)/∂x0
    (gr,) = torch.autograd.grad(res.cost, x0)
    eps, fd = 1e-6, []
    for i in range(2):
        e = torch.zeros(2, dtype=DT)
        e[i] = eps
        with torch.no_grad():
            up = solve_shooting(f, x0 + e, res.u, cost, jacobians=jac, eps=1e-11).cost
            dn = solve_shooting(f, x0 - e, res.u, cost, jacobians=jac, eps=1e-11).cost
        fd.append(float((up - dn) / (2 * eps)))
    np.testing.assert_allclose(gr.numpy(), fd, rtol=1e-4, atol=1e-6)
