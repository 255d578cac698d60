"""Bimanual handover with two Pandas: iSLS with memory over a 62-D state (thesis Section 4.4.3, Fig. 4.6).

Each arm has the 31-D state of :mod:`anticipatory.experiments.sls.pick_place` (positions and velocities in the
*world* frame; arm B stands at ``(1.0, 0, 0)`` facing arm A), so ``z ∈ R^62`` and ``u ∈ R^14``.
Phases (8 s): arm A grasps the object (precise x-y, *low* z precision) at 2.5 s and lifts it by
10 cm at 3.5 s (a correlation with its grasp height); handover at 5 s: the x-y positions of both
hands are equal (a coupling between the two arms at the same time step, wherever it happens), arm
B's hand 5 cm below arm A's, both at rest; arm B places the object at 8 s at the place x-y with
its hand at ``z_A,grasp - 0.05 + Δh`` — a correlation between arm B at 8 s and arm A at 2.5 s, so
arm B has to *remember* where arm A grasped to put the object on the floor (``Δh = 0``).

Three behaviours as in Fig. 4.6: (a) arm A pushed upwards before the pick, (b) not perturbed,
(c) pushed downwards; in all three a new place target is given after the pick (only ``k`` is
recomputed, Section 4.3.2). The plan runs at 6.25 Hz (``N = 51``; the stacked 62-D problem at 50 Hz
would need ``(62·401)^2`` matrices), the two arms in two lock-stepped PyBullet clients (the object is
kinematic, so the arms only interact through the controller), each with the compliant impedance
controller of :mod:`anticipatory.experiments.sls.pick_place`.
"""

from __future__ import annotations

import math
import time

import numpy as np
import torch

from anticipatory.control.robots.panda import EEFrame, Panda
from anticipatory.control.sls import Correlation, QuadraticCost, Viapoint, build_precision, isls
from anticipatory.experiments.common import experiment_parser, save_results, use_agg
from anticipatory.experiments.panda_scene import PandaScene, computed_torque
from anticipatory.experiments.sls.pose import NU, NX, quat_log, quat_mul

__all__ = ["main", "HandoverTask"]

D = torch.float64
NAME = "sls_handover"
# per-arm layout (as in sls_pick_place): θ 0:7, θ̇ 7:14, x 14:17, ẋ 17:20, Log 20:24, f_lim 24:31
ZA, ZB = 16, NX + 16  # z coordinates of the two hands in the 62-D state


class Arm:
    """One Panda with its base at ``base_xy`` rotated by ``yaw`` about z (world-frame task state)."""

    def __init__(self, model: Panda, base_xy=(0.0, 0.0), yaw: float = 0.0) -> None:
        self.model = model
        c, s = math.cos(yaw), math.sin(yaw)
        self.Rb = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=D)
        self.tb = torch.tensor([base_xy[0], base_xy[1], 0.0], dtype=D)
        pose = model.fk(model.q_neutral)
        self.q0, self.R0 = pose.quaternion.detach(), pose.rotation.detach()  # upright, in the base frame
        vz = quat_mul(torch.tensor([0.0, 0.0, 1.0, 0.0], dtype=D), self.q0)
        vz = vz / vz.norm()
        self.P_orn = torch.eye(4, dtype=D) - torch.outer(vz, vz) - torch.outer(self.q0, self.q0)

    def observe(self, th: torch.Tensor, dth: torch.Tensor) -> torch.Tensor:
        pose, J = self.model.fk_jacobian(th)
        pos = pose.position @ self.Rb.T + self.tb
        vel = (J[..., :3, :] @ dth.unsqueeze(-1)).squeeze(-1) @ self.Rb.T
        log = quat_log(self.q0, self.R0, pose.rotation)
        ql, qu = self.model.q_min, self.model.q_max
        lim = (torch.relu(ql - th) + torch.relu(th - qu)) ** 2
        return torch.cat([th, dth, pos, vel, log, lim], dim=-1)


