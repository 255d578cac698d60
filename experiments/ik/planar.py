"""Projection view of inverse kinematics on a 3-DoF planar arm (Section 3.2.2, Fig. 3.1, Eq. 3.14).

For each of the four target sets of Fig. 3.1 — (a) a point x_d, (b) a line aᵀx + b = 0,
(c) an annulus r_i ≤ ‖x − x_d‖ ≤ r_o, (d) a rectangle |x − x_d| ≤ w (infinity norm) — the arm solves

    min_{q ∈ C_q} ‖q − q_k‖²  s.t.  f(q) ∈ C_x     (Eq. 3.14, f the end-effector position),

with C_q the joint limits (a projection domain) and C_x the target set (a projection constraint),
by ALSPG (Algorithm 3). As in the thesis's interactive demo, ALSPG is iterated as a reactive
controller: at every control step the target set moves (its centre travels on a circle) and ALSPG
is warm-started at the current configuration q_k with a small iteration budget; its output is the
next configuration. Reported per task: constraint violation of the end effector over the run,
solve time, n_f and n_j per control step.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
import torch

from anticipatory.control.projections import AffineSlab, Bounds, BoxInside, Projection, QuadricShell, ZeroSet
from anticipatory.control.spg import Constraint, alspg
from anticipatory.experiments.common import experiment_parser, save_results, single_threaded, use_agg
from anticipatory.experiments.ik.planar_arm import end_effector, forward_kinematics

__all__ = ["TASKS", "target_set", "reactive_ik", "main"]

NAME = "ik_planar"
D = torch.float64
TASKS = ("point", "hyperplane", "annulus", "rectangle")
JOINT_LIMITS = (-0.9 * math.pi, 0.9 * math.pi)


def target_set(task: str, center: torch.Tensor) -> tuple[Projection, torch.Tensor]:
    """The set C_x of Fig. 3.1 for ``task`` around ``center (2,)`` and the offset to subtract from f(q).

    Returns ``(set, offset)``: the constraint is ``f(q) − offset ∈ set``.
    """
    if task == "point":  # (a) f(q) = x_d
        return ZeroSet(), center
    if task == "hyperplane":  # (b) aᵀ f(q) + b = 0, a line through the moving centre
        a = torch.tensor([1.0, 1.0], dtype=D) / math.sqrt(2)
        b = -float(a @ center)
        return AffineSlab(a, -b, -b), torch.zeros(2, dtype=D)
    if task == "annulus":  # (c) r_i ≤ ‖f(q) − x_d‖ ≤ r_o
        return QuadricShell.annulus(0.4, 0.7, center), torch.zeros(2, dtype=D)
    if task == "rectangle":  # (d) ‖f(q) − x_d‖_∞ (per axis w) ≤ 1
        return BoxInside(torch.tensor([0.6, 0.3], dtype=D), center), torch.zeros(2, dtype=D)
    raise ValueError(f"task must be one of {list(TASKS)}, got {task!r}")


PERIOD = 200  # control steps per revolution of the target centre


def _center(k: int) -> torch.Tensor:
    t = 2 * math.pi * k / PERIOD
    return torch.tensor([2.5 + 1.0 * math.cos(t), 1.5 + 1.0 * math.sin(t)], dtype=D)


def reactive_ik(task: str, steps: int, q_init: torch.Tensor, max_outer: int = 5, max_inner: int = 50) -> dict:
    """Run the reactive ALSPG controller for ``steps`` control steps; ``q_init (3,)``."""
    domain = Bounds(*JOINT_LIMITS)
    q = q_init.clone()[None]  # (1, 3)
    qs, viol, times, n_f, n_j = [q[0].clone()], [], [], [], []
    for k in range(steps):
        cset, off = target_set(task, _center(k))
        qk = q.clone()

        def cost(z: torch.Tensor, qk=qk) -> torch.Tensor:
            return ((z - qk) ** 2).sum(-1)

        cons = [Constraint(lambda z, off=off: end_effector(z) - off, cset, task)]
        t0 = time.perf_counter()
        res = alspg(cost, q, cons, domain, max_outer=max_outer, max_inner=max_inner, eps=1e-6, eps_con=1e-4)
        times.append(time.perf_counter() - t0)
        q = res.x
        p = end_effector(q) - off
        viol.append(float((p - cset.project(p)).norm()))
        n_f.append(int(res.n_f[0]))
        n_j.append(int(res.n_j[0]))
        qs.append(q[0].clone())
    return {"q": torch.stack(qs), "violation": viol, "time_ms": [1e3 * t for t in times], "n_f": n_f, "n_j": n_j}


def _draw_set(ax, task: str, center: np.ndarray) -> None:
    import matplotlib.patches as mp

    if task == "point":
        ax.plot(*center, "r*", ms=12, label="target set")
    elif task == "hyperplane":
        s = np.linspace(-3, 3, 2)
        d = np.array([1.0, -1.0]) / math.sqrt(2)
        ax.plot(center[0] + s * d[0], center[1] + s * d[1], "r-", label="target set")
    elif task == "annulus":
        ax.add_patch(mp.Circle(center, 0.7, color="r", alpha=0.2, label="target set"))
        ax.add_patch(mp.Circle(center, 0.4, color="w"))
    else:
        ax.add_patch(mp.Rectangle(center - [0.6, 0.3], 1.2, 0.6, color="r", alpha=0.2, label="target set"))


@single_threaded
def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200, help="control steps per task")
    args = parser.parse_args(argv)
    steps = 12 if args.quick else args.steps
    q_init = torch.tensor([0.3, 0.6, 0.4], dtype=D)
    runs = {task: reactive_ik(task, steps, q_init) for task in TASKS}
    summary = {}
    for task, r in runs.items():
        v = np.asarray(r["violation"])
        late = v[len(v) // 2 :]
        summary[task] = {
            "final_violation": float(v[-1]),
            "max_violation_second_half": float(late.max()),
            "fraction_satisfied_1e-3": float((v <= 1e-3).mean()),
            "time_ms_per_step": {"mean": float(np.mean(r["time_ms"])), "std": float(np.std(r["time_ms"]))},
            "n_f_per_step": float(np.mean(r["n_f"])),
            "n_j_per_step": float(np.mean(r["n_j"])),
        }
    metrics = {"quick": args.quick, "steps": steps, "summary": summary,
               "violation": {t: r["violation"] for t, r in runs.items()}}  # fmt: skip

    use_agg()
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 5, figsize=(17, 3.4))
    for ax, task in zip(axes, TASKS):
        r = runs[task]
        center = _center(steps - 1).numpy()
        _draw_set(ax, task, center)
        pts = forward_kinematics(r["q"]).numpy()  # (steps + 1, 4, 2)
        ee = pts[:, -1]
        ax.plot(ee[:, 0], ee[:, 1], "-", color="0.7", lw=0.8, label="end-effector path")
        ax.plot(pts[-1, :, 0], pts[-1, :, 1], "o-", color="C0", lw=3, label="final arm")
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.legend(fontsize=6, loc="upper right")
        ax.set_xlim(-1, 5.5)
        ax.set_ylim(-1.5, 4.5)
        ax.set_aspect("equal")
        ax.set_title(f"({'abcd'[TASKS.index(task)]}) {task}")
    for task in TASKS:
        axes[4].semilogy(np.maximum(runs[task]["violation"], 1e-12), label=task)
    axes[4].set_xlabel("control step")
    axes[4].set_ylabel("‖f(q) − Π(f(q))‖ (m)")
    axes[4].set_title("constraint violation")
    axes[4].legend(fontsize=7)
    save_results(args.out, NAME, metrics, fig)
    return metrics


if __name__ == "__main__":
    main()
