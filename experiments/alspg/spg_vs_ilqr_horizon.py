"""Convergence time of SPG optimal control vs iLQR against the horizon (Section 3.3.4, Fig. 3.2).

Unconstrained 7-DoF reaching: the Panda's joints follow a double integrator
(:func:`anticipatory.control.dynamics.double_integrator`, ``dt = 0.01`` s, state ``[q, q̇]`` (14), control q̈
(7)), starting at rest at the neutral configuration; the end effector (Panda kinematics,
:class:`anticipatory.control.robots.panda.Panda`) must reach a goal position at the final step::

    c = w_p ‖p(q_T) - p_G‖² + w_v ‖q̇_T‖² + r Σ_t ‖u_t‖².

Horizons 100, 1000, 2000, 3000, 5000 and 5 goals (forward kinematics of random configurations
around the neutral one, so every goal is reachable). SPG optimal control is
:func:`anticipatory.control.shooting.solve_shooting` without constraints (Algorithm 2 with the adjoint
gradient of Eqs. 3.11–3.12); iLQR is :func:`anticipatory.control.ilqr.ilqr` (dynamic programming).

Stopping rule (``--rule``): ``"equal_cost"`` (default) — both solvers first run to their own
convergence tests (untimed, recording the cost per iteration); the target is the better final cost
plus 1 % (``REL_TOL``); each solver is then timed with the smallest iteration limit at which its cost
is at or below the target (its own final iterate if it never gets there, flagged
``reached_target: false``), so the times compare the same accuracy. ``"own"`` — each solver stops at
its own convergence test (the final costs are reported so that the accuracies can be compared).
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import torch

from anticipatory.control.dynamics import double_integrator
from anticipatory.control.ilqr import ilqr
from anticipatory.control.robots.panda import Panda
from anticipatory.control.shooting import linear_dynamics, solve_shooting
from anticipatory.experiments.common import experiment_parser, save_results, single_threaded, use_agg

__all__ = ["REL_TOL", "ReachTask", "make_goals", "solve_reach", "iteration_limit", "solve_equal_cost", "main"]

NAME = "spg_vs_ilqr_horizon"
D = torch.float64
HORIZONS = (100, 1000, 2000, 3000, 5000)


class ReachTask:
    """Double-integrator Panda reaching a goal position ``(3,)``."""

    def __init__(self, goal: torch.Tensor, panda: Panda, dt: float = 0.01,
                 w_p: float = 100.0, w_v: float = 1.0, r: float = 1e-4) -> None:  # fmt: skip
        self.goal = torch.as_tensor(goal, dtype=D)
        self.panda = panda
        self.A, self.B = double_integrator(7, dt)
        self.f, self.jac = linear_dynamics(self.A, self.B)
        self.w_p, self.w_v, self.r = w_p, w_v, r
        self.x0 = torch.cat([panda.q_neutral.to(D), torch.zeros(7, dtype=D)])

    def terminal(self, x: torch.Tensor) -> torch.Tensor:
        e = self.panda.position(x[..., :7]) - self.goal
        return self.w_p * (e**2).sum(-1) + self.w_v * (x[..., 7:] ** 2).sum(-1)

    def running(self, x: torch.Tensor, u: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.r * (u**2).sum(-1)

    def shooting_cost(self, xs: torch.Tensor, us: torch.Tensor) -> torch.Tensor:
        return self.r * (us**2).sum((-1, -2)) + self.terminal(xs[..., -1, :])


def make_goals(n: int, seed: int, panda: Panda) -> torch.Tensor:
    """``(n, 3)`` reachable goals: FK of the neutral configuration plus uniform ±0.5 rad noise."""
    g = torch.Generator().manual_seed(seed)
    q = panda.q_neutral.to(D) + (torch.rand(n, 7, generator=g, dtype=D) - 0.5)
    return panda.position(q)


REL_TOL = 0.01  # equal-cost rule: within 1 % of the better final cost


@torch.no_grad()  # timed solves: no graph-connected final pass (issue 15)
def solve_reach(solver: str, task: ReachTask, T: int, max_iter: int = 5000) -> dict:
    """Solve one reaching problem of horizon ``T`` with ``solver`` in {'spg', 'ilqr'}; the record
    includes ``cost_history`` (the cost before the first and after every iteration)."""
    u0 = torch.zeros(T, 7, dtype=D)
    t0 = time.perf_counter()
    if solver == "ilqr":
        r = ilqr(task.f, task.running, task.terminal, task.x0, u0, max_iter=min(max_iter, 200),
                 tol=1e-8, terminal_vmap=False)  # fmt: skip
        out = {"cost": float(r.cost), "converged": bool(r.converged), "iterations": r.iterations,
               "n_f": int(r.n_f), "n_j": int(r.n_j), "x_T": r.x[-1],
               "cost_history": [float(h["cost"]) for h in r.history]}  # fmt: skip
    elif solver == "spg":
        r = solve_shooting(task.f, task.x0, u0, task.shooting_cost, jacobians=task.jac, max_iter=max_iter)
        out = {"cost": float(r.cost), "converged": bool(r.converged),
               "iterations": int(r.solver.iterations), "n_f": int(r.n_f), "n_j": int(r.n_j),
               "x_T": r.x[-1], "cost_history": r.solver.history["f"].tolist()}  # fmt: skip
    else:
        raise ValueError(f"solver must be one of 'spg', 'ilqr', got {solver!r}")
    out["time_s"] = time.perf_counter() - t0
    x_T = out.pop("x_T")
    out["goal_error_m"] = float((task.panda.position(x_T[:7]) - task.goal).norm())
    return out


def iteration_limit(history: Sequence[float], target: float) -> int | None:
    """Smallest iteration count whose cost (``history[k]``, k = 0 the initial guess) is ≤ ``target``."""
    for k, c in enumerate(history):
        if c <= target:
            return k
    return None


def solve_equal_cost(task: ReachTask, T: int, max_iter: int = 5000, rel_tol: float = REL_TOL) -> dict:
    """Both solvers timed to the same accuracy (the ``"equal_cost"`` rule of the module docstring).

    Returns ``{solver: record}``; each record is the timed run plus ``limit`` (its iteration limit),
    ``reached_target``, ``target`` and ``own`` (the untimed own-test run, without its history)."""
    own = {s: solve_reach(s, task, T, max_iter) for s in ("ilqr", "spg")}
    best = min(r["cost"] for r in own.values())
    target = best + rel_tol * abs(best)
    out = {}
    for s, r in own.items():
        k = iteration_limit(r["cost_history"], target)
        limit = r["iterations"] if k is None else max(k, 1)
        timed = solve_reach(s, task, T, limit)
        timed.pop("cost_history")
        timed.update(limit=limit, reached_target=k is not None, target=target,
                     own={key: v for key, v in r.items() if key != "cost_history"})  # fmt: skip
        out[s] = timed
    return out


def _plot(res: dict):
    use_agg()
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.2))
    Ts = res["horizons"]
    for solver, color, label in (("ilqr", "r", "iLQR"), ("spg", "b", "SPG-OC")):
        m = np.array([res["summary"][solver][str(T)]["time_s"]["mean"] for T in Ts])
        s = np.array([res["summary"][solver][str(T)]["time_s"]["std"] for T in Ts])
        ax.errorbar(Ts, m, yerr=s, color=color, marker="o", capsize=3, label=label)
    ax.set_xlabel("horizon T [time steps]")
    rule = res["config"].get("rule", "own")
    ax.set_ylabel("time to within 1 % of the better final cost [s]" if rule == "equal_cost"
                  else "convergence time (own stopping test) [s]")  # fmt: skip
    ax.set_title("Fig. 3.2: 7-DoF reaching, mean ± std over goals")
    ax.legend()
    fig.tight_layout()
    return fig


@single_threaded
def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--horizons", type=int, nargs="+", default=None)
    parser.add_argument("--goals", type=int, default=None)
    parser.add_argument("--rule", choices=("equal_cost", "own"), default="equal_cost",
                        help="stopping rule (module docstring)")  # fmt: skip
    args = parser.parse_args(argv)
    horizons = tuple(args.horizons or ((30, 60) if args.quick else HORIZONS))
    n_goals = args.goals or (2 if args.quick else 5)
    max_iter = 30 if args.quick else 5000
    panda = Panda(dtype=D)
    goals = make_goals(n_goals, args.seed, panda)
    runs: dict = {"ilqr": {}, "spg": {}}
    summary: dict = {"ilqr": {}, "spg": {}}
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    for solver in ("ilqr", "spg"):  # warm-up (torch.func / kinematics caches), not timed
        solve_reach(solver, ReachTask(goals[0], panda), 3, 1)
    jobs = [(T, i) for T in horizons for i in range(n_goals)]
    for T, i in tqdm(jobs, desc=NAME, disable=args.quick) if tqdm else jobs:
        task = ReachTask(goals[i], panda)
        if args.rule == "equal_cost":
            for solver, r in solve_equal_cost(task, T, max_iter).items():
                runs[solver].setdefault(str(T), []).append(r)
        else:
            for solver in ("ilqr", "spg"):
                r = solve_reach(solver, task, T, max_iter)
                r.pop("cost_history")
                runs[solver].setdefault(str(T), []).append(r)
    for solver in runs:
        for T in horizons:
            rs = runs[solver][str(T)]
            summary[solver][str(T)] = {
                key: {"mean": float(np.mean([r[key] for r in rs])), "std": float(np.std([r[key] for r in rs]))}
                for key in ("time_s", "n_f", "n_j", "iterations", "cost", "goal_error_m")
            }
            summary[solver][str(T)]["converged"] = sum(r["converged"] for r in rs)
            if args.rule == "equal_cost":
                summary[solver][str(T)]["reached_target"] = sum(r["reached_target"] for r in rs)
    ratio = {
        str(T): summary["ilqr"][str(T)]["time_s"]["mean"] / summary["spg"][str(T)]["time_s"]["mean"] for T in horizons
    }
    res = {
        "horizons": list(horizons),
        "goals": goals.numpy().tolist(),
        "runs": runs,
        "summary": summary,
        "time_ratio_ilqr_over_spg": ratio,
        "config": {"dt": 0.01, "quick": args.quick, "max_iter_spg": max_iter, "rule": args.rule, "rel_tol": REL_TOL},
    }
    save_results(args.out, NAME, res, _plot(res))
    return res


if __name__ == "__main__":
    main()
