"""Ball-in-box with the Panda in PyBullet (Section 6.2.6, Table 6.2, Fig. 6.9).

Setup. The torque-controlled Panda of :class:`anticipatory.experiments.panda_scene.PandaScene` (plant inertias
identical to the controller's MuJoCo model :class:`anticipatory.control.robots.panda.Panda`) carries a ball
(radius 2 cm, 50 g, held at the ``panda_grasptarget`` frame by a fixed constraint — the gripper is
not simulated) and must drop it into an open box (14 cm × 14 cm inside, 8 cm walls) whose position
is the context ``s ∈ R³``. The scene is cluttered by a 34 cm high wall between the table region
(boxes on the floor, ``y ∈ [−0.32, −0.08]``) and a 20 cm pedestal on the left (``y ≈ 0.38``) that
carries the box in the second mode. **Joint viscous damping (0.5 N m s/rad) and Coulomb friction
(0.8 N m) act in the simulation but not in the controller's model** — the unmodelled perturbation
of Section 6.2.6 — and the ball's weight is unmodelled too.

Scripted demonstrator (stands in for kinesthetic teaching). Each demonstration is an end-effector
(grasp-frame) position trajectory for a fixed box position: a clamped cubic spline through
waypoints — the start pose, a via point, and a release point 12 cm above the box centre:

- mode 1 (box on the floor, position drawn uniformly in ``x ∈ [0.45, 0.62]``,
  ``y ∈ [−0.32, −0.08]``): the via point lies half-way, 8 cm below the straight line;
- mode 2 (box on the pedestal at ``(0.45, 0.38, 0.20)`` with only ±4 mm variation — "no
  variations" in the thesis): the via point lifts the hand 5 cm over the start height above the
  wall.

Human-like variation: via points jittered by N(0, (4 mm)²) per axis, the via time at 0.475 of the
movement (optionally drawn uniformly in ``0.475 ± j`` with ``--timing-jitter j``), the recording length varies
by ±10 % (so the demonstrations have different lengths and are aligned by linear interpolation,
Section 7.4.2), and a smooth tremor of 1 mm amplitude. 10 demonstrations in mode 1 and 6 in
mode 2 (16 in all, as in the thesis); mixture coefficients by demonstration counts.

Model and controllers. One Gaussian over ``[s, w]`` per mode (12 RBFs per dimension, 3 position
dimensions), combined into a 2-component GMM (``ProMP.fit(..., labels=...)``). The ProMP lives in
task space, so both controllers run on the operational-space model of the position task:
``Λ = (J M⁻¹ Jᵀ)⁻¹``, ``h = Λ (J M⁻¹ c − J̇ q̇) + J̄ᵀ g`` with ``J̄ = M⁻¹ Jᵀ Λ`` (``c = C q̇``;
Eq. 6.16's ``C q̇_d`` is approximated by the Coriolis force at the current velocity, folded into
``h``). The task force ``F`` of the proposed controller (``Σ_q = 1e-5 I``, ``Σ_q̇ = 1e-3 I``,
``K = 1e3 I``, ``D = 3√1e3 I``) or of the original controller (inverse dynamics
``F = Λ ẍ + h``) is mapped to ``τ = Jᵀ F + (I − Jᵀ J̄ᵀ) τ₀`` with the nullspace regulator
``τ₀ = c + g + K_n (q₀ − q) − D_n q̇`` towards the initial configuration (``K_n = 20``,
``D_n = 2√20``). Control at 1 kHz (``--quick``: 100 Hz, torque held between control steps).

Protocol. Experiment 1: static contexts 1 (box on the floor) and 2 (box on the pedestal), original
vs proposed. The ball is released at the end of the movement, the controller holds the final
reference for 1.5 s, success = the ball comes to rest inside the box without a robot collision.
Experiment 2: the box moves during the execution from position 1 (pedestal) to 2 (floor) at
``t = 0.35 T`` and to 3 (floor) at ``t = 0.65 T`` (T = movement duration); recorded: the selected
mode, the reference ``Φ μ_{w|s}`` and the stiffness ratio ``det K̃ / det K`` (Fig. 6.9, right).

Tracking error (Table 6.2): the thesis does not define its unit; reported here are
``sum_t ||x_t − x_ref,t||²`` over the 1 kHz control samples in cm² (``tracking_error``), and the RMS
error in mm; ``x_ref`` is the selected mode's context-conditioned mean ``Φ μ_{w|s}``.

A timing jitter dominates the demonstrations' context-independent variance in the middle of the
movement; there the proposed controller then becomes compliant along the path (``det K̃ / det K``
drops to ~1 %), so under friction it lags the mean reference and the error ratio of Table 6.2
falls: with ``--timing-jitter 0.025`` the ratio original/proposed is ~50 in context 1 (instead of
~700 without jitter) — see ``ratio_original_over_proposed`` in the JSON.

Run: ``python -m anticipatory.experiments.impedance.ball_in_box [--quick] [--out DIR] [--seed N] [--gui]
[--timing-jitter F]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import pybullet as p
import torch
from scipy.interpolate import CubicSpline

from anticipatory.experiments.common import experiment_parser, save_results, single_threaded, use_agg
from anticipatory.experiments.panda_scene import PandaScene
from anticipatory.lfd.impedance import OriginalProMPController, ProbabilisticImpedanceController
from anticipatory.lfd.promp import ProMP

__all__ = ["main", "scripted_demonstrations", "BallInBoxScene", "run_episode"]

NAME = "ball_in_box"
F64 = torch.float64
BOX_INNER, BOX_WALL_H, BOX_WALL_T = 0.14, 0.08, 0.01
WALL_CENTER, WALL_HALF = (0.5, 0.13, 0.17), (0.2, 0.02, 0.17)
PEDESTAL_CENTER, PEDESTAL_HALF = (0.45, 0.38, 0.1), (0.12, 0.12, 0.1)
MODE2_BOX = np.array([0.45, 0.38, 0.20])
RELEASE_HEIGHT = 0.12
GRASP_LINK = 11
N_MOVABLE = 9  # 7 arm joints + 2 fingers (PyBullet's calculateJacobian wants all movable joints)


# ---------------------------------------------------------------------------------------------
# demonstrations
# ---------------------------------------------------------------------------------------------
def scripted_demonstrations(
    x0: np.ndarray,
    rng: np.random.Generator,
    n_mode1: int = 10,
    n_mode2: int = 6,
    n_samples: int = 400,
    timing_jitter: float = 0.0,
) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Grasp-frame position demonstrations (see the module docstring); the via time is
    ``0.475 ± timing_jitter`` (uniform) of the movement.

    Returns:
        a list of ``(T_i, 3)`` trajectories, contexts ``(N, 3)`` (box positions), labels ``(N,)``.
    """
    demos, ctx, labels = [], [], []
    for i in range(n_mode1 + n_mode2):
        mode = 0 if i < n_mode1 else 1
        if mode == 0:
            box = np.array([rng.uniform(0.45, 0.62), rng.uniform(-0.32, -0.08), 0.0])
        else:
            box = MODE2_BOX + np.array([*rng.uniform(-0.004, 0.004, 2), 0.0])
        goal = box + np.array([0.0, 0.0, BOX_WALL_H + RELEASE_HEIGHT])
        if mode == 0:
            via = 0.5 * (x0 + goal) + np.array([0.0, 0.0, -0.08])
        else:
            via = np.array([0.5 * (x0[0] + goal[0]), WALL_CENTER[1], x0[2] + 0.05])
        via = via + 0.004 * rng.normal(size=3)
        t_via = 0.475 + rng.uniform(-timing_jitter, timing_jitter)
        T = int(round(n_samples * rng.uniform(0.9, 1.1)))
        z = np.linspace(0.0, 1.0, T)
        spline = CubicSpline([0.0, t_via, 1.0], np.stack([x0, via, goal]), bc_type="clamped")
        tremor = 0.001 * np.sin(2 * np.pi * (rng.uniform(2, 4, 3)[None] * z[:, None] + rng.uniform(0, 1, 3)))
        tremor *= np.sin(np.pi * z)[:, None]  # vanishes at start and end
        demos.append(spline(z) + tremor)
        ctx.append(box)
        labels.append(mode)
    return demos, np.stack(ctx), np.array(labels)


