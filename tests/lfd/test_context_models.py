"""The BGMM-ProMP context model of Section 7.4.1: thesis-literal and standardized set-ups."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from anticipatory.lfd.bgmm import BayesianGMM, affine_bgmm
from anticipatory.lfd.context_models import BGMMContextModel, ModelSetup, epistemic_entropy

warnings.filterwarnings("ignore", message=".*did not converge.*")


def _demos(contexts: np.ndarray, T: int = 30, seed: int = 0) -> np.ndarray:
    """Tilt-like profiles whose amplitude and shape depend on the context, plus seeded noise."""
    rng = np.random.default_rng(seed)
    z = np.linspace(0, 1, T)
    out = []
    for s in contexts[:, 0]:
        a = 2.2 - 0.8 * s + 0.02 * rng.standard_normal()
        out.append((a * np.sin(np.pi * z) ** 1.5 + 0.3 * s * np.sin(2 * np.pi * z))[:, None])
    return np.stack(out)


DEMO = np.array([[0.05], [0.3], [0.55], [0.8], [1.0], [0.42], [0.9]])
BETWEEN = np.array([[0.175], [0.675]])  # the two widest gaps of DEMO


@pytest.mark.parametrize("scale", [1e-2, 1.0, 1e2])
def test_epistemic_lower_where_demonstrated_at_any_scale(scale):
    """Issue 10: the refined model's epistemic entropy is lower at demonstrated contexts than in the
    gaps between them, whatever the units of the trajectories."""
    Y = _demos(DEMO) * scale
    model = BGMMContextModel(n_basis=8, context_bounds=np.array([[0.05, 1.0]])).fit(DEMO, Y, seed=0)
    h_demo = model.score(DEMO)
    h_gap = model.score(BETWEEN)
    assert h_demo.max() < h_gap.min(), (h_demo, h_gap)


def test_standardized_entropy_is_affine_equivariant():
    """Scaling the trajectories by c shifts every entropy by exactly D_w log c (the model is fitted in
    the same standardized coordinates) and scales the predicted trajectories by c."""
    Y = _demos(DEMO)
    bounds = np.array([[0.05, 1.0]])
    m1 = BGMMContextModel(n_basis=8, context_bounds=bounds).fit(DEMO, Y, seed=0)
    m2 = BGMMContextModel(n_basis=8, context_bounds=bounds).fit(DEMO, 100.0 * Y, seed=0)
    grid = np.linspace(0.05, 1.0, 11)[:, None]
    np.testing.assert_allclose(m2.score(grid) - m1.score(grid), 8 * np.log(100.0), rtol=0, atol=1e-6)
    np.testing.assert_allclose(m2.trajectory(grid), 100.0 * m1.trajectory(grid), rtol=1e-8, atol=1e-10)


def test_affine_map_equals_fit_in_original_coordinates():
    """Reference: scikit-learn fitted in the original coordinates with the affinely transformed priors
    (isotropic scale, so k-means initialisation is equivariant too) gives the mapped-back posterior."""
    rng = np.random.default_rng(1)
    Z = np.concatenate([rng.normal(0, 1, (20, 3)), rng.normal(4, 0.5, (20, 3))])
    c, b = 3.0, np.array([1.0, -2.0, 0.5])
    cov0, m0 = np.diag([0.5, 1.0, 2.0]), np.array([0.1, 0.2, -0.3])
    kw = {"mean_precision_prior": 0.1, "reg_covar": 0.0, "tol": 1e-10, "max_iter": 500, "random_state": 0}
    bz = BayesianGMM(2, covariance_prior=cov0, mean_prior=m0, **kw).fit(Z)  # reg_covar 0: it is not equivariant
    mapped = affine_bgmm(bz, torch.full((3,), c, dtype=torch.float64), torch.as_tensor(b))
    bx = BayesianGMM(2, covariance_prior=c**2 * cov0, mean_prior=c * m0 + b, **kw).fit(c * Z + b)
    for name in ("m", "W", "nu", "beta", "log_weights"):
        np.testing.assert_allclose(getattr(mapped, name).numpy(), getattr(bx, name).numpy(), rtol=1e-6, atol=1e-9)
    s = torch.tensor([[0.5], [3.0]], dtype=torch.float64)
    np.testing.assert_allclose(epistemic_entropy(mapped, s, 1).numpy(), epistemic_entropy(bx, s, 1).numpy(),
                               rtol=1e-6)


def test_thesis_setup_is_the_literal_sklearn_fit():
    """``setup='thesis'``: scikit-learn's BayesianGaussianMixture with its defaults on the raw [s, w]."""
    from sklearn.mixture import BayesianGaussianMixture

    from anticipatory.lfd.promp import ProMP

    Y = _demos(DEMO)
    model = BGMMContextModel(n_basis=8, setup="thesis").fit(DEMO, Y, seed=3)
    W = ProMP(1, 8).weights_from_trajectories(torch.as_tensor(Y)).numpy()
    X = np.concatenate([DEMO, W], 1)
    sk = BayesianGaussianMixture(n_components=5, covariance_prior=np.diag([0.01] + [1.0] * 8), random_state=3).fit(X)
    np.testing.assert_allclose(model.bgmm.m.numpy(), sk.means_, rtol=1e-8, atol=1e-9)
    np.testing.assert_allclose(model.bgmm.nu.numpy(), sk.degrees_of_freedom_, rtol=1e-8)


