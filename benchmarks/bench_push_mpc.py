"""Table 3.2: push MPC with ALSPG vs iLQR, at the thesis's size (10 goals), 3 timed repeats.

The MPC loop of :func:`anticipatory.experiments.alspg.push_mpc.run_mpc` (horizon 60, at most 120 MPC steps, each solve
stopped by the solver's own test or after ``--mpc-iters`` iterations — the same budget for both
solvers, as in the thesis), on the goals of :func:`anticipatory.experiments.alspg.push_mpc.make_goals` (the thesis's
``(0.1, 0.1, π/3)`` and 9 seeded random poses). Both solvers use the same rollouts and trajectory
linearisations (compiled with numba installed); iLQR gets the exact derivatives of the quadratic
costs. Per repeat the goals run in turn with iLQR then ALSPG on each (machine load falls on both);
the ratio of a repeat is total iLQR solver time / total ALSPG solver time (> 1: ALSPG faster),
reported as median [min, max] over the repeats with the per-solver mean n_f, n_j, MPC steps and
goals reached. Thesis: 14.5 s / 2.93 s = 4.9×.

    python -m benchmarks.bench_push_mpc [--goals 10] [--repeats 3] [--mpc-iters 5] [--json FILE]
"""

from __future__ import annotations

import argparse
import statistics

import numpy as np
import torch

from anticipatory.experiments.common import atomic_write_json

THESIS = {"ilqr_s": 14.5, "alspg_s": 2.93, "ratio": 14.5 / 2.93}
SOLVERS = ("ilqr", "alspg")


def bench_table32(n_goals: int = 10, repeats: int = 3, mpc_iters: int = 5, horizon: int = 60,
                  max_steps: int = 120) -> dict:  # fmt: skip
    """Run the timed repeats; returns per-repeat records and the summary (see the module docstring)."""
    from tqdm import tqdm

    from anticipatory.experiments.alspg.push_mpc import PushTask, make_goals, run_mpc

    if n_goals < 1 or repeats < 1 or mpc_iters < 1:
        raise ValueError("n_goals, repeats and mpc_iters must be positive")
    goals = make_goals(n_goals, 0)
    for s in SOLVERS:  # warm-up (numba compile, allocator), not timed
        run_mpc(s, PushTask(goals[0]), 5, 1, 1)
    reps = []
    for _ in tqdm(range(repeats), desc="Table 3.2 repeats"):
        runs = {s: [] for s in SOLVERS}
        for g in goals:
            for s in SOLVERS:
                r = run_mpc(s, PushTask(g), horizon, max_steps, mpc_iters)
                rec = {k: float(r[k]) for k in ("time_s", "n_f", "n_j", "steps")}
                runs[s].append(rec | {"reached": bool(r["reached"])})
        rec = {s: {"time_s": sum(r["time_s"] for r in v), "n_f": float(np.mean([r["n_f"] for r in v])),
                   "n_j": float(np.mean([r["n_j"] for r in v])), "steps": float(np.mean([r["steps"] for r in v])),
                   "reached": sum(r["reached"] for r in v), "per_goal": v} for s, v in runs.items()}  # fmt: skip
        rec["ratio"] = rec["ilqr"]["time_s"] / rec["alspg"]["time_s"]
        reps.append(rec)
    ratios = [r["ratio"] for r in reps]
    summary = {"ratio": {"median": statistics.median(ratios), "min": min(ratios), "max": max(ratios)}}
    for s in SOLVERS:
        t = [r[s]["time_s"] / n_goals for r in reps]
        summary[s] = {"time_per_goal_s": {"median": statistics.median(t), "min": min(t), "max": max(t)},
                      **{k: reps[0][s][k] for k in ("n_f", "n_j", "steps", "reached")}}  # fmt: skip
    return {"config": {"goals": n_goals, "repeats": repeats, "mpc_iters": mpc_iters, "horizon": horizon,
                       "max_steps": max_steps, "threads": torch.get_num_threads()},
            "summary": summary, "repeats": reps, "thesis": THESIS}  # fmt: skip


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--goals", type=int, default=10)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--mpc-iters", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None, help="write every number to this JSON file")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    out = bench_table32(args.goals, args.repeats, args.mpc_iters)
    s = out["summary"]
    for k in SOLVERS:
        t = s[k]["time_per_goal_s"]
        c = s[k]
        print(f"{k:6s} time/goal {t['median']:7.2f} s [{t['min']:.2f}, {t['max']:.2f}]  n_f {c['n_f']:7.1f}  "
              f"n_j {c['n_j']:7.1f}  steps {c['steps']:6.1f}  reached {c['reached']}/{args.goals}")  # fmt: skip
    r = s["ratio"]
    print(f"ratio iLQR/ALSPG = {r['median']:.2f}x [{r['min']:.2f}, {r['max']:.2f}]  (thesis {THESIS['ratio']:.1f}x)")
    if args.json:
        atomic_write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
