"""PyBullet Panda scene shared by every Panda experiment (torque-controlled plant).

The plant is pybullet_data's ``franka_panda/panda.urdf`` loaded with ``URDF_USE_INERTIA_FROM_FILE``
so that its inertias are exactly the ones of :class:`anticipatory.control.robots.panda.Panda` (MuJoCo model of the same
file; without the flag PyBullet recomputes inertias from the collision meshes, see the module
docstring of ``control/robots/panda.py``). Link inertias are never changed after loading (PyBullet caches
them for ``calculateMassMatrix`` on first use). PyBullet's default link damping (0.04) is removed,
the fingers are held at ``finger_width`` by a stiff position motor, and the 7 arm velocity motors
are disabled (force 0) so that the arm is purely torque controlled. Joint viscous damping and
Coulomb friction can be switched on as the *unmodelled perturbation* of Section 6.2.6 (they are
absent from the controller's model).

Public API
----------
``connect(gui: bool = False) -> int``
    a private PyBullet client (DIRECT, or GUI when ``gui``); never the global default client.
``load_torque_panda(client, base_position=(0, 0, 0), finger_width=0.0) -> int``
    the Panda as set up below, loaded into an existing client (e.g. the pouring scene's).
``class PandaScene(gui=False, seed=0, dt=1/240, gravity=9.81, plane=True, q0=None,
    joint_damping=0.0, joint_friction=0.0, finger_width=0.0, ee_frame="panda_hand")``
    context manager (``with PandaScene() as scene:``) that disconnects on exit; attributes
    ``client``, ``robot``, ``plane`` (body ids), ``dt``, ``n_dof = 7``, ``arm_joints`` (PyBullet
    joint indices 0..6), ``ee_link`` (PyBullet link index of ``ee_frame``), ``rng``
    (``numpy.random.Generator`` seeded by ``seed``), ``model`` (the matching
    :class:`anticipatory.control.robots.panda.Panda`), ``time``.
    - ``reset(q=None, dq=None)``: teleport the arm (``q0`` / ``model.q_neutral`` by default).
    - ``set_joint_states(q, dq=None)``; ``get_joint_states() -> (q, dq)``: float64 ``(7,)`` numpy.
    - ``random_configuration(margin=0.1) -> (7,)``: uniform inside the joint limits, from ``rng``.
    - ``set_perturbation(joint_damping=0.0, joint_friction=0.0)``: per-joint scalars or ``(7,)``.
    - ``apply_torques(tau)``: ``(7,)`` commanded torques, clipped to ``model.tau_max`` when
      ``clip=True``; applied during the next ``step``.
    - ``step(n=1)``: advance ``n`` simulation steps (the last commanded torque is held).
    - ``ee_pose() -> (position (3,), quaternion (4,) xyzw)``: URDF link frame of ``ee_frame``.
    - ``close()``.
``joint_impedance(model, q, dq, q_des, dq_des, K, D, gravity_compensation=True) -> tau``
    ``τ = K (q_d − q) + D (q̇_d − q̇) + g(q)``; torch tensors ``(*B, n)``; ``K``, ``D``
    scalars, ``(n,)`` or ``(n, n)``.
``computed_torque(model, q, dq, q_des, dq_des, ddq_des, K, D) -> tau``
    ``τ = M(q) (q̈_d + K (q_d − q) + D (q̇_d − q̇)) + C(q, q̇) q̇ + g(q)`` (Eq. 2.8 inverted).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pybullet as p
import pybullet_data
import torch

from anticipatory.control.robots.panda import PANDA_URDF, EEFrame, Panda, RobotModel

__all__ = ["connect", "load_torque_panda", "PandaScene", "joint_impedance", "computed_torque"]

_ARM_JOINTS = list(range(7))
_FINGER_JOINTS = [9, 10]
_EE_LINKS = {EEFrame.HAND: 8, EEFrame.GRASP: 11}


def connect(gui: bool = False) -> int:
    """Start a private PyBullet physics client (DIRECT unless ``gui``) and return its id."""
    client = p.connect(p.GUI if gui else p.DIRECT)
    if client < 0:
        raise RuntimeError("could not start a PyBullet client")
    return client


def load_torque_panda(
    client: int, base_position: Sequence[float] = (0.0, 0.0, 0.0), finger_width: float = 0.0
) -> int:
    """Load the Panda into ``client`` as a torque-controlled plant matching
    :class:`anticipatory.control.robots.panda.Panda`.

    Inertias from the URDF (``URDF_USE_INERTIA_FROM_FILE``), PyBullet's default link damping removed,
    the fingers held at ``finger_width`` by a stiff position motor and the 7 arm velocity motors off
    (force 0), so the arm moves only under the torques commanded with ``TORQUE_CONTROL``. Returns
    the body id.
    """
    robot = p.loadURDF(
        str(PANDA_URDF), list(base_position), useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE,
        physicsClientId=client,
    )
    for link in range(-1, p.getNumJoints(robot, physicsClientId=client)):
        p.changeDynamics(robot, link, linearDamping=0.0, angularDamping=0.0, physicsClientId=client)
    for j in _FINGER_JOINTS:
        p.resetJointState(robot, j, finger_width, 0.0, physicsClientId=client)
        p.setJointMotorControl2(
            robot, j, p.POSITION_CONTROL, targetPosition=finger_width, force=100.0, physicsClientId=client
        )
    p.setJointMotorControlArray(
        robot, _ARM_JOINTS, p.VELOCITY_CONTROL, targetVelocities=[0.0] * 7, forces=[0.0] * 7,
        physicsClientId=client,
    )
    return robot


def _per_joint(x: Any, name: str) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(x, dtype=np.float64), (7,)).copy()
    if not np.all(np.isfinite(arr)) or np.any(arr < 0):
        raise ValueError(f"{name} must be a non-negative finite scalar or (7,) vector, got {x!r}")
    return arr


def _vec7(x: Any, name: str) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape != (7,):
        raise ValueError(f"{name} must have shape (7,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite (no NaN/inf)")
    return arr


class PandaScene:
    """A plane and a fixed-base torque-controlled Panda in a private PyBullet client.

    Args:
        gui: open the PyBullet GUI instead of DIRECT mode.
        seed: seeds ``self.rng`` (the scene itself is deterministic; PyBullet has no randomness
            in this setup, so equal seeds and equal torque sequences give identical trajectories).
        dt: simulation time step (s).
        gravity: magnitude of gravity along ``-z`` (m/s²).
        plane: load ``plane.urdf``.
        q0: ``(7,)`` initial configuration (default ``model.q_neutral``).
        joint_damping, joint_friction: unmodelled viscous damping (N m s/rad) and Coulomb friction
            (N m) per joint, scalars or ``(7,)``.
        finger_width: opening of each finger (m), held by a position motor; also passed to the
            model so the hand inertia matches.
        ee_frame: :class:`anticipatory.control.robots.panda.EEFrame` reported by :meth:`ee_pose`.
    """

    n_dof = 7

    def __init__(
        self,
        gui: bool = False,
        seed: int = 0,
        dt: float = 1.0 / 240.0,
        gravity: float = 9.81,
        plane: bool = True,
        q0: Sequence[float] | np.ndarray | torch.Tensor | None = None,
        joint_damping: float | Sequence[float] = 0.0,
        joint_friction: float | Sequence[float] = 0.0,
        finger_width: float = 0.0,
        ee_frame: EEFrame | str = EEFrame.HAND,
    ) -> None:
        if not (isinstance(dt, (int, float)) and np.isfinite(dt) and dt > 0):
            raise ValueError(f"dt must be a positive finite float, got {dt!r}")
        if not (isinstance(gravity, (int, float)) and np.isfinite(gravity)):
            raise ValueError(f"gravity must be a finite float, got {gravity!r}")
        self.model = Panda(ee_frame=ee_frame, finger_width=finger_width)
        self.ee_link = _EE_LINKS[self.model.ee_frame]
        self.arm_joints = list(_ARM_JOINTS)
        self.dt = float(dt)
        self.rng = np.random.default_rng(seed)
        self.time = 0.0
        self._tau = np.zeros(7)
        self._clip = True
        self.client = connect(gui)
        try:
            cid = self.client
            p.resetSimulation(physicsClientId=cid)
            p.setTimeStep(self.dt, physicsClientId=cid)
            p.setGravity(0.0, 0.0, -float(gravity), physicsClientId=cid)
            p.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=cid)
            self.plane = p.loadURDF("plane.urdf", physicsClientId=cid) if plane else None
            self.robot = load_torque_panda(cid, finger_width=self.model.finger_width)
            self.set_perturbation(joint_damping, joint_friction)
            self.reset(q0)
        except Exception:
            p.disconnect(physicsClientId=self.client)
            raise

    # --- lifecycle ------------------------------------------------------------------------

    def __enter__(self) -> PandaScene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Disconnect the private client (idempotent)."""
        if self.client is not None and self.client >= 0:
            if p.isConnected(physicsClientId=self.client):
                p.disconnect(physicsClientId=self.client)
            self.client = -1

    # --- state ----------------------------------------------------------------------------

    def reset(self, q: Any = None, dq: Any = None) -> None:
        """Teleport the arm to ``q`` (default ``model.q_neutral``) with velocity ``dq`` (default 0)."""
        self.set_joint_states(self.model.q_neutral.numpy() if q is None else q, dq)
        self._tau = np.zeros(7)
        self.time = 0.0

    def set_joint_states(self, q: Any, dq: Any = None) -> None:
        """Set the 7 arm joints to ``q (7,)`` and ``dq (7,)`` (default zero)."""
        q = _vec7(q, "q")
        dq = np.zeros(7) if dq is None else _vec7(dq, "dq")
        for j in _ARM_JOINTS:
            p.resetJointState(self.robot, j, q[j], dq[j], physicsClientId=self.client)

    def get_joint_states(self) -> tuple[np.ndarray, np.ndarray]:
        """``(q, dq)``: float64 ``(7,)`` arrays of the arm joints."""
        states = p.getJointStates(self.robot, _ARM_JOINTS, physicsClientId=self.client)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    def random_configuration(self, margin: float = 0.1) -> np.ndarray:
        """``(7,)`` uniform in ``[q_min + margin, q_max − margin]`` drawn from ``self.rng``.

        No collision check: with ``plane=True`` such a configuration may put links into the floor.
        """
        lo = self.model.q_min.numpy() + margin
        hi = self.model.q_max.numpy() - margin
        if np.any(lo >= hi):
            raise ValueError(f"margin {margin!r} leaves an empty joint range")
        return self.rng.uniform(lo, hi)

    def set_perturbation(self, joint_damping: Any = 0.0, joint_friction: Any = 0.0) -> None:
        """Unmodelled joint viscous damping (PyBullet ``jointDamping``) and Coulomb friction (a
        zero-velocity motor whose force is capped at the friction torque), scalars or ``(7,)``."""
        self.joint_damping = _per_joint(joint_damping, "joint_damping")
        self.joint_friction = _per_joint(joint_friction, "joint_friction")
        for j in _ARM_JOINTS:
            p.changeDynamics(
                self.robot, j, jointDamping=float(self.joint_damping[j]), physicsClientId=self.client
            )
        # velocity motors with force 0 are "off" (pure torque control); force > 0 acts as dry friction
        p.setJointMotorControlArray(
            self.robot, _ARM_JOINTS, p.VELOCITY_CONTROL, targetVelocities=[0.0] * 7,
            forces=self.joint_friction.tolist(), physicsClientId=self.client,
        )

    # --- control --------------------------------------------------------------------------

    def apply_torques(self, tau: Any, clip: bool = True) -> None:
        """Command ``tau (7,)`` (N m) for the following ``step`` calls; clipped to the URDF effort
        limits ``model.tau_max`` when ``clip``."""
        tau = _vec7(tau, "tau")
        self._clip = bool(clip)
        if clip:
            lim = self.model.tau_max.numpy()
            tau = np.clip(tau, -lim, lim)
        self._tau = tau

    def step(self, n: int = 1) -> None:
        """Advance ``n`` steps of ``dt`` holding the last commanded torque."""
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int, got {n!r}")
        for _ in range(n):
            p.setJointMotorControlArray(
                self.robot, _ARM_JOINTS, p.TORQUE_CONTROL, forces=self._tau.tolist(),
                physicsClientId=self.client,
            )
            p.stepSimulation(physicsClientId=self.client)
            self.time += self.dt

    def ee_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """``(position (3,), quaternion (4,) xyzw)`` of the ``ee_frame`` URDF link frame."""
        ls = p.getLinkState(
            self.robot, self.ee_link, computeForwardKinematics=True, physicsClientId=self.client
        )
        return np.array(ls[4], dtype=np.float64), np.array(ls[5], dtype=np.float64)