def test_setup_validation():
    with pytest.raises(ValueError, match="setup"):
        BGMMContextModel(setup="literal")
    with pytest.raises(ValueError, match="mean_precision_prior"):
        BGMMContextModel(mean_precision_prior=0.0)
    with pytest.raises(ValueError, match="context_bounds"):
        BGMMContextModel(context_bounds=np.array([[1.0, 0.0]]))
    assert BGMMContextModel().setup is ModelSetup.STANDARDIZED


def test_epistemic_ratio_and_stopping_point():
    """ρ(s) (the aleatoric/epistemic split of Eqs. 7.12–7.14 as a ratio) is lower at demonstrations
    than in the gaps; the stopping rule fires at the first of ``patience`` models below the threshold."""
    from anticipatory.lfd.context_active import stopping_point

    model = BGMMContextModel(n_basis=8, context_bounds=np.array([[0.05, 1.0]])).fit(DEMO, _demos(DEMO), seed=0)
    assert model.epistemic_ratio(DEMO).max() < model.epistemic_ratio(BETWEEN).min()
    hist = [{"n_requested": i, "epistemic_ratio_max": r} for i, r in enumerate([3.0, 0.4, 0.6, 0.3, 0.2, 0.1])]
    assert stopping_point(hist, 0.5, patience=2) == 3
    assert stopping_point(hist, 0.5, patience=1) == 1
    assert stopping_point(hist, 0.05) is None
    with pytest.raises(ValueError, match="threshold"):
        stopping_point(hist, 0.0)
    with pytest.raises(ValueError, match="patience"):
        stopping_point(hist, 0.5, patience=0)


def test_status_prints_the_stopping_rule(capsys):
    from anticipatory.lfd.cli import _print_stopping

    hist = [{"n_requested": i, "epistemic_ratio_max": r} for i, r in enumerate([3.0, 0.8, 0.6])]
    _print_stopping(hist)
    out = capsys.readouterr().out
    assert "unlikely to help" in out and "since 1 requested" in out
    _print_stopping(hist[:2])
    assert "keep demonstrating" in capsys.readouterr().out


