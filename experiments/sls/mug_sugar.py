"""Mug-and-sugar task with a memory feedback controller: eSLS vs MPC-LQT (thesis Section 4.4.1, Fig. 4.2).

A 3D double integrator (end-effector position and velocity, acceleration control, ``dt = 0.01``,
``T = 100``) holds a mug that must be placed inside a disk on the table at ``t = 20`` (low x-y
precision, high z and velocity precision: ``Q20 = diag(1e3, 1e3, 1e5, 1e5, 1e5, 1e5)``), picks the
sugar cube at ``t = 70`` (``Q70 = 1e5 I``) and drops it above the mug at ``t = 100``. The last
requirement is a *time correlation* (4.13) between ``x_20`` and ``x_100`` with
``Q_{20,100} = diag(1e5 I_3, 0_3)`` and offset ``c = (0, 0, h_drop, 0, 0, 0)`` (the thesis writes
``x_20 - x_100``; the drop height ``h_drop`` only puts the goal *above* the mug and does not change
the comparison). Control cost ``0.01 ||u||^2`` (the thesis prints ``0.01||u||``; we read it as the
squared norm of every other term).

Controllers (all scored with the same full cost):

* eSLS (Algorithm 4): one controller ``u = K x + k`` with memory over the whole horizon.
* MPC-LQT, the thesis's baseline (headline): "an LQT controller solved by dynamic programming
  [that has] no information about the previous states and neither about the off-diagonal
  elements in the precision matrices [...] recompute[d] after the mug is placed on the table [...]
  only once". Before ``t = 20`` it therefore knows the two viapoints (disk at ``t = 20``, sugar at
  ``t = 70``), not the correlation (which is an off-diagonal term: its goal ``x_20 + c`` does not
  exist yet); at ``t = 20`` it is recomputed from the measured state with the goal ``x_20 + c``,
  which is the exact remaining cost from then on.
* MPC-LQT (strawman, labelled extra): before ``t = 20`` the LQT gets the *block-diagonal part* of
  the eSLS precision, i.e. also the diagonal blocks ``Q_c`` of the correlation at ``t = 20`` and
  ``t = 100`` with their centres ``-c`` and ``c``; these pull the mug towards the frame origin
  (the robot base) and are not information the thesis's baseline is said to have.
* eSLS without memory (ablation): ``u_t = K_tt (x_t - d_x,t) + d_u,t``, i.e. the memory blocks
  ``K_ts`` (``s < t``) removed *and* the feedforward they induce: with the full ``K``,
  ``k = d_u - K d_x``; with the block diagonal ``K_nm`` the consistent feedforward is
  ``d_u - K_nm d_x``, so that both controllers give the same unperturbed plan and differ only in
  how they react to perturbations.

Protocol: the thesis's 10 random initial end-effector positions (at rest, above the table); the
memory is shown by pushing the arm during the placing phase (a velocity change at ``t = 10``).

Thesis: cost 474.3 ± 204.3 (eSLS) vs 1004.7 ± 464.2 (MPC-LQT).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from anticipatory.control.dynamics import double_integrator
from anticipatory.control.lqt import riccati_lqt
from anticipatory.control.sls import Correlation, Viapoint, build_precision, esls
from anticipatory.experiments.common import experiment_parser, save_results, single_threaded, use_agg

__all__ = ["main", "MugSugarTask", "total_cost", "cost_terms", "run_esls", "run_mpc_lqt"]

D = torch.float64
NAME = "sls_mug_sugar"


class MugSugarTask:
    """Cost terms of Section 4.4.1 on the stacked trajectory ``x_0..x_T`` (``N = T + 1``)."""

    def __init__(self, T: int = 100, dt: float = 0.01, drop_height: float = 0.1) -> None:
        self.T, self.N, self.dt = T, T + 1, dt
        self.nx, self.nu = 6, 3
        self.t_mug, self.t_sugar = 20 * T // 100, 70 * T // 100
        self.A, self.B = double_integrator(3, dt)
        self.c_d = torch.tensor([0.5, 0.0, 0.0], dtype=D)  # centre of the disk (on the table, z = 0)
        self.c_s = torch.tensor([0.25, 0.4, 0.0], dtype=D)  # sugar cube
        self.Q20 = torch.diag(torch.tensor([1e3, 1e3, 1e5, 1e5, 1e5, 1e5], dtype=D))
        self.Q70 = 1e5 * torch.eye(6, dtype=D)
        self.Qc = torch.diag(torch.tensor([1e5] * 3 + [0.0] * 3, dtype=D))
        self.c = torch.tensor([0.0, 0.0, drop_height, 0.0, 0.0, 0.0], dtype=D)
        self.r = 0.01
        z3 = torch.zeros(3, dtype=D)
        self.terms = [
            Viapoint(self.t_mug, torch.cat([self.c_d, z3]), self.Q20),
            Viapoint(self.t_sugar, torch.cat([self.c_s, z3]), self.Q70),
            Correlation(self.t_mug, self.T, self.Qc, c=self.c),  # x_100 ~ x_20 + c, Eq. (4.13)
        ]
        self.Q, self.q = build_precision(self.N, self.nx, self.terms)
        self.R = self.r * torch.eye(self.N * self.nu, dtype=D)


def cost_terms(task: MugSugarTask, x: torch.Tensor, u: torch.Tensor) -> dict[str, float]:
    """The four terms of the Section 4.4.1 cost for ``x`` ``(N, 6)`` and ``u`` ``(N, 3)`` (``u_0..u_{T-1}``)."""
    z3 = torch.zeros(3, dtype=D)
    e20 = x[task.t_mug] - torch.cat([task.c_d, z3])
    e70 = x[task.t_sugar] - torch.cat([task.c_s, z3])
    ec = x[task.t_mug] + task.c - x[task.T]
    uu = u[: task.T]
    return {
        "mug_placement": float(e20 @ task.Q20 @ e20),
        "sugar_pick": float(e70 @ task.Q70 @ e70),
        "drop_on_mug": float(ec @ task.Qc @ ec),
        "control": float(task.r * (uu * uu).sum()),
    }


def total_cost(task: MugSugarTask, x: torch.Tensor, u: torch.Tensor) -> float:
    """Full task cost of Section 4.4.1 (the sum of :func:`cost_terms`)."""
    return sum(cost_terms(task, x, u).values())


def _step(task, x, u, w=None):
    xn = task.A @ x + task.B @ u
    return xn if w is None else xn + w


def run_esls(task: MugSugarTask, ctrl, x0: torch.Tensor, w: torch.Tensor | None = None, memory: bool = True):
    """Closed loop of eSLS from ``x0`` ``(6,)`` with disturbances ``w`` ``(T, 6)``; returns ``x, u`` ``(N, .)``.

    ``memory=True``: ``u_t = sum_{s<=t} K_ts x_s + k_t``. ``memory=False``: the consistent ablation
    ``u_t = û_t + K_tt (x_t - x̂_t)`` around the eSLS plan from this ``x0``
    (``x̂ = Φx[:, 0] x0 + d_x``, ``û = Φu[:, 0] x0 + d_u``): the memory gains ``K_ts`` (``s < t``) are
    removed and the feedforward they induce on the plan, ``sum_{s<t} K_ts x̂_s``, is kept, so both
    controllers give the same unperturbed trajectory and differ only in how they react to
    perturbations (a push that moves the mug is not remembered).
    """
    nx, nu, N = task.nx, task.nu, task.N
    xs, us = [x0], []
    if not memory:
        Kb = ctrl.K_blocks()
        x_hat = (ctrl.Phi_x[:, :nx] @ x0 + ctrl.d_x).reshape(N, nx)
        u_hat = (ctrl.Phi_u[:, :nx] @ x0 + ctrl.d_u).reshape(N, nu)
    for t in range(N):
        if memory:
            u = ctrl.K[t * nu : (t + 1) * nu, : (t + 1) * nx] @ torch.cat(xs) + ctrl.k[t * nu : (t + 1) * nu]
        else:
            u = u_hat[t] + Kb[t, t] @ (xs[-1] - x_hat[t])
        us.append(u)
        if t < N - 1:
            xs.append(_step(task, xs[-1], u, None if w is None else w[t]))
    return torch.stack(xs), torch.stack(us)


def _lqt_blocks(task: MugSugarTask, t_start: int, goal: torch.Tensor | None, block_diagonal: bool):
    """Riccati LQT for ``x_{t_start+1}..x_T`` (dynamic programming: block-diagonal costs only).

    ``goal=None`` (before the mug is placed): the two viapoints (the thesis's baseline); with
    ``block_diagonal=True`` (the strawman) also the correlation's diagonal blocks ``Q_c`` at
    ``t = 20`` and ``t = 100`` with their linear terms, i.e. the block-diagonal part of the eSLS
    ``(Q, q)``. ``goal`` given (recomputation at ``t = 20``): the viapoints ahead and the goal
    ``x_20 + c`` with ``Q_c``, the exact remaining cost once ``x_20`` is known.
    """
    n = task.T - t_start
    nx = task.nx
    Qb = torch.zeros(n, nx, nx, dtype=D)
    qb = torch.zeros(n, nx, dtype=D)
    if goal is None and block_diagonal:
        for j in range(n):
            s = slice((t_start + 1 + j) * nx, (t_start + 2 + j) * nx)
            Qb[j] = task.Q[s, s]
            qb[j] = task.q[s]
    else:
        z3 = torch.zeros(3, dtype=D)
        for t, tgt, Qt in (
            (task.t_mug, torch.cat([task.c_d, z3]), task.Q20),
            (task.t_sugar, torch.cat([task.c_s, z3]), task.Q70),
        ):
            if t > t_start:
                Qb[t - t_start - 1] += Qt
                qb[t - t_start - 1] += Qt @ tgt
        if goal is not None:
            Qb[-1] += task.Qc
            qb[-1] += task.Qc @ goal
    # riccati_lqt takes references x_d; a (possibly singular) block with linear term q_t = Q_t x_d,t:
    # any x_d,t with Q_t x_d,t = q_t gives the same policy; the least-squares one is used.
    xd = torch.linalg.lstsq(Qb, qb.unsqueeze(-1), driver="gelsd").solution.squeeze(-1)
    Rb = task.r * torch.eye(3, dtype=D).expand(n, 3, 3)
    return riccati_lqt(task.A, task.B, Qb, Rb, xd, horizon=n)


def run_mpc_lqt(task: MugSugarTask, x0: torch.Tensor, w: torch.Tensor | None = None, block_diagonal: bool = False):
    """MPC-LQT: LQT by dynamic programming, recomputed once at ``t_mug`` with the goal ``x_mug + c``.

    ``block_diagonal=False`` is the thesis's baseline (viapoints before ``t_mug``), ``True`` the strawman.
    """
    pol = _lqt_blocks(task, 0, None, block_diagonal)
    xs, us = [x0], []
    offset = 0
    for t in range(task.T):
        if t == task.t_mug:  # the mug has been placed: its location is now known
            pol = _lqt_blocks(task, t, xs[task.t_mug] + task.c, block_diagonal)
            offset = t
        u = pol.K[t - offset] @ xs[-1] + pol.k[t - offset]
        us.append(u)
        xs.append(_step(task, xs[-1], u, None if w is None else w[t]))
    us.append(torch.zeros(3, dtype=D))
    return torch.stack(xs), torch.stack(us)


def _drop_error(task, x):
    return float((x[task.T, :3] - (x[task.t_mug, :3] + task.c[:3])).norm())


def _initial_states(n: int, seed: int) -> torch.Tensor:
    """``n`` random initial end-effector positions above the table, at rest: ``(n, 6)``."""
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([0.1, -0.3, 0.2], dtype=D)
    hi = torch.tensor([0.4, 0.3, 0.5], dtype=D)
    p0 = lo + (hi - lo) * torch.rand(n, 3, generator=g, dtype=D)
    return torch.cat([p0, torch.zeros(n, 3, dtype=D)], dim=-1)


def _mean_std(a: np.ndarray) -> list[float]:
    """``[mean, sample std (ddof=1)]`` (the thesis does not say which std; ddof=1 is the usual one)."""
    return [float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0]


@single_threaded
def main(argv=None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--n-init", type=int, default=10, help="number of random initial positions (thesis: 10)")
    parser.add_argument("--n-large", type=int, default=200, help="size of a second, larger sample (0: skip)")
    args = parser.parse_args(argv)
    n_init = 3 if args.quick else args.n_init
    n_large = 0 if args.quick else args.n_large
    task = MugSugarTask()
    X0 = _initial_states(n_init, args.seed)

    ctrl = esls(task.A, task.B, task.Q, task.R, q=task.q, horizon=task.N)  # one controller for all x0
    names = ("esls", "mpc_lqt", "mpc_lqt_strawman")
    runs = {k: {"costs": [], "terms": [], "mug_xy": [], "drop_error": [], "traj": []} for k in names}
    for i in range(n_init):
        for k, (x, u) in {
            "esls": run_esls(task, ctrl, X0[i]),
            "mpc_lqt": run_mpc_lqt(task, X0[i]),
            "mpc_lqt_strawman": run_mpc_lqt(task, X0[i], block_diagonal=True),
        }.items():
            runs[k]["costs"].append(total_cost(task, x, u))
            runs[k]["terms"].append(cost_terms(task, x, u))
            runs[k]["mug_xy"].append(x[task.t_mug, :2].tolist())
            runs[k]["drop_error"].append(_drop_error(task, x))
            runs[k]["traj"].append(x)
    ce, cm, cs = (np.array(runs[k]["costs"]) for k in names)

    # memory under perturbation: a push (velocity change) during the placing phase
    pushes = [torch.tensor([0.0, 1.5, 0.0], dtype=D), torch.tensor([0.0, -1.5, 0.0], dtype=D),
              torch.tensor([1.5, 0.0, 0.0], dtype=D)]  # fmt: skip
    memory, traj_push = [], []
    for push in pushes[: (2 if args.quick else 3)]:
        w = torch.zeros(task.T, 6, dtype=D)
        w[10, 3:] = push  # at t = 10 the arm is pushed
        xe, ue = run_esls(task, ctrl, X0[0], w)
        xn, un = run_esls(task, ctrl, X0[0], w, memory=False)
        xm, um = run_mpc_lqt(task, X0[0], w)
        memory.append({
            "push": push.tolist(),
            "mug_xy": xe[task.t_mug, :2].tolist(),
            "drop_xy_memory": xe[task.T, :2].tolist(),
            "drop_error_memory": _drop_error(task, xe),
            "cost_memory": total_cost(task, xe, ue),
            "drop_xy_no_memory": xn[task.T, :2].tolist(),
            "drop_error_no_memory": _drop_error(task, xn),
            "cost_no_memory": total_cost(task, xn, un),
            "drop_error_mpc_lqt": _drop_error(task, xm),
            "cost_mpc_lqt": total_cost(task, xm, um),
        })  # fmt: skip
        traj_push.append((xe, xn))
    # unperturbed, the consistent no-memory ablation reproduces the eSLS plan (same d_x, d_u)
    xe0, _ = run_esls(task, ctrl, X0[0])
    xn0, _ = run_esls(task, ctrl, X0[0], memory=False)
    Kb = ctrl.K_blocks()
    max_k_mem = max(float(Kb[t, task.t_mug].abs().max()) for t in range(task.t_mug + 1, task.T))

    metrics = {
        "n_init": n_init,
        "protocol": "thesis: 10 random initial end-effector positions, one eSLS controller, same full cost",
        "std": "sample std (ddof=1)",
        "cost_esls": _mean_std(ce),
        "cost_mpc_lqt": _mean_std(cm),
        "cost_mpc_lqt_strawman": _mean_std(cs),
        "cost_esls_mean": float(ce.mean()),
        "cost_mpc_lqt_mean": float(cm.mean()),
        "cost_ratio_mpc_over_esls": float(cm.mean() / ce.mean()),
        "cost_ratio_strawman_over_esls": float(cs.mean() / ce.mean()),
        "relative_gain_esls_vs_mpc_lqt": float(1.0 - ce.mean() / cm.mean()),
        "esls_better_fraction": float((ce <= cm * (1 + 1e-12)).mean()),
        "esls_better_than_strawman_fraction": float((ce <= cs * (1 + 1e-12)).mean()),
        "cost_terms_mean": {
            k: {t: float(np.mean([d[t] for d in runs[k]["terms"]])) for t in runs[k]["terms"][0]} for k in names
        },  # fmt: skip
        "mug_to_disk_centre_mean": {
            k: float(np.mean([math.dist(m, task.c_d[:2].tolist()) for m in runs[k]["mug_xy"]])) for k in names
        },
        "mug_shift_esls_vs_mpc_lqt_mean": float(
            np.mean([math.dist(a, b) for a, b in zip(runs["esls"]["mug_xy"], runs["mpc_lqt"]["mug_xy"])])
        ),
        **{f"costs_{k}": runs[k]["costs"] for k in names},
        **{f"mug_xy_{k}": runs[k]["mug_xy"] for k in names},
        **{f"drop_error_{k}": runs[k]["drop_error"] for k in names},
        "memory_under_push": memory,
        "no_memory_unperturbed_max_deviation": float((xe0 - xn0).abs().max()),
        "memory_gain_K_t_20_absmax": max_k_mem,
        "thesis": {"cost_esls": [474.3, 204.3], "cost_mpc_lqt": [1004.7, 464.2], "ratio": 1004.7 / 474.3},
    }
    if n_large:
        XL = _initial_states(n_large, args.seed + 1)
        cel = np.array([total_cost(task, *run_esls(task, ctrl, x0)) for x0 in XL])
        cml = np.array([total_cost(task, *run_mpc_lqt(task, x0)) for x0 in XL])
        metrics["large_sample"] = {
            "n": n_large,
            "cost_esls": _mean_std(cel),
            "cost_mpc_lqt": _mean_std(cml),
            "cost_ratio_mpc_over_esls": float(cml.mean() / cel.mean()),
            "paired_relative_gain_mean": float(np.mean(1.0 - cel / cml)),
        }

    save_results(args.out, NAME, metrics, _figure(task, runs, traj_push, ce, cm, cs))
    return metrics


def _figure(task, runs, traj_push, ce, cm, cs):
    use_agg()
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle

    fig, axs = plt.subplots(1, 3, figsize=(16, 5.2))
    cd = task.c_d[:2].tolist()
    # the disk is a soft target (x-y precision 1e3): drawn as iso-cost circles of 1e3 ||p - c_d||^2
    radii = [(10.0, math.sqrt(10.0 / 1e3)), (50.0, math.sqrt(50.0 / 1e3))]
    for ax in axs:
        for j, (_val, rad) in enumerate(radii):
            ax.add_patch(Circle(cd, rad, color="saddlebrown", alpha=0.25 - 0.1 * j, lw=0))
        ax.plot(*task.c_s[:2].tolist(), "s", color="gray", mec="k", ms=9)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal")
    geom = [
        Line2D([], [], color="saddlebrown", alpha=0.5, lw=8, label="disk: placement cost ≤ 10 / ≤ 50"),
        Line2D([], [], marker="s", color="gray", mec="k", ls="", ms=8, label="sugar cube"),
        Line2D([], [], marker="o", color="r", ls="", label="start x0"),
        Line2D([], [], marker="o", color="k", mfc="w", ls="", label="mug placed (t = 20)"),
        Line2D([], [], marker="x", color="k", ls="", ms=9, label="sugar dropped (t = 100)"),
    ]
    for i in range(min(2, len(runs["esls"]["traj"]))):
        x = runs["esls"]["traj"][i].numpy()
        axs[0].plot(x[:, 0], x[:, 1], color=f"C{i}")
        axs[0].plot(x[0, 0], x[0, 1], "ro")
        axs[0].plot(x[task.t_mug, 0], x[task.t_mug, 1], "o", color=f"C{i}", mfc="w", mew=2)
        axs[0].plot(x[task.T, 0], x[task.T, 1], "x", color=f"C{i}", ms=9)
    axs[0].legend(handles=[Line2D([], [], color="C0", label="eSLS from x0 #0"),
                           Line2D([], [], color="C1", label="eSLS from x0 #1"), *geom], fontsize=7)  # fmt: skip
    axs[0].set_title("(a) eSLS from two initial positions")
    cols = {"esls": "k", "mpc_lqt": "b", "mpc_lqt_strawman": "m"}
    labs = {"esls": "eSLS", "mpc_lqt": "MPC-LQT (thesis baseline)", "mpc_lqt_strawman": "MPC-LQT strawman"}
    hand = []
    for k, c in zip(cols, (ce, cm, cs)):
        x = runs[k]["traj"][0].numpy()
        axs[1].plot(x[:, 0], x[:, 1], color=cols[k], ls="--" if k == "mpc_lqt_strawman" else "-")
        axs[1].plot(x[0, 0], x[0, 1], "ro")
        axs[1].plot(x[task.t_mug, 0], x[task.t_mug, 1], "o", color=cols[k], mfc="w", mew=2)
        axs[1].plot(x[task.T, 0], x[task.T, 1], "x", color=cols[k], ms=9)
        hand.append(Line2D([], [], color=cols[k], ls="--" if k == "mpc_lqt_strawman" else "-",
                           label=f"{labs[k]}: {c.mean():.1f} ± {c.std(ddof=1) if c.size > 1 else 0:.1f}"))  # fmt: skip
    axs[1].legend(handles=hand + geom, fontsize=7)
    axs[1].set_title(f"(b) one start; cost mean ± std over {ce.size} starts")
    hand = []
    for j, (xe, xn) in enumerate(traj_push):
        xe, xn = xe.numpy(), xn.numpy()
        axs[2].plot(xe[:, 0], xe[:, 1], color=f"C{j}")
        axs[2].plot(xn[:, 0], xn[:, 1], "--", color=f"C{j}", alpha=0.7)
        axs[2].plot(xe[task.t_mug, 0], xe[task.t_mug, 1], "o", color=f"C{j}", mfc="w", mew=2)
        axs[2].plot(xe[task.T, 0], xe[task.T, 1], "x", color=f"C{j}", ms=10)
        axs[2].plot(xn[task.T, 0], xn[task.T, 1], "+", color=f"C{j}", ms=12, mew=2)
        hand.append(Line2D([], [], color=f"C{j}", label=f"push {j}: memory (solid) / no memory (dashed)"))
    hand.append(Line2D([], [], marker="+", color="k", ls="", ms=10, mew=2, label="drop without memory"))
    axs[2].legend(handles=hand + geom, fontsize=7)
    axs[2].set_title("(c) push at t = 10: drop (x) follows mug (o) with memory")
    fig.suptitle("Section 4.4.1 / Fig. 4.2: eSLS with memory vs MPC-LQT (end-effector x-y, table seen from above)")
    return fig


if __name__ == "__main__":
    main()
