"""Entropies vs the thesis's literal formula (numpy), Monte Carlo, and closed forms."""

import numpy as np
import pytest
import torch
from scipy import stats
from scipy.special import logsumexp

from anticipatory.lfd.distributions import Gaussian, GaussianMixture
from anticipatory.lfd.entropy import chernoff_divergence, chernoff_entropy_lower_bound, renyi2_entropy

DT = torch.float64


def _gmm(K=3, D=2, batch=(), seed=0, spread=2.0):
    g = torch.Generator().manual_seed(seed)
    w = torch.softmax(torch.randn(*batch, K, dtype=DT, generator=g), -1)
    ms = spread * torch.randn(*batch, K, D, dtype=DT, generator=g)
    A = torch.randn(*batch, K, D, D, dtype=DT, generator=g)
    Ss = A @ A.transpose(-1, -2) / D + 0.3 * torch.eye(D, dtype=DT)
    return w, ms, Ss


def np_renyi2_thesis(w, ms, Ss):
    """Eqs. (7.15)–(7.16) typed literally with explicit inverses (an independent reference)."""
    K, d = ms.shape
    terms = []
    for i in range(K):
        for j in range(K):
            Pi, Pj = np.linalg.inv(Ss[i]), np.linalg.inv(Ss[j])
            Sij = np.linalg.inv(Pi + Pj)
            mij = Sij @ (Pi @ ms[i] + Pj @ ms[j])
            delta = 0.5 * (
                mij @ np.linalg.inv(Sij) @ mij
                - (ms[i] @ Pi @ ms[i] + ms[j] @ Pj @ ms[j])
                - np.log(np.linalg.det(Pi + Pj) / (np.linalg.det(Pi) * np.linalg.det(Pj)))
                - d * np.log(2 * np.pi)
            )
            terms.append(np.log(w[i]) + np.log(w[j]) + delta)
    return -logsumexp(terms)


def test_renyi2_vs_thesis_formula_and_monte_carlo():
    w, ms, Ss = _gmm(K=3, D=2, seed=1)
    gmm = GaussianMixture.from_params(ms, Ss, weights=w)
    h2 = renyi2_entropy(gmm).item()
    np.testing.assert_allclose(h2, np_renyi2_thesis(w.numpy(), ms.numpy(), Ss.numpy()), rtol=1e-10)
    # H₂ = −log E_p[p(x)]: Monte Carlo with 200k samples; p(x) is bounded so the estimator's
    # relative standard error is std(p)/(mean(p)√n) ≈ 1e-3 here; 1% is a wide margin.
    x = gmm.sample(200_000, generator=torch.Generator().manual_seed(0))
    mc = -np.log(gmm.log_prob(x).exp().mean().item())
    assert abs(h2 - mc) < 0.01 * abs(mc) + 0.01


def test_renyi2_single_gaussian_closed_form():
    _, ms, Ss = _gmm(K=1, D=3, seed=2)
    gmm = GaussianMixture.from_params(ms, Ss)
    ref = 0.5 * 3 * np.log(4 * np.pi) + 0.5 * np.linalg.slogdet(Ss[0].numpy())[1]  # −log ∫N² = log|4πΣ|^½
    np.testing.assert_allclose(renyi2_entropy(gmm).item(), ref, rtol=1e-12)


def test_chernoff_bound_equals_gaussian_entropy_for_one_component():
    _, ms, Ss = _gmm(K=1, D=4, seed=3)
    gmm = GaussianMixture.from_params(ms, Ss)
    ref = stats.multivariate_normal(ms[0].numpy(), Ss[0].numpy()).entropy()
    np.testing.assert_allclose(chernoff_entropy_lower_bound(gmm).item(), ref, rtol=1e-12)


