"""Parallel-in-time recursions (control/scan.py) and the box QP (control/boxqp.py) against
sequential loops written here in numpy, cvxpy, and the sequential passes of control/ilqr.py."""

import cvxpy as cp
import numpy as np
import pytest
import torch

from anticipatory.control.backward_pass import sequential_backward as _sequential_backward
from anticipatory.control.boxqp import box_qp
from anticipatory.control.ilqr import _scan_backward, _scan_box_backward
from anticipatory.control.scan import affine_recursion, associative_scan, lqr_backward, use_scan

D = torch.float64


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


@pytest.mark.parametrize("T", [1, 2, 3, 7, 16, 65])
def test_affine_recursion_matches_loop(T):
    g = _gen(T)
    M = 0.4 * torch.randn(2, T, 3, 3, generator=g, dtype=D)
    c = torch.randn(2, T, 3, generator=g, dtype=D)
    x0 = torch.randn(2, 3, generator=g, dtype=D)
    Mn, cn, xn = M.numpy(), c.numpy(), x0.numpy()
    fwd, x = [], xn
    for t in range(T):
        x = np.einsum("bij,bj->bi", Mn[:, t], x) + cn[:, t]
        fwd.append(x)
    np.testing.assert_allclose(affine_recursion(M, c, x0).numpy(), np.stack(fwd, 1), atol=1e-12, rtol=0)
    rev, lam = [], xn
    for t in range(T - 1, -1, -1):
        lam = cn[:, t] + np.einsum("bij,bj->bi", Mn[:, t], lam)
        rev.append(lam)
    np.testing.assert_allclose(affine_recursion(M, c, x0, reverse=True).numpy(), np.stack(rev[::-1], 1), atol=1e-12)
    # no initial state = zero initial state; broadcast of a constant M
    np.testing.assert_allclose(affine_recursion(M[0, 0], c).numpy(),
                               affine_recursion(M[0, 0].expand(2, T, 3, 3), c, torch.zeros(2, 3, dtype=D)).numpy(),
                               atol=1e-14)  # fmt: skip


def test_associative_scan_prefix_sums():
    x = torch.arange(1.0, 12.0, dtype=D).reshape(1, 11, 1)
    (out,) = associative_scan(lambda a, b: (a[0] + b[0],), (x,), (-2,))
    np.testing.assert_array_equal(out[0, :, 0].numpy(), np.cumsum(np.arange(1.0, 12.0)))


