"""Demonstration-guided DDP for long-horizon pushing: Table 6.1, Figs. 6.1–6.2 (Section 6.1.6).

Random targets in the task space ``x, y ∈ [-25, 25] cm, θ ∈ [-π, π]``, the three demonstrations of
``data/pushing_demos.npz`` (:mod:`anticipatory.experiments.pushing.demonstrator`), the initial state
``[0, 0, 0, 1.3 p_x, 0, 0, 0]`` (separation), and four planners on the library's iLQR
(:func:`anticipatory.control.pushing.plan_push`): DS-DDP (6.6), DC-DDP (6.7–6.10), WS-DDP (DC then 6.6) and
plain DDP from a zero initial guess (no demonstration in the initial guess). All targets of a
method are solved in one batch. Success: ``|x_err|, |y_err| < 1 cm`` and ``|θ_err| < 5°``.

Figures: (a) Table 6.1's success rates, measured vs thesis; (b) Fig. 6.1-like convergence — the
reaching error per iteration is not recorded by the solver, so we plot the cost relative to the
initial guess per iteration (for DS/WS the cost is dominated by the reaching term
``c_re``); (c) Fig. 6.2-like solve time per target (batch wall time / number of targets) and
iterations. Deviations: DS-MIP (casadi+Bonmin) is :mod:`anticipatory.experiments.pushing.mip` (see the README);
Crocoddyl's FDDP is replaced by the library's iLQR here — ``benchmarks/bench_push_fddp.py`` solves
the same problems with Crocoddyl's FDDP itself (the thesis's solver) for comparison.

Solver settings (every method, the plain-DDP baseline included): those of Crocoddyl's DDP/FDDP,
which the thesis used for DS-DDP (:data:`SOLVER`): at most 100 iterations per stage (``solve``'s
``maxiter``), step lengths ``α ∈ {1, ½, …, 2⁻⁹}`` (10), acceptance ratio 0.1 (``th_acceptstep``),
regularisation from 1e-9 (``reg_min``) up to 1e9 (``reg_max``) by factors of 10.

``python -m anticipatory.experiments.pushing.ddp [--quick] [--out DIR] [--targets N] [--max-iter K] [--methods M]``;
``--merge A.json B.json … --out DIR`` joins the methods of runs with the same targets and solver
settings (e.g. ``--methods ds,ddp`` and ``--methods dc,ws`` run as two processes) into one
``push_ddp.{json,png}``.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np
import torch

from anticipatory.control.pushing import DemoGuidedPushing, PushCostConfig, PushMethod, PushPlan, plan_push, pose_errors
from anticipatory.experiments.common import experiment_parser, save_results, single_threaded, use_agg
from anticipatory.experiments.pushing.demos import DEMO_PATH, load_demos
from anticipatory.experiments.pushing.evaluation import paired_success_test, sample_targets, success_mask

__all__ = ["THESIS", "SOLVER", "summarize", "ordering", "merge", "main"]

NAME = "push_ddp"
#: Table 6.1 (x_err, y_err in cm, θ_err in rad: mean ± std; success rate).
THESIS = {
    "ds": {"x_cm": (0.24, 2.22), "y_cm": (0.96, 4.03), "theta_rad": (0.10, 0.34), "success": 0.74},
    "dc": {"x_cm": (0.04, 1.33), "y_cm": (0.85, 1.91), "theta_rad": (0.02, 0.08), "success": 0.75},
    "ws": {"x_cm": (0.11, 1.01), "y_cm": (0.56, 1.63), "theta_rad": (0.01, 0.07), "success": 0.84},
}
#: Crocoddyl's SolverDDP / SolverFDDP defaults (the thesis's DS-DDP solver, Section 6.1.6) as
#: :func:`anticipatory.control.ilqr.ilqr` arguments: ``maxiter = 100``; step lengths ``2⁰ … 2⁻⁹``;
#: ``th_acceptstep = 0.1``; ``reg_min = 1e-9`` (also the initial value), ``reg_max = 1e9``,
#: ``reg_incfactor = reg_decfactor = 10``. (Crocoddyl lowers the regularisation only after a full
#: step and raises it after steps ≤ 0.01; :func:`~anticipatory.control.ilqr.ilqr` lowers it after any accepted
#: step and raises it after a failed line search.)
SOLVER = {"max_iter": 100, "max_line_search": 10, "armijo": 0.1, "mu_init": 1e-9, "mu_min": 1e-9,
          "mu_max": 1e9, "mu_factor": 10.0, "recursion": "auto"}  # fmt: skip
LABELS = {"ddp": "DDP (zero init)", "ds": "DS-DDP", "dc": "DC-DDP", "ws": "WS-DDP"}






def summarize(plan: PushPlan) -> dict:
    """Per-axis error mean ± std (cm, cm, rad), success rate and per-target records."""
    e = pose_errors(plan.x[:, -1, :3], plan.targets).numpy()  # (B, 3)
    succ = success_mask(e)
    costs = torch.stack(plan.cost_history).numpy()  # (iters+1, B)
    B = e.shape[0]
    return {
        "x_cm": (float(100 * e[:, 0].mean()), float(100 * e[:, 0].std())),
        "y_cm": (float(100 * e[:, 1].mean()), float(100 * e[:, 1].std())),
        "theta_rad": (float(e[:, 2].mean()), float(e[:, 2].std())),
        "abs_median": {"x_cm": float(np.median(100 * np.abs(e[:, 0]))), "y_cm": float(np.median(100 * np.abs(e[:, 1]))),
                       "theta_rad": float(np.median(np.abs(e[:, 2])))},  # fmt: skip
        "success": float(succ.mean()),
        "n_success": int(succ.sum()),
        "time_s": plan.time_s,
        "time_per_target_s": plan.time_s / B,
        "iterations": plan.iterations,
        "converged": float(plan.converged.double().mean()),
        "errors": e.tolist(),
        "succeeded": succ.tolist(),
        "demo_index": plan.demo_index.tolist(),
        "cost_history": costs.T.tolist(),  # (B, iters+1), stages concatenated
    }


def _figure(results: dict, methods: list[str], n_curves: int, solver: dict | None = None):
    use_agg()
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    x = np.arange(len(methods))
    meas = [100 * results[m]["success"] for m in methods]
    ax[0].bar(x - 0.2, meas, 0.4, label="measured")
    ax[0].bar(x + 0.2, [100 * THESIS[m]["success"] if m in THESIS else 0 for m in methods], 0.4,
              label="thesis Table 6.1")  # fmt: skip
    ax[0].set_xticks(x, [LABELS[m] for m in methods])
    ax[0].set_ylabel("success rate [%]")
    variant = ", ".join(f"{k} {v:g}" for k, v in (solver or {}).items() if k in SOLVER and SOLVER[k] != v)
    ax[0].set_title("(a) Table 6.1: success (|x|,|y| < 1 cm, |θ| < 5°)" + (f"\nvariant: {variant}" if variant else ""))
    ax[0].legend()
    colors = {"ddp": "gray", "ds": "C0", "dc": "C1", "ws": "C2"}
    for m in methods:
        h = np.asarray(results[m]["cost_history"])[:n_curves]  # (n, iters+1)
        rel = h / h[:, :1]
        for i, r in enumerate(rel):
            ax[1].semilogy(r, color=colors[m], alpha=0.35, label=LABELS[m] if i == 0 else None)
    ax[1].set_xlabel("iLQR iteration (WS: DC stage then DS stage)")
    ax[1].set_ylabel("cost / initial cost")
    ax[1].set_title(f"(b) Fig. 6.1-like convergence ({n_curves} targets)")
    ax[1].legend()
    t = [results[m]["time_per_target_s"] for m in methods]
    ax[2].bar(x, t, 0.5, color=[colors[m] for m in methods], label="wall time / target")
    for xi, m in zip(x, methods):
        ax[2].text(xi, t[list(methods).index(m)], f"{results[m]['iterations']} it", ha="center", va="bottom")
    ax[2].set_xticks(x, [LABELS[m] for m in methods])
    ax[2].set_ylabel("solve time per target [s] (batched)")
    ax[2].set_title("(c) Fig. 6.2-like solve time")
    ax[2].legend()
    fig.tight_layout()
    return fig




def ordering(results: dict, alpha: float = 0.05) -> dict | None:
    """Table 6.1's ordering WS ≥ DC ≥ DS ≫ DDP on the measured success rates: the three ``≥`` on the
    rates, ``≫`` read as significantly more successes on the same targets (:func:`paired_success_test`,
    one-sided, level ``alpha``). ``None`` unless all four methods ran."""
    if not all(k in results for k in ("ws", "dc", "ds", "ddp")):
        return None
    r = {m: results[m]["success"] for m in ("ws", "dc", "ds", "ddp")}
    tests = {f"{a}_over_{b}": paired_success_test(results[a]["succeeded"], results[b]["succeeded"])
             for a, b in (("ds", "ddp"), ("dc", "ddp"), ("ws", "ddp"), ("dc", "ds"), ("ws", "dc"))}  # fmt: skip
    out = {"ws_ge_dc": r["ws"] >= r["dc"], "dc_ge_ds": r["dc"] >= r["ds"],
           "ds_gg_ddp": tests["ds_over_ddp"]["p"] < alpha, "alpha": alpha, "paired_tests": tests}  # fmt: skip
    out["holds"] = bool(out["ws_ge_dc"] and out["dc_ge_ds"] and out["ds_gg_ddp"])
    return out


def merge(paths: list, out) -> dict:
    """Join the methods of several ``push_ddp.json`` runs (same targets and solver settings) into
    ``out/push_ddp.{json,png}``; a method present in several files is taken from the last one."""
    runs = [json.loads(Path(f).read_text()) for f in paths]
    if not runs:
        raise ValueError("merge needs at least one push_ddp.json")
    keys = ("targets", "solver", "horizon", "dt", "corner_margin")
    defaults = {"corner_margin": 0.0}  # runs written before the option had the thesis's costs
    config = {**defaults, **runs[0]["config"]}
    for f, r in zip(paths, runs):
        if any(r["config"].get(k, defaults.get(k)) != config.get(k) for k in keys):
            raise ValueError(f"{f}: its targets or solver settings differ from {paths[0]}'s")
    results: dict = {}
    for r in runs:
        results.update(r["results"])
    order = [m for m in ("ds", "dc", "ws", "ddp") if m in results]
    config["methods"] = order
    # Names of the merged run files as their folder/file (never the machine's absolute path, issue 24).
    sources = [s for f, r in zip(paths, runs) for s in r.get("merged_from", [f"{Path(f).parent.name}/{Path(f).name}"])]
    metrics = {"config": config, "results": results, "thesis": THESIS, "merged_from": sources,
               "wall_s": sum(r["wall_s"] for r in runs)}  # fmt: skip
    metrics["ordering"] = ordering(results)
    save_results(out, NAME, metrics, _figure(results, order, min(10, config["n_targets"]), config["solver"]))
    return metrics


@single_threaded
def main(argv: list[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__)
    parser.add_argument("--targets", type=int, default=None, help="number of random targets (100; quick 3)")
    parser.add_argument("--max-iter", type=int, default=None, help="iLQR iterations per stage (100; quick 2)")
    parser.add_argument("--max-line-search", type=int, default=None, help="step lengths 2^0..2^-(n-1) (10; quick 3)")
    for flag in ("armijo", "mu_init", "mu_max"):
        parser.add_argument(f"--{flag.replace('_', '-')}", type=float, default=None,
                            help=f"ilqr's {flag} (ablations; default {SOLVER[flag]:g})")  # fmt: skip
    parser.add_argument("--demos", default=str(DEMO_PATH), help="demonstration file")
    parser.add_argument("--corner-margin", type=float, default=0.0,
                        help="d0 [m] of anticipatory.control.pushing.CornerMargin on the running costs "
                            "(ablation, not in "
                             "the thesis; default 0: the thesis's costs)")  # fmt: skip
    parser.add_argument("--methods", default="ds,dc,ws,ddp", help="comma-separated subset of ddp,ds,dc,ws")
    parser.add_argument("--merge", nargs="+", default=None, metavar="JSON",
                        help="join the methods of these push_ddp.json runs into --out (no solve)")  # fmt: skip
    args = parser.parse_args(argv)
    if args.merge:
        return merge(args.merge, args.out)
    n = args.targets or (3 if args.quick else 100)
    solver = dict(SOLVER)
    solver["max_iter"] = args.max_iter or (2 if args.quick else SOLVER["max_iter"])
    solver["max_line_search"] = args.max_line_search or (3 if args.quick else SOLVER["max_line_search"])
    for flag in ("armijo", "mu_init", "mu_max"):
        if getattr(args, flag) is not None:
            solver[flag] = getattr(args, flag)
    methods = [PushMethod.parse(m).value for m in args.methods.split(",")]
    demos = load_demos(args.demos)
    if not (math.isfinite(args.corner_margin) and args.corner_margin >= 0):
        parser.error(f"--corner-margin must be a non-negative number, got {args.corner_margin}")
    prob = DemoGuidedPushing(demos, config=PushCostConfig(corner_margin=args.corner_margin))
    targets = sample_targets(n, args.seed)
    config = {"targets": targets.tolist(), "n_targets": n, "max_iter": solver["max_iter"],
              "max_line_search": solver["max_line_search"], "solver": solver,
              "horizon": prob.T, "dt": prob.dt, "demo_final_poses": prob.keys.tolist(),
              "demo_events": prob.events, "quick": args.quick, "methods": methods,
              "corner_margin": args.corner_margin}  # fmt: skip
    results: dict = {}
    plans: dict[str, PushPlan] = {}
    start = time.perf_counter()
    from tqdm import tqdm

    order = [m for m in ("ds", "dc", "ws", "ddp") if m in methods]
    kw_solver = {k: v for k, v in solver.items() if k != "max_iter"}
    for m in tqdm(order, desc=NAME, disable=args.quick):
        kw = {}
        if m == "ws" and "dc" in plans:
            kw["dc_plan"] = plans["dc"]
        plans[m] = plan_push(targets, prob, m, max_iter=solver["max_iter"], **kw_solver, **kw)
        results[m] = summarize(plans[m])
        metrics = {"config": config, "results": results, "thesis": THESIS, "wall_s": time.perf_counter() - start}
        save_results(args.out, NAME, metrics)  # partial results after every method
    metrics["ordering"] = ordering(results)
    save_results(args.out, NAME, metrics, _figure(results, order, min(10, n), solver))
    return metrics


if __name__ == "__main__":
    main()
