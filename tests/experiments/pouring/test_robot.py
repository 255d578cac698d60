"""The controller-driven pouring Panda (anticipatory.experiments.pouring.robot, issue 15 item 5)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from anticipatory.experiments.pouring.robot import JointLQTTracker, TrackedPanda, joint_reference
from anticipatory.experiments.pouring.scene import PouringConfig, PouringScene, ee_pose_from_tilt

D = torch.float64


def _tilt(T: int = 30, peak: float = 1.2) -> np.ndarray:
    return peak * np.sin(np.linspace(0.0, math.pi, T)) ** 2


def test_config_rejects_unknown_grasp():
    with pytest.raises(ValueError, match="robot_grasp"):
        PouringConfig(robot_grasp="above")


def test_side_grasp_is_a_rotation_with_the_approach_along_the_tilt_axis():
    R = PouringConfig(robot_grasp="side").grasp_rotation
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(R[:, 2], [0.0, 1.0, 0.0])  # hand z (approach) = pitcher +y (tilt axis)


def _reference(K: int = 8, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    base = torch.tensor([0.0, 0.0, 0.0, -1.5, 0.0, 1.5, 0.0], dtype=D)
    return base + 0.05 * torch.cumsum(torch.randn(K, 7, generator=g, dtype=D), 0)


def test_lqt_plan_equals_the_least_squares_solution():
    """The tracker's nominal equals the closed-form minimiser of its quadratic cost (numpy lstsq)."""
    q_ref = _reference()
    dt, w_q, w_dq, w_u = 0.05, 1e3, 1e1, 1.0
    tr = JointLQTTracker(q_ref, dt, w_q=w_q, w_dq=w_dq, w_u=w_u)
    K = q_ref.shape[0]
    A, B = tr.A.numpy(), tr.B.numpy()
    qr = q_ref.numpy()
    dqr = np.gradient(qr, dt, axis=0, edge_order=1)
    dqr[0], dqr[-1] = (qr[1] - qr[0]) / dt, (qr[-1] - qr[-2]) / dt
    x0 = np.concatenate([qr[0], np.zeros(7)])
    T = K - 1
    # x_{t} = A^t x0 + sum_{s<t} A^{t-1-s} B u_s, stacked for t = 1..T
    Su = np.zeros((14 * T, 7 * T))
    Sx = np.zeros((14 * T, 14))
    for t in range(1, T + 1):
        Sx[14 * (t - 1) : 14 * t] = np.linalg.matrix_power(A, t)
        for s in range(t):
            Su[14 * (t - 1) : 14 * t, 7 * s : 7 * (s + 1)] = np.linalg.matrix_power(A, t - 1 - s) @ B
    w = np.tile(np.r_[np.full(7, math.sqrt(w_q)), np.full(7, math.sqrt(w_dq))], T)
    xd = np.concatenate([np.r_[qr[t], dqr[t]] for t in range(1, K)])
    M = np.vstack([w[:, None] * Su, math.sqrt(w_u) * np.eye(7 * T)])
    rhs = np.r_[w * (xd - Sx @ x0), np.zeros(7 * T)]
    u = np.linalg.lstsq(M, rhs, rcond=None)[0]
    x = (Sx @ x0 + Su @ u).reshape(T, 14)
    np.testing.assert_allclose(tr.u_hat.numpy(), u.reshape(T, 7), atol=1e-8)
    np.testing.assert_allclose(tr.x_hat[1:].numpy(), x, atol=1e-10)


def test_feedback_law_on_the_nominal_returns_the_nominal_control():
    q_ref = _reference()
    tr = JointLQTTracker(q_ref, 0.05)
    xh, uh = tr.x_hat.numpy(), tr.u_hat.numpy()
    for k in (0, 3, 6):
        for tau in (0.0, 0.02):
            t = k * 0.05 + tau
            ref_q = xh[k, :7] + tau * xh[k, 7:] + 0.5 * tau**2 * uh[k]
            ref_dq = xh[k, 7:] + tau * uh[k]
            np.testing.assert_allclose(tr.acceleration(t, ref_q, ref_dq), uh[k], atol=1e-9)


