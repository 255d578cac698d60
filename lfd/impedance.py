"""ProMP-driven probabilistic adaptive impedance control (Section 6.2, Eqs. 6.14–6.29) and baselines.

The proposed controller imposes the compliant law (Eq. 6.14)
``u = −K(q − q_d) − D(q̇ − q̇_d) + M q̈_d + C q̇_d + g`` on a reference ``q_d = Φ(t) w`` and
marginalises the weights ``w`` under their posterior given the robot state ``y = [q, q̇]``:

- ``p(u | y, w) = δ(A w + b)``, ``A = KΦ + (C + D)Φ̇ + MΦ̈``, ``b = −Kq − Dq̇ + g`` (Eq. 6.16);
- ``p(w | y, D) ∝ N(y | Ψ w, Σ_y) p(w | D)``, ``Ψ = [Φᵀ, Φ̇ᵀ]ᵀ``, ``Σ_y = blockdiag(Σ_q, Σ_q̇)``
  (Eqs. 6.17–6.18), computed per mixture component (Eq. 6.23) with beliefs
  ``γ_n(y) ∝ π_n N(y | Ψ μ_n, Σ_y + Ψ Σ_n Ψᵀ)`` (Eqs. 6.24–6.25);
- ``p(u | y, D) = Σ_n γ_n N(A μ_{w|y}^n + b, A Σ_{w|y}^n Aᵀ)`` (Eqs. 6.19, 6.26), applied as the
  mean of the most likely component, with the equivalent time-varying gains
  ``K̃ = K − A Σ_{w|y} Φᵀ Σ_q⁻¹``, ``D̃ = D − A Σ_{w|y} Φ̇ᵀ Σ_q̇⁻¹`` (Eqs. 6.20–6.21);
- with contexts, ``p(w, s | D)`` is a mixture over ``[s, w]`` and the prior is first conditioned
  on ``s`` (GMR), giving ``γ_n(y, s) ∝ π̃_n p_n(y | s) p_n(s)`` (Eqs. 6.27–6.29).

``Σ_{w|y} Ψᵀ Σ_y⁻¹ = Σ_w Ψᵀ (Ψ Σ_w Ψᵀ + Σ_y)⁻¹`` (push-through identity) is used for the gains, so
``Σ_q`` is never inverted and tiny tolerances stay well conditioned.

Baselines with the same call signature:

- :class:`OriginalProMPController` — Paraschos et al. ([125]): a time-varying linear feedback law
  ``q̈ = K_t y + k_t`` whose gains make the closed loop of the (feedback-linearised) double
  integrator reproduce the ProMP state distribution, applied through inverse dynamics
  ``u = M q̈ + C q̇ + g`` as in Section 6.2.6;
- :class:`StiffController` — Eq. 6.14 with the constant K, D tracking the (context-)conditional
  mean of the most likely mode.

Robot models (``anticipatory.control.robots.panda``) provide ``mass_matrix(q) (*B, n, n)`` and
``bias(q, dq) = C(q, q̇) q̇ + g(q)`` ``(*B, n)``; a ``coriolis_matrix(q, dq)`` method is used when
present, otherwise ``C(q, q̇) v`` is recovered exactly from ``bias`` by polarisation (the
Coriolis/centrifugal vector is a quadratic form in ``q̇`` and ``C`` is built from symmetric
Christoffel symbols): ``C(q, q̇) v = [c(q̇ + v) − c(q̇ − v)] / 4`` with ``c = bias − g``.

Time ``t`` is in seconds; the ProMP phase is ``clamp(t / promp.duration, 0, 1)``.

Reading of Eq. 6.29's action: the thesis writes ``u = A μ_{w|s}^{n*} + b`` for the context case,
which drops the state feedback of Eqs. 6.19–6.26; implemented is the consistent
``u = A μ_{w|y,s}^{n*} + b`` (the context-conditioned prior, then Eqs. 6.17–6.18 on ``y``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

from anticipatory.lfd.distributions import condition_linear_gaussian
from anticipatory.lfd.linalg import check_finite, cho_solve, safe_cholesky, sym
from anticipatory.lfd.promp import ProMP

__all__ = [
    "ControlOutput",
    "ProbabilisticImpedanceController",
    "OriginalProMPController",
    "StiffController",
    "robot_dynamics",
]


@dataclass
class ControlOutput:
    """One controller evaluation (batch ``*B``, ``n`` joints, ``K`` modes).

    Attributes:
        u: ``(*B, n)`` applied action (mean of the most likely mode's control distribution).
        u_cov: ``(*B, n, n)`` covariance of that mode's control distribution.
        K: ``(*B, n, n)`` stiffness K̃ of that mode (the constant K for the stiff tracker).
        D: ``(*B, n, n)`` damping D̃ of that mode.
        beliefs: ``(*B, K)`` mode beliefs γ_n(y[, s]) (Eqs. 6.24, 6.29).
        mode: ``(*B,)`` index n* of the most likely mode.
        u_modes, u_cov_modes, K_modes, D_modes: per-mode versions ``(*B, K, ...)``.
        q_ref, dq_ref: ``(*B, n)`` the selected mode's prior reference ``Φ μ_w``, ``Φ̇ μ_w``
            (context-conditioned when a context is given).
    """

    u: torch.Tensor
    u_cov: torch.Tensor
    K: torch.Tensor
    D: torch.Tensor
    beliefs: torch.Tensor
    mode: torch.Tensor
    u_modes: torch.Tensor
    u_cov_modes: torch.Tensor
    K_modes: torch.Tensor
    D_modes: torch.Tensor
    q_ref: torch.Tensor
    dq_ref: torch.Tensor


def robot_dynamics(robot: Any, q: torch.Tensor, dq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(M(q), C(q, q̇), g(q))`` from a robot model, shapes ``(*B, n, n), (*B, n, n), (*B, n)``.

    Uses ``robot.coriolis_matrix`` and ``robot.gravity`` when present; otherwise
    ``g = bias(q, 0)`` and the columns of ``C`` by polarisation of ``bias`` (see module docstring).
    """
    M = robot.mass_matrix(q)
    g = robot.gravity(q) if hasattr(robot, "gravity") else robot.bias(q, torch.zeros_like(dq))
    if hasattr(robot, "coriolis_matrix"):
        return M, robot.coriolis_matrix(q, dq), g
    n = q.shape[-1]
    eye = torch.eye(n, dtype=q.dtype, device=q.device)
    qq = q.unsqueeze(-2).expand(*q.shape[:-1], 2 * n, n)  # (*B, 2n, n)
    dqq = torch.cat([dq.unsqueeze(-2) + eye, dq.unsqueeze(-2) - eye], dim=-2)  # (*B, 2n, n)
    c = robot.bias(qq, dqq)  # (*B, 2n, n); g cancels in the difference
    C = (c[..., :n, :] - c[..., n:, :]).transpose(-1, -2) / 4.0  # column j = C e_j
    return M, C, g


def _as_matrix(x: torch.Tensor | float, n: int, name: str, psd: bool = True) -> torch.Tensor:
    """Scalar (→ x·I) or ``(n, n)`` matrix, float64 unless a tensor dtype is given."""
    if torch.is_tensor(x):
        if x.dim() == 0:
            x = x * torch.eye(n, dtype=x.dtype if x.is_floating_point() else torch.float64, device=x.device)
        if x.shape != (n, n):
            raise ValueError(f"{name} must be a scalar or an ({n}, {n}) matrix, got shape {tuple(x.shape)}")
        check_finite(x, name)
        m = x
    else:
        if not (isinstance(x, (int, float)) and math.isfinite(x)):
            raise ValueError(f"{name} must be a finite scalar or an ({n}, {n}) matrix, got {x!r}")
        m = float(x) * torch.eye(n, dtype=torch.float64)
    if psd and bool((torch.linalg.eigvalsh(sym(m.detach())) < -1e-12).any()):
        raise ValueError(f"{name} must be symmetric positive semi-definite")
    return m


class _ProMPControllerBase:
    """Shared plumbing: weight prior given the context, features at the current phase, mode beliefs."""

    def __init__(
        self,
        promp: ProMP,
        robot: Any,
        stiffness: torch.Tensor | float,
        damping: torch.Tensor | float,
        sigma_q: torch.Tensor | float = 1e-5,
        sigma_dq: torch.Tensor | float = 1e-3,
    ) -> None:
        if not isinstance(promp, ProMP):
            raise TypeError(f"promp must be a anticipatory.lfd.promp.ProMP, got {type(promp).__name__}")
        if not promp.is_fitted:
            raise ValueError("promp must be fitted")
        if robot is not None and not (hasattr(robot, "mass_matrix") and hasattr(robot, "bias")):
            raise TypeError("robot must provide mass_matrix(q) and bias(q, dq) (see anticipatory.control.robots.panda)")
        n = promp.n_dims
        self.promp = promp
        self.robot = robot
        self.n = n
        self.stiffness = _as_matrix(stiffness, n, "stiffness")
        self.damping = _as_matrix(damping, n, "damping")
        self.sigma_q = _as_matrix(sigma_q, n, "sigma_q")
        self.sigma_dq = _as_matrix(sigma_dq, n, "sigma_dq")

    # ------------------------------------------------------------------ pieces
    def _check_state(self, q: torch.Tensor, dq: torch.Tensor) -> None:
        for name, x in (("q", q), ("dq", dq)):
            if not torch.is_tensor(x) or x.shape[-1:] != (self.n,):
                raise ValueError(f"{name} must have shape (*B, {self.n}), got {getattr(x, 'shape', None)}")
            check_finite(x, name)
        if q.shape != dq.shape:
            raise ValueError(f"q {tuple(q.shape)} and dq {tuple(dq.shape)} must have the same shape")

    def phase(self, t: torch.Tensor | float, like: torch.Tensor) -> torch.Tensor:
        """Phase ``clamp(t / duration, 0, 1)`` as a tensor of ``like``'s dtype/device."""
        t = torch.as_tensor(t, dtype=like.dtype, device=like.device)
        check_finite(t, "t")
        return (t / self.promp.duration).clamp(0.0, 1.0)

    def weight_prior(self, s: torch.Tensor | None, like: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``(log π̃_n p_n(s), μ_{w|s}, Σ_{w|s})`` with shapes ``(*B, K), (*B, K, Dw), (*B, K, Dw, Dw)``.

        Without a context this is the ProMP's weight mixture (Eq. 6.22); with one, the
        context-conditioned mixture of Eq. 6.29 (a Student-t weight model is moment-matched to a
        Gaussian mixture with covariances ν/(ν−2)·scale, Section 7.3.2, after conditioning).
        """
        p = self.promp
        if p.n_context:
            if s is None:
                raise ValueError(f"this ProMP has {p.n_context} context dims: pass s of shape (*B, {p.n_context})")
            p = p.condition_on_context(s.to(like))
        elif s is not None:
            raise ValueError("s was given but the ProMP was fitted without contexts")
        lw, means, covs = p.log_weights.to(like), p.means.to(like), p.covs.to(like)
        if p.is_student_t:
            df = p.df.to(like)
            if bool((df <= 2).any()):
                raise ValueError("Student-t weight model needs df > 2 for moment matching")
            covs = (df / (df - 2.0))[..., None, None] * covs
        return lw, means, covs

    def features(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(Φ, Φ̇, Φ̈)`` at phase ``z (*B,)`` over the weights only: each ``(*B, n, Dw)``."""
        return self.promp.basis.block(z, self.n, max_order=2)

    def dynamics(
        self, q: torch.Tensor, dq: torch.Tensor, dynamics: tuple[torch.Tensor, ...] | None
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if dynamics is not None:
            if len(dynamics) != 3:
                raise ValueError("dynamics must be a tuple (M (*B,n,n), C (*B,n,n), g (*B,n))")
            return tuple(x.to(q) for x in dynamics)  # type: ignore[return-value]
        if self.robot is None:
            raise ValueError("no robot model: pass dynamics=(M, C, g)")
        return robot_dynamics(self.robot, q, dq)

    def state_posterior(self, lw, means, covs, phi, dphi, q, dq):
        """Eqs. 6.17–6.18, 6.23–6.25 per component: ``(log γ_n, μ_{w|y}, Σ_{w|y}, G)`` where
        ``G = Σ_w Ψᵀ (ΨΣ_wΨᵀ + Σ_y)⁻¹`` (*B, K, Dw, 2n) and ``log γ_n`` (*B, K)."""
        n = self.n
        psi = torch.cat([phi, dphi], dim=-2)  # (*B, 2n, Dw)
        y = torch.cat([q, dq], dim=-1)  # (*B, 2n)
        Sy = torch.zeros(2 * n, 2 * n, dtype=q.dtype, device=q.device)
        Sy[:n, :n] = self.sigma_q.to(q)
        Sy[n:, n:] = self.sigma_dq.to(q)
        # Eqs. (6.17)–(6.18) per component, beliefs ∝ π_n N(y | Ψμ_n, ΨΣ_nΨᵀ + Σ_y) (Eq. 6.24)
        lg, mean_y, cov_y, _, gain = condition_linear_gaussian(lw, means, covs, psi, y, Sy, return_gain=True)
        return lg, mean_y, cov_y, gain

    @staticmethod
    def _select(x: torch.Tensor, mode: torch.Tensor, n_event: int) -> torch.Tensor:
        """``x[..., mode, <event>]`` for x (*B, K, *E) and mode (*B,)."""
        idx = mode.reshape(*mode.shape, 1, *([1] * n_event)).expand(*mode.shape, 1, *x.shape[x.dim() - n_event :])
        return torch.gather(x.expand(*mode.shape, *x.shape[-n_event - 1 :]), -n_event - 1, idx).squeeze(-n_event - 1)

    def _output(self, lg, u_k, ucov_k, K_k, D_k, qref_k, dqref_k) -> ControlOutput:
        mode = lg.argmax(-1)
        sel = self._select
        return ControlOutput(
            u=sel(u_k, mode, 1),
            u_cov=sel(ucov_k, mode, 2),
            K=sel(K_k, mode, 2),
            D=sel(D_k, mode, 2),
            beliefs=lg.exp(),
            mode=mode,
            u_modes=u_k,
            u_cov_modes=ucov_k,
            K_modes=K_k,
            D_modes=D_k,
            q_ref=sel(qref_k, mode, 1),
            dq_ref=sel(dqref_k, mode, 1),
        )

    def _common(self, q, dq, t, s, dynamics):
        self._check_state(q, dq)
        z = self.phase(t, q)
        z = z.expand(torch.broadcast_shapes(z.shape, q.shape[:-1]))
        phi, dphi, ddphi = self.features(z)
        lw, means, covs = self.weight_prior(s, q)
        M, C, g = self.dynamics(q, dq, dynamics)
        Kp, Kd = self.stiffness.to(q), self.damping.to(q)
        # Eq. (6.16): A = KΦ + (C + D)Φ̇ + MΦ̈ (*B, n, Dw), b = −Kq − Dq̇ + g (*B, n)
        A = Kp @ phi + (C + Kd) @ dphi + M @ ddphi
        b = -(q @ Kp.T) - (dq @ Kd.T) + g
        return z, phi, dphi, ddphi, lw, means, covs, M, C, g, Kp, Kd, A, b

    @staticmethod
    def _apply(mat: torch.Tensor, vecs: torch.Tensor) -> torch.Tensor:
        """``mat (*B, r, c) @ vecs (*B, K, c)`` → (*B, K, r)."""
        return (mat.unsqueeze(-3) @ vecs.unsqueeze(-1)).squeeze(-1)


class ProbabilisticImpedanceController(_ProMPControllerBase):
    """The proposed controller of Section 6.2 (Eqs. 6.14–6.29).

    Args:
        promp: fitted :class:`anticipatory.lfd.promp.ProMP` (Gaussian, GMM — one component per mode — or a
            Student-t BGMM, with or without contexts).
        robot: model with ``mass_matrix`` and ``bias`` (``anticipatory.control.robots.panda``), or ``None`` when
            ``dynamics=(M, C, g)`` is passed at every call (e.g. task-space dynamics).
        stiffness, damping: K and D (scalars → multiples of I, or ``(n, n)``).
        sigma_q, sigma_dq: tracking tolerances Σ_q, Σ_q̇ (variances; scalars → multiples of I).

    Call ``controller(q, dq, t, s=None)`` with ``q, dq (*B, n)``, ``t`` seconds (scalar or
    ``(*B,)``), ``s (*B, D_s)`` → :class:`ControlOutput`. Differentiable in the ProMP buffers,
    the context and — when the robot model's ``mass_matrix``/``bias`` are (e.g.
    ``anticipatory.control.robots.panda.PointMass``, or ``dynamics=`` given as tensors) — the state. Robot models are
    any ``anticipatory.control.robots.panda.RobotModel`` (only ``mass_matrix`` and ``bias`` are required).
    """

    def __call__(
        self,
        q: torch.Tensor,
        dq: torch.Tensor,
        t: torch.Tensor | float,
        s: torch.Tensor | None = None,
        *,
        dynamics: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
    ) -> ControlOutput:
        z, phi, dphi, ddphi, lw, means, covs, M, C, g, Kp, Kd, A, b = self._common(q, dq, t, s, dynamics)
        n = self.n
        lg, mean_y, cov_y, G = self.state_posterior(lw, means, covs, phi, dphi, q, dq)
        Ak = A.unsqueeze(-3)  # (*B, 1, n, Dw)
        u_k = self._apply(A, mean_y) + b.unsqueeze(-2)  # Eq. (6.26) μ_u^n = A μ_{w|y}^n + b
        ucov_k = sym(Ak @ cov_y @ Ak.transpose(-1, -2))  # Σ_u^n = A Σ_{w|y}^n Aᵀ
        AG = Ak @ G  # (*B, K, n, 2n) = A Σ_{w|y} Ψᵀ Σ_y⁻¹
        K_k = Kp - AG[..., :n]  # Eq. (6.21)
        D_k = Kd - AG[..., n:]
        qref = self._apply(phi, means)
        dqref = self._apply(dphi, means)
        return self._output(lg, u_k, ucov_k, K_k, D_k, qref, dqref)


class StiffController(_ProMPControllerBase):
    """Constant-gain tracker (Eq. 6.14 with K, D) of the mean ``Φ μ_{w|s}`` of the most likely mode.

    The mode beliefs are the proposed controller's γ_n(y[, s]) (Eqs. 6.24, 6.29), as in
    Section 6.2.4. ``u_cov`` is zero (a deterministic law). Same arguments as
    :class:`ProbabilisticImpedanceController` (Σ_q, Σ_q̇ only enter the beliefs).
    """

    def __call__(self, q, dq, t, s=None, *, dynamics=None) -> ControlOutput:
        z, phi, dphi, ddphi, lw, means, covs, M, C, g, Kp, Kd, A, b = self._common(q, dq, t, s, dynamics)
        lg, _, _, _ = self.state_posterior(lw, means, covs, phi, dphi, q, dq)
        u_k = self._apply(A, means) + b.unsqueeze(-2)  # Eq. (6.14) with w = μ_n
        K_k = Kp.expand(*u_k.shape[:-1], self.n, self.n)
        D_k = Kd.expand_as(K_k)
        return self._output(lg, u_k, torch.zeros_like(K_k), K_k, D_k, self._apply(phi, means), self._apply(dphi, means))


class OriginalProMPController(_ProMPControllerBase):
    """ProMP controller of Paraschos et al. ([125]) through inverse dynamics (Section 6.2.6).

    For each mode (weights ``N(μ, Σ)``, context-conditioned when a context is given), the
    closed loop of the double integrator ``ÿ`` model ``ẏ = A_c y + B_c q̈``,
    ``A_c = [[0, I], [0, 0]]``, ``B_c = [0; I]``, under ``q̈ = K_t y + k_t + ε`` matches the ProMP
    state distribution ``N(Ψ_t μ, Σ_t = Ψ_t Σ Ψ_tᵀ)``:

    ``Σ_s dt = Σ_{t+dt} − C_tᵀ Σ_t⁻¹ C_t`` with ``C_t = Ψ_t Σ Ψ_{t+dt}ᵀ`` (the noise of one step),
    ``B_c K_t = (Ψ̇_t Σ Ψ_tᵀ − A_c Σ_t − ½ Σ_s) Σ_t⁻¹`` — whose lower block rows give
    ``K_t = (Φ̈ Σ Ψ_tᵀ − ½ [Σ_s]_{q̇·}) Σ_t⁻¹`` — and ``k_t = Φ̈ μ − K_t Ψ_t μ``. The torque is
    ``u = M(q) q̈ + C(q, q̇) q̇ + g(q)`` (linearisation by a perfect model, as in [125]); its
    covariance ``M Σ_ε Mᵀ`` with ``Σ_ε = [Σ_s dt]_{q̇q̇} / dt²``. The reported gains are
    ``M K_t`` split into its position (K) and velocity (D) blocks, with the sign convention of
    Eq. 6.20 (``u = −K̃ q − D̃ q̇ + …``).

    Args:
        dt: control period (s) used for ``Ψ_{t+dt}`` (default 1e-3, a 1 kHz loop).
        Other arguments as :class:`ProbabilisticImpedanceController`; stiffness/damping are unused
        by the law itself (kept for the interface), Σ_q/Σ_q̇ only enter the mode beliefs.
    """

    def __init__(self, promp, robot, stiffness=0.0, damping=0.0, sigma_q=1e-5, sigma_dq=1e-3, dt: float = 1e-3):
        super().__init__(promp, robot, stiffness, damping, sigma_q, sigma_dq)
        if not (isinstance(dt, (int, float)) and dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive finite float, got {dt!r}")
        self.dt = float(dt)

    def __call__(self, q, dq, t, s=None, *, dynamics=None) -> ControlOutput:
        self._check_state(q, dq)
        n = self.n
        z = self.phase(t, q)
        z = z.expand(torch.broadcast_shapes(z.shape, q.shape[:-1]))
        z2 = (z + self.dt / self.promp.duration).clamp(max=1.0 + self.dt / self.promp.duration)
        phi, dphi, ddphi = self.features(z)
        phi2, dphi2, _ = self.features(z2)
        lw, means, covs = self.weight_prior(s, q)
        M, C, g = self.dynamics(q, dq, dynamics)
        lg, _, _, _ = self.state_posterior(lw, means, covs, phi, dphi, q, dq)
        psi = torch.cat([phi, dphi], -2).unsqueeze(-3)  # (*B, 1, 2n, Dw)
        psi2 = torch.cat([phi2, dphi2], -2).unsqueeze(-3)
        dd = ddphi.unsqueeze(-3)  # (*B, 1, n, Dw)
        S_psi = covs @ psi.transpose(-1, -2)  # Σ Ψ_tᵀ (*B, K, Dw, 2n)
        Sig_t = sym(psi @ S_psi)  # (*B, K, 2n, 2n)
        Sig_2 = sym(psi2 @ covs @ psi2.transpose(-1, -2))
        C_t = psi @ covs @ psi2.transpose(-1, -2)  # Ψ_t Σ Ψ_{t+dt}ᵀ
        L = safe_cholesky(Sig_t, name="Ψ_t Σ_w Ψ_tᵀ")
        Sig_s_dt = sym(Sig_2 - C_t.transpose(-1, -2) @ cho_solve(L, C_t))  # Σ_s dt
        lower = dd @ S_psi - 0.5 * Sig_s_dt[..., n:, :] / self.dt  # (*B, K, n, 2n)
        K_t = cho_solve(L, lower.transpose(-1, -2)).transpose(-1, -2)  # lower Σ_t⁻¹ (Σ_t symmetric)
        mu_y = self._apply(psi.squeeze(-3), means)  # (*B, K, 2n)
        y = torch.cat([q, dq], -1).unsqueeze(-2)
        acc = self._apply(ddphi, means) + (K_t @ (y - mu_y).unsqueeze(-1)).squeeze(-1)  # K_t y + k_t
        Mk = M.unsqueeze(-3)
        bias = (C @ dq.unsqueeze(-1)).squeeze(-1) + g
        u_k = (Mk @ acc.unsqueeze(-1)).squeeze(-1) + bias.unsqueeze(-2)  # inverse dynamics
        Sig_eps = Sig_s_dt[..., n:, n:] / self.dt**2
        ucov_k = sym(Mk @ Sig_eps @ Mk.transpose(-1, -2))
        MK = Mk @ K_t
        return self._output(lg, u_k, ucov_k, -MK[..., :n], -MK[..., n:], mu_y[..., :n], mu_y[..., n:])
