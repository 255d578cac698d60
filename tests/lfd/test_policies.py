"""BGMMPolicy against numpy references built from scikit-learn's fitted attributes and scipy."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy import stats
from sklearn.mixture import BayesianGaussianMixture

from anticipatory.lfd.bgmm import BayesianGMM
from anticipatory.lfd.distributions import StudentTMixture
from anticipatory.lfd.policies import ActionMode, BGMMPolicy, mixture_mode


def _demos(seed: int = 0):
    """Noisy linear attractor demonstrations x (N, 2), u = −x + noise (N, 2)."""
    rng = np.random.default_rng(seed)
    x = np.concatenate([rng.uniform(-1, 1, (60, 2)), rng.uniform(1, 3, (60, 2))])
    u = -x @ np.array([[1.0, 0.2], [0.0, 0.8]]).T + 0.05 * rng.standard_normal(x.shape)
    return x, u


@pytest.fixture(scope="module")
def setup():
    x, u = _demos()
    pol = BGMMPolicy.fit(torch.from_numpy(x), torch.from_numpy(u), n_components=4, random_state=0, min_count=0)
    skm = BayesianGaussianMixture(n_components=4, random_state=0).fit(np.concatenate([x, u], 1))
    return pol, skm


def _np_conditional(skm, xq: np.ndarray):
    """Eqs. (7.7)–(7.11) in numpy from sklearn attributes (Bishop 10.81 predictive)."""
    D = skm.means_.shape[1]
    nu, beta = skm.degrees_of_freedom_, skm.mean_precision_
    df = nu + 1 - D
    L = ((1 + beta) * nu / (df * beta))[:, None, None] * skm.covariances_
    i, o = [0, 1], [2, 3]
    logw, means, scales = [], [], []
    for k in range(len(df)):
        Lii, Loi, Loo = L[k][np.ix_(i, i)], L[k][np.ix_(o, i)], L[k][np.ix_(o, o)]
        d = xq - skm.means_[k, i]
        delta2 = d @ np.linalg.solve(Lii, d)
        t_in = stats.multivariate_t(skm.means_[k, i], Lii, df=df[k])  # input marginal, Eq. (7.7)
        logw.append(np.log(skm.weights_[k]) + t_in.logpdf(xq))
        means.append(skm.means_[k, o] + Loi @ np.linalg.solve(Lii, d))
        S = Loo - Loi @ np.linalg.solve(Lii, Loi.T)
        scales.append((df[k] + delta2) / (df[k] + 2) * S)
    logw = np.array(logw)
    w = np.exp(logw - logw.max())
    return w / w.sum(), np.array(means), np.array(scales), df + 2


def test_mean_and_distribution_vs_numpy(setup):
    pol, skm = setup
    for xq in ([0.3, -0.2], [2.0, 1.5], [5.0, -4.0]):
        w, m, S, df = _np_conditional(skm, np.array(xq))
        d = pol.distribution(torch.tensor(xq, dtype=torch.float64))
        np.testing.assert_allclose(d.weights.numpy(), w, rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(d.loc.numpy(), m, rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(d.scale.numpy(), S, rtol=1e-7, atol=1e-12)
        np.testing.assert_allclose(d.df.numpy(), df)
        np.testing.assert_allclose(pol.mean(torch.tensor(xq, dtype=torch.float64)).numpy(), w @ m, rtol=1e-7)
    # the learned policy approximates the demonstrated linear law near the data
    u = pol.mean(torch.tensor([[0.5, 0.5]], dtype=torch.float64))[0].numpy()
    np.testing.assert_allclose(u, -np.array([[1.0, 0.2], [0.0, 0.8]]) @ [0.5, 0.5], atol=0.1)


def test_batch_equals_loop(setup):
    pol, _ = setup
    xs = torch.tensor([[0.1, 0.2], [2.5, 2.0], [-3.0, 1.0]], dtype=torch.float64)
    batched = pol.mean(xs.reshape(3, 1, 2))
    for i in range(3):
        torch.testing.assert_close(batched[i, 0], pol.mean(xs[i]))
        torch.testing.assert_close(pol.most_likely(xs)[i], pol.most_likely(xs[i]))


def test_sample_moments(setup):
    pol, _ = setup
    x = torch.tensor([0.9, 1.1], dtype=torch.float64).expand(40000, 2)
    g = torch.Generator().manual_seed(0)
    s = pol.sample(x, generator=g)
    assert s.shape == (40000, 2)
    d = pol.distribution(x[0])
    cov_k = (d.df / (d.df - 2))[:, None, None] * d.scale
    mu = (d.weights[:, None] * d.loc).sum(0)
    diff = d.loc - mu
    cov = (d.weights[:, None, None] * (cov_k + diff[:, :, None] * diff[:, None, :])).sum(0)
    se = (cov.diagonal() / 40000).sqrt()
    assert bool(((s.mean(0) - mu).abs() < 5 * se).all())
    torch.testing.assert_close(torch.cov(s.T), cov, rtol=0.1, atol=1e-4)
    # same generator seed → same samples
    s2 = pol.sample(x[:5], generator=torch.Generator().manual_seed(3))
    s3 = pol.sample(x[:5], generator=torch.Generator().manual_seed(3))
    torch.testing.assert_close(s2, s3)


def test_student_t_sampler_vs_scipy():
    """One 1-D component: the sampler's draws follow scipy's Student-t (KS test)."""
    dist = StudentTMixture(
        torch.zeros(20000, 1, dtype=torch.float64),
        torch.full((20000, 1, 1), 0.5, dtype=torch.float64),
        torch.full((20000, 1), 3.5, dtype=torch.float64),
        scale=torch.full((20000, 1, 1, 1), 4.0, dtype=torch.float64),
    )
    s = dist.sample(1, torch.Generator().manual_seed(1))[0][:, 0].numpy()
    p = stats.kstest(s, stats.t(df=3.5, loc=0.5, scale=2.0).cdf).pvalue
    assert p > 1e-3


def test_most_likely_vs_grid():
    """Bimodal 1-D mixture: the mode equals the argmax of the density on a fine grid."""
    dist = StudentTMixture(
        torch.log(torch.tensor([0.35, 0.65], dtype=torch.float64)),
        torch.tensor([[-2.0], [1.5]], dtype=torch.float64),
        torch.tensor([5.0, 7.0], dtype=torch.float64),
        scale=torch.tensor([[[0.2]], [[0.3]]], dtype=torch.float64),
    )
    grid = torch.linspace(-5, 5, 100001, dtype=torch.float64)[:, None]
    ref = grid[dist.log_prob(grid).argmax()]
    mode = mixture_mode(dist)
    assert abs(mode.item() - ref.item()) < 0.01


def test_act_modes_and_bad_input(setup):
    pol, _ = setup
    x = torch.zeros(3, 2, dtype=torch.float64)
    torch.testing.assert_close(pol.act(x, "mean"), pol.mean(x))
    torch.testing.assert_close(pol.act(x, ActionMode.MOST_LIKELY), pol.most_likely(x))
    assert pol.act(x, "sample", torch.Generator().manual_seed(0)).shape == (3, 2)
    with pytest.raises(ValueError, match="mode must be one of"):
        pol.act(x, "greedy")
    with pytest.raises(ValueError, match="x must have shape"):
        pol.mean(torch.zeros(3, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="NaN"):
        pol.mean(torch.full((1, 2), float("nan"), dtype=torch.float64))
    with pytest.raises(ValueError, match="dim_x"):
        BGMMPolicy(pol.bgmm, 4)
    with pytest.raises(ValueError, match="fitted"):
        BGMMPolicy(BayesianGMM(2), 1)
    with pytest.raises(ValueError, match="share N"):
        BGMMPolicy.fit(torch.zeros(5, 2, dtype=torch.float64), torch.zeros(4, 2, dtype=torch.float64))
