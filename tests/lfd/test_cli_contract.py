"""lfd-active's contract (issue 14): no lost demonstration, no code from data, one `error:` line with
exit 2 and nothing written, one demonstration schema, read-only sessions, templates.

In-process and small (SyntheticTiltTask, T = 10, 1-D contexts, no cost) so that the whole file runs in
seconds; the subprocess fault injection is in test_cli_faults.py.
"""

import ast
import hashlib
import json
import os
import re
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from anticipatory.lfd.cli import main_active
from anticipatory.lfd.io import DEMO_KEYS, load_demonstrations, save_demonstrations

ROOT = Path(__file__).resolve().parents[2]
ARGS = ["--task", "synthetic-tilt", "--task-arg", "T=10", "--task-arg", "n_candidates=8", "--seed", "1",
        "--no-cost"]


def _files(d):
    return {p.name: p.read_bytes() for p in sorted(Path(d).iterdir()) if p.is_file() and p.name != ".lock"}


def _err(capsys):
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    return lines[0]


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    d = tmp_path_factory.mktemp("base") / "s"
    assert main_active(["init", str(d), *ARGS]) == 0
    return d


@pytest.fixture
def sess(base, tmp_path):
    d = tmp_path / "s"
    shutil.copytree(base, d)
    return d


def _state(d):
    with np.load(d / "state.npz") as z:
        return z["contexts"].copy(), z["trajectories"].copy(), json.loads(str(z["meta"]))


def _demo(path, s, T=10, scale=1.0, **extra):
    np.savez(path, trajectories=scale * np.sin(np.linspace(0, 3, T))[:, None] + s, contexts=np.array([s]), **extra)
    return str(path)


# ------------------------------------------------------------------------------ security
def test_session_files_never_run_code(sess, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    pwned = tmp_path / "pwned"
    # (a) session.json rewritten to a command: ignored as code, refused as inconsistent.
    (sess / "session.json").write_text(json.dumps({"task": "os:system", "task_kwargs": {"command": f"touch {pwned}"}}))
    capsys.readouterr()
    assert main_active(["status", str(sess)]) == 2
    assert "mixes two sessions" in _err(capsys) and not pwned.exists()
    # (b) the same in state.npz itself (the authoritative copy): not an installed task -> refused before import.
    (sess / "session.json").unlink()
    c, t, meta = _state(sess)
    meta["task"] = {"task": "os:system", "task_kwargs": {"command": f"touch {pwned}"}}
    np.savez(sess / "state.npz", contexts=c, trajectories=t, meta=np.array(json.dumps(meta)))
    for cmd in (["status", str(sess)], ["query", str(sess)], ["run", str(sess), "--iterations", "1"]):
        assert main_active(cmd) == 2
        line = _err(capsys)
        assert "not an installed 'anticipatory.tasks' entry point" in line and "--trust os:system" in line
    assert not pwned.exists()


def test_trusted_import_path_from_the_current_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "my_task_trust.py").write_text(
        "from anticipatory.experiments.pouring.task import SyntheticTiltTask\n"
        "class Mine(SyntheticTiltTask):\n    pass\n")
    d = tmp_path / "m"
    base = ["--task", "my_task_trust:Mine", "--task-arg", "T=10", "--no-cost"]
    assert main_active(["init", str(d), *base]) == 2
    assert "--trust my_task_trust:Mine" in _err(capsys) and not d.exists()
    assert main_active(["init", str(d), *base, "--trust", "my_task_trust:Mine"]) == 0
    assert main_active(["status", str(d)]) == 2  # trust is per command, never remembered from the folder
    _err(capsys)
    assert main_active(["--trust", "my_task_trust:Mine", "status", str(d), "--no-png"]) == 0
    assert "my_task_trust:Mine" in capsys.readouterr().out


def test_entry_point_of_another_installed_distribution(tmp_path, capsys, monkeypatch):
    """A package of your own registers its task in the entry-point group (as pip install would)."""
    pkg = tmp_path / "site"
    pkg.mkdir()
    (pkg / "teacher_tasks_ep.py").write_text(
        "from anticipatory.experiments.pouring.task import SyntheticTiltTask\nclass Teach(SyntheticTiltTask):\n "
            "   pass\n")
    info = pkg / "teacher_tasks_ep-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: teacher-tasks-ep\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[anticipatory.tasks]\nteach = teacher_tasks_ep:Teach\n")
    monkeypatch.syspath_prepend(str(pkg))
    assert main_active(["tasks"]) == 0
    assert re.search(r"teach\s+teacher_tasks_ep:Teach", capsys.readouterr().out)
    assert main_active(["init", str(tmp_path / "t"), "--task", "teach", "--task-arg", "T=10", "--no-cost"]) == 0


