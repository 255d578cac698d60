"""Robot models: the Franka Emika Panda (kinematics + rigid-body dynamics) and a point mass.

Rigid-body dynamics, thesis Eq. (2.8)::

    M(q) q̈ + C(q, q̇) q̇ + g(q) = u + τ_ext

Public API
----------
``PANDA_URDF: pathlib.Path``
    pybullet_data's ``franka_panda/panda.urdf`` (the single source of kinematics and inertias).
``PANDA_ARM_JOINTS: tuple[str, ...]``
    the 7 arm joint names ``panda_joint1 .. panda_joint7`` (the fingers are fixed).
``class EEFrame(Option)``: ``HAND = "panda_hand"``, ``GRASP = "panda_grasptarget"``
    (the URDF's grasp frame, 0.105 m along the hand's z axis, between the finger tips).
``@dataclass(frozen=True) class Pose(position, rotation)``
    ``position (*B, 3)``, ``rotation (*B, 3, 3)``; properties ``quaternion (*B, 4)`` (lazy) in
    **xyzw** order (PyBullet's convention) with the sign fixed to ``w >= 0``, and
    ``matrix (*B, 4, 4)``.
``class RobotModel(Protocol)`` (runtime-checkable)
    ``n_dof: int``; ``mass_matrix(q) -> (*B, n, n)``; ``bias(q, dq)``, ``gravity(q)``,
    ``coriolis(q, dq)``, ``inverse_dynamics(q, dq, ddq)``, ``forward_dynamics(q, dq, tau)``, all
    taking ``(*B, n)`` tensors and returning ``(*B, n)``.
``class Panda(ee_frame=EEFrame.HAND, tool_offset=None, finger_width=0.0, dtype=torch.float64,
device="cpu")`` (a ``RobotModel``)
    - ``n_dof = 7``; ``joint_names``; ``ee_frame``; ``finger_width``; ``q_min, q_max, dq_max,
      tau_max`` (``(7,)`` tensors from the URDF ``<limit>`` tags); ``q_neutral`` ``(7,)``
      ``[0, -π/4, 0, -3π/4, 0, π/2, π/4]``; ``clamp(q) -> (*B, 7)``.
    - ``to(dtype=None, device=None) -> Panda``: a new model; nothing shared is mutated.
    - ``fk(q) -> Pose``; ``position(q) -> (*B, 3)``; ``jacobian(q) -> (*B, 6, 7)`` geometric
      Jacobian in the base (world) frame, rows ``[v; ω]`` (linear first, PyBullet's order);
      ``fk_jacobian(q) -> (Pose, (*B, 6, 7))``. Differentiable w.r.t. ``q`` (plain autograd, so
      double-backward works). dtype/device follow ``q``; array-likes use the model's dtype.
    - ``mass_matrix(q) -> (*B, 7, 7)``, ``bias(q, dq)`` (= ``C q̇ + g``), ``gravity(q)``,
      ``coriolis(q, dq)`` (= ``C q̇``), ``inverse_dynamics(q, dq, ddq)``,
      ``forward_dynamics(q, dq, tau)``, ``mass_matrix_and_bias(q, dq) -> (M, b)`` (one MuJoCo
      pass): MuJoCo, values only (not differentiable), computed in float64 and returned in
      ``q``'s dtype/device; ``mujoco_model`` (the compiled ``mujoco.MjModel``).
``class URDFRobot(urdf, ee_link, fixed_joints=None, base_link=None, ...)`` (a ``RobotModel``)
    the same kinematics/dynamics for any serial-chain URDF (your own robot), see
    :mod:`anticipatory.control.robots.urdf`.
``panda_hand_position(q) -> (*B, 3)``
    the ``panda_hand`` position from the Panda's published (modified) Denavit–Hartenberg table:
    plain tensor maths, so ``torch.func.vmap``/``hessian`` work through it (pytorch-kinematics'
    chains do not vmap); equal to ``Panda().position(q)`` to ~1e-7 m (tested).
``class PointMass(dim=2, mass=1.0)`` (a ``RobotModel``)
    ``M = m I``, ``C = 0``, ``g = 0``; also ``mass_matrix_and_bias``; dtype/device follow ``q``.

Bad input (wrong last dimension, mismatched shapes, NaN/inf) raises ``ValueError`` naming the
argument; integer tensors raise ``TypeError``.

Kinematics
----------
pytorch-kinematics serial chains built from the URDF, one chain per ``(frame, dtype, device)``
kept in a private cache. ``Chain.to(dtype=...)`` converts a chain *in place*, so a chain is only
ever converted right after it is built for its own cache slot and never afterwards; ``Panda.to``
returns a new ``Panda`` object. Note: pytorch-kinematics parses the URDF ``rpy`` in float32, so the
fixed joint offsets carry ~1e-7 rounding even in float64 (FK agrees with PyBullet to ~1e-7 m).

Dynamics (MuJoCo) and the "8 % mass-matrix mismatch" with PyBullet
-------------------------------------------------------------------
MuJoCo compiles the same URDF with ``<visual>``/``<collision>`` stripped (it rejects the
``package://`` mesh paths), the two finger joints turned into fixed joints at ``finger_width``, and
the compiler options ``fusestatic="false" discardvisual="true" balanceinertia="false"
inertiafromgeom="false"``; joint-limit constraints are disabled.

Finding. The URDF gives *every* link, including the massless frames ``panda_link8`` and
``panda_grasptarget`` (``mass=0``), the placeholder inertia ``diag(0.1, 0.1, 0.1)`` kg m².

* PyBullet without ``URDF_USE_INERTIA_FROM_FILE`` replaces all inertias by those of the collision
  meshes (diagonal 1e-5..3e-2 instead of 0.1), hence a completely different ``M``.
* PyBullet *with* the flag uses the file literally, i.e. the massless links keep 0.1 kg m².
* MuJoCo's URDF importer defaults to ``fusestatic="true"``: bodies attached by fixed joints are
  merged into their parent, and the merge weights by mass, so the inertia of a zero-mass body is
  dropped. ``panda_link8`` and ``panda_grasptarget`` both hang below joint 7, so every diagonal
  entry of ``M`` loses exactly 2 × 0.1 = 0.2 kg m² (max. relative error ~6-8 %), while gravity
  torques (which depend only on masses) still agree. This is what the issue observed.
* ``armature``, ``damping``, ``balanceinertia``, ``discardvisual`` and the inertial ``rpy`` play no
  role (all zero / identity here). With ``fusestatic="false"`` MuJoCo and PyBullet agree to ~1e-15
  relative on ``M``, ``C q̇ + g``, ``g`` and inverse dynamics, and both equal an independent
  numpy composite-rigid-body computation over the URDF's stated link inertias (see the tests).

So MuJoCo's *default import* is the wrong one w.r.t. the file; the URDF itself is physically odd
(a body without mass cannot have rotational inertia), but it is the single source of truth for the
PyBullet plant, so the model keeps the inertias literally. A second PyBullet pitfall: its
``calculateMassMatrix``/``calculateInverseDynamics`` cache an inverse-dynamics tree on the first
call, so a later ``changeDynamics(localInertiaDiagonal=...)`` changes the simulation but not those
queries. ``anticipatory.experiments.panda_scene`` therefore loads the robot with
``URDF_USE_INERTIA_FROM_FILE`` and never changes link inertias.
"""

