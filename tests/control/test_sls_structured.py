"""Structured eSLS/iSLS (control/sls/structured.py) against the dense solver and dense references."""

import numpy as np
import pytest
import torch

from anticipatory.control.dynamics import double_integrator
from anticipatory.control.sls import (
    BlockPrecision,
    Correlation,
    QuadraticCost,
    Viapoint,
    build_precision,
    esls,
    isls,
    stacked_transfer_matrices,
)
from anticipatory.control.sls.structured import su_matmul, su_transpose_matvec, transfer_su

D = torch.float64


def _rel(a, b):
    return float((a - b).abs().max() / b.abs().max().clamp_min(1.0))


def _ltv(g, N, nx, nu):
    A = torch.eye(nx, dtype=D) + 0.2 * torch.randn(N - 1, nx, nx, generator=g, dtype=D)
    B = torch.randn(N - 1, nx, nu, generator=g, dtype=D)
    return A, B


def _terms(g, N, nx):
    return [
        Viapoint(N // 3, torch.randn(nx, generator=g, dtype=D), 10.0 * torch.eye(nx, dtype=D)),
        Viapoint(N - 1, torch.randn(nx, generator=g, dtype=D), torch.diag(torch.rand(nx, generator=g, dtype=D))),
        Correlation(N // 4, N - 2, 5.0 * torch.eye(nx, dtype=D), c=torch.randn(nx, generator=g, dtype=D)),
        Correlation(N - 2, N // 4, torch.eye(nx, dtype=D), C=torch.randn(nx, nx, generator=g, dtype=D)),
        Correlation(1, N // 2, torch.eye(nx, dtype=D)),
    ]


def test_transfer_su_and_adjoint_recursions_equal_dense():
    g = torch.Generator().manual_seed(0)
    A, B = _ltv(g, 9, 3, 2)
    _, Su = stacked_transfer_matrices(A, B)
    assert torch.allclose(transfer_su(A, B), Su, atol=1e-13)
    v, q = torch.randn(18, generator=g, dtype=D), torch.randn(27, generator=g, dtype=D)
    assert torch.allclose(su_matmul(A, B, v), Su @ v, atol=1e-12)
    assert torch.allclose(su_transpose_matvec(A, B, q), Su.T @ q, atol=1e-12)


def test_block_precision_matches_dense_build():
    g = torch.Generator().manual_seed(1)
    N, nx = 10, 3
    terms = _terms(g, N, nx)
    Qd, qd, cd = build_precision(N, nx, terms, return_constant=True)
    Qs, qs, cs = build_precision(N, nx, terms, return_constant=True, structured=True)
    assert isinstance(Qs, BlockPrecision) and Qs.shape == Qd.shape
    assert torch.equal(Qs.to_dense(), Qd) and torch.equal(qs, qd) and torch.equal(cs, cd)
    M = torch.randn(N * nx, 4, generator=g, dtype=D)
    assert torch.allclose(Qs @ M, Qd @ M, atol=1e-12)
    assert torch.allclose(M.T @ Qs, M.T @ Qd, atol=1e-12)
    # the dense matrix from the terms themselves (independent expansion of (4.13))
    x = torch.randn(N, nx, generator=g, dtype=D)
    val = sum(
        (x[t.t] - t.target) @ t.Q @ (x[t.t] - t.target)
        if isinstance(t, Viapoint)
        else ((t.C if t.C is not None else torch.eye(nx, dtype=D)) @ x[t.t1] + (0 if t.c is None else t.c) - x[t.t2])
        @ t.Q_c
        @ ((t.C if t.C is not None else torch.eye(nx, dtype=D)) @ x[t.t1] + (0 if t.c is None else t.c) - x[t.t2])
        for t in terms
    )
    xs = x.reshape(-1)
    assert abs(float(xs @ (Qs @ xs) - 2 * qs @ xs + cs - val)) < 1e-9 * max(1.0, abs(float(val)))


@pytest.mark.parametrize("dense_q", [True, False])
def test_structured_esls_equals_dense(dense_q):
    g = torch.Generator().manual_seed(2)
    N, nx, nu = 13, 4, 2
    A, B = _ltv(g, N, nx, nu)
    if dense_q:  # a full (all time steps correlated), rank-deficient PSD precision
        L = torch.randn(N * nx, N * nx // 2, generator=g, dtype=D)
        Q, q = L @ L.T, torch.randn(N * nx, generator=g, dtype=D)
    else:
        Q, q = build_precision(N, nx, _terms(g, N, nx), structured=True)
    L = torch.randn(N * nu, N * nu, generator=g, dtype=D)
    R = L @ L.T + 0.1 * torch.eye(N * nu, dtype=D)
    r = torch.randn(N * nu, generator=g, dtype=D)
    a = esls(A, B, Q if dense_q else Q.to_dense(), R, q=q, r=r, adaptation=True, method="dense")
    b = esls(A, B, Q, R, q=q, r=r, adaptation=True, method="structured")
    assert b.Phi_x is None and b.Sx is None and b.F_q is None
    for name in ("K", "k", "d_u", "d_x", "Phi_u", "F_r", "F_u", "Su"):
        assert _rel(getattr(b, name), getattr(a, name)) < 1e-11, name
    assert _rel(b.phi_x(), a.Phi_x) < 1e-11
    q2, r2 = torch.randn(N * nx, generator=g, dtype=D), torch.randn(N * nu, generator=g, dtype=D)
    assert _rel(b.adapt(q=q2, r=r2), a.adapt(q=q2, r=r2)) < 1e-11
    x_d, u_d = torch.randn(N, nx, generator=g, dtype=D), torch.randn(N, nu, generator=g, dtype=D)
    assert _rel(b.adapt(x_d=x_d, u_d=u_d), a.adapt(x_d=x_d, u_d=u_d)) < 1e-11
    sparse = torch.zeros(N * nx, dtype=D)
    sparse[2 * nx : 3 * nx] = 1.0  # one block: the block-sparse product path
    assert _rel(b.adapt(q=sparse), a.F_q @ sparse) < 1e-11
    assert _rel(a.adapt(q=sparse), a.F_q @ sparse) < 1e-12


def test_structured_equals_dense_to_1e9_at_N101():
    """The mug-and-sugar problem of Section 4.4.1 (N = 101, 6-D state, time correlation)."""
    N, nx = 101, 6
    A, B = double_integrator(3, 0.01)
    terms = [
        Viapoint(
            20, torch.tensor([0.5, 0, 0, 0, 0, 0], dtype=D), torch.diag(torch.tensor([1e3] * 2 + [1e5] * 4, dtype=D))
        ),
        Viapoint(70, torch.tensor([0.25, 0.4, 0, 0, 0, 0], dtype=D), 1e5 * torch.eye(6, dtype=D)),
        Correlation(20, 100, torch.diag(torch.tensor([1e5] * 3 + [0.0] * 3, dtype=D)), c=torch.ones(6, dtype=D)),
    ]
    Qs, q = build_precision(N, nx, terms, structured=True)
    R = 1e-2 * torch.eye(N * 3, dtype=D)
    a = esls(A, B, Qs.to_dense(), R, q=q, horizon=N, adaptation=True, method="dense")
    b = esls(A, B, Qs, R, q=q, horizon=N, adaptation=True)  # auto: structured for a BlockPrecision
    assert b.Phi_x is None
    for name in ("K", "k", "d_u", "d_x", "Phi_u", "F_r", "F_u"):
        assert _rel(getattr(b, name), getattr(a, name)) < 1e-9, name
    # and the closed loops agree
    x0 = torch.tensor([0.3, 0.1, 0.4, 0, 0, 0], dtype=D)
    xa, ua = a.rollout(A, B, x0, horizon=N)
    xb, ub = b.rollout(A, B, x0, horizon=N)
    assert _rel(xb, xa) < 1e-9 and _rel(ub, ua) < 1e-9


def test_isls_structured_equals_dense_and_adapts():
    """Pendulum-like nonlinear dynamics with a correlated quadratic cost; adapt = exact shift in q."""
    N, dt = 20, 0.075

    def f(x, u):
        return torch.stack(
            [x[..., 0] + dt * x[..., 1], x[..., 1] + dt * (-9.81 * torch.sin(x[..., 0]) + u[..., 0])], -1
        )

    terms = [
        Viapoint(N - 1, torch.tensor([np.pi / 2, 0.0], dtype=D), 100.0 * torch.eye(2, dtype=D)),
        Correlation(10, 15, 10.0 * torch.eye(2, dtype=D), c=torch.tensor([0.3, 0.0], dtype=D)),
    ]
    Qs, q = build_precision(N, 2, terms, structured=True)
    R = 1e-2 * torch.eye(N, dtype=D)
    x0, u0 = torch.zeros(2, dtype=D), torch.zeros(N, 1, dtype=D)
    rd = isls(f, x0, u0, QuadraticCost(Qs.to_dense(), q, R, torch.zeros(N, dtype=D)), tol=1e-12)
    rs = isls(f, x0, u0, QuadraticCost(Qs, q, R, torch.zeros(N, dtype=D)), tol=1e-12)
    assert rs.controller.Phi_x is None and rd.controller.Phi_x is not None
    assert rs.iterations == rd.iterations
    assert _rel(rs.u, rd.u) < 1e-9 and _rel(rs.K, rd.K) < 1e-8
    q2 = q.clone()
    q2[(N - 1) * 2] += 5.0  # the final target moves
    new = QuadraticCost(Qs, q2, R, torch.zeros(N, dtype=D))
    assert _rel(rs.adapt(new), rd.adapt(QuadraticCost(Qs.to_dense(), q2, R, torch.zeros(N, dtype=D)))) < 1e-8
    # adapt is k + F_q Δq: equal to the full formula F_q (q - Q x̂) + F_r (r - R û) of the dense maps
    c = rd.controller
    full = c.F_q @ (q2 - Qs.to_dense() @ rd.x.reshape(-1)) + c.F_r @ (-R @ rd.u.reshape(-1))
    assert _rel(rs.adapt(new), full) < 1e-8


def test_structured_bad_input():
    g = torch.Generator().manual_seed(3)
    A, B = _ltv(g, 5, 2, 1)
    Qs, q = build_precision(5, 2, [Viapoint(4, torch.ones(2, dtype=D), torch.eye(2, dtype=D))], structured=True)
    R = torch.eye(5, dtype=D)
    with pytest.raises(ValueError, match="method"):
        esls(A, B, Qs, R, q=q, method="sparse")
    with pytest.raises(ValueError, match="unbatched"):
        esls(A.expand(2, *A.shape), B.expand(2, *B.shape), Qs, R, q=q)
    Qw, _ = build_precision(6, 2, [], structured=True)
    with pytest.raises(ValueError, match="Q must have shape"):
        esls(A, B, Qw, R, q=q)
    with pytest.raises(ValueError, match="rows"):
        Qs.matmul(torch.ones(3, dtype=D))
