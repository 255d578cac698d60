"""Tests of control/lqt.py against independent numpy/scipy references."""

import numpy as np
import pytest
import scipy.linalg
import torch

from anticipatory.control.dynamics import double_integrator
from anticipatory.control.lqt import (
    batch_lqt,
    block_diag_stack,
    check_psd,
    riccati_lqt,
    rollout_affine,
    solve_dare,
    stationary_lqt,
    transfer_matrices,
)

D = torch.float64


def _rand_system(g, nx=3, nu=2, T=None):
    shape = () if T is None else (T,)
    A = torch.eye(nx, dtype=D) + 0.3 * torch.randn(*shape, nx, nx, generator=g, dtype=D)
    B = torch.randn(*shape, nx, nu, generator=g, dtype=D)
    return A, B


def _rand_psd(g, n, rank=None, shift=0.0):
    rank = n if rank is None else rank
    L = torch.randn(n, rank, generator=g, dtype=D)
    return L @ L.T + shift * torch.eye(n, dtype=D)


def _np_transfer(A_list, B_list):
    """Literal products of Eq. (2.5) in numpy."""
    T = len(A_list)
    nx, nu = B_list[0].shape
    Sx = np.zeros((T * nx, nx))
    Su = np.zeros((T * nx, T * nu))
    for t in range(T):  # row block of x_{t+1}
        prod = np.eye(nx)
        for s in range(t + 1):
            prod = A_list[s] @ prod
        Sx[t * nx : (t + 1) * nx] = prod
        for s in range(t + 1):  # u_s influences x_{t+1} through A_t ... A_{s+1} B_s
            P = np.eye(nx)
            for r in range(s + 1, t + 1):
                P = A_list[r] @ P
            Su[t * nx : (t + 1) * nx, s * nu : (s + 1) * nu] = P @ B_list[s]
    return Sx, Su


def test_transfer_matrices_time_varying_and_invariant():
    g = torch.Generator().manual_seed(0)
    T = 6
    A, B = _rand_system(g, T=T)
    Sx, Su = transfer_matrices(A, B)
    Sx_np, Su_np = _np_transfer(list(A.numpy()), list(B.numpy()))
    np.testing.assert_allclose(Sx.numpy(), Sx_np, atol=1e-12)
    np.testing.assert_allclose(Su.numpy(), Su_np, atol=1e-12)
    A0, B0 = _rand_system(g)
    Sx, Su = transfer_matrices(A0, B0, horizon=T, include_initial=True)
    Sx_np, Su_np = _np_transfer([A0.numpy()] * T, [B0.numpy()] * T)
    np.testing.assert_allclose(Sx[3:].numpy(), Sx_np, atol=1e-12)
    np.testing.assert_allclose(Sx[:3].numpy(), np.eye(3))
    np.testing.assert_allclose(Su[3:].numpy(), Su_np, atol=1e-12)
    assert (Su[:3] == 0).all()


