"""Gaussian algebra vs independent references (scipy.stats, plain numpy written here)."""

import math

import numpy as np
import pytest
import torch
from scipy import stats

from anticipatory.lfd.distributions import Gaussian, GaussianMixture, StudentTMixture

DT = torch.float64


def _spd(n, batch=(), seed=0, jitter=1.0):
    g = torch.Generator().manual_seed(seed)
    A = torch.randn(*batch, n, n, dtype=DT, generator=g)
    return A @ A.transpose(-1, -2) / n + jitter * torch.eye(n, dtype=DT)


def _randn(*shape, seed=0):
    return torch.randn(*shape, dtype=DT, generator=torch.Generator().manual_seed(seed))


# ---------------------------------------------------------------- numpy references
def np_condition(m, S, i, x):
    o = [k for k in range(len(m)) if k not in i]
    Sii = S[np.ix_(i, i)]
    Soi = S[np.ix_(o, i)]
    mean = m[o] + Soi @ np.linalg.solve(Sii, x - m[i])
    cov = S[np.ix_(o, o)] - Soi @ np.linalg.solve(Sii, Soi.T)
    return mean, cov


def np_gmr(w, ms, Ss, i, x):
    K = len(w)
    lik = np.array([w[k] * stats.multivariate_normal(ms[k][i], Ss[k][np.ix_(i, i)]).pdf(x) for k in range(K)])
    resp = lik / lik.sum()
    parts = [np_condition(ms[k], Ss[k], i, x) for k in range(K)]
    return resp, parts


# ---------------------------------------------------------------- Gaussian
def test_gaussian_log_prob_vs_scipy():
    m, S = _randn(3, 4), _spd(4, (3,))
    x = _randn(6, 3, 4, seed=1)
    lp = Gaussian(m, cov=S).log_prob(x)
    ref = np.array(
        [
            [stats.multivariate_normal(m[b].numpy(), S[b].numpy()).logpdf(x[s, b].numpy()) for b in range(3)]
            for s in range(6)
        ]
    )
    np.testing.assert_allclose(lp.numpy(), ref, rtol=1e-12, atol=1e-12)
    # scale_tril construction gives the same density
    lp2 = Gaussian(m, scale_tril=torch.linalg.cholesky(S)).log_prob(x)
    np.testing.assert_allclose(lp2.numpy(), ref, rtol=1e-12, atol=1e-12)


def test_gaussian_entropy_vs_scipy():
    m, S = _randn(2, 3), _spd(3, (2,))
    ent = Gaussian(m, cov=S).entropy()
    ref = [stats.multivariate_normal(m[b].numpy(), S[b].numpy()).entropy() for b in range(2)]
    np.testing.assert_allclose(ent.numpy(), ref, rtol=1e-12)


def test_gaussian_condition_vs_numpy():
    m, S = _randn(5), _spd(5, seed=3)
    i = [3, 0]
    x = _randn(7, 2, seed=4)
    c = Gaussian(m, cov=S).condition(i, x)
    assert c.batch_shape == (7,) and c.dim == 3
    for s in range(7):
        mean, cov = np_condition(m.numpy(), S.numpy(), i, x[s].numpy())
        np.testing.assert_allclose(c.mean[s].numpy(), mean, atol=1e-12)
        np.testing.assert_allclose(c.cov[s].numpy(), cov, atol=1e-12)


def test_gaussian_marginal_and_affine():
    m, S = _randn(4), _spd(4, seed=5)
    mg = Gaussian(m, cov=S).marginal([2, 1])
    np.testing.assert_allclose(mg.mean.numpy(), m.numpy()[[2, 1]])
    np.testing.assert_allclose(mg.cov.numpy(), S.numpy()[np.ix_([2, 1], [2, 1])])
    A, b = _randn(2, 4, seed=6), _randn(2, seed=7)
    af = Gaussian(m, cov=S).affine(A, b)
    np.testing.assert_allclose(af.mean.numpy(), A.numpy() @ m.numpy() + b.numpy(), atol=1e-12)
    np.testing.assert_allclose(af.cov.numpy(), A.numpy() @ S.numpy() @ A.numpy().T, atol=1e-12)


