"""Pick-and-place with the Panda: iSLS with memory, pushes and fast re-planning (thesis Section 4.4.2).

State (31-D, Section 4.4.2) ``z = [θ (7), θ̇ (7), x (3), ẋ (3), Log_{q0}(q) (4), f_lim (7)]`` with
joint-acceleration control ``u = θ̈`` (7) and the forward model
``θ' = θ + θ̇ δt (+ u δt²/2)``, ``θ̇' = θ̇ + u δt``, ``x' = f_kin^pos(θ')``, ``ẋ' = J(θ') θ̇'``,
``Log' = Log_{q0}(f_kin^orn(θ'))``, ``f_lim' = (max(θ_l - θ', 0) + max(θ' - θ_u, 0))^2``.

* ``Log_{q0}`` is the logarithmic map of the unit-quaternion sphere at the upright reference
  ``q0`` expressed in R^4 (the tangent space of [89]), which is what makes the state 31-D (a 3-D
  rotation vector would give 30). Rotations about the world z axis through ``q0`` move along one
  tangent direction ``v_z = (k ⊗ q0)``; the orientation precision ``I - v_z v_z' - q0 q0'`` is
  therefore "upright but free to turn around z" exactly.
* The thesis uses ``J(θ_{t+1}) θ̇_t``; we use ``θ̇_{t+1}``, the velocity at the same time step, and
  the exact zero-order-hold position update (``+ u δt²/2``, absent in the thesis's Euler step) so
  that the plan matches the constant-acceleration reference the impedance controller tracks.

Cost (precisions on the stacked state, time correlations (4.13)): grasp at 3 s (precise x-y of the
object centre and zero velocity, *low* precision on z, so the grasp height is free); lift at 4.5 s
(z 10 cm above the grasp height: a correlation with ``x_{t_grasp}``); place at 8 s (precise x-y,
``z = z_grasp + Δh`` (a correlation, ``Δh = 0`` for the same support height), zero velocity);
upright orientation from the grasp on; joint-limit state driven to zero; small control cost.

iSLS (Algorithm 5) plans at the thesis's 50 Hz over 8 s (``N = 401`` stacked 31-D states) with the
structured solver (:mod:`anticipatory.control.sls.structured`, ``Q`` a
:class:`anticipatory.control.sls.BlockPrecision`): no
``(N*31)^2`` matrix is formed (the dense solver would need about 12 GB); the peak resident memory
of the process (``resource.getrusage``) is written to the JSON. The *execution* runs the memory
controller ``u = û + K (z - ẑ) + k`` at every plan step on the measured state and feeds the desired
joint state/acceleration to a joint impedance (computed-torque) controller at 250 Hz in PyBullet.

Shown: (1) 3 initial configurations near the nominal one give different grasp heights, each
remembered at placing (``z_place - z_grasp ≈ Δh``); (2) pushes before grasping change the grasp
height, still remembered; (3) fast re-planning: the place target changes at ``t = 0`` and on the
fly after grasping; only ``k = F_q q + F_r r`` is recomputed (Section 4.3.2), timed against a full
iSLS re-solve (goal <= 20 ms, a 50 Hz loop).
"""

from __future__ import annotations

import resource
import time

import numpy as np
import pybullet as p
import torch

from anticipatory.control.robots.panda import EEFrame, Panda
from anticipatory.control.sls import Correlation, QuadraticCost, Viapoint, build_precision, isls
from anticipatory.experiments.common import experiment_parser, save_results, use_agg
from anticipatory.experiments.panda_scene import PandaScene, computed_torque
from anticipatory.experiments.sls.pose import NU, NX, quat_log, quat_mul

__all__ = ["main", "PickPlaceTask"]

D = torch.float64
NAME = "sls_pick_place"
TH, DTH, X, DX, LOG, LIM = slice(0, 7), slice(7, 14), slice(14, 17), slice(17, 20), slice(20, 24), slice(24, 31)






