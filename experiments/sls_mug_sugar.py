"""Mug-and-sugar task with a memory feedback controller: eSLS vs MPC-LQT (thesis Section 4.4.1, Fig. 4.2).

A 3D double integrator (end-effector position and velocity, acceleration control, ``dt = 0.01``,
``T = 100``) holds a mug that must be placed inside a disk on the table at ``t = 20`` (low x-y
precision, high z and velocity precision: ``Q20 = diag(1e3, 1e3, 1e5, 1e5, 1e5, 1e5)``), picks the
sugar cube at ``t = 70`` (``Q70 = 1e5 I``) and drops it above the mug at ``t = 100``. The last
requirement is a *time correlation* (4.13) between ``x_20`` and ``x_100`` with
``Q_{20,100} = diag(1e5 I_3, 0_3)`` and offset ``c = (0, 0, h_drop, 0, 0, 0)`` (the thesis writes
``x_20 - x_100``; the drop height ``h_drop`` only puts the goal *above* the mug and does not change
the comparison). Control cost ``0.01 ||u||^2``.

* eSLS (Algorithm 4): one controller ``u = K x + k`` with memory over the whole horizon.
* MPC-LQT (baseline of the thesis): an LQT controller by dynamic programming (Riccati), which can
  use neither the history nor the off-diagonal precision blocks, recomputed once at ``t = 20`` with
  the goal ``x_20 + c`` now known (from then on its cost is the exact remaining cost). Before
  ``t = 20`` it optimises the *block-diagonal part* of the eSLS cost (the thesis: it "has no
  information [...] about the off-diagonal elements in the precision matrices"), whose correlation
  blocks pull ``x_20`` towards the frame origin (robot base). A second, weaker-handicap variant
  ("viapoints") drops the correlation entirely before ``t = 20``; it is reported as well.

Both are executed from 10 initial positions and scored with the same full cost. The memory is shown
by pushing the arm during the placing phase: eSLS drops the sugar where the mug actually landed;
the same controller with its memory terms removed (only the block diagonal of ``K``) does not.

Thesis: cost 474.3 ± 204.3 (eSLS) vs 1004.7 ± 464.2 (MPC-LQT).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from control.dynamics import double_integrator
from control.lqt import riccati_lqt
from control.sls import Correlation, Viapoint, build_precision, esls
from experiments.common import experiment_parser, save_results, use_agg

__all__ = ["main", "MugSugarTask", "total_cost"]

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


def total_cost(task: MugSugarTask, x: torch.Tensor, u: torch.Tensor) -> float:
    """Full task cost of Section 4.4.1 for ``x`` ``(N, 6)`` and ``u`` ``(N, 3)`` (controls ``u_0..u_{T-1}``)."""
    z3 = torch.zeros(3, dtype=D)
    e20 = x[task.t_mug] - torch.cat([task.c_d, z3])
    e70 = x[task.t_sugar] - torch.cat([task.c_s, z3])
    ec = x[task.t_mug] + task.c - x[task.T]
    uu = u[: task.T]
    return float(e20 @ task.Q20 @ e20 + e70 @ task.Q70 @ e70 + ec @ task.Qc @ ec + task.r * (uu * uu).sum())


def _step(task, x, u, w=None):
    xn = task.A @ x + task.B @ u
    return xn if w is None else xn + w


def run_esls(task: MugSugarTask, ctrl, x0: torch.Tensor, w: torch.Tensor | None = None, memory: bool = True):
    """Closed loop of ``u_t = sum_{s<=t} K_ts x_s + k_t``; ``memory=False`` keeps only ``K_tt``."""
    nx, nu, N = task.nx, task.nu, task.N
    K = ctrl.K
    if not memory:
        Kb = ctrl.K_blocks()
        K = torch.zeros_like(K)
        for t in range(N):
            K[t * nu : (t + 1) * nu, t * nx : (t + 1) * nx] = Kb[t, t]
    xs, us = [x0], []
    for t in range(N):
        u = K[t * nu : (t + 1) * nu, : (t + 1) * nx] @ torch.cat(xs) + ctrl.k[t * nu : (t + 1) * nu]
        us.append(u)
        if t < N - 1:
            xs.append(_step(task, xs[-1], u, None if w is None else w[t]))
    return torch.stack(xs), torch.stack(us)


def _lqt_blocks(task: MugSugarTask, t_start: int, goal: torch.Tensor | None, block_diagonal: bool):
    """Riccati LQT for ``x_{t_start+1}..x_T`` (dynamic programming: block-diagonal costs only).

    ``goal=None`` (before the mug is placed): with ``block_diagonal=True`` the LQT gets the
    block-diagonal part of the eSLS cost ``(Q, q)`` — the thesis's baseline, which "has no information
    about the off-diagonal elements in the precision matrices" (the correlation's diagonal blocks
    ``Q_c`` at ``t = 20`` and ``t = 100`` stay, with their centres ``0`` and ``c``); with
    ``block_diagonal=False`` only the two viapoints (the correlation dropped entirely). ``goal``
    given (recomputation at ``t = 20``): the viapoints ahead and the goal ``x_20 + c`` with ``Q_c``,
    which is the exact remaining cost once ``x_20`` is known.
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


