"""Closed-form entropies of Gaussian mixtures used by the active-learning criteria.

- :func:`renyi2_entropy`: quadratic Rényi entropy ``H₂(p) = −log ∫ p²`` (Eqs. 7.15–7.16).
- :func:`chernoff_entropy_lower_bound`: a lower bound on the Shannon entropy built from the
  Chernoff-α divergence between components (Eqs. 7.20–7.21; α = ½ is Bhattacharyya).

Both are batched over the mixture's batch shape, differentiable, and computed in log space.
"""

from __future__ import annotations

import math

import torch

from anticipatory.lfd.distributions import Gaussian, GaussianMixture
from anticipatory.lfd.linalg import logdet_chol, mahalanobis_sq, safe_cholesky

__all__ = ["renyi2_entropy", "chernoff_divergence", "chernoff_entropy_lower_bound"]

_LOG_2PI = math.log(2.0 * math.pi)
# Pairwise terms materialise (*B, K, K, D, D); above this many elements the batch is chunked.
_MAX_PAIRWISE_ELEMENTS = 2**24


def _compact(t: torch.Tensor, n_event: int) -> torch.Tensor:
    """Collapse broadcast (stride-0) batch dims of ``t`` to size 1 so that work is not repeated.

    A GMR conditional shares its covariances across query points (they are an ``expand``ed view);
    the pairwise Cholesky factorisations then only need doing once.
    """
    for d in range(t.dim() - n_event):
        if t.stride(d) == 0 and t.shape[d] > 1:
            t = t.narrow(d, 0, 1)
    return t


