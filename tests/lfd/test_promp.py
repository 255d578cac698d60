"""ProMP (Eqs. 6.11-6.13, Section 7.4) against numpy / scipy / scikit-learn references."""

import io

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_normal

from anticipatory.lfd.promp import ProMP, WeightModel

F64 = torch.float64


def np_phi(T, n, h=None):
    h = 1.0 / n**2 if h is None else h
    z = np.linspace(0, 1, T)
    c = np.linspace(0, 1, n)
    b = np.exp(-((z[:, None] - c) ** 2) / (2 * h))
    return b / b.sum(1, keepdims=True)


def np_phi_at(z, n, order=0, eps=1e-5):
    h = 1.0 / n**2
    c = np.linspace(0, 1, n)

    def f(x):
        b = np.exp(-((x - c) ** 2) / (2 * h))
        return b / b.sum()

    if order == 0:
        return f(z)
    return (f(z + eps) - f(z - eps)) / (2 * eps)


def make_demos(N=12, T=60, D=3, M=8, seed=0):
    rng = np.random.default_rng(seed)
    W = rng.normal(size=(M, D)) + 0.2 * rng.normal(size=(N, M, D))
    Y = np.einsum("tm,nmd->ntd", np_phi(T, M), W)
    return W, Y


def np_weights(Y, M, lam=1e-10):
    P = np_phi(Y.shape[1], M)
    return np.stack([np.linalg.solve(P.T @ P + lam * np.eye(M), P.T @ y).reshape(-1) for y in Y])


def test_weights_recovered_from_known_weights():
    W, Y = make_demos()
    p = ProMP(3, 8)
    w = p.weights_from_trajectories(torch.from_numpy(Y))
    np.testing.assert_allclose(w.numpy(), W.reshape(W.shape[0], -1), atol=1e-6)
    Yr = p.trajectories_from_weights(w, Y.shape[1])
    np.testing.assert_allclose(Yr.numpy(), Y, atol=1e-9)
    # Φ = Φ¹ᵈ ⊗ I_D applied to the row-major weights equals the time-major flattened trajectory
    Phi = p.basis_matrix(Y.shape[1], kron=True).numpy()
    np.testing.assert_allclose(Phi @ w[0].numpy(), Y[0].reshape(-1), atol=1e-9)


def test_gaussian_fit_vs_numpy():
    W, Y = make_demos(seed=1)
    Y = Y + 0.01 * np.random.default_rng(2).normal(size=Y.shape)
    p = ProMP(3, 8).fit(torch.from_numpy(Y), reg_covar=0.0)
    w = np_weights(Y, 8)
    np.testing.assert_allclose(p.means[0].numpy(), w.mean(0), atol=1e-9)
    np.testing.assert_allclose(p.covs[0].numpy(), np.cov(w.T), atol=1e-9)
    resid = Y - np.einsum("tm,nmd->ntd", np_phi(Y.shape[1], 8), w.reshape(-1, 8, 3))
    assert float(p.noise_var) == pytest.approx((resid**2).mean(), rel=1e-8)
    assert p.weight_model is WeightModel.GAUSSIAN


def test_variable_length_alignment():
    _, Y = make_demos(N=4, T=50)
    demos = [
        torch.from_numpy(Y[0]),
        torch.from_numpy(Y[1][::2]),
        torch.from_numpy(Y[2][:37]),
        torch.from_numpy(Y[3]),
    ]
    p = ProMP(3, 8).fit(demos, reg_covar=0.0)
    ref = []
    for d in demos:
        d = d.numpy()
        zs, zt = np.linspace(0, 1, len(d)), np.linspace(0, 1, 50)
        ref.append(np.stack([np.interp(zt, zs, d[:, k]) for k in range(3)], -1))
    w = np_weights(np.stack(ref), 8)
    np.testing.assert_allclose(p.means[0].numpy(), w.mean(0), atol=1e-9)


def np_condition_lin(mu, S, H, y, R):
    Sy = H @ S @ H.T + R
    G = S @ H.T @ np.linalg.inv(Sy)
    return mu + G @ (y - H @ mu), S - G @ H @ S, multivariate_normal(H @ mu, Sy).logpdf(y)


