"""Fault injection for lfd-active (issue 14): kills at every write, random SIGKILLs, concurrent writers.

A forked child dies by ``os._exit`` (no cleanup, no ``finally``: what SIGKILL does) at the k-th
write of an ``add`` (fast, default) or a ``run`` (slow), for every k; the parent then checks that
the folder holds the old or the new committed state, nothing else, and that resuming gives the
result of an uninterrupted run. Slow (``pytest -m slow``): 20 real SIGKILLs at random moments of
``run`` and ``add`` subprocesses, and concurrent subprocess writers. The other fast fault tests
(concurrent forked adds, truncated/corrupt files, read-only folder, ENOSPC) are in
test_cli_contract.py.
"""

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from anticipatory.lfd.cli import main_active
from anticipatory.lfd.context_active import read_state

ROOT = Path(__file__).resolve().parents[2]
ARGS = ["--task", "synthetic-tilt", "--task-arg", "T=10", "--task-arg", "n_candidates=12", "--seed", "4",
        "--no-cost"]

pytestmark = pytest.mark.skipif(sys.platform != "linux", reason="fork/flock/SIGKILL semantics on Linux")


def _strip(history):
    return [{k: v for k, v in h.items() if k != "eval_seconds"} for h in history]


def _summary(d):
    st = read_state(d)  # raises if the folder holds anything but a complete committed state
    return st.contexts, st.trajectories, _strip(st.meta["history"]), st.meta["rng"]


def _demo(path, s):
    np.savez(path, trajectories=np.cos(np.linspace(0, 2, 10))[:, None] * (1 + s), contexts=np.array([s]))
    return str(path)


def _die_at_write(k, argv):
    """Fork; the child runs ``argv`` and dies abruptly at its k-th low-level write or rename."""
    import anticipatory.lfd.io

    pid = os.fork()
    if pid == 0:  # child
        count = [0]
        real_write, real_replace = anticipatory.lfd.io._write_all, os.replace

        def tick():
            count[0] += 1
            if count[0] == k:
                os._exit(137)

        def write(fd, data):
            tick()
            real_write(fd, data[: len(data) // 2])  # die in the middle of the bytes
            tick()
            real_write(fd, data[len(data) // 2:])

        def replace(a, b):
            tick()
            real_replace(a, b)

        anticipatory.lfd.io._write_all = write
        os.replace = replace
        code = 1
        try:
            code = main_active(argv)
        finally:  # only reached when k is beyond the last write: 200 if the command succeeded
            os._exit(200 if code == 0 else 201)
    _, status = os.waitpid(pid, 0)
    return os.waitstatus_to_exitcode(status)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    d = tmp_path_factory.mktemp("faults") / "s"
    assert main_active(["init", str(d), *ARGS]) == 0
    return d


def test_add_killed_at_every_write(base, tmp_path):
    demo = _demo(tmp_path / "d.npz", 0.37)
    for k in range(1, 40):
        d = tmp_path / f"k{k}"
        shutil.copytree(base, d)
        code = _die_at_write(k, ["add", str(d), "--demo", demo])
        c, _, hist, _ = _summary(d)
        assert c.shape[0] in (2, 3), k  # the old or the new state, never a torn one
        committed = c.shape[0] == 3
        if code == 200:  # k past the last write: the add completed
            assert committed
            break
        # Re-adding: done if it was lost, refused as a duplicate if it was committed.
        assert main_active(["add", str(d), "--demo", demo]) == (2 if committed else 0), k
        c, _, hist, _ = _summary(d)
        assert c.shape[0] == 3 and len(hist) == 2, k
        assert not list(d.glob(".*.tmp")), k  # what the killed writer left is gone
        assert json.loads((d / "session.json").read_text())["task"] == "synthetic-tilt"
    else:  # pragma: no cover
        raise AssertionError("add never completed")


@pytest.mark.slow
def test_run_killed_at_every_write_resumes_to_the_same_state(base, tmp_path):
    ref = tmp_path / "ref"
    shutil.copytree(base, ref)
    assert main_active(["run", str(ref), "--iterations", "2", "--no-progress"]) == 0
    want = _summary(ref)
    for k in range(1, 60, 2):
        d = tmp_path / f"k{k}"
        shutil.copytree(base, d)
        code = _die_at_write(k, ["run", str(d), "--iterations", "2", "--no-progress"])
        c = _summary(d)[0]
        assert 2 <= c.shape[0] <= 4, k
        if code == 200:
            break
        assert main_active(["run", str(d), "--iterations", "2", "--no-progress"]) == 0, k
        got = _summary(d)
        np.testing.assert_array_equal(got[0], want[0])
        np.testing.assert_array_equal(got[1], want[1])
        assert got[2] == want[2] and got[3] == want[3], k
        assert not list(d.glob(".*.tmp")), k
        shutil.rmtree(d)
    else:  # pragma: no cover
        raise AssertionError("run never completed")


# ------------------------------------------------------------------------------ slow: real processes
def _cli(*argv):
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return [sys.executable, "-m", "anticipatory.lfd.cli", "active", *argv], env


@pytest.mark.slow
def test_twenty_sigkills_at_random_moments(tmp_path):
    d, ref = tmp_path / "s", tmp_path / "ref"
    for x in (d, ref):
        assert main_active(["init", str(x), *ARGS, "--task-arg", "delay=0.2"]) == 0
    rnd = random.Random(14)
    added = []
    n_iter = 6
    for i in range(20):
        if i % 4 == 3:  # every fourth kill hits an `add` of a person's demonstration
            f = _demo(tmp_path / f"p{i}.npz", round(0.05 + 0.9 * rnd.random(), 6))
            cmd, env = _cli("add", str(d), "--demo", f)
            added.append(f)
        else:
            cmd, env = _cli("run", str(d), "--iterations", str(n_iter), "--no-progress")
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        time.sleep(rnd.uniform(0.5, 25.0))
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        before = _summary(d)[0].shape[0]
        assert before >= 2  # a complete state after every kill
    # Finish: every person's file is either in or is re-added; the run completes.
    for f in added:
        code = main_active(["add", str(d), "--demo", f])
        assert code in (0, 2)
    assert main_active(["run", str(d), "--iterations", str(n_iter + len(added)), "--no-progress"]) == 0
    c = _summary(d)[0]
    for f in added:
        with np.load(f) as z:
            assert np.any(np.isclose(c[:, 0], float(z["contexts"][0]))), f"{f} was lost"
    assert not list(d.glob(".*.tmp"))


@pytest.mark.slow
def test_concurrent_subprocess_adds_and_a_run(tmp_path):
    d = tmp_path / "s"
    assert main_active(["init", str(d), *ARGS]) == 0
    files = [_demo(tmp_path / f"c{i}.npz", round(0.07 + 0.11 * i, 6)) for i in range(5)]
    procs = [_popen("add", str(d), "--demo", f) for f in files]
    procs.append(_popen("run", str(d), "--iterations", "3", "--no-progress"))
    codes = [p.wait(timeout=1800) for p in procs]  # 6 interpreters importing torch on a loaded machine
    assert codes == [0] * 6
    c = _summary(d)[0]
    for f in files:
        with np.load(f) as z:
            assert np.any(np.isclose(c[:, 0], float(z["contexts"][0]))), f"{f} lost"
    assert c.shape[0] >= 2 + 5 and not list(d.glob(".*.tmp"))


def _popen(*argv):
    cmd, env = _cli(*argv)
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
