"""PyBullet Panda scene: model/plant consistency, perturbations, determinism, helpers."""

from __future__ import annotations

import numpy as np
import pybullet as p
import pytest
import torch

from anticipatory.control.robots.panda import PointMass
from anticipatory.experiments.panda_scene import PandaScene, computed_torque, connect, joint_impedance


def test_private_client_and_context_manager():
    with PandaScene(plane=False) as a, PandaScene(plane=True) as b:
        assert a.client != b.client and p.isConnected(physicsClientId=a.client)
        assert p.getNumBodies(physicsClientId=a.client) == 1 and p.getNumBodies(physicsClientId=b.client) == 2
        cid = a.client
    assert not p.isConnected(physicsClientId=cid)
    extra = connect()
    try:
        assert p.isConnected(physicsClientId=extra)
    finally:
        p.disconnect(physicsClientId=extra)


def test_state_roundtrip_and_ee_pose_matches_model():
    for frame in ("panda_hand", "panda_grasptarget"):
        with PandaScene(plane=False, seed=1, ee_frame=frame) as sc:
            q, dq = sc.random_configuration(), sc.rng.normal(size=7)
            sc.set_joint_states(q, dq)
            q1, dq1 = sc.get_joint_states()
            np.testing.assert_allclose(q1, q, atol=1e-12)
            np.testing.assert_allclose(dq1, dq, atol=1e-12)
            pos, quat = sc.ee_pose()
            pose = sc.model.fk(torch.tensor(q))
            np.testing.assert_allclose(pose.position.numpy(), pos, atol=1e-6)
            np.testing.assert_allclose(pose.quaternion.numpy(), np.sign(quat[3]) * quat, atol=1e-6)


@pytest.mark.parametrize("fingers", [0.0, 0.04])
def test_plant_mass_matrix_equals_model(fingers):
    with PandaScene(plane=False, finger_width=fingers) as sc:
        q = sc.random_configuration()
        M_pb = np.array(p.calculateMassMatrix(sc.robot, list(q) + [fingers] * 2, physicsClientId=sc.client))
        M = sc.model.mass_matrix(torch.tensor(q)).numpy()
        assert np.abs(M - M_pb[:7, :7]).max() / np.abs(M_pb).max() < 1e-6


def test_computed_torque_gives_commanded_acceleration():
    """One simulation step under τ = ID(q, q̇, q̈_d): the plant's acceleration (semi-implicit Euler)
    equals q̈_d, which only holds if plant and model inertias coincide."""
    with PandaScene(plane=False, seed=2) as sc:
        for _ in range(3):
            q0, dq0, ddq = sc.random_configuration(), 0.5 * sc.rng.normal(size=7), sc.rng.normal(size=7)
            sc.reset(q0, dq0)
            tau = sc.model.inverse_dynamics(torch.tensor(q0), torch.tensor(dq0), torch.tensor(ddq))
            sc.apply_torques(tau, clip=False)
            sc.step()
            q1, dq1 = sc.get_joint_states()
            np.testing.assert_allclose((dq1 - dq0) / sc.dt, ddq, atol=1e-5)
            np.testing.assert_allclose(q1, q0 + sc.dt * dq1, atol=1e-10)


def test_gravity_compensation_holds_and_perturbation_acts():
    def run(damping, friction, push):
        with PandaScene(plane=False, joint_damping=damping, joint_friction=friction) as sc:
            q0 = sc.model.q_neutral.numpy()
            sc.reset(q0, np.full(7, 0.3) if push else None)
            for _ in range(120):
                q, _ = sc.get_joint_states()
                sc.apply_torques(sc.model.gravity(torch.tensor(q)))
                sc.step()
            return sc.get_joint_states()

    q, dq = run(0.0, 0.0, push=False)
    with PandaScene(plane=False) as sc:
        q_neutral = sc.model.q_neutral.numpy()
    assert np.abs(q - q_neutral).max() < 1e-6 and np.abs(dq).max() < 1e-5
    _, dq_free = run(0.0, 0.0, push=True)
    _, dq_damped = run(2.0, 0.0, push=True)
    _, dq_fric = run(0.0, 2.0, push=True)
    assert np.linalg.norm(dq_damped) < 0.5 * np.linalg.norm(dq_free)
    assert np.linalg.norm(dq_fric) < 0.5 * np.linalg.norm(dq_free)