# ---------------------------------------------------------------------------------------------
# scene
# ---------------------------------------------------------------------------------------------
class BallInBoxScene:
    """PandaScene plus wall, pedestal, a movable box and an attached ball (PyBullet DIRECT/GUI)."""

    def __init__(self, dt: float, gui: bool = False, joint_damping: float = 0.5, joint_friction: float = 0.8):
        self.scene = PandaScene(
            gui=gui, dt=dt, joint_damping=joint_damping, joint_friction=joint_friction, ee_frame="panda_grasptarget"
        )
        self.client = self.scene.client
        self.robot = self.scene.robot
        cid = self.client
        self.wall = self._static_box(WALL_CENTER, WALL_HALF, (0.4, 0.4, 0.4, 1))
        self.pedestal = self._static_box(PEDESTAL_CENTER, PEDESTAL_HALF, (0.6, 0.5, 0.4, 1))
        # open box: bottom + 4 walls, one static multibody
        h, t, a = BOX_WALL_H, BOX_WALL_T, BOX_INNER / 2
        parts = [((0, 0, t / 2), (a + t, a + t, t / 2))]
        for sx, sy in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            off = (sx * (a + t / 2), sy * (a + t / 2), h / 2)
            half = (t / 2, a + t, h / 2) if sx else (a + t, t / 2, h / 2)
            parts.append((off, half))
        cols = [p.createCollisionShape(p.GEOM_BOX, halfExtents=hx, physicsClientId=cid) for _, hx in parts]
        vis = [
            p.createVisualShape(p.GEOM_BOX, halfExtents=hx, rgbaColor=(0.2, 0.6, 0.9, 1), physicsClientId=cid)
            for _, hx in parts
        ]
        self.box = p.createMultiBody(
            baseMass=0,
            baseCollisionShapeIndex=cols[0],
            baseVisualShapeIndex=vis[0],
            basePosition=(1.0, 1.0, 0.0),
            linkMasses=[0] * 4,
            linkCollisionShapeIndices=cols[1:],
            linkVisualShapeIndices=vis[1:],
            linkPositions=[o for o, _ in parts[1:]],
            linkOrientations=[(0, 0, 0, 1)] * 4,
            linkInertialFramePositions=[(0, 0, 0)] * 4,
            linkInertialFrameOrientations=[(0, 0, 0, 1)] * 4,
            linkParentIndices=[0] * 4,
            linkJointTypes=[p.JOINT_FIXED] * 4,
            linkJointAxis=[(0, 0, 1)] * 4,
            physicsClientId=cid,
        )
        bcol = p.createCollisionShape(p.GEOM_SPHERE, radius=0.02, physicsClientId=cid)
        bvis = p.createVisualShape(p.GEOM_SPHERE, radius=0.02, rgbaColor=(0.9, 0.2, 0.2, 1), physicsClientId=cid)
        self.ball = p.createMultiBody(0.05, bcol, bvis, basePosition=(0, 0, 1), physicsClientId=cid)
        for link in range(-1, p.getNumJoints(self.robot, physicsClientId=cid)):
            p.setCollisionFilterPair(self.robot, self.ball, link, -1, 0, physicsClientId=cid)
        self.constraint: int | None = None
        self.obstacles = [self.wall, self.pedestal, self.box]

    def _static_box(self, center, half, rgba) -> int:
        cid = self.client
        col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=rgba, physicsClientId=cid)
        return p.createMultiBody(0, col, vis, basePosition=center, physicsClientId=cid)

    def set_box(self, pos: np.ndarray) -> None:
        p.resetBasePositionAndOrientation(self.box, tuple(map(float, pos)), (0, 0, 0, 1), physicsClientId=self.client)

    def attach_ball(self) -> None:
        pos = p.getLinkState(self.robot, GRASP_LINK, computeForwardKinematics=True, physicsClientId=self.client)[4]
        p.resetBasePositionAndOrientation(self.ball, pos, (0, 0, 0, 1), physicsClientId=self.client)
        self.constraint = p.createConstraint(
            self.robot,
            GRASP_LINK,
            self.ball,
            -1,
            p.JOINT_FIXED,
            (0, 0, 0),
            (0, 0, 0),
            (0, 0, 0),
            physicsClientId=self.client,
        )

    def release_ball(self) -> None:
        if self.constraint is not None:
            p.removeConstraint(self.constraint, physicsClientId=self.client)
            self.constraint = None

    def ball_position(self) -> np.ndarray:
        return np.array(p.getBasePositionAndOrientation(self.ball, physicsClientId=self.client)[0])

    def in_collision(self) -> bool:
        return any(len(p.getContactPoints(self.robot, ob, physicsClientId=self.client)) > 0 for ob in self.obstacles)

    def task_state(self, q: np.ndarray, dq: np.ndarray):
        """Grasp-frame position x (3,), velocity ẋ (3,), Jacobian J (3, 7) and J̇q̇ (3,) (PyBullet
        kinematics of the plant's URDF; J̇q̇ by a forward difference of J along q̇)."""
        cid = self.client

        def jac(qq):
            pos = list(qq) + [self.scene.model.finger_width] * 2
            lin, _ = p.calculateJacobian(
                self.robot, GRASP_LINK, (0, 0, 0), pos, [0.0] * N_MOVABLE, [0.0] * N_MOVABLE, physicsClientId=cid
            )
            return np.asarray(lin)[:, :7]

        J = jac(q)
        eps = 1e-6
        Jdq = (jac(q + eps * dq) - J) / eps @ dq
        x = np.array(p.getLinkState(self.robot, GRASP_LINK, computeForwardKinematics=True, physicsClientId=cid)[4])
        return x, J @ dq, J, Jdq

    def close(self) -> None:
        self.scene.close()


