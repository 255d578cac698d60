"""Optimal-control solvers against Crocoddyl (issue 12): a 7-joint double-integrator LQ problem.

Problem: x = [q, q̇] (14), u = q̈ (7), exact zero-order-hold double integrator
(:func:`anticipatory.control.dynamics.double_integrator`, dt = 0.01 s), Crocoddyl's LQR cost
``½xᵀQx + qᵀx + ½uᵀRu`` with ``q = −Q x_goal`` (Q = diag(1 × 7, 0.1 × 7), R = 1e-3 I, terminal
100 I), zero initial controls, x₀ = 0, goals drawn per problem (seeded); with bounds |u_i| ≤ 2,
which are active at the start of every solution.

Stopping rule (the same for every solver): each solver runs with the smallest iteration limit at
which all its final costs are within 1e-9 (relative) of the best cost any solver reached with its
own test (found by untimed runs; printed as ``limit/own-test iterations`` with the cost gap).

Solvers:

- ours: :func:`anticipatory.control.ilqr.ilqr` (``recursion`` auto → the compiled CPU kernels of
  :mod:`anticipatory.control.compiled` when numba is installed, else the parallel-in-time scan from
  ``anticipatory.control.scan.SCAN_MIN_HORIZON`` steps), with :class:`~anticipatory.control.shooting.LinearDynamics` and
  :class:`~anticipatory.control.ilqr.QuadraticRunningCost` (exact derivatives, as Crocoddyl's ``ActionModelLQR``),
  under ``torch.no_grad()`` (the graph-connected final pass of a grad-mode call is not timed);
  bounds by the control-bounded DDP of the same function; a batch as one call.
- ours, sequential / scan: the same with ``recursion="sequential"`` (eager-torch per-step loops) and
  ``recursion="scan"`` (parallel-in-time associative scans, the path a GPU takes).
- Crocoddyl 3.x ``SolverFDDP`` / ``SolverBoxFDDP`` on ``ActionModelLQR`` (its robot-model costs give
  wrong values with pin 4.1.0, so none is used), ``ShootingProblem.nthreads = 1`` (ours runs on
  one thread); a batch as sequential solves (problem construction not timed).

Ratios are ``Crocoddyl time / our time`` (> 1: ours faster), one per repeat in the same process;
printed as median [min, max] over ``--repeats`` runs. The machine may be shared: absolute times
vary, compare ratios.

    pip install -e ".[peers]"      # crocoddyl
    python -m benchmarks.bench_ocp [--horizons 100 1000 5000] [--batch 256] [--batch-horizons 100 1000]
        [--bounds both|without|with] [--repeats 3] [--no-sequential] [--json FILE]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from anticipatory.control.dynamics import double_integrator
from anticipatory.control.ilqr import QuadraticRunningCost, QuadraticTerminalCost, ilqr
from anticipatory.control.shooting import LinearDynamics
from anticipatory.experiments.common import atomic_write_json

D = torch.float64
N_JOINTS, DT, U_MAX = 7, 0.01, 2.0


def make_problem(n_problems: int, seed: int = 0) -> dict:
    """The LQ problem's matrices (numpy) and ``n_problems`` goals ``(P, 14)``."""
    A, B = double_integrator(N_JOINTS, DT)
    n, m = B.shape
    rng = np.random.default_rng(seed)
    goals = np.concatenate([rng.uniform(-1.0, 1.0, (n_problems, N_JOINTS)), np.zeros((n_problems, N_JOINTS))], 1)
    return {
        "A": A.numpy(), "B": B.numpy(), "Q": np.diag([1.0] * N_JOINTS + [0.1] * N_JOINTS),
        "R": 1e-3 * np.eye(m), "QT": 100.0 * np.eye(n), "goals": goals, "n": n, "m": m,
    }  # fmt: skip


