"""Panda kinematics/dynamics vs PyBullet, finite differences and an independent numpy CRBA."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pybullet as p
import pytest
import torch

from anticipatory.control.robots.panda import PANDA_ARM_JOINTS, PANDA_URDF, EEFrame, Panda, PointMass, RobotModel

HAND_LINK, GRASP_LINK = 8, 11  # PyBullet link indices


@pytest.fixture(scope="module")
def bullet():
    cid = p.connect(p.DIRECT)
    p.setGravity(0.0, 0.0, -9.81, physicsClientId=cid)
    rid = p.loadURDF(
        str(PANDA_URDF), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=cid
    )
    yield cid, rid
    p.disconnect(physicsClientId=cid)


@pytest.fixture(scope="module")
def panda() -> Panda:
    return Panda()


def _configs(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    m = Panda()
    return rng.uniform(m.q_min.numpy(), m.q_max.numpy(), size=(n, 7))


def _set(bullet, q: np.ndarray, fingers: float = 0.0) -> None:
    cid, rid = bullet
    for j in range(7):
        p.resetJointState(rid, j, q[j], 0.0, physicsClientId=cid)
    for j in (9, 10):
        p.resetJointState(rid, j, fingers, 0.0, physicsClientId=cid)


# ---------------------------------------------------------------------------------------------
# kinematics
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("frame,link", [(EEFrame.HAND, HAND_LINK), (EEFrame.GRASP, GRASP_LINK)])
def test_fk_matches_pybullet_link_frame(bullet, frame, link):
    cid, rid = bullet
    model = Panda(ee_frame=frame)
    for q in _configs(10, seed=1):
        _set(bullet, q)
        ls = p.getLinkState(rid, link, computeForwardKinematics=True, physicsClientId=cid)
        pose = model.fk(torch.tensor(q))
        np.testing.assert_allclose(pose.position.numpy(), ls[4], atol=1e-6)
        R_pb = np.array(p.getMatrixFromQuaternion(ls[5])).reshape(3, 3)
        np.testing.assert_allclose(pose.rotation.numpy(), R_pb, atol=1e-6)
        quat = pose.quaternion.numpy()  # xyzw, w >= 0; PyBullet's sign is arbitrary
        assert quat[3] >= 0
        sign = np.sign(np.dot(quat, ls[5]))
        np.testing.assert_allclose(quat, sign * np.array(ls[5]), atol=1e-6)


def test_pose_matrix_and_tool_offset_equals_grasp_frame():
    q = torch.tensor(_configs(5, seed=2))
    grasp = Panda(ee_frame="panda_grasptarget").fk_jacobian(q)
    tool = Panda(ee_frame="panda_hand", tool_offset=[0.0, 0.0, 0.105]).fk_jacobian(q)
    torch.testing.assert_close(tool[0].position, grasp[0].position, atol=1e-6, rtol=0)
    torch.testing.assert_close(tool[0].rotation, grasp[0].rotation, atol=1e-6, rtol=0)
    torch.testing.assert_close(tool[1], grasp[1], atol=1e-6, rtol=0)
    T = grasp[0].matrix
    assert T.shape == (5, 4, 4)
    torch.testing.assert_close(T[:, 3], torch.tensor([0.0, 0, 0, 1], dtype=T.dtype).expand(5, 4))


def _fd_jacobian(model: Panda, q: torch.Tensor, eps: float = 1e-6) -> torch.Tensor:
    """Central differences: linear rows d p / d q, angular rows axial(dR Rᵀ)."""
    cols = []
    for i in range(7):
        dq = torch.zeros(7, dtype=q.dtype)
        dq[i] = eps
        a, b = model.fk(q + dq), model.fk(q - dq)
        dp = (a.position - b.position) / (2 * eps)
        W = (a.rotation - b.rotation) / (2 * eps) @ model.fk(q).rotation.T  # skew(ω)
        cols.append(torch.cat([dp, torch.stack([W[2, 1], W[0, 2], W[1, 0]])]))
    return torch.stack(cols, dim=-1)


@pytest.mark.parametrize("tool", [None, [0.02, -0.03, 0.1]])
def test_jacobian_vs_finite_differences(tool):
    model = Panda(tool_offset=tool)
    for q in torch.tensor(_configs(4, seed=3)):
        torch.testing.assert_close(model.jacobian(q), _fd_jacobian(model, q), atol=1e-7, rtol=0)


def test_jacobian_vs_pybullet(bullet):
    cid, rid = bullet
    model = Panda()
    for q in _configs(5, seed=4):
        _set(bullet, q)
        # This PyBullet build takes calculateJacobian's localPosition in the URDF link frame (the
        # quickstart guide says "around its center of mass"; the COM of panda_hand is 4 cm away and
        # [0, 0, -0.04] does not match); the finite-difference test above pins our convention.
        zeros = [0.0] * 9
        lin, ang = p.calculateJacobian(rid, HAND_LINK, [0.0, 0.0, 0.0], list(q) + [0.0, 0.0], zeros, zeros,
                                       physicsClientId=cid)
        J_pb = np.vstack([np.array(lin)[:, :7], np.array(ang)[:, :7]])
        np.testing.assert_allclose(model.jacobian(torch.tensor(q)).numpy(), J_pb, atol=1e-6)


def test_batched_equals_loop(panda):
    q = torch.tensor(_configs(6, seed=5)).reshape(2, 3, 7)
    pose, J = panda.fk_jacobian(q)
    assert pose.position.shape == (2, 3, 3) and pose.rotation.shape == (2, 3, 3, 3)
    assert pose.quaternion.shape == (2, 3, 4) and J.shape == (2, 3, 6, 7)
    for i in range(2):
        for k in range(3):
            pi, Ji = panda.fk_jacobian(q[i, k])
            torch.testing.assert_close(pose.position[i, k], pi.position, rtol=0, atol=1e-14)
            torch.testing.assert_close(pose.quaternion[i, k], pi.quaternion, rtol=0, atol=1e-14)
            torch.testing.assert_close(J[i, k], Ji, rtol=0, atol=1e-14)


def test_gradcheck_fk_and_jacobian(panda):
    q = torch.tensor(_configs(2, seed=6), requires_grad=True)

    def f(x):
        pose = panda.fk(x)
        return pose.position, pose.quaternion, pose.rotation

    assert torch.autograd.gradcheck(f, (q,))
    assert torch.autograd.gradcheck(lambda x: panda.jacobian(x), (q,))


def test_dtype_follows_input_and_to_does_not_mutate(panda):
    q = torch.tensor(_configs(3, seed=7))
    before = panda.fk(q).position.clone()
    m32 = panda.to(dtype=torch.float32)
    assert m32 is not panda and m32.q_min.dtype == torch.float32 and panda.q_min.dtype == torch.float64
    p32 = m32.fk(q.float()).position
    assert p32.dtype == torch.float32
    assert m32.fk(q.tolist()).position.dtype == torch.float32  # array-likes use the model dtype
    after = panda.fk(q).position
    assert after.dtype == torch.float64
    torch.testing.assert_close(after, before, rtol=0, atol=0)
    torch.testing.assert_close(p32.double(), before, rtol=0, atol=1e-5)


def test_limits_match_urdf_via_pybullet(bullet, panda):
    cid, rid = bullet
    info = [p.getJointInfo(rid, j, physicsClientId=cid) for j in range(7)]
    assert tuple(i[1].decode() for i in info) == PANDA_ARM_JOINTS
    np.testing.assert_allclose(panda.q_min.numpy(), [i[8] for i in info])
    np.testing.assert_allclose(panda.q_max.numpy(), [i[9] for i in info])
    np.testing.assert_allclose(panda.tau_max.numpy(), [i[10] for i in info])
    np.testing.assert_allclose(panda.dq_max.numpy(), [i[11] for i in info])
    q = torch.tensor([[10.0] * 7, [-10.0] * 7], dtype=torch.float64)
    torch.testing.assert_close(panda.clamp(q), torch.stack([panda.q_max, panda.q_min]))


# ---------------------------------------------------------------------------------------------
# dynamics
# ---------------------------------------------------------------------------------------------


def _rel(a, b) -> float:
    return float(np.abs(np.asarray(a) - np.asarray(b)).max() / np.abs(np.asarray(b)).max())


@pytest.mark.parametrize("fingers", [0.0, 0.03])
def test_dynamics_match_pybullet(bullet, fingers):
    cid, rid = bullet
    model = Panda(finger_width=fingers)
    rng = np.random.default_rng(8)
    for q in _configs(5, seed=9):
        dq, ddq = rng.normal(size=7), rng.normal(size=7)
        qf, dqf, ddqf = list(q) + [fingers] * 2, list(dq) + [0.0] * 2, list(ddq) + [0.0] * 2
        M_pb = np.array(p.calculateMassMatrix(rid, qf, physicsClientId=cid))[:7, :7]
        b_pb = np.array(p.calculateInverseDynamics(rid, qf, dqf, [0.0] * 9, physicsClientId=cid))[:7]
        g_pb = np.array(p.calculateInverseDynamics(rid, qf, [0.0] * 9, [0.0] * 9, physicsClientId=cid))[:7]
        id_pb = np.array(p.calculateInverseDynamics(rid, qf, dqf, ddqf, physicsClientId=cid))[:7]
        qt, dqt, ddqt = (torch.tensor(x) for x in (q, dq, ddq))
        assert _rel(model.mass_matrix(qt).numpy(), M_pb) < 1e-6
        assert _rel(model.bias(qt, dqt).numpy(), b_pb) < 1e-6
        assert _rel(model.gravity(qt).numpy(), g_pb) < 1e-6
        assert _rel(model.coriolis(qt, dqt).numpy(), b_pb - g_pb) < 1e-6
        assert _rel(model.inverse_dynamics(qt, dqt, ddqt).numpy(), id_pb) < 1e-6


def test_pybullet_without_inertia_flag_differs():
    """Documents why the scene needs URDF_USE_INERTIA_FROM_FILE."""
    cid = p.connect(p.DIRECT)
    try:
        rid = p.loadURDF(str(PANDA_URDF), useFixedBase=True, physicsClientId=cid)
        q = _configs(1, seed=10)[0]
        M_pb = np.array(p.calculateMassMatrix(rid, list(q) + [0.0, 0.0], physicsClientId=cid))[:7, :7]
        assert _rel(Panda().mass_matrix(torch.tensor(q)).numpy(), M_pb) > 0.1
    finally:
        p.disconnect(physicsClientId=cid)


def test_mass_matrix_symmetric_pd_and_id_consistency(panda):
    rng = np.random.default_rng(11)
    q = torch.tensor(_configs(8, seed=12)).reshape(2, 4, 7)
    dq, ddq = torch.tensor(rng.normal(size=(2, 4, 7))), torch.tensor(rng.normal(size=(2, 4, 7)))
    M = panda.mass_matrix(q)
    assert M.shape == (2, 4, 7, 7) and M.dtype == torch.float64
    torch.testing.assert_close(M, M.mT, rtol=0, atol=1e-12)
    assert bool((torch.linalg.eigvalsh(M) > 0).all())
    tau = panda.inverse_dynamics(q, dq, ddq)
    expected = (M @ ddq.unsqueeze(-1)).squeeze(-1) + panda.bias(q, dq)
    torch.testing.assert_close(tau, expected, rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(panda.forward_dynamics(q, dq, tau), ddq, rtol=1e-9, atol=1e-9)
    M2, b2 = panda.mass_matrix_and_bias(q, dq)
    torch.testing.assert_close(M2, M, rtol=0, atol=0)
    torch.testing.assert_close(b2, panda.bias(q, dq), rtol=0, atol=0)
    # batched equals loop
    for i in range(2):
        for k in range(4):
            torch.testing.assert_close(panda.mass_matrix(q[i, k]), M[i, k], rtol=0, atol=0)
            torch.testing.assert_close(panda.bias(q[i, k], dq[i, k]), panda.bias(q, dq)[i, k], rtol=0, atol=0)


def test_coriolis_matches_finite_difference_of_mass_matrix(panda):
    """C(q, q̇) q̇ = Ṁ q̇ − ½ ∂/∂q (q̇ᵀ M q̇) (Christoffel form), Ṁ and ∂ by central differences."""
    rng = np.random.default_rng(13)
    q, dq = torch.tensor(_configs(1, seed=14)[0]), torch.tensor(rng.normal(size=7))
    eps = 1e-6
    Mdot = (panda.mass_matrix(q + eps * dq) - panda.mass_matrix(q - eps * dq)) / (2 * eps)
    grad = torch.stack([
        dq @ (panda.mass_matrix(q + eps * e) - panda.mass_matrix(q - eps * e)) @ dq / (2 * eps)
        for e in torch.eye(7, dtype=q.dtype)
    ])
    torch.testing.assert_close(panda.coriolis(q, dq), Mdot @ dq - 0.5 * grad, rtol=1e-6, atol=1e-6)


# --- independent numpy composite-rigid-body reference over the URDF's stated inertias ----------


def _rpy(rpy) -> np.ndarray:
    r, pch, y = rpy
    Rx = np.array([[1, 0, 0], [0, np.cos(r), -np.sin(r)], [0, np.sin(r), np.cos(r)]])
    Ry = np.array([[np.cos(pch), 0, np.sin(pch)], [0, 1, 0], [-np.sin(pch), 0, np.cos(pch)]])
    Rz = np.array([[np.cos(y), -np.sin(y), 0], [np.sin(y), np.cos(y), 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def _axis_rot(axis, angle) -> np.ndarray:
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _numpy_mass_matrix(q: np.ndarray, fingers: float, drop_massless_inertia: bool) -> np.ndarray:
    """M = Σ_links m Jvᵀ Jv + Jωᵀ R I Rᵀ Jω, with all link inertias read from the URDF text."""
    root = ET.parse(PANDA_URDF).getroot()
    vec = lambda s: np.array([float(v) for v in (s or "0 0 0").split()])  # noqa: E731
    links = {}
    for link in root.iter("link"):
        inert = link.find("inertial")
        o, i = inert.find("origin"), inert.find("inertia")
        I_loc = np.array([[float(i.get("ixx")), float(i.get("ixy")), float(i.get("ixz"))],
                          [float(i.get("ixy")), float(i.get("iyy")), float(i.get("iyz"))],
                          [float(i.get("ixz")), float(i.get("iyz")), float(i.get("izz"))]])
        R_in = _rpy(vec(o.get("rpy")))
        mass = float(inert.find("mass").get("value"))
        links[link.get("name")] = (mass, vec(o.get("xyz")), R_in @ I_loc @ R_in.T)
    pose = {"panda_link0": (np.eye(3), np.zeros(3), [])}  # name -> (R, p, [(axis_w, origin_w, idx)])
    joints = list(root.iter("joint"))
    while len(pose) < len(links):
        for j in joints:
            parent, child = j.find("parent").get("link"), j.find("child").get("link")
            if parent not in pose or child in pose:
                continue
            R, t, anc = pose[parent]
            o = j.find("origin")
            Rj, tj = R @ _rpy(vec(o.get("rpy"))), t + R @ vec(o.get("xyz"))
            axis = vec(j.find("axis").get("xyz")) if j.find("axis") is not None else np.zeros(3)
            name, anc = j.get("name"), list(anc)
            if name in PANDA_ARM_JOINTS:
                k = PANDA_ARM_JOINTS.index(name)
                anc.append((Rj @ axis, tj, k))
                Rj = Rj @ _axis_rot(axis, q[k])
            elif j.get("type") == "prismatic":
                tj = tj + Rj @ axis * fingers
            pose[child] = (Rj, tj, anc)
    M = np.zeros((7, 7))
    for name, (mass, com, I_com) in links.items():
        R, t, anc = pose[name]
        c = t + R @ com
        Jv, Jw = np.zeros((3, 7)), np.zeros((3, 7))
        for z, o, k in anc:
            Jv[:, k], Jw[:, k] = np.cross(z, c - o), z
        I_w = R @ I_com @ R.T
        if drop_massless_inertia and mass == 0.0:
            I_w = np.zeros((3, 3))
        M += mass * Jv.T @ Jv + Jw.T @ I_w @ Jw
    return M


@pytest.mark.parametrize("fingers", [0.0, 0.04])
def test_mass_matrix_vs_numpy_crba(fingers):
    model = Panda(finger_width=fingers)
    for q in _configs(4, seed=15):
        M_np = _numpy_mass_matrix(q, fingers, drop_massless_inertia=False)
        np.testing.assert_allclose(model.mass_matrix(torch.tensor(q)).numpy(), M_np, rtol=0, atol=1e-12)


def test_mujoco_default_urdf_import_drops_massless_inertia():
    """The issue's "8 %" mismatch: MuJoCo's default fusestatic import equals the numpy reference
    with the inertia of the massless links panda_link8/panda_grasptarget removed, and differs from
    the literal URDF by exactly 0.2 on the diagonal."""
    txt = re.sub(r"<(visual|collision)>.*?</\1>", "", PANDA_URDF.read_text(), flags=re.S)
    mj = mujoco.MjModel.from_xml_string(txt)  # default options, fingers are 2 extra DoF
    data = mujoco.MjData(mj)
    q = _configs(1, seed=16)[0]
    data.qpos[:] = np.r_[q, 0.0, 0.0]
    mujoco.mj_forward(mj, data)
    M_def = np.zeros((mj.nv, mj.nv))
    mujoco.mj_fullM(mj, data, M_def)
    np.testing.assert_allclose(M_def[:7, :7], _numpy_mass_matrix(q, 0.0, True), rtol=0, atol=1e-12)
    M_lit = _numpy_mass_matrix(q, 0.0, False)
    np.testing.assert_allclose(np.diag(M_lit - M_def[:7, :7]), 0.2, atol=1e-12)
    assert _rel(M_def[:7, :7], M_lit) > 0.02


# ---------------------------------------------------------------------------------------------
# point mass, protocol, bad input
# ---------------------------------------------------------------------------------------------


def test_point_mass():
    pm = PointMass(dim=2, mass=2.5)
    q = torch.randn(4, 3, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    dq, tau = q.flip(-1), 2 * q
    torch.testing.assert_close(pm.mass_matrix(q), 2.5 * torch.eye(2, dtype=q.dtype).expand(4, 3, 2, 2))
    assert bool((pm.bias(q, dq) == 0).all()) and bool((pm.gravity(q) == 0).all())
    torch.testing.assert_close(pm.forward_dynamics(q, dq, tau), tau / 2.5)
    torch.testing.assert_close(pm.inverse_dynamics(q, dq, tau / 2.5), tau)
    M, b = pm.mass_matrix_and_bias(q, dq)
    torch.testing.assert_close(M, pm.mass_matrix(q))
    assert b.shape == (4, 3, 2) and bool((b == 0).all()) and bool((pm.coriolis(q, dq) == 0).all())
    assert pm.mass_matrix(q.float()).dtype == torch.float32


def test_protocol():
    assert isinstance(Panda(), RobotModel) and isinstance(PointMass(), RobotModel)


def test_bad_input(panda):
    with pytest.raises(ValueError, match=r"q must have shape \(\*B, 7\)"):
        panda.fk(torch.zeros(6, dtype=torch.float64))
    with pytest.raises(ValueError, match="q must be finite"):
        panda.jacobian(torch.full((7,), float("nan"), dtype=torch.float64))
    with pytest.raises(ValueError, match="q must be finite"):
        panda.mass_matrix(torch.full((7,), float("nan"), dtype=torch.float64))
    with pytest.raises(TypeError, match="floating-point"):
        panda.fk(torch.zeros(7, dtype=torch.int64))
    with pytest.raises(ValueError, match="dq must have the same shape"):
        panda.bias(torch.zeros(2, 7, dtype=torch.float64), torch.zeros(7, dtype=torch.float64))
    with pytest.raises(ValueError, match="ddq must have shape"):
        panda.inverse_dynamics(torch.zeros(7), torch.zeros(7), torch.zeros(3))
    with pytest.raises(ValueError, match="'panda_hand', 'panda_grasptarget'"):
        Panda(ee_frame="wrist")
    with pytest.raises(ValueError, match="finger_width"):
        Panda(finger_width=0.1)
    with pytest.raises(ValueError, match="tool_offset"):
        Panda(tool_offset=[0.0, 1.0])
    with pytest.raises(ValueError, match="dim"):
        PointMass(dim=0)
    with pytest.raises(ValueError, match="mass"):
        PointMass(mass=-1.0)
    with pytest.raises(ValueError, match="tau must have shape"):
        PointMass(2).forward_dynamics(torch.zeros(2), torch.zeros(2), torch.zeros(3))


# --------------------------------------------------------------------- functional (DH) FK
def test_panda_hand_position_matches_pytorch_kinematics_and_vmaps():
    from torch.func import hessian, vmap

    from anticipatory.control.robots.panda import Panda, panda_hand_position

    pa = Panda()
    g = torch.Generator().manual_seed(3)
    q = pa.q_min + (pa.q_max - pa.q_min) * torch.rand(16, 7, generator=g, dtype=torch.float64)
    # pytorch-kinematics (URDF) is the independent reference; its float32 rpy parsing limits the match.
    assert torch.allclose(panda_hand_position(q), pa.position(q), atol=1e-6)
    assert torch.allclose(panda_hand_position(q[0]), pa.position(q[0]), atol=1e-6)
    # The point of this function: torch.func transforms apply; the Hessian matches autograd's.
    f = lambda qq: (panda_hand_position(qq) ** 2).sum()  # noqa: E731
    H = vmap(hessian(f))(q[:3])
    H_ref = torch.stack([torch.autograd.functional.hessian(f, qi) for qi in q[:3]])
    assert torch.allclose(H, H_ref, atol=1e-10)
    with pytest.raises(ValueError, match="q"):
        panda_hand_position(torch.zeros(6, dtype=torch.float64))
    with pytest.raises(TypeError, match="q"):
        panda_hand_position([0.0] * 7)