# ---------------------------------------------------------------------------------------------
# episodes
# ---------------------------------------------------------------------------------------------
def _box_in(ball: np.ndarray, box: np.ndarray) -> bool:
    d = ball - box
    return bool(abs(d[0]) < BOX_INNER / 2 and abs(d[1]) < BOX_INNER / 2 and -0.01 < d[2] < BOX_WALL_H)


def run_episode(
    world: BallInBoxScene,
    controller: Any,
    q0: np.ndarray,
    box_schedule: Any,
    duration: float,
    control_dt: float,
    hold: float = 1.5,
    kn: float = 20.0,
) -> dict[str, Any]:
    """One execution: track for ``duration`` s, release the ball, hold for ``hold`` s.

    Args:
        box_schedule: ``box_schedule(t) -> (3,)`` box position (the context).
        control_dt: control period; the simulation runs ``control_dt / world.scene.dt`` substeps.

    Returns:
        dict of time series (``t``, ``x``, ``x_ref``, ``mode``, ``stiffness_ratio``, ``box``) and
        ``success``, ``collision``, ``ball_final``.
    """
    scene = world.scene
    model = scene.model
    sub = max(1, int(round(control_dt / scene.dt)))
    scene.reset(q0)
    world.set_box(box_schedule(0.0))
    world.attach_ball()
    q0t = torch.as_tensor(q0, dtype=F64)
    Kp_det = float(torch.det(controller.stiffness.to(F64)))
    n_ctrl = int(round((duration + hold) / control_dt))
    rec: dict[str, list] = {k: [] for k in ("t", "x", "x_ref", "mode", "stiffness_ratio", "box", "beliefs")}
    collision = False
    released = False
    kn_t, dn_t = kn, 2.0 * math.sqrt(kn)
    for k in range(n_ctrl):
        t = k * control_dt
        if not released and t >= duration:
            world.release_ball()
            released = True
        box = np.asarray(box_schedule(t), dtype=np.float64)
        world.set_box(box)
        q, dq = scene.get_joint_states()
        x, xd, J, Jdq = world.task_state(q, dq)
        qt, dqt = torch.from_numpy(q), torch.from_numpy(dq)
        M = model.mass_matrix(qt)
        g = model.gravity(qt)
        c = model.bias(qt, dqt) - g
        Jt = torch.from_numpy(J)
        MiJt = torch.linalg.solve(M, Jt.T)  # M⁻¹ Jᵀ (7, 3)
        Lam = torch.linalg.inv(Jt @ MiJt)  # Λ (3, 3): a 3x3 operational-space inertia
        Jbar = MiJt @ Lam  # dynamically consistent pseudo-inverse (7, 3)
        h = Lam @ (Jt @ torch.linalg.solve(M, c) - torch.from_numpy(Jdq)) + Jbar.T @ g
        out = controller(
            torch.from_numpy(x),
            torch.from_numpy(xd),
            t,
            torch.from_numpy(box),
            dynamics=(Lam, torch.zeros(3, 3, dtype=F64), h),
        )
        tau0 = c + g + kn_t * (q0t - qt) - dn_t * dqt
        tau = Jt.T @ out.u + (torch.eye(7, dtype=F64) - Jt.T @ Jbar.T) @ tau0
        scene.apply_torques(tau.numpy())
        scene.step(sub)
        collision = collision or world.in_collision()
        rec["t"].append(t)
        rec["x"].append(x)
        rec["x_ref"].append(out.q_ref.numpy())
        rec["mode"].append(int(out.mode))
        rec["beliefs"].append(out.beliefs.numpy())
        rec["stiffness_ratio"].append(float(torch.det(out.K)) / Kp_det if Kp_det != 0 else float("nan"))
        rec["box"].append(box)
    res = {k: np.asarray(v) for k, v in rec.items()}
    ball = world.ball_position()
    res["ball_final"] = ball
    res["collision"] = bool(collision)
    res["success"] = _box_in(ball, res["box"][-1]) and not collision
    return res


