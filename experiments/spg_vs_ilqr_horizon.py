"""Convergence time of SPG optimal control vs iLQR against the horizon (Section 3.3.4, Fig. 3.2).

Unconstrained 7-DoF reaching: the Panda's joints follow a double integrator
(:func:`control.dynamics.double_integrator`, ``dt = 0.01`` s, state ``[q, q̇]`` (14), control q̈
(7)), starting at rest at the neutral configuration; the end effector (Panda kinematics,
:class:`control.robot.Panda`) must reach a goal position at the final step::

    c = w_p ‖p(q_T) - p_G‖² + w_v ‖q̇_T‖² + r Σ_t ‖u_t‖².

Horizons 100, 1000, 2000, 3000, 5000 and 5 goals (forward kinematics of random configurations
around the neutral one, so every goal is reachable). SPG optimal control is
:func:`control.shooting.solve_shooting` without constraints (Algorithm 2 with the adjoint
gradient of Eqs. 3.11–3.12); iLQR is :func:`control.ilqr.ilqr` (dynamic programming). Each solver
stops at its own convergence test; the final costs are reported so that the accuracies can be
compared.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np
import torch

from control.dynamics import double_integrator
from control.ilqr import ilqr
from control.robot import Panda
from control.shooting import linear_dynamics, solve_shooting
from experiments.common import experiment_parser, save_results, single_threaded, use_agg

__all__ = ["ReachTask", "make_goals", "solve_reach", "main"]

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


@torch.no_grad()  # timed solves: no graph-connected final pass (issue 15)
def solve_reach(solver: str, task: ReachTask, T: int, max_iter: int = 5000) -> dict:
    """Solve one reaching problem of horizon ``T`` with ``solver`` in {'spg', 'ilqr'}."""
    u0 = torch.zeros(T, 7, dtype=D)
    t0 = time.perf_counter()
    if solver == "ilqr":
        r = ilqr(task.f, task.running, task.terminal, task.x0, u0, max_iter=min(max_iter, 200),
                 tol=1e-8, terminal_vmap=False)  # fmt: skip
        out = {"cost": float(r.cost), "converged": bool(r.converged), "iterations": r.iterations,
               "n_f": int(r.n_f), "n_j": int(r.n_j), "x_T": r.x[-1]}  # fmt: skip
    elif solver == "spg":
        r = solve_shooting(task.f, task.x0, u0, task.shooting_cost, jacobians=task.jac, max_iter=max_iter)
        out = {"cost": float(r.cost), "converged": bool(r.converged),
               "iterations": int(r.solver.iterations), "n_f": int(r.n_f), "n_j": int(r.n_j),
               "x_T": r.x[-1]}  # fmt: skip
    else:
        raise ValueError(f"solver must be one of 'spg', 'ilqr', got {solver!r}")
    out["time_s"] = time.perf_counter() - t0
    x_T = out.pop("x_T")
    out["goal_error_m"] = float((task.panda.position(x_T[:7]) - task.goal).norm())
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
    ax.set_xlabel("horizon T (timesteps)")
    ax.set_ylabel("convergence time (s)")
    ax.set_title("Fig. 3.2: 7-DoF reaching, mean ± std over goals")
    ax.legend()
    fig.tight_layout()
    return fig


@single_threaded
def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--horizons", type=int, nargs="+", default=None)
    parser.add_argument("--goals", type=int, default=None)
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
        for solver in ("ilqr", "spg"):
            runs[solver].setdefault(str(T), []).append(solve_reach(solver, task, T, max_iter))
    for solver in runs:
        for T in horizons:
            rs = runs[solver][str(T)]
            summary[solver][str(T)] = {
                key: {"mean": float(np.mean([r[key] for r in rs])), "std": float(np.std([r[key] for r in rs]))}
                for key in ("time_s", "n_f", "n_j", "iterations", "cost", "goal_error_m")
            }
            summary[solver][str(T)]["converged"] = sum(r["converged"] for r in rs)
    ratio = {
        str(T): summary["ilqr"][str(T)]["time_s"]["mean"] / summary["spg"][str(T)]["time_s"]["mean"] for T in horizons
    }
    res = {
        "horizons": list(horizons),
        "goals": goals.numpy().tolist(),
        "runs": runs,
        "summary": summary,
        "time_ratio_ilqr_over_spg": ratio,
        "config": {"dt": 0.01, "quick": args.quick, "max_iter_spg": max_iter},
    }
    save_results(args.out, NAME, res, _plot(res))
    return res


if __name__ == "__main__":
    main()
