"""Multiple-shooting iLQR (``ilqr(..., shooting="multiple")``, issue 26) against independent references:
scipy's BFGS / L-BFGS-B on the single-shooting objective, ``torch.func`` derivatives for the node
evaluator, the per-problem loop for the batch."""

import numpy as np
import pytest
import scipy.optimize
import torch
from torch.func import hessian, jacrev

from anticipatory.control import compiled
from anticipatory.control.ilqr import QuadraticRunningCost, QuadraticTerminalCost, ilqr, rollout
from anticipatory.control.nodes import NodeEvaluator

pytestmark = pytest.mark.skipif(not compiled.HAVE_NUMBA, reason="multiple shooting needs numba")
D = torch.float64
DT = 0.1


def unicycle(x, u):
    th = x[..., 2]
    return torch.stack([x[..., 0] + DT * u[..., 0] * torch.cos(th), x[..., 1] + DT * u[..., 0] * torch.sin(th),
                        th + DT * u[..., 1]], -1)  # fmt: skip


def uni_cost(x, u, t):
    return 0.5 * (100 * (x**2).sum(-1) + (u**2).sum(-1))


def uni_terminal(x):
    return 50 * (x**2).sum(-1)


def _np_objective(T, x0):
    def J(uf):
        u = uf.reshape(T, 2)
        x = np.array(x0, dtype=float)
        c = 0.0
        for t in range(T):
            c += 0.5 * (100 * x @ x + u[t] @ u[t])
            x = np.array([x[0] + DT * u[t, 0] * np.cos(x[2]), x[1] + DT * u[t, 0] * np.sin(x[2]), x[2] + DT * u[t, 1]])
        return c + 50 * x @ x

    return J


def test_unicycle_matches_scipy_and_is_feasible():
    T = 30
    x0 = torch.tensor([-1.0, -1.0, 1.0], dtype=D)
    with torch.no_grad():
        res = ilqr(unicycle, uni_cost, uni_terminal, x0, torch.zeros(T, 2, dtype=D), shooting="multiple", tol=1e-12)
    ref = scipy.optimize.minimize(_np_objective(T, x0.numpy()), np.zeros(2 * T), method="BFGS", options={"gtol": 1e-9})
    assert bool(res.converged) and float(res.defect) < 1e-9
    np.testing.assert_allclose(float(res.cost), ref.fun, rtol=1e-8)
    np.testing.assert_allclose(res.u.numpy().ravel(), ref.x, atol=1e-4)
    # the returned states are the rollout of the returned controls, up to the defects
    np.testing.assert_allclose(res.x.numpy(), rollout(unicycle, x0, res.u).numpy(), atol=1e-8)
    np.testing.assert_allclose(float(res.cost), _np_objective(T, x0.numpy())(res.u.numpy().ravel()), rtol=1e-9)


def test_long_horizon_converges_quickly():
    """T = 1000 (the issue's case): a handful of iterations, the regularisation does not stall."""
    x0 = torch.tensor([-1.0, -1.0, 1.0], dtype=D)
    with torch.no_grad():
        res = ilqr(unicycle, uni_cost, uni_terminal, x0, torch.zeros(1000, 2, dtype=D), shooting="multiple", tol=1e-9)
    assert bool(res.converged) and res.iterations <= 12 and float(res.defect) < 1e-9
    assert float(res.history[-1]["mu"]) < 1e-3