def _tracking(res: dict, duration: float, control_dt: float) -> dict[str, float]:
    m = res["t"] < duration
    err = res["x"][m] - res["x_ref"][m]
    sq = np.sum(err**2, axis=-1)
    # sum over 1 kHz samples (the thesis's control rate) in cm²
    return {
        "tracking_error": float(sq.sum() * (control_dt / 1e-3) * 1e4),
        "tracking_rms_mm": float(np.sqrt(sq.mean()) * 1e3),
        "final_error_mm": float(np.linalg.norm(err[-1]) * 1e3),
    }


@single_threaded
def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument(
        "--timing-jitter", type=float, default=0.0, help="demonstrator's via-time jitter (fraction of T)"
    )
    args = parser.parse_args(argv)
    if not (0.0 <= args.timing_jitter < 0.4):
        parser.error(f"--timing-jitter must be in [0, 0.4), got {args.timing_jitter}")
    use_agg()
    rng = np.random.default_rng(args.seed)
    control_dt = 0.01 if args.quick else 1e-3
    duration = 3.0 if args.quick else 6.0
    hold = 1.0 if args.quick else 1.5
    world = BallInBoxScene(dt=1e-3, gui=args.gui)
    try:
        q0 = world.scene.model.q_neutral.numpy().copy()
        world.scene.reset(q0)
        x0 = world.task_state(q0, np.zeros(7))[0]
        demos, ctx, labels = scripted_demonstrations(x0, rng, timing_jitter=args.timing_jitter)
        promp = ProMP(3, 12, duration=duration).fit(
            [torch.from_numpy(d) for d in demos],
            contexts=torch.from_numpy(ctx),
            weight_model="gmm",
            labels=labels,
            reg_covar=1e-6,
        )
        gains = {"stiffness": 1e3, "damping": 3 * math.sqrt(1e3), "sigma_q": 1e-5, "sigma_dq": 1e-3}
        ctls = {
            "proposed": ProbabilisticImpedanceController(promp, None, **gains),
            "original": OriginalProMPController(promp, None, **gains, dt=control_dt),
        }
        contexts = {
            "context_1": np.array([0.53, -0.2, 0.0]),  # box on the floor (mode 1)
            "context_2": MODE2_BOX.copy(),  # box on the pedestal (mode 2)
        }
        table: dict[str, Any] = {}
        runs: dict[str, Any] = {}
        for cname, box in contexts.items():
            for name, ctl in ctls.items():
                res = run_episode(world, ctl, q0, lambda t, b=box: b, duration, control_dt, hold=hold)
                runs[f"{name}_{cname}"] = res
                table[f"{name}_{cname}"] = {
                    **_tracking(res, duration, control_dt),
                    "success": res["success"],
                    "collision": res["collision"],
                    "modes_used": sorted(set(res["mode"].tolist())),
                }
        pos = [MODE2_BOX.copy(), np.array([0.5, -0.12, 0.0]), np.array([0.6, -0.27, 0.0])]

        def moving(t):
            return pos[0] if t < 0.35 * duration else (pos[1] if t < 0.65 * duration else pos[2])

        mov = run_episode(world, ctls["proposed"], q0, moving, duration, control_dt, hold=hold)
        runs["moving"] = mov
        in_move = mov["t"] < duration
        sr = mov["stiffness_ratio"][in_move]
        moving_res = {
            **_tracking(mov, duration, control_dt),
            "success": mov["success"],
            "collision": mov["collision"],
            "mode_sequence": [int(m) for i, m in enumerate(mov["mode"]) if i == 0 or m != mov["mode"][i - 1]],
            "stiffness_ratio_start": float(sr[0]),
            "stiffness_ratio_max": float(sr.max()),
            "stiffness_ratio_min": float(sr.min()),
            "stiffness_ratio_end": float(sr[-1]),
        }
    finally:
        world.close()
    ratio1 = table["original_context_1"]["tracking_error"] / max(table["proposed_context_1"]["tracking_error"], 1e-12)
    ratio2 = table["original_context_2"]["tracking_error"] / max(table["proposed_context_2"]["tracking_error"], 1e-12)
    metrics = {
        "quick": bool(args.quick),
        "seed": args.seed,
        "control_dt": control_dt,
        "duration": duration,
        "n_demos": len(demos),
        "timing_jitter": args.timing_jitter,
        "table_6_2": table,
        "thesis_table_6_2": {
            "original_context_1": 319.45,
            "proposed_context_1": 0.46,
            "original_context_2": 520.76,
            "proposed_context_2": 0.71,
        },
        "ratio_original_over_proposed": {"context_1": ratio1, "context_2": ratio2},
        "moving_box": moving_res,
        "claims": {
            "proposed_more_than_100x_lower": bool(ratio1 > 100 and ratio2 > 100),
            "proposed_succeeds_static": bool(
                table["proposed_context_1"]["success"] and table["proposed_context_2"]["success"]
            ),
            "original_fails_static": bool(
                not table["original_context_1"]["success"] and not table["original_context_2"]["success"]
            ),
            "moving_box_switches_mode_2_to_1": moving_res["mode_sequence"][:1] == [1]
            and moving_res["mode_sequence"][-1] == 0,
            "moving_box_success": bool(mov["success"]),
        },
    }
    fig = _plot(runs, demos, ctx, duration)
    save_results(args.out, NAME, metrics, fig)
    return metrics