@pytest.mark.parametrize("n_demos", [5, 10, 20])
def test_fixed_model_entropy_lower_where_demonstrated_at_three_data_sizes(n_demos):
    """Issue 23: the default model (most-likely-component readout) keeps the epistemic entropy lower
    at demonstrated contexts than midway between neighbouring ones, with 5, 10 and 20 demonstrations
    (the readout changes the executed trajectory only)."""
    rng = np.random.default_rng(n_demos)
    S = np.sort(rng.uniform(0.05, 1.0, n_demos))[:, None]
    Y = _demos(S, seed=n_demos)
    model = BGMMContextModel(n_basis=8, context_bounds=np.array([[0.05, 1.0]])).fit(S, Y, seed=0)
    assert model.readout.value == "mode"
    gaps = np.diff(S[:, 0])
    widest = np.argsort(gaps)[-2:]  # the two widest gaps
    mid = (S[widest, 0] + 0.5 * gaps[widest])[:, None]
    h_demo, h_gap = model.score(S), model.score(mid)
    assert np.median(h_demo) < h_gap.min(), (h_demo, h_gap)
    neighbours = np.concatenate([S[widest], S[widest + 1]])
    assert model.score(neighbours).max() < h_gap.max()


def _numpy_readouts(model, s):
    """Reference readouts from the predictive Student-t parameters, numpy/scipy only: component
    weights π_k t(s | m_k,s, L_k,ss, ν_k) (Eq. 7.7), conditional means m_k,w + L_k,ws L_k,ss⁻¹ (s − m_k,s)
    (Eq. 7.9); mean readout Σ_k π_k(s) μ_k(s), mode readout μ_{k*}(s), then the ProMP basis."""
    from scipy.stats import multivariate_t

    log_w, loc, scale, df = (t.detach().numpy() for t in model.bgmm.predictive_params())
    d = model.n_context
    mus, lps = [], []
    for k in range(loc.shape[0]):
        Sii, Soi = scale[k][:d, :d], scale[k][d:, :d]
        mus.append(loc[k][d:] + (Soi @ np.linalg.solve(Sii, (s - loc[k][:d]).T)).T)  # (M, M_w)
        lps.append(log_w[k] + multivariate_t(loc[k][:d], Sii, df=df[k]).logpdf(s).reshape(-1))
    mus, lps = np.stack(mus, 1), np.stack(lps, 1)  # (M, K, M_w), (M, K)
    pi = np.exp(lps - lps.max(1, keepdims=True))
    pi /= pi.sum(1, keepdims=True)
    w_mean = (pi[..., None] * mus).sum(1)
    w_mode = mus[np.arange(len(s)), lps.argmax(1)]
    return w_mean, w_mode


def test_readouts_match_numpy_reference():
    S = np.linspace(0.05, 1.0, 12)[:, None]
    Y = _demos(S, seed=3)
    grid = np.linspace(0.05, 1.0, 17)[:, None]
    fitted = {}
    for readout in ("mean", "mode"):
        m = BGMMContextModel(n_basis=8, context_bounds=np.array([[0.05, 1.0]]), readout=readout).fit(S, Y, seed=1)
        fitted[readout] = m
        w_mean, w_mode = _numpy_readouts(m, grid)
        ref = w_mean if readout == "mean" else w_mode
        np.testing.assert_allclose(m.mean_weights(grid).detach().numpy(), ref, rtol=1e-8, atol=1e-8)
        Phi = m.promp.basis_matrix(Y.shape[1]).numpy()  # (T, M), one trajectory dimension here
        np.testing.assert_allclose(m.trajectory(grid)[..., 0], ref @ Phi.T, rtol=1e-8, atol=1e-8)
    assert fitted["mean"].bgmm.n_fitted_components > 1
    assert np.abs(fitted["mean"].trajectory(grid) - fitted["mode"].trajectory(grid)).max() > 1e-3  # they differ
    # same fit, same entropies: the readout only changes the executed trajectory
    np.testing.assert_allclose(fitted["mean"].score(grid), fitted["mode"].score(grid), rtol=1e-12)
    with pytest.raises(ValueError, match="readout must be one of"):
        BGMMContextModel(readout="median")
