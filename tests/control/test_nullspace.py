"""Tests of the control/nullspace/ package against independent numpy/scipy references."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
import torch

from anticipatory.control.nullspace import (
    bilevel_hierarchical_ilqr,
    hierarchical_ik,
    nullspace,
    nullspace_lqt,
    nullspace_sls,
    pinv,
    task_priority_step,
)

DT = torch.float64


def _rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def _t(a) -> torch.Tensor:
    return torch.as_tensor(np.asarray(a), dtype=DT)


# The references decide ranks with an explicit threshold far above round-off (1e-16..1e-14 on any
# BLAS) and far below the test problems' genuine singular values: numpy's default rcond
# (max(m, n) eps, relative) inverts round-off singular values of products (issue 24).
RC = 1e-10


def _np_pinv(A):
    return np.linalg.pinv(A, rcond=RC)


def _low_rank(rng, m, n, r):
    return rng.standard_normal((m, r)) @ rng.standard_normal((r, n))


# ---------------------------------------------------------------------------------------------
# independent numpy references
# ---------------------------------------------------------------------------------------------


def np_double_integrator(dim, dt):
    A = np.block([[np.eye(dim), dt * np.eye(dim)], [np.zeros((dim, dim)), np.eye(dim)]])
    B = np.vstack([0.5 * dt**2 * np.eye(dim), dt * np.eye(dim)])
    return A, B


def np_lqt_transfer(A, B, T):
    """Eq. (2.5): x = [x_1..x_T] = Sx x0 + Su [u_0..u_{T-1}] by explicit matrix powers."""
    nx, nu = B.shape
    Sx = np.vstack([np.linalg.matrix_power(A, t + 1) for t in range(T)])
    Su = np.zeros((T * nx, T * nu))
    for t in range(T):
        for j in range(t + 1):
            Su[t * nx : (t + 1) * nx, j * nu : (j + 1) * nu] = np.linalg.matrix_power(A, t - j) @ B
    return Sx, Su


def np_sls_transfer(A, B, T):
    """Eq. (4.4) with x = [x_0..x_{T-1}], w = [x_0, w_0, ...]: Sx = (I - Z A)^-1, Su = Sx Z B."""
    nx, nu = B.shape
    Z = np.kron(np.eye(T, k=-1), np.eye(nx))
    Ad = np.kron(np.eye(T), A)
    Bd = np.kron(np.eye(T), B)
    Sx = np.linalg.inv(np.eye(T * nx) - Z @ Ad)
    return Sx, Sx @ Z @ Bd


def np_kkt_level(H, g, C, d):
    """argmin ½uᵀHu - gᵀu s.t. C u = d by the KKT system (lstsq handles a rank-deficient C)."""
    M = H.shape[0]
    K = np.block([[H, C.T], [C, np.zeros((C.shape[0], C.shape[0]))]])
    sol = np.linalg.lstsq(K, np.concatenate([g, d]), rcond=RC)[0]
    return sol[:M]


def np_task_priority(Js, dxs):
    """Lexicographic least squares with an explicit orthonormal nullspace basis (scipy)."""
    n = Js[0].shape[1]
    Z = np.eye(n)
    q = np.zeros(n)
    for J, dx in zip(Js, dxs):
        A = J @ Z
        if A.shape[1] == 0:
            break
        y = np.linalg.lstsq(A, dx - J @ q, rcond=RC)[0]
        q = q + Z @ y
        Z = Z @ scipy.linalg.null_space(A, rcond=RC)
    return q


def _psd_sqrt(Q):
    ev, V = np.linalg.eigh(Q)
    return V @ np.diag(np.sqrt(np.clip(ev, 0, None))) @ V.T


def planar_fk_np(q, lengths):
    c = np.cumsum(q)
    return np.array([np.sum(lengths * np.cos(c)), np.sum(lengths * np.sin(c))])


def planar_fk_torch(q, lengths):
    c = torch.cumsum(q, dim=-1)
    return torch.stack([(lengths * torch.cos(c)).sum(-1), (lengths * torch.sin(c)).sum(-1)], dim=-1)


# ---------------------------------------------------------------------------------------------
# pseudoinverse and nullspace (A.2)
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shape_rank", [((3, 7), 3), ((7, 3), 3), ((6, 6), 4), ((4, 9), 2)])
def test_pinv_matches_numpy_and_moore_penrose(shape_rank):
    (m, n), r = shape_rank
    rng = _rng(1)
    J = _low_rank(rng, m, n, r)
    X = pinv(_t(J)).numpy()
    np.testing.assert_allclose(X, _np_pinv(J), atol=1e-10)
    # the four Moore–Penrose conditions
    np.testing.assert_allclose(J @ X @ J, J, atol=1e-10)
    np.testing.assert_allclose(X @ J @ X, X, atol=1e-10)
    np.testing.assert_allclose((J @ X).T, J @ X, atol=1e-10)
    np.testing.assert_allclose((X @ J).T, X @ J, atol=1e-10)
    # (A.9): (JᵀJ)^† Jᵀ = J^†
    np.testing.assert_allclose(pinv(_t(J.T @ J)).numpy() @ J.T, X, atol=1e-8)


def test_damped_pinv_matches_eq_5_8_and_limit():
    rng = _rng(2)
    J = rng.standard_normal((3, 5))
    lam = 0.3
    ref1 = J.T @ np.linalg.solve(J @ J.T + lam * np.eye(3), np.eye(3))
    ref2 = np.linalg.solve(J.T @ J + lam * np.eye(5), J.T)
    X = pinv(_t(J), damping=lam).numpy()
    np.testing.assert_allclose(X, ref1, atol=1e-12)
    np.testing.assert_allclose(X, ref2, atol=1e-12)
    # damping limit: λ → 0 recovers the Moore–Penrose inverse
    errs = [np.abs(pinv(_t(J), damping=lam_).numpy() - _np_pinv(J)).max() for lam_ in (1e-2, 1e-4, 1e-6)]
    assert errs[0] > errs[1] > errs[2] and errs[2] < 1e-5
    # damped nullspace (A.8) from a numpy SVD
    U, S, Vt = np.linalg.svd(J)
    V1, V2 = Vt[:3].T, Vt[3:].T
    Sd = S / (S**2 + lam)
    N_ref = V2 @ V2.T + V1 @ np.diag(1 - Sd * S) @ V1.T
    np.testing.assert_allclose(nullspace(_t(J), damping=lam).numpy(), N_ref, atol=1e-12)
    # full column rank (r = n): the undamped nullspace is 0, the damped one is the error term
    Jt = J.T  # (5, 3), rank 3 = n
    assert np.abs(nullspace(_t(Jt)).numpy()).max() < 1e-12
    assert np.abs(nullspace(_t(Jt), damping=lam).numpy()).max() > 1e-3


def test_nullspace_properties_A22():
    rng = _rng(3)
    J = _low_rank(rng, 4, 7, 3)
    N = nullspace(_t(J)).numpy()
    Z = scipy.linalg.null_space(J, rcond=RC)
    np.testing.assert_allclose(N, Z @ Z.T, atol=1e-10)  # (A.6) N = V2 V2ᵀ
    np.testing.assert_allclose(J @ N, 0, atol=1e-10)
    np.testing.assert_allclose(N @ N, N, atol=1e-10)  # 1. idempotent
    np.testing.assert_allclose(N, N.T, atol=1e-12)  # symmetric
    # numpy's pinv with an explicit threshold: N's zero eigenvalues are round-off (1e-16..1e-15 on
    # different BLAS builds), numpy's default rcond (max(m, n) eps) would invert them
    np.testing.assert_allclose(np.linalg.pinv(N, rcond=RC), N, atol=1e-8)  # N = N^†
    ev = np.linalg.eigvalsh(N)  # 2. eigenvalues in {0, 1}
    assert np.all(np.minimum(np.abs(ev), np.abs(ev - 1)) < 1e-10)
    assert np.sum(ev > 0.5) == 7 - 3
    B = rng.standard_normal((5, 7))
    np.testing.assert_allclose(N @ np.linalg.pinv(B @ N, rcond=RC), np.linalg.pinv(B @ N, rcond=RC), atol=1e-8)  # 3.
    B2 = rng.standard_normal((7, 5))
    np.testing.assert_allclose(np.linalg.pinv(N @ B2, rcond=RC) @ N, np.linalg.pinv(N @ B2, rcond=RC), atol=1e-8)
    np.testing.assert_allclose(nullspace(_t(J.T @ J)).numpy(), N, atol=1e-8)  # 4. N(A) = N(AᵀA)


def test_pinv_batched_equals_loop():
    rng = _rng(4)
    J = np.stack([np.stack([_low_rank(rng, 3, 5, r) for r in (1, 2, 3)]) for _ in range(2)])  # (2,3,3,5)
    X = pinv(_t(J))
    N = nullspace(_t(J), damping=0.1)
    for a in range(2):
        for b in range(3):
            np.testing.assert_allclose(X[a, b].numpy(), _np_pinv(J[a, b]), atol=1e-10)
            np.testing.assert_allclose(N[a, b], nullspace(_t(J[a, b]), damping=0.1), atol=1e-12)


def test_pinv_gradcheck():
    g = torch.Generator().manual_seed(0)
    for m, n in ((3, 5), (5, 3)):
        J = torch.randn(m, n, dtype=DT, generator=g, requires_grad=True)
        assert torch.autograd.gradcheck(lambda A: pinv(A), (J,))
        assert torch.autograd.gradcheck(lambda A: pinv(A, damping=0.2), (J,))
        assert torch.autograd.gradcheck(lambda A: nullspace(A), (J,))
    # rank-deficient with constant rank (J = A B, rank 2): torch's own SVD backward is undefined here
    A = torch.randn(4, 2, dtype=DT, generator=g, requires_grad=True)
    B = torch.randn(2, 6, dtype=DT, generator=g, requires_grad=True)
    assert torch.autograd.gradcheck(lambda a, b: pinv(a @ b), (A, B))
    assert torch.autograd.gradcheck(lambda a, b: nullspace(a @ b), (A, B))
    assert torch.autograd.gradgradcheck(lambda a, b: pinv(a @ b, damping=0.1), (A, B))


def test_pinv_bad_input():
    with pytest.raises(ValueError, match="J must have at least 2"):
        pinv(torch.ones(3, dtype=DT))
    with pytest.raises(ValueError, match="J contains NaN or Inf"):
        pinv(torch.full((2, 2), float("nan"), dtype=DT))
    with pytest.raises(ValueError, match="damping"):
        pinv(torch.ones(2, 2, dtype=DT), damping=-1.0)
    with pytest.raises(TypeError, match="torch.Tensor"):
        nullspace(np.ones((2, 2)))


# ---------------------------------------------------------------------------------------------
# task-priority inverse kinematics (5.5–5.7)
# ---------------------------------------------------------------------------------------------


def test_task_priority_step_matches_numpy_hierarchy():
    rng = _rng(5)
    n = 7
    # three tasks, the third partly in conflict with the first two (2 + 3 + 3 > 7)
    Js = [rng.standard_normal((2, n)), rng.standard_normal((3, n)), rng.standard_normal((3, n))]
    dxs = [rng.standard_normal(2), rng.standard_normal(3), rng.standard_normal(3)]
    step = task_priority_step([_t(J) for J in Js], [_t(d) for d in dxs])
    ref = np_task_priority(Js, dxs)
    np.testing.assert_allclose(step.dq.numpy(), ref, atol=1e-9)
    # K = 2 is Eq. (5.5), written out in numpy
    J1, J2, d1, d2 = Js[0], Js[1], dxs[0], dxs[1]
    N1 = np.eye(n) - _np_pinv(J1) @ J1
    dq55 = _np_pinv(J1) @ d1 + _np_pinv(J2 @ N1) @ (d2 - J2 @ _np_pinv(J1) @ d1)
    np.testing.assert_allclose(step.dq_levels[1].numpy(), dq55, atol=1e-9)
    # primary task exactly achieved, augmented nullspace = nullspace of the stacked Jacobian
    np.testing.assert_allclose(J1 @ step.dq.numpy(), d1, atol=1e-9)
    JA = np.vstack(Js[:2])
    NA = np.eye(n) - _np_pinv(JA) @ JA
    step2 = task_priority_step([_t(J) for J in Js[:2]], [_t(d) for d in dxs[:2]])
    np.testing.assert_allclose(step2.N.numpy(), NA, atol=1e-9)


def test_task_priority_batched_and_gradcheck():
    g = torch.Generator().manual_seed(1)
    J1 = torch.randn(3, 2, 5, dtype=DT, generator=g, requires_grad=True)
    J2 = torch.randn(3, 2, 5, dtype=DT, generator=g, requires_grad=True)
    e1 = torch.randn(3, 2, dtype=DT, generator=g, requires_grad=True)
    e2 = torch.randn(3, 2, dtype=DT, generator=g, requires_grad=True)
    dq = task_priority_step([J1, J2], [e1, e2]).dq
    for b in range(3):
        np.testing.assert_allclose(dq[b].detach(), task_priority_step([J1[b], J2[b]], [e1[b], e2[b]]).dq.detach())
    assert torch.autograd.gradcheck(
        lambda a, b, c, d: task_priority_step([a, b], [c, d], damping=1e-3).dq, (J1[0], J2[0], e1[0], e2[0])
    )
    assert torch.autograd.gradcheck(lambda a, b, c, d: task_priority_step([a, b], [c, d]).dq, (J1, J2, e1, e2))


def test_hierarchical_ik_planar_arm_vs_scipy_slsqp():
    lengths_np = np.array([1.0, 0.8, 0.6, 0.4])
    lengths = _t(lengths_np)
    x1 = np.array([1.2, 1.1])  # primary: end-effector position
    q_ref = np.array([0.3, 0.3, 1.2, -0.5])  # secondary: joint posture (conflicts with the primary)
    q0 = np.array([0.1, 0.4, 0.3, 0.2])
    res = hierarchical_ik(
        [lambda q: planar_fk_torch(q, lengths), lambda q: q],
        [_t(x1), _t(q_ref)],
        _t(q0),
        max_iter=200,
    )
    assert bool(res.converged)
    assert float(res.errors[0]) < 1e-9
    ref = scipy.optimize.minimize(
        lambda q: np.sum((q - q_ref) ** 2),
        q0,
        method="SLSQP",
        constraints=[{"type": "eq", "fun": lambda q: planar_fk_np(q, lengths_np) - x1}],
        options={"ftol": 1e-14, "maxiter": 500},
    )
    assert ref.success
    np.testing.assert_allclose(res.q.numpy(), ref.x, atol=1e-6)
    # batched IK equals the per-sample runs, with a merit history that never increases
    Q0 = _t(np.stack([q0, q0 + 0.2, q0 - 0.1]))
    resb = hierarchical_ik([lambda q: planar_fk_torch(q, lengths), lambda q: q], [_t(x1), _t(q_ref)], Q0, max_iter=200)
    for b in range(3):
        rb = hierarchical_ik(
            [lambda q: planar_fk_torch(q, lengths), lambda q: q], [_t(x1), _t(q_ref)], Q0[b], max_iter=200
        )
        np.testing.assert_allclose(resb.q[b].numpy(), rb.q.numpy(), atol=1e-8)
    assert float(resb.errors[0].max()) < 1e-9


def test_hierarchical_ik_bad_input():
    with pytest.raises(ValueError, match="equal length"):
        hierarchical_ik([lambda q: q], [], torch.zeros(2, dtype=DT))
    with pytest.raises(ValueError, match="rho0"):
        hierarchical_ik([lambda q: q], [torch.zeros(2, dtype=DT)], torch.zeros(2, dtype=DT), rho0=0.0)
    with pytest.raises(ValueError, match="errors\\[0\\] must have shape"):
        task_priority_step([torch.ones(2, 3, dtype=DT)], [torch.ones(3, dtype=DT)])
    with pytest.raises(ValueError, match="jacobians\\[1\\]"):
        task_priority_step(
            [torch.ones(2, 3, dtype=DT), torch.ones(2, 4, dtype=DT)],
            [torch.ones(2, dtype=DT), torch.ones(2, dtype=DT)],
        )


# ---------------------------------------------------------------------------------------------
# nullspace LQT (5.10–5.13)
# ---------------------------------------------------------------------------------------------


def _lqt_problem(T=12, seed=6):
    rng = _rng(seed)
    A, B = np_double_integrator(2, 0.1)
    Sx, Su = np_lqt_transfer(A, B, T)
    nx = 4
    x0 = rng.standard_normal(nx)
    N = T * nx

    def sparse_Q(times, W):
        Q = np.zeros((N, N))
        for t in times:
            Q[t * nx : (t + 1) * nx, t * nx : (t + 1) * nx] = W
        return Q

    # primary: a line task at T/2 (rank-1 position precision) and the goal (position + velocity)
    d = np.array([np.cos(0.3), np.sin(0.3)])
    Wline = np.zeros((4, 4))
    Wline[:2, :2] = 1e2 * np.outer([-d[1], d[0]], [-d[1], d[0]])
    Q1 = sparse_Q([T // 2 - 1], Wline) + sparse_Q([T - 1], 1e2 * np.eye(4))
    mu1 = np.zeros(N)
    mu1[(T - 1) * nx : (T - 1) * nx + 2] = [1.0, 0.5]
    Wp = np.zeros((4, 4))
    Wp[:2, :2] = 1e2 * np.eye(2)
    Q2 = sparse_Q([T // 2 - 1], Wp)
    mu2 = rng.standard_normal(N)
    Q3 = sparse_Q([T // 2], Wp)
    mu3 = rng.standard_normal(N)
    Q4 = sparse_Q([T // 2], Wp)  # conflicts with task 3 (same time step, same dimensions)
    mu4 = rng.standard_normal(N)
    R = 1e-2 * np.eye(Su.shape[1])
    return Sx, Su, x0, [Q1, Q2, Q3, Q4], [mu1, mu2, mu3, mu4], R


def _np_hierarchy(Sx, Su, x0, Qs, mus, R):
    xf = Sx @ x0
    H = Su.T @ Qs[0] @ Su + R
    u = np.linalg.solve(H, Su.T @ Qs[0] @ (mus[0] - xf))
    C = np.zeros((0, Su.shape[1]))
    out = [u]
    for k in range(1, len(Qs)):
        C = np.vstack([C, Qs[k - 1] @ Su])
        d = C @ u  # keep every higher-priority weighted state unchanged
        u = np_kkt_level(Su.T @ Qs[k] @ Su + R, Su.T @ Qs[k] @ (mus[k] - xf), C, d)
        out.append(u)
    return out


def test_nullspace_lqt_vs_numpy_hierarchy_and_primary_cost():
    Sx, Su, x0, Qs, mus, R = _lqt_problem()
    res = nullspace_lqt(_t(Sx), _t(Su), _t(x0), [_t(Q) for Q in Qs], [_t(m) for m in mus], _t(R))
    ref = _np_hierarchy(Sx, Su, x0, Qs, mus, R)
    for k in range(4):
        np.testing.assert_allclose(res.u_levels[k].numpy(), ref[k], atol=1e-8)
    # Definition 1: the primary state cost is unchanged (to 1e-8) by the lower levels
    c1 = [float((x - _t(mus[0])) @ _t(Qs[0]) @ (x - _t(mus[0]))) for x in res.x_levels]
    assert max(abs(c - c1[0]) for c in c1) < 1e-8
    c2 = [float((x - _t(mus[1])) @ _t(Qs[1]) @ (x - _t(mus[1]))) for x in res.x_levels[1:]]
    assert max(abs(c - c2[0]) for c in c2) < 1e-8
    # the secondary task did improve, and task 4 (in conflict with task 3) changes nothing
    assert float(res.state_costs[1]) < float(
        (res.x_levels[0] - _t(mus[1])) @ _t(Qs[1]) @ (res.x_levels[0] - _t(mus[1]))
    )
    np.testing.assert_allclose(res.u_levels[3].numpy(), res.u_levels[2].numpy(), atol=1e-8)
    # (5.12) and (5.13) agree
    N = res.nullspaces[0].numpy()
    H2 = Su.T @ Qs[1] @ Su + R
    g2 = Su.T @ Qs[1] @ (mus[1] - res.x_levels[0].numpy()) - R @ res.u_levels[0].numpy()
    np.testing.assert_allclose(N @ _np_pinv(N @ H2 @ N) @ N @ g2, _np_pinv(N @ H2 @ N) @ g2, atol=1e-8)


def test_nullspace_lqt_level1_is_batch_lqt_and_uses_lqt_transfer_matrices():
    from anticipatory.control.dynamics import double_integrator
    from anticipatory.control.lqt import batch_lqt, transfer_matrices

    Sx, Su, x0, Qs, mus, R = _lqt_problem(T=10, seed=13)
    A, B = double_integrator(2, 0.1)
    Sx_t, Su_t = transfer_matrices(A, B, horizon=10)
    np.testing.assert_allclose(Sx_t.numpy(), Sx, atol=1e-12)
    np.testing.assert_allclose(Su_t.numpy(), Su, atol=1e-12)
    res = nullspace_lqt(Sx_t, Su_t, _t(x0), [_t(Qs[0]), _t(Qs[1])], [_t(mus[0]), _t(mus[1])], _t(R))
    ref = batch_lqt(A, B, _t(x0), _t(mus[0]).reshape(10, 4), _t(Qs[0]), _t(R), horizon=10)
    np.testing.assert_allclose(res.u_levels[0].numpy(), ref.u.reshape(-1).numpy(), atol=1e-9)


def test_nullspace_lqt_batched_and_gradcheck():
    Sx, Su, x0, Qs, mus, R = _lqt_problem(T=6, seed=7)
    rng = _rng(8)
    mu2b = _t(np.stack([mus[1], rng.standard_normal(mus[1].shape)]))
    x0b = _t(np.stack([x0, x0 + 1.0]))
    res = nullspace_lqt(_t(Sx), _t(Su), x0b, [_t(Qs[0]), _t(Qs[1])], [_t(mus[0]), mu2b], _t(R))
    for b in range(2):
        r = nullspace_lqt(_t(Sx), _t(Su), x0b[b], [_t(Qs[0]), _t(Qs[1])], [_t(mus[0]), mu2b[b]], _t(R))
        np.testing.assert_allclose(res.u[b].numpy(), r.u.numpy(), atol=1e-10)
    Q1, Q2 = _t(Qs[0]), _t(Qs[1])
    idx = Q2.nonzero(as_tuple=True)
    vals = Q2[idx].clone().requires_grad_(True)
    mu1 = _t(mus[0]).requires_grad_(True)
    mu2 = _t(mus[1]).requires_grad_(True)

    def f(m1, m2, v):
        Q = torch.zeros_like(Q2).index_put(idx, v)
        return nullspace_lqt(_t(Sx), _t(Su), _t(x0), [Q1, Q], [m1, m2], _t(R)).u

    assert torch.autograd.gradcheck(f, (mu1, mu2, vals))


def test_nullspace_lqt_bad_input():
    Sx, Su, x0, Qs, mus, R = _lqt_problem(T=4)
    args = (_t(Sx), _t(Su), _t(x0))
    with pytest.raises(ValueError, match="Qs\\[0\\] must be symmetric positive semidefinite"):
        nullspace_lqt(*args, [_t(-Qs[0] - np.eye(16))], [_t(mus[0])], _t(R))
    with pytest.raises(ValueError, match="positive definite"):
        nullspace_lqt(*args, [_t(Qs[0])], [_t(mus[0])], _t(np.zeros_like(R)))
    with pytest.raises(ValueError, match="Qs\\[0\\] must have shape"):
        nullspace_lqt(*args, [_t(Qs[0][:4, :4])], [_t(mus[0])], _t(R))
    with pytest.raises(ValueError, match="equal length"):
        nullspace_lqt(*args, [_t(Qs[0])], [], _t(R))
    with pytest.raises(ValueError, match="x0 must have last dimension"):
        nullspace_lqt(_t(Sx), _t(Su), _t(x0[:2]), [_t(Qs[0])], [_t(mus[0])], _t(R))


# ---------------------------------------------------------------------------------------------
# nullspace SLS (5.14–5.17)
# ---------------------------------------------------------------------------------------------


def _sls_problem(T=8, seed=9):
    rng = _rng(seed)
    A, B = np_double_integrator(2, 0.1)
    Sx, Su = np_sls_transfer(A, B, T)
    nx, N = 4, T * 4
    Q1 = np.zeros((N, N))
    Q1[-4:, -4:] = 1e2 * np.eye(4)  # goal (position + velocity) at the last step
    i, j = 2 * nx, 5 * nx  # time correlation p_2 = p_5 (4.13)
    for a in range(2):
        Q1[i + a, i + a] += 10.0
        Q1[j + a, j + a] += 10.0
        Q1[i + a, j + a] -= 10.0
        Q1[j + a, i + a] -= 10.0
    mu1 = np.zeros(N)
    mu1[-4:-2] = [1.0, -0.5]
    Q2 = np.zeros((N, N))
    Q2[3 * nx : 3 * nx + 2, 3 * nx : 3 * nx + 2] = 1e2 * np.eye(2)  # secondary viapoint at t = 3
    mu2 = rng.standard_normal(N)
    R = 1e-2 * np.eye(Su.shape[1])
    return A, B, Sx, Su, Q1, mu1, Q2, mu2, R


def test_nullspace_sls_against_numpy_and_primary_cost():
    A, B, Sx, Su, Q1, mu1, Q2, mu2, R = _sls_problem()
    nx, nu, T = 4, 2, 8
    res = nullspace_sls(_t(Sx), _t(Su), _t(Q1), _t(mu1), _t(Q2), _t(mu2), _t(R), state_dim=nx)
    # Definition 1 in expectation: the primary cost does not change (to 1e-8)
    assert abs(float(res.primary_cost - res.primary_cost_1)) < 1e-8
    assert float(res.secondary_cost) < float(res.secondary_cost_1)
    # feedforward: numpy KKT, keep Q1 Su d_u fixed while minimising the secondary objective
    du1 = np.linalg.solve(Su.T @ Q1 @ Su + R, Su.T @ Q1 @ mu1)
    np.testing.assert_allclose(res.d_u1.numpy(), du1, atol=1e-9)
    du = np_kkt_level(Su.T @ Q2 @ Su + R, Su.T @ Q2 @ mu2, Q1 @ Su, Q1 @ Su @ du1)
    np.testing.assert_allclose(res.d_u.numpy(), du, atol=1e-8)
    # feedback, column by column (A.22) and (5.17) by KKT in numpy
    Phi_u = res.Phi_u.numpy()
    for i in range(T):
        r0, c0 = i * nx, i * nu
        Sui, Sxi = Su[r0:, c0:], Sx[r0:, r0 : r0 + nx]
        Q1i, Q2i, Ri = Q1[r0:, r0:], Q2[r0:, r0:], R[c0:, c0:]
        P1 = -np.linalg.solve(Sui.T @ Q1i @ Sui + Ri, Sui.T @ Q1i @ Sxi)
        np.testing.assert_allclose(res.Phi_u1.numpy()[c0:, r0 : r0 + nx], P1, atol=1e-9)
        for c in range(nx):  # each column of the block: min secondary s.t. Q1i Sui Φ = Q1i Sui Φ1
            g = -(Sui.T @ Q2i @ Sxi[:, c])
            col = np_kkt_level(Sui.T @ Q2i @ Sui + Ri, g, Q1i @ Sui, Q1i @ Sui @ P1[:, c])
            np.testing.assert_allclose(Phi_u[c0:, r0 + c], col, atol=1e-8)
        assert np.abs(Phi_u[:c0, r0 : r0 + nx]).max(initial=0.0) == 0.0  # lower block triangular
    # SLS identities: Φx = Sx + Su Φu, K Φx = Φu, K lower block triangular
    np.testing.assert_allclose(res.Phi_x.numpy(), Sx + Su @ Phi_u, atol=1e-10)
    K = res.K.numpy()
    np.testing.assert_allclose(K @ res.Phi_x.numpy(), Phi_u, atol=1e-8)
    for t in range(T):
        assert np.abs(K[t * nu : (t + 1) * nu, (t + 1) * nx :]).max(initial=0.0) < 1e-12
    # closed loop u = K x + k with x_0 and noise w reproduces x = Φx w + d_x
    rng = _rng(10)
    w = rng.standard_normal(T * nx)
    x = np.zeros(T * nx)
    u = np.zeros(T * nu)
    k = res.k.numpy()
    x[:nx] = w[:nx]
    for t in range(T):
        u[t * nu : (t + 1) * nu] = K[t * nu : (t + 1) * nu] @ x + k[t * nu : (t + 1) * nu]
        if t + 1 < T:
            x[(t + 1) * nx : (t + 2) * nx] = (
                A @ x[t * nx : (t + 1) * nx] + B @ u[t * nu : (t + 1) * nu] + w[(t + 1) * nx : (t + 2) * nx]
            )
    np.testing.assert_allclose(x, res.Phi_x.numpy() @ w + res.d_x.numpy(), atol=1e-8)


def test_nullspace_sls_batched_equals_loop():
    A, B, Sx, Su, Q1, mu1, Q2, mu2, R = _sls_problem(T=6)
    rng = _rng(14)
    mu2b = _t(np.stack([mu2, rng.standard_normal(mu2.shape), rng.standard_normal(mu2.shape)]))
    Q2b = _t(np.stack([Q2, 2.0 * Q2, 0.5 * Q2]))
    res = nullspace_sls(_t(Sx), _t(Su), _t(Q1), _t(mu1), Q2b, mu2b, _t(R), state_dim=4)
    for b in range(3):
        r = nullspace_sls(_t(Sx), _t(Su), _t(Q1), _t(mu1), Q2b[b], mu2b[b], _t(R), state_dim=4)
        np.testing.assert_allclose(res.K[b].numpy(), r.K.numpy(), atol=1e-10)
        np.testing.assert_allclose(res.k[b].numpy(), r.k.numpy(), atol=1e-10)
        assert abs(float(res.primary_cost[b] - r.primary_cost)) < 1e-8


def test_nullspace_sls_adaptation_equals_resolve():
    A, B, Sx, Su, Q1, mu1, Q2, mu2, R = _sls_problem(T=7)
    res = nullspace_sls(_t(Sx), _t(Su), _t(Q1), _t(mu1), _t(Q2), _t(mu2), _t(R), state_dim=4, adaptation=True)
    np.testing.assert_allclose(res.adapt(_t(mu1), _t(mu2)).numpy(), res.k.numpy(), atol=1e-9)
    rng = _rng(15)
    m1, m2 = rng.standard_normal(mu1.shape), rng.standard_normal(mu2.shape)
    mu_u = rng.standard_normal(Su.shape[1])
    new = nullspace_sls(_t(Sx), _t(Su), _t(Q1), _t(m1), _t(Q2), _t(m2), _t(R), state_dim=4, mu_u2=_t(mu_u))
    np.testing.assert_allclose(res.adapt(_t(m1), _t(m2), _t(mu_u)).numpy(), new.k.numpy(), atol=1e-8)
    np.testing.assert_allclose(res.K.numpy(), new.K.numpy(), atol=1e-10)  # K does not depend on μ
    with pytest.raises(ValueError, match="adaptation=True"):
        new.adapt(_t(m1), _t(m2))


def test_nullspace_sls_gradcheck():
    A, B, Sx, Su, Q1, mu1, Q2, mu2, R = _sls_problem(T=6)
    m2 = _t(mu2).requires_grad_(True)
    m1 = _t(mu1).requires_grad_(True)

    def f(a, b):
        r = nullspace_sls(_t(Sx), _t(Su), _t(Q1), a, _t(Q2), b, _t(R), state_dim=4)
        return r.k, r.K.sum(-1)

    assert torch.autograd.gradcheck(f, (m1, m2))


def test_nullspace_sls_bad_input():
    A, B, Sx, Su, Q1, mu1, Q2, mu2, R = _sls_problem(T=6)
    with pytest.raises(ValueError, match="state_dim"):
        nullspace_sls(_t(Sx), _t(Su), _t(Q1), _t(mu1), _t(Q2), _t(mu2), _t(R), state_dim=5)
    with pytest.raises(ValueError, match="Sx must be square"):
        nullspace_sls(_t(Sx[:, :4]), _t(Su), _t(Q1), _t(mu1), _t(Q2), _t(mu2), _t(R), state_dim=4)
    with pytest.raises(ValueError, match="Q2 must be symmetric positive semidefinite"):
        nullspace_sls(_t(Sx), _t(Su), _t(Q1), _t(mu1), _t(-Q2 - np.eye(24)), _t(mu2), _t(R), state_dim=4)


# ---------------------------------------------------------------------------------------------
# bilevel hierarchical iLQR (5.19–5.29)
# ---------------------------------------------------------------------------------------------


def test_bilevel_ilqr_quadratic_closed_form():
    Sx, Su, x0, Qs, mus, R = _lqt_problem(T=10, seed=11)
    Q1, Q2, mu1, mu2 = Qs[0], Qs[1], mus[0], mus[1]
    L1, L2 = _psd_sqrt(Q1), _psd_sqrt(Q2)
    Sxt, Sut, x0t = _t(Sx), _t(Su), _t(x0)

    def g1(u):  # g_1(u) = Q1^{1/2} (F(x0, u) - μ1)
        return ((Sxt @ x0t + u @ Sut.mT) - _t(mu1)) @ _t(L1).mT

    def g2(u):
        return ((Sxt @ x0t + u @ Sut.mT) - _t(mu2)) @ _t(L2).mT

    u0 = _t(_rng(12).standard_normal(Su.shape[1]))
    res = bilevel_hierarchical_ilqr(g1, g2, u0, _t(R))
    # closed form: min ‖g2‖² + ‖u‖²_R  s.t.  Suᵀ Q1 Su u = Suᵀ Q1 (μ1 - Sx x0)  (KKT of the lower level)
    C = Su.T @ Q1 @ Su
    d = Su.T @ Q1 @ (mu1 - Sx @ x0)
    ref = np_kkt_level(Su.T @ Q2 @ Su + R, Su.T @ Q2 @ (mu2 - Sx @ x0), C, d)
    np.testing.assert_allclose(res.u.numpy(), ref, atol=1e-7)
    assert res.iterations <= 2 and bool(res.converged)
    # the first primary step is (5.29)
    xk = Sx @ x0 + Su @ u0.numpy()
    du1_529 = -_np_pinv(Su.T @ Q1 @ Su) @ Su.T @ Q1 @ (xk - mu1)
    du1_528 = -_np_pinv(L1 @ Su) @ L1 @ (xk - mu1)
    np.testing.assert_allclose(du1_529, du1_528, atol=1e-8)
    u1 = u0.numpy() + du1_529
    np.testing.assert_allclose(Su.T @ Q1 @ (Sx @ x0 + Su @ u1 - mu1), 0, atol=1e-8)
    # the primary cost of the hierarchical solution is the minimum of ‖g1‖²
    best = np.linalg.lstsq(L1 @ Su, L1 @ (mu1 - Sx @ x0), rcond=RC)[0]
    c_best = np.sum((L1 @ (Sx @ x0 + Su @ best - mu1)) ** 2)
    assert abs(float(res.primary_cost) - c_best) < 1e-8


def test_bilevel_ilqr_nonlinear_vs_scipy():
    # 2-link arm with joint-velocity controls over 3 steps: q_T = q0 + Σ u_t dt (u ∈ R^6)
    lengths = _t([1.0, 0.7])
    q0 = _t([0.2, 0.4])
    target = _t([0.9, 1.1])
    dt = 0.5

    def qT(u):
        return q0 + dt * u.reshape(*u.shape[:-1], 3, 2).sum(-2)

    def g1(u):  # reach the target with the end effector at the final step
        return planar_fk_torch(qT(u), lengths) - target

    def g2(u):  # secondary: keep the intermediate configuration near a posture
        q1 = q0 + dt * u[..., :2]
        return 3.0 * (q1 - _t([1.0, -0.3]))

    R = 0.1 * torch.eye(6, dtype=DT)
    res = bilevel_hierarchical_ilqr(g1, g2, torch.zeros(6, dtype=DT), R, max_iter=100)
    assert bool(res.converged)
    assert float(res.primary_cost) < 1e-14

    def fun(u):
        return float((g2(_t(u)) ** 2).sum() + _t(u) @ R @ _t(u))

    ref = scipy.optimize.minimize(
        fun,
        np.zeros(6),
        method="SLSQP",
        constraints=[{"type": "eq", "fun": lambda u: g1(_t(u)).numpy()}],
        options={"ftol": 1e-14, "maxiter": 500},
    )
    assert ref.success
    np.testing.assert_allclose(res.u.numpy(), ref.x, atol=1e-5)
    for merit, soc in (("penalty", True), ("kkt_l1", False)):
        other = bilevel_hierarchical_ilqr(
            g1, g2, torch.zeros(6, dtype=DT), R, max_iter=200, merit=merit, second_order_correction=soc
        )
        np.testing.assert_allclose(other.u.numpy(), ref.x, atol=1e-5)
    # batched run equals the per-sample runs
    U0 = torch.stack([torch.zeros(6, dtype=DT), 0.1 * torch.ones(6, dtype=DT)])
    rb = bilevel_hierarchical_ilqr(g1, g2, U0, R, max_iter=100)
    for b in range(2):
        r = bilevel_hierarchical_ilqr(g1, g2, U0[b], R, max_iter=100)
        np.testing.assert_allclose(rb.u[b].numpy(), r.u.numpy(), atol=1e-8)


def test_bilevel_ilqr_bad_input():
    R = torch.eye(3, dtype=DT)
    with pytest.raises(ValueError, match="R must have shape"):
        bilevel_hierarchical_ilqr(lambda u: u, lambda u: u, torch.zeros(2, dtype=DT), R)
    with pytest.raises(TypeError, match="callables"):
        bilevel_hierarchical_ilqr(None, lambda u: u, torch.zeros(3, dtype=DT), R)
    with pytest.raises(ValueError, match="mu0"):
        bilevel_hierarchical_ilqr(lambda u: u, lambda u: u, torch.zeros(3, dtype=DT), R, mu0=-1.0)
    with pytest.raises(ValueError, match="merit must be one of 'kkt_l1', 'penalty'"):
        bilevel_hierarchical_ilqr(lambda u: u, lambda u: u, torch.zeros(3, dtype=DT), R, merit="l2")
    with pytest.raises(ValueError, match="g1 must return shape"):
        bilevel_hierarchical_ilqr(lambda u: u.sum(), lambda u: u, torch.zeros(3, dtype=DT), R)


def test_bilevel_ilqr_sqp_step_converges_with_the_kkt_merit_on_a_conflicting_arm():
    # Three-link arm, joint-velocity controls over 4 steps: reach a target (primary) while holding a
    # posture that conflicts with it (secondary). From rest, the SQP option (curvature of the primary
    # in the nullspace once it is met) converges with the KKT merit to the point scipy's SLSQP finds
    # (not to a poorer stationary point), in no more iterations than the Gauss-Newton step.
    lengths = _t([1.0, 0.8, 0.6])
    q0 = _t([0.3, 0.5, -0.2])
    target = _t([0.4, 1.9])
    dt = 0.5

    def qs(u):
        return q0 + dt * torch.cumsum(u.reshape(*u.shape[:-1], 4, 3), -2)

    def g1(u):
        return 30.0 * (planar_fk_torch(qs(u)[..., -1, :], lengths) - target)

    def g2(u):
        return 3.0 * (qs(u) - _t([1.2, -0.8, 0.9])).reshape(*u.shape[:-1], -1)

    R = 0.05 * torch.eye(12, dtype=DT)
    u0 = torch.zeros(12, dtype=DT)
    sqp = bilevel_hierarchical_ilqr(g1, g2, u0, R, max_iter=60, merit="kkt_l1", lagrangian_hessian=True)
    gn = bilevel_hierarchical_ilqr(g1, g2, u0, R, max_iter=60, merit="kkt_l1")
    assert bool(sqp.converged) and float(sqp.primary_cost) < 1e-12
    assert sqp.iterations <= gn.iterations

    def fun(u):
        return float((g2(_t(u)) ** 2).sum() + _t(u) @ R @ _t(u))

    ref = scipy.optimize.minimize(fun, np.zeros(12), method="SLSQP",
                                  constraints=[{"type": "eq", "fun": lambda u: g1(_t(u)).numpy()}],
                                  options={"ftol": 1e-14, "maxiter": 500})  # fmt: skip
    assert ref.success
    np.testing.assert_allclose(sqp.u.numpy(), ref.x, atol=1e-5)