def test_deterministic_given_seed():
    def rollout(seed):
        with PandaScene(plane=False, seed=seed, joint_friction=0.5, joint_damping=0.3) as sc:
            q_goal = sc.random_configuration()
            traj = []
            for _ in range(50):
                q, dq = sc.get_joint_states()
                tau = joint_impedance(
                    sc.model,
                    torch.tensor(q),
                    torch.tensor(dq),
                    torch.tensor(q_goal),
                    torch.zeros(7, dtype=torch.float64),
                    100.0,
                    20.0,
                )
                sc.apply_torques(tau)
                sc.step()
                traj.append(sc.get_joint_states()[0])
            return np.array(traj)

    a, b, c = rollout(3), rollout(3), rollout(4)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 1e-3


def test_controllers_vs_numpy():
    rng = np.random.default_rng(5)
    with PandaScene(plane=False) as sc:
        q, dq, qd, dqd, ddqd = (rng.normal(size=7) * s for s in (0.5, 0.3, 0.5, 0.3, 1.0))
        K, D = rng.uniform(1, 10, size=7), rng.uniform(1, 10, size=(7, 7))
        qf = list(q) + [0.0, 0.0]
        g = np.array(p.calculateInverseDynamics(sc.robot, qf, [0.0] * 9, [0.0] * 9, physicsClientId=sc.client))[:7]
        tau = joint_impedance(sc.model, *(torch.tensor(x) for x in (q, dq, qd, dqd)), torch.tensor(K), torch.tensor(D))
        np.testing.assert_allclose(tau.numpy(), K * (qd - q) + D @ (dqd - dq) + g, atol=1e-9)
        tau0 = joint_impedance(
            sc.model, *(torch.tensor(x) for x in (q, dq, qd, dqd)), 3.0, 2.0, gravity_compensation=False
        )
        np.testing.assert_allclose(tau0.numpy(), 3.0 * (qd - q) + 2.0 * (dqd - dq), atol=1e-12)
        M = np.array(p.calculateMassMatrix(sc.robot, qf, physicsClientId=sc.client))[:7, :7]
        b = np.array(
            p.calculateInverseDynamics(sc.robot, qf, list(dq) + [0.0, 0.0], [0.0] * 9, physicsClientId=sc.client)
        )[:7]
        ct = computed_torque(sc.model, *(torch.tensor(x) for x in (q, dq, qd, dqd, ddqd)), torch.tensor(K), 4.0)
        np.testing.assert_allclose(ct.numpy(), M @ (ddqd + K * (qd - q) + 4.0 * (dqd - dq)) + b, atol=1e-8)
    # batched, with the point-mass model
    pm = PointMass(2, mass=2.0)
    qb = torch.tensor(rng.normal(size=(3, 2)))
    ct = computed_torque(pm, qb, qb, qb + 1, qb, torch.zeros_like(qb), 5.0, 1.0)
    torch.testing.assert_close(ct, torch.full_like(qb, 10.0))


def test_bad_input():
    with pytest.raises(ValueError, match="dt"):
        PandaScene(dt=-1.0)
    with PandaScene(plane=False) as sc:
        with pytest.raises(ValueError, match=r"tau must have shape \(7,\)"):
            sc.apply_torques(np.zeros(6))
        with pytest.raises(ValueError, match="tau must be finite"):
            sc.apply_torques(np.full(7, np.nan))
        with pytest.raises(ValueError, match="q must have shape"):
            sc.set_joint_states(np.zeros(9))
        with pytest.raises(ValueError, match="joint_damping"):
            sc.set_perturbation(joint_damping=-1.0)
        with pytest.raises(ValueError, match="n must be a positive int"):
            sc.step(0)
        with pytest.raises(ValueError, match="K must be"):
            joint_impedance(sc.model, np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(7), np.eye(3), 1.0)
        with pytest.raises(ValueError, match="dq_des must have the shape"):
            joint_impedance(sc.model, np.zeros(7), np.zeros(7), np.zeros(7), np.zeros(6), 1.0, 1.0)
        with pytest.raises(ValueError, match="q_des must be finite"):
            joint_impedance(sc.model, np.zeros(7), np.zeros(7), np.full(7, np.nan), np.zeros(7), 1.0, 1.0)