def _problem(g, T=8, nx=3, nu=2, full=True):
    A, B = _rand_system(g, nx, nu, T=T)
    x0 = torch.randn(nx, generator=g, dtype=D)
    x_d = torch.randn(T, nx, generator=g, dtype=D)
    u_d = torch.randn(T, nu, generator=g, dtype=D)
    Q = (
        _rand_psd(g, T * nx, rank=T * nx // 2)
        if full
        else block_diag_stack(torch.stack([_rand_psd(g, nx, rank=2) for _ in range(T)]))
    )
    R = (
        _rand_psd(g, T * nu, shift=0.5)
        if full
        else block_diag_stack(torch.stack([_rand_psd(g, nu, shift=0.5) for _ in range(T)]))
    )
    return A, B, x0, x_d, u_d, Q, R


def test_batch_lqt_vs_numpy_least_squares():
    g = torch.Generator().manual_seed(1)
    A, B, x0, x_d, u_d, Q, R = _problem(g, full=True)  # full Q with off-diagonal blocks
    res = batch_lqt(A, B, x0, x_d, Q, R, u_d)
    # Independent reference: the least-squares problem in u with x = Sx x0 + Su u, square roots of Q, R
    Sx, Su = _np_transfer(list(A.numpy()), list(B.numpy()))
    Lq = scipy.linalg.sqrtm(Q.numpy()).real
    Lr = scipy.linalg.cholesky(R.numpy())
    M = np.vstack([Lq @ Su, Lr])
    y = np.concatenate([Lq @ (x_d.numpy().ravel() - Sx @ x0.numpy()), Lr @ u_d.numpy().ravel()])
    u_ref = np.linalg.lstsq(M, y, rcond=None)[0]
    np.testing.assert_allclose(res.u.numpy().ravel(), u_ref, atol=1e-8)
    x = Sx @ x0.numpy() + Su @ u_ref
    np.testing.assert_allclose(res.x[1:].numpy().ravel(), x, atol=1e-8)
    e, f = x - x_d.numpy().ravel(), u_ref - u_d.numpy().ravel()
    assert res.cost.item() == pytest.approx(e @ Q.numpy() @ e + f @ R.numpy() @ f, rel=1e-9)


def _np_riccati(A, B, Q, R, xd, ud):
    T = len(A)
    P, p = Q[-1], Q[-1] @ xd[-1]
    K, k = [None] * T, [None] * T
    for t in range(T - 1, -1, -1):
        H = R[t] + B[t].T @ P @ B[t]
        K[t] = -np.linalg.solve(H, B[t].T @ P @ A[t])
        h = B[t].T @ p + R[t] @ ud[t]
        k[t] = np.linalg.solve(H, h)
        Pn = A[t].T @ P @ (A[t] + B[t] @ K[t])
        pn = A[t].T @ p + K[t].T @ h
        if t > 0:
            Pn, pn = Pn + Q[t - 1], pn + Q[t - 1] @ xd[t - 1]
        P, p = Pn, pn
    return np.array(K), np.array(k)


def test_riccati_vs_numpy_and_batch_lqt():
    g = torch.Generator().manual_seed(2)
    T, nx, nu = 10, 4, 2
    A, B = _rand_system(g, nx, nu, T=T)
    Qb = torch.stack([_rand_psd(g, nx, rank=2) for _ in range(T)])
    Rb = torch.stack([_rand_psd(g, nu, shift=0.3) for _ in range(T)])
    x_d = torch.randn(T, nx, generator=g, dtype=D)
    u_d = torch.randn(T, nu, generator=g, dtype=D)
    x0 = torch.randn(nx, generator=g, dtype=D)
    ric = riccati_lqt(A, B, Qb, Rb, x_d, u_d)
    K_np, k_np = _np_riccati(A.numpy(), B.numpy(), Qb.numpy(), Rb.numpy(), x_d.numpy(), u_d.numpy())
    np.testing.assert_allclose(ric.K.numpy(), K_np, atol=1e-9)
    np.testing.assert_allclose(ric.k.numpy(), k_np, atol=1e-9)
    x, u = ric.rollout(A, B, x0)
    bl = batch_lqt(A, B, x0, x_d, block_diag_stack(Qb), block_diag_stack(Rb), u_d)
    np.testing.assert_allclose(u.numpy(), bl.u.numpy(), atol=1e-8)
    np.testing.assert_allclose(x.numpy(), bl.x.numpy(), atol=1e-8)


def test_double_integrator_time_invariant_batched_equals_loop():
    A, B = double_integrator(2, 0.1)
    T = 12
    g = torch.Generator().manual_seed(3)
    x0 = torch.randn(5, 4, generator=g, dtype=D)
    x_d = torch.randn(5, T, 4, generator=g, dtype=D)
    Q = block_diag_stack(torch.eye(4, dtype=D).expand(T, 4, 4).clone())
    R = 1e-2 * torch.eye(T * 2, dtype=D)
    res = batch_lqt(A, B, x0, x_d, Q, R, horizon=T)
    Qb, Rb = torch.eye(4, dtype=D).expand(5, T, 4, 4), 1e-2 * torch.eye(2, dtype=D).expand(5, T, 2, 2)
    ric = riccati_lqt(A, B, Qb, Rb, x_d, horizon=T)
    x, u = rollout_affine(A, B, x0, ric.K, ric.k, horizon=T)
    for i in range(5):
        r = batch_lqt(A, B, x0[i], x_d[i], Q, R, horizon=T)
        np.testing.assert_allclose(res.u[i].numpy(), r.u.numpy(), atol=1e-12)
        np.testing.assert_allclose(u[i].numpy(), r.u.numpy(), atol=1e-8)


def test_dare_vs_scipy_and_stationary_tracker():
    g = torch.Generator().manual_seed(4)
    nx, nu = 4, 2
    A, B = _rand_system(g, nx, nu)
    Q = _rand_psd(g, nx, shift=0.1)
    R = _rand_psd(g, nu, shift=0.5)
    P = solve_dare(A, B, Q, R)
    P_ref = scipy.linalg.solve_discrete_are(A.numpy(), B.numpy(), Q.numpy(), R.numpy())
    np.testing.assert_allclose(P.numpy(), P_ref, rtol=1e-8, atol=1e-8)
    # stationary tracker == t = 0 policy of a long finite horizon (constant reference)
    x_d = torch.randn(nx, generator=g, dtype=D)
    u_d = torch.randn(nu, generator=g, dtype=D)
    st = stationary_lqt(A, B, Q, R, x_d, u_d)
    T = 200
    ric = riccati_lqt(
        A, B, Q.expand(T, nx, nx), R.expand(T, nu, nu), x_d.expand(T, nx), u_d.expand(T, nu), horizon=T
    )
    np.testing.assert_allclose(st.K.numpy(), ric.K[0].numpy(), atol=1e-8)
    np.testing.assert_allclose(st.k.numpy(), ric.k[0].numpy(), atol=1e-8)
    K_ref = -np.linalg.solve(R.numpy() + B.numpy().T @ P_ref @ B.numpy(), B.numpy().T @ P_ref @ A.numpy())
    np.testing.assert_allclose(st.K.numpy(), K_ref, atol=1e-8)


def test_gradcheck_batch_lqt_and_riccati():
    g = torch.Generator().manual_seed(5)
    T, nx, nu = 4, 2, 1
    A, B = _rand_system(g, nx, nu, T=T)
    x0 = torch.randn(nx, generator=g, dtype=D)
    x_d = torch.randn(T, nx, generator=g, dtype=D, requires_grad=True)
    Lq = (0.5 * torch.randn(T * nx, T * nx, generator=g, dtype=D)).requires_grad_()
    R = torch.eye(T * nu, dtype=D)

    def f(x_d, Lq):
        return batch_lqt(A, B, x0, x_d, Lq @ Lq.T, R, validate=False).u

    assert torch.autograd.gradcheck(f, (x_d, Lq))
    Lb = (torch.randn(T, nx, nx, generator=g, dtype=D)).requires_grad_()
    Rb = torch.eye(nu, dtype=D).expand(T, nu, nu)

    def h(x_d, Lb):
        r = riccati_lqt(A, B, Lb @ Lb.transpose(-1, -2), Rb, x_d, validate=False)
        return r.K, r.k

    assert torch.autograd.gradcheck(h, (x_d, Lb))
    Aq, Bq = _rand_system(g, nx, nu)
    Qs = torch.eye(nx, dtype=D, requires_grad=True)
    assert torch.autograd.gradcheck(
        lambda Q: solve_dare(
            Aq, Bq, Q @ Q.T + 0.1 * torch.eye(nx, dtype=D), torch.eye(nu, dtype=D), validate=False
        ),
        (Qs,),
    )


def test_bad_input():
    A, B = double_integrator(1, 0.1)
    T = 3
    Q = torch.eye(T * 2, dtype=D)
    R = torch.eye(T, dtype=D)
    x0 = torch.zeros(2, dtype=D)
    x_d = torch.zeros(T, 2, dtype=D)
    with pytest.raises(ValueError, match="A must be square"):
        batch_lqt(torch.zeros(2, 3, dtype=D), B, x0, x_d, Q, R, horizon=T)
    with pytest.raises(ValueError, match="B must have shape"):
        batch_lqt(A, torch.zeros(3, 1, dtype=D), x0, x_d, Q, R, horizon=T)
    with pytest.raises(ValueError, match="Q must have shape"):
        batch_lqt(A, B, x0, x_d, torch.eye(5, dtype=D), R, horizon=T)
    with pytest.raises(ValueError, match="R must have shape"):
        batch_lqt(A, B, x0, x_d, Q, torch.eye(2, dtype=D), horizon=T)
    Qbad = Q.clone()
    Qbad[0, 0] = -1.0
    with pytest.raises(ValueError, match="Q must be symmetric positive semidefinite"):
        batch_lqt(A, B, x0, x_d, Qbad, R, horizon=T)
    with pytest.raises(ValueError, match="R must be symmetric positive definite"):
        batch_lqt(A, B, x0, x_d, Q, 0 * R, horizon=T)
    with pytest.raises(ValueError, match="Q must be symmetric"):
        check_psd("Q", torch.tensor([[1.0, 2.0], [0.0, 1.0]], dtype=D))
    with pytest.raises(ValueError, match="time-varying"):
        batch_lqt(A, B, x0, x_d, Q, R)
    with pytest.raises(ValueError, match="Q must have shape"):
        riccati_lqt(
            A,
            B,
            torch.eye(2, dtype=D).expand(T + 1, 2, 2),
            torch.eye(1, dtype=D).expand(T, 1, 1),
            x_d,
            horizon=T,
        )
    with pytest.raises(ValueError, match="x_d contains NaN"):
        batch_lqt(A, B, x0, torch.full((T, 2), float("nan"), dtype=D), Q, R, horizon=T)
    with pytest.raises(TypeError, match="x0 must be a torch.Tensor"):
        batch_lqt(A, B, [0.0, 0.0], x_d, Q, R, horizon=T)
