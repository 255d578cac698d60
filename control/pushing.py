"""Demonstration-guided DDP for long-horizon planar pushing (thesis Section 6.1).

The system is the pusher-slider of Appendix A.1 with its four interaction modes (sticking, sliding
up/down, separation) and face switching (:mod:`anticipatory.control.dynamics`): state
``x = [q_s (x, y, θ), q_f (2), v (2)]`` (slider pose in the world frame, pusher position and
velocity in the slider frame ``F_s``), control ``u`` = pusher acceleration in ``F_s``.

- :func:`knn_retrieve` — the demonstration whose final slider pose is closest to the target,
  Eqs. (6.4)–(6.5) (Minkowski ``p``-distance, ``p = 2``).
- :class:`DemoGuidedPushing` — the optimal control problems on the library's iLQR
  (:func:`anticipatory.control.ilqr.ilqr`): DS-DDP cost (6.6), DC-DDP cost (6.7)–(6.10); all targets of a batch
  are solved together (each problem carries its target and the one-hot index of its retrieved
  demonstration as constant extra states, so the costs stay time-indexed callables).
- :func:`plan_push` — DS-DDP (6.1.2), DC-DDP (6.1.3), WS-DDP (6.1.4, DC-DDP's solution as the
  initial guess of DS-DDP's cost) and plain DDP from a zero initial guess (the no-demonstration
  baseline: DS-DDP's cost, ``u⁰ = 0``).
- :func:`trust_region_control` — the online tracking law of Section 6.1.5: Eq. (6.3)
  ``u = û + K (x - x̂) + k`` with ``x`` replaced by ``x̂`` when the measured state lies in the ball
  ``B_t(r)`` around the plan.

Gains (Section 6.1.6): ``Q_T = 10⁶ diag(1, 1, 1, 10^{6p-5}, 10^{1-6p}, 10⁻³, 10⁻³)``,
``Q_n = 10⁶ diag(10⁻³, 10⁻³, 10⁻³, p, 1-p, 0, 0)`` with ``p = 1`` when the face is the left or right
one (``θ_f ∈ {0, π}``) and ``p = 0`` otherwise, ``R = K = I``, ``R_du = R_dv = 100 I``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import torch
from torch.func import jvp

from anticipatory.control import compiled_pushing
from anticipatory.control.dynamics import (
    PusherSliderParams,
    PushMode,
    contact_face,
    pusher_slider_mode,
    pusher_slider_step,
)
from anticipatory.control.ilqr import ILQRResult, ilqr
from anticipatory.control.options import Option

__all__ = [
    "PUSHING_PARAMS",
    "PUSHING_DT",
    "PushMethod",
    "PushDemo",
    "PushCostConfig",
    "CornerMargin",
    "slider_corners",
    "PushPlan",
    "DemoGuidedPushing",
    "initial_state",
    "contact_events",
    "knn_retrieve",
    "soft_threshold",
    "terminal_weights",
    "switch_weights",
    "plan_push",
    "trust_region_control",
    "pose_errors",
    "pusher_slider_jacobians",
]

#: Section 6.1.6: slider half side ``r_s = 6 cm``, pusher radius ``r_p = 0.5 cm``; ``μ_p = 0.3``
#: (the thesis gives none) and the uniform-pressure limit surface ``c = 0.383 · 2 r_s``.
PUSHING_PARAMS = PusherSliderParams(r_s=0.06, r_p=0.005, mu_p=0.3, c=0.383 * 0.12)
#: Time step of the explicit-Euler discretisation [s] (the thesis gives none).
PUSHING_DT = 0.05


class PushMethod(Option):
    """Solvers of Section 6.1: plain DDP from zeros, DS-DDP, DC-DDP, WS-DDP."""

    __option__ = "method"
    DDP = "ddp"
    DS = "ds"
    DC = "dc"
    WS = "ws"


def initial_state(
    alpha: float = 1.3, params: PusherSliderParams = PUSHING_PARAMS, dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """``[0, 0, 0, α p_x, 0, 0, 0]`` of Section 6.1.6 (``7,``): slider at the origin, pusher at rest
    on the left face's normal at ``α`` times the contact distance (``α = 1.3``: separation)."""
    if not (math.isfinite(alpha) and alpha > 0):
        raise ValueError(f"alpha must be a positive finite float, got {alpha!r}")
    p_x = -(params.r_s + params.r_p)  # left face, F_f x-axis points into the slider
    return torch.tensor([0.0, 0.0, 0.0, alpha * p_x, 0.0, 0.0, 0.0], dtype=dtype)


