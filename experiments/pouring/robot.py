"""The pouring scene's Panda driven by an optimisation-based tracking controller (issue 15 item 5).

Not in the thesis, whose 3D study (Section 7.4.2) moves the pitcher kinematically; so does
:meth:`PouringScene.rollout_pose` (a stiff constraint pulls the pitcher to the commanded pose, the
Panda follows by IK). Here the Panda is a torque-controlled plant (:func:`load_torque_panda`, the
inertias of :class:`anticipatory.control.robots.panda.Panda`), the pitcher hangs from its grasp frame by a fixed
constraint, and the controller is:

* a joint-space LQT (Eqs. 2.6-2.7 by the Riccati recursion, :func:`anticipatory.control.lqt.riccati_lqt`) on the
  double integrator ``q̈ = u`` at the control rate, tracking a joint reference ``q_ref`` (positions
  and finite-difference velocities); it returns a nominal ``x̂, û`` and gains ``K_t``;
* at every physics step ``u = û_t + K_t (x − x̂(t))`` (``x̂(t)`` the double integrator's exact
  motion inside the control interval) and computed torque ``τ = M(q) u + C(q, q̇) q̇ + g(q)``
  (Eq. 2.8, MuJoCo's model of the *arm alone*: the pitcher and the spheres are a payload the model
  does not know, as a real controller would not), clipped to the URDF effort limits.

:func:`joint_reference` turns a 6-D hand trajectory into ``q_ref`` with the same PyBullet IK calls,
rest posture and warm start as the kinematic mode, so kinematic and controlled episodes of one hand
trajectory differ only in the controller and the dynamics. :meth:`JointLQTTracker.predicted_pitcher`
is the differentiable prediction (torch, through the LQT and the Panda's forward kinematics) of
the pitcher pose over the pour that :mod:`anticipatory.experiments.pouring.learn_through` trains on.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from anticipatory.control.lqt import riccati_lqt
from anticipatory.control.robots.panda import EEFrame, Panda

__all__ = ["JointLQTTracker", "TrackedPanda", "joint_reference", "pitcher_from_grasp_frame"]

D = torch.float64
_GRASP_LINK = 11  # panda_grasptarget in pybullet_data's panda.urdf (the kinematic mode's IK link)


def _control_times(config) -> np.ndarray:
    """Times of the control steps of an episode's trajectory phase (s), as in ``_episode``."""
    dt = config.step_dt
    return np.arange(0, int(round(config.duration / dt)), config.control_every) * dt


def joint_reference(ee: np.ndarray, grasp: float, config, sweeps: int = 3) -> np.ndarray:
    """Joint reference ``(K, 7)`` at the control steps for the 6-D hand trajectory ``ee`` (T, 6).

    PyBullet's null-space IK on the grasp frame inside the joint limits, with the robot at
    ``config.robot_base`` holding the handle as ``config.robot_grasp`` says, warm-started from the
    previous step (the first from the rest posture), ``sweeps`` IK calls per step (the first step
    ten times as many). Use ``robot_grasp="side"``: the "behind" grasp is out of the Panda's
    joint limits for most tilts (see :class:`PouringConfig`).
    """
    import pybullet as p
    import pybullet_data

    from anticipatory.experiments.pouring.scene import (
        REST_POSTURES,
        check_traj,
        grasp_local,
        interpolator,
        mat_to_quat,
        pitcher_pose_from_ee,
    )

    at = interpolator(check_traj(ee, "ee", 6), config.duration)
    g = grasp_local(grasp, config)
    model = Panda()
    lo, hi = model.q_min.tolist(), model.q_max.tolist()
    rest = list(REST_POSTURES[config.robot_grasp])
    limits = {"lowerLimits": lo + [0.0, 0.0], "upperLimits": hi + [0.04, 0.04],
              "jointRanges": [b - a for a, b in zip(lo, hi)] + [0.04, 0.04], "restPoses": rest + [0.0, 0.0]}
    cid = p.connect(p.DIRECT)
    try:
        robot = p.loadURDF(pybullet_data.getDataPath() + "/franka_panda/panda.urdf", list(config.robot_base),
                           useFixedBase=True, physicsClientId=cid)  # fmt: skip
        for j, qj in enumerate(rest):
            p.resetJointState(robot, j, qj, physicsClientId=cid)
        out = []
        for k, t_s in enumerate(_control_times(config)):
            pos, R = pitcher_pose_from_ee(at(t_s), grasp, config)
            hand_pos, hand_q = pos + R @ g, mat_to_quat(R @ config.grasp_rotation)
            # null-space IK inside the limits, then plain damped least squares from there: the
            # null-space variant stops ~5 mm short (measured), the plain one converges from nearby
            n_null = sweeps * (10 if k == 0 else 1)
            for i in range(n_null + 2):
                kw = limits if i < n_null else {}
                q = p.calculateInverseKinematics(robot, _GRASP_LINK, list(hand_pos), list(hand_q), **kw,
                                                 maxNumIterations=100, residualThreshold=1e-6,
                                                 physicsClientId=cid)  # fmt: skip
                for j in range(7):
                    p.resetJointState(robot, j, q[j], physicsClientId=cid)
            out.append(q[:7])
        return np.asarray(out, dtype=np.float64)
    finally:
        p.disconnect(physicsClientId=cid)