def test_bounded_pendulum_matches_lbfgsb():
    T, dt = 25, 0.1

    def f(x, u):
        om2 = x[..., 1] + dt * (-9.81 * torch.sin(x[..., 0]) - 0.1 * x[..., 1] + u[..., 0])
        return torch.stack([x[..., 0] + dt * om2, om2], -1)

    def lt(x, u, t):
        return (u**2).sum(-1) + 0.1 * (x[..., 0] - 2.0) ** 2

    def lT(x):
        return 100 * (x[..., 0] - 2.0) ** 2 + 10 * x[..., 1] ** 2

    def J(uv):
        x = np.zeros(2)
        c = 0.0
        for t in range(T):
            c += uv[t] ** 2 + 0.1 * (x[0] - 2.0) ** 2
            om2 = x[1] + dt * (-9.81 * np.sin(x[0]) - 0.1 * x[1] + uv[t])
            x = np.array([x[0] + dt * om2, om2])
        return c + 100 * (x[0] - 2.0) ** 2 + 10 * x[1] ** 2

    with torch.no_grad():
        res = ilqr(f, lt, lT, torch.zeros(2, dtype=D), torch.zeros(T, 1, dtype=D), shooting="multiple", tol=1e-12,
                   u_lower=-3.0, u_upper=3.0)  # fmt: skip
    ref = scipy.optimize.minimize(J, np.zeros(T), method="L-BFGS-B", bounds=[(-3, 3)] * T,
                                  options={"ftol": 1e-15, "gtol": 1e-10, "maxiter": 5000})  # fmt: skip
    assert bool(res.converged) and float(res.defect) < 1e-9
    assert bool((res.u.abs() >= 3 - 1e-12).any())  # the bound is active
    assert float(res.u.abs().max()) <= 3.0
    np.testing.assert_allclose(float(res.cost), ref.fun, rtol=1e-7)
    np.testing.assert_allclose(float(res.cost), J(res.u[:, 0].numpy()), rtol=1e-8)


def test_batch_equals_loop():
    T = 20
    x0 = torch.tensor([[-1.0, -1.0, 1.0], [0.5, -0.3, -0.4], [1.0, 1.0, 2.5]], dtype=D)
    with torch.no_grad():
        res = ilqr(unicycle, uni_cost, uni_terminal, x0, torch.zeros(3, T, 2, dtype=D), shooting="multiple", tol=1e-12)
        for b in range(3):
            rb = ilqr(unicycle, uni_cost, uni_terminal, x0[b], torch.zeros(T, 2, dtype=D), shooting="multiple",
                      tol=1e-12)  # fmt: skip
            np.testing.assert_allclose(res.u[b].numpy(), rb.u.numpy(), atol=1e-7)
            np.testing.assert_allclose(float(res.cost[b]), float(rb.cost), rtol=1e-10)


def test_quadratic_cost_objects_and_jacobians_path_agree():
    """The faster paths (a cost's own derivatives, user Jacobians) give the autodiff path's answer."""
    T = 20
    x0 = torch.tensor([-1.0, -1.0, 1.0], dtype=D)
    Q, R = 100 * torch.eye(3, dtype=D), torch.eye(2, dtype=D)

    def jac(x, u):
        c, s = torch.cos(x[..., 2]), torch.sin(x[..., 2])
        A = torch.eye(3, dtype=D).expand(*x.shape[:-1], 3, 3).clone()
        A[..., 0, 2] = -DT * u[..., 0] * s
        A[..., 1, 2] = DT * u[..., 0] * c
        B = x.new_zeros(*x.shape[:-1], 3, 2)
        B[..., 0, 0], B[..., 1, 0], B[..., 2, 1] = DT * c, DT * s, DT
        return A, B

    with torch.no_grad():
        a = ilqr(unicycle, uni_cost, uni_terminal, x0, torch.zeros(T, 2, dtype=D), shooting="multiple", tol=1e-12)
        b = ilqr(unicycle, QuadraticRunningCost(Q, R), QuadraticTerminalCost(Q), x0, torch.zeros(T, 2, dtype=D),
                 shooting="multiple", tol=1e-12, jacobians=jac)  # fmt: skip
    np.testing.assert_allclose(b.u.numpy(), a.u.numpy(), atol=1e-8)
    np.testing.assert_allclose(float(b.cost), float(a.cost), rtol=1e-12)


