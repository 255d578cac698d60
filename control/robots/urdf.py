"""A :class:`~anticipatory.control.robots.model.RobotModel` for any serial-chain URDF (your own robot).

``URDFRobot(urdf, ee_link, fixed_joints=None, base_link=None, dtype=torch.float64, device="cpu",
tool_offset=None)``:

* kinematics: a pytorch-kinematics serial chain from ``base_link`` (default: the URDF root) to
  ``ee_link``; ``fk(q) -> Pose``, ``position``, ``jacobian(q) -> (*B, 6, n)`` (geometric, base frame,
  rows ``[v; ω]``), ``fk_jacobian``; differentiable in ``q`` (plain autograd, so double backward
  works); with ``tool_offset`` ``(3,)`` (in ``ee_link`` coordinates) they refer to that point;
* dynamics of Eq. (2.8) ``M(q) q̈ + C(q, q̇) q̇ + g(q) = u``: MuJoCo compiled from the same URDF with
  ``fusestatic="false"`` (MuJoCo's default fuses bodies attached by fixed joints and drops the
  rotational inertia of massless ones: the 6-8 % mass-matrix error found on the Panda, see
  :mod:`anticipatory.control.robots.panda`), ``inertiafromgeom="false"``, ``balanceinertia="false"``, no visuals,
  collisions or joint-limit constraints; values only (not differentiable), float64 inside;
* limits ``q_min, q_max, dq_max, tau_max`` ``(n,)`` from the ``<limit>`` tags (±inf if absent);
  the URDF's joint ``damping`` and ``friction`` ``(n,)`` are reported, not added to Eq. (2.8).

Every movable joint of the URDF must be either on the chain (the ``n`` degrees of freedom, in chain
order) or listed in ``fixed_joints`` ``{name: position}`` (m or rad): those are rigidly fixed at that
position (e.g. a gripper's fingers), so that the dynamics model has exactly the chain's DoF. Mesh
paths (``package://``) are never loaded.

The parsed URDF, the MuJoCo model and the pytorch-kinematics chains (one per dtype/device; a
chain's ``to`` converts it in place, so each is converted once, right after it is built) are
cached per ``(urdf text, ee_link, fixed_joints, base_link)`` and shared by the instances, which
never modify them; each instance has its own ``MjData`` scratch memory.
"""

from __future__ import annotations

import functools
import math
import threading
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytorch_kinematics as pk
import torch

from anticipatory.control.robots.model import Pose, as_state, same_batch, skew

__all__ = ["URDFRobot"]

_MJ_COMPILER = (
    '<mujoco><compiler fusestatic="false" discardvisual="true" balanceinertia="false"'
    ' inertiafromgeom="false"/></mujoco>'
)
_MOVABLE = ("revolute", "continuous", "prismatic")


def _floats(text: str | None, n: int = 3) -> np.ndarray:
    return np.zeros(n) if text is None else np.array([float(v) for v in text.split()])


def _rpy_matrix(rpy: np.ndarray) -> np.ndarray:
    """URDF rpy (fixed axes x, y, z): ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def _matrix_rpy(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`_rpy_matrix` (pitch in [-π/2, π/2])."""
    p = math.asin(max(-1.0, min(1.0, -R[2, 0])))
    if abs(math.cos(p)) > 1e-12:
        return np.array([math.atan2(R[2, 1], R[2, 2]), p, math.atan2(R[1, 0], R[0, 0])])
    return np.array([math.atan2(-R[1, 2], R[1, 1]), p, 0.0])  # gimbal lock: roll absorbs yaw


def _axis_rotation(axis: np.ndarray, angle: float) -> np.ndarray:
    a = axis / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


@dataclass(frozen=True)
class _Compiled:
    """What a URDF compiles to (shared, never modified): see :func:`_compile`."""

    stripped: str  # the URDF without visual/collision/contact (the chains are built from it)
    joint_names: tuple[str, ...]
    limits: dict[str, tuple[float, ...]]
    damping: tuple[float, ...]
    friction: tuple[float, ...]
    model: mujoco.MjModel


