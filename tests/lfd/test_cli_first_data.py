"""Issue 24, item 2: ``lfd-train`` on a user's first real data (a LASA-like stand-in: 7
demonstrations × 1000 samples, 2-D, in metres and ×1000 in millimetres)."""

import json
import warnings

import numpy as np
import pytest
import torch

from anticipatory.lfd.promp import ProMP
from anticipatory.lfd.train_cli import main_train


def _lasa_like(seed=0, n=7, T=1000):
    """C-shaped demonstrations converging to the origin, radius ~3 cm (metres)."""
    rng = np.random.default_rng(seed)
    z = np.linspace(0, 1, T)
    out = []
    for _ in range(n):
        r = 0.03 * (1 + 0.15 * rng.normal())
        ang = np.pi * (0.5 + 0.1 * rng.normal()) + 1.5 * np.pi * z
        env = (1 - z) ** 1.5
        out.append(np.stack([r * np.cos(ang) * env, r * np.sin(ang) * env], -1))
    return np.stack(out)


def _sigma_ratio(promp, Y):
    """Median predicted positional σ over (t, d) / median of the demonstrations' std over (t, d)."""
    T = Y.shape[1]
    phi = promp.basis_matrix(T, kron=True)  # (T·D, M·D)
    w = torch.softmax(promp.log_weights, -1)
    covs = promp.covs
    if promp.is_student_t:
        assert bool((promp.df > 2).all()), promp.df
        covs = (promp.df / (promp.df - 2))[:, None, None] * covs
    mean = (w[:, None] * promp.means).sum(0)
    d = promp.means - mean
    C = (w[:, None, None] * (covs + d[:, :, None] * d[:, None, :])).sum(0)  # moment-matched (M·D, M·D)
    var = torch.einsum("ij,jk,ik->i", phi, C, phi).numpy()  # (T·D,)
    return float(np.median(np.sqrt(var)) / np.median(Y.std(0, ddof=1)))


@pytest.fixture(scope="module")
def lasa(tmp_path_factory):
    d = tmp_path_factory.mktemp("lasa")
    Y = _lasa_like()
    np.savez(d / "m.npz", trajectories=Y)
    np.savez(d / "mm.npz", trajectories=Y * 1000.0)
    return d, Y


@pytest.mark.parametrize("weight_model", [None, "gmm", "bgmm"])
def test_promp_model_is_unit_invariant_with_sigma_near_the_spread(lasa, tmp_path, capsys, weight_model):
    """Before: the default bgmm gave 1 component and σ 68–96× the spread in metres, 5 components
    with df = 2 (infinite variance) in millimetres."""
    d, Y = lasa
    extra = [] if weight_model is None else ["--weight-model", weight_model]
    fitted = {}
    for unit, scale in (("m", 1.0), ("mm", 1000.0)):
        out = tmp_path / f"{unit}.pt"
        assert main_train(["promp", "--data", str(d / f"{unit}.npz"), "--out", str(out), *extra]) == 0
        info = json.loads(capsys.readouterr().out)
        p = ProMP(2, 20)
        p.load_state_dict(torch.load(out, weights_only=True))
        ratio = _sigma_ratio(p, Y * scale)
        assert 0.3 <= ratio <= 3.0, (unit, ratio)
        fitted[unit] = (info["n_components"], ratio, p)
    assert fitted["m"][0] == fitted["mm"][0]  # the number of components does not depend on the units
    assert fitted["m"][1] == pytest.approx(fitted["mm"][1], rel=1e-6)
    pm, pmm = fitted["m"][2], fitted["mm"][2]
    np.testing.assert_allclose(pmm.means.numpy(), 1000.0 * pm.means.numpy(), rtol=1e-6, atol=1e-9)
    if weight_model is None:
        assert info["weight_model"] == "gaussian"  # the Python API's default (ProMP.fit)


def test_promp_standardize_matches_a_fit_in_other_units():
    """ProMP.fit(standardize=True) on data ×1000 is the fit on the data, mapped ×1000 (exact affine map)."""
    Y = torch.as_tensor(_lasa_like(T=200))
    a = ProMP(2, 10).fit(Y, weight_model="bgmm", n_components=3, standardize=True, degrees_of_freedom_prior=22.0)
    b = ProMP(2, 10).fit(Y * 1000, weight_model="bgmm", n_components=3, standardize=True,
                         degrees_of_freedom_prior=22.0)
    np.testing.assert_allclose(b.means.numpy(), 1000 * a.means.numpy(), rtol=1e-6, atol=1e-9)
    tol = 1e-9 * 1e6 * a.covs.abs().max().item()
    np.testing.assert_allclose(b.covs.numpy(), 1e6 * a.covs.numpy(), rtol=1e-5, atol=tol)
    np.testing.assert_allclose(b.df.numpy(), a.df.numpy())
    with pytest.raises(TypeError, match="standardize"):
        ProMP(2, 10).fit(Y, standardize="yes")


