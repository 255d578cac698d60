"""Active learning of control policies (thesis Section 7.3): uncertainty maps, the information-density
cost (Eq. 7.17), its variational Gaussian-mixture approximation by reverse KL (Eq. 7.18), query
selection, and extra constraint densities for the robot experiment (Section 7.3.4).

The pieces, in the order the active-learning loop uses them:

1. :func:`uncertainty_maps` — quadratic Rényi entropy (Eqs. 7.15–7.16) of the total, aleatoric and
   epistemic parts of p(u | x) (Eqs. 7.12–7.14) at a batch of states (Fig. 7.2 a–c).
2. :class:`InformationDensity` — the unnormalised log target ``H₂ᵉᵖ(x) + β log p_sim(x) [+ extras]``
   whose negation is the cost of Eq. (7.17); ``p_sim`` is the MVN that approximates the uniform
   region of interest (:func:`box_gaussian`).
3. :class:`VariationalGMM` and :func:`fit_reverse_kl` — q(x) = Σ_k π_k N(x | μ_k, Λ_k⁻¹) fitted by
   minimising KL(q ‖ p̃) (Eq. 7.18) with reparameterised samples and a torch optimiser, warm-started
   from the previous iteration's q (Fig. 7.2 d).
4. :func:`select_query` — the mean of q's heaviest component, moved to the closest feasible state
   when it is infeasible; :func:`renyi2_entropy` of q is the convergence monitor (Fig. 7.3).
5. :func:`joint_limit_log_density`, :func:`upright_log_density` — the constraint densities added to
   the target in the Panda experiment (Section 7.3.4); :func:`clearance_log_density`, the same
   log-normal-CDF inequality term on any clearance (signed distance), e.g. to obstacles.

Feasibility belongs in the target, not only in the query (refines Section 7.3.4). The thesis
moves the query to "the closest feasible position to the mean ... if it collides with the
obstacles" after fitting q to Eq. (7.18), whose target ``H₂ᵉᵖ + β log p_sim`` knows nothing of
feasibility. But the epistemic uncertainty is largest exactly where no demonstration can ever be
given (inside obstacles, outside the region), so q keeps its mass there whatever is demonstrated
next to it, and the entropy of q cannot show the "decrease ... at each iteration" that Section
7.3.3 expects. Section 7.3.3 itself allows augmenting the cost "so that q(x) can represent a more
constrained space (e.g. being away from an undesirable region)", as the robot experiment does with
``f_limits``; the experiments add such terms (``extra`` of :class:`InformationDensity`) and keep the
literal target as an option.

The context-space active learning of ProMPs (Section 7.4) lives in ``lfd/context_active.py``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch
from torch import nn

from anticipatory.lfd.bgmm import BayesianGMM
from anticipatory.lfd.distributions import Gaussian, GaussianMixture
from anticipatory.lfd.entropy import renyi2_entropy
from anticipatory.lfd.linalg import check_finite

__all__ = [
    "UncertaintyMaps",
    "uncertainty_maps",
    "epistemic_entropy",
    "box_gaussian",
    "InformationDensity",
    "VariationalGMM",
    "ReverseKLResult",
    "fit_reverse_kl",
    "select_query",
    "closest_feasible",
    "box_signed_distance",
    "clearance_log_density",
    "joint_limit_log_density",
    "quaternion_log_map",
    "upright_log_density",
]

LogDensity = Callable[[torch.Tensor], torch.Tensor]


# ---------------------------------------------------------------------------------------- maps
@dataclass(frozen=True)
class UncertaintyMaps:
    """Quadratic Rényi entropies (*S,) of the moment-matched parts of p(u | x) at each state."""

    total: torch.Tensor
    aleatoric: torch.Tensor
    epistemic: torch.Tensor


def uncertainty_maps(bgmm: BayesianGMM, x: torch.Tensor, in_idx: Sequence[int]) -> UncertaintyMaps:
    """H₂ of the total (7.11), aleatoric (7.13) and epistemic (7.14) predictive at states x (*S, D_in).

    Each part is moment-matched to a Gaussian mixture (Section 7.3.2) and its quadratic Rényi
    entropy taken in closed form (Eqs. 7.15–7.16). Fig. 7.2 a–c shows these on a grid.
    """
    aleatoric, epistemic = bgmm.decompose(x, in_idx)
    total = bgmm.conditional_gmm(x, in_idx)
    return UncertaintyMaps(
        total=renyi2_entropy(total), aleatoric=renyi2_entropy(aleatoric), epistemic=renyi2_entropy(epistemic)
    )


def epistemic_entropy(bgmm: BayesianGMM, x: torch.Tensor, in_idx: Sequence[int]) -> torch.Tensor:
    """H₂ of the epistemic part of p(u | x) (Eqs. 7.14–7.16) at x (*S, D_in) → (*S,); differentiable."""
    return renyi2_entropy(bgmm.decompose(x, in_idx)[1])


def box_gaussian(low: torch.Tensor, high: torch.Tensor) -> Gaussian:
    """The MVN standing in for the uniform distribution on the box [low, high] (Section 7.3.3).

    Same mean (low + high)/2 and the same diagonal covariance (high − low)²/12 as the uniform, so
    that log p_sim is finite with a gradient everywhere. low, high: (D,).
    """
    for name, t in (("low", low), ("high", high)):
        if not torch.is_tensor(t) or t.dim() != 1:
            raise ValueError(f"{name} must be a 1-D tensor")
        check_finite(t, name)
    if low.shape != high.shape or not bool((high > low).all()):
        raise ValueError("low and high must have the same shape with high > low elementwise")
    var = (high - low) ** 2 / 12.0
    return Gaussian(0.5 * (low + high), cov=torch.diag_embed(var))


class InformationDensity:
    """Unnormalised log target ``log p̃(x) = H₂ᵉᵖ(p(u | x)) + β log p_sim(x) + Σ_j extra_j(x)``.

    The information-density cost of Eq. (7.17) is ``−log p̃(x)`` (:meth:`cost`). Extra log densities
    (e.g. :func:`joint_limit_log_density`, :func:`upright_log_density` with their own weights folded
    in) constrain the search space as in Section 7.3.4.

    Args:
        bgmm: the fitted joint state-action model.
        in_idx: state dimensions of the joint.
        p_sim: the region-of-interest density (:func:`box_gaussian`), or ``None``.
        beta: weight β of ``log p_sim``.
        extra: further log-density terms, each x (*S, D_in) → (*S,).
    """

    def __init__(
        self,
        bgmm: BayesianGMM,
        in_idx: Sequence[int],
        p_sim: Gaussian | None = None,
        beta: float = 1.0,
        extra: Sequence[LogDensity] = (),
    ) -> None:
        if not isinstance(bgmm, BayesianGMM) or not bgmm.is_fitted:
            raise ValueError("bgmm must be a fitted BayesianGMM")
        if p_sim is not None and p_sim.dim != len(in_idx):
            raise ValueError(f"p_sim has dimension {p_sim.dim}, expected {len(in_idx)} (= len(in_idx))")
        if not (isinstance(beta, (int, float)) and math.isfinite(beta) and beta >= 0):
            raise ValueError(f"beta must be a finite non-negative float, got {beta!r}")
        self.bgmm, self.in_idx, self.p_sim, self.beta = bgmm, list(in_idx), p_sim, float(beta)
        self.extra = tuple(extra)

    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        """log p̃(x) for x (*S, D_in) → (*S,)."""
        out = epistemic_entropy(self.bgmm, x, self.in_idx)
        if self.p_sim is not None and self.beta > 0:
            out = out + self.beta * self.p_sim.log_prob(x)
        for f in self.extra:
            out = out + f(x)
        return out

    def cost(self, x: torch.Tensor) -> torch.Tensor:
        """The information-density cost of Eq. (7.17), ``−H₂ᵉᵖ(x) − β log p_sim(x) − …`` (*S,)."""
        return -self(x)


# ------------------------------------------------------------------------------ variational q
class VariationalGMM(nn.Module):
    """q(x) = Σ_k π_k N(x | μ_k, L_k L_kᵀ) with free parameters: logits (K,), means (K, D) and
    Cholesky factors (K, D, D) whose diagonal is ``softplus(raw) + min_std``.

    Args:
        means: (K, D) initial means (e.g. samples of p_sim).
        std: initial standard deviation (float or (D,)).
        min_std: floor of the Cholesky diagonal (keeps q non-degenerate).
    """

    def __init__(self, means: torch.Tensor, std: float | torch.Tensor = 1.0, min_std: float = 1e-4) -> None:
        super().__init__()
        if not torch.is_tensor(means) or means.dim() != 2:
            raise ValueError("means must be a (K, D) tensor")
        check_finite(means, "means")
        K, D = means.shape
        std = torch.as_tensor(std, dtype=means.dtype, device=means.device).expand(D)
        if not bool((std > min_std).all()):
            raise ValueError(f"std must exceed min_std={min_std}")
        self.min_std = float(min_std)
        self.logits = nn.Parameter(means.new_zeros(K))
        self.means = nn.Parameter(means.detach().clone())
        # inverse softplus of (std − min_std) on the diagonal
        diag = torch.log(torch.expm1(std - min_std))
        self.raw_tril = nn.Parameter(torch.diag_embed(diag.expand(K, D)).clone())

    @property
    def n_components(self) -> int:
        return int(self.logits.shape[0])

    @property
    def dim(self) -> int:
        return int(self.means.shape[1])

    def scale_tril(self) -> torch.Tensor:
        """(K, D, D) lower-triangular factors with positive diagonal."""
        off = torch.tril(self.raw_tril, -1)
        diag = nn.functional.softplus(self.raw_tril.diagonal(dim1=-2, dim2=-1)) + self.min_std
        return off + torch.diag_embed(diag)

    def distribution(self) -> GaussianMixture:
        """q as a :class:`GaussianMixture` (batch shape ())."""
        comps = Gaussian(self.means, scale_tril=self.scale_tril(), validate=False)
        return GaussianMixture(torch.log_softmax(self.logits, -1), comps)

    def entropy(self) -> torch.Tensor:
        """Quadratic Rényi entropy of q (the convergence monitor of Fig. 7.3), scalar."""
        return renyi2_entropy(self.distribution())

    def copy(self) -> VariationalGMM:
        """A detached copy (for warm starts, Section 7.3.3)."""
        new = VariationalGMM(self.means.detach(), 1.0, self.min_std)
        new.load_state_dict(self.state_dict())
        return new


@dataclass(frozen=True)
class ReverseKLResult:
    """Outcome of :func:`fit_reverse_kl`: per-step loss (the KL up to log Z) and q's Rényi entropy
    (every ``monitor_every`` steps, the last entry after the final step)."""

    loss: list[float] = field(default_factory=list)
    entropy: list[float] = field(default_factory=list)
    n_steps: int = 0
    converged: bool = False


def fit_reverse_kl(
    q: VariationalGMM,
    log_target: LogDensity,
    n_steps: int = 300,
    n_samples: int = 32,
    lr: float = 0.05,
    generator: torch.Generator | None = None,
    tol: float = 1e-3,
    patience: int = 30,
    monitor_every: int = 10,
) -> ReverseKLResult:
    """Minimise KL(q ‖ p̃) = E_q[log q(x) − log p̃(x)] + log Z over q's parameters (Eq. 7.18).

    The expectation is ``Σ_k π_k E_{ε ~ N(0, I)}[f(μ_k + L_k ε)]`` with ``n_samples`` reparameterised
    draws per component: the discrete component choice is summed exactly (so the logits get exact
    gradients), the continuous part is reparameterised. Adam with learning rate ``lr``; the fit stops
    when the running mean of the loss over ``patience`` steps improves by less than ``tol`` (or after
    ``n_steps``). ``q`` is updated in place; pass the previous iteration's q to warm-start. The
    Rényi entropy of q is recorded every ``monitor_every`` steps and after the last one.

    Args:
        q: the variational mixture (modified in place).
        log_target: x (*S, D) → (*S,) unnormalised log density (e.g. :class:`InformationDensity`).

    Returns:
        :class:`ReverseKLResult`.
    """
    if not isinstance(q, VariationalGMM):
        raise TypeError(f"q must be a VariationalGMM, got {type(q).__name__}")
    for name, v in (("n_steps", n_steps), ("n_samples", n_samples), ("patience", patience),
                    ("monitor_every", monitor_every)):
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be a positive int, got {v!r}")
    if not lr > 0:
        raise ValueError(f"lr must be positive, got {lr!r}")
    opt = torch.optim.Adam(q.parameters(), lr=lr)
    K, D = q.n_components, q.dim
    losses: list[float] = []
    entropies: list[float] = []
    converged = False
    for step in range(n_steps):
        opt.zero_grad()
        eps = torch.randn(n_samples, K, D, generator=generator, dtype=q.means.dtype, device=q.means.device)
        L = q.scale_tril()
        x = q.means + (L @ eps.unsqueeze(-1)).squeeze(-1)  # (S, K, D), x[s, k] ~ N_k
        dist = q.distribution()
        f = dist.log_prob(x) - log_target(x)  # (S, K)
        loss = (torch.softmax(q.logits, -1) * f.mean(0)).sum()
        if not bool(torch.isfinite(loss)):
            raise ValueError("the reverse-KL loss is not finite: check log_target on q's support")
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
        if step % monitor_every == 0:
            with torch.no_grad():
                entropies.append(float(q.entropy()))
        if step >= 2 * patience:
            prev = sum(losses[-2 * patience : -patience]) / patience
            cur = sum(losses[-patience:]) / patience
            if prev - cur < tol * max(1.0, abs(cur)):
                converged = True
                break
    with torch.no_grad():
        entropies.append(float(q.entropy()))
    return ReverseKLResult(loss=losses, entropy=entropies, n_steps=len(losses), converged=converged)


# ------------------------------------------------------------------------------ query selection
def closest_feasible(
    x: torch.Tensor,
    feasible: Callable[[torch.Tensor], torch.Tensor],
    candidates: torch.Tensor,
) -> torch.Tensor:
    """``x`` (D,) if ``feasible(x)``, else the nearest (Euclidean) feasible point of ``candidates`` (M, D)."""
    if bool(feasible(x[None])[0]):
        return x
    ok = feasible(candidates)
    if not bool(ok.any()):
        raise ValueError("no feasible candidate to move the query to")
    c = candidates[ok]
    return c[(c - x).norm(dim=-1).argmin()]


def select_query(
    q: VariationalGMM | GaussianMixture,
    feasible: Callable[[torch.Tensor], torch.Tensor] | None = None,
    candidates: torch.Tensor | None = None,
    project: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> torch.Tensor:
    """Next query (D,): the mean of q's component with the largest weight (Section 7.3.4).

    When it is not feasible it is moved to the closest feasible state: by ``project`` (x → closest
    feasible x) when given, else the nearest feasible point of ``candidates`` (M, D) by ``feasible``
    (x (M, D) → bool (M,)).
    """
    gmm = q.distribution() if isinstance(q, VariationalGMM) else q
    if not isinstance(gmm, GaussianMixture) or len(gmm.batch_shape) != 0:
        raise ValueError("q must be a VariationalGMM or an unbatched GaussianMixture")
    x = gmm.means[gmm.log_weights.argmax()].detach()
    if project is not None:
        return project(x)
    if feasible is not None:
        if candidates is None:
            raise ValueError("feasible needs candidates (M, D) to pick the closest feasible state from")
        return closest_feasible(x, feasible, candidates)
    return x


# ------------------------------------------------------------------------------ constraints
def _log_lognormal_cdf(y: torch.Tensor, mu: float, sigma: float, knee: float) -> torch.Tensor:
    # log F_LN(y) = log Φ((log y − μ)/σ) for y ≥ ε, ε = exp(μ − knee·σ) (``knee`` log-sigmas below
    # the median). Below ε — and for y ≤ 0, i.e. beyond the limit, where the CDF is 0 and its log
    # −∞ — the tangent line at ε continues it, so the term stays finite with a constant gradient
    # pointing back inside the limits.
    eps = math.exp(mu - knee * sigma)
    y_safe = torch.clamp(y, min=eps)
    z = (torch.log(y_safe) - mu) / sigma
    val = torch.special.log_ndtr(z)
    z_eps = torch.tensor(-knee, dtype=y.dtype, device=y.device)
    log_phi = -0.5 * z_eps**2 - 0.5 * math.log(2 * math.pi)
    slope = torch.exp(log_phi - torch.special.log_ndtr(z_eps)) / (sigma * eps)  # d/dy log F_LN at ε
    tangent = torch.special.log_ndtr(z_eps) + slope * (y - eps)
    return torch.where(y >= eps, val, tangent)


def box_signed_distance(x: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """Signed distance of points x (*S, D) to axis-aligned boxes ``[low_r, high_r]`` (R, D) → (*S, R).

    Positive outside (the Euclidean distance to the box), negative inside (minus the distance to
    its boundary); differentiable in x almost everywhere. With :func:`clearance_log_density` it
    keeps a query density away from obstacles (Section 7.3.3's "away from an undesirable region").
    """
    if not (torch.is_tensor(x) and torch.is_tensor(low) and torch.is_tensor(high)):
        raise TypeError("x, low and high must be torch tensors")
    if low.dim() != 2 or low.shape != high.shape or x.shape[-1] != low.shape[-1]:
        raise ValueError(f"x (*S, D), low (R, D), high (R, D) must agree, got {tuple(x.shape)}, "
                         f"{tuple(low.shape)}, {tuple(high.shape)}")
    if not bool((high >= low).all()):
        raise ValueError("high must be >= low elementwise")
    low, high = low.to(x.dtype), high.to(x.dtype)
    centre, half = 0.5 * (low + high), 0.5 * (high - low)  # (R, D)
    d = (x[..., None, :] - centre).abs() - half  # (*S, R, D)
    outside = torch.sqrt((d.clamp_min(0.0) ** 2).sum(-1) + 1e-18)
    inside = d.max(-1).values.clamp_max(0.0)
    return outside + inside


def clearance_log_density(
    distance: torch.Tensor, margin: float = 0.1, sigma: float = 0.5, knee: float = 3.0
) -> torch.Tensor:
    """``log F_LN(d)``: the soft inequality ``d ≥ 0`` on a clearance ``d`` (*S,) → (*S,) (Section 7.3.4).

    The thesis's ``f_limits`` term for one inequality: the log CDF of a log-normal with median
    ``margin`` and log-scale ``sigma``, ≈ 0 for clearances well above ``margin``, ½ at ``margin``,
    falling smoothly towards the boundary. Below ``margin·exp(−knee·σ)`` — and for ``d ≤ 0``, i.e. a
    violated constraint, where the CDF is 0 and its log −∞ — the tangent line continues it, so the
    term stays finite with a constant (steep) gradient pointing back to the feasible side. ``d`` can
    be any signed distance (to a joint limit, to an obstacle, positive outside it).
    """
    if not torch.is_tensor(distance):
        raise TypeError(f"distance must be a torch.Tensor, got {type(distance).__name__}")
    if not (margin > 0 and sigma > 0 and knee > 0):
        raise ValueError("margin, sigma and knee must be positive")
    return _log_lognormal_cdf(distance, math.log(margin), sigma, knee)


def joint_limit_log_density(
    q: torch.Tensor,
    lower: torch.Tensor,
    upper: torch.Tensor,
    margin: float = 0.1,
    sigma: float = 0.5,
    knee: float = 3.0,
) -> torch.Tensor:
    """``f_limits(q) = Σ_j log F_LN(q_j − lower_j) + log F_LN(upper_j − q_j)`` (Section 7.3.4) → (*S,).

    A sum of log log-normal CDFs (:func:`clearance_log_density`), one per inequality
    ``q_j ≥ lower_j`` and ``q_j ≤ upper_j``: ≈ 0 well inside the limits, falling smoothly as a joint
    approaches a limit. The log-normal has median ``margin`` (the CDF is ½ at a distance ``margin``
    from the limit) and log-scale ``sigma``; closer than ``margin·exp(−knee·σ)`` to a limit, and
    beyond it, the log CDF is continued by its tangent (finite, gradient pointing inside) instead of
    falling to −∞. Also the soft form of any box ``[lower, upper]`` (e.g. the region of interest).

    Args:
        q: (*S, n) configurations; lower, upper: (n,).
    """
    if q.shape[-1] != lower.shape[-1] or lower.shape != upper.shape:
        raise ValueError(
            f"q (*S, n), lower (n,), upper (n,) must agree, got {tuple(q.shape)}, {tuple(lower.shape)}"
        )
    if not (margin > 0 and sigma > 0 and knee > 0):
        raise ValueError("margin, sigma and knee must be positive")
    mu = math.log(margin)
    lo = _log_lognormal_cdf(q - lower, mu, sigma, knee)
    hi = _log_lognormal_cdf(upper - q, mu, sigma, knee)
    return (lo + hi).sum(-1)


def _quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product of xyzw quaternions (*S, 4)."""
    ax, ay, az, aw = a.unbind(-1)
    bx, by, bz, bw = b.unbind(-1)
    return torch.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        -1,
    )