@dataclass(frozen=True)
class PushDemo:
    """One demonstration ``[q̃_s, q̃_f, ṽ, ũ]`` of Section 6.1.2.

    Attributes:
        x: states ``(T+1, 7)`` ``[q̃_s, q̃_f, ṽ]``.
        u: pusher accelerations ``(T, 2)`` (``ũ``, in ``F_s``).
        dt: time step [s].
    """

    x: torch.Tensor
    u: torch.Tensor
    dt: float = PUSHING_DT

    def __post_init__(self) -> None:
        for name, v, d in (("x", self.x, 7), ("u", self.u, 2)):
            if not isinstance(v, torch.Tensor) or not v.is_floating_point():
                raise TypeError(f"{name} must be a floating-point torch.Tensor")
            if v.ndim != 2 or v.shape[-1] != d:
                raise ValueError(f"{name} must have shape (T{'+1' if d == 7 else ''}, {d}), got {tuple(v.shape)}")
            if not bool(torch.isfinite(v).all()):
                raise ValueError(f"{name} contains NaN or Inf")
        if self.x.shape[0] != self.u.shape[0] + 1 or self.u.shape[0] < 1:
            raise ValueError(f"x must have one more step than u, got {tuple(self.x.shape)} and {tuple(self.u.shape)}")
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive finite float, got {self.dt!r}")

    @property
    def horizon(self) -> int:
        return self.u.shape[0]

    @property
    def final_pose(self) -> torch.Tensor:
        """``q̃_{s_T}`` ``(3,)``, the key of the k-NN retrieval (6.4)."""
        return self.x[-1, :3]


def contact_events(x: torch.Tensor, params: PusherSliderParams = PUSHING_PARAMS) -> list[tuple[int, int]]:
    """Time steps ``n = [t_0, …, t_N]`` of the face switches of a demonstration (Eq. 6.8).

    We read "the timestep when the contact face switches" as the first step at which the pusher is
    in contact (any mode but separation) with a face other than the last one it pushed, the first
    contact included (``t_0``): ``N_s`` face switches give ``N_s + 1`` events.

    Args:
        x: states ``(T+1, 7)``. Returns: list of ``(t, face)``.
    """
    if x.ndim != 2 or x.shape[-1] != 7:
        raise ValueError(f"x must have shape (T+1, 7), got {tuple(x.shape)}")
    mode = pusher_slider_mode(x, params)  # (T+1,)
    face = contact_face(x[:, 3:5], params)  # (T+1,)
    events: list[tuple[int, int]] = []
    for t in range(x.shape[0]):
        if int(mode[t]) != int(PushMode.SEPARATION) and (not events or events[-1][1] != int(face[t])):
            events.append((t, int(face[t])))
    return events


