"""Active learning over contexts (thesis Section 7.4): entropy, baselines, search, the loop."""

import numpy as np
import pytest
import torch
from scipy.stats import multivariate_t

from anticipatory.experiments.pouring.task import SyntheticTiltTask
from anticipatory.lfd.context_active import (
    ActiveLearningSession,
    BGMMContextModel,
    Conkey19Model,
    ContextSpace,
    GPContextModel,
    LoopConfig,
    Strategy,
    argmax_candidates,
    argmax_tpe,
    epistemic_entropy,
)


def _left_data(task, n=4):
    S = np.linspace(0.05, 0.3, n)[:, None]
    return S, np.stack([task.demonstrate(s) for s in S])


@pytest.fixture(scope="module")
def task():
    return SyntheticTiltTask(dims=1, n_candidates=20)


@pytest.mark.parametrize("strategy", ["ours", "gp", "conkey19"])
def test_query_lands_in_the_empty_region(task, strategy):
    """Demonstrations only in [0.05, 0.3]: every informed strategy asks on the other side."""
    sess = ActiveLearningSession.create(task, LoopConfig(strategy=strategy), initial=False)
    S, Y = _left_data(task)
    for s, y in zip(S, Y):
        sess.add_demonstration(s, y)
    s_next, score = sess.query()
    assert s_next[0] > 0.6, (strategy, s_next)
    assert np.isfinite(score)


def _kt_bound(w, m, C):
    """Kolchinsky-Tracey lower bound with the Bhattacharyya distance, plain numpy (Eqs. 7.20-7.21)."""
    K, D = m.shape
    logdet = np.array([np.linalg.slogdet(c)[1] for c in C])
    B = np.zeros((K, K))
    for i in range(K):
        for j in range(K):
            Sb = 0.5 * (C[i] + C[j])
            d = m[i] - m[j]
            B[i, j] = d @ np.linalg.solve(Sb, d) / 8 + 0.5 * (np.linalg.slogdet(Sb)[1] - 0.5 * (logdet[i] + logdet[j]))
    first = 0.5 * (D * np.log(2 * np.pi) + D + w @ logdet)
    return first - w @ np.log(np.exp(-B) @ w)


def test_epistemic_entropy_matches_numpy_reference(task):
    S = np.array([[0.05], [0.2], [0.4], [0.6], [0.8], [1.0], [0.3], [0.9]])
    Y = np.stack([task.demonstrate(s) for s in S])
    model = BGMMContextModel(n_basis=6).fit(S, Y, seed=0)
    lw, loc, scale, df = (t.detach().numpy() for t in model.bgmm.predictive_params())
    pi = np.exp(lw)
    assert len(pi) >= 2  # a genuine mixture is tested
    for s in (0.1, 0.5, 1.0):
        # Eqs. (7.7)-(7.11), (7.14) bracketed, (7.19), written out with numpy/scipy.
        resp = np.array(
            [pi[k] * multivariate_t(loc[k, :1], scale[k, :1, :1], df=df[k]).pdf([s]) for k in range(len(pi))]
        )
        resp /= resp.sum()
        means, covs = [], []
        for k in range(len(pi)):
            Sii, Soi, Soo = scale[k, :1, :1], scale[k, 1:, :1], scale[k, 1:, 1:]
            diff = np.array([s]) - loc[k, :1]
            delta2 = diff @ np.linalg.solve(Sii, diff)
            means.append(loc[k, 1:] + Soi @ np.linalg.solve(Sii, diff))
            nu_c = df[k] + 1
            schur = Soo - Soi @ np.linalg.solve(Sii, Soi.T)
            covs.append(nu_c / (nu_c - 2) * delta2 / nu_c * schur)
        ref = _kt_bound(resp, np.array(means), np.array(covs))
        got = float(model.score(np.array([[s]]))[0])
        assert got == pytest.approx(ref, rel=1e-6, abs=1e-6)


def test_epistemic_entropy_gradcheck_and_batch(task):
    S, Y = _left_data(task, 5)
    model = BGMMContextModel(n_basis=4).fit(S, Y, seed=1)
    s = torch.tensor([[0.45], [0.8]], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: epistemic_entropy(model.bgmm, x, 1), (s,))
    grid = np.linspace(0.05, 1, 7)[:, None]
    batched = model.score(grid)
    loop = np.array([model.score(g[None])[0] for g in grid])
    np.testing.assert_allclose(batched, loop, rtol=1e-12)