def pitcher_from_grasp_frame(pos: Tensor, R: Tensor, grasp: float, config) -> tuple[Tensor, Tensor]:
    """Pitcher base pose held by a grasp frame at ``pos (*B, 3)``, ``R (*B, 3, 3)`` (world), torch.

    The hand holds the handle point ``g`` with ``R_hand = R_pitcher R_grasp`` (see
    :func:`anticipatory.experiments.pouring.scene.ee_pose_from_tilt`), so ``R_pitcher = R_hand R_graspᵀ`` and
    ``p_pitcher = p_hand − R_pitcher g``.
    """
    from anticipatory.experiments.pouring.scene import grasp_local

    Rg = torch.as_tensor(config.grasp_rotation, dtype=pos.dtype)
    g = torch.as_tensor(grasp_local(grasp, config), dtype=pos.dtype)
    Rp = R @ Rg.T
    return pos - (Rp @ g.unsqueeze(-1)).squeeze(-1), Rp


class JointLQTTracker:
    """Joint-space LQT tracking of ``q_ref`` (K, 7) on ``q̈ = u`` with control period ``dt``.

    Cost (Eq. 2.6, block diagonal): ``Σ_t ‖q_t − q_ref,t‖²_{w_q} + ‖q̇_t − q̇_ref,t‖²_{w_dq} +
    ‖u_t‖²_{w_u}`` with ``q̇_ref`` by central differences; the start state is ``[q_ref,0, 0]``.
    ``w_q/w_u = 1.6e5`` gives a position bandwidth of about ``(w_q/w_u)^{1/4} = 20`` rad/s: fast
    against the pour (seconds), slow against the 60 Hz control rate. Everything is torch and
    differentiable in ``q_ref`` (``predicted``); ``acceleration`` is the numpy feedback law for the plant.
    """

    def __init__(self, q_ref: Tensor | np.ndarray, dt: float, w_q: float = 1.6e5, w_dq: float = 1e2,
                 w_u: float = 1.0) -> None:
        q_ref = torch.as_tensor(q_ref, dtype=D)
        if q_ref.ndim != 2 or q_ref.shape[1] != 7 or q_ref.shape[0] < 2:
            raise ValueError(f"q_ref must be (K >= 2, 7), got {tuple(q_ref.shape)}")
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive float, got {dt!r}")
        self.dt, self.K = float(dt), q_ref.shape[0]
        I7, Z7 = torch.eye(7, dtype=D), torch.zeros(7, 7, dtype=D)
        self.A = torch.cat([torch.cat([I7, dt * I7], 1), torch.cat([Z7, I7], 1)], 0)
        self.B = torch.cat([0.5 * dt**2 * I7, dt * I7], 0)
        dq_ref = torch.cat([(q_ref[1:2] - q_ref[:1]), 0.5 * (q_ref[2:] - q_ref[:-2]), q_ref[-1:] - q_ref[-2:-1]]) / dt
        T = self.K - 1
        x_d = torch.cat([q_ref[1:], dq_ref[1:]], 1)
        Q = torch.diag(torch.cat([torch.full((7,), w_q, dtype=D), torch.full((7,), w_dq, dtype=D)]))
        R = w_u * I7
        self.plan = riccati_lqt(self.A, self.B, Q.expand(T, 14, 14), R.expand(T, 7, 7), x_d, horizon=T)
        self.x0 = torch.cat([q_ref[0], torch.zeros(7, dtype=D)])
        self.x_hat, self.u_hat = self.plan.rollout(self.A, self.B, self.x0, T)  # (K, 14), (K-1, 7)
        self._np = None

    def predicted(self) -> tuple[Tensor, Tensor]:
        """The LQT's nominal joint trajectory ``x̂ (K, 14)`` and accelerations ``û (K−1, 7)`` (torch)."""
        return self.x_hat, self.u_hat

    def predicted_grasp_frame(self, config, model: Panda | None = None) -> tuple[Tensor, Tensor]:
        """Grasp-frame pose over the plan, world frame: positions ``(K, 3)``, rotations ``(K, 3, 3)``."""
        pose = (model or Panda(ee_frame=EEFrame.GRASP)).fk(self.x_hat[:, :7])
        return pose.position + torch.as_tensor(config.robot_base, dtype=D), pose.rotation

    def predicted_pitcher(self, grasp: float, config, model: Panda | None = None) -> tuple[Tensor, Tensor]:
        """Pitcher pose over the plan, world frame: positions ``(K, 3)`` and rotations ``(K, 3, 3)``."""
        return pitcher_from_grasp_frame(*self.predicted_grasp_frame(config, model), grasp, config)

    def acceleration(self, t_s: float, q: np.ndarray, dq: np.ndarray) -> np.ndarray:
        """Feedback law ``u = û_k + K_k (x − x̂(t))`` at trajectory time ``t_s`` (s), numpy ``(7,)``.

        ``t_s < 0`` (the scene's settle phase) regulates to the start state, ``u = K_0 (x − x̂_0)``;
        after the reference, ``u = K_{T−1} (x − x̂_T)`` holds its last state.
        """
        if self._np is None:
            self._np = (self.x_hat.detach().numpy(), self.u_hat.detach().numpy(), self.plan.K.detach().numpy())
        xh, uh, Kg = self._np
        x = np.concatenate([q, dq])
        if t_s < 0.0:  # settle phase (before the trajectory): regulate to the start state
            return Kg[0] @ (x - xh[0])
        k = min(int(t_s / self.dt + 1e-9), self.K - 1)
        if k >= self.K - 1:  # after the reference: hold its last state
            return Kg[-1] @ (x - xh[-1])
        tau = t_s - k * self.dt
        u = uh[k]
        ref = np.concatenate([xh[k, :7] + tau * xh[k, 7:] + 0.5 * tau**2 * u, xh[k, 7:] + tau * u])
        return u + Kg[k] @ (x - ref)


