"""Pose helpers shared by the SLS Panda experiments: the state layout and the quaternion maps of Section 4.4."""

from __future__ import annotations

import torch

__all__ = ["NU", "NX", "quat_log", "quat_mul"]


NX, NU = 31, 7


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of xyzw quaternions ``(*B, 4)``."""
    av, aw, bv, bw = a[..., :3], a[..., 3:], b[..., :3], b[..., 3:]
    v = aw * bv + bw * av + torch.cross(av, bv, dim=-1)
    w = aw * bw - (av * bv).sum(-1, keepdim=True)
    return torch.cat([v, w], dim=-1)


def quat_log(q0: torch.Tensor, R0: torch.Tensor, R: torch.Tensor, eps: float = 1e-9) -> torch.Tensor:
    """Logarithmic map ``Log_{q0}(q)`` ``(*B, 4)`` on the unit sphere S^3 at ``q0``, in R^4 ([89]).

    ``Log_{q0}(q) = arccos(q0'q) (q - (q0'q) q0) / ||q - (q0'q) q0||`` (``q`` on the hemisphere of
    ``q0``). Computed without extracting ``q`` from a rotation matrix (whose square roots are
    singular for some orientations, e.g. the gripper pointing down): with the relative rotation
    ``R0' R = Rot(θ n)`` and ``q = q0 ⊗ q_rel``, the map equals ``q0 ⊗ (θ/2 n, 0)``. ``q_rel`` is near
    the identity, where ``w = sqrt(1 + tr)/2`` is smooth; the norm is smoothed by ``eps`` so that the
    map is differentiable at ``q = q0``.

    Args:
        q0: ``(4,)`` xyzw reference; R0: ``(3, 3)`` its rotation matrix; R: ``(*B, 3, 3)``.
    """
    Rr = R0.transpose(-1, -2) @ R  # (*B, 3, 3)
    w = 0.5 * torch.sqrt((1.0 + Rr.diagonal(dim1=-2, dim2=-1).sum(-1)).clamp_min(1e-12))  # (*B,)
    qv = torch.stack([Rr[..., 2, 1] - Rr[..., 1, 2], Rr[..., 0, 2] - Rr[..., 2, 0], Rr[..., 1, 0] - Rr[..., 0, 1]], -1)
    qv = qv / (4 * w.unsqueeze(-1))  # vector part of q_rel = sin(θ/2) n
    s = torch.sqrt((qv * qv).sum(-1, keepdim=True) + eps * eps)
    half = torch.atan2(s, w.unsqueeze(-1)) / s * qv  # θ/2 n
    return quat_mul(q0.expand(*half.shape[:-1], 4), torch.cat([half, torch.zeros_like(half[..., :1])], -1))