def test_gaussian_product_vs_precision_form():
    m1, S1 = _randn(3, seed=1), _spd(3, seed=1)
    m2, S2 = _randn(3, seed=2), _spd(3, seed=2)
    p = Gaussian(m1, cov=S1).product(Gaussian(m2, cov=S2))
    P1, P2 = np.linalg.inv(S1.numpy()), np.linalg.inv(S2.numpy())
    cov = np.linalg.inv(P1 + P2)
    mean = cov @ (P1 @ m1.numpy() + P2 @ m2.numpy())
    np.testing.assert_allclose(p.cov.numpy(), cov, atol=1e-12)
    np.testing.assert_allclose(p.mean.numpy(), mean, atol=1e-12)
    # normaliser: ∫ N1 N2 = N(m1 | m2, S1 + S2)
    ref = stats.multivariate_normal(m2.numpy(), (S1 + S2).numpy()).logpdf(m1.numpy())
    np.testing.assert_allclose(Gaussian(m1, cov=S1).log_product_normaliser(Gaussian(m2, cov=S2)).item(), ref)


def test_gaussian_sample_moments():
    m, S = _randn(3, seed=8), _spd(3, seed=8)
    n = 200_000
    x = Gaussian(m, cov=S).sample(n, generator=torch.Generator().manual_seed(0))
    # standard error of a mean is σ/√n; 5σ band keeps the test deterministic-safe under the fixed seed
    se = torch.sqrt(S.diagonal() / n)
    assert (x.mean(0) - m).abs().le(5 * se).all()
    emp = torch.cov(x.T)
    # var of a sample covariance entry ≈ (S_ii S_jj + S_ij²)/n
    se_cov = torch.sqrt((S.diagonal()[:, None] * S.diagonal()[None] + S**2) / n)
    assert (emp - S).abs().le(5 * se_cov).all()


def test_gaussian_batched_equals_loop():
    m, S = _randn(4, 3, seed=2), _spd(3, (4,), seed=2)
    x = _randn(4, 1, seed=3)
    g = Gaussian(m, cov=S)
    c = g.condition([1], x)
    for b in range(4):
        cb = Gaussian(m[b], cov=S[b]).condition([1], x[b])
        torch.testing.assert_close(c.mean[b], cb.mean)
        torch.testing.assert_close(c.cov[b], cb.cov)
        torch.testing.assert_close(
            g.log_prob(x.expand(4, 3))[b], Gaussian(m[b], cov=S[b]).log_prob(x[b].expand(3))
        )


def test_gaussian_gradcheck():
    m, S0 = _randn(3, seed=1).requires_grad_(), _spd(3, seed=1)
    A = torch.linalg.cholesky(S0).clone().requires_grad_()
    x = _randn(2, 3, seed=2)
    xin = _randn(1, seed=3).requires_grad_()

    def lp(m, A):
        return Gaussian(m, cov=A @ A.T + 0.1 * torch.eye(3, dtype=DT)).log_prob(x)

    def cond(m, A, xin):
        c = Gaussian(m, cov=A @ A.T + 0.1 * torch.eye(3, dtype=DT)).condition([1], xin)
        return c.mean, c.cov

    assert torch.autograd.gradcheck(lp, (m, A))
    assert torch.autograd.gradcheck(cond, (m, A, xin))


# ---------------------------------------------------------------- GaussianMixture
def _gmm(K=3, D=3, batch=(), seed=0):
    w = torch.softmax(_randn(*batch, K, seed=seed), -1)
    return w, _randn(*batch, K, D, seed=seed + 1) * 2, _spd(D, (*batch, K), seed=seed + 2)


def test_gmm_log_prob_vs_scipy():
    w, ms, Ss = _gmm()
    gmm = GaussianMixture.from_params(ms, Ss, weights=w)
    x = _randn(5, 3, seed=9)
    ref = [
        np.log(
            sum(
                w[k].item() * stats.multivariate_normal(ms[k].numpy(), Ss[k].numpy()).pdf(x[s].numpy())
                for k in range(3)
            )
        )
        for s in range(5)
    ]
    np.testing.assert_allclose(gmm.log_prob(x).numpy(), ref, rtol=1e-11)


