"""Active learning of Bayesian ProMPs in the simulated pouring task (thesis Section 7.4.2, Figs. 7.8–7.10).

``python -m anticipatory.experiments.pouring.active --dims 1|2|3 [--quick] [--out DIR] [--workers N | --serial |
--ray ADDRESS]``

Each repetition starts from 2 random demonstrations and requests up to 20 more with each strategy
(Ours, Random, GP, Conkey19; :mod:`anticipatory.lfd.context_active`). 1D and 2D draw demonstrations from the
databases of :mod:`anticipatory.experiments.pouring.make_database` (build them first); 3D generates them online
with the scripted demonstrator and searches contexts with hyperopt's TPE. After the listed numbers
of requested demonstrations the learned mean trajectory is executed in PyBullet on the test
contexts and the task cost |spheres in the mug − desired| averaged. Writes
``DIR/pouring_active_{dims}d.json`` and ``.png`` (mean ± std over repetitions of the mean epistemic
entropy and of the task cost vs the number of requested demonstrations; the title says how many
repetitions finished) and ``DIR/pouring_active_{dims}d_raw.json``, the raw per-repetition data
(:func:`raw_data`) from which :mod:`anticipatory.experiments.pouring.report` computes every claim.
The BGMM-ProMP executes its conditional's most likely component (``--readout mode``, the default;
:class:`anticipatory.lfd.context_models.Readout`); ``--readout mean`` is the GMR mean and
``--setup thesis`` the thesis read literally (raw coordinates, GMR mean), written with the
suffixes ``_mean`` and ``_thesis``. With ``--checkpoint DIR`` every run is a resumable session folder
(one unit of work per strategy × repetition); ``--collect`` aggregates what is finished.

``--quick`` (smoke test, well under a minute): the small committed database (1D) or the small scene
online (2D, 3D), one or two repetitions, one or two requests, a handful of test contexts.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from anticipatory.experiments.common import experiment_parser, save_results, use_agg

__all__ = ["study_settings", "aggregate", "claims", "raw_data", "study_name", "main"]

STRATEGIES = ("ours", "random", "gp", "conkey19")
_DATA = Path(__file__).resolve().parents[2] / "data"


def study_settings(dims: int, quick: bool, proxy: bool = False) -> dict[str, Any]:
    """Task spec, loop settings, repetitions and iterations of the ``dims``-D study.

    ``proxy``: the physics-free study on the committed database (:class:`PouringDatabaseTask`: the
    task cost is the RMS tilt error in degrees to the database's demonstrations on a test grid).
    """
    if dims not in (1, 2, 3):
        raise ValueError(f"dims must be 1, 2 or 3, got {dims!r}")
    if proxy:
        if dims == 3:
            raise ValueError("the proxy study needs a database (dims 1 or 2)")
        task = "anticipatory.experiments.pouring.task:PouringDatabaseTask"
        if quick:
            kw = {"dims": dims, "n_test": 3}
            return {"task": task, "task_kwargs": kw, "reps": 2, "iterations": 3, "loop": {}}
        kw = {"dims": dims, "n_test": 10}
        return {"task": task, "task_kwargs": kw, "reps": 20, "iterations": 20, "loop": {}}
    task = "anticipatory.experiments.pouring.task:PouringTask"
    if quick:
        if dims == 1:
            # one test context (43 spheres): under a minute on a loaded 2-core machine (issue 14)
            kw = {"dims": 1, "database": str(_DATA / "pouring_test.npz"), "test": [[0.43]]}
            return {"task": task, "task_kwargs": kw, "reps": 1, "iterations": 2, "loop": {"eval_at": (0, 1, 2)}}
        test = [[1.0, 0.5]] if dims == 2 else [[1.0, 0.5, 0.2]]
        kw = {"dims": dims, "quick": True, "test": test, "n_entropy": 4 if dims == 2 else 3}
        loop = {"eval_at": (0, 1, 2)} if dims == 2 else {"eval_at": (0, 1, 2), "search": "tpe", "tpe_evals": 8}
        return {"task": task, "task_kwargs": kw, "reps": 1, "iterations": 2, "loop": loop}
    # Test grids and evaluation points are sized for a 2-core machine (the thesis gives neither):
    # the physics task cost at 0, 5, 10 and 20 requests (every count the thesis's claims name) on 5
    # (1D), 3 x 3 (2D) or 2 x 2 x 2 (3D) test contexts; the epistemic entropy and the physics-free
    # proxy (held-out trajectory error) are recorded after every request.
    if dims == 1:
        kw = {"dims": 1, "database": str(_DATA / "pouring_1d.npz"), "n_test": 5}
        loop = {"eval_at": (0, 5, 10, 20)}
    elif dims == 2:
        kw = {"dims": 2, "database": str(_DATA / "pouring_2d.npz"), "n_test": 3}
        loop = {"eval_at": (0, 5, 10, 20)}
    else:
        kw = {"dims": 3, "n_test": 2, "n_entropy": 6}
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
        if not ns:  # e.g. no trajectory error without a database (3D): no curve, not an empty one
            continue
        out[st] = {"n": ns, "mean": [float(np.mean(per_n[n])) for n in ns],
                   "std": [float(np.std(per_n[n])) for n in ns], "count": [len(per_n[n]) for n in ns]}
    return out


def raw_data(results: list[dict], *, dims: int, proxy: bool, setup: str, readout: str, iterations: int,
             task: str, task_kwargs: dict, loop: dict, label: str) -> dict[str, Any]:
    """The raw per-repetition data of a study (committed as ``pouring_active_<name>_raw.json``).

    Schema: ``dims``, ``proxy``, ``setup``, ``readout``, ``iterations``, ``label``, ``cost_unit``
    (spheres, or degrees for the proxy), ``task``/``task_kwargs``/``loop`` (how it was run),
    ``test_contexts (M, D_s)``, ``n_reps_complete`` (repetitions whose every strategy finished) and
    ``runs[strategy][seed]`` with, per model of the run (one per requested-demonstration count):
    ``n`` (requests), ``mean_entropy`` (nats), ``traj_error`` (rad, held-out RMS; null without a
    database), ``epistemic_ratio_max`` and ``costs`` (the task cost on each test context, null where
    not measured); ``contexts (n_init + n_max, D_s)``: the demonstrated contexts in order (the first
    ``n_init`` initial), ``queries``: the requested ones with their ``scores``; ``complete``.
    """
    runs: dict[str, dict[str, Any]] = {}
    test = None
    for r in results:
        h = r["history"]
        test = r.get("test_contexts", test)
        runs.setdefault(r["strategy"], {})[str(r["seed"])] = {
            "n": [int(x["n_requested"]) for x in h],
            "mean_entropy": [x.get("mean_entropy") for x in h],
            "traj_error": [x.get("traj_error") for x in h],
            "epistemic_ratio_max": [x.get("epistemic_ratio_max") for x in h],
            "costs": [x.get("costs") for x in h],
            "queries": [x.get("query") for x in h[1:]],
            "scores": [x.get("score") for x in h[1:]],
            "contexts": r["contexts"],
            "complete": bool(h and h[-1]["n_requested"] >= iterations),
        }
    seeds_ = set.intersection(*[{sd for sd, run in v.items() if run["complete"]} for v in runs.values()]) if runs \
        else set()
    return {"dims": dims, "proxy": proxy, "setup": setup, "readout": readout, "iterations": iterations,
            "label": label, "cost_unit": "deg" if proxy else "spheres", "task": task, "task_kwargs": task_kwargs,
            "loop": loop, "test_contexts": test, "n_reps_complete": len(seeds_), "runs": runs}


def _repo_relative(path: str | Path) -> str:
    """``path`` relative to the repository's root if it lies inside it, else its file name."""
    p = Path(path).resolve()
    root = _DATA.parent.resolve()
    return str(p.relative_to(root)) if p.is_relative_to(root) else p.name


def study_name(dims: int, proxy: bool, setup: str, readout: str) -> str:
    """``pouring_active_{dims}d[_proxy][_thesis|_mean]``: ``_thesis`` the thesis-literal set-up
    (raw coordinates, GMR-mean readout), ``_mean`` the standardized set-up read out by its mean."""
    tail = "_thesis" if setup == "thesis" else ("_mean" if readout == "mean" else "")
    return f"pouring_active_{dims}d" + ("_proxy" if proxy else "") + tail


def _at(curve: dict[str, list[float]] | None, n: int, what: str = "mean") -> float | None:
    if curve is None or n not in curve["n"]:
        return None
    return curve[what][curve["n"].index(n)]


def _claim(thesis: str, a: tuple[str, int], b: tuple[str, int], data: dict, metric: str) -> dict[str, Any]:
    """``mean(a) < mean(b)`` for (strategy, n_requested) pairs, with both means ± std."""
    ma, mb = _at(data.get(a[0]), a[1]), _at(data.get(b[0]), b[1])
    out = {"thesis": thesis, "metric": metric, "a": f"{a[0]}@{a[1]}", "b": f"{b[0]}@{b[1]}", "holds": None}
    if ma is not None and mb is not None:
        out.update(a_mean=ma, a_std=_at(data[a[0]], a[1], "std"), b_mean=mb, b_std=_at(data[b[0]], b[1], "std"),
                   holds=bool(ma < mb))
    return out


def claims(dims: int, entropy: dict, cost: dict) -> dict[str, Any]:
    """The thesis's statements of Section 7.4.2 with the measured numbers (``holds`` None: not measured)."""
    out: dict[str, Any] = {"entropy_ours_below_random_at_5": _claim(
        "our strategy reduces the epistemic entropy more than random", ("ours", 5), ("random", 5), entropy,
        "mean epistemic entropy")}
    if dims == 1:
        out["cost_ours_below_random_at_5"] = _claim("ours beats random at 5 requested demonstrations", ("ours", 5),
                                                    ("random", 5), cost, "task cost")
        o, r = cost.get("ours"), cost.get("random")
        if o and r and 5 in o["n"] and 5 in r["n"]:
            out["ours_lower_variance_at_5"] = {"thesis": "ours has less variance across experiments",
                                               "a_std": _at(o, 5, "std"), "b_std": _at(r, 5, "std"),
                                               "holds": bool(_at(o, 5, "std") < _at(r, 5, "std"))}
        for b in ("random", "gp", "conkey19"):
            out[f"cost_ours_best_at_5_vs_{b}"] = _claim("ours best at 5", ("ours", 5), (b, 5), cost, "task cost")
    if dims == 2:
        out["cost_ours5_below_random10"] = _claim("5 active < 10 random", ("ours", 5), ("random", 10), cost,
                                                  "task cost")
        out["cost_ours10_below_random20"] = _claim("10 active < 20 random", ("ours", 10), ("random", 20), cost,
                                                   "task cost")
    o_c, g_c, r_c = cost.get("ours"), cost.get("gp"), cost.get("random")
    for name, c in (("ours", o_c), ("random", r_c)):
        if c and g_c:
            common = [n for n in c["n"] if n in g_c["n"] and n > 0]
            if common:
                a = float(np.mean([_at(c, n) for n in common]))
                b = float(np.mean([_at(g_c, n) for n in common]))
                out[f"cost_bgmm_{name}_below_gp_mean"] = {
                    "thesis": "the BGMM representation beats the GP at all stages", "a_mean": a, "b_mean": b,
                    "over_n": common, "holds": bool(a < b),
                    "holds_at_every_n": bool(all(_at(c, n) < _at(g_c, n) for n in common))}
    if dims == 3 and o_c:
        last = max(o_c["n"])
        for b in ("random", "gp", "conkey19"):
            out[f"cost_ours_below_{b}_at_last"] = _claim("ours best by a large margin", ("ours", last), (b, last),
                                                         cost, "task cost")
    return out


def stopping_analysis(results: list[dict], cost_key: str, threshold: float, patience: int = 2,
                      rel_tol: float = 0.05) -> dict[str, Any]:
    """Where the stopping rule (:func:`anticipatory.lfd.context_active.stopping_point`) fires vs where the task
    cost stops improving, per ``ours`` run: the plateau is the first evaluated count from which the
    run's cost never again falls more than ``rel_tol`` of its initial value below the current one."""
    from anticipatory.lfd.context_active import stopping_point

    rows = []
    for r in results:
        if r["strategy"] != "ours":
            continue
        pts = [(h["n_requested"], h[cost_key]) for h in r["history"] if h.get(cost_key) is not None]
        if len(pts) < 2:
            continue
        ns, cs = np.array([p[0] for p in pts]), np.array([p[1] for p in pts], dtype=float)
        tol = rel_tol * max(abs(cs[0]), 1e-12)
        plateau = next(int(ns[i]) for i in range(len(ns)) if np.all(cs[i:] >= cs[i] - tol))
        fired = stopping_point(r["history"], threshold, patience)
        rows.append({"seed": r["seed"], "fires_at": fired, "plateau_at": plateau})
    fires = [x["fires_at"] for x in rows if x["fires_at"] is not None]
    return {"threshold": threshold, "patience": patience, "rel_tol": rel_tol, "cost": cost_key, "runs": rows,
            "fired_fraction": len(fires) / max(len(rows), 1),
            "fires_at_median": float(np.median(fires)) if fires else None,
            "plateau_at_median": float(np.median([x["plateau_at"] for x in rows])) if rows else None,
            "fires_minus_plateau_median": float(np.median([x["fires_at"] - x["plateau_at"] for x in rows
                                                           if x["fires_at"] is not None])) if fires else None}


_LABELS = {"mean_entropy": "mean epistemic entropy H_lower (nats, Eq. 7.20)",  # see ActiveLearningSession
           "cost": "task cost |spheres in mug − desired| (spheres)",
           "cost_proxy": "task cost: RMS tilt error on test grid (deg)",
           "traj_error": "held-out trajectory RMS error (rad)"}


def teacher_cost(database: str | Path, test_contexts: np.ndarray) -> float:
    """Mean |in mug − desired| of the database demonstrations nearest the test contexts, as
    recorded when the database was built: the teacher's own task cost, the floor of the curves."""
    with np.load(database, allow_pickle=False) as z:
        C, cost = z["contexts"], np.abs(z["in_mug"] - z["target"]).astype(float)
    idx = [int(np.argmin(np.abs(C - s).sum(1))) for s in np.asarray(test_contexts).reshape(-1, C.shape[1])]
    return float(cost[idx].mean())


def _plot(dims: int, curves_by_key: dict[str, dict], proxy: bool, teacher: float | None = None,
          n_reps: int | None = None, setup_label: str = "", in_progress: str = ""):
    use_agg()
    import matplotlib.pyplot as plt

    keys = [k for k in ("mean_entropy", "cost", "traj_error") if curves_by_key.get(k)]
    fig, axes = plt.subplots(1, len(keys), figsize=(4.8 * len(keys), 3.8), squeeze=False)
    names = {"ours": "Ours", "random": "Random", "gp": "GP", "conkey19": "Conkey19"}
    fig_no = {1: "7.8", 2: "7.9", 3: "7.10"}[dims]
    for ax, key in zip(axes[0], keys):
        data = curves_by_key[key]
        for j, st in enumerate(STRATEGIES):
            if st not in data or not data[st]["n"]:
                continue
            n, m, sd = (np.asarray(data[st][k]) for k in ("n", "mean", "std"))
            ax.plot(n, m, "o-", color=f"C{j}", label=names[st], ms=3)
            ax.fill_between(n, m - sd, m + sd, color=f"C{j}", alpha=0.15)
        if key == "cost" and teacher is not None:
            ax.axhline(teacher, color="k", ls="--", lw=1, label="teacher (database demonstrations)")
        if key == "mean_entropy":
            # Section 7.4.1 caps the mixture at min(5, n_demos - 1) components: with n_init = 2 the
            # cap grows until 4 requests, each new component narrowing the context support.
            ax.axvline(4, color="0.5", ls=":", label="component cap reaches 5 (Sec. 7.4.1)")
        ax.set_xlabel("number of requested demonstrations")
        ax.set_ylabel(_LABELS["cost_proxy" if (key == "cost" and proxy) else key])
        ax.xaxis.set_major_locator(plt.MaxNLocator(integer=True))
        ax.legend(fontsize=8)
    panel = "a/b" if len(keys) > 1 else "a"
    reps = "" if n_reps is None else f"; {n_reps} finished repetitions{in_progress}, line = mean, band = ± 1 std"
    fig.suptitle(f"Simulated pouring, {dims}D context (cf. Fig. {fig_no}{panel})"
                 + (" — physics-free proxy" if proxy else "") + setup_label + reps, fontsize=10)
    fig.tight_layout()
    return fig


def _collect(checkpoint: str, strategies, seeds_: list[int]) -> list[dict]:
    """Histories of the runs already in ``checkpoint`` (finished or not), without running anything."""
    import json

    out = []
    for st in strategies:
        for sd in seeds_:
            path = Path(checkpoint) / f"{st}_{sd}" / "state.npz"
            if not path.exists():
                continue
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["meta"][()]))
                contexts = z["contexts"].tolist()
            hist = [{k: v for k, v in h.items() if k != "eval_seconds"} for h in meta["history"]]
            out.append({"strategy": st, "seed": sd, "history": hist, "wall_s": float("nan"), "contexts": contexts})
    return out


