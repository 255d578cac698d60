"""Active-learning pieces against independent references: numpy Rényi entropies of the moment-matched
conditional built from scikit-learn's attributes, scipy's log-normal CDF and rotations, closed forms."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation
from scipy.special import logsumexp
from scipy.stats import lognorm, multivariate_normal, multivariate_t
from sklearn.mixture import BayesianGaussianMixture

from anticipatory.lfd.active import (
    InformationDensity,
    VariationalGMM,
    box_gaussian,
    box_signed_distance,
    clearance_log_density,
    closest_feasible,
    epistemic_entropy,
    fit_reverse_kl,
    joint_limit_log_density,
    quaternion_log_map,
    select_query,
    uncertainty_maps,
    upright_log_density,
)
from anticipatory.lfd.bgmm import BayesianGMM
from anticipatory.lfd.distributions import Gaussian, GaussianMixture

f64 = torch.float64
# scikit-learn's defaults, pinned so that a change of the library's BayesianGMM defaults cannot
# desynchronise the model from the scikit-learn reference below
SK_DEFAULTS = {"weight_prior": "dirichlet_process", "mean_precision_prior": 1.0, "max_iter": 100, "tol": 1e-3,
               "reg_covar": 1e-6, "n_init": 1, "init_params": "kmeans", "prune_below": 0.0,
               "min_count": 0.0}  # scikit-learn's posterior exactly (no pruning of prior-only components)


def _data(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = np.concatenate([rng.normal([-1, 0], 0.3, (60, 2)), rng.normal([1, 1], 0.3, (60, 2))])
    u = np.stack([-x[:, 0] + 0.1 * x[:, 1], np.sin(x[:, 0])], 1) + 0.05 * rng.standard_normal((120, 2))
    return np.concatenate([x, u], 1)


@pytest.fixture(scope="module")
def fitted():
    X = _data()
    model = BayesianGMM(3, random_state=0, **SK_DEFAULTS).fit(torch.from_numpy(X))
    return model, BayesianGaussianMixture(n_components=3, random_state=0).fit(X)


def _np_renyi2(w, means, covs) -> float:
    """Eq. (7.15) with (7.16) written as ∫N_iN_j = N(μ_i | μ_j, Σ_i + Σ_j), in numpy/scipy."""
    K = len(w)
    terms = [
        np.log(w[i]) + np.log(w[j]) + multivariate_normal(means[j], covs[i] + covs[j]).logpdf(means[i])
        for i in range(K)
        for j in range(K)
    ]
    return -logsumexp(terms)


def _np_parts(skm, xq):
    D = skm.means_.shape[1]
    nu, beta = skm.degrees_of_freedom_, skm.mean_precision_
    df = nu + 1 - D
    L = ((1 + beta) * nu / (df * beta))[:, None, None] * skm.covariances_
    i, o = [0, 1], [2, 3]
    lw, mu, ale, epi = [], [], [], []
    for k in range(len(df)):
        Lii, Loi, Loo = L[k][np.ix_(i, i)], L[k][np.ix_(o, i)], L[k][np.ix_(o, o)]
        d = xq - skm.means_[k, i]
        delta2 = d @ np.linalg.solve(Lii, d)
        lw.append(np.log(skm.weights_[k]) + multivariate_t(skm.means_[k, i], Lii, df=df[k]).logpdf(xq))
        mu.append(skm.means_[k, o] + Loi @ np.linalg.solve(Lii, d))
        S = Loo - Loi @ np.linalg.solve(Lii, Loi.T)
        nc = df[k] + 2
        ale.append(nc / (nc - 2) * df[k] / nc * S)
        epi.append(nc / (nc - 2) * delta2 / nc * S)
    lw = np.array(lw)
    w = np.exp(lw - logsumexp(lw))
    return w, np.array(mu), np.array(ale), np.array(epi)


def test_uncertainty_maps_vs_numpy(fitted):
    model, skm = fitted
    pts = np.array([[-1.0, 0.1], [0.0, 0.5], [3.0, -2.0]])
    maps = uncertainty_maps(model, torch.from_numpy(pts), [0, 1])
    for n, xq in enumerate(pts):
        w, mu, ale, epi = _np_parts(skm, xq)
        np.testing.assert_allclose(maps.aleatoric[n].item(), _np_renyi2(w, mu, ale), rtol=1e-7)
        np.testing.assert_allclose(maps.epistemic[n].item(), _np_renyi2(w, mu, epi), rtol=1e-7)
        np.testing.assert_allclose(maps.total[n].item(), _np_renyi2(w, mu, ale + epi), rtol=1e-7)


def test_epistemic_map_grows_away_from_data(fitted):
    """Fig. 7.2: the epistemic entropy increases away from the data; the aleatoric one does not."""
    model, _ = fitted
    r = torch.linspace(0, 20, 11, dtype=f64)
    xs = torch.tensor([1.0, 1.0], dtype=f64) + r[:, None] * torch.tensor([0.6, 0.8], dtype=f64)
    maps = uncertainty_maps(model, xs, [0, 1])
    assert bool((maps.epistemic[1:].diff() > 0).all())
    assert maps.epistemic[-1] - maps.epistemic[0] > 5.0
    assert (maps.aleatoric.max() - maps.aleatoric.min()) < 0.5 * (maps.epistemic[-1] - maps.epistemic[0])
    assert bool((maps.total >= torch.maximum(maps.aleatoric, maps.epistemic) - 1e-9).all())


def test_gradcheck_epistemic_entropy(fitted):
    model, _ = fitted
    x = torch.tensor([[0.3, -0.4], [1.5, 2.0]], dtype=f64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda z: epistemic_entropy(model, z, [0, 1]), (x,))


def test_information_density_terms(fitted):
    model, _ = fitted
    low, high = torch.tensor([-3.0, -2.0], dtype=f64), torch.tensor([3.0, 4.0], dtype=f64)
    p_sim = box_gaussian(low, high)
    torch.testing.assert_close(p_sim.mean, torch.tensor([0.0, 1.0], dtype=f64))
    torch.testing.assert_close(p_sim.cov.diagonal(), torch.tensor([36.0, 36.0], dtype=f64) / 12)
    extra = lambda x: -(x[..., 0] ** 2)  # noqa: E731
    f = InformationDensity(model, [0, 1], p_sim, beta=2.0, extra=[extra])
    x = torch.tensor([[0.5, 0.2], [2.0, -1.0]], dtype=f64)
    ref = (
        epistemic_entropy(model, x, [0, 1])
        + 2.0 * torch.from_numpy(multivariate_normal([0, 1], np.diag([3.0, 3.0])).logpdf(x.numpy()))
        - x[:, 0] ** 2
    )
    torch.testing.assert_close(f(x), ref)
    torch.testing.assert_close(f.cost(x), -ref)
    with pytest.raises(ValueError, match="beta"):
        InformationDensity(model, [0, 1], p_sim, beta=-1.0)
    with pytest.raises(ValueError, match="p_sim"):
        InformationDensity(model, [0, 1], box_gaussian(low[:1], high[:1]))
    with pytest.raises(ValueError, match="high > low"):
        box_gaussian(high, low)


def _two_gaussians():
    w = torch.tensor([0.3, 0.7], dtype=f64)
    m = torch.tensor([[-3.0, 0.0], [2.0, 1.0]], dtype=f64)
    S = torch.tensor([[[0.5, 0.2], [0.2, 0.4]], [[0.3, -0.1], [-0.1, 0.6]]], dtype=f64)
    return GaussianMixture.from_params(m, S, weights=w)


def test_reverse_kl_recovers_two_gaussians():
    target = _two_gaussians()
    g = torch.Generator().manual_seed(0)
    q = VariationalGMM(torch.tensor([[-1.5, 1.0], [1.0, -0.5]], dtype=f64), std=1.0)
    kw = {"n_steps": 600, "n_samples": 32, "lr": 0.05, "generator": g}
    res = fit_reverse_kl(q, lambda x: target.log_prob(x) + 3.0, **kw)
    d = q.distribution()
    order = d.means[:, 0].argsort()
    torch.testing.assert_close(d.weights[order], target.weights, atol=0.03, rtol=0)
    torch.testing.assert_close(d.means[order], target.means, atol=0.08, rtol=0)
    torch.testing.assert_close(d.covs[order], target.covs, atol=0.08, rtol=0)
    # the KL estimate (up to log Z = 3) approaches 0 and the monitor tracks q's Rényi entropy
    assert abs(np.mean(res.loss[-50:]) + 3.0) < 0.05
    assert abs(res.entropy[-1] - q.entropy().item()) < 0.05
    # warm start from the fitted q: converges (plateau) in fewer steps than from scratch
    warm = fit_reverse_kl(q.copy(), lambda x: target.log_prob(x), **kw)
    assert warm.converged and warm.n_steps < res.n_steps


def test_select_query_and_closest_feasible():
    gmm = _two_gaussians()
    torch.testing.assert_close(select_query(gmm), gmm.means[1])
    feasible = lambda x: x[..., 0] < 0.95  # noqa: E731
    ax = torch.linspace(-4, 4, 81, dtype=f64)
    cand = torch.stack(torch.meshgrid(ax, ax, indexing="ij"), -1).reshape(-1, 2)
    q = select_query(gmm, feasible=feasible, candidates=cand)
    torch.testing.assert_close(q, torch.tensor([0.9, 1.0], dtype=f64))
    torch.testing.assert_close(closest_feasible(gmm.means[0], feasible, cand), gmm.means[0])
    proj = select_query(gmm, project=lambda x: x.clamp(max=0.5))
    torch.testing.assert_close(proj, torch.tensor([0.5, 0.5], dtype=f64))
    with pytest.raises(ValueError, match="candidates"):
        select_query(gmm, feasible=feasible)
    with pytest.raises(ValueError, match="no feasible"):
        closest_feasible(gmm.means[1], lambda x: x[..., 0] > 10, cand)


def test_joint_limit_density_vs_scipy_lognormal():
    lower = torch.tensor([-2.0, -1.0, 0.0], dtype=f64)
    upper = torch.tensor([2.0, 1.5, 3.0], dtype=f64)
    q = torch.tensor([[0.0, 0.2, 1.0], [1.9, -0.95, 2.5]], dtype=f64)
    got = joint_limit_log_density(q, lower, upper, margin=0.1, sigma=0.5)
    dist = lognorm(s=0.5, scale=0.1)
    ref = (dist.logcdf((q - lower).numpy()) + dist.logcdf((upper - q).numpy())).sum(-1)
    np.testing.assert_allclose(got.numpy(), ref, rtol=1e-6)
    # outside a limit (even far): finite, much lower, gradient pointing back inside, continuous
    x = torch.tensor([[2.1, 0.0, 1.0], [50.0, 0.0, 1.0]], dtype=f64, requires_grad=True)
    val = joint_limit_log_density(x, lower, upper)
    val.sum().backward()
    assert torch.isfinite(val).all() and val[0].item() < ref.min() - 10 and val[1] < val[0]
    assert bool((x.grad[:, 0] < 0).all())
    eps = 0.1 * np.exp(-1.5)  # the knee: margin · exp(−3σ)
    y = torch.tensor([[2.0 - eps - 1e-9, 0.0, 1.0], [2.0 - eps + 1e-9, 0.0, 1.0]], dtype=f64)
    v = joint_limit_log_density(y, lower, upper)
    assert abs(v[0] - v[1]).item() < 1e-5
    xg = torch.tensor([[1.97, 0.3, 1.0], [2.3, -1.2, 0.5]], dtype=f64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda z: joint_limit_log_density(z, lower, upper), (xg,))
    with pytest.raises(ValueError, match="must agree"):
        joint_limit_log_density(q, lower[:2], upper)


def test_box_signed_distance_vs_brute_force():
    """Outside: the distance to the nearest of dense boundary samples; inside: minus it."""
    low = torch.tensor([[0.0, 0.0, 0.0], [2.0, -1.0, 0.5]], dtype=f64)
    high = torch.tensor([[1.0, 2.0, 0.5], [3.0, 1.0, 1.0]], dtype=f64)
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.uniform(-1, 4, (200, 3)))
    got = box_signed_distance(x, low, high).numpy()
    g = np.linspace(0, 1, 41)
    for r in range(2):
        lo, hi = low[r].numpy(), high[r].numpy()
        faces = []
        for a in range(3):
            b, c = [i for i in range(3) if i != a]
            u, v = np.meshgrid(g, g)
            for side in (lo[a], hi[a]):
                f = np.zeros((u.size, 3))
                f[:, a] = side
                f[:, b] = lo[b] + u.ravel() * (hi[b] - lo[b])
                f[:, c] = lo[c] + v.ravel() * (hi[c] - lo[c])
                faces.append(f)
        pts = np.concatenate(faces)
        dist = np.linalg.norm(x.numpy()[:, None] - pts[None], axis=-1).min(1)
        inside = np.all((x.numpy() > lo) & (x.numpy() < hi), axis=1)
        ref = np.where(inside, -dist, dist)
        step = np.max(hi - lo) / 40
        np.testing.assert_allclose(got[:, r], ref, atol=step)
        assert inside.any() and (~inside).any()
    xg = torch.tensor([[1.5, 0.3, 0.2], [0.4, 1.1, 0.3]], dtype=f64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda z: box_signed_distance(z, low, high), (xg,))
    with pytest.raises(ValueError, match="must agree"):
        box_signed_distance(x[:, :2], low, high)
    with pytest.raises(ValueError, match="high must be"):
        box_signed_distance(x, high, low)


def test_clearance_density_vs_scipy_lognormal():
    dist = lognorm(s=0.5, scale=0.2)
    d = torch.tensor([0.15, 0.2, 0.6, 3.0], dtype=f64)
    got = clearance_log_density(d, margin=0.2, sigma=0.5)
    np.testing.assert_allclose(got.numpy(), dist.logcdf(d.numpy()), rtol=1e-6)
    assert abs(got[1].item() - np.log(0.5)) < 1e-9  # ½ at the margin
    # violated (d < 0): finite, linear continuation with a positive slope (back to d > 0)
    v = torch.tensor([-1.0, -0.5, 0.0], dtype=f64, requires_grad=True)
    out = clearance_log_density(v, margin=0.2, sigma=0.5)
    out.sum().backward()
    assert torch.isfinite(out).all() and bool((out.diff() > 0).all())
    torch.testing.assert_close(v.grad[0], v.grad[1])
    assert v.grad[0].item() > 100
    with pytest.raises(TypeError, match="distance"):
        clearance_log_density(np.zeros(3))
    with pytest.raises(ValueError, match="positive"):
        clearance_log_density(d, margin=0.0)


@pytest.mark.parametrize("scale", [1e-2, 1.0, 1e2])
def test_epistemic_entropy_lowest_at_demonstrated_states_at_any_scale(scale):
    """scikit-learn's default priors (mean prior at the data mean, W₀⁻¹ the data covariance) are
    data-derived: rescaling the data shifts every H₂ᵉᵖ by D_out·log(scale) (the 2-D Gaussian entropy
    shift) and keeps it lower at demonstrated states than away from them (checked against the
    numpy reference of the moment-matched epistemic mixture, independent of the library)."""
    X = _data(3)
    skm = BayesianGaussianMixture(n_components=3, random_state=0).fit(X * scale)
    demo = X[::10, :2] * scale
    far = np.array([[-3.0, 3.0], [3.0, -2.0], [0.0, 4.0]]) * scale
    h = []
    for xq in np.concatenate([demo, far]):
        w, mu, _, epi = _np_parts(skm, xq)
        h.append(_np_renyi2(w, mu, epi))
    h = np.asarray(h) - 2 * np.log(scale)  # H₂ of a 2-D output shifts by 2 log(scale)
    assert h[: len(demo)].max() < h[len(demo) :].min()
    model = BayesianGMM(3, random_state=0, **SK_DEFAULTS).fit(torch.from_numpy(X * scale))
    got = epistemic_entropy(model, torch.from_numpy(np.concatenate([demo, far])), [0, 1]).numpy()
    np.testing.assert_allclose(got - 2 * np.log(scale), h, rtol=1e-6, atol=1e-6)


def test_quaternion_log_map_vs_scipy_and_upright():
    rng = np.random.default_rng(0)
    R_ref = Rotation.from_euler("xyz", [np.pi, 0.0, 0.3])
    Rs = Rotation.random(6, random_state=1)
    q_ref = torch.from_numpy(R_ref.as_quat())  # scipy uses xyzw, as PyBullet
    qs = torch.from_numpy(Rs.as_quat() * rng.choice([-1, 1], (6, 1)))  # either hemisphere
    u = quaternion_log_map(q_ref, qs)
    ref = (R_ref.inv() * Rs).as_rotvec()
    np.testing.assert_allclose(u.numpy(), ref, atol=1e-9)
    # yaw about the reference's own z axis is free with a large std, tilt is penalised
    std = torch.tensor([0.2, 0.2, 100.0], dtype=f64)
    yawed = torch.from_numpy((R_ref * Rotation.from_euler("z", 1.0)).as_quat())
    tilted = torch.from_numpy((R_ref * Rotation.from_euler("x", 0.5)).as_quat())
    lp = upright_log_density(torch.stack([q_ref, yawed, tilted]), q_ref, std)
    assert abs(lp[1] - lp[0]) < 1e-3 and lp[2] < lp[0] - 3.0
    np.testing.assert_allclose((lp[0] - lp[2]).item(), 0.5 * (0.5 / 0.2) ** 2, rtol=1e-9)
    x = qs[:2].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda z: upright_log_density(z, q_ref, std), (x,))
    with pytest.raises(ValueError, match="std"):
        upright_log_density(qs, q_ref, [1.0, 1.0])


def test_bad_input_variational():
    with pytest.raises(ValueError, match="means"):
        VariationalGMM(torch.zeros(3, dtype=f64))
    q = VariationalGMM(torch.zeros(2, 2, dtype=f64))
    with pytest.raises(ValueError, match="n_steps"):
        fit_reverse_kl(q, lambda x: x.sum(-1), n_steps=0)
    with pytest.raises(ValueError, match="not finite"):
        fit_reverse_kl(q, lambda x: torch.full(x.shape[:-1], float("nan"), dtype=f64), n_steps=2)
    with pytest.raises(TypeError, match="VariationalGMM"):
        fit_reverse_kl(Gaussian(torch.zeros(2, dtype=f64), cov=torch.eye(2, dtype=f64)), lambda x: x)
