"""The compiled CPU kernels (control/compiled.py) against the eager-torch recursions of control/ilqr.py,
the box QP against cvxpy-free brute force, and ilqr(recursion="compiled") against the sequential path."""

import math

import numpy as np
import pytest
import torch

import anticipatory.control.compiled as cc
from anticipatory.control.backward_pass import sequential_backward
from anticipatory.control.ilqr import (
    QuadraticRunningCost,
    QuadraticTerminalCost,
    _expected,
    _forward,
    ilqr,
)
from anticipatory.control.shooting import LinearDynamics

pytest.importorskip("numba")
D = torch.float64


def _derivs(N=3, T=30, n=5, m=3, seed=0, dtype=D):
    g = torch.Generator().manual_seed(seed)
    A = 0.9 * torch.eye(n, dtype=dtype) + 0.05 * torch.randn(N, T, n, n, generator=g, dtype=dtype)
    B = torch.randn(N, T, n, m, generator=g, dtype=dtype)
    M = torch.randn(N, T, n + m, n + m, generator=g, dtype=dtype)
    H = M @ M.mT + 0.1 * torch.eye(n + m, dtype=dtype)
    lx, lu = torch.randn(N, T, n, generator=g, dtype=dtype), torch.randn(N, T, m, generator=g, dtype=dtype)
    VT = 3.0 * torch.eye(n, dtype=dtype).expand(N, n, n)
    vT = torch.randn(N, n, generator=g, dtype=dtype)
    return [A, B, lx, lu, H[..., :n, :n], H[..., n:, :n], H[..., n:, n:], vT, VT]


def _np(*ts):
    return [t.numpy() for t in ts]