def main(argv=None) -> dict:
    from anticipatory.experiments.common import seeds
    from anticipatory.experiments.sweep import make_jobs, run_sweep

    parser = experiment_parser("pouring_active", "Active learning of Bayesian ProMPs, simulated pouring (7.4.2).")
    parser.add_argument("--dims", type=int, choices=[1, 2, 3], default=1)
    parser.add_argument("--strategies", nargs="+", default=list(STRATEGIES))
    parser.add_argument("--reps", type=int, default=None, help="override the repetitions (20)")
    parser.add_argument("--iterations", type=int, default=None, help="override the requested demos (20)")
    parser.add_argument("--workers", type=int, default=None, help="process-pool size (default: all cores)")
    parser.add_argument("--serial", action="store_true")
    parser.add_argument("--ray", default=None, metavar="auto|ADDRESS|local")
    parser.add_argument("--checkpoint", default=None, help="folder of per-run sessions (resumable)")
    parser.add_argument("--collect", action="store_true",
                        help="only aggregate the runs already in --checkpoint (partial results), run nothing")
    parser.add_argument("--proxy", action="store_true",
                        help="physics-free study on the committed database (task cost = RMS tilt error, deg)")
    parser.add_argument("--setup", default="standardized", choices=["standardized", "thesis"],
                        help="BGMM-ProMP set-up (anticipatory.lfd.context_models.ModelSetup); 'thesis' also "
                             "reads out the GMR mean (the thesis read literally)")
    parser.add_argument("--readout", default=None, choices=["mode", "mean"],
                        help="executed trajectory (anticipatory.lfd.context_models.Readout); default mode "
                             "(standardized) or mean (thesis)")
    parser.add_argument("--stop-threshold", type=float, default=1.0,
                        help="epistemic/aleatoric ratio of the stopping rule "
                            "(anticipatory.lfd.context_active.stopping_point)")
    parser.add_argument("--n-test", type=int, default=None, help="override test contexts per dimension")
    parser.add_argument("--eval-at", type=int, nargs="+", default=None,
                        help="override the requested-demo counts where the task cost is measured")
    args = parser.parse_args(argv)
    cfg = study_settings(args.dims, args.quick, args.proxy)
    cfg["loop"]["setup"] = args.setup
    readout = args.readout or ("mean" if args.setup == "thesis" else "mode")
    cfg["loop"]["readout"] = readout
    if args.n_test is not None:
        cfg["task_kwargs"]["n_test"] = args.n_test
        cfg["task_kwargs"].pop("test", None)
    if args.eval_at is not None:
        cfg["loop"]["eval_at"] = tuple(args.eval_at)
    reps = args.reps or cfg["reps"]
    recorded_kwargs = dict(cfg["task_kwargs"])  # as written into the results: the database relative to the repo
    if recorded_kwargs.get("database") is not None:
        recorded_kwargs["database"] = _repo_relative(recorded_kwargs["database"])
    iters = args.iterations if args.iterations is not None else cfg["iterations"]
    db = cfg["task_kwargs"].get("database")
    if db is not None and not Path(db).exists():
        raise SystemExit(f"{db} is missing; build it with `python -m "
            f"anticipatory.experiments.pouring.make_database --dims "
                         f"{args.dims} --workers N` (see its docstring for the time it takes)")
    if args.gui:
        cfg["task_kwargs"]["gui"] = True
    backend = "ray" if args.ray else ("serial" if (args.serial or args.quick or args.gui) else "process")
    t0 = time.perf_counter()
    if args.collect:
        if args.checkpoint is None:
            raise SystemExit("error: --collect needs --checkpoint")
        results = _collect(args.checkpoint, args.strategies, seeds(args.seed, reps))
        backend = "collected"
    else:
        jobs = make_jobs(cfg["task"], cfg["task_kwargs"], args.strategies, reps, iters, args.seed, cfg["loop"],
                         args.checkpoint)
        results = run_sweep(jobs, backend, args.workers, args.ray, progress=not args.quick)
    wall = time.perf_counter() - t0
    curves_by_key = {k: aggregate(results, k) for k in ("mean_entropy", "cost", "traj_error", "epistemic_ratio_max")}
    entropy, cost = curves_by_key["mean_entropy"], curves_by_key["cost"]
    job_wall = np.array([r["wall_s"] for r in results], dtype=float)
    test = next((r["test_contexts"] for r in results if r.get("test_contexts") is not None), None)
    if test is None:
        test = cfg["task_kwargs"].get("test")
    if test is None:
        from anticipatory.experiments.sweep import load_task

        kw = {**cfg["task_kwargs"], "physics": False} if db is not None else dict(cfg["task_kwargs"])
        t_ = load_task(cfg["task"], kw)
        test = np.asarray(t_.test_contexts()).tolist()
        if callable(getattr(t_, "close", None)):
            t_.close()
    for r in results:
        r.setdefault("test_contexts", test)
    name = study_name(args.dims, args.proxy, args.setup, readout)
    label = f"{args.dims}D " + ("proxy" if args.proxy else "physics") + {
        "thesis": ", thesis set-up", "mean": ", GMR-mean readout"}.get(name.rsplit("_", 1)[-1], "")
    raw = raw_data(results, dims=args.dims, proxy=bool(args.proxy), setup=args.setup, readout=readout,
                   iterations=iters, task=cfg["task"], task_kwargs=recorded_kwargs, loop=cfg["loop"], label=label)
    metrics = {
        "dims": args.dims, "quick": bool(args.quick), "reps": reps, "iterations": iters, "backend": backend,
        "setup": args.setup, "readout": readout, "proxy": bool(args.proxy),
        "n_reps_complete": raw["n_reps_complete"], "task": cfg["task"], "task_kwargs": recorded_kwargs,
        "loop": cfg["loop"], "strategies": list(args.strategies), "n_runs": len(results),
        "runs_complete": sum(1 for r in results if r["history"] and r["history"][-1]["n_requested"] >= iters),
        "entropy": entropy, "cost": cost, "traj_error": curves_by_key["traj_error"],
        "epistemic_ratio_max": curves_by_key["epistemic_ratio_max"],
        "claims": claims(args.dims, entropy, cost),
        "claims_traj_error": claims(args.dims, entropy, curves_by_key["traj_error"]) if curves_by_key["traj_error"]
        else {},
        "stopping": stopping_analysis(results, "cost", args.stop_threshold) if cost else {},
        "wall_s": wall,
        "job_wall_s_mean": float(job_wall[np.isfinite(job_wall)].mean()) if np.isfinite(job_wall).any() else None,
        "queries": {f"{r['strategy']}_{r['seed']}": r["contexts"] for r in results},
    }
    teacher = None
    if db is not None and not args.proxy and Path(db).exists():
        teacher = teacher_cost(db, np.asarray(test, dtype=float))
    metrics["teacher_cost"] = teacher
    raw["teacher_cost"] = teacher  # the floor: mean cost of the database demonstrations at the test contexts
    from anticipatory.experiments.common import atomic_write_json

    Path(args.out).mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(args.out) / f"{name}_raw.json", raw)
    setup_label = {"thesis": " — thesis set-up", "mean": " — GMR-mean readout"}.get(name.rsplit("_", 1)[-1], "")
    n_open = sum(not run["complete"] for v in raw["runs"].values() for run in v.values())
    paths = save_results(args.out, name, metrics, _plot(args.dims, curves_by_key, args.proxy, teacher,
                                                        raw["n_reps_complete"], setup_label,
                                                        f" (+ {n_open} runs in progress)" if n_open else ""))
    print(f"{name}: {raw['n_reps_complete']} complete repetitions, {len(results)} runs -> {paths['json']}, "
          f"{Path(args.out) / (name + '_raw.json')}")
    return metrics


if __name__ == "__main__":
    main()