_LOCK = threading.Lock()
_CHAINS: dict[tuple, Any] = {}


@functools.lru_cache(maxsize=32)
def _compile(text: str, ee_link: str, fixed_items: tuple[tuple[str, float], ...], base_link: str | None) -> _Compiled:
    """Parse ``text``, check the chain to ``ee_link`` and compile the MuJoCo model (Eq. 2.8)."""
    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ValueError(f"urdf is neither a readable .urdf file nor URDF XML: {exc}") from exc
    links = {lk.get("name") for lk in root.iter("link")}
    if ee_link not in links:
        raise ValueError(f"ee_link {ee_link!r} is not a link of the URDF (links: {sorted(links)})")
    if base_link is not None and base_link not in links:
        raise ValueError(f"base_link {base_link!r} is not a link of the URDF")
    for link in root.iter("link"):  # meshes are never needed (and MuJoCo rejects package:// paths)
        for tag in ("visual", "collision", "contact"):
            for child in link.findall(tag):
                link.remove(child)
    fixed = dict(fixed_items)
    stripped = ET.tostring(root, encoding="unicode")
    kw = {} if base_link is None else {"root_link_name": base_link}
    chain = pk.build_serial_chain_from_urdf(stripped.encode(), ee_link, **kw)
    joint_names: tuple[str, ...] = tuple(chain.get_joint_parameter_names())
    n_dof = len(joint_names)
    if n_dof == 0:
        raise ValueError(f"the chain to {ee_link!r} has no movable joint")
    joints = {j.get("name"): j for j in root.iter("joint")}
    bad = [n for n in fixed if n not in joints or joints[n].get("type") not in _MOVABLE or n in joint_names]
    if bad:
        raise ValueError(f"fixed_joints must name movable joints off the chain, got {bad}")
    off_chain = [n for n, j in joints.items() if j.get("type") in _MOVABLE and n not in joint_names]
    missing = [n for n in off_chain if n not in fixed]
    if missing:
        raise ValueError(f"movable joints {missing} are not on the chain to {ee_link!r}: give their positions "
                         f"in fixed_joints so that the dynamics has the chain's {n_dof} DoF")
    lim: dict[str, list[float]] = {"lower": [], "upper": [], "velocity": [], "effort": []}
    for n in joint_names:
        tag = joints[n].find("limit")
        cont = joints[n].get("type") == "continuous"
        for key in lim:
            v = None if tag is None or cont and key in ("lower", "upper") else tag.get(key)
            lim[key].append(float(v) if v is not None else (-math.inf if key == "lower" else math.inf))
    # Dynamics: off-chain joints become fixed joints at their position, then MuJoCo compiles.
    for n, pos in fixed.items():
        j = joints[n]
        origin = j.find("origin")
        if origin is None:
            origin = ET.SubElement(j, "origin")
        xyz, rpy = _floats(origin.get("xyz")), _floats(origin.get("rpy"))
        axis_tag = j.find("axis")
        axis = _floats(axis_tag.get("xyz")) if axis_tag is not None else np.array([1.0, 0.0, 0.0])
        R = _rpy_matrix(rpy)
        if j.get("type") == "prismatic":
            xyz = xyz + R @ (axis / np.linalg.norm(axis)) * pos
        else:
            rpy = _matrix_rpy(R @ _axis_rotation(axis, pos))
        origin.set("xyz", " ".join(repr(float(v)) for v in xyz))
        origin.set("rpy", " ".join(repr(float(v)) for v in rpy))
        j.set("type", "fixed")
        for tag in ("limit", "mimic", "axis", "dynamics"):
            for child in j.findall(tag):
                j.remove(child)
    root.insert(0, ET.fromstring(_MJ_COMPILER))
    model = mujoco.MjModel.from_xml_string(ET.tostring(root, encoding="unicode"))
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_CONSTRAINT)
    # Eq. (2.8) is the rigid-body model: the URDF's <dynamics damping friction> (which MuJoCo
    # imports as passive forces) are kept in ``damping``/``friction`` for the user, not in M, C, g.
    damping, friction = tuple(model.dof_damping.tolist()), tuple(model.dof_frictionloss.tolist())
    model.dof_damping[:] = 0.0
    model.dof_frictionloss[:] = 0.0
    model.dof_armature[:] = 0.0
    names = tuple(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(model.njnt))
    if names != joint_names or model.nv != n_dof:
        raise ValueError(f"the dynamics model has joints {names}, the chain {joint_names}: a URDF whose "
                         "root is not base_link, or a tree with other branches, is not a serial chain here")
    return _Compiled(stripped, joint_names, {k: tuple(v) for k, v in lim.items()}, damping, friction, model)


