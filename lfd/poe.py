"""Product of experts: a BGMM policy fused with a stabilising probabilistic LQT policy (Section 7.2.2).

The BGMM policy p₁(u | x) (moment-matched to a Gaussian mixture, Section 7.3.2) and a Gaussian expert
p₂(u | x) = N(u | K x + k, Σ₂) are multiplied: ``p(u | x) ∝ p₁(u | x) p₂(u | x)``, again a Gaussian
mixture with weights ∝ π_k N(μ_k | μ₂, Σ_k + Σ₂) and components N_k · N₂ (product of Gaussians). Far
from the demonstrations the BGMM's epistemic variance grows, so the product follows the stable
expert; near them the confident BGMM dominates.

The expert is the stationary (infinite-horizon) linear-quadratic tracker of ``control/lqt.py``: its
mean is the feedback law ``u = K x + k`` attracting the state to a target, and its covariance is the
inverse curvature of the tracker's Q-function in u, ``(R + BᵀPB)⁻¹`` (scaled by a temperature): the
Gaussian ``∝ exp(−½ uᵀ(R + BᵀPB)u + …)`` whose mode is the optimal action.
"""

from __future__ import annotations

import torch
from torch import nn

from anticipatory.control.lqt import stationary_lqt
from anticipatory.lfd.distributions import Gaussian, GaussianMixture
from anticipatory.lfd.linalg import check_finite, safe_cholesky, sym
from anticipatory.lfd.policies import BGMMPolicy, MixturePolicy

__all__ = ["LQTExpert", "PoEPolicy", "product_of_experts", "check_lqt_tensors"]


def product_of_experts(gmm: GaussianMixture, expert: Gaussian) -> GaussianMixture:
    """``GMM × Gaussian`` renormalised (Section 7.2.2); both with batch ``*B`` → mixture, batch ``*B``."""
    if not isinstance(gmm, GaussianMixture):
        raise TypeError(f"gmm must be a GaussianMixture, got {type(gmm).__name__}")
    if not isinstance(expert, Gaussian):
        raise TypeError(f"expert must be a Gaussian, got {type(expert).__name__}")
    return gmm.product(expert)


def check_lqt_tensors(A: torch.Tensor, B: torch.Tensor, Q: torch.Tensor, R: torch.Tensor,
                      target: torch.Tensor) -> None:
    """Tensors, finite, A (nx, nx) and B (nx, nu): the checks every LQT expert's arguments share."""
    for name, t in (("A", A), ("B", B), ("Q", Q), ("R", R), ("target", target)):
        if not torch.is_tensor(t):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
        check_finite(t, name)
    if A.dim() != 2 or B.dim() != 2 or A.shape[0] != A.shape[1] or B.shape[0] != A.shape[0]:
        raise ValueError(f"A must be (nx, nx) and B (nx, nu), got {tuple(A.shape)}, {tuple(B.shape)}")


class LQTExpert(nn.Module):
    """Probabilistic stationary LQT policy N(u | K x + k, τ (R + BᵀPB)⁻¹) for ``x_{t+1} = A x + B u``.

    Args:
        A: (nx, nx), B: (nx, nu) discrete dynamics.
        Q: (nx, nx) PSD tracking precision, R: (nu, nu) PD control precision.
        target: (nx,) state the tracker attracts to (e.g. the demonstrations' goal).
        temperature: τ > 0 scales the expert covariance (larger τ = weaker expert).
    """

    def __init__(
        self,
        A: torch.Tensor,
        B: torch.Tensor,
        Q: torch.Tensor,
        R: torch.Tensor,
        target: torch.Tensor,
        temperature: float = 1.0,
    ) -> None:
        super().__init__()
        check_lqt_tensors(A, B, Q, R, target)
        if target.shape != (A.shape[0],):
            raise ValueError(f"target must have shape ({A.shape[0]},), got {tuple(target.shape)}")
        if not temperature > 0:
            raise ValueError(f"temperature must be positive, got {temperature!r}")
        res = stationary_lqt(A, B, Q, R, target)
        H = sym(R + B.T @ res.P @ B)  # (nu, nu): curvature of the Q-function in u
        LH = safe_cholesky(H, name="R + BᵀPB")
        eye = torch.eye(B.shape[1], dtype=B.dtype, device=B.device)
        self.register_buffer("K", res.K)
        self.register_buffer("k", res.k)
        self.register_buffer("P", res.P)
        self.register_buffer("cov", temperature * sym(torch.cholesky_solve(eye, LH)))
        self.temperature = float(temperature)

    @property
    def dim_x(self) -> int:
        return int(self.K.shape[1])

    @property
    def dim_u(self) -> int:
        return int(self.K.shape[0])

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Feedback law ``K x + k`` for x (*S, nx) → (*S, nu)."""
        if not torch.is_tensor(x) or x.shape[-1] != self.dim_x:
            raise ValueError(f"x must be a tensor of shape (*S, {self.dim_x})")
        return x @ self.K.T.to(x.dtype) + self.k.to(x.dtype)

    def distribution(self, x: torch.Tensor) -> Gaussian:
        """The expert N(u | K x + k, τ (R + BᵀPB)⁻¹) with batch ``*S``."""
        m = self.mean(x)
        return Gaussian(m, cov=self.cov.to(m.dtype).expand(*m.shape, m.shape[-1]), validate=False)


class PoEPolicy(MixturePolicy):
    """``p(u | x) ∝ p_BGMM(u | x) · p_LQT(u | x)`` (Section 7.2.2), with :class:`BGMMPolicy`'s interface.

    Args:
        policy: the BGMM policy.
        expert: the Gaussian expert over the same state and action (its ``dim_x``/``dim_u`` must match).
    """

    def __init__(self, policy: BGMMPolicy, expert: LQTExpert) -> None:
        super().__init__()
        if not isinstance(policy, BGMMPolicy):
            raise TypeError(f"policy must be a BGMMPolicy, got {type(policy).__name__}")
        if not isinstance(expert, LQTExpert):
            raise TypeError(f"expert must be an LQTExpert, got {type(expert).__name__}")
        if expert.dim_x != policy.dim_x or expert.dim_u != policy.dim_u:
            raise ValueError(
                f"expert acts on (x: {expert.dim_x}, u: {expert.dim_u}) but the policy on "
                f"(x: {policy.dim_x}, u: {policy.dim_u})"
            )
        self.policy = policy
        self.expert = expert
        self.dim_x, self.dim_u = policy.dim_x, policy.dim_u

    def distribution(self, x: torch.Tensor) -> GaussianMixture:
        """The product mixture at states x (*S, dim_x), batch ``*S``."""
        return product_of_experts(self.policy.gmm(x), self.expert.distribution(x))

    gmm = distribution