def solve_ours(
    pb: dict, T: int, goals: np.ndarray, bounded: bool, recursion: str = "auto", max_iter: int = 500
) -> dict:
    """One batched :func:`ilqr` call on the problems of ``goals (P, n)``; returns time, costs, iterations."""
    t = {k: torch.as_tensor(pb[k], dtype=D) for k in ("A", "B", "Q", "R", "QT")}
    g = torch.as_tensor(goals, dtype=D)  # (P, n)
    P = g.shape[0]
    f = LinearDynamics(t["A"], t["B"])

    # q = −Q x_goal per problem: (P, 1, n) broadcasts over time
    run = QuadraticRunningCost(t["Q"], t["R"], q=-(g @ t["Q"]).unsqueeze(-2))
    term = QuadraticTerminalCost(t["QT"], q=-(g @ t["QT"]))
    x0 = torch.zeros(P, pb["n"], dtype=D)
    u0 = torch.zeros(P, T, pb["m"], dtype=D)
    kw = dict(tol=1e-10, rtol=0.0, mu_init=1e-9, recursion=recursion, max_iter=max_iter)
    if bounded:
        kw.update(u_lower=-U_MAX, u_upper=U_MAX)
    with torch.no_grad():
        t0 = time.perf_counter()
        r = ilqr(f, run, term, x0, u0, **kw)
        dt = time.perf_counter() - t0
    return {"time_s": dt, "cost": r.cost.numpy(), "iterations": r.iterations,
            "converged": int(r.converged.sum()), "recursion": r.recursion}  # fmt: skip


def solve_crocoddyl(pb: dict, T: int, goals: np.ndarray, bounded: bool, max_iter: int = 500) -> dict:
    """Crocoddyl FDDP / BoxFDDP, one solve per goal (problem construction not timed)."""
    import crocoddyl

    n, m = pb["n"], pb["m"]
    N = np.zeros((n, m))
    total, costs, iters = 0.0, [], []
    for goal in goals:
        run = crocoddyl.ActionModelLQR(pb["A"], pb["B"], pb["Q"], pb["R"], N, np.zeros(n), -pb["Q"] @ goal, np.zeros(m))
        term = crocoddyl.ActionModelLQR(pb["A"], pb["B"], pb["QT"], pb["R"], N, np.zeros(n), -pb["QT"] @ goal,
                                        np.zeros(m))  # fmt: skip
        if bounded:
            run.u_lb, run.u_ub = -U_MAX * np.ones(m), U_MAX * np.ones(m)
        x0 = np.zeros(n)
        prob = crocoddyl.ShootingProblem(x0, [run] * T, term)
        prob.nthreads = 1  # one thread, as ours (issue 26: its OpenMP default made FDDP 5–40× slower on a loaded box)
        solver = (crocoddyl.SolverBoxFDDP if bounded else crocoddyl.SolverFDDP)(prob)
        solver.th_stop = 1e-10  # Crocoddyl default 1e-9; 1e-14 cannot be met at T = 5000 (round-off)
        xs, us = [x0] * (T + 1), [np.zeros(m)] * T
        t0 = time.perf_counter()
        solver.solve(xs, us, max_iter, False)
        total += time.perf_counter() - t0
        costs.append(solver.cost)
        iters.append(solver.iter)
    return {"time_s": total, "cost": np.array(costs), "iterations": int(np.max(iters)), "converged": len(goals)}


def _terminal_cost_check(pb: dict) -> float:
    """Crocoddyl's terminal ActionModelLQR cost at a random x against ½xᵀQx + qᵀx (must be ~0)."""
    import crocoddyl

    n, m = pb["n"], pb["m"]
    goal = pb["goals"][0]
    term = crocoddyl.ActionModelLQR(pb["A"], pb["B"], pb["QT"], pb["R"], np.zeros((n, m)), np.zeros(n),
                                    -pb["QT"] @ goal, np.zeros(m))  # fmt: skip
    d = term.createData()
    x = np.random.default_rng(1).normal(size=n)
    term.calc(d, x)
    return abs(d.cost - (0.5 * x @ pb["QT"] @ x - (pb["QT"] @ goal) @ x))


def _iterations_to_accuracy(solve, best: np.ndarray, rtol: float, k_max: int) -> int:
    """Smallest iteration limit whose costs are all within ``rtol`` of ``best`` (doubling, bisection)."""

    def ok(k: int) -> bool:
        return bool(np.all(np.abs(solve(k)["cost"] - best) <= rtol * np.abs(best)))

    hi = 1
    while hi < k_max and not ok(hi):
        hi *= 2
    hi = min(hi, k_max)
    lo = hi // 2 + 1 if hi > 1 else 1
    while lo < hi:
        mid = (lo + hi) // 2
        if ok(mid):
            hi = mid
        else:
            lo = mid + 1
    return hi