class PickPlaceTask:
    """31-D Panda model and stacked quadratic cost of Section 4.4.2.

    Args:
        model: :class:`anticipatory.control.robots.panda.Panda` with the grasp frame as end effector.
        N: number of stacked time steps over ``duration`` seconds.
        obj_xy, obj_z: object centre (x, y) and the preferred (low-precision) grasp height.
        place_xy: placing position; dh: height of the place support relative to the pick support.
    """

    def __init__(
        self,
        model: Panda,
        N: int = 101,
        duration: float = 8.0,
        obj_xy=(0.55, -0.15),
        obj_z: float = 0.15,
        place_xy=(0.45, 0.25),
        dh: float = 0.0,
    ) -> None:
        self.model = model
        self.N, self.duration = N, duration
        self.dt = duration / (N - 1)
        self.t_grasp = round(3.0 / self.dt)
        self.t_lift = round(4.5 / self.dt)
        self.t_place = N - 1
        self.q_l, self.q_u = model.q_min, model.q_max
        pose = model.fk(model.q_neutral)
        self.q0 = pose.quaternion.detach()  # upright reference orientation (gripper pointing down)
        self.R0 = pose.rotation.detach()
        vz = quat_mul(torch.tensor([0.0, 0.0, 1.0, 0.0], dtype=D), self.q0)  # d/dφ of q_z(φ) ⊗ q0
        vz = vz / vz.norm()
        self.P_orn = torch.eye(4, dtype=D) - torch.outer(vz, vz) - torch.outer(self.q0, self.q0)
        self.obj_xy = torch.tensor(obj_xy, dtype=D)
        self.obj_z = obj_z
        self.Q, self.R = self._precisions()
        self.set_targets(place_xy, dh)

    # --- dynamics ---------------------------------------------------------------------------
    def observe(self, th: torch.Tensor, dth: torch.Tensor) -> torch.Tensor:
        """Full state ``(*B, 31)`` from joint positions/velocities ``(*B, 7)``."""
        pose, J = self.model.fk_jacobian(th)
        xdot = (J[..., :3, :] @ dth.unsqueeze(-1)).squeeze(-1)
        log = quat_log(self.q0.to(th), self.R0.to(th), pose.rotation)
        lim = (torch.relu(self.q_l - th) + torch.relu(th - self.q_u)) ** 2
        return torch.cat([th, dth, pose.position, xdot, log, lim], dim=-1)

    def f(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """One step of the 31-D forward model; ``z`` ``(*B, 31)``, ``u`` ``(*B, 7)`` (time batches allowed)."""
        th = z[..., TH] + z[..., DTH] * self.dt + 0.5 * u * self.dt**2
        dth = z[..., DTH] + u * self.dt
        return self.observe(th, dth)

    # --- cost -------------------------------------------------------------------------------
    def _sel(self, idx: slice, w) -> torch.Tensor:
        Qt = torch.zeros(NX, NX, dtype=D)
        Qt[idx, idx] = torch.diag(torch.as_tensor(w, dtype=D).expand(idx.stop - idx.start))
        return Qt

    def _terms(self, place_xy: torch.Tensor, dh: float) -> list:
        zero = torch.zeros(NX, dtype=D)
        g = zero.clone()
        g[14:16] = self.obj_xy
        g[16] = self.obj_z
        grasp_Q = self._sel(slice(14, 17), torch.tensor([1e5, 1e5, 3.0])) + self._sel(DX, 1e3)  # z: low precision
        place = zero.clone()
        place[14:16] = place_xy
        place_Q = self._sel(slice(14, 16), 1e5) + self._sel(DX, 1e3) + self._sel(DTH, 1e2)
        Qz = self._sel(slice(16, 17), 1e5)
        lift_c, place_c = zero.clone(), zero.clone()
        lift_c[16] = 0.10
        place_c[16] = dh
        orn = torch.zeros(NX, NX, dtype=D)
        orn[LOG, LOG] = 1e3 * self.P_orn
        terms = [
            Viapoint(self.t_grasp, g, grasp_Q),
            Correlation(self.t_grasp, self.t_lift, Qz, c=lift_c),  # z_lift = z_grasp + 10 cm, (4.13)
            Viapoint(self.t_place, place, place_Q),
            Correlation(self.t_grasp, self.t_place, Qz, c=place_c),  # z_place = z_grasp + Δh, (4.13)
        ]
        terms += [Viapoint(t, zero, orn) for t in range(self.t_grasp, self.N)]  # upright from the grasp on
        terms += [Viapoint(t, zero, self._sel(LIM, 1e4)) for t in range(1, self.N)]  # joint limits
        return terms

    def _precisions(self) -> tuple[torch.Tensor, torch.Tensor]:
        Q, _ = build_precision(self.N, NX, self._terms(self.obj_xy, 0.0), structured=True)  # BlockPrecision
        R = 1e-1 * self.dt * torch.eye(self.N * NU, dtype=D)
        return Q, R

    def set_targets(self, place_xy, dh: float) -> None:
        """New place target (``Q`` unchanged: only the linear term ``q`` moves)."""
        self.place_xy = torch.as_tensor(place_xy, dtype=D)
        self.dh = float(dh)
        _, self.q, self.const = build_precision(
            self.N, NX, self._terms(self.place_xy, self.dh), return_constant=True, structured=True
        )

    def cost(self) -> QuadraticCost:
        return QuadraticCost(Q=self.Q, q=self.q, R=self.R, r=torch.zeros(self.N * NU, dtype=D), const=float(self.const))


def _run_sim(
    task: PickPlaceTask,
    res,
    q_init,
    k_schedule=None,
    push=None,
    gui=False,
    substeps=None,
    continuous_reference=True,
    gains=(25.0, 10.0),
):
    """Execute the memory controller in PyBullet; returns the measured plan-rate states ``(N, 31)``.

    ``k_schedule``: list of ``(t_switch, k)`` feedforward terms, each used from plan step
    ``t_switch`` on. ``push``: ``(t0, t1, force (3,))`` external force on the hand in N.
    The iSLS controller runs at the plan rate on the *measured* state; its desired joint
    acceleration ``u`` is integrated (zero-order hold) into the desired joint state tracked by the
    impedance (computed-torque) controller at the simulation rate, with compliant gains
    ``gains = (K, D)`` (per unit inertia). With ``continuous_reference`` (default) the desired state
    is integrated continuously, so the arm tracks it to sub-millimetre accuracy and a push deflects
    it against the compliant impedance while the memory controller re-plans from the measured
    state. Restarting the reference at the measured state every plan step instead (``False``)
    makes pushes move the reference too, but then every restart discards the impedance's
    tracking error and the arm drifts (about 5 cm in z over 8 s at 12.5 Hz in our runs).
    """
    dt_sim = task.dt / substeps
    N = task.N
    ks = sorted(k_schedule or [(0, res.k)], key=lambda a: a[0])
    with PandaScene(gui=gui, dt=dt_sim, q0=q_init.numpy(), ee_frame=EEFrame.GRASP, finger_width=0.04) as sc:
        cid = sc.client
        obj_col = p.createCollisionShape(p.GEOM_CYLINDER, radius=0.025, height=0.30, physicsClientId=cid)
        obj_vis = p.createVisualShape(p.GEOM_CYLINDER, radius=0.025, length=0.30, rgbaColor=[0.9, 0.8, 0.1, 1],
                                      physicsClientId=cid)  # fmt: skip
        obj_pos = [float(task.obj_xy[0]), float(task.obj_xy[1]), 0.15]
        obj = p.createMultiBody(0.0, obj_col, obj_vis, obj_pos, physicsClientId=cid)
        for link in range(-1, p.getNumJoints(sc.robot, physicsClientId=cid)):  # kinematic object
            p.setCollisionFilterPair(sc.robot, obj, link, -1, 0, physicsClientId=cid)
        grasp_offset = None
        zs, dzs = [], []
        x_hat, u_hat, K = res.x, res.u, res.K
        kp, kd = gains
        for t in range(N):
            th, dth = sc.get_joint_states()
            z = task.observe(torch.tensor(th, dtype=D), torch.tensor(dth, dtype=D)).detach()
            zs.append(z)
            dzs.append(z - x_hat[t])
            if t == task.t_grasp:  # close the gripper: the object follows the hand from now on
                hand = np.array(sc.ee_pose()[0])
                grasp_offset = np.array(p.getBasePositionAndOrientation(obj, physicsClientId=cid)[0]) - hand
            if t == N - 1:
                break
            k = [kk for (ts, kk) in ks if ts <= t][-1]
            u = u_hat[t] + K[t * NU : (t + 1) * NU, : (t + 1) * NX] @ torch.cat(dzs) + k[t * NU : (t + 1) * NU]
            if t == 0:
                q_r, dq_r = torch.tensor(th, dtype=D), torch.tensor(dth, dtype=D)
            if not continuous_reference:  # restart the reference at the measured state
                q_r, dq_r = torch.tensor(th, dtype=D), torch.tensor(dth, dtype=D)
            q_t, dq_t = q_r, dq_r
            for s in range(substeps):
                h = (s + 1) * dt_sim  # constant-acceleration (zero-order-hold) reference, as the plan model
                dq_r = dq_t + u * h
                q_r = q_t + dq_t * h + 0.5 * u * h * h
                qm, dqm = sc.get_joint_states()
                tau = computed_torque(sc.model, torch.tensor(qm), torch.tensor(dqm), q_r, dq_r, u, kp, kd)
                sc.apply_torques(tau.numpy())
                now = t * task.dt + s * dt_sim
                if push is not None and push[0] <= now < push[1]:
                    pos = sc.ee_pose()[0]
                    p.applyExternalForce(sc.robot, sc.ee_link, list(push[2]), list(pos), p.WORLD_FRAME,
                                         physicsClientId=cid)  # fmt: skip
                sc.step()
                if grasp_offset is not None:
                    hand = np.array(sc.ee_pose()[0])
                    p.resetBasePositionAndOrientation(obj, (hand + grasp_offset).tolist(), [0, 0, 0, 1],
                                                      physicsClientId=cid)  # fmt: skip
        obj_final = np.array(p.getBasePositionAndOrientation(obj, physicsClientId=cid)[0])
    return torch.stack(zs), obj_final


def _summary(task: PickPlaceTask, zs: torch.Tensor, obj_final, place_xy=None, dh=None) -> dict:
    place_xy = task.place_xy if place_xy is None else torch.as_tensor(place_xy, dtype=D)
    dh = task.dh if dh is None else dh
    zg, zl, zp = float(zs[task.t_grasp, 16]), float(zs[task.t_lift, 16]), float(zs[task.t_place, 16])
    return {
        "z_grasp": zg,
        "z_lift_minus_grasp": zl - zg,
        "z_place_minus_grasp": zp - zg,
        "dh_target": dh,
        "memory_error": abs(zp - zg - dh),
        "grasp_xy_error": float((zs[task.t_grasp, 14:16] - task.obj_xy).norm()),
        "place_xy_error": float((zs[task.t_place, 14:16] - place_xy).norm()),
        "object_bottom_at_place": float(obj_final[2] - 0.15),  # support height reached (target dh)
        "max_tilt_log_norm": float((zs[task.t_grasp :, LOG] @ task.P_orn).norm(dim=-1).max()),
    }


def _resample_controls(u: torch.Tensor, N: int) -> torch.Tensor:
    """Linear interpolation of controls ``(Nc, 7)`` on ``[0, duration]`` to ``N`` time steps."""
    s = torch.linspace(0, u.shape[0] - 1, N, dtype=D)
    i0 = s.floor().long().clamp(max=u.shape[0] - 2)
    w = (s - i0).unsqueeze(-1)
    return (1 - w) * u[i0] + w * u[i0 + 1]


def main(argv=None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--N", type=int, default=None, help="stacked time steps over 8 s (default 401: 50 Hz)")
    parser.add_argument("--warm-start-N", type=int, default=101,
                        help="solve iSLS on this coarser grid first and start from its controls (0: cold)")  # fmt: skip
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)
    N = args.N or (26 if args.quick else 401)  # 8 s at 3.125 Hz (quick) or the thesis's 50 Hz (full)
    if args.quick:
        args.warm_start_N = 0
    substeps = 40 if args.quick else max(1, round(250 * 8.0 / (N - 1)))  # 125 Hz (quick) or 250 Hz simulation
    model = Panda(ee_frame=EEFrame.GRASP, finger_width=0.04)
    task = PickPlaceTask(model, N=N)
    z0 = task.observe(model.q_neutral, torch.zeros(7, dtype=D)).detach()
    t0 = time.perf_counter()
    warm = None
    u_init = torch.zeros(N, NU, dtype=D)
    if args.warm_start_N and args.warm_start_N < N:  # multi-resolution warm start (same task, coarser grid)
        coarse = PickPlaceTask(model, N=args.warm_start_N)
        rc = isls(coarse.f, z0, torch.zeros(coarse.N, NU, dtype=D), coarse.cost(), max_iter=30, tol=1e-6)
        u_init = _resample_controls(rc.u, N)
        warm = {"N": coarse.N, "iterations": rc.iterations, "converged": rc.converged, "cost": rc.cost,
                "time_s": time.perf_counter() - t0}  # fmt: skip
        del rc, coarse
    res = isls(task.f, z0, u_init, task.cost(), max_iter=6 if args.quick else 30, tol=1e-6)
    t_solve = time.perf_counter() - t0
    metrics: dict = {
        "N": N,
        "plan_rate_hz": 1.0 / task.dt,
        "state_dim": NX,
        "control_dim": NU,
        "isls": {
            "iterations": res.iterations,
            "converged": res.converged,
            "cost_history": res.history,
            "solve_time_s": t_solve,
            "iteration_time_s_mean": float(np.mean(res.times)) if res.times else None,
            "solver": "structured (no (N*31)^2 matrices)",
            "warm_start": warm,
        },
        "peak_rss_gb_after_solve": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2,
        "nominal_plan": {
            "z_grasp": float(res.x[task.t_grasp, 16]),
            "z_place_minus_grasp": float(res.x[task.t_place, 16] - res.x[task.t_grasp, 16]),
            "grasp_xy_error": float((res.x[task.t_grasp, 14:16] - task.obj_xy).norm()),
            "place_xy_error": float((res.x[task.t_place, 14:16] - task.place_xy).norm()),
        },
    }
    g = torch.Generator().manual_seed(args.seed)
    n_cfg = 1 if args.quick else 3
    runs, plots = [], []
    q_inits = [model.q_neutral + 0.3 * (2 * torch.rand(7, generator=g, dtype=D) - 1) for _ in range(n_cfg)]
    for qi in q_inits:  # (1) different initial configurations, same controller
        zs, obj = _run_sim(task, res, qi, gui=args.gui, substeps=substeps)
        runs.append(_summary(task, zs, obj))
        plots.append(("init", zs))
    metrics["initial_configurations"] = runs
    pushes = [(1.2, 1.6, (0.0, 0.0, 30.0)), (1.2, 1.6, (0.0, 0.0, -30.0))]
    runs = []
    for pu in pushes[: (1 if args.quick else 2)]:  # (2) pushes before grasping
        zs, obj = _run_sim(task, res, model.q_neutral, push=pu, gui=args.gui, substeps=substeps)
        runs.append({"push": {"t": pu[:2], "force": pu[2]}, **_summary(task, zs, obj)})
        plots.append(("push", zs))
    metrics["pushes"] = runs

    # (3) fast re-planning of k (Section 4.3.2): timing of the adaptation vs a full re-solve
    nominal = (task.place_xy.clone(), task.dh)
    scen = {"b_lower_at_t0": ((0.45, 0.25), -0.05, 0), "c_higher_on_the_fly": ((0.45, 0.25), 0.05, task.t_lift),
            "d_lower_t0_and_new_xy_on_the_fly": ((0.40, 0.32), -0.05, task.t_lift)}  # fmt: skip
    adapt_ms = []
    runs = {}
    for name, (xy, dh, t_sw) in list(scen.items())[: (2 if args.quick else 3)]:
        if name.startswith("d"):
            task.set_targets(nominal[0], dh)  # lower at t = 0 ...
            k_first = res.adapt(task.cost())
            task.set_targets(xy, dh)  # ... then a new x-y after grasping
        else:
            k_first = res.k
            task.set_targets(xy, dh)
        cost = task.cost()
        for _ in range(10):
            t1 = time.perf_counter()
            k_new = res.adapt(cost)
            adapt_ms.append(1e3 * (time.perf_counter() - t1))
        sched = [(0, k_first), (t_sw, k_new)] if t_sw > 0 else [(0, k_new)]
        zs, obj = _run_sim(task, res, model.q_neutral, k_schedule=sched, gui=args.gui, substeps=substeps)
        runs[name] = {"switch_step": t_sw, "place_xy": list(xy), **_summary(task, zs, obj, xy, dh)}
        plots.append((name, zs))
    task.set_targets(*nominal)
    metrics["replanning"] = runs
    metrics["adaptation_time_ms_median"] = float(np.median(adapt_ms))
    metrics["adaptation_time_ms_min"] = float(np.min(adapt_ms))
    metrics["adaptation_time_ms_max"] = float(np.max(adapt_ms))
    metrics["isls_full_solve_time_s"] = t_solve
    metrics["adaptation_speedup_vs_full_solve"] = t_solve / (1e-3 * float(np.median(adapt_ms)))
    metrics["thesis"] = {"plan_rate_hz": 50, "duration_s": 8, "state_dim": 31, "adaptation_goal_ms": 20}
    metrics["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2  # whole run
    metrics["memory_budget_gb"] = 4.0

    use_agg()
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 3, figsize=(15, 4.3))
    tt = np.arange(N) * task.dt
    for j, (lab, zs) in enumerate(plots):
        axs[0].plot(tt, zs[:, 16].numpy(), color=f"C{j}", label=lab)
        axs[1].plot(zs[:, 14].numpy(), zs[:, 15].numpy(), color=f"C{j}")
        axs[1].plot(float(zs[task.t_grasp, 14]), float(zs[task.t_grasp, 15]), "*", color=f"C{j}", ms=10)
    axs[0].plot(tt, res.x[:, 16].numpy(), "k--", label="nominal plan")
    for ax_t in (task.t_grasp, task.t_lift):
        axs[0].axvline(ax_t * task.dt, color="gray", ls=":")
    axs[0].set_xlabel("t [s]")
    axs[0].set_ylabel("end-effector z [m]")
    axs[0].legend(fontsize=6)
    axs[0].set_title("z: grasp heights differ, place = grasp + Δh")
    axs[1].plot(*task.obj_xy.tolist(), "ks", label="object")
    axs[1].plot(*task.place_xy.tolist(), "r^", label="place")
    axs[1].plot([], [], "*", color="gray", ms=10, label="grasp point (t = 3 s), colour = run")
    axs[1].set_xlabel("x [m]")
    axs[1].set_ylabel("y [m]")
    axs[1].legend(fontsize=7)
    axs[1].set_title("end-effector x-y paths")
    axs[2].semilogy(range(len(res.history)), res.history, "o-")
    axs[2].set_xlabel("iSLS iteration")
    axs[2].set_ylabel("cost")
    axs[2].set_title(
        f"iSLS ({res.iterations} it., {t_solve:.1f} s); adapt k: {metrics['adaptation_time_ms_median']:.2f} ms"
    )
    fig.suptitle("Section 4.4.2: Panda pick-and-place with iSLS memory feedback")
    save_results(args.out, NAME, metrics, fig)
    return metrics


if __name__ == "__main__":
    main()
