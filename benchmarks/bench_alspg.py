"""Chapter 3 speed ratios, all measured in one run (Tables 3.2–3.3, Fig. 3.2).

1. Push MPC (Table 3.2): ALSPG vs iLQR, total solver time of the MPC loop on the pusher-slider
   (``experiments.push_mpc.run_mpc``), averaged over goals. Thesis: 14.5 / 2.93 = 4.9×, goal ≥ 5×.
2. Obstacles (Table 3.3): ALSPG-Proj vs SLSQP-Proj (thesis 1.7×) and vs ALSPG-WoProj (thesis 7.1×)
   with the functions of ``experiments.obstacles``.
3. Unconstrained 7-DoF reaching (Fig. 3.2): SPG optimal control vs iLQR at T = 1000 and 5000
   (``experiments.spg_vs_ilqr_horizon.solve_reach``).

Ratios are ``reference time / ours`` (> 1: ALSPG/SPG faster).

    python benchmarks/bench_alspg.py [--goals 3] [--settings 5] [--mpc-iters 5] [--horizons 1000 5000]
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def bench_push(n_goals: int, mpc_iters: int) -> dict:
    from experiments.push_mpc import PushTask, make_goals, run_mpc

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


def bench_obstacles(n_settings: int) -> dict:
    from experiments.obstacles import make_settings, solve_alspg, solve_slsqp

    settings = make_settings(n_settings, 0)
    solve_alspg(settings[0], True)  # warm-up, not timed
    runs = {
        "alspg_proj": [solve_alspg(s, True) for s in settings],
        "slsqp_proj": [solve_slsqp(s) for s in settings],
        "alspg_woproj": [solve_alspg(s, False) for s in settings],
    }
    out = {k: {m: float(np.mean([r[m] for r in v])) for m in ("time_ms", "n_f", "n_j", "violation")}
           for k, v in runs.items()}  # fmt: skip
    for k, v in runs.items():
        out[k]["converged"] = sum(r["converged"] for r in v)
    out["ratio_slsqp"] = out["slsqp_proj"]["time_ms"] / out["alspg_proj"]["time_ms"]
    out["ratio_woproj"] = out["alspg_woproj"]["time_ms"] / out["alspg_proj"]["time_ms"]
    return out


def bench_reach(horizons: tuple[int, ...], n_goals: int) -> dict:
    from control.robot import Panda
    from experiments.spg_vs_ilqr_horizon import ReachTask, make_goals, solve_reach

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
    args = ap.parse_args()
    torch.set_num_threads(args.threads)

    if "push" in args.parts:
        _print_push(bench_push(args.goals, args.mpc_iters), args.goals)
    if "obstacles" in args.parts:
        _print_obstacles(bench_obstacles(args.settings), args.settings)
    if "reach" in args.parts:
        _print_reach(bench_reach(tuple(args.horizons), args.goals))


def _print_push(push: dict, n: int) -> None:
    print("1. push MPC (H = 60), mean over goals")
    for s in ("ilqr", "alspg"):
        p = push[s]
        print(f"   {s:6s} time {p['time_s']:7.2f} s  n_f {p['n_f']:7.1f}  n_j {p['n_j']:6.1f}  "
              f"steps {p['steps']:5.1f}  reached {p['reached']}/{n}")  # fmt: skip
    print(f"   ratio iLQR/ALSPG = {push['ratio']:.2f}x   (thesis 4.9x, goal >= 5x)")


def _print_obstacles(obs: dict, n: int) -> None:
    print(f"2. obstacles (Table 3.3), mean over {n} settings")
    for k in ("alspg_proj", "slsqp_proj", "alspg_woproj"):
        o = obs[k]
        print(f"   {k:12s} time {o['time_ms']:8.1f} ms  n_f {o['n_f']:7.1f}  n_j {o['n_j']:6.1f}  "
              f"violation {o['violation']:.1e}  converged {o['converged']}/{n}")  # fmt: skip
    print(f"   ratio SLSQP-Proj/ALSPG-Proj = {obs['ratio_slsqp']:.2f}x   (thesis 1.7x, goal >= 1.7x)")
    print(f"   ratio ALSPG-WoProj/ALSPG-Proj = {obs['ratio_woproj']:.2f}x   (thesis 7.1x, goal >= 7x)")


def _print_reach(reach: dict) -> None:
    print("3. 7-DoF reaching, SPG-OC vs iLQR")
    for T, r in reach.items():
        print(f"   T = {T:5d}: iLQR {r['ilqr']:7.2f} s  SPG {r['spg']:7.2f} s  ratio {r['ratio']:.2f}x  "
              f"(max rel. cost difference {r['cost_rel_diff']:.1e})")  # fmt: skip


if __name__ == "__main__":
    main()