def test_gmr_vs_numpy():
    w, ms, Ss = _gmm(K=4, D=4, seed=3)
    gmm = GaussianMixture.from_params(ms, Ss, weights=w)
    i = [0, 2]
    x = _randn(6, 2, seed=11)
    c = gmm.condition(i, x)
    for s in range(6):
        resp, parts = np_gmr(w.numpy(), ms.numpy(), Ss.numpy(), i, x[s].numpy())
        np.testing.assert_allclose(c.weights[s].numpy(), resp, rtol=1e-10, atol=1e-14)
        for k in range(4):
            np.testing.assert_allclose(c.means[s, k].numpy(), parts[k][0], atol=1e-11)
            np.testing.assert_allclose(c.covs[s, k].numpy(), parts[k][1], atol=1e-11)


def test_gmm_product_vs_numpy():
    w, ms, Ss = _gmm(K=3, D=2, seed=5)
    gmm = GaussianMixture.from_params(ms, Ss, weights=w)
    m, S = _randn(2, seed=20), _spd(2, seed=21)
    p = gmm.product(Gaussian(m, cov=S))
    lik = np.array(
        [
            w[k].item() * stats.multivariate_normal(m.numpy(), (Ss[k] + S).numpy()).pdf(ms[k].numpy())
            for k in range(3)
        ]
    )
    np.testing.assert_allclose(p.weights.numpy(), lik / lik.sum(), rtol=1e-11)
    P = np.linalg.inv(S.numpy())
    for k in range(3):
        Pk = np.linalg.inv(Ss[k].numpy())
        cov = np.linalg.inv(Pk + P)
        np.testing.assert_allclose(p.covs[k].numpy(), cov, atol=1e-12)
        np.testing.assert_allclose(p.means[k].numpy(), cov @ (Pk @ ms[k].numpy() + P @ m.numpy()), atol=1e-12)


def test_gmm_moment_match_and_sampling():
    w, ms, Ss = _gmm(K=3, D=2, seed=7)
    gmm = GaussianMixture.from_params(ms, Ss, weights=w)
    mean = (w[:, None] * ms).sum(0)
    cov = sum(w[k] * (Ss[k] + torch.outer(ms[k] - mean, ms[k] - mean)) for k in range(3))
    mm = gmm.moment_match()
    torch.testing.assert_close(mm.mean, mean)
    torch.testing.assert_close(mm.cov, cov)
    n = 200_000
    x = gmm.sample(n, generator=torch.Generator().manual_seed(1))
    se = torch.sqrt(cov.diagonal() / n)
    assert (x.mean(0) - mean).abs().le(5 * se).all()
    assert torch.allclose(torch.cov(x.T), cov, rtol=0.03, atol=0.03)


def test_gmm_batched_equals_loop():
    w, ms, Ss = _gmm(K=2, D=3, batch=(3,), seed=2)
    gmm = GaussianMixture.from_params(ms, Ss, weights=w)
    x = _randn(3, 1, seed=5)
    c = gmm.condition([2], x)
    for b in range(3):
        cb = GaussianMixture.from_params(ms[b], Ss[b], weights=w[b]).condition([2], x[b])
        torch.testing.assert_close(c.weights[b], cb.weights)
        torch.testing.assert_close(c.means[b], cb.means)
        torch.testing.assert_close(c.covs[b], cb.covs)


def test_gmm_gradcheck_condition():
    w, ms, Ss = _gmm(K=2, D=3, seed=4)
    ms = ms.clone().requires_grad_()
    x = _randn(1, seed=6).requires_grad_()

    def f(ms, x):
        c = GaussianMixture.from_params(ms, Ss, weights=w).condition([0], x)
        return c.weights, c.means

    assert torch.autograd.gradcheck(f, (ms, x))


