"""Chapter 3 speed ratios, all measured in one run (Tables 3.2–3.3, Fig. 3.2).

1. Push MPC (Table 3.2): ALSPG vs iLQR, total solver time of the MPC loop on the pusher-slider
   (``anticipatory.experiments.alspg.push_mpc.run_mpc``), averaged over goals. Thesis: 14.5 / 2.93 = 4.9×, goal ≥ 5×.
2. Obstacles (Table 3.3): ALSPG-Proj vs SLSQP-Proj (thesis 1.7×) and vs ALSPG-WoProj (thesis 7.1×)
   with the functions of ``anticipatory.experiments.alspg.obstacles``, under one stopping rule for the three solvers
   (below).
3. Unconstrained 7-DoF reaching (Fig. 3.2): SPG optimal control vs iLQR at T = 1000 and 5000
   (``anticipatory.experiments.alspg.spg_vs_ilqr_horizon.solve_reach``).

Ratios are ``reference time / ours`` (> 1: ALSPG/SPG faster).

Table 3.3's stopping rule (issue 12). Each solver stops by its own test in the thesis (and in
``anticipatory.experiments.alspg.obstacles``): ALSPG by a projected-gradient test on the controls, SLSQP by its
``ftol``;
these tests are not comparable, so the table is re-measured under one rule:

1. Reference pass (untimed), per setting and solver: a long solve with the solver's own inner
   settings (ALSPG ``eps`` 1e-5, SLSQP ``ftol`` 1e-10, as in the experiment; they shape the path,
   since they decide when the multipliers are updated) and the outer termination tightened
   (``eps_con`` 1e-6, 50 outer iterations; ``obstacles.FAIR_OPTS``/``SLSQP_FAIR``), every iterate
   recorded (``obstacles.Tracker``: the cost curve). Its limit ``c_s`` = the lowest cost among the
   iterates with violation ≤ 1e-4 m. The setting's reference optimum ``c*`` = min over the solvers.
2. Timed passes (3 repeats; in each, settings in turn and the three solvers on each setting one
   after the other, so that machine load hits all alike), the same solves stopped by the tracker at
   the first iterate (inner SPG iterate for ALSPG, SLSQP iterate for SLSQP) that meets
   ``common``: cost ≤ 1.01 c* and violation ≤ 1e-3 m (``obstacles.FirstHit``), and ``own``:
   cost ≤ 1.01 c_s and violation ≤ 1e-3 m. Time excludes the tracker's own evaluations; n_f, n_j are
   the solver's counters at that iterate (SLSQP: one value-and-gradient call = 1 n_f + 1 n_j).
   The solves are deterministic (the timed n_f equal the reference trace's), so a rule that the
   reference trace never met is not waited for.
   The problem is nonconvex (which side of each rectangle), so a solver can settle in a worse local
   optimum and never meet ``common``; such settings are counted as not reached, and the ``own``
   rule then measures its speed to its own optimum. A time ratio is the mean over the settings both
   solvers reached; each is given as median [min, max] over the 3 repeats.

    python benchmarks/bench_alspg.py [--goals 3] [--settings 5] [--mpc-iters 5] [--horizons 1000 5000]
        [--parts push obstacles reach] [--repeats 3] [--json docs/results/bench_alspg_table33.json]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch


def bench_push(n_goals: int, mpc_iters: int) -> dict:
    from anticipatory.experiments.alspg.push_mpc import PushTask, make_goals, run_mpc

    goals = make_goals(n_goals, 0)
    out = {}
    for solver in ("ilqr", "alspg"):  # warm-up, not timed
        run_mpc(solver, PushTask(goals[0]), 5, 1, 1)
    for solver in ("ilqr", "alspg"):
        runs = [run_mpc(solver, PushTask(g), 60, 120, mpc_iters) for g in goals]
        out[solver] = {k: float(np.mean([r[k] for r in runs])) for k in ("time_s", "n_f", "n_j", "steps")}
        out[solver]["reached"] = sum(r["reached"] for r in runs)
    out["ratio"] = out["ilqr"]["time_s"] / out["alspg"]["time_s"]
    return out


OBSTACLE_SOLVERS = ("alspg_proj", "slsqp_proj", "alspg_woproj")
REF_VIOL = 1e-4  # violation (m) of the iterates that define a solver's limit c_s


def _solve_tracked(name: str, setting, tracker) -> dict:
    from anticipatory.experiments.alspg.obstacles import FAIR_OPTS, SLSQP_FAIR, solve_alspg, solve_slsqp

    if name == "slsqp_proj":
        return solve_slsqp(setting, tracker=tracker, **SLSQP_FAIR)
    return solve_alspg(setting, name == "alspg_proj", tracker=tracker, **FAIR_OPTS)


def reference_cost(trace, viol: float = REF_VIOL) -> float:
    """Lowest cost among the rows ``(t, n_f, n_j, cost, violation)`` with violation ≤ ``viol`` (nan if none)."""
    costs = [row[3] for row in trace if row[4] <= viol]
    return float(min(costs)) if costs else float("nan")


def subsample(trace, n: int = 120) -> list:
    """At most ``n`` rows of a trace, log-spaced in the iterate index (first and last rows kept)."""
    if len(trace) <= n:
        return [list(r) for r in trace]
    idx = np.unique(np.round(np.geomspace(1, len(trace), n)).astype(int) - 1)
    return [list(trace[i]) for i in idx]


def _median_range(v) -> dict:
    a = np.asarray([x for x in v if np.isfinite(x)], dtype=float)
    if a.size == 0:
        return {"median": float("nan"), "min": float("nan"), "max": float("nan")}
    return {"median": float(np.median(a)), "min": float(a.min()), "max": float(a.max())}


def summarize_obstacles(ref: dict, timed: list[dict], n_settings: int) -> dict:
    """Table 3.3 under each rule from the timed repeats.

    Args:
        ref: ``{solver: [per-setting reference result]}``; timed: one ``{solver: [per-setting
            result with "hits"]}`` per repeat.

    Returns:
        ``{rule: {"per_repeat": [...], solver: {time_ms, n_f, n_j, iterates, reached}, "ratio_slsqp":
        {median, min, max}, "ratio_woproj": {...}}}``; time_ms is median [min, max] over the repeats
        of the mean over reached settings; n_f, n_j, iterates the mean over reached settings.
    """
    out: dict = {}
    for rule in ("common", "own"):
        per_rep = []
        for rep in timed:
            row: dict = {}
            for s in OBSTACLE_SOLVERS:
                hits = [r["hits"].get(rule) for r in rep[s]]
                row[s] = hits
            for key, other in (("ratio_slsqp", "slsqp_proj"), ("ratio_woproj", "alspg_woproj")):
                both = [k for k in range(n_settings) if row["alspg_proj"][k] and row[other][k]]
                if both:
                    num = np.mean([row[other][k]["time_ms"] for k in both])
                    den = np.mean([row["alspg_proj"][k]["time_ms"] for k in both])
                    row[key] = float(num / den)
                    row[key + "_settings"] = both
                else:
                    row[key] = float("nan")
                    row[key + "_settings"] = []
            per_rep.append(row)
        res: dict = {"per_repeat": [{k: v for k, v in r.items() if k.startswith("ratio")} for r in per_rep]}
        for s in OBSTACLE_SOLVERS:
            reached = [k for k in range(n_settings) if per_rep[0][s][k]]
            means = [np.mean([r[s][k]["time_ms"] for k in reached]) if reached else np.nan for r in per_rep]
            first = per_rep[0][s]
            res[s] = {
                "reached": len(reached), "reached_settings": reached, "time_ms": _median_range(means),
                "time_ms_per_setting": [[r[s][k]["time_ms"] if r[s][k] else None for r in per_rep]
                                        for k in range(n_settings)],
                **{m: float(np.mean([first[k][m] for k in reached])) if reached else float("nan")
                   for m in ("n_f", "n_j", "cost")},
                "iterates": float(np.mean([first[k]["iterate"] + 1 for k in reached])) if reached else float("nan"),
                "n_f_per_setting": [first[k]["n_f"] if first[k] else None for k in range(n_settings)],
            }  # fmt: skip
        res["ratio_slsqp"] = _median_range([r["ratio_slsqp"] for r in per_rep])
        res["ratio_woproj"] = _median_range([r["ratio_woproj"] for r in per_rep])
        out[rule] = res
    return out


def bench_obstacles(
    n_settings: int, repeats: int = 3, rel_tol: float = 0.01, viol_tol: float = 1e-3, budget_s: float = 120.0
) -> dict:
    """Table 3.3 under the common stopping rule of the module docstring (``budget_s``: time cap of
    one solve; a reference solve that hits it keeps the limit reached so far)."""
    from tqdm import tqdm

    from anticipatory.experiments.alspg.obstacles import FirstHit, Tracker, make_settings, solve_alspg

    settings = make_settings(n_settings, 0)
    solve_alspg(settings[0], True, max_outer=2)  # warm-up, not timed
    ref: dict = {s: [] for s in OBSTACLE_SOLVERS}
    for st in tqdm(settings, desc="reference solves"):
        for s in OBSTACLE_SOLVERS:
            r = _solve_tracked(s, st, Tracker(st, max_time_s=budget_s))
            r["c_s"] = reference_cost(r["trace"])
            if not np.isfinite(r["c_s"]):  # never that feasible within the budget: the rule's tolerance
                r["c_s"] = reference_cost(r["trace"], viol_tol)
            ref[s].append(r)
    c_star = [float(np.nanmin([ref[s][k]["c_s"] for s in OBSTACLE_SOLVERS])) for k in range(n_settings)]
    for s in OBSTACLE_SOLVERS:
        print(f"   reference {s}: c_s " + ", ".join(f"{r['c_s']:.3e}" for r in ref[s])
              + "; n_f " + ", ".join(str(r["n_f"]) for r in ref[s]), flush=True)  # fmt: skip
    timed = []
    for _ in tqdm(range(repeats), desc="timed repeats"):
        rep: dict = {s: [] for s in OBSTACLE_SOLVERS}
        for k, st in enumerate(settings):
            for s in OBSTACLE_SOLVERS:
                rules = {"common": FirstHit(c_star[k], rel_tol, viol_tol)}
                if np.isfinite(ref[s][k]["c_s"]):  # else that solver never got feasible: no own limit
                    rules["own"] = FirstHit(ref[s][k]["c_s"], rel_tol, viol_tol)
                # the solves are deterministic: a rule the reference trace never met is not waited for
                rules = {n: ru for n, ru in rules.items() if ru.first(ref[s][k]["trace"]) is not None}
                if not rules:  # neither rule is ever met by this solver on this setting
                    rep[s].append({"hits": {}})
                    continue
                r = _solve_tracked(s, st, Tracker(st, rules, stop=True, max_time_s=budget_s))
                rep[s].append({k2: v for k2, v in r.items() if k2 not in ("trace", "path")})
        timed.append(rep)
    out = summarize_obstacles(ref, timed, n_settings)
    out["rule"] = {"rel_tol": rel_tol, "viol_tol_m": viol_tol, "ref_viol_m": REF_VIOL, "repeats": repeats,
                   "budget_s": budget_s, "settings": n_settings, "seed": 0}  # fmt: skip
    out["c_star"] = c_star
    out["reference"] = {
        s: [{"c_s": r["c_s"], "final_cost": r["cost"], "final_violation": r["violation"], "n_f": r["n_f"],
             "n_j": r["n_j"], "time_ms": r["time_ms"], "iterates": len(r["trace"]), "timed_out": r["timed_out"],
             "converged": r["converged"], "curve_t_nf_nj_cost_viol": subsample(r["trace"])} for r in ref[s]]
        for s in OBSTACLE_SOLVERS
    }  # fmt: skip
    return out


def plot_obstacles(obs: dict, path) -> None:
    """Cost curves of the reference solves (cost vs n_f, one panel per setting) with c* and 1.01 c*."""
    from anticipatory.experiments.common import use_agg

    use_agg()
    import matplotlib.pyplot as plt

    n = len(obs["c_star"])
    fig, axes = plt.subplots(1, n, figsize=(4.0 * n, 3.4), squeeze=False)
    for k, ax in enumerate(axes[0]):
        for s, c in zip(OBSTACLE_SOLVERS, ("C0", "C1", "C2")):
            a = np.asarray(obs["reference"][s][k]["curve_t_nf_nj_cost_viol"])
            feas = a[:, 4] <= obs["rule"]["viol_tol_m"]
            ax.plot(a[:, 1], a[:, 3], "-", color=c, lw=1, label=s)
            ax.plot(a[feas, 1], a[feas, 3], ".", color=c, ms=3, label=f"{s}, violation ≤ 1e-3 m")
        ax.axhline(obs["c_star"][k], color="k", ls=":", lw=1, label="c* (best limit)")
        ax.axhline(1.01 * obs["c_star"][k], color="k", ls="--", lw=0.8, label="1.01 c*")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("n_f (objective evaluations)")
        ax.set_ylabel("cost c(x, u) (dimensionless)")
        ax.set_title(f"setting {k}")
    axes[0, 0].legend(fontsize=5)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def bench_reach(horizons: tuple[int, ...], n_goals: int) -> dict:
    from anticipatory.control.robots.panda import Panda
    from anticipatory.experiments.alspg.spg_vs_ilqr_horizon import ReachTask, make_goals, solve_reach

    panda = Panda(dtype=torch.float64)
    goals = make_goals(n_goals, 0, panda)
    out = {}
    for s in ("ilqr", "spg"):  # warm-up, not timed
        solve_reach(s, ReachTask(goals[0], panda), 3, 1)
    for T in horizons:
        t = {s: [solve_reach(s, ReachTask(g, panda), T) for g in goals] for s in ("ilqr", "spg")}
        out[T] = {s: float(np.mean([r["time_s"] for r in t[s]])) for s in t}
        out[T]["cost_rel_diff"] = float(
            np.max([abs(a["cost"] - b["cost"]) / abs(a["cost"]) for a, b in zip(t["ilqr"], t["spg"])])
        )
        out[T]["ratio"] = out[T]["ilqr"] / out[T]["spg"]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--goals", type=int, default=3, help="push goals / reaching goals")
    ap.add_argument("--mpc-iters", type=int, default=5)
    ap.add_argument("--settings", type=int, default=5, help="obstacle settings")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--horizons", type=int, nargs="+", default=[1000, 5000])
    ap.add_argument(
        "--parts", nargs="+", choices=["push", "obstacles", "reach"], default=["push", "obstacles", "reach"]
    )
    ap.add_argument("--repeats", type=int, default=3, help="timed repeats of Table 3.3")
    ap.add_argument("--budget", type=float, default=120.0, help="time cap (s) of one obstacle solve")
    ap.add_argument("--json", type=Path, default=None, help="write Table 3.3's results (JSON) here")
    ap.add_argument("--plot", type=Path, default=None, help="write Table 3.3's cost curves (PNG) here")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    if "push" in args.parts:
        _print_push(bench_push(args.goals, args.mpc_iters), args.goals)
    if "obstacles" in args.parts:
        obs = bench_obstacles(args.settings, args.repeats, budget_s=args.budget)
        _print_obstacles(obs, args.settings)
        if args.json is not None:
            write_json(args.json, obs)
        if args.plot is not None:
            plot_obstacles(obs, args.plot)
    if "reach" in args.parts:
        _print_reach(bench_reach(tuple(args.horizons), args.goals))


def _print_push(push: dict, n: int) -> None:
    print("1. push MPC (H = 60), mean over goals")
    for s in ("ilqr", "alspg"):
        p = push[s]
        print(f"   {s:6s} time {p['time_s']:7.2f} s  n_f {p['n_f']:7.1f}  n_j {p['n_j']:6.1f}  "
              f"steps {p['steps']:5.1f}  reached {p['reached']}/{n}")  # fmt: skip
    print(f"   ratio iLQR/ALSPG = {push['ratio']:.2f}x   (thesis 4.9x, goal >= 5x)")


def write_json(path, obj: dict) -> None:
    """``obj`` as indented JSON at ``path`` (atomic; tensors/arrays/NaN made JSON-safe)."""
    from anticipatory.experiments.common import atomic_write_json

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_json(path, obj)


def _fmt_mr(d: dict, f: str = ".2f") -> str:
    return f"{d['median']:{f}} [{d['min']:{f}}, {d['max']:{f}}]"


def _print_obstacles(obs: dict, n: int) -> None:
    r = obs["rule"]
    print(f"2. obstacles (Table 3.3), {n} settings, {r['repeats']} timed repeats; stop at the first iterate with "
          f"cost <= {1 + r['rel_tol']:.2f} x reference and violation <= {r['viol_tol_m']:.0e} m")  # fmt: skip
    for rule, what in (("common", "c* = best limit of any solver"), ("own", "c_s = the solver's own limit")):
        o = obs[rule]
        print(f"   rule '{rule}' ({what}); time: median [min, max] over repeats of the mean over reached settings")
        for k in OBSTACLE_SOLVERS:
            v = o[k]
            print(f"   {k:12s} time {_fmt_mr(v['time_ms'], '8.1f')} ms  n_f {v['n_f']:7.1f}  n_j {v['n_j']:6.1f}  "
                  f"iterates {v['iterates']:6.1f}  reached {v['reached']}/{n}  "
                  f"n_f per setting {v['n_f_per_setting']}")  # fmt: skip
        print(f"   ratio SLSQP-Proj/ALSPG-Proj = {_fmt_mr(o['ratio_slsqp'])}x   (thesis 679/392 = 1.7x)")
        print(f"   ratio ALSPG-WoProj/ALSPG-Proj = {_fmt_mr(o['ratio_woproj'])}x   (thesis 2780/392 = 7.1x)")
    print("   limits per setting: c* " + ", ".join(f"{c:.3e}" for c in obs["c_star"]))
    for k in OBSTACLE_SOLVERS:
        print(f"     {k:12s} c_s " + ", ".join(f"{x['c_s']:.3e}" for x in obs["reference"][k]))


def _print_reach(reach: dict) -> None:
    print("3. 7-DoF reaching, SPG-OC vs iLQR")
    for T, r in reach.items():
        print(f"   T = {T:5d}: iLQR {r['ilqr']:7.2f} s  SPG {r['spg']:7.2f} s  ratio {r['ratio']:.2f}x  "
              f"(max rel. cost difference {r['cost_rel_diff']:.1e})")  # fmt: skip


if __name__ == "__main__":
    main()
