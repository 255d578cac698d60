"""BayesianGMM against independent references: scikit-learn's fitted attributes turned into numpy /
scipy densities, scipy.stats.multivariate_t, closed forms."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from scipy.special import logsumexp
from scipy.stats import multivariate_t
from sklearn.mixture import BayesianGaussianMixture

from anticipatory.lfd.bgmm import BayesianGMM, WeightPrior, effective_components


def _data(n: int = 120, seed: int = 0) -> np.ndarray:
    """Three elongated clusters in 3D (a 2D input, a 1D output that depends linearly on it)."""
    rng = np.random.default_rng(seed)
    centers = np.array([[-2.0, 0.0], [1.5, 1.0], [0.5, -2.0]])
    x = np.concatenate([c + 0.3 * rng.standard_normal((n // 3, 2)) for c in centers])
    m = n // 3
    gain = np.array([1.0, 0.5])
    u = np.concatenate([(-(x[i * m : (i + 1) * m] - c) @ gain)[:, None] for i, c in enumerate(centers)])
    u = u + 0.05 * rng.standard_normal(u.shape)
    return np.concatenate([x, u], 1)


def _sk(X, weight_prior: str, k: int = 5, **kw) -> BayesianGaussianMixture:
    return BayesianGaussianMixture(
        n_components=k, weight_concentration_prior_type=weight_prior, random_state=0, **kw
    ).fit(X)


def _reference_components(skm: BayesianGaussianMixture):
    """Bishop (10.81) from scikit-learn's attributes, written independently in numpy."""
    D = skm.means_.shape[1]
    nu, beta = skm.degrees_of_freedom_, skm.mean_precision_
    df = nu + 1 - D
    # covariances_ = W⁻¹/ν  ⇒  (L_k)⁻¹ = (1+β)/((ν+1−D)β) · W⁻¹ = (1+β)ν/((ν+1−D)β) · covariances_
    shape = ((1 + beta) * nu / (df * beta))[:, None, None] * skm.covariances_
    return skm.weights_, skm.means_, shape, df


def _ref_logpdf(x: np.ndarray, w, loc, shape, df, idx=None) -> np.ndarray:
    idx = list(range(loc.shape[1])) if idx is None else idx
    terms = [
        np.log(w[k])
        + np.atleast_1d(multivariate_t(loc[k, idx], shape[k][np.ix_(idx, idx)], df=df[k]).logpdf(x))
        for k in range(len(w))
    ]
    return logsumexp(np.stack(terms), axis=0)


@pytest.fixture(scope="module")
def data() -> np.ndarray:
    return _data()


@pytest.fixture(scope="module", params=[p.value for p in WeightPrior])
def fitted(request, data):
    model = BayesianGMM(5, weight_prior=request.param, random_state=0, min_count=0).fit(torch.from_numpy(data))
    skm = _sk(data, request.param)
    return model, skm


def test_buffers_match_sklearn(fitted):
    model, skm = fitted
    assert model.n_fitted_components == 5 and model.dim == 3
    np.testing.assert_allclose(model.beta.numpy(), skm.mean_precision_, rtol=1e-10)
    np.testing.assert_allclose(model.nu.numpy(), skm.degrees_of_freedom_, rtol=1e-10)
    np.testing.assert_allclose(model.m.numpy(), skm.means_, rtol=1e-10, atol=1e-12)
    # W_k = (ν_k covariances_k)⁻¹
    W_ref = np.linalg.inv(skm.degrees_of_freedom_[:, None, None] * skm.covariances_)
    np.testing.assert_allclose(model.W.numpy(), W_ref, rtol=1e-7, atol=1e-9)
    # Eq. (7.2) for the Dirichlet distribution, expected stick-breaking weights for the DP.
    np.testing.assert_allclose(model.weights.numpy(), skm.weights_, rtol=1e-10, atol=1e-14)
    if skm.weight_concentration_prior_type == "dirichlet_process":
        assert model.alpha.shape == (5, 2)
        np.testing.assert_allclose(model.alpha[:, 0].numpy(), skm.weight_concentration_[0])
    else:
        assert model.alpha.shape == (5,)
        alpha = skm.weight_concentration_
        np.testing.assert_allclose(model.weights.numpy(), alpha / alpha.sum(), rtol=1e-10)