# ---------------------------------------------------------------- StudentTMixture
def _tmm(K=2, D=3, seed=0):
    w = torch.softmax(_randn(K, seed=seed), -1)
    return (
        w,
        _randn(K, D, seed=seed + 1),
        _spd(D, (K,), seed=seed + 2),
        torch.tensor([4.5, 7.0][:K], dtype=DT),
    )


def test_t_log_prob_vs_scipy():
    w, loc, scale, df = _tmm()
    t = StudentTMixture(w.log(), loc, df, scale=scale)
    x = _randn(5, 3, seed=3)
    ref = [
        np.log(
            sum(
                w[k].item()
                * stats.multivariate_t(loc[k].numpy(), scale[k].numpy(), df=df[k].item()).pdf(x[s].numpy())
                for k in range(2)
            )
        )
        for s in range(5)
    ]
    np.testing.assert_allclose(t.log_prob(x).numpy(), ref, rtol=1e-11)


def test_t_conditional_is_joint_over_marginal():
    """p(x_o | x_i) = p(x_i, x_o) / p(x_i) for a single multivariate t (scipy reference)."""
    _, loc, scale, df = _tmm(K=1, D=4, seed=5)
    i, o = [1, 3], [0, 2]
    t = StudentTMixture(torch.zeros(1, dtype=DT), loc, df, scale=scale)
    x = _randn(8, 4, seed=6)
    c = t.condition(i, x[:, i])
    joint = stats.multivariate_t(loc[0].numpy(), scale[0].numpy(), df=df[0].item())
    marg = stats.multivariate_t(loc[0].numpy()[i], scale[0].numpy()[np.ix_(i, i)], df=df[0].item())
    for s in range(8):
        ref = joint.logpdf(x[s].numpy()) - marg.logpdf(x[s].numpy()[i])
        np.testing.assert_allclose(c[s].log_prob(x[s, o]).item(), ref, rtol=1e-10)


def test_t_mixture_conditional_weights_and_split():
    w, loc, scale, df = _tmm(K=2, D=3, seed=8)
    t = StudentTMixture(w.log(), loc, df, scale=scale)
    x = _randn(4, 1, seed=9)
    parts = t.conditional_parts([2], x)
    for s in range(4):
        lik = np.array(
            [
                w[k].item()
                * stats.multivariate_t(loc[k, 2:].numpy(), scale[k, 2:, 2:].numpy(), df=df[k].item()).pdf(
                    x[s].numpy()
                )
                for k in range(2)
            ]
        )
        np.testing.assert_allclose(parts.log_weights[s].exp().numpy(), lik / lik.sum(), rtol=1e-10)
    torch.testing.assert_close(parts.aleatoric_scale() + parts.epistemic_scale(), parts.scale())
    torch.testing.assert_close(parts.df_out, df.expand(4, 2) + 1)


def test_t_to_gaussian_mixture_moment_matching():
    w, loc, scale, df = _tmm()
    gm = StudentTMixture(w.log(), loc, df, scale=scale).to_gaussian_mixture()
    for k in range(2):
        # scipy has no t covariance: estimate it from 400k scipy samples (df > 4 so the
        # sample covariance has finite variance; a 5% band is many standard errors wide).
        draws = stats.multivariate_t(loc[k].numpy(), scale[k].numpy(), df=df[k].item()).rvs(
            size=400_000, random_state=k
        )
        ref_cov = np.cov(draws.T)
        np.testing.assert_allclose(gm.covs[k].numpy(), ref_cov, rtol=0.05, atol=0.02)
        np.testing.assert_allclose(gm.means[k].numpy(), loc[k].numpy())
    with pytest.raises(ValueError, match="df > 2"):
        StudentTMixture(w.log(), loc, torch.tensor([2.0, 3.0], dtype=DT), scale=scale).to_gaussian_mixture()