@pytest.mark.parametrize("noise", [0.0, 1e-2])
def test_viapoint_gaussian_vs_numpy(noise):
    _, Y = make_demos(seed=3)
    p = ProMP(3, 8).fit(torch.from_numpy(Y))
    tq, y = 0.37, np.array([0.3, -0.2, 0.5])
    pv = p.condition_on_viapoint(tq, torch.from_numpy(y), cov=noise if noise else None)
    H = np.kron(np_phi_at(tq, 8)[None], np.eye(3))
    mu, S, _ = np_condition_lin(p.means[0].numpy(), p.covs[0].numpy(), H, y, noise * np.eye(3))
    np.testing.assert_allclose(pv.means[0].numpy(), mu, atol=1e-8)
    np.testing.assert_allclose(pv.covs[0].numpy(), S, atol=1e-8)
    if noise == 0.0:
        d = pv.trajectory_distribution(tq)
        np.testing.assert_allclose(d.mean[:3].numpy(), y, atol=1e-8)
        assert float(d.cov[:3, :3].abs().max()) < 1e-9  # zero-noise via-point: no variance there


def test_viapoint_gmm_weights_and_batch():
    _, Y1 = make_demos(N=10, seed=4)
    _, Y2 = make_demos(N=10, seed=5)
    Y = np.concatenate([Y1, Y2 + 2.0])
    labels = [0] * 10 + [1] * 10
    p = ProMP(3, 8).fit(torch.from_numpy(Y), weight_model="gmm", labels=labels)
    np.testing.assert_allclose(p.log_weights.exp().numpy(), [0.5, 0.5])
    ys = torch.tensor([[0.5, 0.0, 1.0], [2.5, 2.0, 2.0]], dtype=F64)
    t = torch.tensor([0.2, 0.8], dtype=F64)
    pv = p.condition_on_viapoint(t, ys, cov=1e-2)
    for b in range(2):
        H = np.kron(np_phi_at(float(t[b]), 8)[None], np.eye(3))
        lws = []
        for k in range(2):
            mu, S, ll = np_condition_lin(p.means[k].numpy(), p.covs[k].numpy(), H, ys[b].numpy(), 1e-2 * np.eye(3))
            np.testing.assert_allclose(pv.means[b, k].numpy(), mu, atol=1e-7)
            np.testing.assert_allclose(pv.covs[b, k].numpy(), S, atol=1e-7)
            lws.append(np.log(0.5) + ll)
        lws = np.array(lws) - np.logaddexp.reduce(lws)
        np.testing.assert_allclose(pv.log_weights[b].numpy(), lws, atol=1e-8)
        # batched result equals the per-sample call
        single = p.condition_on_viapoint(float(t[b]), ys[b], cov=1e-2)
        np.testing.assert_allclose(single.means.numpy(), pv.means[b].numpy(), atol=1e-10)


def test_context_conditioning_vs_numpy_and_batch():
    W, Y = make_demos(N=25, seed=6)
    s = np.random.default_rng(7).normal(size=(25, 2))
    Y = Y + s[:, :1, None] * np.linspace(0, 1, Y.shape[1])[None, :, None]  # context-dependent
    p = ProMP(3, 8).fit(torch.from_numpy(Y), contexts=torch.from_numpy(s))
    assert p.n_context == 2 and p.means.shape == (1, 2 + 24)
    X = np.concatenate([s, np_weights(Y, 8)], 1)
    mu, S = X.mean(0), np.cov(X.T) + 1e-8 * np.eye(26)
    sq = np.array([[0.3, -1.0], [1.2, 0.4], [0.0, 0.0]])
    pc = p.condition_on_context(torch.from_numpy(sq))
    assert pc.batch_shape == (3,) and pc.n_context == 0
    for b in range(3):
        G = S[2:, :2] @ np.linalg.inv(S[:2, :2])
        np.testing.assert_allclose(pc.means[b, 0].numpy(), mu[2:] + G @ (sq[b] - mu[:2]), atol=1e-7)
        np.testing.assert_allclose(pc.covs[b, 0].numpy(), S[2:, 2:] - G @ S[:2, 2:], atol=1e-7)
        np.testing.assert_allclose(
            pc.mean_trajectory(20)[b].numpy(),
            p.condition_on_context(torch.from_numpy(sq[b])).mean_trajectory(20).numpy(),
        )