def test_promp_refuses_an_N_D_T_array_with_a_hint(tmp_path, capsys):
    """Before: (7, 2, 1000) ran > 10 min at 6.6 GB; (7, 2, 100) exited 0 with "T": 2, "D": 100."""
    Y = _lasa_like(T=1000)
    for T in (1000, 100):
        f = tmp_path / f"ndt{T}.npz"
        np.savez(f, trajectories=np.transpose(Y[:, :T], (0, 2, 1)))  # (7, 2, T)
        for cmd in ("promp", "bgmm"):
            assert main_train([cmd, "--data", str(f), "--out", str(tmp_path / "x.pt")]) == 2
            err = capsys.readouterr().err
            assert err.startswith("error:") and "np.transpose" in err and err.count("\n") == 1
    assert not (tmp_path / "x.pt").exists()


def test_finetune_lowers_its_own_loss_in_metres_and_millimetres(lasa, tmp_path, capsys):
    """Before: loss 0.00187 → 9.61 (the KL to a rank-6 covariance in 40 dimensions), exit 0, and a
    UserWarning from lfd/training.py."""
    d, _ = lasa
    reps = {}
    for unit, scale in (("m", 1.0), ("mm", 1000.0)):
        model = tmp_path / f"{unit}.pt"
        assert main_train(["promp", "--data", str(d / f"{unit}.npz"), "--out", str(model)]) == 0
        capsys.readouterr()
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no stray UserWarning
            code = main_train(["finetune", "--model", str(model), "--kind", "promp", "--out", str(tmp_path / unit),
                               "--viapoint", "0.5", "0.0", str(0.02 * scale), "--steps", "15", "--lr", "0.05",
                               "--n-steps", "30", "--no-progress"])  # fmt: skip
        assert code == 0
        rep = json.loads(capsys.readouterr().out)
        assert rep["after"]["loss"] < 0.99 * rep["before"]["loss"]  # measured 0.978 (15 steps)
        assert rep["after"]["viapoint"] < rep["before"]["viapoint"]
        reps[unit] = rep
    # The same optimisation in both units (lr relative to the weights' spread, task loss in it).
    assert reps["m"]["after"]["loss"] == pytest.approx(reps["mm"]["after"]["loss"], rel=1e-4)
    assert reps["m"]["after"]["kl"] == pytest.approx(reps["mm"]["after"]["kl"], rel=1e-3)


def test_finetune_that_cannot_lower_its_loss_says_so(lasa, tmp_path, capsys):
    d, _ = lasa
    model = tmp_path / "m.pt"
    assert main_train(["promp", "--data", str(d / "m.npz"), "--out", str(model)]) == 0
    capsys.readouterr()
    # A via-point the mean already passes through: nothing to gain, any step only adds KL.
    p = ProMP(2, 20)
    p.load_state_dict(torch.load(model, weights_only=True))
    y = p.mean_trajectory(30)[15].tolist()
    code = main_train(["finetune", "--model", str(model), "--kind", "promp", "--out", str(tmp_path / "ft"),
                       "--viapoint", str(15 / 29), *map(str, y), "--steps", "5", "--lr", "1",
                       "--n-steps", "30", "--no-progress"])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: fine-tuning did not lower its loss") and err.count("\n") == 1
    assert not (tmp_path / "ft" / "model.pt").exists()


def test_gaussian_kl_floor_against_numpy_and_rank_deficient_covariance():
    from anticipatory.lfd.trainable import gaussian_kl

    rng = np.random.default_rng(0)
    D = 6
    X = rng.normal(size=(3, D))  # 3 samples: rank-2 covariance in 6 dims
    C1 = np.cov(X.T) + 1e-10 * np.eye(D)
    A = rng.normal(size=(D, D))
    C0 = A @ A.T / D
    m0, m1 = rng.normal(size=D), rng.normal(size=D)
    floor = 0.05
    delta = floor * np.trace(C1) / D
    P0, P1 = C0 + delta * np.eye(D), C1 + delta * np.eye(D)
    diff = m1 - m0
    ref = 0.5 * (np.trace(np.linalg.solve(P1, P0)) + diff @ np.linalg.solve(P1, diff) - D
                 + np.linalg.slogdet(P1)[1] - np.linalg.slogdet(P0)[1])
    t = lambda a: torch.as_tensor(a, dtype=torch.float64)  # noqa: E731
    assert float(gaussian_kl(t(m0), t(C0), t(m1), t(C1), floor=floor)) == pytest.approx(ref, rel=1e-8)
    assert float(gaussian_kl(t(m1), t(C1), t(m1), t(C1), floor=floor)) == pytest.approx(0.0, abs=1e-10)
    exact = float(gaussian_kl(t(m0), t(C0), t(m1), t(C1)))
    assert exact > 1e6 > float(gaussian_kl(t(m0), t(C0), t(m1), t(C1), floor=floor))  # finite off the support
    with pytest.raises(ValueError, match="floor"):
        gaussian_kl(t(m0), t(C0), t(m1), t(C1), floor=-1.0)
