"""MPC with ALSPG on the Franka Emika Panda: track a moving target with box constraints on the
end-effector position, pushed off course between 20 and 30 s (Section 3.5.4, Fig. 3.7).

Plant: the torque-controlled PyBullet Panda of :mod:`anticipatory.experiments.panda_scene` (240 Hz). Every
``dt_mpc = 0.2`` s (0.1 s in quick mode) an ALSPG direct-shooting problem (Eqs. 3.9–3.10,
:func:`anticipatory.control.shooting.solve_shooting`) is solved from the measured joint state, with a
double-integrator joint model
(:func:`anticipatory.control.dynamics.double_integrator`, control = joint accelerations) over a horizon of
``H = 50`` steps::

    min_u  Σ_t w_p ‖p(q_t) − p*‖² + w_v ‖q̇_t‖² + r ‖u_t‖² + w_q ‖q_t − q_n‖²
    s.t.   p(q_t) ∈ box,  q_min + 0.1 ≤ q_t ≤ q_max − 0.1  ∀t,   |u_t| ≤ 3

with ``p(·)`` the Panda's forward kinematics (:class:`anticipatory.control.robots.panda.Panda`), ``p*`` the target's
current position (its future motion is unknown to the controller, as with a tracked marker) and
the box an axis-aligned :class:`anticipatory.control.projections.BoxInside` handled as a projection. Each solve
is warm-started with the shifted controls and capped at 3 outer × 15 inner iterations (real-time
budget) and the joint accelerations are kept in ``|q̈| ≤ 3 rad/s²`` (the control domain C_u of
(3.10), a projection; without it the re-plans after the push commanded accelerations the compliant
tracking could not follow and the arm went unstable); ``ρ₀ = 10`` instead of Algorithm 3's 0.1
so that the box is enforced within the 3 outer iterations (with ρ₀ = 0.1 the planned end effector
left the box by ~2.4 cm). The joint limits (0.1 rad margin) are a second projection constraint on
the planned states and a small posture cost ``w_q ‖q − q_neutral‖²`` fixes the redundancy: without
them the push drove the arm into its limits, where the plan and the plant parted ways. The first
planned step is tracked by computed torque (Eq. 2.8 inverted) with compliant gains. The target
moves on a circle that leaves the box, so the constraint is active. Between 20 and 30 s an external
force of 10 N sideways and 5 N down on the hand (as ``Jᵀ F``) pushes the robot away (the
thesis's human push).

Logged each MPC step (Fig. 3.7): the objective of the solved problem, the squared constraint value
``‖p − Π_box(p)‖²`` of the measured end effector, the tracking error and the solve time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
import torch

from anticipatory.control.dynamics import double_integrator
from anticipatory.control.projections import Bounds, BoxInside
from anticipatory.control.shooting import TrajectoryConstraint, linear_dynamics, solve_shooting
from anticipatory.experiments.common import experiment_parser, save_results, single_threaded, use_agg
from anticipatory.experiments.panda_scene import PandaScene, computed_torque

__all__ = ["target_position", "run", "main"]

NAME = "panda_mpc"
D = torch.float64
BOX_CENTER = (0.45, 0.0, 0.45)
BOX_HALF = (0.15, 0.1, 0.15)


def target_position(t: float, period: float = 10.0) -> torch.Tensor:
    """Moving target ``(3,)``: a circle of radius 0.15 m in y–x around the box centre (leaves the
    box in y) with a slow vertical oscillation."""
    w = 2 * math.pi / period
    c = torch.tensor(BOX_CENTER, dtype=D)
    return c + torch.tensor([0.1 * math.cos(w * t), 0.15 * math.sin(w * t), 0.05 * math.sin(0.5 * w * t)], dtype=D)


def run(
    duration: float,
    push: tuple[float, float],
    horizon: int = 50,
    dt_mpc: float = 0.2,
    force: float = 10.0,
    ddq_max: float = 3.0,
    max_outer: int = 3,
    max_inner: int = 15,
    rho0: float = 10.0,
    seed: int = 0,
    gui: bool = False,
    w_p: float = 10.0,
    w_v: float = 1e-2,
    r: float = 1e-3,
    w_q: float = 1e-3,
) -> dict:
    """Run the MPC loop for ``duration`` seconds; ``push = (start, end)`` of the disturbance."""
    box = BoxInside(half_width=torch.tensor(BOX_HALF, dtype=D), center=torch.tensor(BOX_CENTER, dtype=D))
    log = {k: [] for k in ("t", "objective", "constraint_sq", "plan_violation", "tracking_error",
                           "solve_time_s", "n_f", "n_j", "ee", "target")}  # fmt: skip
    with PandaScene(gui=gui, seed=seed) as scene:
        model = scene.model
        A, B = double_integrator(7, dt_mpc)
        f, jac = linear_dynamics(A, B)
        n_sub = max(1, round(dt_mpc / scene.dt))
        u = torch.zeros(horizon, 7, dtype=D)
        u_set = Bounds(-ddq_max, ddq_max)  # joint-acceleration limits as the domain C_u of (3.10)
        q_box = Bounds(model.q_min.to(D) + 0.1, model.q_max.to(D) - 0.1)  # joint limits, a projection
        q_rest = model.q_neutral.to(D)
        steps = int(round(duration / dt_mpc))
        for k in range(steps):
            t_now = k * dt_mpc
            q, dq = (torch.as_tensor(v, dtype=D) for v in scene.get_joint_states())
            x0 = torch.cat([q, dq])
            p_star = target_position(t_now)

            def cost(xs, us, p_star=p_star):
                e = model.position(xs[..., :7]) - p_star  # (T, 3)
                return (
                    w_p * (e**2).sum((-1, -2))
                    + w_v * (xs[..., 7:] ** 2).sum((-1, -2))
                    + r * (us**2).sum((-1, -2))
                    + w_q * ((xs[..., :7] - q_rest) ** 2).sum((-1, -2))  # posture in the nullspace
                )

            con = TrajectoryConstraint(lambda xs, us: model.position(xs[..., :7]), box, "ee_box")
            lim = TrajectoryConstraint(lambda xs, us: xs[..., :7], q_box, "joint_limits")
            t0 = time.perf_counter()
            res = solve_shooting(
                f, x0, u, cost, [con, lim], control_set=u_set, jacobians=jac, max_outer=max_outer,
                max_inner=max_inner, rho0=rho0,
            )  # fmt: skip
            solve_time = time.perf_counter() - t0
            u = res.u
            ee = model.position(q)
            log["t"].append(t_now)
            log["objective"].append(float(res.cost))
            log["constraint_sq"].append(float(((ee - box.project(ee)) ** 2).sum()))
            log["plan_violation"].append(float(res.solver.violation.max()))
            log["tracking_error"].append(float((ee - p_star).norm()))
            log["solve_time_s"].append(solve_time)
            log["n_f"].append(int(res.n_f))
            log["n_j"].append(int(res.n_j))
            log["ee"].append(ee.tolist())
            log["target"].append(p_star.tolist())
            # Track the first planned step (double-integrator reference) by computed torque.
            u0 = u[0]
            for i in range(n_sub):
                tau_s = i * scene.dt
                q_d = x0[:7] + x0[7:] * tau_s + 0.5 * u0 * tau_s**2
                dq_d = x0[7:] + u0 * tau_s
                qm, dqm = (torch.as_tensor(v, dtype=D) for v in scene.get_joint_states())
                tau = computed_torque(model, qm, dqm, q_d, dq_d, u0, K=60.0, D=15.0)
                t_sim = t_now + tau_s
                if push[0] <= t_sim < push[1]:  # the external push, J^T F on the hand
                    J = model.jacobian(qm)[:3]  # (3, 7)
                    tau = tau + J.T @ torch.tensor([0.0, force, -0.5 * force], dtype=D)
                scene.apply_torques(tau)
                scene.step(1)
            u = torch.cat([u[1:], torch.zeros_like(u[:1])])  # warm start: shift
    return log


def _plot(log: dict, push: tuple[float, float]):
    use_agg()
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    t = np.asarray(log["t"])
    axes[0].plot(t, log["objective"], "b")
    axes[0].set_ylabel("objective")
    axes[0].set_yscale("log")
    axes[1].plot(t, log["constraint_sq"], "r")
    axes[1].set_ylabel("‖p − Π(p)‖²")
    axes[2].plot(t, log["tracking_error"], "k")
    axes[2].set_ylabel("tracking error (m)")
    axes[2].set_xlabel("time (s)")
    for ax in axes:
        ax.axvspan(*push, color="orange", alpha=0.2)
    axes[0].set_title("Fig. 3.7: ALSPG MPC on the Panda (shaded: external push)")
    fig.tight_layout()
    return fig


@single_threaded
def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=None, help="seconds (default 60, quick 2)")
    args = parser.parse_args(argv)
    duration = args.duration or (2.0 if args.quick else 60.0)
    push = (0.8, 1.3) if args.quick else (20.0, 30.0)
    horizon = 10 if args.quick else 50
    log = run(duration, push, horizon=horizon, dt_mpc=0.1 if args.quick else 0.2, seed=args.seed,
              gui=args.gui, max_outer=2 if args.quick else 3, max_inner=10 if args.quick else 15)  # fmt: skip
    t = np.asarray(log["t"])
    c = np.asarray(log["constraint_sq"])
    before = t < push[0]
    during = (t >= push[0]) & (t < push[1])
    after = t >= push[1] + (2.0 if not args.quick else 0.3)
    summary = {
        "mean_solve_time_s": float(np.mean(log["solve_time_s"])),
        "max_solve_time_s": float(np.max(log["solve_time_s"])),
        "constraint_sq_max_before_push": float(c[before].max()) if before.any() else None,
        "constraint_sq_max_during_push": float(c[during].max()) if during.any() else None,
        "constraint_sq_max_after_push": float(c[after].max()) if after.any() else None,
        "tracking_error_mean_before_push": float(np.mean(np.asarray(log["tracking_error"])[before]))
        if before.any()
        else None,
        "n_f_total": int(np.sum(log["n_f"])),
        "n_j_total": int(np.sum(log["n_j"])),
    }
    res = {
        "log": log,
        "summary": summary,
        "config": {"duration": duration, "push": push, "horizon": horizon, "dt_mpc": 0.1 if args.quick else 0.2,
                   "box_center": BOX_CENTER, "box_half_width": BOX_HALF, "quick": args.quick},
    }  # fmt: skip
    save_results(args.out, NAME, res, _plot(log, push))
    return res


if __name__ == "__main__":
    main()