def test_predictive_density_vs_reference(fitted, data):
    model, skm = fitted
    w, loc, shape, df = _reference_components(skm)
    rng = np.random.default_rng(1)
    x = data[rng.choice(len(data), 10)] + rng.standard_normal((10, 3))
    ref = _ref_logpdf(x, w, loc, shape, df)
    pred = model.predictive()
    got = pred.log_prob(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(pred.df.numpy(), df)  # Eq. (7.3)
    np.testing.assert_allclose(pred.scale.numpy(), shape, rtol=1e-7, atol=1e-10)


def test_predictive_integrates_to_one_in_1d():
    rng = np.random.default_rng(3)
    X = np.concatenate([rng.normal(-2, 0.5, 30), rng.normal(1, 0.3, 30)])[:, None]
    model = BayesianGMM(3, random_state=0, min_count=0).fit(X)
    grid = torch.linspace(-30, 30, 200001, dtype=torch.float64)[:, None]
    p = model.predictive().log_prob(grid).exp()
    total = torch.trapezoid(p, grid[:, 0]).item()
    assert abs(total - 1.0) < 2e-3  # heavy t tails beyond ±30 hold the rest


def test_condition_vs_scipy_joint_over_marginal(fitted, data):
    model, skm = fitted
    w, loc, shape, df = _reference_components(skm)
    rng = np.random.default_rng(2)
    x = data[rng.choice(len(data), 8)] + 0.5 * rng.standard_normal((8, 3))
    in_idx = [0, 1]
    cond = model.condition(torch.from_numpy(x[:, in_idx]), in_idx)
    assert cond.batch_shape == (8,) and cond.dim == 1
    got = cond.log_prob(torch.from_numpy(x[:, [2]])).numpy()
    ref = _ref_logpdf(x, w, loc, shape, df) - _ref_logpdf(x[:, in_idx], w, loc, shape, df, in_idx)
    np.testing.assert_allclose(got, ref, rtol=1e-8, atol=1e-8)
    # dof of Eq. (7.8)
    np.testing.assert_allclose(cond.df.numpy(), np.broadcast_to(df + 2, (8, 5)))


def test_condition_other_split_and_batch_equals_loop(fitted, data):
    model, skm = fitted
    w, loc, shape, df = _reference_components(skm)
    in_idx = [2, 0]
    xq = torch.from_numpy(data[:6]).reshape(2, 3, 3) + 0.1
    cond = model.condition(xq[..., in_idx], in_idx)
    assert cond.batch_shape == (2, 3)
    lp = cond.log_prob(xq[..., [1]])
    for a in range(2):
        for b in range(3):
            single = model.condition(xq[a, b, in_idx], in_idx).log_prob(xq[a, b, [1]])
            torch.testing.assert_close(lp[a, b], single)
            x = xq[a, b].numpy()[None]
            ref = _ref_logpdf(x, w, loc, shape, df) - _ref_logpdf(x[:, in_idx], w, loc, shape, df, in_idx)
            np.testing.assert_allclose(lp[a, b].item(), ref[0], rtol=1e-8)


def test_decompose_sums_to_conditional_scale(fitted, data):
    model, _ = fitted
    in_idx = [0, 1]
    xq = torch.from_numpy(data[::7, :2] + 0.7)
    ale, epi = model.decompose(xq, in_idx)
    cond = model.condition(xq, in_idx)
    df_c = cond.df
    mm = (df_c / (df_c - 2))[..., None, None]
    torch.testing.assert_close(ale.covs + epi.covs, mm * cond.scale)  # Eq. (7.12)
    torch.testing.assert_close(ale.means, cond.loc)
    torch.testing.assert_close(ale.log_weights, cond.log_weights)
    torch.testing.assert_close(model.conditional_gmm(xq, in_idx).covs, ale.covs + epi.covs)


def test_decompose_closed_form_single_component():
    """K = 1 closed form: S, δ², ν from the predictive's own numpy parameters."""
    rng = np.random.default_rng(5)
    X = rng.multivariate_normal([0, 0, 0], [[1, 0.5, 0.2], [0.5, 1, 0.3], [0.2, 0.3, 0.5]], 40)
    model = BayesianGMM(1, random_state=0, min_count=0).fit(X)
    skm = _sk(X, "dirichlet_process", k=1)
    _, loc, shape, df = _reference_components(skm)
    L, m, nu = shape[0], loc[0], df[0]
    xi = np.array([0.7, -1.2])
    d = xi - m[:2]
    delta2 = d @ np.linalg.solve(L[:2, :2], d)
    S = L[2:, 2:] - L[2:, :2] @ np.linalg.solve(L[:2, :2], L[:2, 2:])
    nc = nu + 2
    ale, epi = model.decompose(torch.from_numpy(xi), [0, 1])
    np.testing.assert_allclose(ale.covs[0].numpy(), nc / (nc - 2) * nu / nc * S, rtol=1e-8)
    np.testing.assert_allclose(epi.covs[0].numpy(), nc / (nc - 2) * delta2 / nc * S, rtol=1e-8)
    mean_ref = m[2:] + L[2:, :2] @ np.linalg.solve(L[:2, :2], d)  # Eq. (7.9)
    np.testing.assert_allclose(ale.means[0].numpy(), mean_ref, rtol=1e-8)


def test_aleatoric_constant_epistemic_grows(fitted, data):
    model, _ = fitted
    in_idx = [0, 1]
    center = torch.from_numpy(data[:40, :2].mean(0))
    direction = torch.tensor([1.0, 0.3], dtype=torch.float64)
    xs = center + torch.linspace(0, 30, 16, dtype=torch.float64)[:, None] * direction
    ale, epi = model.decompose(xs, in_idx)
    # per-component aleatoric covariance does not depend on x_in
    torch.testing.assert_close(ale.covs, ale.covs[:1].expand_as(ale.covs))
    # the epistemic variance (mixture) grows away from the data
    var = epi.cov[..., 0, 0]
    assert bool((var[4:].diff() > 0).all())
    assert var[-1] > 100 * var[0]


def test_decompose_differentiable_gradcheck(fitted, data):
    model, _ = fitted
    u = torch.tensor([[0.1], [0.4]], dtype=torch.float64)

    def f(x):
        ale, epi = model.decompose(x, [0, 1])
        return epi.log_prob(u) + ale.log_prob(u)

    x = torch.from_numpy(data[[0, 50], :2] + 0.5).requires_grad_(True)
    assert torch.autograd.gradcheck(f, (x,))


def test_state_dict_round_trip(fitted, data):
    model, _ = fitted
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    fresh = BayesianGMM(5, weight_prior=model.weight_prior, min_count=0)
    assert not fresh.is_fitted
    fresh.load_state_dict(torch.load(buf, weights_only=True))
    x = torch.from_numpy(data[:5])
    torch.testing.assert_close(fresh.predictive().log_prob(x), model.predictive().log_prob(x))
    torch.testing.assert_close(fresh.W, model.W)


def test_component_cap_rule():
    assert effective_components(5, 20) == 5
    assert effective_components(5, 6) == 5
    assert effective_components(5, 5) == 4
    assert effective_components(5, 2) == 1
    assert effective_components(5, 1) == 1
    assert effective_components(3, 4) == 3
    X = _data(60)
    assert BayesianGMM(5, random_state=0, min_count=0).fit(X[:4]).n_fitted_components == 3  # 4 demos → 3
    assert BayesianGMM(5, random_state=0, min_count=0).fit(X, n_demos=3).n_fitted_components == 2  # 60 samples, 3 demos
    assert BayesianGMM(5, random_state=0, min_count=0).fit(X, n_demos=8).n_fitted_components == 5
    info = BayesianGMM(5, random_state=0, min_count=0).fit(X, n_demos=3).fit_info
    assert info.n_components == 2 and info.n_samples == 60 and info.n_demos == 3


def test_diagonal_covariance_prior_goes_to_sklearn():
    X = _data(60)
    std = np.array([0.1, 0.1, 1.0])
    model = BayesianGMM(4, prior_std=std, random_state=0, min_count=0).fit(X)
    skm = _sk(X, "dirichlet_process", k=4, covariance_prior=np.diag(std**2))
    np.testing.assert_allclose(model.m.numpy(), skm.means_, rtol=1e-10)
    np.testing.assert_allclose(model.weights.numpy(), skm.weights_, rtol=1e-10)
    model2 = BayesianGMM(4, covariance_prior=std**2, random_state=0, min_count=0).fit(X)
    torch.testing.assert_close(model2.W, model.W)


def test_dtype_follows_input():
    X = torch.from_numpy(_data(60)).float()
    model = BayesianGMM(3, random_state=0, min_count=0).fit(X)
    assert model.m.dtype == torch.float32
    assert model.condition(X[:4, :2], [0, 1]).loc.dtype == torch.float32


def test_bad_input():
    X = _data(60)
    with pytest.raises(ValueError, match="NaN"):
        Xn = X.copy()
        Xn[3, 1] = np.nan
        BayesianGMM(3).fit(Xn)
    with pytest.raises(ValueError, match=r"shape \(N, D\)"):
        BayesianGMM(3).fit(X[:, 0])
    with pytest.raises(ValueError, match="fewer than"):
        BayesianGMM(10).fit(X[:7])
    with pytest.raises(ValueError, match="n_demos"):
        BayesianGMM(3).fit(X[:7], n_demos=10)
    with pytest.raises(ValueError, match="weight_prior must be one of"):
        BayesianGMM(3, weight_prior="dirichlet")
    with pytest.raises(ValueError, match="n_components"):
        BayesianGMM(0)
    with pytest.raises(ValueError, match="prior_std"):
        BayesianGMM(3, prior_std=[1.0, -1.0, 1.0]).fit(X)
    with pytest.raises(ValueError, match="covariance_prior"):
        BayesianGMM(3, covariance_prior=np.ones((2, 2))).fit(X)
    with pytest.raises(RuntimeError, match="not fitted"):
        BayesianGMM(3).predictive()
    model = BayesianGMM(3, random_state=0, min_count=0).fit(X)
    xq = torch.zeros(4, 2, dtype=torch.float64)
    with pytest.raises(ValueError, match="x_in must have shape"):
        model.condition(torch.zeros(4, 3, dtype=torch.float64), [0, 1])
    with pytest.raises(ValueError, match="in_idx"):
        model.condition(xq, [0, 0])
    with pytest.raises(ValueError, match="in_idx"):
        model.condition(torch.zeros(4, 3, dtype=torch.float64), [0, 1, 2])
    with pytest.raises(ValueError, match="in_idx"):
        model.condition(xq, [0, 5])
    with pytest.raises(TypeError, match="in_idx"):
        model.condition(xq, 0)
    with pytest.raises(ValueError, match="NaN"):
        model.decompose(torch.full((4, 2), float("nan"), dtype=torch.float64), [0, 1])
    with pytest.raises(TypeError, match="x_in"):
        model.condition(np.zeros((4, 2)), [0, 1])


def test_decompose_rejects_infinite_covariance():
    # 1-D input with an empty component: conditional dof 1 + 1 = 2 → infinite covariance.
    rng = np.random.default_rng(0)
    X = np.concatenate([rng.normal(0, 1, (30, 1)), rng.normal(0, 1, (30, 1))], 1)
    model = BayesianGMM(5, random_state=0, min_count=0).fit(X)
    if bool(((model.nu + 1 - 2 + 1) <= 2).any()):
        with pytest.raises(ValueError, match="degrees of freedom"):
            model.decompose(torch.zeros(3, 1, dtype=torch.float64), [0])
    pruned = BayesianGMM(5, random_state=0, prune_below=0.05, min_count=0).fit(X)
    assert pruned.n_fitted_components < 5
    ale, epi = pruned.decompose(torch.zeros(3, 1, dtype=torch.float64), [0])
    assert bool(torch.isfinite(epi.covs).all())