def test_predicted_pitcher_gradient_matches_finite_differences():
    cfg = PouringConfig(robot_grasp="side")
    q_ref = _reference(K=6)
    g = torch.Generator().manual_seed(1)
    W = torch.randn(6, 3, generator=g, dtype=D)

    def f(q):
        p, R = JointLQTTracker(q, 1 / 60).predicted_pitcher(0.5, cfg)
        return (W * p).sum() + R[:, 0, 2].sum()

    q = q_ref.clone().requires_grad_(True)
    f(q).backward()
    v = torch.randn(q_ref.shape, generator=g, dtype=D)
    h = 1e-6
    fd = (f(q_ref + h * v) - f(q_ref - h * v)) / (2 * h)
    assert float((q.grad * v).sum()) == pytest.approx(float(fd), rel=1e-6, abs=1e-9)


def test_tracker_rejects_bad_input():
    with pytest.raises(ValueError, match="q_ref"):
        JointLQTTracker(torch.zeros(5, 6, dtype=D), 0.1)
    with pytest.raises(ValueError, match="dt"):
        JointLQTTracker(torch.zeros(5, 7, dtype=D), 0.0)
    cfg = PouringConfig(robot_grasp="side")
    with pytest.raises(ValueError, match="control period"):
        TrackedPanda(JointLQTTracker(torch.zeros(5, 7, dtype=D), 0.1), 0.5, cfg)


def test_joint_reference_reaches_the_hand_poses_inside_the_limits():
    """PyBullet's own forward kinematics of the reference puts the grasp frame on the commanded hand."""
    import pybullet as p
    import pybullet_data

    from anticipatory.control.robots.panda import Panda
    from anticipatory.experiments.pouring.scene import grasp_local, pitcher_pose_from_ee

    cfg = PouringConfig(robot_grasp="side", duration=1.0, with_robot=False)
    ee = ee_pose_from_tilt(_tilt(), 0.5, cfg)
    q = joint_reference(ee, 0.5, cfg, sweeps=2)
    assert q.shape == (60, 7)
    pa = Panda()
    assert np.all(q >= pa.q_min.numpy() - 1e-6) and np.all(q <= pa.q_max.numpy() + 1e-6)
    cid = p.connect(p.DIRECT)
    try:
        robot = p.loadURDF(pybullet_data.getDataPath() + "/franka_panda/panda.urdf", list(cfg.robot_base),
                           useFixedBase=True, physicsClientId=cid)  # fmt: skip
        times = np.linspace(0.0, cfg.duration, ee.shape[0])
        errs = []
        for k in range(0, 60, 6):
            for j in range(7):
                p.resetJointState(robot, j, q[k, j], physicsClientId=cid)
            pose6 = np.array([np.interp(k / 60, times, ee[:, d]) for d in range(6)])
            pos, R = pitcher_pose_from_ee(pose6, 0.5, cfg)
            ls = p.getLinkState(robot, 11, computeForwardKinematics=True, physicsClientId=cid)
            errs.append(np.linalg.norm(np.asarray(ls[4]) - (pos + R @ grasp_local(0.5, cfg))))
    finally:
        p.disconnect(physicsClientId=cid)
    assert max(errs) < 2e-3


def test_driven_episode_tracks_the_plan_and_conserves_the_spheres():
    cfg = PouringConfig(robot_grasp="side", n_full=12, mug_full=6, duration=1.5, tail=0.3, with_robot=False)
    ee = ee_pose_from_tilt(_tilt(peak=0.6), 0.5, cfg)
    tr = JointLQTTracker(joint_reference(ee, 0.5, cfg, sweeps=1), 1 / cfg.control_hz)
    with PouringScene(cfg) as scene:
        out = scene.rollout_driven(TrackedPanda(tr, 0.5, cfg), 12, 0.5, seed=3)
    assert out.in_mug + out.in_pitcher + out.spilled == 12
    assert out.tracking["hand_error_mean_mm"] < 10.0
    assert out.tracking["joint_limit_margin_rad"] > 0.0
    assert out.joint_trajectory.shape[1] == 7


def test_task_rejects_unknown_execution():
    from anticipatory.experiments.pouring.task import PouringTask

    with pytest.raises(ValueError, match="execution"):
        PouringTask(dims=3, quick=True, execution="teleport")


@pytest.mark.slow
def test_pouring_controlled_quick(tmp_path):
    import json

    from anticipatory.experiments.pouring.controlled import main

    main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "pouring_controlled.json").read_text())
    row = data["rows"][0]
    assert row["hand_error_mean_mm"] < 10.0 and row["joint_limit_margin_rad"] > 0.0
    assert (tmp_path / "pouring_controlled.png").stat().st_size > 0
