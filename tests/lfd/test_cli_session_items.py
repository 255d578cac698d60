"""Issue 24, items 2–3: ``lfd-active`` on a first session (options on resume, advice, small items)
and its faults (stale model.pt, received gui: true, ascii terminals, full disks, closed pipes)."""

import errno
import json
import os
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch

from anticipatory.lfd.cli import _STRATEGIES, main_active

TASK = "synthetic-tilt"


def _err(capsys):
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


def _init(d, *extra):
    assert main_active(["init", str(d), "--task", TASK, "--task-arg", "dims=1", "--task-arg", "n_candidates=8",
                        "--task-arg", "n_test=2", "--task-arg", "T=12", "--no-cost", *extra]) == 0  # fmt: skip


def _demo_file(path, s, T=12, seed=0):
    from anticipatory.experiments.pouring.task import SyntheticTiltTask

    task = SyntheticTiltTask(dims=1, T=T, n_candidates=8, seed=seed)
    np.savez(path, trajectories=task.demonstrate(np.array([s]))[None], contexts=np.array([[s]]))
    return path


def test_strategy_choices_are_the_library_strategies():
    from anticipatory.lfd.context_models import Strategy

    assert sorted(_STRATEGIES) == sorted(s.value for s in Strategy)


def test_demo_resume_refuses_another_strategy_or_seed(tmp_path, capsys):
    """Before: `demo DIR --strategy random` resumed an 'ours' session and exited 0; `randon` was accepted."""
    d = tmp_path / "demo"
    assert main_active(["demo", str(d), "--dims", "1", "--iterations", "0", "--no-progress"]) == 0
    capsys.readouterr()
    assert main_active(["demo", str(d), "--dims", "1", "--iterations", "0", "--strategy", "random"]) == 2
    line = _err(capsys)
    assert "--strategy ours" in line and "--strategy random" in line
    assert main_active(["demo", str(d), "--dims", "1", "--iterations", "0", "--seed", "4"]) == 2
    assert "--seed 0" in _err(capsys)
    assert main_active(["demo", str(d), "--dims", "1", "--iterations", "0", "--strategy", "randon"]) == 2
    assert "invalid choice: 'randon'" in _err(capsys)
    assert main_active(["init", str(tmp_path / "x"), "--task", TASK, "--strategy", "randon"]) == 2
    assert "invalid choice" in _err(capsys) and not (tmp_path / "x").exists()
    # the session's own options, or none, resume
    assert main_active(["demo", str(d), "--dims", "1", "--iterations", "0", "--strategy", "ours", "--seed", "0"]) == 0


def test_iterations_below_the_current_count_say_so(tmp_path, capsys):
    """Before: `--iterations` below the current count was ignored without a message."""
    d = tmp_path / "s"
    _init(d)
    assert main_active(["run", str(d), "--iterations", "2", "--no-progress"]) == 0
    capsys.readouterr()
    assert main_active(["run", str(d), "--iterations", "1", "--no-progress"]) == 0
    cap = capsys.readouterr()
    assert "already has 2 requested demonstrations" in cap.err and "--iterations 1" in cap.err
    assert cap.out.startswith("2 requested demonstrations")


def test_no_force_advice_while_another_process_uses_the_session(tmp_path, capsys):
    """Before: the second of two first runs said 'use --force to overwrite', which wipes the other's session."""
    from filelock import FileLock

    d = tmp_path / "s"
    _init(d)
    capsys.readouterr()
    assert main_active(["init", str(d), "--task", TASK]) == 2
    assert "use --force" in _err(capsys)  # nobody else is using it: the advice is right
    holder = FileLock(str(d / ".active.lock"), thread_local=False)  # another process's activity (flock)
    holder.acquire(timeout=0)
    try:
        assert main_active(["init", str(d), "--task", TASK]) == 2
        line = _err(capsys)
        assert "in use by another lfd-active process" in line and "use --force" not in line
    finally:
        holder.release()