def test_affine_recursion_gradcheck():
    g = _gen(3)
    M = (0.5 * torch.randn(5, 2, 2, generator=g, dtype=D)).requires_grad_()
    c = torch.randn(5, 2, generator=g, dtype=D, requires_grad=True)
    x0 = torch.randn(2, generator=g, dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(lambda M, c, x0: affine_recursion(M, c, x0), (M, c, x0))


def _random_lq(T, n, m, N=2, seed=0):
    g = _gen(seed)
    A = torch.eye(n, dtype=D) + 0.2 * torch.randn(N, T, n, n, generator=g, dtype=D)
    B = torch.randn(N, T, n, m, generator=g, dtype=D)
    W = torch.randn(N, T, n + m, n + m, generator=g, dtype=D)
    H = W @ W.mT / (n + m) + 0.2 * torch.eye(n + m, dtype=D)  # jointly convex stage costs
    lx = torch.randn(N, T, n, generator=g, dtype=D)
    lu = torch.randn(N, T, m, generator=g, dtype=D)
    Wt = torch.randn(N, n, n, generator=g, dtype=D)
    VT = Wt @ Wt.mT / n + torch.eye(n, dtype=D)
    vT = torch.randn(N, n, generator=g, dtype=D)
    return A, B, lx, lu, H[..., :n, :n], H[..., n:, :n], H[..., n:, n:], vT, VT


def _numpy_riccati(A, B, lxx, lux, luu, lx, lu, VT, vT, c=None):
    """Textbook sequential Riccati recursion with cross terms and drift, one problem, numpy."""
    A, B, lxx, lux, luu, lx, lu, VT, vT = (np.asarray(v) for v in (A, B, lxx, lux, luu, lx, lu, VT, vT))
    T, n = A.shape[0], A.shape[1]
    c = np.zeros((T, n)) if c is None else np.asarray(c)
    S, s = [VT], [vT]
    for t in range(T - 1, -1, -1):
        P, p = S[-1], s[-1]
        p_c = p + P @ c[t]  # gradient of V_{t+1} at the drift
        Qxx = lxx[t] + A[t].T @ P @ A[t]
        Qux = lux[t] + B[t].T @ P @ A[t]
        Quu = luu[t] + B[t].T @ P @ B[t]
        Qx, Qu = lx[t] + A[t].T @ p_c, lu[t] + B[t].T @ p_c
        K, k = -np.linalg.solve(Quu, Qux), -np.linalg.solve(Quu, Qu)
        S.append(Qxx + Qux.T @ K)
        s.append(Qx + Qux.T @ k)
    return np.stack(S[::-1]), np.stack(s[::-1])


@pytest.mark.parametrize("T", [1, 2, 5, 33])
def test_lqr_backward_matches_numpy_riccati(T):
    A, B, lx, lu, lxx, lux, luu, vT, VT = _random_lq(T, 4, 2, seed=T)
    c = torch.randn(2, T, 4, generator=_gen(9), dtype=D)
    S, s = lqr_backward(A, B, lxx, lux, luu, lx, lu, VT, vT, c=c)
    for i in range(2):
        S_ref, s_ref = _numpy_riccati(A[i], B[i], lxx[i], lux[i], luu[i], lx[i], lu[i], VT[i], vT[i], c[i])
        np.testing.assert_allclose(S[i].numpy(), S_ref, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(s[i].numpy(), s_ref, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("T", [3, 40])
def test_scan_backward_equals_sequential_pass(T):
    A, B, lx, lu, lxx, lux, luu, vT, VT = _random_lq(T, 4, 3, seed=T + 1)
    mu = torch.zeros(2, dtype=D)
    K_s, k_s, Qu_s, Quu_s, ok, _ = _sequential_backward(A, B, lx, lu, lxx, lux, luu, vT, VT, mu)
    K_p, k_p, Qu_p, Quu_p, _ = _scan_backward(A, B, lx, lu, lxx, lux, luu, vT, VT)
    assert ok.all()
    for a, b in ((K_p, K_s), (k_p, k_s), (Qu_p, Qu_s), (Quu_p, Quu_s)):
        np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-10, atol=1e-10)


def test_scan_box_backward_equals_sequential_box_pass():
    T, n, m = 30, 4, 3
    A, B, lx, lu, lxx, lux, luu, vT, VT = _random_lq(T, n, m, seed=5)
    lu = 5 * lu  # large gradients: many clamped controls
    lo = -0.5 * torch.ones(2, T, m, dtype=D)
    hi = 0.3 * torch.ones(2, T, m, dtype=D)
    mu = torch.zeros(2, dtype=D)
    K_s, k_s, Qu_s, Quu_s, ok, side_s = _sequential_backward(A, B, lx, lu, lxx, lux, luu, vT, VT, mu, lo, hi)
    assert (side_s != 0).float().mean() > 0.2  # the test exercises the bounds
    for finish in (2, T + 1):  # sequential finish after 2 rounds / scans only
        out = _scan_box_backward(A, B, lx, lu, lxx, lux, luu, vT, VT, lo, hi, None, max_rounds=T + 1,
                                 rounds_before_finish=finish)  # fmt: skip
        assert out is not None
        K_p, k_p, Qu_p, Quu_p, side_p = out
        assert torch.equal(side_s, side_p)
        for a, b in ((K_p, K_s), (k_p, k_s), (Qu_p, Qu_s), (Quu_p, Quu_s)):
            np.testing.assert_allclose(a.numpy(), b.numpy(), rtol=1e-9, atol=1e-9)


def test_box_qp_matches_cvxpy():
    g = _gen(11)
    W = torch.randn(20, 5, 5, generator=g, dtype=D)
    H = W @ W.mT + 0.1 * torch.eye(5, dtype=D)
    q = 3 * torch.randn(20, 5, generator=g, dtype=D)
    lo = -torch.rand(20, 5, generator=g, dtype=D)
    hi = torch.rand(20, 5, generator=g, dtype=D)
    x, side, done = box_qp(H, q, lo, hi)
    assert done
    for i in range(20):
        z = cp.Variable(5)
        prob = cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, cp.psd_wrap(H[i].numpy())) + q[i].numpy() @ z),
                          [z >= lo[i].numpy(), z <= hi[i].numpy()])  # fmt: skip
        prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
        np.testing.assert_allclose(x[i].numpy(), z.value, atol=1e-6)
    at_lo, at_hi = side == -1, side == 1
    assert torch.equal(x[at_lo], lo[at_lo]) and torch.equal(x[at_hi], hi[at_hi])


def test_use_scan_choice():
    cpu = torch.device("cpu")
    assert not use_scan(10, cpu) and use_scan(100000, cpu)
    assert use_scan(2, cpu, "scan") and not use_scan(10**6, cpu, "sequential")
    with pytest.raises(ValueError, match="recursion"):
        use_scan(10, cpu, "parallel")