def run_mpc_lqt(task: MugSugarTask, x0: torch.Tensor, w: torch.Tensor | None = None, block_diagonal: bool = True):
    """MPC-LQT: LQT by dynamic programming, recomputed once at ``t_mug`` with the goal ``x_mug + c``."""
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


def main(argv=None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--n-init", type=int, default=10, help="number of initial positions")
    args = parser.parse_args(argv)
    n_init = 3 if args.quick else args.n_init
    task = MugSugarTask()
    g = torch.Generator().manual_seed(args.seed)
    # initial positions above the table, at rest
    lo = torch.tensor([0.1, -0.3, 0.2], dtype=D)
    hi = torch.tensor([0.4, 0.3, 0.5], dtype=D)
    p0 = lo + (hi - lo) * torch.rand(n_init, 3, generator=g, dtype=D)
    X0 = torch.cat([p0, torch.zeros(n_init, 3, dtype=D)], dim=-1)

    ctrl = esls(task.A, task.B, task.Q, task.R, q=task.q, horizon=task.N)  # one controller for all x0
    res_e, res_m, res_v, mug_e, mug_m = [], [], [], [], []
    traj_e, traj_m = [], []
    for i in range(n_init):
        xe, ue = run_esls(task, ctrl, X0[i])
        xm, um = run_mpc_lqt(task, X0[i])
        res_e.append(total_cost(task, xe, ue))
        res_m.append(total_cost(task, xm, um))
        xv, uv = run_mpc_lqt(task, X0[i], block_diagonal=False)
        res_v.append(total_cost(task, xv, uv))
        mug_e.append(xe[task.t_mug, :2].tolist())
        mug_m.append(xm[task.t_mug, :2].tolist())
        traj_e.append(xe)
        traj_m.append(xm)
    ce, cm, cv = np.array(res_e), np.array(res_m), np.array(res_v)

    # memory under perturbation: a push (velocity change) during the placing phase
    pushes = [torch.tensor([0.0, 1.5, 0.0], dtype=D), torch.tensor([0.0, -1.5, 0.0], dtype=D),
              torch.tensor([1.5, 0.0, 0.0], dtype=D)]  # fmt: skip
    memory = []
    traj_push = []
    for push in pushes[: (2 if args.quick else 3)]:
        w = torch.zeros(task.T, 6, dtype=D)
        w[10, 3:] = push  # at t = 10 the arm is pushed
        xe, _ = run_esls(task, ctrl, X0[0], w)
        xn, _ = run_esls(task, ctrl, X0[0], w, memory=False)
        memory.append({
            "push": push.tolist(),
            "mug_xy": xe[task.t_mug, :2].tolist(),
            "drop_xy_memory": xe[task.T, :2].tolist(),
            "drop_error_memory": _drop_error(task, xe),
            "drop_xy_no_memory": xn[task.T, :2].tolist(),
            "drop_error_no_memory": _drop_error(task, xn),
        })  # fmt: skip
        traj_push.append((xe, xn))
    # memory terms: feedback from x_20 (the mug location) to the controls after t = 20
    Kb = ctrl.K_blocks()
    max_k_mem = max(float(Kb[t, task.t_mug].abs().max()) for t in range(task.t_mug + 1, task.T))

    metrics = {
        "n_init": n_init,
        "cost_esls_mean": float(ce.mean()),
        "cost_esls_std": float(ce.std()),
        "cost_mpc_lqt_mean": float(cm.mean()),
        "cost_mpc_lqt_std": float(cm.std()),
        "cost_ratio_mpc_over_esls": float(cm.mean() / ce.mean()),
        "esls_better_fraction": float((ce < cm).mean()),
        "cost_mpc_lqt_viapoints_mean": float(cv.mean()),
        "cost_mpc_lqt_viapoints_std": float(cv.std()),
        "cost_ratio_mpc_viapoints_over_esls": float(cv.mean() / ce.mean()),
        "esls_better_than_viapoints_fraction": float((ce <= cv).mean()),
        "costs_esls": ce.tolist(),
        "costs_mpc_lqt": cm.tolist(),
        "mug_xy_esls": mug_e,
        "mug_xy_mpc_lqt": mug_m,
        "drop_error_esls": [_drop_error(task, x) for x in traj_e],
        "drop_error_mpc_lqt": [_drop_error(task, x) for x in traj_m],
        "memory_under_push": memory,
        "memory_gain_K_t_20_absmax": max_k_mem,
        "thesis": {"cost_esls": [474.3, 204.3], "cost_mpc_lqt": [1004.7, 464.2], "ratio": 1004.7 / 474.3},
    }

    use_agg()
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 3, figsize=(15, 4.6))
    th = np.linspace(0, 2 * math.pi, 100)
    rad = 0.1  # the disk is a soft (precision 1e3) target; radius for display only
    for ax in axs:
        ax.plot(float(task.c_d[0]) + rad * np.cos(th), float(task.c_d[1]) + rad * np.sin(th), color="saddlebrown")
        ax.plot(*task.c_s[:2].tolist(), "s", color="gray", ms=9, label="sugar")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal")
    for i in range(min(2, n_init)):
        x = traj_e[i].numpy()
        axs[0].plot(x[:, 0], x[:, 1], label=f"eSLS from x0 #{i}")
        axs[0].plot(x[task.t_mug, 0], x[task.t_mug, 1], "o", color="saddlebrown")
        axs[0].plot(x[0, 0], x[0, 1], "ro")
    axs[0].set_title("(a) eSLS from two initial positions")
    x, y = traj_e[0].numpy(), traj_m[0].numpy()
    axs[1].plot(x[:, 0], x[:, 1], "k", label=f"eSLS, cost {ce[0]:.0f}")
    axs[1].plot(y[:, 0], y[:, 1], "b", label=f"MPC-LQT, cost {cm[0]:.0f}")
    axs[1].plot(x[task.t_mug, 0], x[task.t_mug, 1], "o", color="k")
    axs[1].plot(y[task.t_mug, 0], y[task.t_mug, 1], "o", color="b")
    axs[1].plot(x[0, 0], x[0, 1], "ro")
    axs[1].set_title(f"(b) eSLS vs MPC-LQT: {ce.mean():.0f}±{ce.std():.0f} vs {cm.mean():.0f}±{cm.std():.0f}")
    for j, (xe, xn) in enumerate(traj_push):
        xe, xn = xe.numpy(), xn.numpy()
        axs[2].plot(xe[:, 0], xe[:, 1], color=f"C{j}", label=f"push {j}: memory")
        axs[2].plot(xn[:, 0], xn[:, 1], "--", color=f"C{j}", alpha=0.6, label=f"push {j}: no memory")
        axs[2].plot(xe[task.t_mug, 0], xe[task.t_mug, 1], "o", color=f"C{j}")
        axs[2].plot(xe[task.T, 0], xe[task.T, 1], "x", color=f"C{j}", ms=10)
        axs[2].plot(xn[task.T, 0], xn[task.T, 1], "+", color=f"C{j}", ms=10)
    axs[2].set_title("memory: drop (x) follows the pushed mug (o)")
    for ax in axs:
        ax.legend(fontsize=7)
    fig.suptitle("Section 4.4.1 / Fig. 4.2: eSLS with memory vs MPC-LQT")
    save_results(args.out, NAME, metrics, fig)
    return metrics


if __name__ == "__main__":
    main()