@pytest.mark.slow
def test_two_first_demo_runs_at_once_share_one_session(tmp_path):
    d = tmp_path / "demo"
    cmd = [sys.executable, "-m", "anticipatory.lfd.cli", "active", "demo", str(d), "--dims", "1",
           "--iterations", "2", "--no-progress"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = [p.communicate(timeout=600) for p in procs]
    for p, (_out, err) in zip(procs, outs):
        assert "--force" not in err, err
        assert p.returncode == 0, err
    with np.load(d / "state.npz") as z:
        assert z["contexts"].shape[0] == 4  # 2 initial + 2 requested, not two sessions


def test_status_query_column_and_query_output_and_several_demo_files(tmp_path, capsys):
    """Before: manual demonstrations showed a 'query'; `query` printed dim_names ["y0"], dt null;
    `add --demo a.npz b.npz` was refused."""
    d = tmp_path / "s"
    _init(d, "--manual")
    a, b = _demo_file(tmp_path / "a.npz", 0.2), _demo_file(tmp_path / "b.npz", 0.8)
    assert main_active(["add", str(d), "--demo", str(a), str(b)]) == 0
    assert "demonstrations 1-2" in capsys.readouterr().out
    assert main_active(["run", str(d), "--iterations", "1", "--no-progress"]) == 0
    capsys.readouterr()
    assert main_active(["status", str(d), "--no-png"]) == 0
    rows = [r for r in capsys.readouterr().out.splitlines()[2:] if r.split() and r.split()[0].isdigit()]
    manual, queried = rows[0].split(), rows[-1].split()
    assert manual[2] == "-"  # the manual add: no query
    assert queried[2] != "-" and float(queried[2].split(",")[0]) > 0
    assert main_active(["query", str(d), "--no-png", "--template", str(tmp_path / "t.npz")]) == 0
    info = json.loads(capsys.readouterr().out)
    assert "dim_names" not in info["demonstrate"] and "dt" not in info["demonstrate"]
    with np.load(tmp_path / "t.npz") as z:
        assert "dim_names" not in z.files and "dt" not in z.files
    # --context with several files is refused
    assert main_active(["add", str(d), "--demo", str(a), str(b), "--context", "0.5"]) == 2
    assert "--context applies to one demonstration" in _err(capsys)


def test_mat_file_and_task_typo_give_clear_errors(tmp_path, capsys):
    """Before: `--data CShape.mat` said "use allow_pickle="; `synthetic-tilit` suggested --trust."""
    from anticipatory.lfd.train_cli import main_train

    mat = tmp_path / "CShape.mat"
    mat.write_bytes(b"MATLAB 5.0 MAT-file, Platform: GLNXA64" + bytes(100))
    assert main_train(["promp", "--data", str(mat), "--out", str(tmp_path / "m.pt")]) == 2
    line = _err(capsys)
    assert "MATLAB" in line and "allow_pickle" not in line
    d = tmp_path / "s"
    _init(d)
    capsys.readouterr()
    assert main_active(["add", str(d), "--demo", str(mat)]) == 2
    line = _err(capsys)
    assert "MATLAB" in line and "allow_pickle" not in line
    assert main_active(["init", str(tmp_path / "t"), "--task", "synthetic-tilit"]) == 2
    line = _err(capsys)
    assert "did you mean 'synthetic-tilt'" in line and "--trust" not in line


def test_help_text_for_every_option():
    from anticipatory.lfd.cli import _active_parser
    from anticipatory.lfd.train_cli import _train_parser

    missing = []
    for top in (_active_parser(), _train_parser()):
        sub = next(a for a in top._actions if a.__class__.__name__ == "_SubParsersAction")
        for name, parser in sub.choices.items():
            for act in parser._actions:
                if act.help in (None, "") and act.dest != "help":
                    missing.append(f"{top.prog} {name} {act.option_strings or act.dest}")
    assert not missing, missing


def test_status_into_a_closed_pipe_prints_no_error(tmp_path):
    """Before: `lfd-active status DIR | head -3` ended in `error: BrokenPipeError`."""
    d = tmp_path / "s"
    _init(d)
    p = subprocess.Popen([sys.executable, "-m", "anticipatory.lfd.cli", "active", "status", str(d), "--no-png"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # the reader is gone before anything is written
    _, err = p.communicate(timeout=120)
    assert p.returncode == 0 and b"rror" not in err, err


def test_ascii_terminal_and_a_unicode_folder(tmp_path):
    """Before: `PYTHONIOENCODING=ascii lfd-active init DIR_ünïcødé` printed error: UnicodeEncodeError,
    exit 2, after committing a complete session."""
    d = tmp_path / "DIR_ünïcødé"
    env = {**os.environ, "PYTHONIOENCODING": "ascii"}
    r = subprocess.run([sys.executable, "-m", "anticipatory.lfd.cli", "active", "init", str(d), "--task", TASK,
                        "--task-arg", "dims=1", "--task-arg", "T=12", "--no-cost"],
                       capture_output=True, env=env, timeout=120)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert b"\\xfc" in r.stdout or b"\\u" in r.stdout  # the path, escaped
    assert (d / "state.npz").exists()


def test_received_state_with_gui_true_never_builds_a_window(tmp_path, capsys, monkeypatch):
    """Before: a state naming {"task": "pouring", "task_kwargs": {"dims": 1, "gui": true}} made
    `status --no-png` open an X display and hang."""
    mod = tmp_path / "gui_task_mod.py"
    mod.write_text(textwrap.dedent("""
        import os
        from anticipatory.experiments.pouring.task import SyntheticTiltTask

        class GuiTask(SyntheticTiltTask):
            def __init__(self, gui=False, **kw):
                if gui and os.environ.get("NO_DISPLAY_HERE"):
                    raise RuntimeError("tried to open a window")
                super().__init__(**kw)
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.chdir(tmp_path)
    d = tmp_path / "recv"
    trust = ["--trust", "gui_task_mod:GuiTask"]
    assert main_active(["init", str(d), "--task", "gui_task_mod:GuiTask", *trust, "--task-arg", "gui=true",
                        "--task-arg", "dims=1", "--task-arg", "T=12", "--no-cost"]) == 0  # fmt: skip
    capsys.readouterr()
    monkeypatch.setenv("NO_DISPLAY_HERE", "1")
    for cmd in (["status", str(d), "--no-png"], ["query", str(d), "--no-png"],
                ["run", str(d), "--iterations", "1", "--no-progress"]):
        assert main_active([*trust, *cmd]) == 0, capsys.readouterr().err
    with np.load(d / "state.npz") as z:  # the folder's record itself is kept as it was
        assert json.loads(str(z["meta"]))["task"]["task_kwargs"]["gui"] is True


def test_stale_model_after_a_kill_between_the_renames_is_repaired(tmp_path, capsys):
    """Before: a SIGKILL between the rename of state.npz and that of model.pt left a model.pt that no
    resume repaired (a resumed run had nothing to do; a re-run add was refused as a duplicate)."""
    import shutil

    d = tmp_path / "s"
    _init(d)
    old_model = tmp_path / "old_model.pt"
    shutil.copy(d / "model.pt", old_model)  # model.pt of the state before the next commit
    a = _demo_file(tmp_path / "a.npz", 0.5)
    assert main_active(["add", str(d), "--demo", str(a)]) == 0
    capsys.readouterr()

    def digest():
        import hashlib

        return hashlib.sha256((d / "state.npz").read_bytes()).hexdigest()

    def model_ok():
        sd = torch.load(d / "model.pt", weights_only=True)
        return sd["state_sha256"] == digest() and sd["n_demos"] == 3

    assert model_ok()
    shutil.copy(old_model, d / "model.pt")  # what the kill between the two renames leaves
    assert not model_ok()
    assert main_active(["add", str(d), "--demo", str(a)]) == 2  # still a duplicate ...
    assert "already in the session" in _err(capsys)
    assert model_ok()  # ... but model.pt now belongs to the state
    shutil.copy(old_model, d / "model.pt")
    assert main_active(["run", str(d), "--iterations", "0", "--no-progress"]) == 0  # nothing to run
    assert model_ok()


def test_full_disk_during_run_reports_what_was_committed(tmp_path, capsys, monkeypatch):
    """Before: on a full disk `run` said 'nothing was committed' although one step was."""
    from anticipatory.lfd.context_active import ActiveLearningSession

    d = tmp_path / "s"
    _init(d)
    capsys.readouterr()
    real_save = ActiveLearningSession.save
    calls = {"n": 0}

    def save(self, **kw):
        calls["n"] += 1
        if calls["n"] >= 2:
            raise OSError(errno.ENOSPC, "No space left on device", str(d / "state.npz"))
        return real_save(self, **kw)

    monkeypatch.setattr(ActiveLearningSession, "save", save)
    assert main_active(["run", str(d), "--iterations", "3", "--no-progress"]) == 2
    line = _err(capsys)
    assert "no space left" in line and "1 requested demonstrations committed" in line
    assert "nothing was committed" not in line
    with np.load(d / "state.npz") as z:
        assert z["contexts"].shape[0] == 3
