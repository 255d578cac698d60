"""Dynamical systems used by the controllers and experiments.

Discrete-time linear models return ``(A, B)`` with ``x_{t+1} = A x_t + B u_t``; the planar arm
gives forward kinematics and Jacobians; the pusher-slider (Appendix A.1) is a batched,
differentiable (within each mode) hybrid system.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

import torch

from anticipatory.control import compiled_pushing

__all__ = [
    "push_frames",
    "double_integrator",
    "planar_arm_fk",
    "planar_arm_jacobian",
    "PushMode",
    "PusherSliderParams",
    "FACE_ANGLES",
    "contact_face",
    "motion_cone",
    "pusher_slider_mode",
    "pusher_slider_xdot",
    "pusher_slider_step",
    "contact_motion",
]


def double_integrator(
    dim: int,
    dt: float,
    order: int = 2,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Discrete chain of ``order`` integrators in ``dim`` dimensions (exact zero-order hold).

    The state is ``[p, ṗ, p̈, ...]`` stacked by derivative order (``order * dim`` entries) and the
    control is the ``order``-th derivative (``dim`` entries); ``order=2`` is the double integrator
    of Sections 2.2 and 4.4.1.

    Returns:
        A: ``(order*dim, order*dim)``; B: ``(order*dim, dim)``.
    """
    if not isinstance(dim, int) or dim < 1:
        raise ValueError(f"dim must be a positive int, got {dim!r}")
    if not isinstance(order, int) or order < 1:
        raise ValueError(f"order must be a positive int, got {order!r}")
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt must be a positive finite float, got {dt!r}")
    eye = torch.eye(dim, dtype=dtype, device=device)
    A1 = torch.zeros(order, order, dtype=dtype, device=device)
    B1 = torch.zeros(order, 1, dtype=dtype, device=device)
    for i in range(order):
        for j in range(i, order):
            A1[i, j] = dt ** (j - i) / math.factorial(j - i)
        B1[i, 0] = dt ** (order - i) / math.factorial(order - i)
    return torch.kron(A1, eye), torch.kron(B1, eye)


# ---------------------------------------------------------------------------------------------
# Planar n-link arm (Section 3.5.1, Fig. 3.1)
# ---------------------------------------------------------------------------------------------


def _check_arm(q: torch.Tensor, lengths: torch.Tensor | Sequence[float]) -> torch.Tensor:
    if not isinstance(q, torch.Tensor):
        raise TypeError(f"q must be a torch.Tensor of shape (..., n), got {type(q).__name__}")
    if q.ndim < 1:
        raise ValueError(f"q must have shape (..., n) with n >= 1, got {tuple(q.shape)}")
    lengths = torch.as_tensor(lengths, dtype=q.dtype, device=q.device)
    if lengths.ndim != 1 or lengths.shape[0] != q.shape[-1]:
        raise ValueError(
            f"lengths must have shape (n,) = ({q.shape[-1]},) matching q's last dimension, "
            f"got {tuple(lengths.shape)}"
        )
    # No data-dependent checks (finiteness) here: the kinematics must stay vmappable (torch.func).
    return lengths


def planar_arm_fk(
    q: torch.Tensor,
    lengths: torch.Tensor | Sequence[float],
    orientation: bool = False,
    all_links: bool = False,
) -> torch.Tensor:
    """Forward kinematics of a planar serial arm with revolute joints and link ``lengths``.

    Joint ``i`` rotates by ``q_i`` relative to link ``i-1``; the absolute link angle is
    ``φ_i = Σ_{j≤i} q_j`` and the end effector is ``Σ_i l_i [cos φ_i, sin φ_i]``.

    Args:
        q: joint angles ``(..., n)``.
        lengths: link lengths ``(n,)``.
        orientation: append the end-effector angle ``φ_n`` (output ``(..., 3)``).
        all_links: return the base and every joint/end-effector position ``(..., n+1, 2)``
            (ignores ``orientation``).

    Returns:
        ``(..., 2)`` end-effector position, ``(..., 3)`` with orientation, or ``(..., n+1, 2)``.
    """
    lengths = _check_arm(q, lengths)
    phi = torch.cumsum(q, dim=-1)  # (..., n) absolute link angles
    seg = lengths * torch.stack([torch.cos(phi), torch.sin(phi)], dim=-1).movedim(-1, -2)  # (..., 2, n)
    if all_links:
        pts = torch.cumsum(seg, dim=-1)  # (..., 2, n)
        pts = torch.cat([torch.zeros_like(pts[..., :1]), pts], dim=-1)  # (..., 2, n+1)
        return pts.transpose(-1, -2)  # (..., n+1, 2)
    p = seg.sum(-1)  # (..., 2)
    if orientation:
        return torch.cat([p, phi[..., -1:]], dim=-1)  # (..., 3)
    return p


