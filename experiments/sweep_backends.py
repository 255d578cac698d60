"""The same sweep on the process pool and on a local Ray cluster: the results must be identical.

``python -m anticipatory.experiments.sweep_backends [--quick] [--out DIR]`` runs a subset of the 1D pouring study
(physics-free database task, every strategy, ``--reps`` repetitions, ``--iterations`` requests) on
both backends and writes ``DIR/sweep_backends.json`` with the per-run equality check. Needs
``pip install anticipatory[cluster]`` (Ray).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from anticipatory.experiments.common import experiment_parser, save_results
from anticipatory.experiments.sweep import make_jobs, run_sweep

__all__ = ["main"]


def _strip(results: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "wall_s"} for r in results]


def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser("sweep_backends", __doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--iterations", type=int, default=5)
    args = parser.parse_args(argv)
    reps, iters = (1, 2) if args.quick else (args.reps, args.iterations)
    jobs = make_jobs("anticipatory.experiments.pouring.task:PouringDatabaseTask", {"dims": 1, "n_test": 5},
                     ["ours", "random", "gp", "conkey19"], reps, iters, args.seed)
    t0 = time.perf_counter()
    pool = run_sweep(jobs, "process", workers=2, progress=False)
    t1 = time.perf_counter()
    import ray

    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        on_ray = run_sweep(jobs, "ray", ray_address="local", progress=False)
    finally:
        ray.shutdown()
    t2 = time.perf_counter()
    same = [a == b for a, b in zip(_strip(pool), _strip(on_ray))]
    metrics = {"jobs": len(jobs), "reps": reps, "iterations": iters, "identical": all(same),
               "identical_per_job": same, "pool_wall_s": t1 - t0, "ray_wall_s": t2 - t1,
               "runs": [{"strategy": r["strategy"], "seed": r["seed"], "contexts": r["contexts"]} for r in pool]}
    save_results(args.out, "sweep_backends", metrics)
    return metrics


if __name__ == "__main__":
    main()
