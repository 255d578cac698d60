"""Motion planning and MPC on the planar pusher-slider: ALSPG vs iLQR (Section 3.5.2, Table 3.2,
Fig. 3.4).

The pusher-slider is the hybrid model of Appendix A.1 (:func:`anticipatory.control.dynamics.pusher_slider_step`,
explicit Euler, ``dt = 0.02`` s): state ``[x, y, θ, q_f, v]`` (7), control = pusher acceleration (2).
The slider starts at ``(0, 0, 0)`` with the pusher centred on its left face moving at 5 cm/s; the
task is to bring the slider to a goal pose, without constraints (as in the thesis). Cost::

    c = w_T ‖W (q_s,T - q_G)‖² + w_v ‖v_T‖² + r Σ_t ‖u_t‖²,   W = diag(1, 1, 0.1)

- Planning (Fig. 3.4): 10 goals (the first is the thesis's ``(0.1, 0.1, π/3)``), horizon ``T``,
  both solvers from the same initial state and control commands (zeros); convergence time, n_f, n_j
  and the cost-vs-time curves (mean ± std over goals, Fig. 3.4b).
- MPC (Table 3.2): horizon 60, warm-started with the shifted previous solution, each solve stopped
  by the solver's own test or after ``--mpc-iters`` iterations, the first control applied; the loop
  stops as soon as the slider is within 5 mm and 0.05 rad of the goal.

Both solvers take the same trajectory linearisations (:func:`anticipatory.control.pushing.pusher_slider_jacobians`,
the mode held fixed) and the same rollouts; with numba installed both are the compiled kernels of
:mod:`anticipatory.control.compiled_pushing`.

Without constraints ALSPG reduces to SPG (Algorithm 2), which is what
:func:`anticipatory.control.shooting.solve_shooting` runs; we keep the thesis's label "ALSPG".
Counting: ``n_f`` = objective evaluations (rollouts), ``n_j`` = trajectory linearisations; the
thesis's function counts look like per-time-step dynamics calls (its n_f/n_j ≈ 60–120 ≈ the
horizon), so ``n_f_steps = n_f · T`` is reported as well.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
import torch

from anticipatory.control.dynamics import PusherSliderParams, pusher_slider_mode, pusher_slider_step
from anticipatory.control.ilqr import ilqr
from anticipatory.control.pushing import pusher_slider_jacobians
from anticipatory.control.shooting import solve_shooting
from anticipatory.experiments.common import experiment_parser, save_results, single_threaded, use_agg

__all__ = ["PushTask", "make_goals", "plan", "run_mpc", "main"]

NAME = "push_mpc"
D = torch.float64
THESIS = {
    "mpc_time_s": {"ilqr": (14.5, 1.25), "alspg": (2.93, 0.5)},
    "mpc_n_f": {"ilqr": (26689.5, 1830.5), "alspg": (6104.0, 1455.6)},
    "mpc_n_j": {"ilqr": (225.9, 27.4), "alspg": (78.4, 8.5)},
}


class PushTask:
    """Dynamics, costs and initial state of the pushing task for one goal ``(3,)``."""

    def __init__(
        self,
        goal: torch.Tensor,
        dt: float = 0.02,
        params: PusherSliderParams | None = None,
        w_T: float = 100.0,
        w_v: float = 0.1,
        r: float = 1e-4,
    ) -> None:
        self.goal = torch.as_tensor(goal, dtype=D)
        if self.goal.shape != (3,):
            raise ValueError(f"goal must have shape (3,) = (x, y, θ), got {tuple(self.goal.shape)}")
        self.dt, self.params = dt, params or PusherSliderParams()
        self.w = torch.tensor([1.0, 1.0, 0.1], dtype=D)
        self.w_T, self.w_v, self.r = w_T, w_v, r
        p = self.params
        self.x0 = torch.tensor([0.0, 0.0, 0.0, -(p.r_s + p.r_p), 0.0, 0.05, 0.0], dtype=D)

    def dynamics(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        return pusher_slider_step(x, u, self.dt, self.params)

    def jacobians(self, x: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``A (..., 7, 7)``, ``B (..., 7, 2)`` of :meth:`dynamics`, mode held fixed (both solvers use it)."""
        return pusher_slider_jacobians(x, u, self.dt, self.params)

    def terminal(self, x: torch.Tensor) -> torch.Tensor:
        e = (x[..., :3] - self.goal) * self.w
        return self.w_T * (e**2).sum(-1) + self.w_v * (x[..., 5:7] ** 2).sum(-1)

    def running(self, x: torch.Tensor, u: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.r * (u**2).sum(-1)

    def shooting_cost(self, xs: torch.Tensor, us: torch.Tensor) -> torch.Tensor:
        """Same objective on the shooting variables: ``xs (*B, T, 7)`` = x₁…x_T, ``us (*B, T, 2)``."""
        return self.r * (us**2).sum((-1, -2)) + self.terminal(xs[..., -1, :])

    def reached(self, x: torch.Tensor, pos_tol: float = 5e-3, ang_tol: float = 0.05) -> bool:
        e = x[:3] - self.goal
        return bool(e[:2].norm() < pos_tol and e[2].abs() < ang_tol)


def make_goals(n: int, seed: int) -> torch.Tensor:
    """``(n, 3)`` goals: the thesis's ``(0.1, 0.1, π/3)`` and ``n - 1`` random reachable poses."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([0.05, -0.08, -math.pi / 3], dtype=D)
    hi = torch.tensor([0.12, 0.08, math.pi / 3], dtype=D)
    rand = lo + (hi - lo) * torch.rand(max(n - 1, 0), 3, generator=g, dtype=D)
    return torch.cat([torch.tensor([[0.1, 0.1, math.pi / 3]], dtype=D), rand])[:n]


class _Running:
    """``r ‖u‖²`` with its exact derivatives (iLQR needs them; autodiff of a quadratic is overhead)."""

    def __init__(self, task: PushTask) -> None:
        self.task = task

    def __call__(self, x: torch.Tensor, u: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.task.running(x, u, t)

    def derivatives(self, x: torch.Tensor, u: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``l_x (..., 7), l_u (..., 2), l_xx (..., 7, 7), l_ux (..., 2, 7), l_uu (..., 2, 2)``."""
        lead, r = x.shape[:-1], self.task.r
        eye = torch.eye(2, dtype=u.dtype, device=u.device)
        return (torch.zeros_like(x), 2 * r * u, x.new_zeros(*lead, 7, 7), x.new_zeros(*lead, 2, 7),
                (2 * r * eye).expand(*lead, 2, 2))  # fmt: skip


class _Terminal:
    """The task's terminal cost with its exact gradient and (constant, diagonal) Hessian."""

    def __init__(self, task: PushTask) -> None:
        self.task = task
        w2 = torch.cat([task.w_T * task.w**2, torch.zeros(2, dtype=D), torch.full((2,), task.w_v, dtype=D)])
        self.h = 2 * w2  # (7,) Hessian diagonal
        self.x_ref = torch.cat([task.goal, torch.zeros(4, dtype=D)])  # (7,)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        return self.task.terminal(x)

    def derivatives(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``v_x (..., 7)``, ``V_xx (..., 7, 7)``."""
        return self.h * (x - self.x_ref), torch.diag(self.h).expand(*x.shape[:-1], 7, 7)


@torch.no_grad()  # timed solves: no graph-connected final pass (issue 15)
def _solve(solver: str, task: PushTask, x0: torch.Tensor, u0: torch.Tensor, max_iter: int):
    """One solve; returns (u, x, cost history list, converged, n_f, n_j)."""
    if solver == "ilqr":
        r = ilqr(task.dynamics, _Running(task), _Terminal(task), x0, u0, max_iter=max_iter, tol=1e-8,
                 jacobians=task.jacobians)
        hist = [float(h["cost"]) for h in r.history]
        return r.u, r.x, hist, bool(r.converged), int(r.n_f), int(r.n_j)
    if solver == "alspg":
        r = solve_shooting(task.dynamics, x0, u0, task.shooting_cost, max_iter=max_iter, jacobians=task.jacobians)
        hist = [float(v) for v in r.solver.history["f"]]
        x = torch.cat([x0[None], r.x])
        return r.u, x, hist, bool(r.converged), int(r.n_f), int(r.n_j)
    raise ValueError(f"solver must be one of 'ilqr', 'alspg', got {solver!r}")


def plan(solver: str, task: PushTask, T: int, max_iter: int) -> dict:
    """Motion planning from the task's initial state with zero initial controls."""
    u0 = torch.zeros(T, 2, dtype=D)
    t0 = time.perf_counter()
    u, x, hist, conv, n_f, n_j = _solve(solver, task, task.x0, u0, max_iter)
    elapsed = time.perf_counter() - t0
    err = (x[-1, :3] - task.goal) * task.w
    modes = torch.bincount(pusher_slider_mode(x, task.params), minlength=4)
    return {
        "time_s": elapsed,
        "n_f": n_f,
        "n_j": n_j,
        "n_f_steps": n_f * T,
        "iterations": len(hist) - 1,
        "converged": conv,
        "cost": hist[-1],
        "cost_history": hist,
        "goal_error": float(err.norm()),
        "mode_counts": modes.tolist(),
        "path": x[:, :3].numpy().tolist(),
    }


def run_mpc(solver: str, task: PushTask, horizon: int, max_steps: int, iters_per_step: int) -> dict:
    """Receding-horizon control until the goal precision is reached (or ``max_steps``)."""
    x = task.x0.clone()
    u = torch.zeros(horizon, 2, dtype=D)
    n_f = n_j = 0
    solve_time = 0.0
    path = [x[:3].clone()]
    steps = 0
    while steps < max_steps and not task.reached(x):
        t0 = time.perf_counter()
        u, _, _, _, f_, j_ = _solve(solver, task, x, u, iters_per_step)
        solve_time += time.perf_counter() - t0
        n_f, n_j = n_f + f_, n_j + j_
        with torch.no_grad():
            x = task.dynamics(x, u[0])
        u = torch.cat([u[1:], torch.zeros_like(u[:1])])  # warm start: shift
        path.append(x[:3].clone())
        steps += 1
    return {
        "time_s": solve_time,
        "n_f": n_f,
        "n_j": n_j,
        "n_f_steps": n_f * horizon,
        "steps": steps,
        "reached": task.reached(x),
        "final_error": float(((x[:3] - task.goal) * task.w).norm()),
        "path": torch.stack(path).numpy().tolist(),
    }


def _stats(values: Sequence[float]) -> dict:
    a = np.asarray(values, dtype=float)
    return {"mean": float(a.mean()), "std": float(a.std()), "values": a.tolist()}


def _plot(goals, results, params):
    use_agg()
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.8))
    ax = axes[0]
    path = np.asarray(results["planning"]["alspg"][0]["path"])
    for k in range(0, len(path), max(1, len(path) // 8)):
        x, y, th = path[k]
        c, s = math.cos(th), math.sin(th)
        corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * params.r_s
        R = np.array([[c, -s], [s, c]])
        ax.add_patch(Polygon(corners @ R.T + [x, y], fill=False, alpha=0.4))
    ax.plot(path[:, 0], path[:, 1], "b-", label="ALSPG plan")
    ipath = np.asarray(results["planning"]["ilqr"][0]["path"])
    ax.plot(ipath[:, 0], ipath[:, 1], "r--", label="iLQR plan")
    g = goals[0].numpy()
    ax.plot(g[0], g[1], "k*", ms=12, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("(a) slider path to (0.1, 0.1, π/3)")
    ax.legend(fontsize=8)
    ax = axes[1]
    for solver, color in (("ilqr", "r"), ("alspg", "b")):
        runs = results["planning"][solver]
        t_grid = np.linspace(0, max(r["time_s"] for r in runs), 200)
        curves = []
        for r in runs:
            h = np.asarray(r["cost_history"])
            t = np.linspace(0, r["time_s"], len(h))  # iterations at their mean cost in time
            curves.append(np.interp(t_grid, t, np.log10(h), right=np.log10(h[-1])))
        c = np.asarray(curves)
        ax.plot(t_grid, c.mean(0), color, label=solver.upper())
        ax.fill_between(t_grid, c.mean(0) - c.std(0), c.mean(0) + c.std(0), color=color, alpha=0.2)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("log10 cost (dimensionless)")
    ax.set_title("(b) planning convergence, mean ± std over goals")
    ax.legend()
    ax = axes[2]
    ax2 = ax.twinx()  # one quantity per axis: solve time (left), derivative evaluations (right)
    for i, (key, a) in enumerate((("time_s", ax), ("n_j", ax2))):
        for j, solver in enumerate(("ilqr", "alspg")):
            st = results["mpc_summary"][solver][key]
            a.bar(i * 3 + j, st["mean"], yerr=st["std"], color="rb"[j], label=solver.upper() if i == 0 else None)
    ax.set_xticks([0.5, 3.5])
    ax.set_xticklabels(["total solve time", "derivative evaluations n_j"])
    ax.set_ylabel("total solve time per MPC run (s)")
    ax2.set_ylabel("n_j per MPC run (count)")
    ax.set_yscale("log")
    ax2.set_yscale("log")
    ax.set_title("MPC (Table 3.2)")
    ax.legend()
    fig.tight_layout()
    return fig


@single_threaded
def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--goals", type=int, default=None, help="number of goals (default 10, quick 2)")
    parser.add_argument("--plan-horizon", type=int, default=None, help="planning horizon (default 60)")
    parser.add_argument("--mpc-iters", type=int, default=5, help="iteration cap per MPC solve")
    args = parser.parse_args(argv)
    n_goals = args.goals or (2 if args.quick else 10)
    T_plan = args.plan_horizon or (15 if args.quick else 60)
    horizon = 10 if args.quick else 60
    max_steps = 4 if args.quick else 120
    plan_iters = 5 if args.quick else 3000
    mpc_iters = 1 if args.quick else args.mpc_iters
    goals = make_goals(n_goals, args.seed)
    results: dict = {"planning": {}, "mpc": {}, "mpc_summary": {}, "planning_summary": {}}
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        tqdm = None
    for solver in ("ilqr", "alspg"):  # warm-up (torch.func tracing caches), not timed
        plan(solver, PushTask(goals[0]), 3, 1)
    for solver in ("ilqr", "alspg"):
        it = range(n_goals)
        it = tqdm(it, desc=f"{solver} plan+MPC", disable=args.quick) if tqdm else it
        results["planning"][solver], results["mpc"][solver] = [], []
        for i in it:
            task = PushTask(goals[i])
            results["planning"][solver].append(plan(solver, task, T_plan, plan_iters))
            results["mpc"][solver].append(run_mpc(solver, task, horizon, max_steps, mpc_iters))
        for key in ("time_s", "n_f", "n_j", "n_f_steps"):
            results["planning_summary"].setdefault(solver, {})[key] = _stats(
                [r[key] for r in results["planning"][solver]]
            )
            results["mpc_summary"].setdefault(solver, {})[key] = _stats([r[key] for r in results["mpc"][solver]])
        results["mpc_summary"][solver]["reached"] = sum(r["reached"] for r in results["mpc"][solver])
        results["planning_summary"][solver]["final_cost"] = _stats([r["cost"] for r in results["planning"][solver]])
    ms = results["mpc_summary"]
    results["mpc_time_ratio_ilqr_over_alspg"] = ms["ilqr"]["time_s"]["mean"] / ms["alspg"]["time_s"]["mean"]
    results["config"] = {
        "goals": goals.numpy().tolist(),
        "plan_horizon": T_plan,
        "mpc_horizon": horizon,
        "mpc_max_steps": max_steps,
        "mpc_iters_per_step": mpc_iters,
        "dt": 0.02,
        "quick": args.quick,
    }
    results["thesis"] = THESIS
    fig = _plot(goals, results, PusherSliderParams())
    save_results(args.out, NAME, results, fig)
    return results


if __name__ == "__main__":
    main()