def test_t_condition_gradcheck():
    w, loc, scale, df = _tmm(K=2, D=3, seed=10)
    x = _randn(2, seed=11).requires_grad_()
    loc = loc.clone().requires_grad_()

    def f(loc, x):
        p = StudentTMixture(w.log(), loc, df, scale=scale).conditional_parts([0, 1], x)
        return p.log_weights, p.loc, p.epistemic_scale()

    assert torch.autograd.gradcheck(f, (loc, x))


# ---------------------------------------------------------------- bad input
def test_bad_input_errors():
    m, S = _randn(3), _spd(3)
    with pytest.raises(ValueError, match="cov has shape"):
        Gaussian(m, cov=_spd(2))
    with pytest.raises(ValueError, match="cov must be symmetric positive semidefinite"):
        Gaussian(m, cov=-S)
    with pytest.raises(ValueError, match="cov must be symmetric"):
        Gaussian(m, cov=S + torch.triu(torch.ones(3, 3, dtype=DT), 1))
    with pytest.raises(ValueError, match="mean contains NaN"):
        Gaussian(torch.full((3,), math.nan, dtype=DT), cov=S)
    with pytest.raises(ValueError, match="exactly one"):
        Gaussian(m)
    with pytest.raises(ValueError, match="x must have shape"):
        Gaussian(m, cov=S).log_prob(torch.zeros(2, dtype=DT))
    with pytest.raises(ValueError, match="x contains NaN"):
        Gaussian(m, cov=S).log_prob(torch.full((3,), math.nan, dtype=DT))
    with pytest.raises(ValueError, match="idx_in indices"):
        Gaussian(m, cov=S).condition([5], torch.zeros(1, dtype=DT))
    with pytest.raises(ValueError, match="x_in must have shape"):
        Gaussian(m, cov=S).condition([0], torch.zeros(2, dtype=DT))
    with pytest.raises(TypeError, match="idx must contain only ints"):
        Gaussian(m, cov=S).marginal([0.5])
    with pytest.raises(ValueError, match="weights must be non-negative"):
        GaussianMixture.from_params(_randn(2, 3), _spd(3, (2,)), weights=torch.tensor([1.5, -0.5], dtype=DT))
    with pytest.raises(ValueError, match="log_weights has K = 3"):
        GaussianMixture(torch.zeros(3, dtype=DT), Gaussian(_randn(2, 3), cov=_spd(3, (2,))))
    with pytest.raises(ValueError, match="df must be positive"):
        StudentTMixture(
            torch.zeros(2, dtype=DT), _randn(2, 3), torch.tensor([-1.0, 3.0], dtype=DT), scale=_spd(3, (2,))
        )


def test_gaussian_inputs_of_issue_24():
    """Reproductions: the upper triangle of scale_tril was dropped silently, D = 0 gave an
    IndexError, a zero covariance was accepted with an inconsistent log_prob (+729.6 at the mean)."""
    m = torch.zeros(2, dtype=DT)
    with pytest.raises(ValueError, match="scale_tril must be lower triangular"):
        Gaussian(m, scale_tril=torch.tensor([[1.0, 1.0], [0.0, 1.0]], dtype=DT))
    with pytest.raises(ValueError, match="mean must have shape \\(\\*B, D\\) with D >= 1"):
        Gaussian(torch.zeros(0, dtype=DT), cov=torch.zeros(0, 0, dtype=DT))
    with pytest.raises(ValueError, match="mean must have shape \\(\\*B, D\\) with D >= 1"):
        Gaussian(torch.zeros(3, 0, dtype=DT), scale_tril=torch.zeros(3, 0, 0, dtype=DT))
    with pytest.raises(ValueError, match="cov is zero"):
        Gaussian(m, cov=torch.zeros(2, 2, dtype=DT))
    with pytest.raises(ValueError, match="cov is zero"):  # one zero covariance in a batch
        Gaussian(torch.zeros(2, 2, dtype=DT), cov=torch.stack([torch.eye(2, dtype=DT), torch.zeros(2, 2, dtype=DT)]))
    # still accepted: a lower-triangular factor, a singular PSD covariance (documented: jittered density)
    L = torch.tensor([[1.0, 0.0], [1.0, 1.0]], dtype=DT)
    g = Gaussian(m, scale_tril=L)
    np.testing.assert_allclose(g.cov.numpy(), (L @ L.T).numpy())
    Gaussian(m, cov=torch.diag(torch.tensor([1.0, 0.0], dtype=DT)))


