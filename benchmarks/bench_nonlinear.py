"""Nonlinear optimal control on plain torch callables against Crocoddyl (issue 26, deliverable 7).

Problem (exactly Crocoddyl's ``ActionModelUnicycle``): x = (p_x, p_y, θ), u = (v, ω), dt = 0.1,
``x⁺ = x + dt (v cos θ, v sin θ, ω)``, running cost ``½(100‖x‖² + ‖u‖²)`` (its cost weights (10, 1)
on the residuals), terminal ``½·100‖x‖²``; zero initial controls; x₀ = (−1, −1, 1) for the single
solves, a seeded batch of starts (p ∈ [−2, 2]², θ ∈ [−π, π]) for the batch row. The model is
checked against Crocoddyl's ``calc`` at random points before timing.

Solvers:

- ours: :func:`anticipatory.control.ilqr.ilqr` with ``shooting="multiple"`` on the dynamics and
  costs written as plain torch functions (derivatives by autodiff at all nodes in one batched call,
  :mod:`anticipatory.control.multiple_shooting`), ``tol = 1e-9``, under ``torch.no_grad()`` (a
  grad-mode call adds a graph-connected pass at the solution, not timed); a batch as one call.
- ours, single shooting (``--single``): the same callables with ``shooting="single"`` (the path the
  issue measured: a nonlinear rollout per line-search trial).
- Crocoddyl ``SolverFDDP`` on ``ActionModelUnicycle``, ``ShootingProblem.nthreads = 1``, its default
  stopping rule (``th_stop = 1e-9``), the default initial guess (every node at x₀, zero controls);
  a batch as sequential solves (problem construction not timed).

Each solver is called once untimed first (numba compiles/loads its kernels), then ``--repeats``
interleaved timed runs. Ratios are ``our time / Crocoddyl's`` (< 1: ours faster), printed as
median [min, max] over the repeats; costs as the relative difference of the final costs, iterations
side by side. The machine may be shared: compare ratios, not absolute times.

    pip install -e ".[peers,fast]"      # crocoddyl, numba
    python benchmarks/bench_nonlinear.py [--horizons 100 1000] [--batch 64] [--repeats 3] [--single]
        [--json docs/results/bench_nonlinear.json]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np
import torch

from anticipatory.control.ilqr import ilqr

D = torch.float64
DT = 0.1
X0 = (-1.0, -1.0, 1.0)


def unicycle(x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """``x (..., 3)``, ``u (..., 2)`` → ``(..., 3)``."""
    th = x[..., 2]
    return torch.stack([x[..., 0] + DT * u[..., 0] * torch.cos(th), x[..., 1] + DT * u[..., 0] * torch.sin(th),
                        th + DT * u[..., 1]], -1)  # fmt: skip


def running_cost(x: torch.Tensor, u: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    return 0.5 * (100 * (x**2).sum(-1) + (u**2).sum(-1))


def terminal_cost(x: torch.Tensor) -> torch.Tensor:
    return 0.5 * 100 * (x**2).sum(-1)


def check_model(n: int = 20, seed: int = 0) -> float:
    """Largest relative difference of our dynamics/costs from ``ActionModelUnicycle.calc``."""
    import crocoddyl

    rng = np.random.default_rng(seed)
    model = crocoddyl.ActionModelUnicycle()
    data = model.createData()
    err = 0.0
    for _ in range(n):
        x, u = rng.normal(size=3), rng.normal(size=2)
        model.calc(data, x, u)
        xt, ut = torch.as_tensor(x), torch.as_tensor(u)
        err = max(err, float(np.abs(unicycle(xt, ut).numpy() - data.xnext).max()),
                  abs(float(running_cost(xt, ut, None)) - data.cost) / data.cost)  # fmt: skip
        model.calc(data, x)
        err = max(err, abs(float(terminal_cost(xt)) - data.cost) / data.cost)
    return err


def starts(P: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.concatenate([rng.uniform(-2, 2, (P, 2)), rng.uniform(-math.pi, math.pi, (P, 1))], 1)


def solve_crocoddyl(x0s: np.ndarray, T: int, max_iter: int = 200) -> dict:
    import crocoddyl

    total, costs, iters, conv = 0.0, [], [], []
    for x0 in x0s:
        model = crocoddyl.ActionModelUnicycle()
        problem = crocoddyl.ShootingProblem(np.asarray(x0, dtype=float), [model] * T, model)
        problem.nthreads = 1
        solver = crocoddyl.SolverFDDP(problem)
        t0 = time.perf_counter()
        ok = solver.solve([], [], max_iter)
        total += time.perf_counter() - t0
        costs.append(solver.cost)
        iters.append(solver.iter)
        conv.append(bool(ok))
    return {"time_s": total, "cost": np.array(costs), "iterations": np.array(iters), "converged": np.array(conv)}


def solve_ours(x0s: np.ndarray, T: int, shooting: str = "multiple", max_iter: int = 200) -> dict:
    x0 = torch.as_tensor(x0s, dtype=D)
    u0 = torch.zeros(x0.shape[0], T, 2, dtype=D)
    with torch.no_grad():
        t0 = time.perf_counter()
        res = ilqr(unicycle, running_cost, terminal_cost, x0, u0, shooting=shooting, tol=1e-9, max_iter=max_iter)
        dt = time.perf_counter() - t0
    return {"time_s": dt, "cost": res.cost.numpy(), "iterations": res.iterations, "converged": res.converged.numpy(),
            "defect": None if res.defect is None else float(res.defect.max())}  # fmt: skip


def run_row(name: str, x0s: np.ndarray, T: int, repeats: int, single: bool) -> dict:
    solvers = {"crocoddyl": lambda: solve_crocoddyl(x0s, T), "ours": lambda: solve_ours(x0s, T)}
    if single:
        solvers["ours_single"] = lambda: solve_ours(x0s, T, "single")
    for s in solvers.values():  # untimed: compile/load the kernels, warm the caches
        s()
    runs = {k: [] for k in solvers}
    for _ in range(repeats):
        for k, s in solvers.items():
            runs[k].append(s())
    c = runs["crocoddyl"][-1]
    row = {"row": name, "T": T, "P": len(x0s), "crocoddyl_time_s": [r["time_s"] for r in runs["crocoddyl"]],
           "crocoddyl_iterations": int(c["iterations"].max()),
           "crocoddyl_converged": int(c["converged"].sum())}  # fmt: skip
    for k in solvers:
        if k == "crocoddyl":
            continue
        o = runs[k][-1]
        ratios = [r["time_s"] / cr["time_s"] for r, cr in zip(runs[k], runs["crocoddyl"])]
        rel = np.abs(o["cost"] - c["cost"]) / np.abs(c["cost"])
        both = o["converged"].astype(bool) & c["converged"]
        row[k] = {"time_s": [r["time_s"] for r in runs[k]], "ratio_median": statistics.median(ratios),
                  "ratio_min": min(ratios), "ratio_max": max(ratios), "iterations": int(o["iterations"]),
                  "converged": int(o["converged"].sum()), "cost_rel_diff_max": float(rel.max()),
                  "cost_rel_diff_max_both_converged": float(rel[both].max()) if both.any() else None,
                  "same_cost_1e-6": int((rel <= 1e-6).sum()), "defect_max": o["defect"],
                  "ours_lower_cost": int((o["cost"] < c["cost"] * (1 - 1e-6)).sum())}  # fmt: skip
    return row


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--horizons", type=int, nargs="+", default=[100, 1000])
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--batch-horizon", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--single", action="store_true", help="also time single shooting (slow at T = 1000)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    import crocoddyl

    err = check_model()
    print(f"Crocoddyl {crocoddyl.__version__}, torch {torch.__version__}; model check |Δ| = {err:.1e}")
    rows = []
    for T in args.horizons:
        rows.append(run_row(f"unicycle T={T}", np.array([X0]), T, args.repeats, args.single))
    if args.batch:
        rows.append(run_row(f"unicycle batch of {args.batch}, T={args.batch_horizon}", starts(args.batch),
                            args.batch_horizon, args.repeats, args.single))  # fmt: skip
    for r in rows:
        fddp_ms = statistics.median(r["crocoddyl_time_s"]) * 1e3
        line = f"{r['row']:32s} FDDP {fddp_ms:9.2f} ms {r['crocoddyl_iterations']:3d} it"
        for k in ("ours", "ours_single"):
            if k in r:
                o = r[k]
                line += (f" | {k} {statistics.median(o['time_s']) * 1e3:9.2f} ms {o['iterations']:3d} it, "
                         f"time ratio {o['ratio_median']:.2f} [{o['ratio_min']:.2f}, {o['ratio_max']:.2f}], "
                         f"cost rel diff {o['cost_rel_diff_max']:.1e}, "
                         f"same cost {o['same_cost_1e-6']}/{r['P']}")  # fmt: skip
        print(line)
    if args.json:
        from anticipatory.experiments.common import atomic_write_json

        atomic_write_json(args.json, {"crocoddyl": crocoddyl.__version__, "torch": torch.__version__,
                                      "model_check": err, "repeats": args.repeats, "rows": rows,
                                      "ratio": "our time / Crocoddyl FDDP time (< 1: ours faster)"})  # fmt: skip


if __name__ == "__main__":
    main()
