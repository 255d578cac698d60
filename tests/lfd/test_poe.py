"""Product of experts and the LQT expert against closed forms (numpy) and scipy's DARE."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
import torch
from scipy.stats import multivariate_normal

from anticipatory.lfd.distributions import Gaussian, GaussianMixture
from anticipatory.lfd.poe import LQTExpert, PoEPolicy, product_of_experts
from anticipatory.lfd.policies import BGMMPolicy

f64 = torch.float64


def _single_integrator(dt: float = 0.1):
    A = torch.eye(2, dtype=f64)
    B = dt * torch.eye(2, dtype=f64)
    return A, B, torch.eye(2, dtype=f64) * 10.0, torch.eye(2, dtype=f64) * 0.1


def test_product_weights_and_moments_closed_form():
    rng = np.random.default_rng(0)
    K, D = 3, 2
    w = np.array([0.2, 0.5, 0.3])
    m = rng.standard_normal((K, D))
    A = rng.standard_normal((K, D, D))
    S = A @ A.transpose(0, 2, 1) + 0.3 * np.eye(D)
    mu2 = np.array([0.4, -0.3])
    S2 = np.array([[0.5, 0.1], [0.1, 0.3]])
    gmm = GaussianMixture.from_params(torch.from_numpy(m), torch.from_numpy(S), weights=torch.from_numpy(w))
    prod = product_of_experts(gmm, Gaussian(torch.from_numpy(mu2), cov=torch.from_numpy(S2)))
    # closed form: π_k N(m_k | μ₂, S_k + S₂) normalised; Σ = (S_k⁻¹ + S₂⁻¹)⁻¹, μ = Σ (S_k⁻¹ m_k + S₂⁻¹ μ₂)
    wr = np.array([w[k] * multivariate_normal(mu2, S[k] + S2).pdf(m[k]) for k in range(K)])
    wr /= wr.sum()
    Sr = np.array([np.linalg.inv(np.linalg.inv(S[k]) + np.linalg.inv(S2)) for k in range(K)])
    mr = np.array([Sr[k] @ (np.linalg.solve(S[k], m[k]) + np.linalg.solve(S2, mu2)) for k in range(K)])
    np.testing.assert_allclose(prod.weights.numpy(), wr, rtol=1e-10)
    np.testing.assert_allclose(prod.covs.numpy(), Sr, rtol=1e-10)
    np.testing.assert_allclose(prod.means.numpy(), mr, rtol=1e-10)
    # the normalised product density equals p₁ p₂ / ∫ p₁ p₂ (checked pointwise up to one constant)
    x = rng.standard_normal((6, D))
    p1 = sum(w[k] * multivariate_normal(m[k], S[k]).pdf(x) for k in range(K))
    ratio = np.exp(prod.log_prob(torch.from_numpy(x)).numpy()) / (p1 * multivariate_normal(mu2, S2).pdf(x))
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-9)


def test_lqt_expert_vs_scipy_dare():
    A, B, Q, R = _single_integrator()
    A = A + 0.05 * torch.tensor([[0.0, 1.0], [-1.0, 0.0]], dtype=f64)
    target = torch.tensor([1.0, -2.0], dtype=f64)
    ex = LQTExpert(A, B, Q, R, target, temperature=2.0)
    P = scipy.linalg.solve_discrete_are(A.numpy(), B.numpy(), Q.numpy(), R.numpy())
    H = R.numpy() + B.numpy().T @ P @ B.numpy()
    K = -np.linalg.solve(H, B.numpy().T @ P @ A.numpy())
    np.testing.assert_allclose(ex.K.numpy(), K, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(ex.cov.numpy(), 2.0 * np.linalg.inv(H), rtol=1e-8, atol=1e-12)
    # for the integrator (target an equilibrium at u = 0) the closed loop converges to the target
    A, B, Q, R = _single_integrator()
    ex = LQTExpert(A, B, Q, R, target)
    x = torch.tensor([[4.0, 3.0]], dtype=f64)
    for _ in range(300):
        x = x @ A.T + ex.mean(x) @ B.T
    torch.testing.assert_close(x[0], target, atol=1e-6, rtol=0)


@pytest.fixture(scope="module")
def poe():
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, (150, 2))
    u = -2.0 * x + 0.05 * rng.standard_normal(x.shape)
    pol = BGMMPolicy.fit(torch.from_numpy(x), torch.from_numpy(u), n_components=3, random_state=0)
    A, B, Q, R = _single_integrator()
    ex = LQTExpert(A, B, Q, R, torch.tensor([3.0, 3.0], dtype=f64))
    return PoEPolicy(pol, ex)


def test_poe_follows_the_more_certain_expert(poe):
    """Share λ(x) = |μ_PoE − μ_BGMM| / |μ_LQT − μ_BGMM| of the way from the BGMM to the expert: near
    the data the confident BGMM dominates; the epistemic variance grows with the distance, so the
    stabilising LQT expert takes over far away."""
    direction = torch.tensor([0.8, -0.6], dtype=f64)
    lam = []
    for r in (0.2, 10.0, 50.0, 400.0):
        x = (r * direction)[None]
        b, e, p = poe.policy.mean(x), poe.expert.mean(x), poe.mean(x)
        lam.append(((p - b).norm() / (e - b).norm()).item())
    assert lam[0] < 0.05
    assert all(a < b for a, b in zip(lam, lam[1:]))
    assert lam[-1] > 0.9


def test_poe_matches_manual_product_and_sample_moments(poe):
    x = torch.tensor([0.5, 0.4], dtype=f64)
    manual = poe.policy.gmm(x).product(poe.expert.distribution(x))
    dist = poe.distribution(x)
    torch.testing.assert_close(dist.means, manual.means)
    torch.testing.assert_close(dist.weights, manual.weights)
    s = poe.sample(x.expand(20000, 2), torch.Generator().manual_seed(0))
    se = (dist.cov.diagonal() / 20000).sqrt()
    assert bool(((s.mean(0) - dist.mean).abs() < 5 * se).all())
    torch.testing.assert_close(torch.cov(s.T), dist.cov, rtol=0.1, atol=1e-5)
    assert poe.most_likely(x).shape == (2,)
    batched = poe.mean(torch.stack([x, -x]))
    torch.testing.assert_close(batched[1], poe.mean(-x))


def test_bad_input(poe):
    A, B, Q, R = _single_integrator()
    with pytest.raises(ValueError, match="target"):
        LQTExpert(A, B, Q, R, torch.zeros(3, dtype=f64))
    with pytest.raises(ValueError, match="temperature"):
        LQTExpert(A, B, Q, R, torch.zeros(2, dtype=f64), temperature=0.0)
    with pytest.raises(ValueError, match="NaN"):
        LQTExpert(A * float("nan"), B, Q, R, torch.zeros(2, dtype=f64))
    A3, B3 = 0.5 * torch.eye(3, dtype=f64), torch.eye(3, dtype=f64)[:, :2]
    ex3 = LQTExpert(A3, B3, torch.eye(3, dtype=f64), torch.eye(2, dtype=f64), torch.zeros(3, dtype=f64))
    with pytest.raises(ValueError, match="expert acts on"):
        PoEPolicy(poe.policy, ex3)
    with pytest.raises(TypeError, match="expert"):
        PoEPolicy(poe.policy, "lqt")
    with pytest.raises(ValueError, match="mode must be one of"):
        poe.act(torch.zeros(2, dtype=f64), "best")