def test_gmm_fit_matches_sklearn():
    from sklearn.mixture import GaussianMixture

    _, Y1 = make_demos(N=15, seed=8)
    _, Y2 = make_demos(N=15, seed=9)
    Y = np.concatenate([Y1, Y2 + 3.0])
    p = ProMP(3, 8).fit(torch.from_numpy(Y), weight_model="gmm", n_components=2, seed=3, reg_covar=1e-6)
    sk = GaussianMixture(2, covariance_type="full", reg_covar=1e-6, random_state=3).fit(np_weights(Y, 8))
    np.testing.assert_allclose(p.means.numpy(), sk.means_, atol=1e-6)
    np.testing.assert_allclose(p.log_weights.exp().numpy(), sk.weights_, atol=1e-8)


def test_bgmm_context_conditioning_matches_bayesian_gmm():
    from anticipatory.lfd.bgmm import BayesianGMM

    _, Y = make_demos(N=12, D=1, M=5, seed=10)
    s = np.linspace(0, 1, 12)[:, None]
    Y = Y + s[:, :, None]
    p = ProMP(1, 5).fit(torch.from_numpy(Y), contexts=torch.from_numpy(s), weight_model="bgmm", n_components=2, seed=0)
    assert p.is_student_t
    X = torch.from_numpy(np.concatenate([s, np_weights(Y, 5)], 1))
    ref = BayesianGMM(2, random_state=0).fit(X).condition(torch.tensor([0.4], dtype=F64), [0])
    pc = p.condition_on_context(torch.tensor([0.4], dtype=F64))
    np.testing.assert_allclose(pc.means.numpy(), ref.loc.numpy(), atol=1e-8)
    np.testing.assert_allclose(pc.covs.numpy(), ref.scale.numpy(), atol=1e-8)
    np.testing.assert_allclose(pc.df.numpy(), ref.df.numpy())
    # Student-t samples have the right mean (ν > 1)
    smp = pc.sample(4000, 11, generator=torch.Generator().manual_seed(0))
    assert smp.shape == (4000, 11, 1)
    # Student-t mixture samples: mean = Σ π_k loc_k (ν > 1), spread ≈ sqrt(ν/(ν−2)) of the scale
    w = ref.weights.numpy()
    Phi = np.kron(np_phi(11, 5), np.eye(1))
    mean = Phi @ (w[:, None] * ref.loc.numpy()).sum(0)
    np.testing.assert_allclose(smp.mean(0)[:, 0].numpy(), mean, atol=0.05 * np.abs(mean).max() + 0.02)