from __future__ import annotations

import functools
import math
import threading
import xml.etree.ElementTree as ET
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import mujoco
import numpy as np
import pybullet_data
import pytorch_kinematics as pk
import torch

from anticipatory.control.options import Option

__all__ = [
    "PANDA_URDF",
    "PANDA_ARM_JOINTS",
    "EEFrame",
    "Pose",
    "RobotModel",
    "Panda",
    "PointMass",
    "URDFRobot",
    "panda_hand_position",
]

PANDA_URDF: Path = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
PANDA_ARM_JOINTS: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))


class EEFrame(Option):
    """End-effector frame of :class:`Panda` (URDF link names)."""

    __option__ = "ee_frame"

    HAND = "panda_hand"
    GRASP = "panda_grasptarget"



@dataclass(frozen=True)
class Pose:
    """End-effector pose, batched.

    Attributes:
        position: ``(*B, 3)`` in the base frame (metres).
        rotation: ``(*B, 3, 3)`` rotation matrix, columns = frame axes in the base frame.
        quaternion: ``(*B, 4)`` **xyzw** (as PyBullet), sign chosen so that ``w >= 0``; a lazily
            computed property.
    """

    position: torch.Tensor
    rotation: torch.Tensor

    @functools.cached_property
    def quaternion(self) -> torch.Tensor:
        """``(*B, 4)`` xyzw, ``w >= 0`` (computed on first access; differentiable)."""
        return _matrix_to_quat_xyzw(self.rotation)

    @property
    def matrix(self) -> torch.Tensor:
        """``(*B, 4, 4)`` homogeneous transform."""
        top = torch.cat([self.rotation, self.position.unsqueeze(-1)], dim=-1)  # (*B, 3, 4)
        bottom = torch.zeros_like(top[..., :1, :])  # (*B, 1, 4)
        bottom[..., 0, 3] = 1.0
        return torch.cat([top, bottom], dim=-2)


