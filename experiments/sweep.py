"""Repetitions x strategies of an active-learning study, on a process pool or a Ray cluster.

``python -m anticipatory.experiments.sweep --task MODULE:CLASS [--task-kwargs JSON] [--strategies ...]
[--reps 20] [--iterations 20] [--workers N | --serial | --ray auto|ADDRESS] [--checkpoint DIR]``

Each job is one active-learning run (:class:`anticipatory.lfd.context_active.ActiveLearningSession`) for one
strategy and one repetition seed; the seed of repetition ``r`` is shared by all strategies, so they
start from the same random initial demonstrations. A job depends only on its arguments (every
random draw comes from its own seeded generator), so the results are identical whichever backend
ran it, in whatever order. With ``--checkpoint DIR`` each job keeps its session in
``DIR/<strategy>_<seed>/`` and a killed sweep resumes its unfinished jobs.

Ray (``pip install anticipatory[cluster]``): ``--ray auto`` joins a running cluster, ``--ray
ADDRESS`` connects to ``ray://...`` or ``host:port``; ``--ray local`` starts a local one.
"""

from __future__ import annotations

import importlib
import json
import os
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from anticipatory.experiments.common import experiment_parser, save_results, seeds

__all__ = ["Job", "load_task", "run_job", "run_sweep", "main"]


def load_task(spec: str, kwargs: dict[str, Any] | None = None):
    """Instantiate ``MODULE:CLASS`` with ``kwargs`` (ValueError with a clear message if it fails)."""
    if not isinstance(spec, str) or ":" not in spec:
        raise ValueError(f"task must be given as MODULE:CLASS, got {spec!r}")
    mod_name, _, cls_name = spec.partition(":")
    try:
        mod = importlib.import_module(mod_name)
    except ImportError as exc:
        raise ValueError(f"cannot import task module {mod_name!r}: {exc}") from exc
    cls = getattr(mod, cls_name, None)
    if cls is None:
        raise ValueError(f"module {mod_name!r} has no attribute {cls_name!r}")
    return cls(**(kwargs or {}))


@dataclass(frozen=True)
class Job:
    """One run: ``task`` spec and kwargs, loop settings, number of requested demonstrations."""

    task: str
    task_kwargs: dict[str, Any]
    strategy: str
    seed: int
    n_requested: int
    loop: dict[str, Any] = field(default_factory=dict)
    checkpoint: str | None = None


def run_job(job: Job) -> dict[str, Any]:
    """Run (or resume) one job; returns its history and timing."""
    from anticipatory.lfd.context_active import ActiveLearningSession, LoopConfig

    task = load_task(job.task, job.task_kwargs)
    cfg = LoopConfig(strategy=job.strategy, seed=job.seed, **job.loop)
    directory = None if job.checkpoint is None else Path(job.checkpoint) / f"{job.strategy}_{job.seed}"
    t0 = time.perf_counter()
    if directory is not None and (directory / "state.npz").exists():
        sess = ActiveLearningSession.load(task, directory)
    else:
        sess = ActiveLearningSession.create(task, cfg, directory)
    sess.run(job.n_requested)
    wall = time.perf_counter() - t0
    test = np.asarray(task.test_contexts(), dtype=np.float64).tolist()
    close = getattr(task, "close", None)
    if callable(close):
        close()
    hist = [{k: v for k, v in h.items() if k != "eval_seconds"} for h in sess.history]
    return {"strategy": job.strategy, "seed": job.seed, "history": hist, "wall_s": wall,
            "contexts": sess.contexts.tolist(), "test_contexts": test}


def _worker_init() -> None:
    """One thread per worker process: the parallelism is across jobs."""
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)


def _run_job_in_worker(job: Job) -> dict[str, Any]:
    _worker_init()
    return run_job(job)


def run_sweep(jobs: Sequence[Job], backend: str = "process", workers: int | None = None,
              ray_address: str | None = None, progress: bool = True) -> list[dict[str, Any]]:
    """Run ``jobs`` with ``backend`` in ``{"serial", "process", "ray"}``; results in job order."""
    if backend not in ("serial", "process", "ray"):
        raise ValueError(f"backend must be one of 'serial', 'process', 'ray', got {backend!r}")
    jobs = list(jobs)
    if backend == "serial" or (backend == "process" and (workers or 0) == 1):
        from tqdm import tqdm

        return [run_job(j) for j in tqdm(jobs, disable=not progress, desc="sweep")]
    if backend == "process":
        import multiprocessing as mp

        n = workers or os.cpu_count() or 1
        # "spawn": PyBullet clients and torch threads do not survive a fork cleanly.
        with ProcessPoolExecutor(max_workers=n, mp_context=mp.get_context("spawn"), initializer=_worker_init) as ex:
            if progress:
                from tqdm import tqdm

                futs = [ex.submit(run_job, j) for j in jobs]
                for _ in tqdm(futs, desc="sweep"):
                    _.result()
                return [f.result() for f in futs]
            return list(ex.map(run_job, jobs))
    try:
        import ray
    except ImportError as exc:
        raise ImportError("the Ray backend needs `pip install anticipatory[cluster]` (ray)") from exc
    if not ray.is_initialized():
        ray.init(address=None if ray_address in (None, "local") else ray_address)
    remote = ray.remote(_run_job_in_worker)
    return ray.get([remote.remote(j) for j in jobs])


def make_jobs(task: str, task_kwargs: dict[str, Any], strategies: Sequence[str], n_reps: int, n_requested: int,
              base_seed: int = 0, loop: dict[str, Any] | None = None, checkpoint: str | None = None) -> list[Job]:
    """Jobs for ``n_reps`` repetitions x ``strategies`` (repetition seeds shared by strategies)."""
    return [Job(task, dict(task_kwargs), st, s, int(n_requested), dict(loop or {}), checkpoint)
            for s in seeds(base_seed, n_reps) for st in strategies]


def main(argv=None) -> dict:
    parser = experiment_parser("sweep", "Repetitions x strategies of an active-learning study.")
    parser.add_argument("--task", default="anticipatory.experiments.pouring.task:SyntheticTiltTask",
        help="MODULE:CLASS")
    parser.add_argument("--task-kwargs", default="{}", help="JSON dict of task constructor arguments")
    parser.add_argument("--strategies", nargs="+", default=["ours", "random", "gp", "conkey19"])
    parser.add_argument("--reps", type=int, default=20)
    parser.add_argument("--iterations", type=int, default=20, help="requested demonstrations per run")
    parser.add_argument("--workers", type=int, default=None, help="process-pool size (default: all cores)")
    parser.add_argument("--serial", action="store_true", help="run in this process")
    parser.add_argument("--ray", default=None, metavar="auto|ADDRESS|local", help="run on a Ray cluster")
    parser.add_argument("--checkpoint", default=None, help="folder of per-job sessions (resumable)")
    args = parser.parse_args(argv)
    if args.quick:
        args.reps, args.iterations = 2, 2
    backend = "ray" if args.ray else ("serial" if args.serial else "process")
    jobs = make_jobs(args.task, json.loads(args.task_kwargs), args.strategies, args.reps, args.iterations,
                     args.seed, checkpoint=args.checkpoint)
    t0 = time.perf_counter()
    results = run_sweep(jobs, backend, args.workers, args.ray)
    metrics = {"task": args.task, "backend": backend, "wall_s": time.perf_counter() - t0, "results": results}
    save_results(args.out, "sweep", metrics)
    return metrics


if __name__ == "__main__":
    main()