def test_trajectory_distribution_and_velocity():
    _, Y = make_demos(seed=11)
    p = ProMP(3, 8, duration=2.0).fit(torch.from_numpy(Y))
    z = torch.tensor([0.1, 0.5, 0.9], dtype=F64)
    d = p.trajectory_distribution(z)
    assert d.batch_shape == (3,) and d.dim == 6
    mu, S = p.means[0].numpy(), p.covs[0].numpy()
    for i, zi in enumerate(z.tolist()):
        Psi = np.concatenate(
            [np.kron(np_phi_at(zi, 8)[None], np.eye(3)), np.kron(np_phi_at(zi, 8, 1)[None], np.eye(3)) / 2.0]
        )
        np.testing.assert_allclose(d.mean[i].numpy(), Psi @ mu, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(d.cov[i].numpy(), Psi @ S @ Psi.T, rtol=1e-5, atol=1e-6)
    # velocities (per second) equal finite differences of the mean trajectory
    T = 401
    m = p.mean_trajectory(T).numpy()
    v = p.mean_trajectory(T, order=1).numpy()
    fd = np.gradient(m, 2.0 / (T - 1), axis=0)
    np.testing.assert_allclose(v[5:-5], fd[5:-5], atol=2e-3 * np.abs(v).max())


def test_sample_moments():
    _, Y = make_demos(seed=12)
    p = ProMP(3, 8).fit(torch.from_numpy(Y))
    smp = p.sample(20000, 15, generator=torch.Generator().manual_seed(1))
    assert smp.shape == (20000, 15, 3)
    Phi = np.kron(np_phi(15, 8), np.eye(3))
    mu, S = Phi @ p.means[0].numpy(), Phi @ p.covs[0].numpy() @ Phi.T
    flat = smp.reshape(20000, -1).numpy()
    np.testing.assert_allclose(flat.mean(0), mu, atol=4 * np.sqrt(np.diag(S).max() / 20000))
    np.testing.assert_allclose(np.cov(flat.T), S, atol=0.05 * np.abs(S).max())


def test_log_likelihood_vs_scipy():
    _, Y = make_demos(N=10, T=20, D=2, M=5, seed=13)
    Y = Y + 0.05 * np.random.default_rng(0).normal(size=Y.shape)
    p = ProMP(2, 5).fit(torch.from_numpy(Y), weight_model="gmm", n_components=2)
    Phi = np.kron(np_phi(20, 5), np.eye(2))
    s2 = float(p.noise_var)
    ll = p.log_likelihood(torch.from_numpy(Y[:3])).numpy()
    for i in range(3):
        comps = [
            np.log(float(p.log_weights[k].exp()))
            + multivariate_normal(Phi @ p.means[k].numpy(), Phi @ p.covs[k].numpy() @ Phi.T + s2 * np.eye(40)).logpdf(
                Y[i].reshape(-1)
            )
            for k in range(2)
        ]
        assert ll[i] == pytest.approx(np.logaddexp.reduce(comps), rel=1e-8)


def test_state_dict_roundtrip_weights_only():
    _, Y = make_demos(seed=14)
    s = torch.linspace(0, 1, 12, dtype=F64)[:, None]
    for wm in ("gaussian", "gmm", "bgmm"):
        p = ProMP(3, 8, duration=3.0).fit(torch.from_numpy(Y), contexts=s, weight_model=wm, n_components=2)
        buf = io.BytesIO()
        torch.save(p.state_dict(), buf)
        buf.seek(0)
        q = ProMP(3)
        q.load_state_dict(torch.load(buf, weights_only=True))
        assert q.weight_model is p.weight_model and q.n_context == 1 and q.duration == 3.0 and q.n_basis == 8
        sq = torch.tensor([[0.3]], dtype=F64)
        np.testing.assert_allclose(
            q.condition_on_context(sq).mean_trajectory(30).numpy(),
            p.condition_on_context(sq).mean_trajectory(30).numpy(),
        )


def test_gradcheck_conditioning():
    _, Y = make_demos(N=8, T=30, D=2, M=4, seed=15)
    s = torch.linspace(0, 1, 8, dtype=F64)[:, None]
    p = ProMP(2, 4).fit(torch.from_numpy(Y), contexts=s)

    def via(y, mean):
        q = ProMP(2, 4).fit(torch.from_numpy(Y), contexts=s)
        q.means = mean
        pv = q.condition_on_viapoint(0.4, y, cov=1e-3)
        return pv.means, pv.covs

    def ctx(sv):
        return p.condition_on_context(sv).mean_trajectory(10)

    y = torch.tensor([0.2, -0.1], dtype=F64, requires_grad=True)
    mean = p.means.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(via, (y, mean))
    assert torch.autograd.gradcheck(ctx, (torch.tensor([[0.3]], dtype=F64, requires_grad=True),))


def test_bad_input():
    _, Y = make_demos()
    Yt = torch.from_numpy(Y)
    with pytest.raises(ValueError, match="D = n_dims = 2"):
        ProMP(2, 8).fit(Yt)
    bad = Yt.clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        ProMP(3, 8).fit(bad)
    with pytest.raises(ValueError, match="at least 2 demonstrations"):
        ProMP(3, 8).fit(Yt[:1])
    with pytest.raises(ValueError, match="weight_model must be one of"):
        ProMP(3, 8).fit(Yt, weight_model="foo")
    with pytest.raises(ValueError, match=r"trajectories\[1\]"):
        ProMP(3, 8).fit([Yt[0], Yt[1, :, :2]])
    with pytest.raises(ValueError, match="contexts must have shape"):
        ProMP(3, 8).fit(Yt, contexts=torch.zeros(3, 1, dtype=F64))
    p = ProMP(3, 8).fit(Yt)
    with pytest.raises(ValueError, match="y must have shape"):
        p.condition_on_viapoint(0.5, torch.zeros(2, dtype=F64))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        p.condition_on_viapoint(1.5, torch.zeros(3, dtype=F64))
    with pytest.raises(ValueError, match="without contexts"):
        p.condition_on_context(torch.zeros(1, dtype=F64))
    with pytest.raises(RuntimeError, match="not fitted"):
        ProMP(3).mean_trajectory(10)
    with pytest.raises(ValueError, match="n_dims"):
        ProMP(0)