@runtime_checkable
class RobotModel(Protocol):
    """Rigid-body dynamics interface, Eq. (2.8). Inputs ``(*B, n_dof)``, outputs ``(*B, n_dof)``
    (``mass_matrix``: ``(*B, n_dof, n_dof)``)."""

    n_dof: int

    def mass_matrix(self, q: torch.Tensor) -> torch.Tensor: ...

    def bias(self, q: torch.Tensor, dq: torch.Tensor) -> torch.Tensor: ...

    def gravity(self, q: torch.Tensor) -> torch.Tensor: ...

    def coriolis(self, q: torch.Tensor, dq: torch.Tensor) -> torch.Tensor: ...

    def inverse_dynamics(self, q: torch.Tensor, dq: torch.Tensor, ddq: torch.Tensor) -> torch.Tensor: ...

    def forward_dynamics(self, q: torch.Tensor, dq: torch.Tensor, tau: torch.Tensor) -> torch.Tensor: ...


# ----------------------------------------------------------------------------------------------
# input validation
# ----------------------------------------------------------------------------------------------


def _as_state(
    x: Any, name: str, n: int, dtype: torch.dtype, device: torch.device | str
) -> torch.Tensor:
    """Validate a ``(*B, n)`` floating, finite tensor (array-likes get ``dtype``/``device``)."""
    if not isinstance(x, torch.Tensor):
        try:
            x = torch.as_tensor(x, dtype=dtype, device=device)
        except (TypeError, ValueError, RuntimeError) as exc:
            raise TypeError(f"{name} must be a tensor or array-like of shape (*B, {n})") from exc
    if not x.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got dtype {x.dtype}")
    if x.ndim < 1 or x.shape[-1] != n:
        raise ValueError(f"{name} must have shape (*B, {n}), got {tuple(x.shape)}")
    if not bool(torch.isfinite(x).all()):
        raise ValueError(f"{name} must be finite (no NaN/inf)")
    return x


def _same_batch(ref: torch.Tensor, other: torch.Tensor, name: str) -> torch.Tensor:
    if other.shape != ref.shape:
        raise ValueError(f"{name} must have the same shape as q {tuple(ref.shape)}, got {tuple(other.shape)}")
    return other.to(dtype=ref.dtype, device=ref.device)


# ----------------------------------------------------------------------------------------------
# URDF parsing (limits) and pytorch-kinematics chains
# ----------------------------------------------------------------------------------------------


def _urdf_text() -> str:
    return PANDA_URDF.read_text()


_FINGER_JOINTS = {"panda_finger_joint1": 1.0, "panda_finger_joint2": -1.0}  # sign of the y axis


def _stripped_urdf(finger_width: float | None = None) -> str:
    """The Panda URDF without ``<visual>``/``<collision>``/``<contact>`` (MuJoCo rejects the
    ``package://`` mesh paths; pytorch-kinematics warns on the unknown tags).

    With ``finger_width`` given, the two prismatic finger joints become fixed joints at that
    opening (each finger ``finger_width`` metres out along its joint axis ±y of ``panda_hand``) and
    the ``<mimic>`` tag is removed, so that the model has exactly the 7 arm DoF. Inertial data are
    copied verbatim.
    """
    root = ET.fromstring(_urdf_text())
    for link in root.iter("link"):
        for tag in ("visual", "collision", "contact"):
            for child in link.findall(tag):
                link.remove(child)
    if finger_width is not None:
        for joint in root.iter("joint"):
            sign = _FINGER_JOINTS.get(joint.get("name", ""))
            if sign is None:
                continue
            joint.set("type", "fixed")
            for tag in ("limit", "mimic", "axis"):
                for child in joint.findall(tag):
                    joint.remove(child)
            origin = joint.find("origin")
            assert origin is not None
            x, y, z = (float(v) for v in origin.get("xyz", "0 0 0").split())
            origin.set("xyz", f"{x!r} {y + sign * finger_width!r} {z!r}")
    return ET.tostring(root, encoding="unicode")