def _chunked(fn, *tensors_and_event_dims: tuple[torch.Tensor, int], n_pairs: int, d: int) -> torch.Tensor:
    """Apply ``fn`` over chunks of the leading batch dimension to bound the pairwise memory.

    Chunks are views (``expand`` + ``narrow``), so broadcast (stride-0) dimensions stay broadcast
    and :func:`_compact` still avoids repeated factorisations inside each chunk.
    """
    batch = torch.broadcast_shapes(*(t.shape[: t.dim() - e] for t, e in tensors_and_event_dims))
    numel = math.prod(batch) if batch else 1
    per = max(1, n_pairs * d * d)
    if numel * per <= _MAX_PAIRWISE_ELEMENTS or len(batch) == 0:
        return fn(*(t for t, _ in tensors_and_event_dims))
    views = [t.expand(*batch, *t.shape[t.dim() - e :]) for t, e in tensors_and_event_dims]
    row = per * (math.prod(batch[1:]) if len(batch) > 1 else 1)
    step = max(1, _MAX_PAIRWISE_ELEMENTS // row)
    outs = [fn(*(v.narrow(0, s, min(step, batch[0] - s)) for v in views)) for s in range(0, batch[0], step)]
    return torch.cat(outs, 0)


def _renyi2_core(log_w: torch.Tensor, means: torch.Tensor, covs: torch.Tensor) -> torch.Tensor:
    D = means.shape[-1]
    # Pairwise overlap ∫ N_i N_j = N(μ_i | μ_j, Σ_i + Σ_j); (*B, K, K, D, D)
    covs = _compact(covs, 3)
    L = safe_cholesky(covs.unsqueeze(-3) + covs.unsqueeze(-4), name="Σ_i + Σ_j")
    diff = means.unsqueeze(-2) - means.unsqueeze(-3)  # (*B, K, K, D)
    log_overlap = -0.5 * (D * _LOG_2PI + logdet_chol(L) + mahalanobis_sq(L, diff))
    terms = log_w.unsqueeze(-1) + log_w.unsqueeze(-2) + log_overlap  # (*B, K, K)
    return -torch.logsumexp(terms.flatten(-2), -1)


def renyi2_entropy(gmm: GaussianMixture) -> torch.Tensor:
    """Quadratic Rényi entropy of a Gaussian mixture, Eqs. (7.15)–(7.16) → ``(*B,)``.

    ``H₂ = −log Σ_ij π_i π_j e^{Δ_ij}``. The thesis writes ``Δ_ij`` through the product precision
    ``Σ_ij⁻¹ = Σ_i⁻¹ + Σ_j⁻¹``; it equals ``log N(μ_i | μ_j, Σ_i + Σ_j)`` exactly (since
    ``|Σ_i⁻¹ + Σ_j⁻¹| / (|Σ_i⁻¹||Σ_j⁻¹|) = |Σ_i + Σ_j|``), which is what is computed here: one
    Cholesky per pair, no inverses, and a logsumexp over the K² terms for stability.
    """
    if not isinstance(gmm, GaussianMixture):
        raise TypeError(f"gmm must be a GaussianMixture, got {type(gmm).__name__}")
    K, D = gmm.n_components, gmm.dim
    return _chunked(_renyi2_core, (gmm.log_weights, 1), (gmm.means, 2), (gmm.covs, 3), n_pairs=K * K, d=D)


def chernoff_divergence(p: Gaussian, q: Gaussian, alpha: float = 0.5) -> torch.Tensor:
    """Chernoff-α divergence ``C_α(p, q)`` between Gaussians, Eq. (7.21) → ``(*B,)``.

    ``C_α = (1−α)α/2 Δμᵀ((1−α)Σ_p + αΣ_q)⁻¹Δμ + ½ log(|(1−α)Σ_p + αΣ_q| / (|Σ_p|^{1−α}|Σ_q|^α))``;
    α = ½ is the Bhattacharyya distance.
    """
    _check_alpha(alpha)
    return _chernoff_pair(
        p.mean, p.cov, q.mean, q.cov, alpha, logdet_chol(p.scale_tril), logdet_chol(q.scale_tril)
    )


def _check_alpha(alpha: float) -> None:
    if not (0.0 < float(alpha) < 1.0):
        raise ValueError(f"alpha must lie in (0, 1), got {alpha!r}")


def _chernoff_pair(mi, Si, mj, Sj, alpha, logdet_i, logdet_j):
    Lm = safe_cholesky((1.0 - alpha) * Si + alpha * Sj, name="(1-α)Σ_i + αΣ_j")
    quad = mahalanobis_sq(Lm, mi - mj)
    return 0.5 * (1.0 - alpha) * alpha * quad + 0.5 * (
        logdet_chol(Lm) - (1.0 - alpha) * logdet_i - alpha * logdet_j
    )


def _chernoff_core(log_w, means, covs, alpha):
    D = means.shape[-1]
    covs_c = _compact(covs, 3)
    logdet = logdet_chol(safe_cholesky(covs_c, name="component covariance"))  # (*B, K)
    C = _chernoff_pair(
        means.unsqueeze(-2),
        covs_c.unsqueeze(-3),
        means.unsqueeze(-3),
        covs_c.unsqueeze(-4),
        alpha,
        logdet.unsqueeze(-1),
        logdet.unsqueeze(-2),
    )  # (*B, K, K): C[i, j] = C_α(p_i, p_j)
    w = log_w.exp()
    # Eq. (7.20). The thesis's first term reads ½(K log 2π + K + Σ π_i log|Σ_i|); the Gaussian
    # entropy it comes from is ½(D log 2π + D + log|Σ|), so the correct constant uses the
    # dimension D (the bound must equal the Gaussian entropy for K = 1).
    first = 0.5 * (D * _LOG_2PI + D + (w * logdet).sum(-1))
    second = (w * torch.logsumexp(log_w.unsqueeze(-2) - C, -1)).sum(-1)
    return first - second


def chernoff_entropy_lower_bound(gmm: GaussianMixture, alpha: float = 0.5) -> torch.Tensor:
    """Lower bound on the Shannon entropy of a Gaussian mixture, Eqs. (7.20)–(7.21) → ``(*B,)``.

    ``H ≥ ½(D log 2π + D + Σ_i π_i log|Σ_i|) − Σ_i π_i log Σ_j π_j e^{−C_α(p_i, p_j)}``
    (Kolchinsky & Tracey), tight for well-separated or identical components and exact for K = 1.
    """
    if not isinstance(gmm, GaussianMixture):
        raise TypeError(f"gmm must be a GaussianMixture, got {type(gmm).__name__}")
    _check_alpha(alpha)
    K, D = gmm.n_components, gmm.dim
    return _chunked(
        lambda lw, m, S: _chernoff_core(lw, m, S, alpha),
        (gmm.log_weights, 1),
        (gmm.means, 2),
        (gmm.covs, 3),
        n_pairs=K * K,
        d=D,
    )
