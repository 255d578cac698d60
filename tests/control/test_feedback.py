"""FeedbackLaw: the closed loop with memory against a plain numpy rollout, batched == per-sample."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from anticipatory.control.feedback import FeedbackLaw

DT = torch.float64


def _law(N=6, nx=3, nu=2, batch=(), seed=0, refs=False):
    g = torch.Generator().manual_seed(seed)
    K = torch.randn(*batch, N * nu, N * nx, generator=g, dtype=DT)
    mask = torch.kron(torch.tril(torch.ones(N, N, dtype=DT)), torch.ones(nu, nx, dtype=DT))
    K = 0.3 * K * mask  # lower block triangular: u_t sees x_0..x_t
    k = torch.randn(*batch, N * nu, generator=g, dtype=DT)
    xr = torch.randn(*batch, N, nx, generator=g, dtype=DT) if refs else None
    ur = torch.randn(*batch, N, nu, generator=g, dtype=DT) if refs else None
    return FeedbackLaw(K, k, nx, nu, x_ref=xr, u_ref=ur)


def _np_rollout(K, k, nx, nu, step, x0, w=None, xr=None, ur=None, project=None):
    """u_t = û_t + Σ_{s≤t} K_ts (x_s − x̂_s) + k_t, written out block by block in numpy."""
    N = k.shape[0] // nu
    xs, us = [np.asarray(x0, float)], []
    for t in range(N):
        u = k[t * nu : (t + 1) * nu].copy()
        for s in range(t + 1):
            dx = xs[s] - (0.0 if xr is None else xr[s])
            u += K[t * nu : (t + 1) * nu, s * nx : (s + 1) * nx] @ dx
        if ur is not None:
            u += ur[t]
        us.append(u)
        if t < N - 1:
            xn = step(t, xs[-1], u) + (0.0 if w is None else w[t])
            xs.append(xn if project is None else project(t, xn))
    return np.array(xs), np.array(us)


def test_linear_rollout_matches_numpy_time_invariant_and_varying():
    law = _law()
    N, nx, nu = law.N, 3, 2
    g = torch.Generator().manual_seed(1)
    A = torch.randn(nx, nx, generator=g, dtype=DT) * 0.5
    B = torch.randn(nx, nu, generator=g, dtype=DT)
    At = torch.randn(N - 1, nx, nx, generator=g, dtype=DT) * 0.5
    Bt = torch.randn(N - 1, nx, nu, generator=g, dtype=DT)
    x0 = torch.randn(nx, generator=g, dtype=DT)
    w = torch.randn(N - 1, nx, generator=g, dtype=DT)
    K, k = law.K.numpy(), law.k.numpy()
    x, u = law.rollout(A, B, x0, w=w)
    xn, un = _np_rollout(K, k, nx, nu, lambda t, x, u: A.numpy() @ x + B.numpy() @ u, x0.numpy(), w.numpy())
    np.testing.assert_allclose(x.numpy(), xn, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(u.numpy(), un, rtol=1e-12, atol=1e-12)
    x, u = law.rollout(At, Bt, x0)
    xn, un = _np_rollout(K, k, nx, nu, lambda t, x, u: At[t].numpy() @ x + Bt[t].numpy() @ u, x0.numpy())
    np.testing.assert_allclose(x.numpy(), xn, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(u.numpy(), un, rtol=1e-12, atol=1e-12)
    assert x.shape == (N, nx) and u.shape == (N, nu)


def test_nonlinear_rollout_with_nominal_and_projection_matches_numpy():
    law = _law(refs=True, seed=3)
    nx, nu = 3, 2
    x0 = torch.tensor([0.2, -0.1, 0.4], dtype=DT)
    C = np.array([[0.1, 0.0], [0.0, 0.2], [0.3, 0.1]])

    def f_np(x, u):
        return np.sin(x) + C @ np.tanh(u)

    def f(x, u):
        return torch.sin(x) + torch.tanh(u) @ torch.as_tensor(C).T

    def clip_np(t, x):
        return np.clip(x, -1.0, 1.0)

    x, u = law.rollout_nonlinear(f, x0, project=lambda t, x: x.clamp(-1.0, 1.0))
    xn, un = _np_rollout(law.K.numpy(), law.k.numpy(), nx, nu, lambda t, x, u: f_np(x, u), x0.numpy(),
                         xr=law.x_ref.numpy(), ur=law.u_ref.numpy(), project=clip_np)  # fmt: skip
    np.testing.assert_allclose(x.numpy(), xn, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(u.numpy(), un, rtol=1e-12, atol=1e-12)


def test_batched_equals_per_sample_loop():
    law = _law(batch=(4,), refs=True, seed=5)
    N, nx, nu = law.N, 3, 2
    g = torch.Generator().manual_seed(6)
    A = torch.randn(4, N - 1, nx, nx, generator=g, dtype=DT) * 0.5
    B = torch.randn(4, N - 1, nx, nu, generator=g, dtype=DT)
    x0 = torch.randn(4, nx, generator=g, dtype=DT)
    w = torch.randn(4, N - 1, nx, generator=g, dtype=DT)
    x, u = law.rollout(A, B, x0, w=w)
    for b in range(4):
        lb = FeedbackLaw(law.K[b], law.k[b], nx, nu, x_ref=law.x_ref[b], u_ref=law.u_ref[b])
        xb, ub = lb.rollout(A[b], B[b], x0[b], w=w[b])
        torch.testing.assert_close(x[b], xb, rtol=1e-13, atol=1e-13)
        torch.testing.assert_close(u[b], ub, rtol=1e-13, atol=1e-13)
    # one law, many initial states (the Fig. 5.6 use): x0 (S, nx) broadcasts against K (N nu, N nx)
    law1 = _law(seed=7)
    x0s = torch.randn(5, nx, generator=g, dtype=DT)
    xs, us = law1.rollout(A[0], B[0], x0s)
    for s in range(5):
        xb, ub = law1.rollout(A[0], B[0], x0s[s])
        torch.testing.assert_close(xs[s], xb, rtol=1e-13, atol=1e-13)
        torch.testing.assert_close(us[s], ub, rtol=1e-13, atol=1e-13)


def test_rollout_is_differentiable():
    law = _law(N=4, seed=8)
    g = torch.Generator().manual_seed(9)
    A = torch.randn(3, 3, generator=g, dtype=DT) * 0.5
    B = torch.randn(3, 2, generator=g, dtype=DT)
    x0 = torch.randn(3, generator=g, dtype=DT, requires_grad=True)
    k = law.k.clone().requires_grad_(True)

    def f(x0, k):
        x, u = law.with_feedforward(k).rollout(A, B, x0)
        return x.sum() + (u**2).sum()

    assert torch.autograd.gradcheck(f, (x0, k))


def test_bad_input_names_the_argument():
    law = _law()
    A, B = torch.eye(3, dtype=DT), torch.ones(3, 2, dtype=DT)
    with pytest.raises(ValueError, match="x0 must have shape"):
        law.rollout(A, B, torch.zeros(4, dtype=DT))
    with pytest.raises(ValueError, match="w must have shape"):
        law.rollout(A, B, torch.zeros(3, dtype=DT), w=torch.zeros(law.N, 3, dtype=DT))
    with pytest.raises(ValueError, match="N-1 = 5 steps"):
        law.rollout(A.expand(3, 3, 3), B.expand(3, 3, 2), torch.zeros(3, dtype=DT))
    with pytest.raises(ValueError, match=r"x0 has batch shape \(3,\)"):
        _law(batch=(2,)).rollout(A, B, torch.zeros(3, 3, dtype=DT))
    with pytest.raises(ValueError, match="k must have shape"):
        FeedbackLaw(law.K, law.k[:-1], 3, 2)
    with pytest.raises(ValueError, match="K must have shape"):
        FeedbackLaw(law.K[:, :-1], law.k, 3, 2)
    with pytest.raises(ValueError, match="nx must be a positive int"):
        FeedbackLaw(law.K, law.k, 0, 2)
    with pytest.raises(TypeError, match="f must be a callable"):
        law.rollout_nonlinear(None, torch.zeros(3, dtype=DT))