def knn_retrieve(
    keys: torch.Tensor, queries: torch.Tensor, k: int = 1, p: float = 2.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """k-nearest demonstrations, Eqs. (6.4)–(6.5).

    ``dist(x, y) = (Σ_r |x_r - y_r|^p)^{1/p}`` on the raw slider-state coordinates (``[x, y, θ]``,
    metres and radians as the thesis writes it; θ is not wrapped, matching the unwrapped reaching
    cost that DDP then minimises).

    Args:
        keys: final slider states of the demonstrations ``(n_d, d)``.
        queries: targets ``(*B, d)``.
        k: number of neighbours (``k = 1`` gives ``j*`` of Eq. 6.4).
        p: Minkowski exponent (``p ≥ 1``; ``p = 2`` in the thesis).

    Returns:
        ``(idx (*B, k) long, dist (*B, k))`` sorted by increasing distance.
    """
    for name, v in (("keys", keys), ("queries", queries)):
        if not isinstance(v, torch.Tensor) or not v.is_floating_point():
            raise TypeError(f"{name} must be a floating-point torch.Tensor")
        if not bool(torch.isfinite(v).all()):
            raise ValueError(f"{name} contains NaN or Inf")
    if keys.ndim != 2 or queries.ndim < 1 or queries.shape[-1] != keys.shape[-1]:
        raise ValueError(
            f"keys must be (n_d, d) and queries (*B, d) with the same d, got {tuple(keys.shape)}, "
            f"{tuple(queries.shape)}"
        )
    if not isinstance(k, int) or not 1 <= k <= keys.shape[0]:
        raise ValueError(f"k must be an int in [1, n_d={keys.shape[0]}], got {k!r}")
    if not (isinstance(p, (int, float)) and p >= 1):
        raise ValueError(f"p must be a float >= 1, got {p!r}")
    diff = (queries.unsqueeze(-2) - keys).abs()  # (*B, n_d, d)
    dist = (diff**p).sum(-1) ** (1.0 / p)  # (*B, n_d) Eq. (6.5)
    d, idx = torch.topk(dist, k, dim=-1, largest=False, sorted=True)  # Eq. (6.4)
    return idx, d


def soft_threshold(u: torch.Tensor, u_l: torch.Tensor) -> torch.Tensor:
    """``f^cut(u, u_l) = sign(u) max(|u| - u_l, 0)`` (Eq. 6.6): zero inside the box ``|u| ≤ u_l``.

    Args:
        u: ``(..., m)``; u_l: ``(m,)`` positive half widths. Returns: ``(..., m)``.
    """
    return torch.sign(u) * torch.relu(u.abs() - u_l)


def _face_p(face: int) -> float:
    if face not in (0, 1, 2, 3):
        raise ValueError(f"face must be 0 (left), 1 (bottom), 2 (right) or 3 (top), got {face!r}")
    return 1.0 if face in (0, 2) else 0.0  # θ_f = 0 or π


def terminal_weights(face: int, scale: float = 1e6) -> torch.Tensor:
    """Diagonal of ``Q_T`` (Section 6.1.6) ``(7,)`` for the demonstration's final face.

    ``p = 1`` (left/right face) weighs the pusher's ``x_f`` (its distance to the face) by ``10``
    and leaves ``y_f`` (the contact point along the face) almost free (``10⁻⁵``); ``p = 0`` the
    reverse."""
    p = _face_p(face)
    return scale * torch.tensor(
        [1.0, 1.0, 1.0, 10.0 ** (6 * p - 5), 10.0 ** (1 - 6 * p), 1e-3, 1e-3], dtype=torch.float64
    )


def switch_weights(face: int, scale: float = 1e6) -> torch.Tensor:
    """Diagonal of ``Q_n`` (Section 6.1.6) ``(7,)`` for the face reached at a switch."""
    p = _face_p(face)
    return scale * torch.tensor([1e-3, 1e-3, 1e-3, p, 1.0 - p, 0.0, 0.0], dtype=torch.float64)


@dataclass(frozen=True)
class PushCostConfig:
    """Weights of Eqs. (6.6)–(6.10) (Section 6.1.6) and the control box ``u_l``.

    ``u_l`` (the thesis gives no value) is the half width of the acceleration box [m/s²].
    ``corner_margin > 0`` (``d₀`` [m], not in the thesis) adds :class:`CornerMargin` with weight
    ``corner_weight`` to both running costs; the default ``0`` is the thesis's costs.
    """

    scale: float = 1e6
    R: float = 1.0
    K: float = 1.0
    R_du: float = 100.0
    R_dv: float = 100.0
    u_l: tuple[float, float] = (0.5, 0.5)
    corner_margin: float = 0.0
    corner_weight: float = 1e6

    def __post_init__(self) -> None:
        for name in ("scale", "R", "K", "R_du", "R_dv", "corner_margin", "corner_weight"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a non-negative finite float, got {v!r}")
        if len(self.u_l) != 2 or not all(math.isfinite(v) and v > 0 for v in self.u_l):
            raise ValueError(f"u_l must be two positive floats, got {self.u_l!r}")


def pusher_slider_jacobians(
    x: torch.Tensor, u: torch.Tensor, dt: float, params: PusherSliderParams = PUSHING_PARAMS
) -> tuple[torch.Tensor, torch.Tensor]:
    """``A = ∂f/∂x (..., 7, 7)``, ``B = ∂f/∂u (..., 7, 2)`` of :func:`anticipatory.control.dynamics.pusher_slider_step`.

    Forward-mode AD: one ``jvp`` on the batch stacked 9 times (one block per input direction); the
    step is written for any batch shape, so this avoids ``vmap`` (whose per-sample fallbacks for
    the mode selection are slow). Within a mode the derivatives are exact; the mode is held fixed.
    Float64 CPU tensors outside autograd take the compiled complex-step kernel of
    :mod:`anticipatory.control.compiled_pushing` when numba is installed (the same derivatives to round-off).
    """
    if compiled_pushing.available(x, u):
        return compiled_pushing.jacobians(x, u, dt, params)
    lead = torch.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    xf, uf = x.expand(*lead, 7).reshape(-1, 7), u.expand(*lead, 2).reshape(-1, 2)
    M = xf.shape[0]
    # All 9 input directions in one jvp on the stacked batch (9 M rows): tangent block i is e_i.
    eye = torch.eye(9, dtype=x.dtype, device=x.device)  # (9, 9)
    tan = eye[:, None, :].expand(9, M, 9).reshape(9 * M, 9)
    _, d = jvp(lambda a, b: pusher_slider_step(a, b, dt, params),
               (xf.repeat(9, 1), uf.repeat(9, 1)), (tan[:, :7].contiguous(), tan[:, 7:].contiguous()))  # fmt: skip
    J = d.reshape(9, M, 7).permute(1, 2, 0)  # (M, 7, 9) columns = directions
    A = J[..., :7].reshape(*lead, 7, 7)
    B = J[..., 7:].reshape(*lead, 7, 2)
    return A, B


def slider_corners(r_s: float) -> torch.Tensor:
    """The square slider's corners ``(±r_s, ±r_s)`` in its frame ``F_s``, ``(4, 2)`` float64."""
    return r_s * torch.tensor([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]], dtype=torch.float64)


class CornerMargin:
    """A running cost plus a margin from the slider's corners (not in the thesis):

        c(z, u, t) = c_base(z, u, t) + w Σ_k max(0, d₀ − ‖q_f − c_k‖)²,   c_k = (±r_s, ±r_s),

    so the pusher centre passes a corner (a face switch) at ≥ d₀ from it and pushes a face at least
    ``√(d₀² − r_p²)`` inside its end, away from the boundary ``|p_y| = r_s`` of the contact region
    where the hybrid model is discontinuous (``anticipatory.experiments.pushing.tracking`` measures why that
    matters for tracking). Derivatives: the base cost's plus the margin's gradient and its
    Gauss–Newton Hessian ``2w n nᵀ`` (n the unit vector from the corner), so iLQR's ``l_xx`` stays
    positive semi-definite.
    """

    def __init__(self, base, r_s: float, d0: float, weight: float = 1e6) -> None:
        if not (d0 > 0 and weight > 0):
            raise ValueError(f"d0 and weight must be positive, got {d0!r}, {weight!r}")
        self.base, self.d0, self.w = base, float(d0), float(weight)
        self.corners = slider_corners(r_s)

    def _terms(self, z: torch.Tensor):
        q = z[..., 3:5].unsqueeze(-2) - self.corners.to(z)  # (..., 4, 2)
        d = q.norm(dim=-1).clamp_min(1e-12)
        return q, d, (self.d0 - d).clamp_min(0.0)

    def __call__(self, z: torch.Tensor, u: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.base(z, u, t) + self.w * (self._terms(z)[2] ** 2).sum(-1)

    def derivatives(self, z: torch.Tensor, u: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """The base cost's ``(l_x, l_u, l_xx, l_ux, l_uu)`` with the margin added to the q_f block."""
        lx, lu, lxx, lux, luu = self.base.derivatives(z, u, t)
        q, d, g = self._terms(z)
        nrm = q / d.unsqueeze(-1)  # (..., 4, 2)
        lx, lxx = lx.clone(), lxx.clone()
        lx[..., 3:5] += (-2 * self.w * g.unsqueeze(-1) * nrm).sum(-2)
        on = (g > 0).to(z)[..., None, None]
        lxx[..., 3:5, 3:5] += (2 * self.w * on * nrm.unsqueeze(-1) * nrm.unsqueeze(-2)).sum(-3)
        return lx, lu, lxx, lux, luu


class _RunningCost:
    """Running cost of Eq. (6.6) (``dc=False``) or (6.7) (``dc=True``) with exact derivatives."""

    def __init__(self, prob: DemoGuidedPushing, dc: bool) -> None:
        self.prob, self.dc = prob, dc

    def __call__(self, z: torch.Tensor, u: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self.prob.cost_dc(z, u, t) if self.dc else self.prob.cost_ds(z, u, t)

    def derivatives(self, z: torch.Tensor, u: torch.Tensor, t: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``l_x (..., n), l_u (..., m), l_xx (..., n, n), l_ux (..., m, n), l_uu (..., m, m)``.

        Entries of the constant augmented states are left at zero: they never vary (``δz = 0``), so
        they change nothing but the (unused) gain columns of those states."""
        pr, cfg = self.prob, self.prob.config
        lead, n = z.shape[:-1], z.shape[-1]
        cut = soft_threshold(u, pr.u_l)
        lu = 2 * cfg.R * u + 2 * cfg.K * cut  # (..., 2)
        luu_d = 2 * cfg.R + 2 * cfg.K * (u.abs() > pr.u_l).to(u)  # (..., 2)
        lx = z.new_zeros(*lead, n)
        lxx_d = z.new_zeros(*lead, n)
        if self.dc:
            x = z[..., :7]
            mu = pr._select(z, pr.X[:, :-1], t)  # (..., 7)
            w = pr._select(z, pr.W_sw, t)  # (..., 7)
            u_demo = pr._select(z, pr.U, t)  # (..., 2)
            gx = -2 * w * (mu - x)  # (6.8)
            hx = 2 * w
            gx[..., 5:7] += -2 * cfg.R_dv * (mu[..., 5:7] - x[..., 5:7])  # (6.9)
            hx[..., 5:7] += 2 * cfg.R_dv
            lx[..., :7], lxx_d[..., :7] = gx, hx
            lu = lu - 2 * cfg.R_du * (u_demo - u)  # (6.10)
            luu_d = luu_d + 2 * cfg.R_du
        return lx, lu, torch.diag_embed(lxx_d), z.new_zeros(*lead, 2, n), torch.diag_embed(luu_d)


class _TerminalCost:
    """``c_re`` of Eq. (6.6) with exact derivatives (constant-state entries left at zero)."""

    def __init__(self, prob: DemoGuidedPushing) -> None:
        self.prob = prob

    def __call__(self, z: torch.Tensor) -> torch.Tensor:
        return self.prob.terminal(z)

    def derivatives(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pr = self.prob
        x = z[..., :7]
        mu = torch.cat([z[..., 7:10], pr._select(z, pr.X[:, -1, 3:])], -1)  # (..., 7)
        qt = pr._select(z, pr.QT)  # (..., 7)
        vx, hd = torch.zeros_like(z), torch.zeros_like(z)
        vx[..., :7], hd[..., :7] = -2 * qt * (mu - x), 2 * qt
        return vx, torch.diag_embed(hd)


class DemoGuidedPushing:
    """DS-DDP / DC-DDP problems of Section 6.1 for a set of demonstrations (common horizon ``T``).

    The iLQR state is augmented as ``z = [x (7), q_s* (3), e_j (n_d)]``: the target pose and the
    one-hot index of the retrieved demonstration are constant states (dynamics ``z' = z``), so that
    one batch of iLQR problems with different targets and demonstrations shares the same cost
    callables. They enter no dynamics, so the gains' columns for them are irrelevant.

    Args:
        demos: demonstrations, all with the same horizon ``T`` and time step.
        params: pusher-slider parameters.
        config: cost weights.
    """

    def __init__(
        self,
        demos: Sequence[PushDemo],
        params: PusherSliderParams = PUSHING_PARAMS,
        config: PushCostConfig | None = None,
    ) -> None:
        if len(demos) < 1 or not all(isinstance(d, PushDemo) for d in demos):
            raise ValueError("demos must be a non-empty sequence of PushDemo")
        T, dt = demos[0].horizon, demos[0].dt
        if any(d.horizon != T or d.dt != dt for d in demos):
            raise ValueError("demos must share the horizon T and the time step dt (pad them at rest)")
        self.params, self.config = params, config or PushCostConfig()
        self.dt, self.T, self.n_d = dt, T, len(demos)
        self.demos = tuple(demos)
        dd = torch.float64
        self.X = torch.stack([d.x.to(dd) for d in demos])  # (n_d, T+1, 7)
        self.U = torch.stack([d.u.to(dd) for d in demos])  # (n_d, T, 2)
        self.keys = self.X[:, -1, :3]  # (n_d, 3) q̃_{s_T}
        s = self.config.scale
        self.events = [contact_events(d.x, params) for d in demos]
        QT, W_sw = [], torch.zeros(self.n_d, T, 7, dtype=dd)
        for j, ev in enumerate(self.events):
            last_face = ev[-1][1] if ev else 0
            QT.append(terminal_weights(last_face, s))
            for t, face in ev:
                if t < T:  # c_sw sums over running steps
                    W_sw[j, t] = switch_weights(face, s)
        self.QT = torch.stack(QT)  # (n_d, 7)
        self.W_sw = W_sw  # (n_d, T, 7), zero off the switch steps (6.8)
        self.u_l = torch.tensor(self.config.u_l, dtype=dd)
        self.n = 10 + self.n_d
        self.running_ds, self.running_dc = _RunningCost(self, False), _RunningCost(self, True)
        if self.config.corner_margin > 0:
            d0, w = self.config.corner_margin, self.config.corner_weight
            self.running_ds = CornerMargin(self.running_ds, params.r_s, d0, w)
            self.running_dc = CornerMargin(self.running_dc, params.r_s, d0, w)
        self.terminal_cost = _TerminalCost(self)

    # ------------------------------------------------------------------ augmented problem
    def augment(self, x0: torch.Tensor, targets: torch.Tensor, demo_index: torch.Tensor) -> torch.Tensor:
        """``z_0 = [x_0, q_s*, e_j]`` ``(B, 10 + n_d)`` from ``x0 (7,)`` or ``(B, 7)``, targets ``(B, 3)``."""
        B = targets.shape[0]
        onehot = torch.nn.functional.one_hot(demo_index, self.n_d).to(targets.dtype)  # (B, n_d)
        return torch.cat([x0.expand(B, 7).to(targets.dtype), targets, onehot], -1)

    def dynamics(self, z: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Eq. (6.2) on the augmented state: Euler step of Eq. (A.3), constants passed through."""
        x1 = pusher_slider_step(z[..., :7], u, self.dt, self.params)
        return torch.cat([x1, z[..., 7:].expand(*x1.shape[:-1], z.shape[-1] - 7)], -1)

    def jacobians(self, z: torch.Tensor, u: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``A (..., n, n)``, ``B (..., n, 2)`` of :meth:`dynamics` (identity on the constants)."""
        A7, B7 = pusher_slider_jacobians(z[..., :7], u, self.dt, self.params)
        lead = A7.shape[:-2]
        A = torch.eye(self.n, dtype=z.dtype, device=z.device).expand(*lead, self.n, self.n).clone()
        A[..., :7, :7] = A7
        B = z.new_zeros(*lead, self.n, 2)
        B[..., :7, :] = B7
        return A, B

    def _select(self, z: torch.Tensor, table: torch.Tensor, t: torch.Tensor | None = None) -> torch.Tensor:
        """Row of the retrieved demonstration: ``Σ_j e_j table[j, t]`` ``(..., D)``.

        table: ``(n_d, T, D)`` with ``t (...)`` long, or ``(n_d, D)`` without."""
        oh = z[..., 10:]  # (..., n_d)
        if t is not None:
            rows = torch.index_select(table, 1, t.reshape(-1))  # (n_d, M, D), vmap-safe indexing
            rows = rows.reshape(self.n_d, *t.shape, table.shape[-1]).movedim(0, -2)  # (..., n_d, D)
        else:
            rows = table  # (n_d, D)
        return (oh.unsqueeze(-1) * rows).sum(-2)

    def cost_ds(self, z: torch.Tensor, u: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Running part of Eq. (6.6): ``c_rg + c_bd = uᵀ R u + f^cutᵀ K f^cut`` ``(...)``."""
        cfg = self.config
        cut = soft_threshold(u, self.u_l)
        return cfg.R * (u**2).sum(-1) + cfg.K * (cut**2).sum(-1)

    def cost_dc(self, z: torch.Tensor, u: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """Running part of Eq. (6.7): Eq. (6.6) plus ``c_sw`` (6.8), ``c_ve`` (6.9), ``c_ac`` (6.10)."""
        cfg = self.config
        x = z[..., :7]
        mu = self._select(z, self.X[:, :-1], t)  # (..., 7) μ_t = [q̃_s, q̃_f, ṽ]
        w = self._select(z, self.W_sw, t)  # (..., 7) Q_n at t = t_n, else 0
        u_demo = self._select(z, self.U, t)  # (..., 2) ũ_t
        c_sw = (w * (mu - x) ** 2).sum(-1)  # (6.8)
        c_ve = cfg.R_dv * ((mu[..., 5:7] - x[..., 5:7]) ** 2).sum(-1)  # (6.9)
        c_ac = cfg.R_du * ((u_demo - u) ** 2).sum(-1)  # (6.10)
        return self.cost_ds(z, u, t) + c_sw + c_ve + c_ac

    def terminal(self, z: torch.Tensor) -> torch.Tensor:
        """``c_re = (μ_T - x_T)ᵀ Q_T (μ_T - x_T)`` (6.6), ``μ_T = [q_s*, q̃_{f_T}, ṽ_T]`` ``(...)``."""
        x = z[..., :7]
        mu = torch.cat([z[..., 7:10], self._select(z, self.X[:, -1, 3:])], -1)  # (..., 7)
        qt = self._select(z, self.QT)  # (..., 7)
        return (qt * (mu - x) ** 2).sum(-1)

    def reaching_error(self, z_T: torch.Tensor) -> torch.Tensor:
        """``‖q_{s_T} - q_s*‖`` ``(...)`` (the quantity of Fig. 6.1)."""
        return (z_T[..., :3] - z_T[..., 7:10]).norm(dim=-1)


@dataclass
class PushPlan:
    """Result of :func:`plan_push` for ``B`` targets.

    Attributes:
        method: the solver.
        x: planned states ``(B, T+1, 7)``; u: controls ``(B, T, 2)``.
        K: feedback gains ``(B, T, 2, 7)`` and k: feedforward terms ``(B, T, 2)`` of Eq. (6.3) from
            the last backward pass. ``k`` is the next (unaccepted) step about the nominal ``(x, u)``
            and vanishes at convergence; to track the plan use ``u + K (x⁰ − x)``
            (``trust_region_control`` with ``k = 0``) unless the solve converged.
        targets: ``(B, 3)``; demo_index: retrieved demonstration ``(B,)`` long (Eq. 6.4).
        cost: final cost of the (last) stage ``(B,)``; converged: ``(B,)`` bool.
        iterations: iLQR iterations (both stages for WS-DDP); time_s: wall time of the solve.
        cost_history: per-iteration costs of each stage, list of ``(B,)``.
    """

    method: PushMethod
    x: torch.Tensor
    u: torch.Tensor
    K: torch.Tensor
    k: torch.Tensor
    targets: torch.Tensor
    demo_index: torch.Tensor
    cost: torch.Tensor
    converged: torch.Tensor
    iterations: int
    time_s: float
    cost_history: list[torch.Tensor] = field(default_factory=list)
    stages: list[ILQRResult] = field(default_factory=list)


def pose_errors(q_s: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """``[x_err, y_err, θ_err]`` ``(..., 3)`` with θ's error wrapped to ``(-π, π]``."""
    e = q_s[..., :3] - targets[..., :3]
    th = torch.atan2(torch.sin(e[..., 2]), torch.cos(e[..., 2]))
    return torch.stack([e[..., 0], e[..., 1], th], -1)


def plan_push(
    targets: torch.Tensor,
    demos: Sequence[PushDemo] | DemoGuidedPushing,
    method: PushMethod | str = PushMethod.WS,
    x0: torch.Tensor | None = None,
    max_iter: int = 100,
    demo_index: torch.Tensor | None = None,
    dc_plan: PushPlan | None = None,
    **ilqr_kwargs,
) -> PushPlan:
    """Plan pushes to ``targets`` with DDP guided by the demonstrations (Sections 6.1.2–6.1.4).

    - ``"ddp"``: DS-DDP's cost (6.6) from ``u⁰ = 0`` (no demonstration in the initial guess; the
      retrieved demonstration only sets ``Q_T``'s face and ``μ_T``'s pusher part).
    - ``"ds"``: cost (6.6), ``u⁰ = ũ`` of the retrieved demonstration.
    - ``"dc"``: cost (6.7)–(6.10), ``u⁰ = ũ``.
    - ``"ws"``: DC-DDP, then cost (6.6) from ``u⁰ = u*_DC`` (``max_iter`` for each stage).

    Args:
        targets: target slider poses ``(B, 3)`` ``[x, y, θ]`` (m, m, rad).
        demos: demonstrations (common horizon) or a prebuilt :class:`DemoGuidedPushing`.
        method: one of :class:`PushMethod`.
        x0: initial state ``(7,)`` or ``(B, 7)`` (default :func:`initial_state`).
        max_iter: iLQR iterations per stage.
        demo_index: ``(B,)`` demonstration per target; default k-NN (6.4).
        dc_plan: for ``"ws"``, a DC-DDP plan of the same targets to start from (its stage is
            reused instead of solved again; ``time_s`` and ``iterations`` then include its own).
        **ilqr_kwargs: passed to :func:`anticipatory.control.ilqr.ilqr`.

    Returns:
        :class:`PushPlan`.
    """
    method = PushMethod.parse(method)
    prob = demos if isinstance(demos, DemoGuidedPushing) else DemoGuidedPushing(demos)
    if not isinstance(targets, torch.Tensor) or not targets.is_floating_point():
        raise TypeError("targets must be a floating-point torch.Tensor of shape (B, 3)")
    if targets.ndim != 2 or targets.shape[-1] != 3 or targets.shape[0] < 1:
        raise ValueError(f"targets must have shape (B, 3), got {tuple(targets.shape)}")
    if not bool(torch.isfinite(targets).all()):
        raise ValueError("targets contains NaN or Inf")
    targets = targets.to(torch.float64)
    B = targets.shape[0]
    x0 = initial_state(params=prob.params) if x0 is None else x0.to(torch.float64)
    if x0.shape[-1:] != (7,) or x0.ndim > 2 or (x0.ndim == 2 and x0.shape[0] != B):
        raise ValueError(f"x0 must have shape (7,) or (B, 7), got {tuple(x0.shape)}")
    if dc_plan is not None:
        if dc_plan.method is not PushMethod.DC or not torch.equal(dc_plan.targets, targets):
            raise ValueError("dc_plan must be a DC-DDP plan of the same targets")
        demo_index = dc_plan.demo_index if demo_index is None else demo_index
    if demo_index is None:
        demo_index = knn_retrieve(prob.keys, targets)[0][:, 0]  # (B,)
    elif demo_index.shape != (B,) or demo_index.dtype != torch.long:
        raise ValueError(f"demo_index must be a (B,) long tensor, got {tuple(demo_index.shape)} {demo_index.dtype}")
    z0 = prob.augment(x0, targets, demo_index)
    u_demo = prob.U[demo_index]  # (B, T, 2)
    ilqr_kwargs.setdefault("jacobians", prob.jacobians)
    # The rollouts (640 Euler steps of the hybrid model) are per-step overhead bound: one batched
    # rollout of every shorter step length instead of up to max_line_search sequential ones. The
    # dynamics and costs read everything per problem from the augmented state, so they batch.
    ilqr_kwargs.setdefault("line_search", "parallel")

    def solve(cost, u0):
        with torch.no_grad():
            return ilqr(prob.dynamics, cost, prob.terminal_cost, z0, u0, max_iter, **ilqr_kwargs)

    start = time.perf_counter()
    stages: list[ILQRResult] = []
    if method is PushMethod.DDP:
        stages.append(solve(prob.running_ds, torch.zeros_like(u_demo)))
    elif method is PushMethod.DS:
        stages.append(solve(prob.running_ds, u_demo.clone()))
    elif method is PushMethod.WS and dc_plan is not None:
        stages.extend(dc_plan.stages)
        stages.append(solve(prob.running_ds, dc_plan.u.clone()))
    else:
        stages.append(solve(prob.running_dc, u_demo.clone()))
        if method is PushMethod.WS:  # Section 6.1.4: DC-DDP's solution starts DS-DDP's cost
            stages.append(solve(prob.running_ds, stages[0].u.clone()))
    elapsed = time.perf_counter() - start + (dc_plan.time_s if dc_plan is not None and method is PushMethod.WS else 0.0)
    last = stages[-1]
    return PushPlan(
        method=method,
        x=last.x[..., :7],
        u=last.u,
        K=last.K[..., :7],
        k=last.k,
        targets=targets,
        demo_index=demo_index,
        cost=last.cost,
        converged=last.converged,
        iterations=sum(s.iterations for s in stages),
        time_s=elapsed,
        cost_history=[h["cost"] for s in stages for h in s.history],
        stages=stages,
    )


def trust_region_control(
    x_meas: torch.Tensor,
    x_hat: torch.Tensor,
    u_hat: torch.Tensor,
    K: torch.Tensor,
    k: torch.Tensor,
    radius: float,
    weight: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Online tracking law of Section 6.1.5.

    ``u = û + K (x - x̂) + k`` (Eq. 6.3), where ``x = x̂`` if the measured state ``x⁰`` lies in the
    trust region ``B_t(r) = {x : ‖x - x̂_t‖ < r}`` (feedforward only) and ``x = x⁰`` otherwise
    (feedback from the offline gains). The norm is ``‖diag(weight) (x⁰ - x̂)‖₂`` (``weight``
    defaults to ones; the state mixes metres, radians and m/s, so a task may weigh it).
    ``radius = 0`` gives the plain feedback law (6.3), ``radius = inf`` open loop.

    Args:
        x_meas: ``x⁰`` ``(..., n)``; x_hat: ``(..., n)``; u_hat: ``(..., m)``;
        K: ``(..., m, n)``; k: ``(..., m)``; radius: ``r ≥ 0``; weight: ``(n,)``.

    Returns:
        ``(u (..., m), inside (...) bool)``.
    """
    if not (isinstance(radius, (int, float)) and radius >= 0 and not math.isnan(radius)):
        raise ValueError(f"radius must be a non-negative float, got {radius!r}")
    if x_meas.shape[-1:] != x_hat.shape[-1:] or K.shape[-2:] != (u_hat.shape[-1], x_hat.shape[-1]):
        raise ValueError(
            f"shapes do not match: x_meas {tuple(x_meas.shape)}, x_hat {tuple(x_hat.shape)}, "
            f"u_hat {tuple(u_hat.shape)}, K {tuple(K.shape)}"
        )
    dx = x_meas - x_hat  # (..., n)
    w = torch.ones_like(dx) if weight is None else weight.to(dx)
    inside = (w * dx).norm(dim=-1) < radius  # x⁰ ∈ B_t(r)
    dx = torch.where(inside.unsqueeze(-1), torch.zeros_like(dx), dx)
    u = u_hat + (K @ dx.unsqueeze(-1)).squeeze(-1) + k
    return u, inside
