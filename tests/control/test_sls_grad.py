"""Gradients through iSLS (Algorithm 5) and the PSD projection of its quadratic model, float64,
against central finite differences of full re-solves (independent of autograd)."""

import pytest
import torch

from anticipatory.control.dynamics import double_integrator
from anticipatory.control.sls import QuadraticCost, isls, psd_clip

D = torch.float64


def test_psd_clip_gradcheck_at_repeated_eigenvalues():
    """Repeated eigenvalues (both above and below the floor): eigh's backward is NaN there."""
    g = torch.Generator().manual_seed(0)
    V, _ = torch.linalg.qr(torch.randn(6, 6, generator=g, dtype=D))
    M = (V * torch.tensor([2.0, 2.0, 1.0, -1.0, -1.0, -0.3], dtype=D)) @ V.T
    M.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda m: psd_clip(m, -0.5), (M,))
    # where every eigenvalue is above the floor the projection is the identity map
    W = torch.randn(6, 6, generator=g, dtype=D)
    P = (V * torch.tensor([3.0, 3.0, 3.0, 1.0, 1.0, 2.0], dtype=D)) @ V.T
    P.requires_grad_(True)
    (gr,) = torch.autograd.grad((psd_clip(P, 0.0) * W).sum(), P)
    assert torch.allclose(gr, 0.5 * (W + W.T), atol=1e-12)
    # exactly repeated eigenvalues (a cost Hessian with zero velocity rows): the naive eigh-based
    # projection's gradient is NaN (the bug this replaces), psd_clip's is the exact one
    Hs = torch.diag(torch.tensor([2.0, 0.0, 2.0, 0.0, 1.0, 0.0], dtype=D)).requires_grad_(True)
    ev, U = torch.linalg.eigh(0.5 * (Hs + Hs.T))
    (gn,) = torch.autograd.grad((((U * ev.clamp_min(0.0)) @ U.T) * W).sum(), Hs)
    assert not torch.isfinite(gn).all()
    (gp,) = torch.autograd.grad((psd_clip(Hs, -0.5) * W).sum(), Hs)
    assert torch.allclose(gp, 0.5 * (W + W.T), atol=1e-12)
    # forward: the Frobenius projection onto {X >= floor I} (numpy closed form)
    out = psd_clip(M.detach(), 0.0)
    ev, U = torch.linalg.eigh(M.detach())
    assert torch.allclose(out, (U * ev.clamp_min(0)) @ U.T, atol=1e-12)


def _problem():
    """1-D double integrator (position, velocity), N = 12, a non-quadratic convex cost."""
    N = 8
    A, B = double_integrator(1, 0.15)

    def f(x, u):
        return x @ A.T + u @ B.T

    x0 = torch.tensor([0.3, -0.2], dtype=D)
    return N, f, x0


def _callable_cost(theta, N):
    """Pseudo-Huber tracking of the targets ``theta`` ``(N,)`` on the position + quartic terminal term.

    Its Hessian in ``x`` is block diagonal with zero velocity rows: many repeated zero eigenvalues.
    """

    def cost(x, u):
        e = x[:, 0] - theta
        return 10.0 * (torch.sqrt(1.0 + e * e) - 1.0).sum() + (x[-1, 0] - theta[-1]) ** 4 + 0.1 * (u * u).sum()

    return cost


def _task_loss(x, u):
    return (x[:, 0] ** 3).sum() + (u**2).sum() + x[-1, 1]


def _solve_and_loss(theta, x0, N, f):
    res = isls(f, x0, torch.zeros(N, 1, dtype=D), _callable_cost(theta, N), tol=1e-15, max_iter=40)
    x, u = res.rollout(f, x0)
    return _task_loss(x, u), res