# ---------------------------------------------------------------- linear observations
def test_condition_linear_gaussian_vs_numpy_kalman():
    from anticipatory.lfd.distributions import condition_linear_gaussian

    w, ms, Ss = _gmm(K=2, D=4, seed=12)
    H, y, R = _randn(2, 4, seed=13), _randn(2, seed=14), _spd(2, seed=15, jitter=0.1)
    lw, m2, S2, log_ev, G = condition_linear_gaussian(w.log(), ms, Ss, H, y, R, return_gain=True)
    Hn, yn, Rn = H.numpy(), y.numpy(), R.numpy()
    ev = []
    for k in range(2):
        Sk, mk = Ss[k].numpy(), ms[k].numpy()
        Sy = Hn @ Sk @ Hn.T + Rn
        gain = Sk @ Hn.T @ np.linalg.inv(Sy)
        np.testing.assert_allclose(G[k].numpy(), gain, atol=1e-12)
        np.testing.assert_allclose(m2[k].numpy(), mk + gain @ (yn - Hn @ mk), atol=1e-12)
        np.testing.assert_allclose(S2[k].numpy(), Sk - gain @ Hn @ Sk, atol=1e-12)
        ev.append(stats.multivariate_normal(Hn @ mk, Sy).logpdf(yn))
    np.testing.assert_allclose(log_ev.numpy(), ev, rtol=1e-12)
    post = w.numpy() * np.exp(ev)
    np.testing.assert_allclose(lw.exp().numpy(), post / post.sum(), rtol=1e-12)


def test_condition_linear_student_t_exact_observation_is_t_conditional():
    """With R = 0 and H a selection, the update is the multivariate-t conditional (scipy reference)."""
    from anticipatory.lfd.distributions import condition_linear_student_t

    _, loc, scale, df = _tmm(K=1, D=3, seed=16)
    H = torch.tensor([[0.0, 1.0, 0.0]], dtype=DT)
    y = torch.tensor([0.4], dtype=DT)
    lw, loc2, scale2, df2 = condition_linear_student_t(
        torch.zeros(1, dtype=DT), loc, scale, df, H, y, torch.zeros(1, 1, dtype=DT)
    )
    joint = stats.multivariate_t(loc[0].numpy(), scale[0].numpy(), df=df[0].item())
    marg = stats.multivariate_t(loc[0].numpy()[[1]], scale[0].numpy()[[1]][:, [1]], df=df[0].item())
    o = [0, 2]
    cond = StudentTMixture(lw, loc2[:, o], df2, scale=scale2[:, o][:, :, o])
    for z in _randn(4, 2, seed=17):
        x = np.array([z[0].item(), 0.4, z[1].item()])
        ref = joint.logpdf(x) - marg.logpdf(x[[1]])
        np.testing.assert_allclose(cond.log_prob(z).item(), ref, rtol=1e-10)


def test_t_mixture_sampling_vs_scipy_cdf():
    """Samples of a 1-D two-component t mixture follow its CDF (KS test against scipy)."""
    w = torch.tensor([0.3, 0.7], dtype=DT)
    loc = torch.tensor([[-1.0], [2.0]], dtype=DT)
    scale = torch.tensor([[[0.25]], [[1.0]]], dtype=DT)
    df = torch.tensor([3.0, 6.0], dtype=DT)
    x = StudentTMixture(w.log(), loc, df, scale=scale).sample(20_000, torch.Generator().manual_seed(3))
    assert x.shape == (20_000, 1)

    def cdf(v):
        return 0.3 * stats.t(df=3.0, loc=-1.0, scale=0.5).cdf(v) + 0.7 * stats.t(df=6.0, loc=2.0, scale=1.0).cdf(v)

    assert stats.kstest(x[:, 0].numpy(), cdf).pvalue > 1e-3
