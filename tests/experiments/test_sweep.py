"""Sweep runner: a process pool gives exactly the serial results; bad specs fail clearly."""

import pytest

from anticipatory.experiments.sweep import Job, load_task, make_jobs, run_sweep

TASK = "anticipatory.experiments.pouring.task:SyntheticTiltTask"


def _strip(results):
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in results]


def test_process_pool_equals_serial(tmp_path):
    jobs = make_jobs(TASK, {"dims": 1, "n_candidates": 10, "n_test": 3}, ["ours", "random", "conkey19"], 2, 2,
                     base_seed=7, loop={"n_basis": 8})
    assert len({j.seed for j in jobs}) == 2  # repetition seeds shared across strategies
    serial = run_sweep(jobs, "serial", progress=False)
    pool = run_sweep(jobs, "process", workers=2, progress=False)
    assert _strip(serial) == _strip(pool)
    assert [r["strategy"] for r in serial] == [j.strategy for j in jobs]
    # Runs of different strategies in one repetition start from the same two demonstrations.
    assert serial[0]["contexts"][:2] == serial[1]["contexts"][:2] == serial[2]["contexts"][:2]
    # A checkpointed sweep resumes to the same result.
    ck = make_jobs(TASK, {"dims": 1, "n_candidates": 10, "n_test": 3}, ["ours"], 1, 2, base_seed=7,
                   loop={"n_basis": 8}, checkpoint=str(tmp_path))
    short = [Job(j.task, j.task_kwargs, j.strategy, j.seed, 1, j.loop, j.checkpoint) for j in ck]
    run_sweep(short, "serial", progress=False)
    resumed = run_sweep(ck, "serial", progress=False)
    assert _strip(resumed)[0] == _strip(serial)[0]


def test_bad_specs():
    with pytest.raises(ValueError, match="MODULE:CLASS"):
        load_task("anticipatory.experiments.pouring.task.SyntheticTiltTask")
    with pytest.raises(ValueError, match="cannot import"):
        load_task("no_such_module_xyz:Task")
    with pytest.raises(ValueError, match="has no attribute"):
        load_task("anticipatory.experiments.pouring.task:Nope")
    with pytest.raises(ValueError, match="backend must be one of"):
        run_sweep([], "threads")


@pytest.mark.slow
def test_ray_local_equals_process_pool(tmp_path):
    """``--ray local`` gives exactly the process pool's results (needs the ``cluster`` extra)."""
    pytest.importorskip("ray")
    from anticipatory.experiments.sweep_backends import main

    m = main(["--quick", "--out", str(tmp_path)])
    assert m["identical"] and m["jobs"] == 4