def test_gp_matches_closed_form(task):
    S = np.array([[0.1], [0.4], [0.7]])
    Y = np.stack([task.demonstrate(s) for s in S])
    gp = GPContextModel().fit(S, Y)
    q = np.array([[0.2], [0.95]])
    k = lambda a, b: 0.01 * np.exp(-0.5 * (a[:, None, 0] - b[None, :, 0]) ** 2)  # noqa: E731
    K = k(S, S) + 1e-4 * np.eye(3)
    flat = Y.reshape(3, -1)
    mu = flat.mean(0)
    mean = k(q, S) @ np.linalg.solve(K, flat - mu) + mu
    var = 0.01 - np.einsum("ij,ji->i", k(q, S), np.linalg.solve(K, k(S, q)))
    np.testing.assert_allclose(gp.trajectory(q).reshape(2, -1), mean, atol=1e-9)
    np.testing.assert_allclose(gp.score(q), var, rtol=1e-6, atol=1e-12)


def test_conkey19_components_and_score():
    rng = np.random.default_rng(0)
    T = 12
    z = np.linspace(0, 1, T)
    S = np.r_[np.full(4, 0.1), np.full(4, 0.9)][:, None] + rng.normal(0, 0.01, (8, 1))
    Y = np.stack(
        [(1.0 if s < 0.5 else -3.0) * np.sin(np.pi * z)[:, None] + rng.normal(0, 0.01, (T, 1)) for s in S[:, 0]]
    )
    order = [0, 4, 1, 5, 2, 6, 3, 7]
    m = Conkey19Model(n_basis=5).fit(S[order], Y[order], seed=0)
    assert len(m.members) == 2 and sorted(len(g) for g in m.members) == [4, 4]
    q = np.array([[0.5], [0.1]])
    ref = np.min([[np.sqrt((x - mu[0]) ** 2 / C[0, 0]) for mu, C in zip(m.means, m.covs)] for x in q[:, 0]], axis=1)
    np.testing.assert_allclose(m.score(q), ref, rtol=1e-8)
    # GMR follows the nearby cluster's trajectory.
    assert m.trajectory(np.array([[0.1]]))[0, T // 2, 0] > 0 > m.trajectory(np.array([[0.9]]))[0, T // 2, 0]


def test_search_helpers():
    cand = np.linspace(0, 1, 11)[:, None]
    score = lambda s: -((s[:, 0] - 0.3) ** 2)  # noqa: E731
    s, v = argmax_candidates(score, cand)
    assert s[0] == pytest.approx(0.3) and v == pytest.approx(0.0)
    excl = np.isclose(cand[:, 0], 0.3)
    s, _ = argmax_candidates(score, cand, exclude=excl)
    assert s[0] in (pytest.approx(0.2), pytest.approx(0.4))
    with pytest.raises(ValueError, match="no admissible"):
        argmax_candidates(score, cand, exclude=np.ones(11, bool))
    s, v = argmax_tpe(lambda x: -np.sum((x - [0.7, 0.2]) ** 2, 1), np.array([[0, 1], [0, 1]]), 80,
                      np.random.default_rng(0))
    assert np.linalg.norm(s - [0.7, 0.2]) < 0.15 and v > -0.03


def test_bad_inputs():
    with pytest.raises(ValueError, match="strategy must be one of 'ours', 'random', 'gp', 'conkey19'"):
        LoopConfig(strategy="best")
    with pytest.raises(ValueError, match="search must be one of"):
        LoopConfig(search="bayes")
    with pytest.raises(ValueError, match="n_init"):
        LoopConfig(n_init=1)
    with pytest.raises(ValueError, match="bounds"):
        ContextSpace(np.array([[1.0, 0.0]]))
    with pytest.raises(ValueError, match="candidates"):
        ContextSpace(np.array([[0.0, 1.0]]), candidates=np.zeros((3, 2)))
    with pytest.raises(ValueError, match="at least 2 demonstrations"):
        BGMMContextModel().fit(np.zeros((1, 1)), np.zeros((1, 5, 1)))
    assert Strategy.parse("GP") is Strategy.GP
    task = SyntheticTiltTask(dims=1)
    sess = ActiveLearningSession.create(task, LoopConfig(), initial=False)
    with pytest.raises(ValueError, match="outside the task's context space"):
        sess.add_demonstration([1.5], np.zeros((30, 1)))
    with pytest.raises(ValueError, match=r"trajectory must have shape \(30, 1\)"):
        sess.add_demonstration([0.5], np.zeros((29, 1)))
    with pytest.raises(ValueError, match="finite"):
        sess.add_demonstration([0.5], np.full((30, 1), np.nan))
    with pytest.raises(TypeError, match="Task protocol"):
        ActiveLearningSession.create(object(), LoopConfig())


def _strip(history):
    return [{k: v for k, v in h.items() if k != "eval_seconds"} for h in history]


@pytest.mark.parametrize("strategy", ["ours", "random"])
def test_resume_equals_uninterrupted(tmp_path, strategy):
    task = SyntheticTiltTask(dims=2, n_candidates=6)
    cfg = LoopConfig(strategy=strategy, seed=5, n_basis=8)
    full = ActiveLearningSession.create(task, cfg, tmp_path / "a")
    full.run(4)
    part = ActiveLearningSession.create(task, cfg, tmp_path / "b")
    part.run(2)
    resumed = ActiveLearningSession.load(task, tmp_path / "b")
    assert resumed.n_requested == 2
    resumed.run(4)
    np.testing.assert_array_equal(resumed.contexts, full.contexts)
    np.testing.assert_array_equal(resumed.trajectories, full.trajectories)
    assert _strip(resumed.history) == _strip(ActiveLearningSession.load(task, tmp_path / "a").history)
    # Database mode never asks a context twice.
    assert len({tuple(c) for c in full.contexts}) == full.n_demos
    state = torch.load(tmp_path / "a" / "model.pt", weights_only=True)
    assert state["n_demos"] == full.n_demos and "bgmm" in state


def test_entropy_falls_with_ours_on_synthetic_task():
    """Sanity of the whole loop on a small synthetic task: after the first request (2 demonstrations
    allow one component under Section 7.4.1's cap) the mean epistemic entropy falls with every request
    here; the task cost and the held-out trajectory error end lower than they started. (On the 1D
    pouring database the mean rises until the cap reaches 5 components, see docs/results.)"""
    task = SyntheticTiltTask(dims=1, n_candidates=30)
    # The GMR-mean readout: this task's ground truth is smooth and unimodal, where blending the
    # components is what a regressor should do (the default mode readout is for pours that differ
    # between components, issue 23; with it this run's cost after 6 requests is 1.44 vs 1.09 deg).
    sess = ActiveLearningSession.create(task, LoopConfig(strategy="ours", seed=2, n_basis=8, readout="mean"))
    sess.run(6)
    ent = [h["mean_entropy"] for h in sess.history]
    assert all(b < a for a, b in zip(ent[2:], ent[3:])), ent
    assert ent[-1] < ent[1]
    assert sess.history[-1]["cost"] < sess.history[0]["cost"]
    assert sess.history[-1]["traj_error"] < sess.history[0]["traj_error"]
    # The readout changes neither the queries nor the entropies.
    mode = ActiveLearningSession.create(task, LoopConfig(strategy="ours", seed=2, n_basis=8, readout="mode"))
    mode.run(6)
    np.testing.assert_array_equal(mode.contexts, sess.contexts)
    np.testing.assert_allclose([h["mean_entropy"] for h in mode.history], ent, rtol=1e-12)


def test_commit_honours_lfd_lock_timeout(tmp_path, monkeypatch):
    """Issue 24: a session's commit waits LFD_LOCK_TIMEOUT seconds for the folder's lock (the CLI's
    `run` commits through ActiveLearningSession.save), not the 600 s default; bad values are refused."""
    import time

    from filelock import FileLock

    from anticipatory.lfd.context_active import lock_timeout
    from anticipatory.lfd.io import LOCK_NAME, LockTimeout

    task = SyntheticTiltTask(dims=1, n_candidates=10)
    sess = ActiveLearningSession.create(task, LoopConfig(strategy="random", seed=0, n_basis=6), tmp_path)
    other = FileLock(str(tmp_path / LOCK_NAME))  # another holder (flock: a separate open file)
    other.acquire()
    try:
        monkeypatch.setenv("LFD_LOCK_TIMEOUT", "0.3")
        assert lock_timeout() == 0.3
        t0 = time.perf_counter()
        with pytest.raises(LockTimeout):
            sess.step()
        assert time.perf_counter() - t0 < 30
    finally:
        other.release()
    monkeypatch.delenv("LFD_LOCK_TIMEOUT")
    assert lock_timeout() == 600.0
    for bad in ("soon", "-1", "nan", "inf"):
        monkeypatch.setenv("LFD_LOCK_TIMEOUT", bad)
        with pytest.raises(ValueError, match="LFD_LOCK_TIMEOUT"):
            lock_timeout()