def _plot(runs, demos, ctx, duration):
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(15, 4.5))
    ax1 = fig.add_subplot(1, 3, 1, projection="3d")
    ax2 = fig.add_subplot(1, 3, 2, projection="3d")
    ax3 = fig.add_subplot(1, 3, 3)
    for ax in (ax1, ax2):
        for d in demos:
            ax.plot(d[:, 0], d[:, 1], d[:, 2], color="orange", lw=0.6, alpha=0.6)
        ax.scatter(ctx[:, 0], ctx[:, 1], ctx[:, 2] + BOX_WALL_H, marker="x", color="orange")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("z")
    for cname, ls in (("context_1", "--"), ("context_2", "-")):
        for name, c in (("original", "tab:red"), ("proposed", "tab:blue")):
            x = runs[f"{name}_{cname}"]["x"]
            ax1.plot(x[:, 0], x[:, 1], x[:, 2], ls, color=c, label=f"{name} {cname}")
    ax1.set_title("Exp. 1: static contexts")
    ax1.legend(fontsize=7)
    mov = runs["moving"]
    ax2.plot(*mov["x"].T, color="tab:blue", label="proposed")
    ax2.plot(*mov["x_ref"].T, color="tab:green", lw=0.8, label="reference Φμ_w|s")
    ax2.plot(*mov["box"].T, "k.", ms=2, label="box")
    ax2.set_title("Exp. 2: moving box")
    ax2.legend(fontsize=7)
    m = mov["t"] < duration
    ax3.plot(mov["t"][m], mov["stiffness_ratio"][m], color="tab:blue")
    ax3.set_xlabel("t [s]")
    ax3.set_ylabel("det K̃ / det K")
    ax3.set_title("stiffness ratio (moving box)")
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    main()
