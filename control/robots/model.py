"""What every robot model shares: the :class:`RobotModel` protocol of Eq. (2.8), the batched
:class:`Pose`, the state checks, and the point mass.

Rigid-body dynamics, thesis Eq. (2.8)::

    M(q) q̈ + C(q, q̇) q̇ + g(q) = u + τ_ext

``class RobotModel(Protocol)`` (runtime-checkable): ``n_dof: int``; ``mass_matrix(q) -> (*B, n, n)``;
``bias(q, dq)``, ``gravity(q)``, ``coriolis(q, dq)``, ``inverse_dynamics(q, dq, ddq)``,
``forward_dynamics(q, dq, tau)``, all taking ``(*B, n)`` tensors and returning ``(*B, n)``.
Implemented by :class:`~anticipatory.control.robots.urdf.URDFRobot` (any serial-chain URDF),
:class:`~anticipatory.control.robots.panda.Panda` (a ``URDFRobot``) and :class:`PointMass`.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import pytorch_kinematics as pk
import torch

__all__ = ["Pose", "RobotModel", "PointMass", "as_state", "same_batch", "skew"]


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


def as_state(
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


def same_batch(ref: torch.Tensor, other: torch.Tensor, name: str) -> torch.Tensor:
    if other.shape != ref.shape:
        raise ValueError(f"{name} must have the same shape as q {tuple(ref.shape)}, got {tuple(other.shape)}")
    return other.to(dtype=ref.dtype, device=ref.device)


def _matrix_to_quat_xyzw(R: torch.Tensor) -> torch.Tensor:
    """``(*B, 3, 3)`` → ``(*B, 4)`` quaternion xyzw with ``w >= 0``."""
    wxyz = pk.matrix_to_quaternion(R)  # pytorch-kinematics returns wxyz
    wxyz = torch.where(wxyz[..., :1] < 0, -wxyz, wxyz)
    return torch.cat([wxyz[..., 1:], wxyz[..., :1]], dim=-1)


def skew(v: torch.Tensor) -> torch.Tensor:
    """``(*B, 3)`` → ``(*B, 3, 3)`` with ``skew(a) b = a × b``."""
    z = torch.zeros_like(v[..., 0])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack(
        [torch.stack([z, -w, y], -1), torch.stack([w, z, -x], -1), torch.stack([-y, x, z], -1)], -2
    )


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
        return as_state(q, name, self.n_dof, torch.float64, "cpu")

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
        same_batch(q, self._q(dq, "dq"), "dq")
        return torch.zeros_like(q)

    def bias(self, q: Any, dq: Any) -> torch.Tensor:
        """``C q̇ + g`` = zeros ``(*B, dim)``."""
        return self.coriolis(q, dq)

    def inverse_dynamics(self, q: Any, dq: Any, ddq: Any) -> torch.Tensor:
        """``τ = m q̈`` ``(*B, dim)``."""
        q = self._q(q)
        same_batch(q, self._q(dq, "dq"), "dq")
        return self.mass * same_batch(q, self._q(ddq, "ddq"), "ddq")

    def forward_dynamics(self, q: Any, dq: Any, tau: Any) -> torch.Tensor:
        """``q̈ = τ / m`` ``(*B, dim)``."""
        q = self._q(q)
        same_batch(q, self._q(dq, "dq"), "dq")
        return same_batch(q, self._q(tau, "tau"), "tau") / self.mass