def _arm_limits() -> dict[str, list[float]]:
    """Position/velocity/effort limits of the 7 arm joints, read from the URDF ``<limit>`` tags."""
    root = ET.fromstring(_urdf_text())
    out: dict[str, list[float]] = {"lower": [], "upper": [], "velocity": [], "effort": []}
    joints = {j.get("name"): j for j in root.iter("joint")}
    for name in PANDA_ARM_JOINTS:
        lim = joints[name].find("limit")
        assert lim is not None, name
        for key in out:
            out[key].append(float(lim.get(key)))  # type: ignore[arg-type]
    return out


_LIMITS = _arm_limits()
_Q_NEUTRAL = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)
_CHAINS: dict[tuple[str, torch.dtype, str], pk.SerialChain] = {}
_CHAIN_LOCK = threading.Lock()


def _chain(frame: EEFrame, dtype: torch.dtype, device: torch.device) -> pk.SerialChain:
    """A private serial chain for ``(frame, dtype, device)``; built once, never mutated after."""
    key = (frame.value, dtype, str(device))
    with _CHAIN_LOCK:
        chain = _CHAINS.get(key)
        if chain is None:
            chain = pk.build_serial_chain_from_urdf(_stripped_urdf().encode(), frame.value)
            chain = chain.to(dtype=dtype, device=device)  # in place, on our fresh object only
            names = tuple(chain.get_joint_parameter_names())
            if names != PANDA_ARM_JOINTS:  # pragma: no cover - URDF sanity
                raise RuntimeError(f"unexpected joint order in the Panda chain: {names}")
            _CHAINS[key] = chain
    return chain


_MJ_COMPILER = (
    '<mujoco><compiler fusestatic="false" discardvisual="true" balanceinertia="false"'
    ' inertiafromgeom="false"/></mujoco>'
)
_MJ_MODELS: dict[float, mujoco.MjModel] = {}


def _mujoco_model(finger_width: float) -> mujoco.MjModel:
    """Compile (once per finger opening) the MuJoCo model of the 7-DoF arm from the URDF.

    ``fusestatic="false"`` is the essential option (see the module docstring): MuJoCo's URDF import
    fuses bodies connected by fixed joints by default, and that fusion drops the rotational
    inertia of the massless links ``panda_link8`` and ``panda_grasptarget``. Joint-limit and
    contact constraints are disabled (this is the rigid-body model of Eq. 2.8 only); the URDF has
    no damping, friction or armature, and none is added.
    """
    with _CHAIN_LOCK:
        model = _MJ_MODELS.get(finger_width)
        if model is None:
            root = ET.fromstring(_stripped_urdf(finger_width))
            root.insert(0, ET.fromstring(_MJ_COMPILER))
            model = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
            model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
            names = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(model.njnt))
            if names != PANDA_ARM_JOINTS or model.nv != 7:  # pragma: no cover - URDF sanity
                raise RuntimeError(f"unexpected MuJoCo joints {names} (nv={model.nv})")
            if np.any(model.dof_armature != 0) or np.any(model.dof_damping != 0):  # pragma: no cover
                raise RuntimeError("MuJoCo model has armature/damping, expected none")
            _MJ_MODELS[finger_width] = model
    return model


def _matrix_to_quat_xyzw(R: torch.Tensor) -> torch.Tensor:
    """``(*B, 3, 3)`` → ``(*B, 4)`` quaternion xyzw with ``w >= 0``."""
    wxyz = pk.matrix_to_quaternion(R)  # pytorch-kinematics returns wxyz
    wxyz = torch.where(wxyz[..., :1] < 0, -wxyz, wxyz)
    return torch.cat([wxyz[..., 1:], wxyz[..., :1]], dim=-1)


