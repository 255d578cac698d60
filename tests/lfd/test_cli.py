"""lfd-active end to end: init, query, run, kill and resume, status, add, bad files (lfd-train: test_train_cli)."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from anticipatory.lfd.cli import main_active

ROOT = Path(__file__).resolve().parents[2]
# the value of the installed entry point synthetic-tilt
TASK = "anticipatory.experiments.pouring.task:SyntheticTiltTask"


def _init(d, *extra):
    args = ["init", str(d), "--task", TASK, "--task-arg", "dims=2", "--task-arg", "n_candidates=6",
            "--task-arg", "n_test=2", "--seed", "3", *extra]
    assert main_active(args) == 0


def _state(d):
    with np.load(d / "state.npz") as z:
        meta = json.loads(str(z["meta"]))
        return z["contexts"].copy(), z["trajectories"].copy(), meta


def _strip(history):
    return [{k: v for k, v in h.items() if k != "eval_seconds"} for h in history]


def test_cli_end_to_end_with_interrupted_run(tmp_path, capsys, monkeypatch):
    a, b = tmp_path / "a", tmp_path / "b"
    _init(a)
    capsys.readouterr()
    assert main_active(["query", str(a)]) == 0
    out = capsys.readouterr().out
    q = json.loads(out.splitlines()[0])
    assert set(q["context"]) == {"pitcher_fill", "mug_fill"} and np.isfinite(q["score"])
    assert (a / "query.png").stat().st_size > 0
    assert main_active(["run", str(a), "--iterations", "2", "--no-progress"]) == 0
    assert _state(a)[2]["history"][-1]["n_requested"] == 2
    # The query printed before equals the context the run then asked first.
    assert np.allclose(_state(a)[0][2], [q["context"]["pitcher_fill"], q["context"]["mug_fill"]])

    # A teacher interrupted during the second requested demonstration (Ctrl-C; SIGKILLs from
    # another process are in test_cli_faults.py): the first one is kept, the run resumes.
    from anticipatory.lfd.context_active import ActiveLearningSession

    _init(b)
    real, calls = ActiveLearningSession.add_demonstration, []

    def interrupted(self, *a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(ActiveLearningSession, "add_demonstration", interrupted)
    assert main_active(["run", str(b), "--iterations", "3", "--no-progress"]) == 130
    monkeypatch.undo()
    assert _state(b)[2]["history"][-1]["n_requested"] == 1
    assert main_active(["run", str(b), "--iterations", "3", "--no-progress"]) == 0

    # Same as an uninterrupted run of the same session.
    c = tmp_path / "c"
    _init(c)
    assert main_active(["run", str(c), "--iterations", "3", "--no-progress"]) == 0
    cb, tb, mb = _state(b)
    cc, tc, mc = _state(c)
    np.testing.assert_array_equal(cb, cc)
    np.testing.assert_array_equal(tb, tc)
    assert _strip(mb["history"]) == _strip(mc["history"])
    assert mb["rng"] == mc["rng"]
    assert len(mb["history"]) == 4  # initial + 3 requests, none lost, none duplicated

    capsys.readouterr()
    assert main_active(["status", str(b)]) == 0
    table = capsys.readouterr().out
    assert "requested" in table and len(table.splitlines()) >= 6
    assert (b / "status.png").stat().st_size > 0
    state = torch.load(b / "model.pt", weights_only=True)
    assert state["n_demos"] == 5


def test_add_demo_and_malformed_files(tmp_path, capsys):
    d = tmp_path / "s"
    _init(d, "--manual")
    good = tmp_path / "good.npz"
    np.savez(good, trajectory=np.sin(np.linspace(0, 3, 30))[:, None], context=np.array([0.4, 0.6]))
    assert main_active(["add", str(d), "--demo", str(good)]) == 0
    np.savez(tmp_path / "g2.npz", trajectory=np.cos(np.linspace(0, 3, 30))[:, None])
    assert main_active(["add", str(d), "--demo", str(tmp_path / "g2.npz"), "--context", "0.9", "0.2"]) == 0
    before = (d / "state.npz").read_bytes()

    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"\x00not an npz at all")
    np.savez(tmp_path / "nokey.npz", traj=np.zeros((30, 1)), context=np.array([0.5, 0.5]))
    np.savez(tmp_path / "shape.npz", trajectory=np.zeros((29, 1)), context=np.array([0.5, 0.5]))
    np.savez(tmp_path / "nan.npz", trajectory=np.full((30, 1), np.nan), context=np.array([0.5, 0.5]))
    np.savez(tmp_path / "ctx.npz", trajectory=np.zeros((30, 1)), context=np.array([0.5, 3.0]))
    np.savez(tmp_path / "ctxdim.npz", trajectory=np.zeros((30, 1)), context=np.array([0.5]))
    np.savez(tmp_path / "noctx.npz", trajectory=np.zeros((30, 1)))
    cases = {
        "garbage.npz": "not a readable .npz",
        "nokey.npz": "expected a key 'trajectories'",
        "shape.npz": r"trajectory must have shape (30, 1)",
        "nan.npz": "finite",
        "ctx.npz": "outside the task's context space",
        "ctxdim.npz": "'contexts' must hold 2 numbers",
        "noctx.npz": "no context",
        "missing.npz": "does not exist",
    }
    capsys.readouterr()
    for name, msg in cases.items():
        assert main_active(["add", str(d), "--demo", str(tmp_path / name)]) == 2, name
        err = capsys.readouterr().err
        assert err.startswith("error:") and msg in err, (name, err)
        assert (d / "state.npz").read_bytes() == before, f"{name} changed the session"
    assert main_active(["query", str(d)]) == 0
    assert main_active(["status", str(tmp_path / "nowhere")]) == 2
    assert main_active(["init", str(d), "--task", TASK]) == 2  # exists already
    assert main_active(["init", str(tmp_path / "x"), "--task", "no.such.module:Task"]) == 2
    assert main_active(["init", str(tmp_path / "y"), "--task", TASK, "--strategy", "magic"]) == 2
    assert "invalid choice: 'magic'" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["frobnicate"], []])
def test_module_entry_usage(argv):
    from anticipatory.lfd.cli import main

    assert main(argv) == 2