def planar_arm_jacobian(
    q: torch.Tensor, lengths: torch.Tensor | Sequence[float], orientation: bool = False
) -> torch.Tensor:
    """Analytic Jacobian of :func:`planar_arm_fk` w.r.t. ``q``.

    ``∂p/∂q_i = Σ_{k≥i} l_k [-sin φ_k, cos φ_k]`` (a reverse cumulative sum); the orientation row
    is all ones.

    Args:
        q: ``(..., n)``; lengths: ``(n,)``.

    Returns:
        ``(..., 2, n)``, or ``(..., 3, n)`` with ``orientation=True``.
    """
    lengths = _check_arm(q, lengths)
    phi = torch.cumsum(q, dim=-1)  # (..., n)
    dseg = lengths * torch.stack([-torch.sin(phi), torch.cos(phi)], dim=-2)  # (..., 2, n)
    J = torch.flip(torch.cumsum(torch.flip(dseg, dims=[-1]), dim=-1), dims=[-1])  # (..., 2, n)
    if orientation:
        J = torch.cat([J, torch.ones_like(J[..., :1, :])], dim=-2)  # (..., 3, n)
    return J


# ---------------------------------------------------------------------------------------------
# Pusher-slider with four interaction modes and face switching (Appendix A.1)
# ---------------------------------------------------------------------------------------------


class PushMode(IntEnum):
    """Interaction modes of Table A.1 / Eq. (A.3) (``j - 1`` in the thesis's numbering)."""

    STICKING = 0
    SLIDING_UP = 1
    SLIDING_DOWN = 2
    SEPARATION = 3


@dataclass(frozen=True)
class PusherSliderParams:
    """Physical parameters of the square pusher-slider system (Appendix A.1).

    Attributes:
        r_s: half side length of the square slider [m].
        r_p: radius of the round pusher [m].
        mu_p: pusher-slider friction coefficient ``μ_p``.
        c: limit-surface parameter ``c = m_max / f_max`` [m] (ellipsoidal limit surface). The
            default ``0.383 · 2 r_s`` is ``m_max/f_max`` of a uniform square with uniform pressure.
        contact_tol: slack on the contact condition ``|p_x| = r_s + r_p`` of Table A.1 (in a
            discrete-time rollout the pusher never lies exactly on the face) [m].
        project_contact: after each Euler step, put a pusher that ended inside the slider (closer
            than ``r_s + r_p`` to a face, within the face's extent) back on that face. Table A.1's
            contact is ``|p_x| = r_s + r_p``; an explicit Euler step of an approaching pusher can
            cross the face (by ``v_n dt``: 4 mm measured in a WS-DDP plan, kept for hundreds of
            sticking steps since ``q̇_f = 0`` there), which no physical pusher can do and which a
            simulator resolves as a violent push. Off by default (the committed Table 6.1 results
            were planned without it).
    """

    r_s: float = 0.05
    r_p: float = 0.01
    mu_p: float = 0.3
    c: float = 0.383 * 0.1
    contact_tol: float = 1e-3
    project_contact: bool = False

    def __post_init__(self) -> None:
        for name in ("r_s", "r_p", "c"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite float, got {v!r}")
        if not (math.isfinite(self.mu_p) and self.mu_p >= 0):
            raise ValueError(f"mu_p must be a non-negative finite float, got {self.mu_p!r}")
        if not (math.isfinite(self.contact_tol) and self.contact_tol >= 0):
            raise ValueError(f"contact_tol must be a non-negative float, got {self.contact_tol!r}")
        # The motion-cone denominators c² + p_y² ∓ μ r_s p_y stay positive on the face iff
        # c² - μ² r_s² / 4 > 0 (minimum over p_y).
        if not self.c**2 > (self.mu_p * self.r_s) ** 2 / 4:
            raise ValueError(
                f"need c > mu_p * r_s / 2 for a well-defined motion cone, got c={self.c}, "
                f"mu_p={self.mu_p}, r_s={self.r_s}"
            )


#: Angles ``θ_f`` of the face frames ``F_f`` w.r.t. the slider frame ``F_s``: left, bottom,
#: right and top face (the order of Section 6.1).
FACE_ANGLES = (0.0, math.pi / 2, math.pi, 3 * math.pi / 2)


def _check_push(x: torch.Tensor, u: torch.Tensor | None = None) -> None:
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"x must be a torch.Tensor of shape (..., 7), got {type(x).__name__}")
    if x.shape[-1:] != (7,):
        raise ValueError(f"x must have shape (..., 7) = [x, y, θ, q_f(2), v(2)], got {tuple(x.shape)}")
    if u is not None:
        if not isinstance(u, torch.Tensor):
            raise TypeError(f"u must be a torch.Tensor of shape (..., 2), got {type(u).__name__}")
        if u.shape[-1:] != (2,):
            raise ValueError(f"u must have shape (..., 2) (pusher acceleration), got {tuple(u.shape)}")