def quaternion_log_map(q_ref: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Rotation vector ``u = 2 log(q_ref⁻¹ ⊗ q)`` (*S, 3) of unit xyzw quaternions (tangent space at q_ref).

    The double cover is resolved by taking the hemisphere with a non-negative scalar part, so that
    ``‖u‖`` is the geodesic rotation angle in [0, π].
    """
    if q.shape[-1] != 4 or q_ref.shape[-1] != 4:
        raise ValueError("quaternions must have shape (*S, 4) in xyzw order")
    conj = q_ref * q_ref.new_tensor([-1.0, -1.0, -1.0, 1.0])
    r = _quat_mul(conj.expand_as(q), q)
    r = torch.where(r[..., 3:] < 0, -r, r)
    v, w = r[..., :3], r[..., 3].clamp(-1.0, 1.0)
    s = v.norm(dim=-1)
    # angle/sin(angle/2) with a smooth limit 2 at s → 0 (atan2 keeps it accurate and differentiable)
    half = torch.atan2(s, w)
    safe_s = torch.where(s > 1e-12, s, torch.ones_like(s))
    factor = torch.where(s > 1e-12, 2.0 * half / safe_s, 2.0 / w.clamp_min(1e-12))
    return factor[..., None] * v


def upright_log_density(
    q: torch.Tensor, q_ref: torch.Tensor, std: torch.Tensor | Sequence[float]
) -> torch.Tensor:
    """``log p_upright``: a Gaussian on the orientation manifold, N(log_{q_ref}(q) | 0, diag(std²)).

    The rotation vector of :func:`quaternion_log_map` is expressed in the reference frame, so a large
    ``std`` on the reference's vertical axis leaves the yaw free while keeping the tool upright
    (Section 7.3.4). q (*S, 4) xyzw, q_ref (4,), std (3,) → (*S,).
    """
    std = torch.as_tensor(std, dtype=q.dtype, device=q.device)
    if std.shape != (3,) or not bool((std > 0).all()):
        raise ValueError("std must be three positive standard deviations")
    u = quaternion_log_map(q_ref.to(q.dtype), q)
    return Gaussian(u.new_zeros(3), cov=torch.diag(std**2)).log_prob(u)