@pytest.mark.parametrize("alpha", [0.5, 0.3])
def test_chernoff_bound_below_monte_carlo_shannon(alpha):
    for seed in range(3):
        w, ms, Ss = _gmm(K=4, D=2, seed=10 + seed, spread=1.0)
        gmm = GaussianMixture.from_params(ms, Ss, weights=w)
        x = gmm.sample(100_000, generator=torch.Generator().manual_seed(seed))
        lp = gmm.log_prob(x)
        h_mc, se = -lp.mean().item(), lp.std().item() / np.sqrt(x.shape[0])
        lb = chernoff_entropy_lower_bound(gmm, alpha=alpha).item()
        assert lb <= h_mc + 4 * se
        # and Rényi-2 ≤ Shannon (Rényi entropy is non-increasing in its order)
        assert renyi2_entropy(gmm).item() <= h_mc + 4 * se


def test_chernoff_divergence_bhattacharyya_closed_form():
    _, ms, Ss = _gmm(K=2, D=3, seed=4)
    p, q = Gaussian(ms[0], cov=Ss[0]), Gaussian(ms[1], cov=Ss[1])
    S = 0.5 * (Ss[0] + Ss[1]).numpy()
    d = (ms[0] - ms[1]).numpy()
    ref = d @ np.linalg.solve(S, d) / 8 + 0.5 * np.log(
        np.linalg.det(S) / np.sqrt(np.linalg.det(Ss[0].numpy()) * np.linalg.det(Ss[1].numpy()))
    )
    np.testing.assert_allclose(chernoff_divergence(p, q, 0.5).item(), ref, rtol=1e-12)
    with pytest.raises(ValueError, match="alpha"):
        chernoff_divergence(p, q, 1.5)


def test_entropies_batched_equal_loop_and_chunking(monkeypatch):
    import anticipatory.lfd.entropy as ent

    w, ms, Ss = _gmm(K=3, D=2, batch=(5,), seed=6)
    gmm = GaussianMixture.from_params(ms, Ss, weights=w)
    h2, lb = renyi2_entropy(gmm), chernoff_entropy_lower_bound(gmm)
    for b in range(5):
        g = GaussianMixture.from_params(ms[b], Ss[b], weights=w[b])
        torch.testing.assert_close(h2[b], renyi2_entropy(g))
        torch.testing.assert_close(lb[b], chernoff_entropy_lower_bound(g))
    monkeypatch.setattr(ent, "_MAX_PAIRWISE_ELEMENTS", 40)  # force the chunked path
    torch.testing.assert_close(renyi2_entropy(gmm), h2)
    torch.testing.assert_close(chernoff_entropy_lower_bound(gmm), lb)


def test_entropy_of_gmr_conditional_shares_covariances():
    """GMR conditionals expand their covariances over query points; the compacted path must agree."""
    w, ms, Ss = _gmm(K=3, D=3, seed=7)
    gmm = GaussianMixture.from_params(ms, Ss, weights=w)
    x = torch.linspace(-2, 2, 6, dtype=DT)[:, None]
    c = gmm.condition([0], x)
    h = renyi2_entropy(c)
    for s in range(6):
        cs = GaussianMixture.from_params(c.means[s].clone(), c.covs[s].clone(), log_weights=c.log_weights[s])
        torch.testing.assert_close(h[s], renyi2_entropy(cs))


def test_entropy_gradcheck():
    w, ms, Ss = _gmm(K=2, D=2, seed=8)
    A = torch.linalg.cholesky(Ss).clone().requires_grad_()
    ms = ms.clone().requires_grad_()
    xin = torch.tensor([0.3], dtype=DT, requires_grad=True)
    eye = torch.eye(2, dtype=DT)

    def f(ms, A):
        g = GaussianMixture.from_params(ms, A @ A.transpose(-1, -2) + 0.1 * eye, weights=w)
        return renyi2_entropy(g), chernoff_entropy_lower_bound(g)

    assert torch.autograd.gradcheck(f, (ms, A))

    w3, ms3, Ss3 = _gmm(K=2, D=3, seed=9)
    joint = GaussianMixture.from_params(ms3, Ss3, weights=w3)

    def g(x):
        c = joint.condition([0], x)
        return renyi2_entropy(c), chernoff_entropy_lower_bound(c)

    assert torch.autograd.gradcheck(g, (xin,))


def test_entropy_type_errors():
    with pytest.raises(TypeError, match="GaussianMixture"):
        renyi2_entropy(Gaussian(torch.zeros(2, dtype=DT), cov=torch.eye(2, dtype=DT)))