def contact_face(q_f: torch.Tensor, params: PusherSliderParams | None = None) -> torch.Tensor:
    """Index of the slider face the pusher is closest to (face switching, Section A.1.1).

    The pusher position ``q_f = [x, y]`` in the slider frame ``F_s`` selects the face whose
    outward normal is most aligned with it (the regions separated by the square's diagonals):
    0 left (``x < 0``), 1 bottom, 2 right, 3 top; ``θ_f = FACE_ANGLES[face]``.

    Args:
        q_f: ``(..., 2)``. Returns: ``(...)`` long.
    """
    if q_f.shape[-1:] != (2,):
        raise ValueError(f"q_f must have shape (..., 2), got {tuple(q_f.shape)}")
    # Penetration depth along each face's inward normal, -(R_θf^T q_f)_x = -n_f · q_f with the
    # inward normals n_f = (cos θ_f, sin θ_f): (1,0), (0,1), (-1,0), (0,-1).
    depth = torch.stack([-q_f[..., 0], -q_f[..., 1], q_f[..., 0], q_f[..., 1]], dim=-1)  # (..., 4)
    return depth.argmax(dim=-1)


def motion_cone(
    p_y: torch.Tensor, params: PusherSliderParams | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Motion-cone edges ``γ_up``, ``γ_dn`` (Eqs. A.1–A.2) at the contact ``(x_c, y_c) = (-r_s, p_y)``.

    The thesis's typesetting of (A.1) lost its denominator; we implement the ellipsoidal limit
    surface result (Hogan & Rodriguez, 2016), which (A.2) matches up to a transposed subscript:

        γ_up = (μ c² - x_c y_c + μ x_c²) / (c² + y_c² - μ x_c y_c),
        γ_dn = (-μ c² - x_c y_c - μ x_c²) / (c² + y_c² + μ x_c y_c).

    These are the ratios ``v_t / v_n`` of the contact point's velocity when the pusher force lies
    on the upper / lower edge ``f = (1, ±μ)`` of the friction cone (derived in the tests from the
    limit surface). ``x_c = -r_s`` because the face frame's x-axis points into the slider.

    Args:
        p_y: contact coordinate along the face ``(...)``. Returns: two ``(...)`` tensors.
    """
    params = params or PusherSliderParams()
    mu, c2 = params.mu_p, params.c**2
    xc = -params.r_s
    yc = p_y.clamp(-params.r_s, params.r_s)  # the cone is only used while in contact (|p_y| ≤ r_s)
    g_up = (mu * c2 - xc * yc + mu * xc**2) / (c2 + yc**2 - mu * xc * yc)  # Eq. (A.1)
    g_dn = (-mu * c2 - xc * yc - mu * xc**2) / (c2 + yc**2 + mu * xc * yc)  # Eq. (A.2)
    return g_up, g_dn


def push_frames(x: torch.Tensor, params: PusherSliderParams):
    """Face rotation (cos θ_f, sin θ_f), pusher position q_p and velocity v_f in the face frame.

    ``x (..., 7)`` pusher-slider states (Appendix A.1); returns six ``(...)`` tensors
    ``cos θ_f, sin θ_f, p_x, p_y, v_n, v_t``.
    """
    xf, yf, vx, vy = x[..., 3], x[..., 4], x[..., 5], x[..., 6]
    face = contact_face(x[..., 3:5].detach(), params)  # (...) piecewise constant, no gradient
    theta_f = face.to(x.dtype) * (math.pi / 2)  # (...) FACE_ANGLES[face], written vmap-friendly
    cf, sf = torch.cos(theta_f), torch.sin(theta_f)
    # q_p = R_θf^T q_f, v_f = R_θf^T v (components, to keep the op count low)
    p_x, p_y = cf * xf + sf * yf, -sf * xf + cf * yf
    v_n, v_t = cf * vx + sf * vy, -sf * vx + cf * vy
    return cf, sf, p_x, p_y, v_n, v_t


def _mode_from(p_x, p_y, v_n, v_t, params: PusherSliderParams, cone=None) -> torch.Tensor:
    # Table A.1. Face-frame convention: x points from the pusher into the slider, so the pusher
    # centre touches the face at p_x = -(r_s + r_p) (the thesis writes |p_x| = r_s + r_p) and
    # v_nf > 0 moves the pusher towards the slider (the set φ).
    touching = (-p_x <= params.r_s + params.r_p + params.contact_tol) & (p_y.abs() <= params.r_s)  # ψ
    g_up, g_dn = motion_cone(p_y, params) if cone is None else cone
    contact = touching & (v_n > 0)  # φ; v_n = 0 (no push) is separation
    # v_t / v_n ≤ γ_up and ≥ γ_dn, multiplied through by v_n > 0 to avoid dividing by zero.
    up = v_t > g_up * v_n
    dn = v_t < g_dn * v_n
    mode = torch.full_like(p_x, int(PushMode.SEPARATION), dtype=torch.long)
    mode = torch.where(contact & ~up & ~dn, int(PushMode.STICKING), mode)
    mode = torch.where(contact & up, int(PushMode.SLIDING_UP), mode)
    mode = torch.where(contact & dn, int(PushMode.SLIDING_DOWN), mode)
    return mode


def pusher_slider_mode(x: torch.Tensor, params: PusherSliderParams | None = None) -> torch.Tensor:
    """Interaction mode (:class:`PushMode`) of each state per Table A.1.

    Args:
        x: states ``(..., 7)`` (layout in :func:`pusher_slider_xdot`). Returns: ``(...)`` long.
    """
    _check_push(x)
    params = params or PusherSliderParams()
    _, _, p_x, p_y, v_n, v_t = push_frames(x, params)
    return _mode_from(p_x, p_y, v_n, v_t, params)


def pusher_slider_xdot(
    x: torch.Tensor, u: torch.Tensor, params: PusherSliderParams | None = None
) -> torch.Tensor:
    """Hybrid continuous-time pusher-slider dynamics ``ẋ = g_j(x, u)`` of Eq. (A.3).

    State layout ``x = [q_s, q_f, v]`` (7 entries):
      - ``q_s = [x, y, θ]``: slider pose in the world frame ``F_g``;
      - ``q_f = [x_f, y_f]``: pusher centre in the slider frame ``F_s`` (``q_f = R_θf q_p``);
      - ``v = [v_x, v_y]``: pusher velocity resolved in ``F_s``.
    Control ``u`` (2 entries): pusher acceleration resolved in ``F_s``.

    The face (and ``θ_f``) is chosen by :func:`contact_face`, the mode by Table A.1
    (:func:`pusher_slider_mode`), then with ``v_f = R_θf^T v``, ``q_p = R_θf^T q_f``
    and the contact point ``(x_c, y_c) = (-r_s, p_y)``:

        q̇_s[:2] = R_θ R_θf Q P_j v_f,   θ̇ = b_j v_f,   q̇_f = R_θf [d_j; c_j] v_f,   v̇ = u.

    Reading of the typeset matrices: ``b_1 = [-y_c, x_c] / (c² + x_c² + y_c²)`` and
    ``b_{2,3} = [(-y_c + γ x_c) / (c² + x_c² + y_c²), 0]`` (the thesis prints numerator and
    denominator as the two entries); ``R_θf`` is applied to the face-frame slider velocity as well
    (2-D rotations commute, so ``R_θf R_θ = R_θ R_θf``). Within a mode the map is smooth; the
    mode switch is a ``torch.where`` so gradients are those of the active mode.

    Args:
        x: ``(..., 7)``; u: ``(..., 2)``; broadcastable batch shapes.

    Returns:
        ``ẋ`` of shape ``(..., 7)``.
    """
    _check_push(x, u)
    params = params or PusherSliderParams()
    if x.shape[:-1] != u.shape[:-1]:  # (torch.broadcast_shapes is slow; this runs 640× per rollout)
        batch = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
        x, u = x.expand(*batch, 7), u.expand(*batch, 2)
    cf, sf, p_x, p_y, v_n, v_t = push_frames(x, params)
    g_up, g_dn = motion_cone(p_y, params)
    cone = (g_up.detach(), g_dn.detach())
    mode = _mode_from(p_x.detach(), p_y.detach(), v_n.detach(), v_t.detach(), params, cone)  # (...)
    stick, up, dn = mode == PushMode.STICKING, mode == PushMode.SLIDING_UP, mode == PushMode.SLIDING_DOWN
    yc = p_y.clamp(-params.r_s, params.r_s)
    # Effective contact-point velocity w = P_j v_f: v_f (sticking), (v_n, γ v_n) on a cone edge
    # (sliding up/down), 0 in separation (P_4 = 0).
    w_n = torch.where(stick | up | dn, v_n, torch.zeros_like(v_n))
    w_t = torch.where(
        stick, v_t, torch.where(up, g_up * v_n, torch.where(dn, g_dn * v_n, torch.zeros_like(v_t)))
    )
    th = x[..., 2]
    out = contact_motion(w_n, w_t, v_n, v_t, yc, cf, sf, torch.cos(th), torch.sin(th), params)
    return torch.stack([*out, u[..., 0], u[..., 1]], dim=-1)


def contact_motion(w_n, w_t, v_n, v_t, y_c, cf, sf, cos_th, sin_th, params: PusherSliderParams) -> tuple:
    """``(ẋ, ẏ, θ̇, q̇_f)`` of Eq. (A.3) from the contact-point velocity ``w = P_j v_f`` (face frame).

    The slider twist in ``F_f`` is ``[Q w; b_j v_f]``; with ``w``, every ``b_j`` equals
    ``[-y_c, x_c] w / (c² + x_c² + y_c²)`` (``b_2 v_f = (-y_c + γ_up x_c) v_n / den``, …; ``b_4 = 0``
    since ``w = 0``). The pusher moves relative to the slider by ``[d_j; c_j] v_f = v_f − w``. Both
    are rotated by ``R_θ R_θf`` (slider) and ``R_θf`` (pusher, ``F_s``). Plain arithmetic only, so the
    same formula serves torch (:func:`pusher_slider_xdot`), numpy scalars (the scripted pushing
    demonstrator) and CasADi symbols (the DS-MIP baseline). ``cf, sf``: cos/sin of ``θ_f``;
    ``cos_th, sin_th`` of the slider's ``θ``. Returns five entries (the state derivative but ``v̇ = u``).
    """
    c2, xc = params.c**2, -params.r_s
    den = c2 + xc**2 + y_c**2
    vs_n = ((c2 + xc**2) * w_n + xc * y_c * w_t) / den  # Q w
    vs_t = (xc * y_c * w_n + (c2 + y_c**2) * w_t) / den
    om = (-y_c * w_n + xc * w_t) / den
    pd_n, pd_t = v_n - w_n, v_t - w_t
    wx, wy = cf * vs_n - sf * vs_t, sf * vs_n + cf * vs_t  # in F_s
    return (cos_th * wx - sin_th * wy, sin_th * wx + cos_th * wy, om, cf * pd_n - sf * pd_t, sf * pd_n + cf * pd_t)


def pusher_slider_step(
    x: torch.Tensor, u: torch.Tensor, dt: float = 0.01, params: PusherSliderParams | None = None
) -> torch.Tensor:
    """One explicit-Euler step ``x_{t+1} = x_t + dt · g_j(x_t, u_t)`` of Eq. (A.3).

    Float64 CPU tensors outside autograd and ``torch.func`` run the compiled kernel of
    :mod:`anticipatory.control.compiled_pushing` when numba is installed (the same arithmetic, equal to round-off).

    Args:
        x: ``(..., 7)`` (layout in :func:`pusher_slider_xdot`); u: ``(..., 2)``; dt: step [s].

    Returns:
        ``(..., 7)``.
    """
    if not (dt > 0 and math.isfinite(dt)):
        raise ValueError(f"dt must be a positive finite float, got {dt!r}")
    if compiled_pushing.available(x, u):  # float64 CPU, no autograd / torch.func: machine code
        _check_push(x, u)
        return compiled_pushing.step(x, u, dt, params or PusherSliderParams())
    x1 = x + dt * pusher_slider_xdot(x, u, params)
    if params is not None and params.project_contact:
        x1 = _project_onto_face(x1, params)
    return x1


def _project_onto_face(x: torch.Tensor, params: PusherSliderParams) -> torch.Tensor:
    """``x`` with a penetrating pusher put back on its closest face (``p_x = -(r_s + r_p)``)."""
    cf, sf, p_x, p_y, _, _ = push_frames(x, params)
    reach = params.r_s + params.r_p
    inside = (p_x > -reach) & (p_y.abs() <= params.r_s)
    p_x = torch.where(inside, torch.full_like(p_x, -reach), p_x)
    q = torch.stack([cf * p_x - sf * p_y, sf * p_x + cf * p_y], -1)
    return torch.cat([x[..., :3], q, x[..., 5:]], -1)