def _skew(v: torch.Tensor) -> torch.Tensor:
    """``(*B, 3)`` → ``(*B, 3, 3)`` with ``skew(a) b = a × b``."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack(
        [torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)], -2
    )


# ----------------------------------------------------------------------------------------------
# Panda
# ----------------------------------------------------------------------------------------------


class Panda:
    """Franka Emika Panda: kinematics (pytorch-kinematics) and dynamics (MuJoCo) from one URDF.

    Args:
        ee_frame: :class:`EEFrame` (or its string value) whose pose ``fk`` returns.
        tool_offset: optional ``(3,)`` point in the ``ee_frame`` coordinates; ``fk``/``jacobian``
            then refer to that point (orientation unchanged).
        finger_width: opening of *each* finger in metres, ``[0, 0.04]``; the fingers are rigidly
            fixed at this opening in the dynamics model (they only change the hand's inertia).
        dtype, device: used for array-like inputs and the limit tensors; tensor inputs keep
            their own dtype/device.
    """

    n_dof: int = 7
    joint_names: tuple[str, ...] = PANDA_ARM_JOINTS

    def __init__(
        self,
        ee_frame: EEFrame | str = EEFrame.HAND,
        tool_offset: Sequence[float] | torch.Tensor | None = None,
        finger_width: float = 0.0,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str = "cpu",
    ) -> None:
        self.ee_frame = EEFrame.parse(ee_frame)
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        self.dtype = dtype
        self.device = torch.device(device)
        if tool_offset is None:
            self._tool: torch.Tensor | None = None
        else:
            tool = torch.as_tensor(tool_offset, dtype=torch.float64).detach().clone()
            if tool.shape != (3,) or not bool(torch.isfinite(tool).all()):
                raise ValueError(f"tool_offset must be a finite (3,) vector, got {tool_offset!r}")
            self._tool = tool
        fw = float(finger_width)
        if not (0.0 <= fw <= 0.04):
            raise ValueError(f"finger_width must be in [0, 0.04] m, got {finger_width!r}")
        self.finger_width = fw
        kw = {"dtype": dtype, "device": self.device}
        self.q_min = torch.tensor(_LIMITS["lower"], **kw)
        self.q_max = torch.tensor(_LIMITS["upper"], **kw)
        self.dq_max = torch.tensor(_LIMITS["velocity"], **kw)
        self.tau_max = torch.tensor(_LIMITS["effort"], **kw)
        self.q_neutral = torch.tensor(_Q_NEUTRAL, **kw)
        self._data: mujoco.MjData | None = None
        self._data_lock = threading.Lock()

    def __repr__(self) -> str:
        tool = None if self._tool is None else self._tool.tolist()
        return (
            f"Panda(ee_frame={self.ee_frame.value!r}, tool_offset={tool}, finger_width={self.finger_width},"
            f" dtype={self.dtype}, device={self.device})"
        )

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None) -> Panda:
        """A new :class:`Panda` with another default dtype/device (``self`` is unchanged)."""
        return Panda(
            self.ee_frame,
            None if self._tool is None else self._tool,
            self.finger_width,
            dtype=self.dtype if dtype is None else dtype,
            device=self.device if device is None else device,
        )

    # --- kinematics -----------------------------------------------------------------------

    def _q(self, q: Any, name: str = "q") -> torch.Tensor:
        return _as_state(q, name, self.n_dof, self.dtype, self.device)

    def _transforms(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """FK + geometric Jacobian of the chain end. ``q (*B, 7)`` → ``T (*B, 4, 4)``, ``J (*B, 6, 7)``."""
        chain = _chain(self.ee_frame, q.dtype, q.device)
        batch = q.shape[:-1]
        qf = q.reshape(-1, self.n_dof)  # (N, 7)
        # plain autograd (analytical_grad=False) so that J itself is differentiable in q
        all_T = chain.forward_kinematics_tensor(qf, analytical_grad=False)  # (frames, N, 4, 4)
        J, T = chain.jacobian_tensor(qf, ret_eef_pose=True, all_transforms=all_T)  # (N,6,7), (N,4,4)
        if self._tool is not None:
            tool = self._tool.to(dtype=q.dtype, device=q.device)
            r = T[:, :3, :3] @ tool  # (N, 3) offset in the base frame
            T = T.clone()
            T[:, :3, 3] = T[:, :3, 3] + r
            # v_tool = v + ω × r = v - [r]× ω
            J = torch.cat([J[:, :3] - _skew(r) @ J[:, 3:], J[:, 3:]], dim=1)
        return T.reshape(*batch, 4, 4), J.reshape(*batch, 6, self.n_dof)

    def fk(self, q: Any) -> Pose:
        """End-effector pose. ``q``: ``(*B, 7)`` → :class:`Pose` with ``(*B, ...)`` fields."""
        q = self._q(q)
        T, _ = self._transforms(q)
        R = T[..., :3, :3]
        return Pose(position=T[..., :3, 3], rotation=R)

    def position(self, q: Any) -> torch.Tensor:
        """End-effector position ``(*B, 3)`` for ``q`` ``(*B, 7)``."""
        return self.fk(q).position

    def jacobian(self, q: Any) -> torch.Tensor:
        """Geometric Jacobian ``(*B, 6, 7)`` in the base frame, rows ``[v; ω]``."""
        q = self._q(q)
        return self._transforms(q)[1]

    def fk_jacobian(self, q: Any) -> tuple[Pose, torch.Tensor]:
        """``(fk(q), jacobian(q))`` from a single FK pass."""
        q = self._q(q)
        T, J = self._transforms(q)
        R = T[..., :3, :3]
        return Pose(position=T[..., :3, 3], rotation=R), J

    # --- dynamics (MuJoCo), Eq. (2.8) ------------------------------------------------------
    # Every method loops over the flattened batch in MuJoCo (float64) and returns a tensor with
    # q's dtype/device. These are NOT differentiable (values only; inputs are detached).

    @property
    def mujoco_model(self) -> mujoco.MjModel:
        """The compiled MuJoCo model (7 DoF, fingers fixed at ``finger_width``). Do not modify."""
        return _mujoco_model(self.finger_width)

    def _mj_data(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        model = self.mujoco_model
        with self._data_lock:
            if self._data is None:
                self._data = mujoco.MjData(model)  # per instance: MjData is scratch memory
        return model, self._data

    def _mj_eval(self, what: str, q: torch.Tensor, *others: torch.Tensor) -> torch.Tensor:
        model, data = self._mj_data()
        batch = q.shape[:-1]
        arrs = [x.detach().reshape(-1, self.n_dof).to("cpu", torch.float64).numpy() for x in (q, *others)]
        n = arrs[0].shape[0]
        nd = self.n_dof
        shape = {"M": (n, nd, nd), "M+bias": (n, nd, nd + 1)}.get(what, (n, nd))
        out = np.empty(shape)
        with self._data_lock:
            for i in range(n):
                data.qpos[:] = arrs[0][i]
                data.qvel[:] = arrs[1][i] if what in ("bias", "inverse", "M+bias") else 0.0
                if what == "inverse":
                    data.qacc[:] = arrs[2][i]
                    mujoco.mj_inverse(model, data)  # qfrc_inverse = M q̈ + C q̇ + g
                    out[i] = data.qfrc_inverse
                    continue
                mujoco.mj_forward(model, data)
                if what == "M":
                    mujoco.mj_fullM(model, data, out[i])  # MuJoCo >= 3.3 signature
                elif what == "M+bias":
                    M = np.empty((nd, nd))
                    mujoco.mj_fullM(model, data, M)
                    out[i, :, :nd], out[i, :, nd] = M, data.qfrc_bias
                else:  # qfrc_bias = C(q, q̇) q̇ + g(q) (recursive Newton-Euler with q̈ = 0)
                    out[i] = data.qfrc_bias
        res = torch.from_numpy(out).to(dtype=q.dtype, device=q.device)
        return res.reshape(*batch, *res.shape[1:])

    def mass_matrix(self, q: Any) -> torch.Tensor:
        """Joint-space inertia ``M(q)`` of Eq. (2.8): ``(*B, 7)`` → ``(*B, 7, 7)`` (symmetric PD)."""
        return self._mj_eval("M", self._q(q))

    def mass_matrix_and_bias(self, q: Any, dq: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """``(M(q) (*B, 7, 7), C(q, q̇) q̇ + g(q) (*B, 7))`` from one MuJoCo pass per sample."""
        q = self._q(q)
        dq = _same_batch(q, self._q(dq, "dq"), "dq")
        both = self._mj_eval("M+bias", q, dq)  # (*B, 7, 8)
        return both[..., :7].contiguous(), both[..., 7].contiguous()

    def bias(self, q: Any, dq: Any) -> torch.Tensor:
        """``C(q, q̇) q̇ + g(q)`` of Eq. (2.8): ``(*B, 7), (*B, 7)`` → ``(*B, 7)``."""
        q = self._q(q)
        dq = _same_batch(q, self._q(dq, "dq"), "dq")
        return self._mj_eval("bias", q, dq)

    def gravity(self, q: Any) -> torch.Tensor:
        """Gravity torques ``g(q)`` ``(*B, 7)`` (gravity ``-9.81 e_z`` in the base frame)."""
        return self._mj_eval("gravity", self._q(q))

    def coriolis(self, q: Any, dq: Any) -> torch.Tensor:
        """Coriolis/centrifugal torques ``C(q, q̇) q̇`` ``(*B, 7)``."""
        return self.bias(q, dq) - self.gravity(q)

    def inverse_dynamics(self, q: Any, dq: Any, ddq: Any) -> torch.Tensor:
        """``u = M(q) q̈ + C(q, q̇) q̇ + g(q)`` (Eq. 2.8 with ``τ_ext = 0``), ``(*B, 7)`` each."""
        q = self._q(q)
        dq = _same_batch(q, self._q(dq, "dq"), "dq")
        ddq = _same_batch(q, self._q(ddq, "ddq"), "ddq")
        return self._mj_eval("inverse", q, dq, ddq)

    def forward_dynamics(self, q: Any, dq: Any, tau: Any) -> torch.Tensor:
        """``q̈ = M(q)⁻¹ (τ − C(q, q̇) q̇ − g(q))`` by a Cholesky solve; ``(*B, 7)`` each."""
        q = self._q(q)
        dq = _same_batch(q, self._q(dq, "dq"), "dq")
        tau = _same_batch(q, self._q(tau, "tau"), "tau")
        M = self.mass_matrix(q)  # (*B, 7, 7)
        rhs = (tau - self.bias(q, dq)).unsqueeze(-1)  # (*B, 7, 1)
        return torch.cholesky_solve(rhs, torch.linalg.cholesky(M)).squeeze(-1)

    def clamp(self, q: torch.Tensor) -> torch.Tensor:
        """Clamp ``q`` ``(*B, 7)`` to the joint limits."""
        q = self._q(q)
        return torch.clamp(q, self.q_min.to(q), self.q_max.to(q))


# ----------------------------------------------------------------------------------------------
# point mass
# ----------------------------------------------------------------------------------------------


class PointMass:
    """A point mass in ``dim`` dimensions: ``M = m I``, ``C = 0``, ``g = 0`` (Eq. 2.8).

    All methods take ``(*B, dim)`` tensors; dtype/device follow ``q``.
    """

    def __init__(self, dim: int = 2, mass: float = 1.0) -> None:
        if not isinstance(dim, int) or isinstance(dim, bool) or dim < 1:
            raise ValueError(f"dim must be a positive int, got {dim!r}")
        if not (isinstance(mass, (int, float)) and math.isfinite(mass) and mass > 0):
            raise ValueError(f"mass must be a positive finite float, got {mass!r}")
        self.n_dof = dim
        self.mass = float(mass)

    def __repr__(self) -> str:
        return f"PointMass(dim={self.n_dof}, mass={self.mass})"

    def _q(self, q: Any, name: str = "q") -> torch.Tensor:
        return _as_state(q, name, self.n_dof, torch.float64, "cpu")

    def mass_matrix(self, q: Any) -> torch.Tensor:
        """``(*B, dim)`` → ``(*B, dim, dim)`` = ``m I``."""
        q = self._q(q)
        eye = torch.eye(self.n_dof, dtype=q.dtype, device=q.device)
        return (self.mass * eye).expand(*q.shape[:-1], self.n_dof, self.n_dof).clone()

    def mass_matrix_and_bias(self, q: Any, dq: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """``(m I (*B, dim, dim), zeros (*B, dim))``."""
        return self.mass_matrix(q), self.bias(q, dq)

    def gravity(self, q: Any) -> torch.Tensor:
        """``(*B, dim)`` → zeros ``(*B, dim)``."""
        return torch.zeros_like(self._q(q))

    def coriolis(self, q: Any, dq: Any) -> torch.Tensor:
        """``C(q, q̇) q̇`` = zeros ``(*B, dim)``."""
        q = self._q(q)
        _same_batch(q, self._q(dq, "dq"), "dq")
        return torch.zeros_like(q)

    def bias(self, q: Any, dq: Any) -> torch.Tensor:
        """``C q̇ + g`` = zeros ``(*B, dim)``."""
        return self.coriolis(q, dq)

    def inverse_dynamics(self, q: Any, dq: Any, ddq: Any) -> torch.Tensor:
        """``τ = m q̈`` ``(*B, dim)``."""
        q = self._q(q)
        _same_batch(q, self._q(dq, "dq"), "dq")
        return self.mass * _same_batch(q, self._q(ddq, "ddq"), "ddq")

    def forward_dynamics(self, q: Any, dq: Any, tau: Any) -> torch.Tensor:
        """``q̈ = τ / m`` ``(*B, dim)``."""
        q = self._q(q)
        _same_batch(q, self._q(dq, "dq"), "dq")
        return _same_batch(q, self._q(tau, "tau"), "tau") / self.mass




# ----------------------------------------------------------------------------- functional FK
# Franka's modified (Craig) DH parameters (a_{i-1}, d_i, alpha_{i-1}) of joints 1..7; the flange
# (link8, where panda_hand sits, rotated about z only) is 0.107 m along joint 7's z axis.
_PANDA_DH = (
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -math.pi / 2),
    (0.0, 0.316, math.pi / 2),
    (0.0825, 0.0, math.pi / 2),
    (-0.0825, 0.384, -math.pi / 2),
    (0.0, 0.0, math.pi / 2),
    (0.088, 0.0, math.pi / 2),
)
_PANDA_FLANGE = 0.107


def panda_hand_position(q: torch.Tensor) -> torch.Tensor:
    """Position ``(*B, 3)`` of the Panda's ``panda_hand`` frame at joint angles ``q (*B, 7)``.

    Modified DH: ``T_i = Rot_x(α_{i−1}) Trans_x(a_{i−1}) Rot_z(q_i) Trans_z(d_i)``. Written with
    elementwise tensor operations only (no data-dependent control flow, no ``.item()``) so that
    ``torch.func`` transforms (``vmap``, ``jacrev``, ``hessian``) apply, e.g. inside
    :func:`anticipatory.control.implicit.ilqr_differentiable`'s vmapped second derivatives.
    """
    if not isinstance(q, torch.Tensor):
        raise TypeError(f"q must be a torch.Tensor, got {type(q).__name__}")
    if not q.is_floating_point():
        raise TypeError(f"q must be floating point, got {q.dtype}")
    if q.shape[-1:] != (7,):
        raise ValueError(f"q must be (*B, 7), got {tuple(q.shape)}")
    R = None
    p = torch.zeros(*q.shape[:-1], 3, dtype=q.dtype, device=q.device)
    for i, (a, d, al) in enumerate(_PANDA_DH):
        ca, sa = math.cos(al), math.sin(al)
        ct, st = torch.cos(q[..., i]), torch.sin(q[..., i])
        zero = torch.zeros_like(ct)
        # Rot_x(α) Rot_z(θ): columns x, y, z of the joint frame in its parent's frame.
        Ri = torch.stack(
            [torch.stack([ct, -st, zero], -1), torch.stack([st * ca, ct * ca, zero - sa], -1),
             torch.stack([st * sa, ct * sa, zero + ca], -1)], -2,
        )  # fmt: skip
        ti = torch.stack([zero + a, zero - sa * d, zero + ca * d], -1)
        if R is None:
            R, p = Ri, ti
        else:
            p = p + (R @ ti.unsqueeze(-1)).squeeze(-1)
            R = R @ Ri
    return p + _PANDA_FLANGE * R[..., :, 2]


from anticipatory.control.robots.urdf import URDFRobot  # noqa: E402  (any URDF; imports this module lazily)