class HandoverTask:
    """62-D two-arm model and the stacked cost of Section 4.4.3."""

    def __init__(self, N: int = 51, duration: float = 8.0, obj_xy=(0.55, -0.25), obj_z: float = 0.15,
                 place_xy=(0.45, 0.3), dh: float = 0.0) -> None:  # fmt: skip
        model = Panda(ee_frame=EEFrame.GRASP, finger_width=0.04)
        self.arms = [Arm(model), Arm(model, (1.0, 0.0), math.pi)]
        self.N, self.dt = N, duration / (N - 1)
        self.t_grasp, self.t_lift, self.t_hand = round(2.5 / self.dt), round(3.5 / self.dt), round(5.0 / self.dt)
        self.t_place = N - 1
        self.obj_xy, self.obj_z = torch.tensor(obj_xy, dtype=D), obj_z
        self.nx, self.nu = 2 * NX, 2 * NU
        self.Q, _ = build_precision(N, self.nx, self._terms(self.obj_xy, 0.0))
        self.R = 1e-1 * self.dt * torch.eye(N * self.nu, dtype=D)
        self.set_targets(place_xy, dh)

    def f(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        out = []
        for i, arm in enumerate(self.arms):
            zi, ui = z[..., i * NX : (i + 1) * NX], u[..., i * NU : (i + 1) * NU]
            th = zi[..., 0:7] + zi[..., 7:14] * self.dt + 0.5 * ui * self.dt**2
            out.append(arm.observe(th, zi[..., 7:14] + ui * self.dt))
        return torch.cat(out, dim=-1)

    def observe(self, ths, dths) -> torch.Tensor:
        return torch.cat([arm.observe(th, dth) for arm, th, dth in zip(self.arms, ths, dths)], dim=-1)

    def _diag(self, idx, w) -> torch.Tensor:
        Q = torch.zeros(self.nx, self.nx, dtype=D)
        for i, wi in zip(idx, w):
            Q[i, i] += wi
        return Q

    def _terms(self, place_xy, dh: float) -> list:
        nx, zero = self.nx, torch.zeros(self.nx, dtype=D)
        vel_a = list(range(17, 20))
        vel_b = list(range(NX + 17, NX + 20))
        # arm A: grasp (x-y precise, z free-ish, at rest) and lift 10 cm above the grasp height
        g = zero.clone()
        g[14:16], g[16] = self.obj_xy, self.obj_z
        terms = [Viapoint(self.t_grasp, g, self._diag([14, 15, 16] + vel_a, [1e5, 1e5, 3.0] + [1e3] * 3))]
        c = zero.clone()
        c[ZA] = 0.10
        terms.append(Correlation(self.t_grasp, self.t_lift, self._diag([ZA], [1e5]), c=c))
        # handover: x_A = x_B, y_A = y_B, z_B = z_A - 0.05, both at rest: (M z - m)' W (M z - m)
        M = torch.zeros(3, nx, dtype=D)
        for r, (ia, ib) in enumerate(zip(range(14, 17), range(NX + 14, NX + 17))):
            M[r, ia], M[r, ib] = 1.0, -1.0
        W = 1e5 * torch.eye(3, dtype=D)
        h = zero.clone()
        h[ZA] = 0.05  # M h = (0, 0, 0.05): z_A - z_B = 0.05
        terms.append(Viapoint(self.t_hand, h, M.T @ W @ M + self._diag(vel_a + vel_b, [1e3] * 6)))
        # arm B places: x-y at the target; z_B(place) = z_A(grasp) - 0.05 + dh (memory of arm A's grasp)
        p = zero.clone()
        p[NX + 14 : NX + 16] = torch.as_tensor(place_xy, dtype=D)
        terms.append(Viapoint(self.t_place, p, self._diag([NX + 14, NX + 15] + vel_b, [1e5, 1e5] + [1e3] * 3)))
        C = torch.zeros(nx, nx, dtype=D)
        C[ZB, ZA] = 1.0
        cz = zero.clone()
        cz[ZB] = -0.05 + dh
        terms.append(Correlation(self.t_grasp, self.t_place, self._diag([ZB], [1e5]), C=C, c=cz))
        # upright orientations (A from its grasp on, B from the handover on), joint limits
        for i, arm in enumerate(self.arms):
            O = torch.zeros(nx, nx, dtype=D)
            O[i * NX + 20 : i * NX + 24, i * NX + 20 : i * NX + 24] = 1e3 * arm.P_orn
            t0 = self.t_grasp if i == 0 else self.t_hand
            terms += [Viapoint(t, zero, O) for t in range(t0, self.N)]
        lim = self._diag(list(range(24, 31)) + list(range(NX + 24, NX + 31)), [1e4] * 14)
        terms += [Viapoint(t, zero, lim) for t in range(1, self.N)]
        return terms

    def set_targets(self, place_xy, dh: float) -> None:
        self.place_xy, self.dh = torch.as_tensor(place_xy, dtype=D), float(dh)
        _, self.q, self.const = build_precision(self.N, self.nx, self._terms(self.place_xy, self.dh),
                                                return_constant=True)  # fmt: skip

    def cost(self) -> QuadraticCost:
        return QuadraticCost(Q=self.Q, q=self.q, R=self.R, r=torch.zeros(self.N * self.nu, dtype=D),
                             const=float(self.const))  # fmt: skip


def _run(task: HandoverTask, res, k_schedule, push=None, substeps: int = 40, gains=(25.0, 10.0)):
    """Two lock-stepped PyBullet arms under the 62-D memory controller; returns states ``(N, 62)``."""
    import pybullet as p

    dt_sim = task.dt / substeps
    scenes = [PandaScene(dt=dt_sim, ee_frame=EEFrame.GRASP, finger_width=0.04) for _ in task.arms]
    try:
        zs, dzs = [], []
        refs = None
        for t in range(task.N):
            js = [sc.get_joint_states() for sc in scenes]
            ths = [torch.tensor(j[0], dtype=D) for j in js]
            dths = [torch.tensor(j[1], dtype=D) for j in js]
            z = task.observe(ths, dths).detach()
            zs.append(z)
            dzs.append(z - res.x[t])
            if t == task.N - 1:
                break
            k = [kk for (ts, kk) in k_schedule if ts <= t][-1]
            nu = task.nu
            u = res.u[t] + res.K[t * nu : (t + 1) * nu, : (t + 1) * task.nx] @ torch.cat(dzs) + k[t * nu : (t + 1) * nu]
            if refs is None:
                refs = [(ths[i].clone(), dths[i].clone()) for i in range(2)]
            starts = refs
            for s in range(substeps):
                hh = (s + 1) * dt_sim
                refs = []
                for i, sc in enumerate(scenes):
                    ui = u[i * NU : (i + 1) * NU]
                    q_r = starts[i][0] + starts[i][1] * hh + 0.5 * ui * hh * hh
                    dq_r = starts[i][1] + ui * hh
                    refs.append((q_r, dq_r))
                    qm, dqm = sc.get_joint_states()
                    tau = computed_torque(sc.model, torch.tensor(qm), torch.tensor(dqm), q_r, dq_r, ui, *gains)
                    sc.apply_torques(tau.numpy())
                    now = t * task.dt + s * dt_sim
                    if i == 0 and push is not None and push[0] <= now < push[1]:
                        pos = sc.ee_pose()[0]
                        p.applyExternalForce(sc.robot, sc.ee_link, list(push[2]), list(pos), p.WORLD_FRAME,
                                             physicsClientId=sc.client)  # fmt: skip
                    sc.step()
        return torch.stack(zs)
    finally:
        for sc in scenes:
            sc.close()


def _summary(task: HandoverTask, zs: torch.Tensor) -> dict:
    zg = float(zs[task.t_grasp, ZA])
    hand_a, hand_b = zs[task.t_hand, 14:17], zs[task.t_hand, NX + 14 : NX + 17]
    zb_place = float(zs[task.t_place, ZB])
    # object bottom: arm A grasped at height zg above the bottom (the object stands on the floor), arm B
    # holds it 5 cm below arm A's grasp point, so the bottom is at z_B(place) - (zg - 0.05)
    bottom = zb_place - (zg - 0.05)
    return {
        "z_grasp_A": zg,
        "grasp_xy_error_A": float((zs[task.t_grasp, 14:16] - task.obj_xy).norm()),
        "handover_xy_gap": float((hand_a[:2] - hand_b[:2]).norm()),
        "handover_z_A_minus_B": float(hand_a[2] - hand_b[2]),
        "handover_point": hand_a.tolist(),
        "object_bottom_at_place": bottom,
        "dh_target": task.dh,
        "memory_error": abs(bottom - task.dh),
        "place_xy_error_B": float((zs[task.t_place, NX + 14 : NX + 16] - task.place_xy).norm()),
    }


def main(argv=None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    args = parser.parse_args(argv)
    N = 21 if args.quick else 51
    task = HandoverTask(N=N)
    z0 = task.observe([a.model.q_neutral for a in task.arms], [torch.zeros(7, dtype=D)] * 2).detach()
    t0 = time.perf_counter()
    res = isls(task.f, z0, torch.zeros(N, task.nu, dtype=D), task.cost(), max_iter=6 if args.quick else 30, tol=1e-6)
    t_solve = time.perf_counter() - t0
    nominal_xy = task.place_xy.clone()
    nominal_summary = _summary(task, res.x)
    new_xy = (0.40, 0.40)
    task.set_targets(new_xy, 0.0)
    t1 = time.perf_counter()
    k_new = res.adapt(task.cost())
    t_adapt = time.perf_counter() - t1
    sched = [(0, res.k), (task.t_lift, k_new)]  # new place target introduced after the pick
    behaviours = {"a_pushed_up": (1.0, 1.4, (0.0, 0.0, 30.0)), "b_not_perturbed": None,
                  "c_pushed_down": (1.0, 1.4, (0.0, 0.0, -30.0))}  # fmt: skip
    if args.quick:
        behaviours = {"b_not_perturbed": None}
    runs, trajs = {}, {}
    for name, push in behaviours.items():
        zs = _run(task, res, sched, push, substeps=40)
        runs[name] = _summary(task, zs)
        trajs[name] = zs
    metrics = {
        "N": N,
        "state_dim": task.nx,
        "control_dim": task.nu,
        "isls": {
            "iterations": res.iterations,
            "converged": res.converged,
            "cost_history": res.history,
            "solve_time_s": t_solve,
        },  # fmt: skip
        "nominal_plan": nominal_summary,
        "behaviours": runs,
        "place_xy_original": nominal_xy.tolist(),
        "place_xy_new": list(new_xy),
        "adaptation_time_ms": 1e3 * t_adapt,
    }

    use_agg()
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(14, 4.6))
    tt = np.arange(N) * task.dt
    for j, (name, zs) in enumerate(trajs.items()):
        axs[0].plot(tt, zs[:, ZA].numpy(), color=f"C{j}", label=f"{name}: arm A")
        axs[0].plot(tt, zs[:, ZB].numpy(), "--", color=f"C{j}", label=f"{name}: arm B")
        for arm, off in ((0, 0), (1, NX)):
            axs[1].plot(zs[:, off + 14].numpy(), zs[:, off + 15].numpy(), ["-", "--"][arm], color=f"C{j}",
                        label=f"{name}: arm {'AB'[arm]} hand path")
        axs[1].plot(float(zs[task.t_grasp, 14]), float(zs[task.t_grasp, 15]), "*", color=f"C{j}", ms=12,
                    label=f"{name}: arm A's grasp")
        axs[1].plot(float(zs[task.t_hand, 14]), float(zs[task.t_hand, 15]), "P", color=f"C{j}", ms=9,
                    label=f"{name}: handover point")
    for tv, lab, ls in ((task.t_grasp, "grasp (2.5 s)", ":"), (task.t_hand, "handover (5 s)", "-.")):
        axs[0].axvline(tv * task.dt, color="gray", ls=ls, label=lab)
    axs[0].set_xlabel("t [s]")
    axs[0].set_ylabel("hand z [m]")
    axs[0].legend(fontsize=6)
    axs[0].set_title("pick (A), handover (B 5 cm below A), place (B)")
    axs[1].plot(*task.obj_xy.tolist(), "ks", label="object")
    axs[1].plot(*nominal_xy.tolist(), "rs", label="original target", alpha=0.5)
    axs[1].plot(*new_xy, "ys", label="new target")
    axs[1].set_xlabel("x [m]")
    axs[1].set_ylabel("y [m]")
    axs[1].legend(fontsize=6, loc="center left", bbox_to_anchor=(1.02, 0.5))
    axs[1].set_title("x-y hand paths (solid A, dashed B), grasp and handover points")
    fig.suptitle("Section 4.4.3 / Fig. 4.6: two-arm handover with a 62-D iSLS memory controller")
    save_results(args.out, NAME, metrics, fig)
    return metrics


if __name__ == "__main__":
    main()