class URDFRobot:
    """Kinematics (pytorch-kinematics) and dynamics (MuJoCo) of a serial chain in a URDF.

    Args:
        urdf: path to the ``.urdf`` file or its XML text.
        ee_link: the link whose pose ``fk`` returns (the chain's end).
        fixed_joints: ``{joint name: position}`` for movable joints off the chain (fixed there).
        base_link: the chain's root (default: the URDF's root link).
        dtype, device: for array-like inputs and the limit tensors; tensors keep their own.
        tool_offset: optional ``(3,)`` point in ``ee_link`` coordinates; ``fk``/``jacobian`` then
            refer to that point (orientation unchanged).
    """

    def __init__(self, urdf: str | Path, ee_link: str, fixed_joints: Mapping[str, float] | None = None,
                 base_link: str | None = None, dtype: torch.dtype = torch.float64,
                 device: torch.device | str = "cpu",
                 tool_offset: Sequence[float] | torch.Tensor | None = None) -> None:  # fmt: skip
        text = Path(urdf).read_text() if Path(str(urdf)).suffix == ".urdf" and Path(urdf).is_file() else str(urdf)
        if not isinstance(dtype, torch.dtype) or not dtype.is_floating_point:
            raise TypeError(f"dtype must be a floating torch.dtype, got {dtype!r}")
        fixed = tuple(sorted((str(k), float(v)) for k, v in (fixed_joints or {}).items()))
        self._key = (text, ee_link, fixed, base_link)
        self._c = _compile(*self._key)
        self.dtype, self.device = dtype, torch.device(device)
        self.ee_link, self.base_link = ee_link, base_link
        self.joint_names: tuple[str, ...] = self._c.joint_names
        self.n_dof = len(self.joint_names)
        if tool_offset is None:
            self._tool: torch.Tensor | None = None
        else:
            tool = torch.as_tensor(tool_offset, dtype=torch.float64).detach().clone()
            if tool.shape != (3,) or not bool(torch.isfinite(tool).all()):
                raise ValueError(f"tool_offset must be a finite (3,) vector, got {tool_offset!r}")
            self._tool = tool
        tk = {"dtype": dtype, "device": self.device}
        lim = self._c.limits
        self.q_min, self.q_max = torch.tensor(lim["lower"], **tk), torch.tensor(lim["upper"], **tk)
        self.dq_max, self.tau_max = torch.tensor(lim["velocity"], **tk), torch.tensor(lim["effort"], **tk)
        self.damping = torch.tensor(self._c.damping, **tk)
        self.friction = torch.tensor(self._c.friction, **tk)
        self._data: mujoco.MjData | None = None
        self._data_lock = threading.Lock()

    def __repr__(self) -> str:
        return f"URDFRobot(ee_link={self.ee_link!r}, n_dof={self.n_dof}, joints={self.joint_names})"

    # --- kinematics -----------------------------------------------------------------------
    def _q(self, q: Any, name: str = "q") -> torch.Tensor:
        return as_state(q, name, self.n_dof, self.dtype, self.device)

    def _chain(self, dtype: torch.dtype, device: torch.device):
        key = (*self._key, dtype, str(device))
        with _LOCK:
            ch = _CHAINS.get(key)
            if ch is None:  # Chain.to converts in place: a fresh chain per (dtype, device)
                kw = {} if self.base_link is None else {"root_link_name": self.base_link}
                ch = pk.build_serial_chain_from_urdf(self._c.stripped.encode(), self.ee_link, **kw)
                ch = ch.to(dtype=dtype, device=device)
                _CHAINS[key] = ch
        return ch

    def _transforms(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """FK + geometric Jacobian of the chain end (or the tool point): ``T (*B, 4, 4)``, ``J (*B, 6, n)``."""
        chain = self._chain(q.dtype, q.device)
        batch = q.shape[:-1]
        qf = q.reshape(-1, self.n_dof)  # (N, n)
        # plain autograd (analytical_grad=False) so that J itself is differentiable in q
        all_T = chain.forward_kinematics_tensor(qf, analytical_grad=False)  # (frames, N, 4, 4)
        J, T = chain.jacobian_tensor(qf, ret_eef_pose=True, all_transforms=all_T)  # (N, 6, n), (N, 4, 4)
        if self._tool is not None:
            tool = self._tool.to(dtype=q.dtype, device=q.device)
            r = T[:, :3, :3] @ tool  # (N, 3) offset in the base frame
            T = T.clone()
            T[:, :3, 3] = T[:, :3, 3] + r
            # v_tool = v + ω × r = v - [r]× ω
            J = torch.cat([J[:, :3] - skew(r) @ J[:, 3:], J[:, 3:]], dim=1)
        return T.reshape(*batch, 4, 4), J.reshape(*batch, 6, self.n_dof)

    def fk_jacobian(self, q: Any) -> tuple[Pose, torch.Tensor]:
        """``(Pose, J (*B, 6, n))`` of the end effector for ``q (*B, n)``, one FK pass."""
        q = self._q(q)
        T, J = self._transforms(q)
        return Pose(position=T[..., :3, 3], rotation=T[..., :3, :3]), J

    def fk(self, q: Any) -> Pose:
        """End-effector :class:`~anticipatory.control.robots.model.Pose` for ``q (*B, n)``."""
        q = self._q(q)
        T, _ = self._transforms(q)
        return Pose(position=T[..., :3, 3], rotation=T[..., :3, :3])

    def position(self, q: Any) -> torch.Tensor:
        """End-effector position ``(*B, 3)``."""
        return self.fk(q).position

    def jacobian(self, q: Any) -> torch.Tensor:
        """Geometric Jacobian ``(*B, 6, n)`` in the base frame, rows ``[v; ω]``."""
        return self._transforms(self._q(q))[1]

    # --- dynamics (MuJoCo), Eq. (2.8) ------------------------------------------------------
    # Every method loops over the flattened batch in MuJoCo (float64) and returns a tensor with
    # q's dtype/device. These are NOT differentiable (values only; inputs are detached).

    @property
    def mujoco_model(self) -> mujoco.MjModel:
        """The compiled MuJoCo model (the chain's DoF only; shared between instances). Do not modify."""
        return self._c.model

    def _eval(self, what: str, q: torch.Tensor, *others: torch.Tensor) -> torch.Tensor:
        """The one MuJoCo evaluator: ``"M+bias"`` ``(*B, n, n+1)``, ``"bias"`` (``C q̇ + g`` with
        ``others = (dq,)``, ``g`` without) or ``"inverse"`` (``M q̈ + C q̇ + g``, ``others = (dq, ddq)``)."""
        n = self.n_dof
        model = self._c.model
        arrs = [x.detach().reshape(-1, n).to("cpu", torch.float64).numpy() for x in (q, *others)]
        N = arrs[0].shape[0]
        out = np.empty((N, n, n + 1) if what == "M+bias" else (N, n))
        with self._data_lock:
            if self._data is None:
                self._data = mujoco.MjData(model)  # per instance: MjData is scratch memory
            data = self._data
            for i in range(N):
                data.qpos[:] = arrs[0][i]
                data.qvel[:] = arrs[1][i] if len(arrs) > 1 else 0.0
                if what == "inverse":
                    data.qacc[:] = arrs[2][i]
                    mujoco.mj_inverse(model, data)  # qfrc_inverse = M q̈ + C q̇ + g
                    out[i] = data.qfrc_inverse
                    continue
                mujoco.mj_forward(model, data)
                if what == "M+bias":
                    M = np.empty((n, n))
                    mujoco.mj_fullM(model, data, M)  # MuJoCo >= 3.3 signature
                    out[i, :, :n], out[i, :, n] = M, data.qfrc_bias
                else:  # qfrc_bias = C(q, q̇) q̇ + g(q) (recursive Newton-Euler with q̈ = 0)
                    out[i] = data.qfrc_bias
        res = torch.from_numpy(out).to(dtype=q.dtype, device=q.device)
        return res.reshape(*q.shape[:-1], *res.shape[1:])

    def _pair(self, q: Any, dq: Any, name: str = "dq") -> tuple[torch.Tensor, torch.Tensor]:
        q = self._q(q)
        return q, same_batch(q, self._q(dq, name), name)

    def mass_matrix_and_bias(self, q: Any, dq: Any) -> tuple[torch.Tensor, torch.Tensor]:
        """``(M(q) (*B, n, n), C(q, q̇) q̇ + g(q) (*B, n))`` from one MuJoCo pass per sample."""
        q, dq = self._pair(q, dq)
        both = self._eval("M+bias", q, dq)
        return both[..., : self.n_dof].contiguous(), both[..., self.n_dof].contiguous()

    def mass_matrix(self, q: Any) -> torch.Tensor:
        """Joint-space inertia ``M(q)`` of Eq. (2.8): ``(*B, n)`` → ``(*B, n, n)`` (symmetric PD)."""
        q = self._q(q)
        return self._eval("M+bias", q)[..., : self.n_dof].contiguous()

    def bias(self, q: Any, dq: Any) -> torch.Tensor:
        """``C(q, q̇) q̇ + g(q)`` of Eq. (2.8): ``(*B, n), (*B, n)`` → ``(*B, n)``."""
        q, dq = self._pair(q, dq)
        return self._eval("bias", q, dq)

    def gravity(self, q: Any) -> torch.Tensor:
        """Gravity torques ``g(q)`` ``(*B, n)`` (gravity ``-9.81 e_z`` of the URDF's root frame)."""
        return self._eval("bias", self._q(q))

    def coriolis(self, q: Any, dq: Any) -> torch.Tensor:
        """Coriolis/centrifugal torques ``C(q, q̇) q̇`` ``(*B, n)``."""
        return self.bias(q, dq) - self.gravity(q)

    def inverse_dynamics(self, q: Any, dq: Any, ddq: Any) -> torch.Tensor:
        """``u = M(q) q̈ + C(q, q̇) q̇ + g(q)`` (Eq. 2.8 with ``τ_ext = 0``), ``(*B, n)`` each."""
        q, dq = self._pair(q, dq)
        ddq = self._pair(q, ddq, "ddq")[1]
        return self._eval("inverse", q, dq, ddq)

    def forward_dynamics(self, q: Any, dq: Any, tau: Any) -> torch.Tensor:
        """``q̈ = M(q)⁻¹ (τ − C(q, q̇) q̇ − g(q))`` by a Cholesky solve; ``(*B, n)`` each."""
        q, dq = self._pair(q, dq)
        tau = self._pair(q, tau, "tau")[1]
        M, b = self.mass_matrix_and_bias(q, dq)
        return torch.cholesky_solve((tau - b).unsqueeze(-1), torch.linalg.cholesky(M)).squeeze(-1)

    def clamp(self, q: torch.Tensor) -> torch.Tensor:
        """Clamp ``q (*B, n)`` to the joint limits."""
        q = self._q(q)
        return torch.clamp(q, self.q_min.to(q), self.q_max.to(q))