class TrackedPanda:
    """A ``drive`` for :meth:`PouringScene.rollout_driven`: the torque-controlled Panda under a tracker.

    Args:
        tracker: a :class:`JointLQTTracker` (its ``dt`` must be the scene's control period).
        grasp: grasp height on the handle in [0, 1].
        config: the scene's :class:`PouringConfig` (robot base, control rate, duration).

    After the episode, ``measured`` holds the joint positions at the control steps ``(n, 7)``,
    ``hand_error`` the grasp-frame position error to the LQT's plan there (m), ``summary()`` both
    condensed with the torque clipping.
    """

    def __init__(self, tracker: JointLQTTracker, grasp: float, config) -> None:
        if abs(tracker.dt - 1.0 / config.control_hz) > 1e-9:
            raise ValueError(f"tracker.dt ({tracker.dt}) must be the control period 1/{config.control_hz}")
        self.tracker, self.grasp, self.config = tracker, float(grasp), config
        self.model = Panda(ee_frame=EEFrame.GRASP)
        with torch.no_grad():  # one FK pass: the grasp-frame reference and the pitcher poses it implies
            hand_pos, hand_R = tracker.predicted_grasp_frame(config, self.model)
            pos, R = pitcher_from_grasp_frame(hand_pos, hand_R, grasp, config)
        self._hand_ref = hand_pos.numpy()
        self._pos, self._R = pos.numpy(), R.numpy()
        moving = np.flatnonzero(np.any(np.abs(self._pos - self._pos[-1]) > 1e-9, axis=1)
                                | np.any(np.abs(self._R - self._R[-1]) > 1e-9, axis=(1, 2)))  # fmt: skip
        self.t_const = (int(moving[-1]) + 1) * tracker.dt if moving.size else 0.0
        self.measured: list[np.ndarray] = []
        self.hand_error: list[float] = []

    def pose_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        k = min(max(int(t_s / self.tracker.dt + 1e-9), 0), self._pos.shape[0] - 1)
        return self._pos[k], self._R[k]

    def attach(self, scene) -> None:
        """Load the torque-controlled Panda at the reference's start and hang the pitcher from it."""
        import pybullet as p

        from anticipatory.experiments.panda_scene import load_torque_panda

        c = scene._cid
        self._p, self._c = p, c
        self.robot = load_torque_panda(c, self.config.robot_base)
        for j in range(-1, p.getNumJoints(self.robot, physicsClientId=c)):
            p.setCollisionFilterGroupMask(self.robot, j, 0, 0, physicsClientId=c)  # as the kinematic mode
        q0 = self.tracker.x0[:7].numpy()
        for j in range(7):
            p.resetJointState(self.robot, j, float(q0[j]), 0.0, physicsClientId=c)
        # Replace the world constraint by one from the grasp link to the pitcher at their current
        # relative pose (frames relative to the link's and the pitcher's centres of mass).
        p.removeConstraint(scene._constraint, physicsClientId=c)
        ls = p.getLinkState(self.robot, _GRASP_LINK, computeForwardKinematics=True, physicsClientId=c)
        pc, qc = ls[0], ls[1]
        pp, qp = p.getBasePositionAndOrientation(scene._pitcher, physicsClientId=c)
        inv_p, inv_q = p.invertTransform(pc, qc)
        rel_p, rel_q = p.multiplyTransforms(inv_p, inv_q, pp, qp)
        scene._constraint = p.createConstraint(
            self.robot, _GRASP_LINK, scene._pitcher, -1, p.JOINT_FIXED, [0, 0, 0], rel_p, [0, 0, 0],
            parentFrameOrientation=rel_q, physicsClientId=c,
        )
        p.changeConstraint(scene._constraint, maxForce=10 * self.config.max_force, physicsClientId=c)
        self._lim = self.model.tau_max.numpy()
        self.measured, self.hand_error = [], []
        self._steps, self._saturated = 0, 0

    def _state(self) -> tuple[np.ndarray, np.ndarray]:
        st = self._p.getJointStates(self.robot, list(range(7)), physicsClientId=self._c)
        return np.array([s[0] for s in st]), np.array([s[1] for s in st])

    def before_step(self, t_s: float) -> None:
        q, dq = self._state()
        u = self.tracker.acceleration(t_s, q, dq)
        tau = self.model.inverse_dynamics(torch.as_tensor(q), torch.as_tensor(dq), torch.as_tensor(u)).numpy()
        self._steps += 1
        self._saturated += bool(np.any(np.abs(tau) > self._lim))
        tau = np.clip(tau, -self._lim, self._lim)
        self._p.setJointMotorControlArray(self.robot, list(range(7)), self._p.TORQUE_CONTROL, forces=tau.tolist(),
                                          physicsClientId=self._c)  # fmt: skip

    def joints(self) -> np.ndarray:
        q, _ = self._state()
        self.measured.append(q)
        k = min(len(self.measured) - 1, self.tracker.K - 1)
        ls = self._p.getLinkState(self.robot, _GRASP_LINK, computeForwardKinematics=True, physicsClientId=self._c)
        self.hand_error.append(float(np.linalg.norm(np.asarray(ls[4]) - self._hand_ref[k])))
        return q

    def summary(self) -> dict:
        """Tracking statistics of the last episode: grasp-frame error to the LQT's plan (mean, max, mm),
        fraction of physics steps with a clipped torque, joint-limit margin of the measured joints (rad)."""
        m = np.asarray(self.measured)
        lo, hi = self.model.q_min.numpy(), self.model.q_max.numpy()
        return {
            "hand_error_mean_mm": 1e3 * float(np.mean(self.hand_error)) if self.hand_error else None,
            "hand_error_max_mm": 1e3 * float(np.max(self.hand_error)) if self.hand_error else None,
            "torque_clipped_fraction": self._saturated / max(self._steps, 1),
            "joint_limit_margin_rad": float(np.min(np.minimum(m - lo, hi - m))) if m.size else None,
        }