def test_cli_does_not_import_experiments():
    for mod in ("cli.py", "tasks.py", "io.py", "context_active.py"):
        tree = ast.parse((ROOT / "lfd" / mod).read_text())
        names = [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        names += [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
        assert not [m for m in names if m.split(".")[0] == "experiments"], mod


# ------------------------------------------------------------------------------ consistency
def test_state_of_another_task_is_refused(sess, tmp_path, capsys):
    other = tmp_path / "other"
    assert main_active(["init", str(other), "--task", "synthetic-tilt", "--task-arg", "T=30",
                        "--task-arg", "n_candidates=8", "--no-cost"]) == 0
    shutil.copy(other / "state.npz", sess / "state.npz")  # a T = 30 state under the T = 10 session
    capsys.readouterr()
    assert main_active(["query", str(sess)]) == 2
    assert "mixes two sessions" in _err(capsys)
    # The state itself says T = 10 but holds T = 30 trajectories: the fingerprint refuses it.
    c, t, meta = _state(other)
    meta["task"]["task_kwargs"]["T"] = 10
    np.savez(sess / "state.npz", contexts=c, trajectories=t, meta=np.array(json.dumps(meta)))
    (sess / "session.json").unlink()
    assert main_active(["query", str(sess)]) == 2
    line = _err(capsys)
    assert "recorded under another task" in line and "trajectory_shape" in line


def test_init_force_is_atomic(sess, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "failing_task_init.py").write_text(
        "from anticipatory.experiments.pouring.task import SyntheticTiltTask\n"
        "class Broken(SyntheticTiltTask):\n"
        "    def demonstrate(self, s):\n        raise RuntimeError('teacher unavailable')\n")
    before = _files(sess)
    assert main_active(["init", str(sess), "--force", "--task", "failing_task_init:Broken", "--trust",
                        "failing_task_init:Broken", "--no-cost"]) == 2
    assert "teacher unavailable" in _err(capsys)
    assert _files(sess) == before
    assert main_active(["query", str(sess), "--no-png"]) == 0
    # Killed between the commit (state.npz) and the session.json copy: the folder stays usable.
    import anticipatory.lfd.cli as cli

    def killed(*_a, **_k):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_write_mirror", killed)
    assert main_active(["init", str(sess), "--force", "--task", "synthetic-tilt", "--task-arg", "T=12",
                        "--no-cost"]) == 130
    monkeypatch.undo()
    assert json.loads((sess / "session.json").read_text())["task_kwargs"]["T"] == 10  # the old copy
    capsys.readouterr()
    assert main_active(["status", str(sess), "--no-png"]) == 0
    assert _state(sess)[1].shape[1] == 12
    assert main_active(["run", str(sess), "--iterations", "1", "--no-progress"]) == 0
    assert json.loads((sess / "session.json").read_text())["task_kwargs"]["T"] == 12  # repaired under the lock


def test_model_pt_belongs_to_the_committed_state(sess, tmp_path, monkeypatch):
    from anticipatory.lfd.context_active import ActiveLearningSession
    from anticipatory.lfd.tasks import make_task

    assert main_active(["add", str(sess), "--demo", _demo(tmp_path / "a.npz", 0.33)]) == 0
    digest = hashlib.sha256((sess / "state.npz").read_bytes()).hexdigest()
    sd = torch.load(sess / "model.pt", weights_only=True)
    assert sd["state_sha256"] == digest and sd["n_demos"] == 3
    # A crash right after the commit: model.pt is still the old one (and says so), its temporary stays.
    import anticipatory.lfd.context_active as ca

    real = ca.commit_temp

    def crash_on_model(tmp, path):
        if Path(path).name == "model.pt":
            raise KeyboardInterrupt
        real(tmp, path)

    monkeypatch.setattr(ca, "commit_temp", crash_on_model)
    assert main_active(["add", str(sess), "--demo", _demo(tmp_path / "b.npz", 0.66)]) == 130
    monkeypatch.undo()
    assert _state(sess)[0].shape[0] == 4
    assert list(sess.glob(".model.pt.*.tmp"))
    _, task = make_task("synthetic-tilt", {"T": 10, "n_candidates": 8})
    assert ActiveLearningSession.load(task, sess).saved_model_state() is None  # stale: not trusted
    assert main_active(["add", str(sess), "--demo", _demo(tmp_path / "c.npz", 0.9)]) == 0
    assert not list(sess.glob(".*.tmp"))  # cleaned under the lock
    loaded = ActiveLearningSession.load(task, sess)
    assert loaded.saved_model_state()["n_demos"] == 5


# ------------------------------------------------------------------------------ error contract
BAD_STATES = {
    "empty": b"",
    "truncated": None,  # first half of the real file
    "random": bytes(np.random.default_rng(0).integers(0, 256, 4000, dtype=np.uint8)),
}


@pytest.mark.parametrize("kind", sorted(BAD_STATES))
def test_corrupt_state_is_one_error_line(sess, capsys, kind):
    data = BAD_STATES[kind]
    if data is None:
        full = (sess / "state.npz").read_bytes()
        data = full[: len(full) // 2]
    (sess / "state.npz").write_bytes(data)
    before = _files(sess)
    for cmd in ("status", "query"):
        assert main_active([cmd, str(sess)]) == 2
        assert "state.npz" in _err(capsys)
    assert main_active(["run", str(sess), "--iterations", "1"]) == 2
    _err(capsys)
    assert _files(sess) == before


@pytest.mark.parametrize("text", ["{not json", "[1, 2]", '{"task": 3}', '{"task_kwargs": {}}',
                                  '{"task": "synthetic-tilt", "task_kwargs": [1]}'])
def test_malformed_session_json(sess, capsys, text):
    (sess / "session.json").write_text(text)
    assert main_active(["status", str(sess)]) == 2
    assert "session.json" in _err(capsys)


def test_task_import_or_constructor_errors(tmp_path, capsys):
    assert main_active(["init", str(tmp_path / "a"), "--task", "synthetic-tilt", "--task-arg", "dims=7"]) == 2
    assert "dims must be 1, 2 or 3" in _err(capsys)
    assert main_active(["init", str(tmp_path / "b"), "--task", "synthetic-tilt", "--task-arg", "bogus=1"]) == 2
    assert "unexpected keyword" in _err(capsys)
    assert main_active(["init", str(tmp_path / "c"), "--task", "no.such.module:Task", "--trust",
                        "no.such.module:Task"]) == 2
    assert "cannot import task module" in _err(capsys)
    assert main_active(["init", str(tmp_path / "d"), *ARGS, "--iterations"]) == 2  # argparse: same contract
    _err(capsys)
    assert not any((tmp_path / n).exists() for n in "abcd")


def test_run_arguments_and_exhaustion(sess, capsys):
    before = _files(sess)
    assert main_active(["run", str(sess), "--iterations", "-3"]) == 2
    assert "--iterations must be >= 0" in _err(capsys)
    assert main_active(["run", str(sess), "--iterations", "50"]) == 2
    assert "at most 6" in _err(capsys)  # 8 candidates, 2 initial
    assert _files(sess) == before


def test_query_json_is_strict_and_template_round_trips(tmp_path, capsys):
    d = tmp_path / "r"
    assert main_active(["init", str(d), *ARGS, "--strategy", "random"]) == 0
    capsys.readouterr()
    tpl = tmp_path / "todo.npz"
    assert main_active(["query", str(d), "--template", str(tpl), "--no-png"]) == 0
    line = capsys.readouterr().out.splitlines()[0]

    def no_constants(c):
        raise AssertionError(f"invalid JSON constant {c}")

    q = json.loads(line, parse_constant=no_constants)
    assert q["score"] is None and q["demonstrate"]["trajectories"] == [10, 1]
    with np.load(tpl) as z:
        assert set(z.files) <= set(DEMO_KEYS) and z["trajectories"].shape == (1, 10, 1)
        np.testing.assert_allclose(z["contexts"][0], [q["context"]["pitcher_fill"]])
        filled = {k: z[k] for k in z.files}
    with pytest.raises(ValueError, match="finite"):  # an unfilled template is not a demonstration
        load_demonstrations(tpl)
    assert main_active(["add", str(d), "--demo", str(tpl)]) == 2
    _err(capsys)
    filled["trajectories"] = np.linspace(0, 1, 10)[None, :, None]
    np.savez(tpl, **filled)
    assert main_active(["add", str(d), "--demo", str(tpl)]) == 0


def test_bad_demonstrations(sess, tmp_path, capsys):
    before = _files(sess)
    z = np.linspace(0, 1, 10)[:, None]
    np.savez(tmp_path / "complex.npz", trajectories=z + 1j * z, contexts=[0.5])
    np.savez(tmp_path / "huge.npz", trajectories=np.full((10, 1), 1e308) * np.linspace(-1, 1, 10)[:, None],
             contexts=[0.5])
    np.savez(tmp_path / "bool.npz", trajectories=np.ones((10, 1), bool), contexts=[0.5])
    np.savez(tmp_path / "pickled.npz", trajectories=np.array([z, z[:5]], dtype=object), contexts=[0.5])
    cases = {"complex.npz": "complex", "huge.npz": "", "bool.npz": "numeric", "pickled.npz": "not a readable"}
    for name, msg in cases.items():
        assert main_active(["add", str(sess), "--demo", str(tmp_path / name)]) == 2, name
        assert msg in _err(capsys), name
        assert _files(sess) == before, name


def test_duplicates_refused_unless_asked(sess, tmp_path, capsys):
    f = _demo(tmp_path / "a.npz", 0.42)
    assert main_active(["add", str(sess), "--demo", f]) == 0
    before = _files(sess)
    assert main_active(["add", str(sess), "--demo", f]) == 2
    assert "already in the session (demonstration 3" in _err(capsys)
    assert _files(sess) == before
    assert main_active(["add", str(sess), "--demo", f, "--allow-duplicate"]) == 0
    assert _state(sess)[0].shape[0] == 4


def test_enospc_while_writing(sess, tmp_path, capsys, monkeypatch):
    import errno

    import anticipatory.lfd.io

    before = _files(sess)

    def full(fd, data):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(anticipatory.lfd.io, "_write_all", full)
    assert main_active(["add", str(sess), "--demo", _demo(tmp_path / "a.npz", 0.5)]) == 2
    assert "no space left" in _err(capsys)
    assert main_active(["run", str(sess), "--iterations", "1", "--no-progress"]) == 2
    _err(capsys)
    monkeypatch.undo()
    assert _files(sess) == before and not list(sess.glob(".*.tmp"))


def test_read_only_session(sess, tmp_path, capsys, monkeypatch):
    import errno

    import anticipatory.lfd.io

    os.chmod(sess, 0o555)
    if os.geteuid() == 0:  # root ignores permissions: make every write into the folder fail as EROFS would
        real = anticipatory.lfd.io.write_temp

        def ro(path, data):
            if Path(path).parent.resolve() == sess.resolve():
                raise OSError(errno.EROFS, "Read-only file system", str(path))
            return real(path, data)

        monkeypatch.setattr(anticipatory.lfd.io, "write_temp", ro)
        import filelock

        real_acquire = filelock.FileLock.acquire

        def ro_lock(self, *a, **k):
            if Path(self.lock_file).parent.resolve() == sess.resolve():
                raise OSError(errno.EROFS, "Read-only file system", self.lock_file)
            return real_acquire(self, *a, **k)

        monkeypatch.setattr(filelock.FileLock, "acquire", ro_lock)
    try:
        before = _files(sess)
        capsys.readouterr()
        assert main_active(["status", str(sess)]) == 0
        out = capsys.readouterr()
        assert "requested" in out.out and "read-only" in out.err
        assert main_active(["query", str(sess), "--png", str(tmp_path / "q.png")]) == 0
        assert (tmp_path / "q.png").stat().st_size > 0
        capsys.readouterr()
        assert main_active(["add", str(sess), "--demo", _demo(tmp_path / "a.npz", 0.5)]) == 2
        assert "read-only" in _err(capsys)
        assert _files(sess) == before
    finally:
        os.chmod(sess, 0o755)


def test_atomic_writes_respect_umask(tmp_path):
    from anticipatory.lfd.io import atomic_write_bytes

    for mask, mode in ((0o022, 0o644), (0o077, 0o600), (0o002, 0o664)):
        old = os.umask(mask)
        try:
            atomic_write_bytes(tmp_path / f"f{mask}", b"x")
        finally:
            os.umask(old)
        assert (tmp_path / f"f{mask}").stat().st_mode & 0o777 == mode


# ------------------------------------------------------------------------------ one schema
def _readme_keys():
    text = (ROOT / "data" / "README.md").read_text()
    section = text.split("## Demonstration file schema", 1)[1].split("\n## ", 1)[0]
    return [m.group(1) for m in re.finditer(r"^\| `([a-z_]+)`", section, flags=re.M)]


def test_schema_is_the_documented_one_in_both_directions(sess, tmp_path, capsys):
    assert _readme_keys() == list(DEMO_KEYS)  # data/README.md documents exactly what the code reads
    # README -> CLI: a multi-demonstration file with every documented key, variable lengths.
    T = 10
    lengths = [10, 7]
    Y = np.full((2, T, 1), np.nan)
    Y[0, :10, 0] = np.linspace(0, 1, 10)
    Y[1, :7, 0] = np.linspace(0, 2, 7)
    save_demonstrations(tmp_path / "two.npz", Y, np.array([[0.2], [0.8]]), dt=0.05, dim_names=["tilt"],
                        context_names=["pitcher_fill"], lengths=lengths)
    with np.load(tmp_path / "two.npz") as z:
        assert set(z.files) == set(DEMO_KEYS)
    demos = load_demonstrations(tmp_path / "two.npz", n_context=1)
    np.testing.assert_allclose(demos.trajectories[1, :, 0], np.linspace(0, 2, 10))  # resampled (Section 7.4.2)
    assert main_active(["add", str(sess), "--demo", str(tmp_path / "two.npz")]) == 0
    c, t, _ = _state(sess)
    np.testing.assert_allclose(c[-2:, 0], [0.2, 0.8])
    np.testing.assert_allclose(t[-1, :, 0], np.linspace(0, 2, 10))
    # other lengths need --resample
    np.savez(tmp_path / "long.npz", trajectories=np.linspace(0, 1, 25)[:, None], contexts=[0.5])
    assert main_active(["add", str(sess), "--demo", str(tmp_path / "long.npz")]) == 2
    assert "--resample" in _err(capsys)
    assert main_active(["add", str(sess), "--demo", str(tmp_path / "long.npz"), "--resample"]) == 0
    # CLI -> README: the template written by query uses only documented keys (see the query test too).
    assert main_active(["query", str(sess), "--template", str(tmp_path / "t.npz"), "--no-png"]) == 0
    with np.load(tmp_path / "t.npz") as z:
        assert set(z.files) <= set(DEMO_KEYS)


def test_concurrent_adds_lose_nothing(sess, tmp_path):
    """N processes add at once (fork: no re-import); every demonstration ends up on disk."""
    import multiprocessing as mp

    files = [_demo(tmp_path / f"c{i}.npz", 0.1 + 0.1 * i) for i in range(4)]
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=lambda f=f: os._exit(main_active(["add", str(sess), "--demo", f]))) for f in files]
    for p in procs:
        p.start()
    for p in procs:
        p.join(120)
    assert [p.exitcode for p in procs] == [0] * 4
    c, _, meta = _state(sess)
    assert sorted(np.round(c[2:, 0], 6).tolist()) == [0.1, 0.2, 0.3, 0.4]
    assert len(meta["history"]) == 1 + 4 and len(meta["sources"]) == 6


if sys.platform != "linux":  # pragma: no cover
    pytestmark = pytest.mark.skip("fork and flock semantics are tested on Linux")


def test_demo_main_job_writes_curve_and_heatmap(tmp_path, capsys):
    d = tmp_path / "demo"
    assert main_active(["demo", str(d), "--dims", "1", "--iterations", "1", "--no-progress"]) == 0
    out = capsys.readouterr().out
    for name, label in (("learning_curve.png", "learning curve"), ("uncertainty.png", "uncertainty heatmap")):
        assert f"{label}: {d / name}" in out and (d / name).stat().st_size > 0
    assert json.loads((d / "session.json").read_text())["task"] == "pouring-db"
    assert main_active(["demo", str(d), "--dims", "2", "--iterations", "1"]) == 2  # another session in d
    assert "holds another session" in _err(capsys)