def test_isls_callable_cost_directional_derivative_matches_finite_differences():
    """One random direction in (θ, x0): autograd's directional derivative vs a central difference."""
    N, f, x0 = _problem()
    g = torch.Generator().manual_seed(3)
    theta = (0.5 * torch.sin(torch.linspace(0, 3, N, dtype=D))).requires_grad_(True)
    x0g = x0.clone().requires_grad_(True)
    loss, res = _solve_and_loss(theta, x0g, N, f)
    assert res.converged
    g_theta, g_x0 = torch.autograd.grad(loss, (theta, x0g))
    assert torch.isfinite(g_theta).all() and torch.isfinite(g_x0).all()  # was NaN (eigh backward)
    dt, dx = torch.randn(N, generator=g, dtype=D), torch.randn(2, generator=g, dtype=D)
    h = 1e-6
    th = theta.detach()
    fd = (_solve_and_loss(th + h * dt, x0 + h * dx, N, f)[0] - _solve_and_loss(th - h * dt, x0 - h * dx, N, f)[0]) / (
        2 * h
    )
    ad = float(g_theta @ dt + g_x0 @ dx)
    assert abs(ad - float(fd)) <= 1e-6 * max(1.0, abs(float(fd))), (ad, float(fd))


@pytest.mark.slow
def test_isls_callable_cost_gradient_matches_finite_differences():
    N, f, x0 = _problem()
    theta = (0.5 * torch.sin(torch.linspace(0, 3, N, dtype=D))).requires_grad_(True)
    x0g = x0.clone().requires_grad_(True)
    loss, res = _solve_and_loss(theta, x0g, N, f)
    assert res.converged
    g_theta, g_x0 = torch.autograd.grad(loss, (theta, x0g))
    assert torch.isfinite(g_theta).all() and torch.isfinite(g_x0).all()
    h = 1e-6
    for i in (0, 3, N - 1):
        e = torch.zeros(N, dtype=D)
        e[i] = h
        fd = (_solve_and_loss(theta.detach() + e, x0, N, f)[0] - _solve_and_loss(theta.detach() - e, x0, N, f)[0]) / (
            2 * h
        )
        assert abs(float(g_theta[i] - fd)) <= 1e-6 * max(1.0, abs(float(fd))), (i, float(g_theta[i]), float(fd))
    for i in range(2):
        e = torch.zeros(2, dtype=D)
        e[i] = h
        th = theta.detach()
        fd = (_solve_and_loss(th, x0 + e, N, f)[0] - _solve_and_loss(th, x0 - e, N, f)[0]) / (2 * h)
        assert abs(float(g_x0[i] - fd)) <= 1e-6 * max(1.0, abs(float(fd)))


@pytest.mark.parametrize("wrt", ["q", "Q_scale"])
def test_isls_quadratic_cost_gradient_matches_finite_differences(wrt):
    N, f, x0 = _problem()
    g = torch.Generator().manual_seed(1)
    x_d = torch.randn(N, 2, generator=g, dtype=D)
    Wd = torch.diag(torch.tensor([10.0, 0.0], dtype=D).repeat(N))  # position-only: singular Q
    R = 0.1 * torch.eye(N, dtype=D)

    def loss_of(p):
        Q = Wd * (1.0 + p[0]) if wrt == "Q_scale" else Wd
        q = Q @ (x_d.reshape(-1) + (p[1:] if wrt == "q" else 0.0))
        res = isls(f, x0, torch.zeros(N, 1, dtype=D), QuadraticCost(Q, q, R, torch.zeros(N, dtype=D)), tol=1e-15)
        return _task_loss(*res.rollout(f, x0))

    p = torch.zeros(1 + 2 * N, dtype=D, requires_grad=True)
    (gr,) = torch.autograd.grad(loss_of(p), p)
    idx = [0] if wrt == "Q_scale" else [1, 6, 2 * N]
    h = 1e-6
    for i in idx:
        e = torch.zeros_like(p)
        e[i] = h
        fd = (loss_of(p.detach() + e) - loss_of(p.detach() - e)) / (2 * h)
        assert abs(float(gr[i] - fd)) <= 1e-6 * max(1.0, abs(float(fd))), (i, float(gr[i]), float(fd))
