"""URDFRobot (any URDF) against PyBullet, an independent implementation of the same URDF."""

import numpy as np
import pybullet as pb
import pybullet_data
import pytest
import torch

from anticipatory.control.robots.panda import PANDA_URDF, RobotModel
from anticipatory.control.robots.urdf import URDFRobot

KUKA = f"{pybullet_data.getDataPath()}/kuka_iiwa/model.urdf"


def _bullet(urdf):
    cid = pb.connect(pb.DIRECT)
    rid = pb.loadURDF(urdf, useFixedBase=True, flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid)
    pb.setGravity(0, 0, -9.81, physicsClientId=cid)
    return cid, rid


@pytest.mark.parametrize("urdf,ee,fixed,extra", [
    (KUKA, "lbr_iiwa_link_7", None, []),
    (str(PANDA_URDF), "panda_hand", {"panda_finger_joint1": 0.03, "panda_finger_joint2": 0.03}, [0.03, 0.03]),
])
def test_fk_mass_matrix_gravity_match_pybullet(urdf, ee, fixed, extra):
    robot = URDFRobot(urdf, ee, fixed_joints=fixed)
    assert isinstance(robot, RobotModel)
    cid, rid = _bullet(urdf)
    try:
        n_j = pb.getNumJoints(rid, physicsClientId=cid)
        names = [pb.getJointInfo(rid, j, physicsClientId=cid)[1].decode() for j in range(n_j)]
        link = [pb.getJointInfo(rid, j, physicsClientId=cid)[12].decode() for j in range(len(names))].index(ee)
        movable = [j for j in range(len(names)) if pb.getJointInfo(rid, j, physicsClientId=cid)[2] != pb.JOINT_FIXED]
        rng = np.random.default_rng(0)
        for _ in range(3):
            q = rng.uniform(-1.0, 1.0, robot.n_dof)
            full = list(q) + extra  # pybullet's DoF: the chain, then the (fixed-here) fingers
            for j, v in zip(movable, full):
                pb.resetJointState(rid, j, v, physicsClientId=cid)
            st = pb.getLinkState(rid, link, computeForwardKinematics=True, physicsClientId=cid)
            qt = torch.tensor(q, dtype=torch.float64)
            pose = robot.fk(qt)
            np.testing.assert_allclose(pose.position.numpy(), st[4], atol=2e-6)
            R = np.array(pb.getMatrixFromQuaternion(st[5])).reshape(3, 3)
            np.testing.assert_allclose(pose.rotation.numpy(), R, atol=2e-6)
            M = np.array(pb.calculateMassMatrix(rid, full, physicsClientId=cid))[: robot.n_dof, : robot.n_dof]
            np.testing.assert_allclose(robot.mass_matrix(qt).numpy(), M, rtol=1e-9, atol=1e-10)
            zeros = [0.0] * len(full)
            g = np.array(pb.calculateInverseDynamics(rid, full, zeros, zeros, physicsClientId=cid))[: robot.n_dof]
            np.testing.assert_allclose(robot.gravity(qt).numpy(), g, rtol=1e-9, atol=1e-9)
            dq = rng.normal(size=robot.n_dof)
            ddq = rng.normal(size=robot.n_dof)
            tau = np.array(pb.calculateInverseDynamics(rid, full, list(dq) + [0.0] * len(extra),
                                                       list(ddq) + [0.0] * len(extra), physicsClientId=cid))
            got = robot.inverse_dynamics(qt, torch.tensor(dq), torch.tensor(ddq)).numpy()
            np.testing.assert_allclose(got, tau[: robot.n_dof], rtol=1e-8, atol=1e-8)
            # forward dynamics inverts inverse dynamics
            back = robot.forward_dynamics(qt, torch.tensor(dq), torch.tensor(got)).numpy()
            np.testing.assert_allclose(back, ddq, rtol=1e-7, atol=1e-7)
    finally:
        pb.disconnect(cid)


def test_jacobian_is_the_derivative_of_fk():
    robot = URDFRobot(KUKA, "lbr_iiwa_link_7")
    q = torch.tensor([0.3, -0.4, 0.5, 1.0, -0.2, 0.6, 0.1], dtype=torch.float64)
    J = robot.jacobian(q)
    num = torch.autograd.functional.jacobian(lambda x: robot.position(x), q)
    torch.testing.assert_close(J[:3], num)
    eps = 1e-6
    fd = torch.stack([(robot.position(q + eps * e) - robot.position(q - eps * e)) / (2 * eps)
                      for e in torch.eye(7, dtype=torch.float64)], -1)
    torch.testing.assert_close(J[:3], fd, atol=1e-7, rtol=1e-6)
    assert robot.jacobian(q.expand(4, 7)).shape == (4, 6, 7)


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="ee_link"):
        URDFRobot(KUKA, "no_such_link")
    with pytest.raises(ValueError, match="fixed_joints"):
        URDFRobot(str(PANDA_URDF), "panda_hand")  # the fingers are movable and off the chain
    with pytest.raises(ValueError, match="fixed_joints"):
        URDFRobot(KUKA, "lbr_iiwa_link_7", fixed_joints={"lbr_iiwa_joint_2": 0.0})
    robot = URDFRobot(KUKA, "lbr_iiwa_link_7")
    with pytest.raises(ValueError, match=r"q must have shape \(\*B, 7\)"):
        robot.mass_matrix(torch.zeros(6, dtype=torch.float64))
    with pytest.raises(ValueError, match="finite"):
        robot.gravity(torch.full((7,), float("nan"), dtype=torch.float64))