def test_riccati_equals_torch_backward():
    d = _derivs()
    mu = torch.tensor([0.0, 1e-3, 0.5], dtype=D)
    K, k, dV1, dV2, ok, side = cc.riccati_backward(*_np(*d, mu))
    Kr, kr, Qu, Quu, okr, _ = sequential_backward(*d, mu)
    e1, e2 = _expected(kr, Qu, Quu)
    assert side is None and ok.all() and okr.all()
    np.testing.assert_allclose(K, Kr.numpy(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(k, kr.numpy(), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(dV1, e1.numpy(), rtol=1e-10)
    np.testing.assert_allclose(dV2, e2.numpy(), rtol=1e-10)


def test_riccati_flags_indefinite_q_uu():
    d = _derivs(N=2)
    d[6] = d[6].clone()
    d[6][1] = -10.0 * torch.eye(3, dtype=D)  # problem 1: Q_uu indefinite at every step
    *_, ok, _ = cc.riccati_backward(*_np(*d, torch.zeros(2, dtype=D)))
    assert ok.tolist() == [True, False]


def test_box_riccati_equals_torch_box_pass():
    d = _derivs(N=2, T=25)
    g = torch.Generator().manual_seed(3)
    lo = -0.3 * torch.rand(2, 25, 3, generator=g, dtype=D)
    hi = 0.3 * torch.rand(2, 25, 3, generator=g, dtype=D)
    mu = torch.full((2,), 1e-6, dtype=D)
    K, k, dV1, dV2, ok, side = cc.riccati_backward(*_np(*d, mu, lo, hi))
    Kr, kr, Qu, Quu, okr, sr = sequential_backward(*d, mu, lo, hi)
    assert (side != 0).mean() > 0.1  # the bounds matter
    np.testing.assert_array_equal(side, sr.numpy())
    np.testing.assert_allclose(K, Kr.numpy(), rtol=1e-9, atol=1e-11)
    np.testing.assert_allclose(k, kr.numpy(), rtol=1e-9, atol=1e-11)
    e1, e2 = _expected(kr, Qu, Quu)
    np.testing.assert_allclose([dV1, dV2], [e1.numpy(), e2.numpy()], rtol=1e-9)


def test_box_qp_kernel_against_enumeration():
    """Each box QP's solution equals the best of the 3^m active-set candidates (brute force)."""
    import itertools

    rng = np.random.default_rng(0)
    m = 3
    for _ in range(20):
        M = rng.normal(size=(m, m))
        H = M @ M.T + 0.2 * np.eye(m)
        g, lo, hi = rng.normal(size=m) * 3, -rng.uniform(0.1, 1, m), rng.uniform(0.1, 1, m)
        x, side = np.zeros(m), np.zeros(m, dtype=np.int8)
        cc._box_qp(H, g, lo, hi, x, side, 50, 1e-11, 20, 0.1)
        best, xb = math.inf, None
        for sides in itertools.product((-1, 0, 1), repeat=m):
            z = np.where(np.array(sides) < 0, lo, np.where(np.array(sides) > 0, hi, 0.0))
            f = np.array(sides) == 0
            if f.any():  # free block: minimise with the clamped ones fixed
                z[f] = np.linalg.solve(H[np.ix_(f, f)], -(g[f] + H[np.ix_(f, ~f)] @ z[~f]))
            if np.all(z >= lo - 1e-12) and np.all(z <= hi + 1e-12):
                val = 0.5 * z @ H @ z + g @ z
                if val < best:
                    best, xb = val, z
        np.testing.assert_allclose(x, xb, atol=1e-8)
        np.testing.assert_array_equal(side != 0, (np.abs(x - lo) < 1e-12) | (np.abs(x - hi) < 1e-12))


def test_shared_quadratic_batch_equals_per_problem_loop():
    """Problems sharing A, B, l_xx, l_ux, l_uu, V_T (zero-stride batch views) take the shared kernel;
    it equals the general kernel run problem by problem."""
    d = _derivs(N=1)
    N = 6
    g = torch.Generator().manual_seed(5)
    shared = [v.expand(N, *v.shape[1:]) for v in (d[0], d[1])]
    lx, lu = torch.randn(N, 30, 5, generator=g, dtype=D), torch.randn(N, 30, 3, generator=g, dtype=D)
    vT = torch.randn(N, 5, generator=g, dtype=D)
    quad = [v.expand(N, *v.shape[1:]) for v in (d[4], d[5], d[6], d[8])]
    mu = torch.full((N,), 1e-4, dtype=D)
    args = [shared[0], shared[1], lx, lu, quad[0], quad[1], quad[2], vT, quad[3], mu]
    assert cc._shared(_np(shared[0], quad[0]), mu.numpy())
    K, k, dV1, dV2, ok, _ = cc.riccati_backward(*_np(*args))
    assert K.shape[0] == 1 and ok.all()
    for i in range(N):
        one = [a[i : i + 1].contiguous() for a in args]
        Ki, ki, d1, d2, _, _ = cc.riccati_backward(*_np(*one))
        np.testing.assert_allclose(K[0], Ki[0], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(k[i], ki[0], rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose([dV1[i], dV2[i]], [d1[0], d2[0]], rtol=1e-10)


@pytest.mark.parametrize("bounded", [False, True])
def test_linear_closed_loop_and_rollout_equal_torch(bounded):
    g = torch.Generator().manual_seed(1)
    N, T, n, m = 3, 20, 4, 2
    A = 0.95 * torch.eye(n, dtype=D) + 0.05 * torch.randn(n, n, generator=g, dtype=D)
    B = torch.randn(n, m, generator=g, dtype=D)
    f = LinearDynamics(A, B)
    x = torch.randn(N, T + 1, n, generator=g, dtype=D)
    u = torch.randn(N, T, m, generator=g, dtype=D)
    K, k = torch.randn(N, T, m, n, generator=g, dtype=D) * 0.1, torch.randn(N, T, m, generator=g, dtype=D)
    alpha = torch.tensor([[1.0, 0.5, 0.25], [0.125, 1.0, 0.5]], dtype=D)  # (S, N)
    bounds = (torch.full((N, T, m), -0.8, dtype=D), torch.full((N, T, m), 0.8, dtype=D)) if bounded else None
    lo, hi = (None, None) if bounds is None else _np(*bounds)
    xs, us = cc.linear_closed_loop(*_np(A, B, x, u, K, k, alpha), lo, hi)
    for s in range(2):
        xr, ur = _forward(f, x, u, K, k, alpha[s], bounds)
        np.testing.assert_allclose(xs[s], xr.numpy(), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(us[s], ur.numpy(), rtol=1e-12, atol=1e-12)
    xo = cc.linear_rollout(*_np(A, B, x[:, 0], u))
    ref = [x[:, 0]]
    for t in range(T):
        ref.append(f(ref[-1], u[:, t]))
    np.testing.assert_allclose(xo, torch.stack(ref, 1).numpy(), rtol=1e-12, atol=1e-12)


def _pendulum(x, u):
    dt = 0.05
    th, om = x[..., 0], x[..., 1]
    om2 = om + dt * (-9.81 * torch.sin(th) + u[..., 0])
    return torch.stack([th + dt * om2, om2], -1)


@pytest.mark.parametrize("bounds", [None, 2.5])
def test_ilqr_compiled_equals_sequential_nonlinear(bounds):
    """Nonlinear dynamics (the compiled backward with torch rollouts): the same iterates as torch."""
    T = 40
    goal = torch.tensor([math.pi, 0.0], dtype=D)

    def run(x, u, t):
        return 0.01 * ((x - goal) ** 2).sum(-1) + 0.1 * (u**2).sum(-1)

    def term(x):
        return 10.0 * ((x - goal) ** 2).sum(-1)

    x0 = torch.tensor([[0.0, 0.0], [0.5, -0.2]], dtype=D)
    kw = dict(max_iter=60, tol=1e-10, u_lower=None if bounds is None else -bounds,
              u_upper=None if bounds is None else bounds)  # fmt: skip
    a = ilqr(_pendulum, run, term, x0, torch.zeros(2, T, 1, dtype=D), recursion="compiled", **kw)
    b = ilqr(_pendulum, run, term, x0, torch.zeros(2, T, 1, dtype=D), recursion="sequential", **kw)
    assert a.recursion == "compiled" and b.recursion == "sequential"
    assert a.iterations == b.iterations
    np.testing.assert_allclose(a.u.numpy(), b.u.numpy(), atol=1e-8)
    np.testing.assert_allclose(a.K.detach().numpy(), b.K.detach().numpy(), atol=1e-7)
    np.testing.assert_allclose(a.cost.detach().numpy(), b.cost.detach().numpy(), rtol=1e-10)
    for ha, hb in zip(a.history, b.history):
        np.testing.assert_allclose(ha["cost"].numpy(), hb["cost"].numpy(), rtol=1e-9)


def test_ilqr_compiled_float32_and_time_varying_goal():
    T, n, m = 30, 4, 2
    A = torch.eye(n) + 0.1 * torch.diag(torch.ones(n - 1), 1)
    B = torch.zeros(n, m)
    B[2:] = 0.1 * torch.eye(m)
    goals = torch.linspace(0, 1, T)[:, None] * torch.ones(n)  # (T, n): time-varying linear terms
    run = QuadraticRunningCost(torch.eye(n), 0.01 * torch.eye(m), q=-goals)
    term = QuadraticTerminalCost(10 * torch.eye(n), q=-10 * goals[-1])
    x0 = torch.zeros(n)
    a = ilqr(LinearDynamics(A, B), run, term, x0, torch.zeros(T, m), recursion="compiled", tol=1e-6)
    run64 = QuadraticRunningCost(torch.eye(n, dtype=D), 0.01 * torch.eye(m, dtype=D), q=-goals.double())
    term64 = QuadraticTerminalCost(10 * torch.eye(n, dtype=D), q=-10 * goals[-1].double())
    b = ilqr(LinearDynamics(A.double(), B.double()), run64, term64, x0.double(), torch.zeros(T, m, dtype=D),
             recursion="sequential", tol=1e-12)  # fmt: skip
    assert a.u.dtype == torch.float32 and a.converged
    np.testing.assert_allclose(a.u.numpy(), b.u.numpy(), atol=1e-3)  # float32 round-off


def test_quadratic_cost_total_equals_per_step_sum():
    g = torch.Generator().manual_seed(2)
    n, m = 4, 3
    Q = torch.randn(n, n, generator=g, dtype=D)
    Q = Q @ Q.mT
    cases = [
        (None, None, None),
        (torch.randn(5, 1, n, generator=g, dtype=D), None, torch.randn(n, m, dtype=D)),
        (torch.randn(5, 1, n, generator=g, dtype=D), torch.randn(5, 1, m, generator=g, dtype=D), None),
    ]
    for q, r, N in cases:
        c = QuadraticRunningCost(Q, torch.eye(m, dtype=D), N=N, q=q, r=r)
        x, u = torch.randn(5, 7, n, generator=g, dtype=D), torch.randn(5, 7, m, generator=g, dtype=D)
        ref = c(x, u).sum(-1)  # the per-step costs (elementwise formula)
        np.testing.assert_allclose(c.total(x, u).numpy(), ref.numpy(), rtol=1e-12)


def test_compiled_recursion_needs_numba(monkeypatch):
    monkeypatch.setattr(cc, "HAVE_NUMBA", False)
    f = LinearDynamics(torch.eye(2, dtype=D), torch.eye(2, dtype=D))
    run = QuadraticRunningCost(torch.eye(2, dtype=D), torch.eye(2, dtype=D))
    term = QuadraticTerminalCost(torch.eye(2, dtype=D))
    with pytest.raises(ValueError, match="numba"):
        ilqr(f, run, term, torch.ones(2, dtype=D), torch.zeros(5, 2, dtype=D), recursion="compiled")
    res = ilqr(f, run, term, torch.ones(2, dtype=D), torch.zeros(5, 2, dtype=D))  # auto: the torch path
    assert res.recursion == "sequential"


# ----------------------------------------------------------------------------- cold start (issue 26)
class _FakeProc:
    def __init__(self, *a, **k):
        self.done = False

    def poll(self):
        return 0 if self.done else None

    def wait(self):
        self.done = True
        return 0


def test_first_call_without_cached_kernels_runs_torch_and_compiles_in_the_background(monkeypatch):
    """No cached machine code: ``ready()`` starts the background compile and says False, so the
    ``"auto"`` recursion takes the torch path (no 30 s wait); once the compile is done it says True."""
    import torch

    from anticipatory.control import compiled
    from anticipatory.control.ilqr import ilqr

    if not compiled.HAVE_NUMBA:
        pytest.skip("numba not installed")
    started = []

    def popen(*a, **k):
        started.append(a[0])
        return _FakeProc()

    monkeypatch.setattr(compiled, "_cached_on_disk", lambda: False)
    monkeypatch.setattr(compiled.subprocess, "Popen", popen)
    monkeypatch.setattr(compiled, "_state", {"ready": False, "proc": None})
    monkeypatch.delenv("ANTICIPATORY_COMPILE", raising=False)
    assert compiled.ready() is False
    assert started and started[0][-2:] == ["-m", "anticipatory.control.compiled"]

    def f(x, u):
        return x + 0.1 * u

    def lt(x, u, t):
        return (x**2).sum(-1) + (u**2).sum(-1)

    with torch.no_grad():
        res = ilqr(f, lt, lambda x: (x**2).sum(-1), torch.ones(2, dtype=torch.float64),
                   torch.zeros(5, 2, dtype=torch.float64))  # fmt: skip
    assert res.recursion in ("sequential", "scan") and bool(res.converged)
    assert len(started) == 1  # one background compile, not one per call
    compiled._state["proc"].done = True
    assert compiled.ready() is True
    monkeypatch.setenv("ANTICIPATORY_COMPILE", "inline")
    monkeypatch.setattr(compiled, "_state", {"ready": False, "proc": None})
    assert compiled.ready() is True and len(started) == 1  # inline: compile in this process, no child
