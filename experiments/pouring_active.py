"""Active learning of Bayesian ProMPs in the simulated pouring task (thesis Section 7.4.2, Figs. 7.8–7.10).

``python -m experiments.pouring_active --dims 1|2|3 [--quick] [--out DIR] [--workers N | --serial |
--ray ADDRESS]``

Each repetition starts from 2 random demonstrations and requests up to 20 more with each strategy
(Ours, Random, GP, Conkey19; :mod:`lfd.context_active`). 1D and 2D draw demonstrations from the
databases of :mod:`experiments.pouring.make_database` (build them first); 3D generates them online
with the scripted demonstrator and searches contexts with hyperopt's TPE. After the listed numbers
of requested demonstrations the learned mean trajectory is executed in PyBullet on the test
contexts and the task cost |spheres in the mug − desired| averaged. Writes
``DIR/pouring_active_{dims}d.json`` and ``.png`` (mean ± std over repetitions of the mean epistemic
entropy and of the task cost vs the number of requested demonstrations).

``--quick`` (smoke test, well under a minute): the small committed database (1D) or the small scene
online (2D, 3D), one or two repetitions, one or two requests, a handful of test contexts.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from experiments.common import experiment_parser, save_results, use_agg

__all__ = ["study_settings", "aggregate", "claims", "main"]

STRATEGIES = ("ours", "random", "gp", "conkey19")
_DATA = Path(__file__).resolve().parents[1] / "data"


def study_settings(dims: int, quick: bool) -> dict[str, Any]:
    """Task spec, loop settings, repetitions and iterations of the ``dims``-D study."""
    if dims not in (1, 2, 3):
        raise ValueError(f"dims must be 1, 2 or 3, got {dims!r}")
    task = "experiments.pouring.task:PouringTask"
    if quick:
        if dims == 1:
            kw = {"dims": 1, "database": str(_DATA / "pouring_test.npz"), "test": [[0.43], [1.0]]}
            return {"task": task, "task_kwargs": kw, "reps": 1, "iterations": 2, "loop": {"eval_at": (0, 2)}}
        test = [[1.0, 0.5], [0.5, 0.3]] if dims == 2 else [[1.0, 0.5, 0.2], [0.6, 0.3, 0.8]]
        kw = {"dims": dims, "quick": True, "test": test, "n_entropy": 4 if dims == 2 else 3}
        loop = {"eval_at": (1,)} if dims == 2 else {"eval_at": (1,), "search": "tpe", "tpe_evals": 8}
        return {"task": task, "task_kwargs": kw, "reps": 1, "iterations": 1, "loop": loop}
    if dims == 1:
        kw = {"dims": 1, "database": str(_DATA / "pouring_1d.npz"), "n_test": 10}
        loop = {"eval_at": (0, 1, 2, 3, 4, 5, 7, 10, 15, 20)}
    elif dims == 2:
        kw = {"dims": 2, "database": str(_DATA / "pouring_2d.npz"), "n_test": 4}
        loop = {"eval_at": (0, 2, 5, 10, 15, 20)}
    else:
        kw = {"dims": 3, "n_test": 3, "n_entropy": 6}
        loop = {"eval_at": (0, 5, 10, 15, 20), "search": "tpe", "tpe_evals": 60}
    return {"task": task, "task_kwargs": kw, "reps": 20, "iterations": 20, "loop": loop}


def aggregate(results: list[dict], key: str) -> dict[str, dict[str, list[float]]]:
    """Per strategy: ``n`` (requested demos), ``mean`` and ``std`` over repetitions of ``key``."""
    out: dict[str, dict[str, list[float]]] = {}
    for st in sorted({r["strategy"] for r in results}):
        per_n: dict[int, list[float]] = {}
        for r in results:
            if r["strategy"] != st:
                continue
            for h in r["history"]:
                if h.get(key) is not None:
                    per_n.setdefault(int(h["n_requested"]), []).append(float(h[key]))
        ns = sorted(per_n)
        out[st] = {"n": ns, "mean": [float(np.mean(per_n[n])) for n in ns],
                   "std": [float(np.std(per_n[n])) for n in ns], "count": [len(per_n[n]) for n in ns]}
    return out


def _at(curve: dict[str, list[float]] | None, n: int) -> float | None:
    if curve is None or n not in curve["n"]:
        return None
    return curve["mean"][curve["n"].index(n)]


def claims(dims: int, entropy: dict, cost: dict) -> dict[str, Any]:
    """The thesis's statements of Section 7.4.2, evaluated where the data allow (None: not measured)."""

    def lt(a, b):
        return None if a is None or b is None else bool(a < b)

    o_e, r_e = entropy.get("ours"), entropy.get("random")
    o_c, r_c, g_c = cost.get("ours"), cost.get("random"), cost.get("gp")
    out: dict[str, Any] = {}
    out["entropy_ours_below_random_at_5"] = lt(_at(o_e, 5), _at(r_e, 5))
    if o_e and r_e and _at(o_e, 0) is not None and _at(o_e, 5) is not None and _at(r_e, 5) is not None:
        out["entropy_drop_first5_ours"] = _at(o_e, 0) - _at(o_e, 5)
        out["entropy_drop_first5_random"] = _at(r_e, 0) - _at(r_e, 5)
    if dims == 2:
        out["cost_ours5_below_random10"] = lt(_at(o_c, 5), _at(r_c, 10))
        out["cost_ours10_below_random20"] = lt(_at(o_c, 10), _at(r_c, 20))
    if dims == 1:
        out["cost_ours_below_random_at_5"] = lt(_at(o_c, 5), _at(r_c, 5))
    if o_c and g_c:
        common = [n for n in o_c["n"] if n in g_c["n"] and n > 0]
        if common:
            out["cost_bgmm_ours_below_gp_mean"] = bool(np.mean([_at(o_c, n) for n in common])
                                                       < np.mean([_at(g_c, n) for n in common]))
    if dims == 3 and o_c:
        last = max(o_c["n"])
        out["cost_ours_below_all_baselines_at_last"] = all(
            lt(_at(o_c, last), _at(cost.get(b), last)) for b in ("random", "gp", "conkey19") if b in cost)
    return out


