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
``Pose``, ``RobotModel``, ``PointMass``
    defined in :mod:`anticipatory.control.robots.model` (importable from here too): ``Pose(position
    (*B, 3), rotation (*B, 3, 3))`` with ``quaternion (*B, 4)`` (lazy, **xyzw**, ``w >= 0``) and
    ``matrix (*B, 4, 4)``; the ``RobotModel`` protocol of Eq. (2.8); the point mass.
``class Panda(ee_frame=EEFrame.HAND, tool_offset=None, finger_width=0.0, dtype=torch.float64,
device="cpu")`` (a :class:`~anticipatory.control.robots.urdf.URDFRobot`, so a ``RobotModel``)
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
    The Panda is the ``URDFRobot`` of pybullet_data's URDF with ``ee_link = ee_frame`` and the two
    finger joints fixed at ``finger_width``: one kinematics and one MuJoCo evaluator for both.
``panda_hand_position(q) -> (*B, 3)``
    the ``panda_hand`` position from the Panda's published (modified) Denavit–Hartenberg table:
    plain tensor maths, so ``torch.func.vmap``/``hessian`` work through it (pytorch-kinematics'
    chains do not vmap); equal to ``Panda().position(q)`` to ~1e-7 m (tested).

Bad input (wrong last dimension, mismatched shapes, NaN/inf) raises ``ValueError`` naming the
argument; integer tensors raise ``TypeError``.

Kinematics
----------
pytorch-kinematics serial chains built from the URDF, one chain per ``(frame, dtype, device)``
kept in :mod:`~anticipatory.control.robots.urdf`'s cache. ``Chain.to(dtype=...)`` converts a chain
*in place*, so a chain is only ever converted right after it is built for its own cache slot and
never afterwards; ``Panda.to`` returns a new ``Panda`` object. Note: pytorch-kinematics parses the
URDF ``rpy`` in float32, so the fixed joint offsets carry ~1e-7 rounding even in float64 (FK agrees
with PyBullet to ~1e-7 m).

Dynamics (MuJoCo) and the "8 % mass-matrix mismatch" with PyBullet
-------------------------------------------------------------------
MuJoCo compiles the same URDF (:mod:`~anticipatory.control.robots.urdf`) with
``<visual>``/``<collision>`` stripped (it rejects the ``package://`` mesh paths), the two finger
joints turned into fixed joints at ``finger_width``, and the compiler options
``fusestatic="false" discardvisual="true" balanceinertia="false" inertiafromgeom="false"``;
joint-limit constraints are disabled.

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
from collections.abc import Sequence
from pathlib import Path

import pybullet_data
import torch

from anticipatory.control.options import Option
from anticipatory.control.robots.model import PointMass, Pose, RobotModel
from anticipatory.control.robots.urdf import URDFRobot

__all__ = [
    "PANDA_URDF",
    "PANDA_ARM_JOINTS",
    "EEFrame",
    "Pose",
    "RobotModel",
    "Panda",
    "PointMass",
    "panda_hand_position",
]

PANDA_URDF: Path = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
PANDA_ARM_JOINTS: tuple[str, ...] = tuple(f"panda_joint{i}" for i in range(1, 8))
_FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")  # prismatic along ±y of panda_hand
_Q_NEUTRAL = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)


class EEFrame(Option):
    """End-effector frame of :class:`Panda` (URDF link names)."""

    __option__ = "ee_frame"

    HAND = "panda_hand"
    GRASP = "panda_grasptarget"


@functools.cache
def _urdf_text() -> str:
    return PANDA_URDF.read_text()


class Panda(URDFRobot):
    """Franka Emika Panda: kinematics (pytorch-kinematics) and dynamics (MuJoCo) from one URDF.

    A :class:`~anticipatory.control.robots.urdf.URDFRobot` of pybullet_data's ``panda.urdf`` with
    the finger joints fixed at ``finger_width``.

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
        fw = float(finger_width)
        if not (0.0 <= fw <= 0.04):
            raise ValueError(f"finger_width must be in [0, 0.04] m, got {finger_width!r}")
        super().__init__(_urdf_text(), self.ee_frame.value, fixed_joints=dict.fromkeys(_FINGER_JOINTS, fw),
                         dtype=dtype, device=device, tool_offset=tool_offset)  # fmt: skip
        if self.joint_names != PANDA_ARM_JOINTS:  # pragma: no cover - URDF sanity
            raise RuntimeError(f"unexpected joint order in the Panda chain: {self.joint_names}")
        self.finger_width = fw
        self.q_neutral = torch.tensor(_Q_NEUTRAL, dtype=dtype, device=self.device)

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
            self._tool,
            self.finger_width,
            dtype=self.dtype if dtype is None else dtype,
            device=self.device if device is None else device,
        )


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
