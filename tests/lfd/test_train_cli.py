"""lfd-train end to end: promp, bgmm, finetune; bad arguments and files exit 2 with ``error: ...``."""

import json

import numpy as np
import torch

from lfd.train_cli import main_train


def test_lfd_train_promp(tmp_path, capsys):
    from lfd.promp import ProMP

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
