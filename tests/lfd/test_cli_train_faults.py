"""Issue 24, item 3: ``lfd-train`` faults: every bad input gives one ``error:`` line and exit 2."""

import subprocess
import sys
import warnings

import numpy as np
import pytest
import torch

from anticipatory.lfd.train_cli import main_train


class _Evil:
    def __reduce__(self):
        return (exec, ("open('PWNED', 'w').write('x')",))


def _demos(tmp_path, scale=1.0, T=60):
    rng = np.random.default_rng(0)
    z = np.linspace(0, 1, T)
    Y = np.stack([np.stack([z, (0.3 + 0.05 * rng.normal()) * np.sin(np.pi * z)], -1) for _ in range(6)])
    f = tmp_path / f"d{scale:g}.npz"
    np.savez(f, trajectories=Y * scale)
    return f


def _one_error_line(err: str) -> str:
    lines = [ln for ln in err.replace("\r", "\n").splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


@pytest.fixture()
def fitted(tmp_path, capsys):
    model = tmp_path / "m.pt"
    assert main_train(["promp", "--data", str(_demos(tmp_path)), "--out", str(model), "--n-basis", "6"]) == 0
    capsys.readouterr()
    return model


def test_finetune_refuses_a_pickled_checkpoint_in_out(tmp_path, capsys, fitted, monkeypatch):
    """Before: a traceback and exit 1 (nothing executed)."""
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "ft"
    out.mkdir()
    torch.save({"model": _Evil()}, out / "checkpoint.pt")
    code = main_train(["finetune", "--model", str(fitted), "--kind", "promp", "--out", str(out),
                       "--viapoint", "0.5", "0.5", "0.5", "--steps", "2", "--no-progress"])  # fmt: skip
    assert code == 2 and "checkpoint" in _one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "PWNED").exists() and not (out / "model.pt").exists()
    # A checkpoint of another model (other shapes) is refused too.
    other = tmp_path / "o.pt"
    assert main_train(["promp", "--data", str(_demos(tmp_path)), "--out", str(other), "--n-basis", "4"]) == 0
    capsys.readouterr()
    out2 = tmp_path / "ft2"
    args = ["finetune", "--kind", "promp", "--out", str(out2), "--viapoint", "0.5", "0.5", "0.5", "--steps", "2",
            "--no-progress", "--lr", "0.1"]
    assert main_train(args + ["--model", str(other)]) == 0
    capsys.readouterr()
    assert (out2 / "checkpoint.pt").exists()
    assert main_train(args + ["--model", str(fitted)]) == 2
    assert "not a checkpoint of this model" in _one_error_line(capsys.readouterr().err)


def test_finetune_refuses_a_malicious_model_in_one_line(tmp_path, capsys, monkeypatch):
    """Before: a 6-line error (torch's unpickling message)."""
    monkeypatch.chdir(tmp_path)
    evil = tmp_path / "evil.pt"
    torch.save({"x": _Evil()}, evil)
    for kind in ("promp", "bgmm"):
        code = main_train(["finetune", "--model", str(evil), "--kind", kind, "--out", str(tmp_path / "o"),
                           "--viapoint", "0.5", "0", "0"])  # fmt: skip
        assert code == 2 and "refused to unpickle" in _one_error_line(capsys.readouterr().err)
    assert not (tmp_path / "PWNED").exists()
    lst = tmp_path / "list.pt"
    torch.save([torch.zeros(2)], lst)
    assert main_train(["finetune", "--model", str(lst), "--kind", "promp", "--out", str(tmp_path / "o"),
                       "--viapoint", "0.5", "0", "0"]) == 2  # fmt: skip
    _one_error_line(capsys.readouterr().err)


@pytest.mark.parametrize("scale", [1e154, 1e200, 1e300])
def test_huge_trajectories_give_no_numpy_warnings(tmp_path, capsys, scale):
    """Before: ×1e154 printed numpy overflow warnings before the ``error:`` line. Now either a
    finite model (the fit is standardised) or one ``error:`` line, and no warning."""
    data = _demos(tmp_path, scale)
    for cmd in (["promp"], ["promp", "--weight-model", "bgmm"], ["bgmm"]):
        out = tmp_path / "x.pt"
        out.unlink(missing_ok=True)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            code = main_train([*cmd, "--data", str(data), "--out", str(out)])
        assert not caught, [str(w.message) for w in caught]
        cap = capsys.readouterr()
        assert code in (0, 2), cap.err
        if code == 0:
            assert cap.err == ""
            sd = torch.load(out, weights_only=True)
            floats = [v for v in sd.values() if torch.is_tensor(v) and v.is_floating_point()]
            assert all(bool(torch.isfinite(v).all()) for v in floats)
        else:
            _one_error_line(cap.err)
            assert not out.exists()


def test_error_line_starts_on_its_own_line_with_the_progress_bar(tmp_path, fitted):
    """Before: without --no-progress the ``error:`` line was printed into the tqdm bar's line."""
    r = subprocess.run([sys.executable, "-m", "anticipatory.lfd.cli", "train", "finetune", "--model", str(fitted),
                        "--kind", "promp", "--out", str(tmp_path / "ft"), "--viapoint", "0.5", "0", "1e200",
                        "--steps", "3", "--task-scale", "none"],
                       capture_output=True, text=True, timeout=120)  # fmt: skip
    assert r.returncode == 2
    tail = r.stderr.replace("\r", "\n").splitlines()[-1]
    assert tail.startswith("error: ") and "not finite" in tail, r.stderr
