"""lfd-train end to end: promp, bgmm, finetune; bad arguments and files exit 2 with ``error: ...``."""

import json

import numpy as np
import pytest
import torch

from anticipatory.lfd.train_cli import main_train


def test_lfd_train_promp(tmp_path, capsys):
    from anticipatory.lfd.promp import ProMP

    rng = np.random.default_rng(0)
    z = np.linspace(0, 1, 40)
    S = rng.uniform(0, 1, (12, 1))
    Y = np.stack([(1 + s) * np.sin(np.pi * z)[:, None] + 0.01 * rng.normal(size=(40, 1)) for s in S[:, 0]])
    data = tmp_path / "demos.npz"
    np.savez(data, trajectories=Y, contexts=S)
    out = tmp_path / "model.pt"
    assert main_train(["promp", "--data", str(data), "--out", str(out), "--weight-model", "gaussian"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["n_demos"] == 12 and info["n_context"] == 1
    promp = ProMP(1, 20)
    promp.load_state_dict(torch.load(out, weights_only=True))
    # The joint Gaussian's context-conditioned mean reproduces the data's linear trend in s.
    traj = promp.condition_on_context(torch.tensor([[0.5]], dtype=torch.float64)).mean_trajectory(40)
    np.testing.assert_allclose(traj[0, :, 0].numpy(), 1.5 * np.sin(np.pi * z), atol=0.05)
    assert main_train(["promp", "--data", str(data), "--out", str(tmp_path / "b.pt")]) == 0  # BGMM default
    bad = tmp_path / "bad.npz"
    np.savez(bad, trajectories=np.zeros((1, 5, 1)))
    assert main_train(["promp", "--data", str(bad), "--out", str(tmp_path / "c.pt")]) == 2
    assert "N >= 2" in capsys.readouterr().err
    assert not (tmp_path / "c.pt").exists()


def test_lfd_train_bad_arguments(tmp_path, capsys):
    rng = np.random.default_rng(1)
    Y = np.sin(np.linspace(0, 3, 30))[None, :, None] + 0.01 * rng.normal(size=(6, 30, 1))
    data = tmp_path / "d.npz"
    np.savez(data, trajectories=Y)
    # --n-basis 0: a clear error, not a traceback.
    assert main_train(["promp", "--data", str(data), "--out", str(tmp_path / "m.pt"), "--n-basis", "0"]) == 2
    assert "--n-basis" in capsys.readouterr().err
    # --out an existing directory.
    assert main_train(["promp", "--data", str(data), "--out", str(tmp_path), "--weight-model", "gaussian"]) == 2
    assert "is a directory" in capsys.readouterr().err
    # Finite input whose covariances overflow (x 1e200) is refused rather than saved with inf.
    huge = tmp_path / "huge.npz"
    np.savez(huge, trajectories=Y * 1e200)
    out = tmp_path / "huge.pt"
    assert main_train(["promp", "--data", str(huge), "--out", str(out), "--weight-model", "gaussian"]) == 2
    assert "error:" in capsys.readouterr().err
    assert not out.exists()


def _line_demos(tmp_path, n=6, T=25):
    rng = np.random.default_rng(0)
    z = np.linspace(0, 1, T)
    Y = np.stack([np.stack([z, (0.3 + 0.05 * rng.normal()) * np.sin(np.pi * z)], -1) for _ in range(n)])
    data = tmp_path / "demos.npz"
    np.savez(data, trajectories=Y + 0.002 * rng.normal(size=Y.shape))
    return data, Y


def test_lfd_train_bgmm_fits_a_velocity_policy(tmp_path, capsys):
    from anticipatory.lfd.trainable import TrainableBGMMPolicy

    data, Y = _line_demos(tmp_path)
    out = tmp_path / "pol.pt"
    assert main_train(["bgmm", "--data", str(data), "--out", str(out), "--n-components", "3"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["dim_x"] == 2 and info["dim_u"] == 2 and info["n_pairs"] == 6 * 24
    pol = TrainableBGMMPolicy.from_state_dict(torch.load(out, weights_only=True))
    # The demonstrations move along +x at 1 unit/s: the policy's mean velocity there agrees.
    x = torch.as_tensor(Y[0, 5:20:5])
    np.testing.assert_allclose(pol.mean(x)[:, 0].detach().numpy(), 1.0, atol=0.1)
    assert main_train(["bgmm", "--data", str(data), "--out", str(tmp_path / "p.pt"), "--device", "nonsense"]) == 2
    assert "--device" in capsys.readouterr().err


def test_lfd_train_finetune_promp_through_lqt_reduces_task_loss_and_resumes(tmp_path, capsys):
    data, Y = _line_demos(tmp_path)
    model = tmp_path / "promp.pt"
    assert main_train(["promp", "--data", str(data), "--out", str(model), "--weight-model", "gaussian",
                       "--n-basis", "6"]) == 0  # fmt: skip
    capsys.readouterr()
    out = tmp_path / "ft"
    args = ["finetune", "--model", str(model), "--kind", "promp", "--out", str(out), "--controller", "lqt",
            "--viapoint", "0.5", "0.5", "0.6", "--steps", "12", "--lr", "5", "--n-steps", "20",
            "--kl-weight", "1e-6", "--checkpoint-every", "4", "--no-progress"]  # fmt: skip
    assert main_train(args) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["after"]["task"] < 0.6 * rep["before"]["task"]  # measured 0.53
    for name in ("model.pt", "history.json", "loss.png", "checkpoint.pt"):
        assert (out / name).exists()
    # Resume: a longer run from the checkpoint equals an uninterrupted one.
    args16 = [a if a != "12" else "16" for a in args]
    assert main_train(args16) == 0
    resumed = json.loads(capsys.readouterr().out)
    out2 = tmp_path / "ft2"
    assert main_train([a if a != str(out) else str(out2) for a in args16]) == 0
    fresh = json.loads(capsys.readouterr().out)
    assert resumed["steps"] == fresh["steps"] == 16
    assert resumed["after"]["loss"] == pytest.approx(fresh["after"]["loss"], rel=1e-9)


def test_lfd_train_finetune_bgmm_and_errors(tmp_path, capsys):
    data, Y = _line_demos(tmp_path, n=4, T=15)
    pol = tmp_path / "pol.pt"
    assert main_train(["bgmm", "--data", str(data), "--out", str(pol), "--n-components", "2"]) == 0
    capsys.readouterr()
    out = tmp_path / "ftb"
    args = ["finetune", "--model", str(pol), "--kind", "bgmm", "--data", str(data), "--out", str(out),
            "--box-upper", "10", "0.2", "--steps", "5", "--lr", "0.02", "--kl-weight", "0.01", "--no-progress"]
    assert main_train(args) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["after"]["task"] < rep["before"]["task"]
    assert main_train(["finetune", "--model", str(pol), "--kind", "promp", "--out", str(tmp_path / "x"),
                       "--viapoint", "0.5", "0", "0"]) == 2  # fmt: skip
    assert "not a ProMP state dict" in capsys.readouterr().err
    assert main_train(["finetune", "--model", str(pol), "--kind", "bgmm", "--data", str(data), "--out",
                       str(tmp_path / "y")]) == 2  # fmt: skip
    assert "give a task" in capsys.readouterr().err