def test_node_derivatives_match_torch_func():
    g = torch.Generator().manual_seed(0)
    x = torch.randn(2, 6, 3, generator=g, dtype=D)
    u = torch.randn(2, 5, 2, generator=g, dtype=D)

    def lt(x, u, t):
        return (torch.sin(x[..., 0]) * u[..., 0]) ** 2 + x[..., 1] * x[..., 2] * u[..., 1] + 0.1 * t

    def lT(x):
        return torch.exp(0.3 * x[..., 0]) * x[..., 1] ** 2

    d = NodeEvaluator(unicycle, lt, lT).derivatives(x, u)
    for b in range(2):
        for t in range(5):
            A, B = jacrev(unicycle, argnums=(0, 1))(x[b, t], u[b, t])
            torch.testing.assert_close(d.A[b, t], A)
            torch.testing.assert_close(d.B[b, t], B)
            z = torch.cat([x[b, t], u[b, t]])
            H = hessian(lambda z, t=t: lt(z[:3], z[3:], torch.tensor(t)))(z)
            torch.testing.assert_close(d.lxx[b, t], H[:3, :3])
            torch.testing.assert_close(d.lux[b, t], H[3:, :3])
            torch.testing.assert_close(d.luu[b, t], H[3:, 3:])
        torch.testing.assert_close(d.VT[b], hessian(lT)(x[b, -1]))
        torch.testing.assert_close(d.vT[b], jacrev(lT)(x[b, -1]))


def test_grad_mode_gains_are_graph_connected():
    x0 = torch.tensor([-1.0, -1.0, 1.0], dtype=D, requires_grad=True)
    res = ilqr(unicycle, uni_cost, uni_terminal, x0, torch.zeros(10, 2, dtype=D), shooting="multiple", tol=1e-12)
    assert res.x.requires_grad and res.K.requires_grad
    with torch.no_grad():
        ref = ilqr(unicycle, uni_cost, uni_terminal, x0, torch.zeros(10, 2, dtype=D), shooting="multiple", tol=1e-12)
    torch.testing.assert_close(res.K.detach(), ref.K, atol=1e-6, rtol=1e-6)


def test_bad_arguments():
    x0 = torch.zeros(3, dtype=D)
    u = torch.zeros(5, 2, dtype=D)
    with pytest.raises(ValueError, match="shooting must be"):
        ilqr(unicycle, uni_cost, uni_terminal, x0, u, shooting="triple")
    with pytest.raises(ValueError, match="x_init must have shape"):
        ilqr(unicycle, uni_cost, uni_terminal, x0, u, shooting="multiple", x_init=torch.zeros(5, 3, dtype=D))
    with pytest.raises(ValueError, match="x_init is used by"):
        ilqr(unicycle, uni_cost, uni_terminal, x0, u, x_init=torch.zeros(6, 3, dtype=D))
    with pytest.raises(ValueError, match="gap_tol"):
        ilqr(unicycle, uni_cost, uni_terminal, x0, u, shooting="multiple", gap_tol=0.0)


@pytest.mark.parametrize("bounded", [False, True], ids=["unbounded", "bounded"])
def test_torch_recursions_equal_the_compiled_kernels(monkeypatch, bounded):
    """While the kernels compile (a first call after an install) the same iterations run in torch:
    the gap-aware Riccati pass of ilqr.sequential_backward and a torch ms_forward, an independent
    implementation of the compiled kernels."""
    compiled.ready(wait=True)
    T = 15
    x0 = torch.tensor([[-1.0, -1.0, 1.0], [0.5, 0.2, -2.0]], dtype=D)
    kw = dict(shooting="multiple", tol=1e-12, **(dict(u_lower=-1.5, u_upper=1.5) if bounded else {}))
    with torch.no_grad():
        ref = ilqr(unicycle, uni_cost, uni_terminal, x0, torch.zeros(2, T, 2, dtype=D), **kw)
        monkeypatch.setattr(compiled, "ready", lambda wait=False: False)
        res = ilqr(unicycle, uni_cost, uni_terminal, x0, torch.zeros(2, T, 2, dtype=D), **kw)
    assert ref.recursion == "compiled" and res.recursion == "sequential"
    assert res.iterations == ref.iterations and bool(res.converged.all())
    if bounded:
        assert bool((ref.u.abs() >= 1.5 - 1e-12).any())
    np.testing.assert_allclose(res.u.numpy(), ref.u.numpy(), atol=1e-9)
    np.testing.assert_allclose(res.K.numpy(), ref.K.numpy(), atol=1e-7)
    np.testing.assert_allclose(res.cost.numpy(), ref.cost.numpy(), rtol=1e-12)