def _plot(dims: int, entropy: dict, cost: dict):
    use_agg()
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    names = {"ours": "Ours", "random": "Random", "gp": "GP", "conkey19": "Conkey19"}
    for i, (data, label) in enumerate(((entropy, "mean epistemic entropy"), (cost, "task cost"))):
        ax = axes[i]
        for j, st in enumerate(STRATEGIES):
            if st not in data or not data[st]["n"]:
                continue
            n, m, s = (np.asarray(data[st][k]) for k in ("n", "mean", "std"))
            ax.plot(n, m, "o-", color=f"C{j}", label=names[st], ms=3)
            ax.fill_between(n, m - s, m + s, color=f"C{j}", alpha=0.15)
        ax.set_xlabel("number of requested demonstrations")
        ax.set_ylabel(label)
        ax.legend(fontsize=8)
    fig.suptitle(f"Simulated pouring, {dims}D context (cf. Fig. {({1: '7.8', 2: '7.9', 3: '7.10'})[dims]})")
    fig.tight_layout()
    return fig


def main(argv=None) -> dict:
    from experiments.sweep import make_jobs, run_sweep

    parser = experiment_parser("pouring_active", "Active learning of Bayesian ProMPs, simulated pouring (7.4.2).")
    parser.add_argument("--dims", type=int, choices=[1, 2, 3], default=1)
    parser.add_argument("--strategies", nargs="+", default=list(STRATEGIES))
    parser.add_argument("--reps", type=int, default=None, help="override the repetitions (20)")
    parser.add_argument("--iterations", type=int, default=None, help="override the requested demos (20)")
    parser.add_argument("--workers", type=int, default=None, help="process-pool size (default: all cores)")
    parser.add_argument("--serial", action="store_true")
    parser.add_argument("--ray", default=None, metavar="auto|ADDRESS|local")
    parser.add_argument("--checkpoint", default=None, help="folder of per-run sessions (resumable)")
    parser.add_argument("--n-test", type=int, default=None, help="override test contexts per dimension")
    parser.add_argument("--eval-at", type=int, nargs="+", default=None,
                        help="override the requested-demo counts where the task cost is measured")
    args = parser.parse_args(argv)
    cfg = study_settings(args.dims, args.quick)
    if args.n_test is not None:
        cfg["task_kwargs"]["n_test"] = args.n_test
        cfg["task_kwargs"].pop("test", None)
    if args.eval_at is not None:
        cfg["loop"]["eval_at"] = tuple(args.eval_at)
    reps = args.reps or cfg["reps"]
    iters = args.iterations if args.iterations is not None else cfg["iterations"]
    db = cfg["task_kwargs"].get("database")
    if db is not None and not Path(db).exists():
        raise SystemExit(f"{db} is missing; build it with `python -m experiments.pouring.make_database --dims "
                         f"{args.dims} --workers N` (see its docstring for the time it takes)")
    if args.gui:
        cfg["task_kwargs"]["gui"] = True
    jobs = make_jobs(cfg["task"], cfg["task_kwargs"], args.strategies, reps, iters, args.seed, cfg["loop"],
                     args.checkpoint)
    backend = "ray" if args.ray else ("serial" if (args.serial or args.quick or args.gui) else "process")
    t0 = time.perf_counter()
    results = run_sweep(jobs, backend, args.workers, args.ray, progress=not args.quick)
    wall = time.perf_counter() - t0
    entropy, cost = aggregate(results, "mean_entropy"), aggregate(results, "cost")
    job_wall = np.array([r["wall_s"] for r in results])
    metrics = {
        "dims": args.dims, "quick": bool(args.quick), "reps": reps, "iterations": iters, "backend": backend,
        "strategies": list(args.strategies), "entropy": entropy, "cost": cost,
        "claims": claims(args.dims, entropy, cost), "wall_s": wall,
        "job_wall_s_mean": float(job_wall.mean()), "iteration_wall_s_mean": float(job_wall.mean() / max(iters, 1)),
        "queries": {f"{r['strategy']}_{r['seed']}": r["contexts"] for r in results},
    }
    save_results(args.out, f"pouring_active_{args.dims}d", metrics, _plot(args.dims, entropy, cost))
    return metrics


if __name__ == "__main__":
    main()