def run_case(pb: dict, T: int, P: int, bounded: bool, repeats: int, with_seq: bool, rtol: float = 1e-9) -> dict:
    """Time every solver under one stopping rule: the first iteration limit at which all final costs are
    within ``rtol`` of the best cost any solver found (found untimed, then timed ``repeats`` times)."""
    goals = pb["goals"][:P]
    base = {"ours": lambda k: solve_ours(pb, T, goals, bounded, max_iter=k),
            "crocoddyl": lambda k: solve_crocoddyl(pb, T, goals, bounded, max_iter=k)}  # fmt: skip
    if with_seq:
        base["ours_sequential"] = lambda k: solve_ours(pb, T, goals, bounded, "sequential", max_iter=k)
        base["ours_scan"] = lambda k: solve_ours(pb, T, goals, bounded, "scan", max_iter=k)
    full = {k: fn(500) for k, fn in base.items()}  # own stopping tests; also the warm-up
    best = np.min(np.stack([r["cost"] for r in full.values()]), 0)  # (P,)
    limits = {k: _iterations_to_accuracy(fn, best, rtol, max(full[k]["iterations"], 1)) for k, fn in base.items()}
    runs: dict = {k: [] for k in base}
    for _ in range(repeats):
        for k, fn in base.items():
            runs[k].append(fn(limits[k]))
    out: dict = {"T": T, "P": P, "bounded": bounded}
    for k, v in runs.items():
        rel = max(float(np.max(np.abs(r["cost"] - best) / np.abs(best))) for r in v)
        out[k] = {"time_s": statistics.median(r["time_s"] for r in v), "iterations": limits[k],
                  "own_test_iterations": full[k]["iterations"], "max_rel_cost_gap": rel,
                  "recursion": v[-1].get("recursion", "")}  # fmt: skip
        if k != "crocoddyl":
            ratios = [c["time_s"] / o["time_s"] for c, o in zip(runs["crocoddyl"], v)]
            out[k]["ratio"] = (statistics.median(ratios), min(ratios), max(ratios))
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--horizons", type=int, nargs="*", default=[100, 1000, 5000])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--batch-horizons", type=int, nargs="*", default=[100, 1000])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--no-sequential", action="store_true", help="skip our sequential-recursion rows")
    ap.add_argument(
        "--bounds",
        choices=["both", "without", "with"],
        default="both",
        help="LQ problems without and/or with control bounds",
    )
    ap.add_argument("--json", default=None, help="also write every case's numbers to this JSON file")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        import crocoddyl
    except ImportError as e:  # pragma: no cover
        raise SystemExit('Crocoddyl is needed: pip install -e ".[peers]"') from e
    pb = make_problem(max(args.batch, 1))
    print(f"Crocoddyl {crocoddyl.__version__}; terminal-cost check |Δ| = {_terminal_cost_check(pb):.1e}; "
          f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), float64")  # fmt: skip
    print("ratio = Crocoddyl time / ours (> 1: ours faster), median [min, max] over repeats")
    cases = [(T, 1) for T in args.horizons] + [(T, args.batch) for T in args.batch_horizons]
    results = []
    for bounded in {"both": (False, True), "without": (False,), "with": (True,)}[args.bounds]:
        peer = "BoxFDDP" if bounded else "FDDP"
        for T, P in cases:
            r = run_case(pb, T, P, bounded, args.repeats, not args.no_sequential and P == 1)
            line = f"{'bounded' if bounded else 'LQ':7s} T={T:5d} P={P:3d}  {peer} {r['crocoddyl']['time_s']:8.3f} s"
            c = r["crocoddyl"]
            line += f" ({c['iterations']}/{c['own_test_iterations']} it, gap {c['max_rel_cost_gap']:.0e})"
            for k in ("ours", "ours_sequential", "ours_scan"):
                if k in r:
                    o = r[k]
                    med, lo, hi = o["ratio"]
                    line += (f" | {k} {o['time_s']:7.3f} s ({o['iterations']}/{o['own_test_iterations']} it, "
                             f"{o['recursion']}, gap "
                             f"{o['max_rel_cost_gap']:.0e}) ratio {med:5.2f} [{lo:.2f}, {hi:.2f}]")  # fmt: skip
            print(line, flush=True)
            results.append(r)
            if args.json:  # rewritten after every case, so a stopped run keeps what it measured
                atomic_write_json(args.json, {"crocoddyl": crocoddyl.__version__, "torch": torch.__version__,
                                              "threads": torch.get_num_threads(), "cases": results})  # fmt: skip


if __name__ == "__main__":
    main()