# ----------------------------------------------------------------------------------------------
# controllers reused by the experiments
# ----------------------------------------------------------------------------------------------


def _gain(K: Any, ref: torch.Tensor, name: str) -> torch.Tensor:
    """Scalar / ``(n,)`` / ``(n, n)`` gain → ``(n, n)`` matrix with ``ref``'s dtype/device."""
    n = ref.shape[-1]
    K = torch.as_tensor(K, dtype=ref.dtype, device=ref.device)
    if K.ndim == 0:
        K = K * torch.eye(n, dtype=ref.dtype, device=ref.device)
    elif K.shape == (n,):
        K = torch.diag(K)
    elif K.shape != (n, n):
        raise ValueError(f"{name} must be a scalar, ({n},) or ({n}, {n}), got {tuple(K.shape)}")
    if not bool(torch.isfinite(K).all()):
        raise ValueError(f"{name} must be finite")
    return K


def _states(ref_name: str, *xs: tuple[str, Any]) -> list[torch.Tensor]:
    out = []
    ref = None
    for name, x in xs:
        t = x if isinstance(x, torch.Tensor) else torch.as_tensor(x, dtype=torch.float64)
        if ref is None:
            ref = t
        if t.shape != ref.shape:
            raise ValueError(
                f"{name} must have the shape of {ref_name} {tuple(ref.shape)}, got {tuple(t.shape)}"
            )
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{name} must be finite (no NaN/inf)")
        out.append(t.to(ref))
    return out


def joint_impedance(
    model: RobotModel,
    q: Any,
    dq: Any,
    q_des: Any,
    dq_des: Any,
    K: Any,
    D: Any,
    gravity_compensation: bool = True,
) -> torch.Tensor:
    """Joint impedance law ``τ = K (q_d − q) + D (q̇_d − q̇) [+ g(q)]``.

    Args:
        model: a :class:`anticipatory.control.robots.panda.RobotModel` (for ``g``).
        q, dq, q_des, dq_des: ``(*B, n)``.
        K, D: stiffness/damping, scalar, ``(n,)`` or ``(n, n)``.

    Returns:
        ``(*B, n)`` torques (dtype/device of ``q``).
    """
    q, dq, q_des, dq_des = _states("q", ("q", q), ("dq", dq), ("q_des", q_des), ("dq_des", dq_des))
    Km, Dm = _gain(K, q, "K"), _gain(D, q, "D")
    tau = (q_des - q) @ Km.mT + (dq_des - dq) @ Dm.mT  # (*B, n)
    if gravity_compensation:
        tau = tau + model.gravity(q)
    return tau


def computed_torque(
    model: RobotModel, q: Any, dq: Any, q_des: Any, dq_des: Any, ddq_des: Any, K: Any, D: Any
) -> torch.Tensor:
    """Computed-torque (inverse-dynamics) tracking, Eq. (2.8) solved for ``u``:
    ``τ = M(q) (q̈_d + K (q_d − q) + D (q̇_d − q̇)) + C(q, q̇) q̇ + g(q)``.

    Args: as :func:`joint_impedance`, plus ``ddq_des (*B, n)``. Returns ``(*B, n)``.
    """
    q, dq, q_des, dq_des, ddq_des = _states(
        "q", ("q", q), ("dq", dq), ("q_des", q_des), ("dq_des", dq_des), ("ddq_des", ddq_des)
    )
    Km, Dm = _gain(K, q, "K"), _gain(D, q, "D")
    a = ddq_des + (q_des - q) @ Km.mT + (dq_des - dq) @ Dm.mT  # (*B, n) commanded acceleration
    return (model.mass_matrix(q) @ a.unsqueeze(-1)).squeeze(-1) + model.bias(q, dq)
