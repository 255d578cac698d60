"""One Gaussian algebra for the whole library: Gaussians, Gaussian mixtures, Student-t mixtures.

Every class is immutable (``marginal``/``condition``/``product``/``affine`` return new objects),
batched over leading dimensions, follows the dtype/device of its parameters, and is
differentiable through torch autograd. Conventions (``D`` = event dimension):

- ``Gaussian``: ``mean`` (*B, D), ``cov`` (*B, D, D).
- ``GaussianMixture``: ``log_weights`` (*B, K) and ``components`` a ``Gaussian`` with batch (*B, K).
- ``StudentTMixture``: ``log_weights`` (*B, K), ``loc`` (*B, K, D), ``scale`` (*B, K, D, D), ``df`` (*B, K).

Query points broadcast against the batch: ``log_prob(x)`` with ``x`` (*S, *B, D) returns (*S, *B).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from anticipatory.control.validation import check_finite, check_psd, check_square
from anticipatory.lfd.linalg import (
    cho_solve,
    logdet_chol,
    mahalanobis_sq,
    safe_cholesky,
    sym,
)

__all__ = [
    "Gaussian",
    "GaussianMixture",
    "StudentTMixture",
    "TConditional",
    "as_index",
    "linear_innovation",
    "condition_linear_gaussian",
    "condition_linear_student_t",
]

_LOG_2PI = math.log(2.0 * math.pi)
Index = Sequence[int] | torch.Tensor


def as_index(idx: Index, dim: int, name: str = "idx") -> list[int]:
    """Validate a list of event-dimension indices: ints in ``[0, dim)``, unique, non-empty."""
    if torch.is_tensor(idx):
        if idx.dim() != 1 or idx.dtype in (torch.float16, torch.float32, torch.float64):
            raise TypeError(f"{name} must be a 1-D integer tensor or a sequence of ints")
        idx = idx.tolist()
    if isinstance(idx, (str, bytes)) or not isinstance(idx, Sequence):
        raise TypeError(f"{name} must be a sequence of ints, got {type(idx).__name__}")
    if not all(hasattr(i, "__index__") and not isinstance(i, bool) for i in idx):
        raise TypeError(f"{name} must contain only ints, got {list(idx)!r}")
    out = [i.__index__() for i in idx]
    if not out:
        raise ValueError(f"{name} must not be empty")
    if len(set(out)) != len(out):
        raise ValueError(f"{name} has repeated indices: {out}")
    bad = [i for i in out if not 0 <= i < dim]
    if bad:
        raise ValueError(f"{name} indices {bad} out of range for dimension {dim}")
    return out


def _complement(idx: list[int], dim: int, name: str) -> list[int]:
    rest = [i for i in range(dim) if i not in set(idx)]
    if not rest:
        raise ValueError(f"{name} covers every dimension: nothing left to condition")
    return rest


def _sub(A: torch.Tensor, rows: list[int], cols: list[int]) -> torch.Tensor:
    """A[..., rows, :][..., :, cols] for A (*B, D, D)."""
    return A[..., rows, :][..., :, cols]


@dataclass(frozen=True)
class _BlockCondition:
    """Conditioning of a (scale or covariance) matrix partitioned into inputs ``i`` and outputs ``o``."""

    chol_in: torch.Tensor  # (*B, Di, Di) Cholesky of S_ii
    diff: torch.Tensor  # (*S, *B, Di) x_in − m_i
    loc: torch.Tensor  # (*S, *B, Do) m_o + S_oi S_ii⁻¹ (x_in − m_i)
    schur: torch.Tensor  # (*B, Do, Do) S_oo − S_oi S_ii⁻¹ S_io


def _block_condition(
    loc: torch.Tensor, S: torch.Tensor, idx_in: Index, x_in: torch.Tensor, name: str
) -> tuple[list[int], list[int], _BlockCondition]:
    """Validate ``idx_in``/``x_in`` and compute the shared pieces of Gaussian and t conditioning.

    ``loc`` (*B, D), ``S`` (*B, D, D), ``x_in`` (*S, *B, Di) broadcasting against ``*B``.
    """
    D = loc.shape[-1]
    i = as_index(idx_in, D, "idx_in")
    o = _complement(i, D, "idx_in")
    if not torch.is_tensor(x_in) or x_in.shape[-1:] != (len(i),):
        raise ValueError(f"x_in must have shape (..., {len(i)}), got {getattr(x_in, 'shape', None)}")
    check_finite(x_in, "x_in")
    Lii = safe_cholesky(_sub(S, i, i), name=f"{name}[idx_in, idx_in]")
    Soi = _sub(S, o, i)
    gain_t = cho_solve(Lii, Soi.transpose(-1, -2))  # (*B, Di, Do) = S_ii⁻¹ S_io
    diff = x_in - loc[..., i]
    loc_o = loc[..., o] + (gain_t.transpose(-1, -2) @ diff.unsqueeze(-1)).squeeze(-1)
    schur = sym(_sub(S, o, o) - Soi @ gain_t)
    return i, o, _BlockCondition(Lii, diff, loc_o, schur)


class Gaussian:
    """Multivariate normal ``N(mean, cov)``, batched and immutable.

    Args:
        mean: ``(*B, D)``.
        cov: ``(*B, D, D)`` symmetric positive (semi-)definite; or
        scale_tril: ``(*B, D, D)`` lower Cholesky factor with positive diagonal.
        validate: check shapes, finiteness and positive semi-definiteness (default ``True``).

    Exactly one of ``cov`` and ``scale_tril`` is given. Batch dimensions of ``mean`` and the
    matrix broadcast. A singular (PSD) covariance is accepted — e.g. a ProMP's trajectory
    distribution ``Φ Σ_w Φᵀ`` — and is factorised with a small jitter where a density is needed
    (so ``log_prob`` of a singular covariance is that of the jittered one). With ``validate``,
    ``ValueError`` for ``D = 0``, a covariance that is zero (a point mass: no density, its jittered
    ``log_prob`` would be meaningless), not symmetric or not PSD, and a ``scale_tril`` with
    non-zeros above the diagonal (they would be dropped silently).
    """

    def __init__(
        self,
        mean: torch.Tensor,
        cov: torch.Tensor | None = None,
        scale_tril: torch.Tensor | None = None,
        *,
        validate: bool = True,
    ) -> None:
        if (cov is None) == (scale_tril is None):
            raise ValueError("Gaussian needs exactly one of cov= or scale_tril=")
        mat = cov if cov is not None else scale_tril
        mname = "cov" if cov is not None else "scale_tril"
        if validate:
            if not torch.is_tensor(mean):
                raise TypeError(f"mean must be a torch.Tensor, got {type(mean).__name__}")
            if not torch.is_tensor(mat):
                raise TypeError(f"{mname} must be a torch.Tensor, got {type(mat).__name__}")
            if mean.dim() < 1 or mean.shape[-1] < 1:
                raise ValueError(f"mean must have shape (*B, D) with D >= 1, got {tuple(mean.shape)}")
            check_square(mat, mname)
            if mat.shape[-1] != mean.shape[-1]:
                raise ValueError(
                    f"{mname} has shape {tuple(mat.shape)} but mean has D = {mean.shape[-1]}: "
                    f"expected (*B, {mean.shape[-1]}, {mean.shape[-1]})"
                )
            if mean.dtype != mat.dtype:
                raise TypeError(f"mean ({mean.dtype}) and {mname} ({mat.dtype}) must share a dtype")
            check_finite(mean, "mean")
            check_finite(mat, mname)
            try:
                torch.broadcast_shapes(mean.shape[:-1], mat.shape[:-2])
            except RuntimeError:
                raise ValueError(
                    f"mean batch shape {tuple(mean.shape[:-1])} and {mname} batch shape {tuple(mat.shape[:-2])} "
                    "do not broadcast"
                ) from None
        batch = torch.broadcast_shapes(mean.shape[:-1], mat.shape[:-2])
        D = mean.shape[-1]
        self._mean = mean.expand(*batch, D)
        self._cov: torch.Tensor | None = None
        self._L: torch.Tensor | None = None
        if cov is not None:
            cov = cov.expand(*batch, D, D)
            if validate:
                check_psd("cov", cov, sym_rtol=1e3 * torch.finfo(cov.dtype).eps)
                zero = cov.detach().abs().amax(dim=(-2, -1)) == 0
                if bool(zero.any()):
                    raise ValueError("cov is zero (a point mass has no density; give a positive variance "
                                     "in at least one direction)")  # fmt: skip
            self._cov = cov
        else:
            L = scale_tril.expand(*batch, D, D)
            if validate:
                diag = L.diagonal(dim1=-2, dim2=-1)
                if not bool((diag > 0).all()):
                    raise ValueError("scale_tril must have a strictly positive diagonal")
                if bool((torch.triu(L.detach(), diagonal=1) != 0).any()):
                    raise ValueError("scale_tril must be lower triangular (its upper triangle holds non-zeros, "
                                     "which would be ignored)")  # fmt: skip
            self._L = L

    # ------------------------------------------------------------------ properties
    @property
    def mean(self) -> torch.Tensor:
        """``(*B, D)``."""
        return self._mean

    @property
    def cov(self) -> torch.Tensor:
        """``(*B, D, D)``."""
        if self._cov is None:
            self._cov = self._L @ self._L.transpose(-1, -2)
        return self._cov

    @property
    def scale_tril(self) -> torch.Tensor:
        """Lower Cholesky factor ``(*B, D, D)`` (jittered if the covariance is singular)."""
        if self._L is None:
            self._L = safe_cholesky(self._cov, name="cov")
        return self._L

    @property
    def precision(self) -> torch.Tensor:
        """``cov⁻¹`` ``(*B, D, D)``, from the Cholesky factor."""
        L = self.scale_tril
        eye = torch.eye(self.dim, dtype=L.dtype, device=L.device).expand_as(L)
        return cho_solve(L, eye)

    @property
    def dim(self) -> int:
        return self._mean.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        return self._mean.shape[:-1]

    @property
    def dtype(self) -> torch.dtype:
        return self._mean.dtype

    @property
    def device(self) -> torch.device:
        return self._mean.device

    def __repr__(self) -> str:
        return f"Gaussian(dim={self.dim}, batch_shape={tuple(self.batch_shape)}, dtype={self.dtype})"

    # ------------------------------------------------------------------ densities
    def _check_x(self, x: torch.Tensor, name: str = "x") -> None:
        if not torch.is_tensor(x):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.dim() < 1 or x.shape[-1] != self.dim:
            raise ValueError(f"{name} must have shape (..., {self.dim}), got {tuple(x.shape)}")
        check_finite(x, name)

    def _check_batch(self, shape: torch.Size, name: str) -> None:
        try:
            torch.broadcast_shapes(shape, self.batch_shape)
        except RuntimeError:
            raise ValueError(f"{name} batch shape {tuple(shape)} does not broadcast with the batch shape "
                             f"{tuple(self.batch_shape)}") from None

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """Log density at ``x`` (*S, *B, D) → (*S, *B)."""
        self._check_x(x)
        if x.dtype != self.dtype:
            raise TypeError(f"x ({x.dtype}) must have the Gaussian's dtype {self.dtype}")
        self._check_batch(x.shape[:-1], "x")
        diff = x - self._mean
        L = self.scale_tril
        m = mahalanobis_sq(L, diff)
        return -0.5 * (self.dim * _LOG_2PI + logdet_chol(L) + m)

    def entropy(self) -> torch.Tensor:
        """Differential entropy ``½(D(1 + log 2π) + log|Σ|)`` → (*B,)."""
        return 0.5 * (self.dim * (1.0 + _LOG_2PI) + logdet_chol(self.scale_tril))

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` samples → (n, *B, D)."""
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int, got {n!r}")
        eps = torch.randn(
            (n, *self.batch_shape, self.dim), generator=generator, dtype=self.dtype, device=self.device
        )
        return self._mean + (self.scale_tril @ eps.unsqueeze(-1)).squeeze(-1)

    # ------------------------------------------------------------------ algebra
    def marginal(self, idx: Index) -> Gaussian:
        """Marginal over the event dims ``idx`` (in that order)."""
        i = as_index(idx, self.dim)
        return Gaussian(self._mean[..., i], cov=_sub(self.cov, i, i), validate=False)

    def condition(self, idx_in: Index, x_in: torch.Tensor) -> Gaussian:
        """Conditional over the remaining dims (ascending) given ``x[idx_in] = x_in``.

        ``x_in`` (*S, *B, D_in) broadcasts with the batch; the result has batch (*S, *B).
        Mean ``μ_o + Σ_oi Σ_ii⁻¹ (x_in − μ_i)``, covariance ``Σ_oo − Σ_oi Σ_ii⁻¹ Σ_io``.
        """
        _, _, c = _block_condition(self._mean, self.cov, idx_in, x_in, "cov")
        return Gaussian(c.loc, cov=c.schur, validate=False)

    def product(self, other: Gaussian) -> Gaussian:
        """Normalised product of experts ``N(μ₁, Σ₁)·N(μ₂, Σ₂) ∝ N(μ, Σ)``.

        Precision-weighted: ``Σ⁻¹ = Σ₁⁻¹ + Σ₂⁻¹``, ``Σ⁻¹μ = Σ₁⁻¹μ₁ + Σ₂⁻¹μ₂``. Computed in the
        equivalent gain form ``μ = μ₁ + Σ₁(Σ₁+Σ₂)⁻¹(μ₂−μ₁)``, ``Σ = Σ₁ − Σ₁(Σ₁+Σ₂)⁻¹Σ₁`` so that
        one Cholesky of ``Σ₁+Σ₂`` suffices and near-singular experts stay stable.
        """
        if not isinstance(other, Gaussian):
            raise TypeError(f"other must be a Gaussian, got {type(other).__name__}")
        if other.dim != self.dim:
            raise ValueError(f"other has dimension {other.dim}, expected {self.dim}")
        if other.dtype != self.dtype:
            raise TypeError(f"other ({other.dtype}) must have this Gaussian's dtype {self.dtype}")
        self._check_batch(other.batch_shape, "other")
        S1, S2 = self.cov, other.cov
        L = safe_cholesky(S1 + S2, name="cov + other.cov")
        G = cho_solve(L, S1).transpose(-1, -2)  # Σ₁ (Σ₁+Σ₂)⁻¹ (Σ's symmetric)
        mean = self._mean + (G @ (other.mean - self._mean).unsqueeze(-1)).squeeze(-1)
        cov = sym(S1 - G @ S1)
        return Gaussian(mean, cov=cov, validate=False)

    def log_product_normaliser(self, other: Gaussian) -> torch.Tensor:
        """``log ∫ N(x|μ₁,Σ₁) N(x|μ₂,Σ₂) dx = log N(μ₁ | μ₂, Σ₁+Σ₂)`` → (*B,)."""
        if not isinstance(other, Gaussian) or other.dim != self.dim:
            raise ValueError("other must be a Gaussian of the same dimension")
        L = safe_cholesky(self.cov + other.cov, name="cov + other.cov")
        m = mahalanobis_sq(L, self._mean - other.mean)
        return -0.5 * (self.dim * _LOG_2PI + logdet_chol(L) + m)

    def affine(self, A: torch.Tensor, b: torch.Tensor | None = None) -> Gaussian:
        """Distribution of ``A x + b``: ``N(A μ + b, A Σ Aᵀ)``; A (*B, E, D), b (*B, E)."""
        if not torch.is_tensor(A) or A.dim() < 2 or A.shape[-1] != self.dim:
            raise ValueError(f"A must have shape (*B, E, {self.dim}), got {getattr(A, 'shape', None)}")
        check_finite(A, "A")
        mean = (A @ self._mean.unsqueeze(-1)).squeeze(-1)
        if b is not None:
            if not torch.is_tensor(b) or b.shape[-1] != A.shape[-2]:
                raise ValueError(f"b must have shape (*B, {A.shape[-2]}), got {getattr(b, 'shape', None)}")
            check_finite(b, "b")
            mean = mean + b
        cov = sym(A @ self.cov @ A.transpose(-1, -2))
        return Gaussian(mean, cov=cov, validate=False)

    # ------------------------------------------------------------------ batch utilities
    def expand(self, batch_shape: Sequence[int]) -> Gaussian:
        """View with batch shape ``batch_shape`` (broadcast)."""
        bs = tuple(batch_shape)
        return Gaussian(
            self._mean.expand(*bs, self.dim), cov=self.cov.expand(*bs, self.dim, self.dim), validate=False
        )

    def unsqueeze(self, dim: int) -> Gaussian:
        """Insert a batch dimension of size 1 at batch position ``dim`` (negative counts from the end)."""
        nb = len(self.batch_shape)
        d = dim if dim >= 0 else nb + 1 + dim
        if not 0 <= d <= nb:
            raise ValueError(f"dim {dim} out of range for batch_shape {tuple(self.batch_shape)}")
        return Gaussian(self._mean.unsqueeze(d), cov=self.cov.unsqueeze(d), validate=False)

    def __getitem__(self, idx) -> Gaussian:
        """Index the batch dimensions (never the event dimension)."""
        idx = idx if isinstance(idx, tuple) else (idx,)
        if any(i is Ellipsis for i in idx):
            raise IndexError("Ellipsis is not supported when indexing a Gaussian's batch")
        return Gaussian(
            self._mean[idx + (slice(None),)], cov=self.cov[idx + (slice(None), slice(None))], validate=False
        )

    def to(self, *args, **kwargs) -> Gaussian:
        """``Tensor.to`` applied to every parameter."""
        return Gaussian(self._mean.to(*args, **kwargs), cov=self.cov.to(*args, **kwargs), validate=False)


def _check_log_weights(log_weights: torch.Tensor, K: int | None = None) -> torch.Tensor:
    if not torch.is_tensor(log_weights) or log_weights.dim() < 1:
        raise ValueError("log_weights must be a tensor of shape (*B, K)")
    if K is not None and log_weights.shape[-1] != K:
        raise ValueError(f"log_weights has K = {log_weights.shape[-1]} but the components have K = {K}")
    if bool(torch.isnan(log_weights).any()) or bool((log_weights == math.inf).any()):
        raise ValueError("log_weights contains NaN or +inf")
    if bool(torch.isinf(log_weights).all(-1).any()):
        raise ValueError("log_weights: every weight of a mixture is zero")
    return log_weights - torch.logsumexp(log_weights, -1, keepdim=True)


def _weights_to_log(weights: torch.Tensor) -> torch.Tensor:
    if not torch.is_tensor(weights):
        raise TypeError("weights must be a torch.Tensor")
    check_finite(weights, "weights")
    if bool((weights < 0).any()):
        raise ValueError("weights must be non-negative")
    return torch.log(weights)


def _sample_categorical(log_weights: torch.Tensor, n: int, generator: torch.Generator | None) -> torch.Tensor:
    """Component indices (n, *B) drawn from ``softmax(log_weights)`` (*B, K)."""
    batch = log_weights.shape[:-1]
    probs = torch.softmax(log_weights.detach(), -1).reshape(-1, log_weights.shape[-1])
    idx = torch.multinomial(probs, n, replacement=True, generator=generator)  # (prod B, n)
    return idx.T.reshape(n, *batch)


def _gather_component(t: torch.Tensor, idx: torch.Tensor, n_event: int) -> torch.Tensor:
    """Pick component ``idx`` (n, *B) of ``t`` (*B, K, *E) → (n, *B, *E); ``n_event`` = len(E)."""
    n = idx.shape[0]
    tb = t.expand(n, *t.shape)
    index = idx.reshape(*idx.shape, 1, *([1] * n_event)).expand(*idx.shape, 1, *t.shape[t.dim() - n_event :])
    return torch.gather(tb, idx.dim(), index).squeeze(idx.dim())


class GaussianMixture:
    """Mixture ``Σ_k π_k N(μ_k, Σ_k)``, batched and immutable.

    Args:
        log_weights: ``(*B, K)`` (normalised internally; ``-inf`` allowed for empty components).
        components: a :class:`Gaussian` with batch shape ``(*B, K)``.
    """

    def __init__(self, log_weights: torch.Tensor, components: Gaussian) -> None:
        if not isinstance(components, Gaussian):
            raise TypeError(f"components must be a Gaussian, got {type(components).__name__}")
        if len(components.batch_shape) < 1:
            raise ValueError("components must have a batch shape (*B, K)")
        lw = _check_log_weights(log_weights, components.batch_shape[-1])
        batch = torch.broadcast_shapes(lw.shape[:-1], components.batch_shape[:-1])
        K = components.batch_shape[-1]
        self._log_weights = lw.expand(*batch, K)
        self._components = (
            components if components.batch_shape == (*batch, K) else components.expand((*batch, K))
        )

    @classmethod
    def from_params(
        cls,
        means: torch.Tensor,
        covs: torch.Tensor,
        weights: torch.Tensor | None = None,
        log_weights: torch.Tensor | None = None,
    ) -> GaussianMixture:
        """Build from ``means`` (*B, K, D), ``covs`` (*B, K, D, D) and (log-)weights (*B, K).

        Uniform weights when neither is given.
        """
        if weights is not None and log_weights is not None:
            raise ValueError("give weights= or log_weights=, not both")
        if not torch.is_tensor(means) or means.dim() < 2:
            raise ValueError(f"means must have shape (*B, K, D), got {getattr(means, 'shape', None)}")
        if log_weights is None:
            log_weights = (
                _weights_to_log(weights) if weights is not None else means.new_zeros(means.shape[:-1])
            )
        return cls(log_weights, Gaussian(means, cov=covs))

    @property
    def log_weights(self) -> torch.Tensor:
        """Normalised ``(*B, K)``."""
        return self._log_weights

    @property
    def weights(self) -> torch.Tensor:
        return self._log_weights.exp()

    @property
    def components(self) -> Gaussian:
        return self._components

    @property
    def n_components(self) -> int:
        return self._log_weights.shape[-1]

    @property
    def dim(self) -> int:
        return self._components.dim

    @property
    def batch_shape(self) -> torch.Size:
        return self._log_weights.shape[:-1]

    @property
    def means(self) -> torch.Tensor:
        """Component means ``(*B, K, D)``."""
        return self._components.mean

    @property
    def covs(self) -> torch.Tensor:
        """Component covariances ``(*B, K, D, D)``."""
        return self._components.cov

    def __repr__(self) -> str:
        return (
            f"GaussianMixture(K={self.n_components}, dim={self.dim}, "
            f"batch_shape={tuple(self.batch_shape)}, dtype={self._log_weights.dtype})"
        )

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """Log density at ``x`` (*S, *B, D) → (*S, *B)."""
        self._components._check_x(x)
        return torch.logsumexp(self._components.log_prob(x.unsqueeze(-2)) + self._log_weights, -1)

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` samples → (n, *B, D): a component per sample, then its Gaussian."""
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int, got {n!r}")
        k = _sample_categorical(self._log_weights, n, generator)
        mean = _gather_component(self.means, k, 1)
        L = _gather_component(self._components.scale_tril, k, 2)
        eps = torch.randn(mean.shape, generator=generator, dtype=mean.dtype, device=mean.device)
        return mean + (L @ eps.unsqueeze(-1)).squeeze(-1)

    def marginal(self, idx: Index) -> GaussianMixture:
        """Mixture of the component marginals over ``idx`` (same weights)."""
        return GaussianMixture(self._log_weights, self._components.marginal(idx))

    def responsibilities(self, idx_in: Index, x_in: torch.Tensor) -> torch.Tensor:
        """Log posterior component weights given ``x[idx_in] = x_in`` (*S, *B, D_in) → (*S, *B, K)."""
        marg = self._components.marginal(idx_in)
        lp = marg.log_prob(x_in.unsqueeze(-2)) + self._log_weights
        return lp - torch.logsumexp(lp, -1, keepdim=True)

    def condition(self, idx_in: Index, x_in: torch.Tensor) -> GaussianMixture:
        """Gaussian mixture regression ``p(x_out | x_in)``: responsibilities from the input marginal,
        per-component Gaussian conditionals. ``x_in`` (*S, *B, D_in) → mixture with batch (*S, *B)."""
        i = as_index(idx_in, self.dim, "idx_in")
        if not torch.is_tensor(x_in) or x_in.shape[-1:] != (len(i),):
            raise ValueError(f"x_in must have shape (..., {len(i)}), got {getattr(x_in, 'shape', None)}")
        check_finite(x_in, "x_in")
        log_resp = self.responsibilities(i, x_in)
        comps = self._components.condition(i, x_in.unsqueeze(-2))
        return GaussianMixture(log_resp, comps)

    def product(self, other: Gaussian) -> GaussianMixture:
        """``(Σ_k π_k N_k) · N(μ, Σ)`` normalised: a mixture with weights ∝ ``π_k N(μ_k | μ, Σ_k + Σ)``
        and components ``N_k · N`` (product of experts, Section 7.2.2). ``other`` has batch (*B)."""
        if not isinstance(other, Gaussian):
            raise TypeError(f"other must be a Gaussian, got {type(other).__name__}")
        if other.dim != self.dim:
            raise ValueError(f"other has dimension {other.dim}, expected {self.dim}")
        o = other.unsqueeze(-1)  # (*B, 1)
        lw = self._log_weights + self._components.log_product_normaliser(o)
        return GaussianMixture(lw, self._components.product(o))

    @property
    def mean(self) -> torch.Tensor:
        """Mixture mean ``Σ_k π_k μ_k`` (*B, D)."""
        return (self.weights.unsqueeze(-1) * self.means).sum(-2)

    @property
    def cov(self) -> torch.Tensor:
        """Mixture covariance ``Σ_k π_k (Σ_k + (μ_k − μ)(μ_k − μ)ᵀ)`` (*B, D, D)."""
        w = self.weights
        d = self.means - self.mean.unsqueeze(-2)
        outer = d.unsqueeze(-1) * d.unsqueeze(-2)
        return sym((w[..., None, None] * (self.covs + outer)).sum(-3))

    def moment_match(self) -> Gaussian:
        """The Gaussian with the mixture's mean and covariance."""
        return Gaussian(self.mean, cov=self.cov, validate=False)

    def __getitem__(self, idx) -> GaussianMixture:
        """Index the batch dimensions."""
        idx = idx if isinstance(idx, tuple) else (idx,)
        return GaussianMixture(
            self._log_weights[idx + (slice(None),)], self._components[idx + (slice(None),)]
        )

    def to(self, *args, **kwargs) -> GaussianMixture:
        return GaussianMixture(self._log_weights.to(*args, **kwargs), self._components.to(*args, **kwargs))


@dataclass(frozen=True)
class TConditional:
    """Per-component pieces of a Student-t mixture conditional ``p(x_out | x_in)`` (Eqs. 7.6–7.11).

    Attributes:
        log_weights: ``(*B, K)`` normalised responsibilities of the input marginals (7.7).
        loc: ``(*B, K, D_out)`` conditional means (7.9).
        schur: ``(*B, K, D_out, D_out)`` Schur complement ``L^oo − L^oi L^ii⁻¹ L^io`` (7.10).
        delta2: ``(*B, K)`` squared Mahalanobis distance of ``x_in`` in the input scale.
        df: ``(*B, K)`` input degrees of freedom ν (the joint's).
        d_in: number of input dimensions ``D_in``.
    """

    log_weights: torch.Tensor
    loc: torch.Tensor
    schur: torch.Tensor
    delta2: torch.Tensor
    df: torch.Tensor
    d_in: int

    @property
    def df_out(self) -> torch.Tensor:
        """Conditional degrees of freedom ``ν + D_in`` (Eq. 7.8) ``(*B, K)``."""
        return self.df + self.d_in

    def scale(self) -> torch.Tensor:
        """Conditional scale ``(ν + δ²)/(ν + D_in) · S`` (Eq. 7.11) ``(*B, K, D_out, D_out)``."""
        return ((self.df + self.delta2) / self.df_out)[..., None, None] * self.schur

    def aleatoric_scale(self) -> torch.Tensor:
        """``ν/(ν + D_in) · S``: the part of (7.11) independent of ``x_in`` (Eq. 7.13, corrected reading)."""
        return (self.df / self.df_out)[..., None, None] * self.schur

    def epistemic_scale(self) -> torch.Tensor:
        """``δ²(x_in)/(ν + D_in) · S``: the part growing with distance from the data (Eq. 7.14)."""
        return (self.delta2 / self.df_out)[..., None, None] * self.schur

    def to_distribution(self) -> StudentTMixture:
        """The conditional as a :class:`StudentTMixture` (Eq. 7.6)."""
        return StudentTMixture(self.log_weights, self.loc, self.df_out, scale=self.scale(), validate=False)


def _t_log_prob(x: torch.Tensor, loc: torch.Tensor, L: torch.Tensor, df: torch.Tensor) -> torch.Tensor:
    """Multivariate-t log density; x (*S, *B, D) vs loc (*B, D), scale_tril (*B, D, D), df (*B,)."""
    D = loc.shape[-1]
    m = mahalanobis_sq(L, x - loc)
    return (
        torch.lgamma(0.5 * (df + D))
        - torch.lgamma(0.5 * df)
        - 0.5 * D * torch.log(df * math.pi)
        - 0.5 * logdet_chol(L)
        - 0.5 * (df + D) * torch.log1p(m / df)
    )


class StudentTMixture:
    """Mixture of multivariate Student-t distributions ``Σ_k π_k t(x | μ_k, L_k, ν_k)``.

    ``L_k`` is the *scale* matrix (covariance-like; the covariance is ``ν/(ν−2) L_k``), as the
    thesis's ``L_k`` in Eqs. (7.1)–(7.11).

    Args:
        log_weights: ``(*B, K)``.
        loc: ``(*B, K, D)``.
        df: ``(*B, K)`` degrees of freedom, positive.
        scale: ``(*B, K, D, D)`` symmetric positive definite; or
        scale_tril: its lower Cholesky factor.
    """

    def __init__(
        self,
        log_weights: torch.Tensor,
        loc: torch.Tensor,
        df: torch.Tensor,
        scale: torch.Tensor | None = None,
        scale_tril: torch.Tensor | None = None,
        *,
        validate: bool = True,
    ) -> None:
        if (scale is None) == (scale_tril is None):
            raise ValueError("StudentTMixture needs exactly one of scale= or scale_tril=")
        if not torch.is_tensor(loc) or loc.dim() < 2:
            raise ValueError(f"loc must have shape (*B, K, D), got {getattr(loc, 'shape', None)}")
        if not torch.is_tensor(df):
            df = torch.as_tensor(df, dtype=loc.dtype, device=loc.device)
        if validate:
            check_finite(loc, "loc")
            check_finite(df, "df")
            if bool((df <= 0).any()):
                raise ValueError("df must be positive")
        K, D = loc.shape[-2:]
        self._log_weights = _check_log_weights(log_weights, K)
        mat = scale if scale is not None else scale_tril
        if validate:
            check_square(mat, "scale" if scale is not None else "scale_tril")
            if mat.shape[-1] != D:
                raise ValueError(f"scale has shape {tuple(mat.shape)}, expected (*B, {K}, {D}, {D})")
        self._dist = Gaussian(loc, cov=scale, scale_tril=scale_tril, validate=validate)
        batch = torch.broadcast_shapes(self._log_weights.shape, self._dist.batch_shape, df.shape)
        self._log_weights = self._log_weights.expand(batch)
        self._df = df.expand(batch)
        if self._dist.batch_shape != batch:
            self._dist = self._dist.expand(batch)

    @property
    def log_weights(self) -> torch.Tensor:
        return self._log_weights

    @property
    def weights(self) -> torch.Tensor:
        return self._log_weights.exp()

    @property
    def loc(self) -> torch.Tensor:
        """``(*B, K, D)``."""
        return self._dist.mean

    @property
    def scale(self) -> torch.Tensor:
        """``(*B, K, D, D)``."""
        return self._dist.cov

    @property
    def scale_tril(self) -> torch.Tensor:
        return self._dist.scale_tril

    @property
    def df(self) -> torch.Tensor:
        """``(*B, K)``."""
        return self._df

    @property
    def dim(self) -> int:
        return self._dist.dim

    @property
    def n_components(self) -> int:
        return self._log_weights.shape[-1]

    @property
    def batch_shape(self) -> torch.Size:
        return self._log_weights.shape[:-1]

    @property
    def mean(self) -> torch.Tensor:
        """Mixture mean ``Σ_k π_k μ_k`` (*B, D) (each t's mean is its location; needs ν > 1)."""
        return (self.weights.unsqueeze(-1) * self.loc).sum(-2)

    def __repr__(self) -> str:
        return (
            f"StudentTMixture(K={self.n_components}, dim={self.dim}, batch_shape={tuple(self.batch_shape)})"
        )

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """Log density at ``x`` (*S, *B, D) → (*S, *B)."""
        self._dist._check_x(x)
        lp = _t_log_prob(x.unsqueeze(-2), self.loc, self.scale_tril, self._df)
        return torch.logsumexp(lp + self._log_weights, -1)

    def sample(self, n: int, generator: torch.Generator | None = None) -> torch.Tensor:
        """``n`` samples → (n, *B, D): a component k ~ π, then ``μ_k + L_k ε / sqrt(g/ν_k)`` with
        ε ~ N(0, I) and g ~ χ²_ν (a scale mixture of Gaussians). Not differentiable in ``df``."""
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive int, got {n!r}")
        k = _sample_categorical(self._log_weights, n, generator)
        loc = _gather_component(self.loc, k, 1)
        L = _gather_component(self.scale_tril, k, 2)
        nu = _gather_component(self._df.unsqueeze(-1), k, 1).squeeze(-1)  # (n, *B)
        eps = torch.randn(loc.shape, generator=generator, dtype=loc.dtype, device=loc.device)
        # χ²_ν = 2·Gamma(ν/2, 1); torch's public Gamma sampler takes no generator, this one does.
        chi2 = 2.0 * torch._standard_gamma((0.5 * nu.detach()).contiguous(), generator=generator)
        return loc + (L @ eps.unsqueeze(-1)).squeeze(-1) / torch.sqrt(chi2 / nu).unsqueeze(-1)

    def marginal(self, idx: Index) -> StudentTMixture:
        """Marginal over ``idx``: same weights and dof, sub-vector loc and sub-block scale."""
        m = self._dist.marginal(idx)
        return StudentTMixture(self._log_weights, m.mean, self._df, scale=m.cov, validate=False)

    def conditional_parts(self, idx_in: Index, x_in: torch.Tensor) -> TConditional:
        """Pieces of ``p(x_out | x_in)`` (Eqs. 7.7–7.11); ``x_in`` (*S, *B, D_in), outputs batch (*S, *B).

        The thesis reuses ``L`` loosely in (7.9)–(7.11); this is the multivariate-t conditional
        with the scale-matrix Schur complement ``S = L^oo − L^oi (L^ii)⁻¹ L^io``.
        """
        if not torch.is_tensor(x_in):
            raise ValueError(f"x_in must be a tensor of shape (..., D_in), got {type(x_in).__name__}")
        xk = x_in.unsqueeze(-2)  # (*S, *B, 1, Di) against components (*B, K)
        i, o, c = _block_condition(self.loc, self.scale, idx_in, xk, "scale")
        delta2 = mahalanobis_sq(c.chol_in, c.diff)  # (*S, *B, K)
        # Eq. (7.7): responsibilities of the input marginals t(x_in | m^i, L^ii, ν).
        lp = _t_log_prob(xk, self.loc[..., i], c.chol_in, self._df) + self._log_weights
        log_w = lp - torch.logsumexp(lp, -1, keepdim=True)
        loc, schur = c.loc, c.schur  # Eqs. (7.9), (7.10)
        batch = delta2.shape
        return TConditional(
            log_weights=log_w,
            loc=loc,
            schur=schur.expand(*batch, len(o), len(o)),
            delta2=delta2,
            df=self._df.expand(batch),
            d_in=len(i),
        )

    def condition(self, idx_in: Index, x_in: torch.Tensor) -> StudentTMixture:
        """``p(x_out | x_in)`` as a Student-t mixture (Eqs. 7.6–7.11): dof ``ν + D_in``, scale
        ``(ν + δ²)/(ν + D_in) · S``."""
        return self.conditional_parts(idx_in, x_in).to_distribution()

    def to_gaussian_mixture(self) -> GaussianMixture:
        """Moment-matched Gaussian mixture: same weights and means, covariance ``ν/(ν−2) · L``
        (Section 7.3.2). Requires ``ν > 2`` (otherwise the covariance is infinite)."""
        if bool((self._df <= 2).any()):
            raise ValueError("to_gaussian_mixture needs df > 2 (the t covariance is infinite otherwise)")
        c = (self._df / (self._df - 2.0))[..., None, None]
        return GaussianMixture(self._log_weights, Gaussian(self.loc, cov=c * self.scale, validate=False))

    def __getitem__(self, idx) -> StudentTMixture:
        idx = idx if isinstance(idx, tuple) else (idx,)
        s = idx + (slice(None),)
        return StudentTMixture(
            self._log_weights[s], self.loc[s], self._df[s], scale=self.scale[s], validate=False
        )

    def to(self, *args, **kwargs) -> StudentTMixture:
        return StudentTMixture(
            self._log_weights.to(*args, **kwargs),
            self.loc.to(*args, **kwargs),
            self._df.to(*args, **kwargs),
            scale=self.scale.to(*args, **kwargs),
            validate=False,
        )


# ---------------------------------------------------------------------------------------------
# Linear-Gaussian observation updates of a mixture (via-points, the controller's p(w | y))
# ---------------------------------------------------------------------------------------------
def linear_innovation(
    means: torch.Tensor, covs: torch.Tensor, H: torch.Tensor, y: torch.Tensor, R: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Shared part of the mixture updates for an observation ``y = H z + e``, ``e ~ N(0, R)``.

    Shapes: means (*B, K, Dz), covs (*B, K, Dz, Dz), H (*B, Dy, Dz), y (*B, Dy), R (*B, Dy, Dy),
    all broadcasting over ``*B``. Returns ``L_S`` (chol of ``S = H Σ Hᵀ + R``, (*B, K, Dy, Dy)),
    ``HS = H Σ`` (*B, K, Dy, Dz), the innovation ``y − H μ`` (*B, K, Dy) and
    ``S⁻¹ H Σ`` (*B, K, Dy, Dz).
    """
    Hk = H.unsqueeze(-3)  # (*B, 1, Dy, Dz)
    HS = Hk @ covs  # (*B, K, Dy, Dz)
    S = HS @ Hk.transpose(-1, -2) + R.unsqueeze(-3)  # (*B, K, Dy, Dy)
    L = safe_cholesky(S, name="H Σ Hᵀ + R (observation covariance)")
    innov = y.unsqueeze(-2) - (Hk @ means.unsqueeze(-1)).squeeze(-1)  # (*B, K, Dy)
    gain_t = cho_solve(L, HS)  # (*B, K, Dy, Dz) = S⁻¹ H Σ
    return L, HS, innov, gain_t


def condition_linear_gaussian(
    log_weights: torch.Tensor,
    means: torch.Tensor,
    covs: torch.Tensor,
    H: torch.Tensor,
    y: torch.Tensor,
    R: torch.Tensor,
    *,
    return_gain: bool = False,
) -> tuple[torch.Tensor, ...]:
    """Posterior of a Gaussian mixture over ``z`` after observing ``y = H z + e``, ``e ~ N(0, R)``.

    Per component (Kalman form, no inverse of ``R`` so ``R = 0`` — an exact via-point — works):
    ``μ' = μ + Σ Hᵀ S⁻¹ (y − H μ)``, ``Σ' = Σ − Σ Hᵀ S⁻¹ H Σ`` with ``S = H Σ Hᵀ + R``; the
    weights become ``∝ π_k N(y | H μ_k, S_k)`` (Eqs. 6.23–6.25).

    Args:
        log_weights: (*B, K); means: (*B, K, Dz); covs: (*B, K, Dz, Dz);
        H: (*B, Dy, Dz); y: (*B, Dy); R: (*B, Dy, Dy) (all broadcast over ``*B``).

    Returns:
        ``(log_weights', means', covs', log_evidence)`` with log_evidence (*B, K) the per-component
        ``log N(y | H μ_k, S_k)``; with ``return_gain`` also the Kalman gain ``Σ Hᵀ S⁻¹``
        (*B, K, Dz, Dy).
    """
    L, HS, innov, gain_t = linear_innovation(means, covs, H, y, R)
    new_means = means + (gain_t.transpose(-1, -2) @ innov.unsqueeze(-1)).squeeze(-1)
    new_covs = sym(covs - HS.transpose(-1, -2) @ gain_t)
    z = torch.linalg.solve_triangular(L, innov.unsqueeze(-1), upper=False).squeeze(-1)
    log_ev = -0.5 * (y.shape[-1] * _LOG_2PI + logdet_chol(L) + (z * z).sum(-1))
    lw = log_weights + log_ev
    lw = lw - torch.logsumexp(lw, -1, keepdim=True)
    if return_gain:
        return lw, new_means, new_covs, log_ev, gain_t.transpose(-1, -2)
    return lw, new_means, new_covs, log_ev


def condition_linear_student_t(
    log_weights: torch.Tensor,
    loc: torch.Tensor,
    scale: torch.Tensor,
    df: torch.Tensor,
    H: torch.Tensor,
    y: torch.Tensor,
    R: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Student-t mixture analogue of :func:`condition_linear_gaussian` (Eqs. 7.6–7.11).

    ``[H z + e, z]`` is treated as jointly Student-t with scale ``[[HLHᵀ + R, HL], [LHᵀ, L]]``
    (the observation noise shares the t's scale-mixing variable — exact for ``R = 0``, the usual
    approximation otherwise) and conditioned on its first block: loc as in the Gaussian case,
    scale ``(ν + δ²)/(ν + D_y) · (L − L Hᵀ S⁻¹ H L)``, dof ``ν + D_y``, weights
    ``∝ π_k t(y | H m_k, S_k, ν_k)``.

    Returns:
        ``(log_weights', loc', scale', df')``.
    """
    L, HS, innov, gain_t = linear_innovation(loc, scale, H, y, R)
    dy = y.shape[-1]
    z = torch.linalg.solve_triangular(L, innov.unsqueeze(-1), upper=False).squeeze(-1)
    delta2 = (z * z).sum(-1)  # (*B, K)
    new_loc = loc + (gain_t.transpose(-1, -2) @ innov.unsqueeze(-1)).squeeze(-1)
    schur = sym(scale - HS.transpose(-1, -2) @ gain_t)
    new_scale = ((df + delta2) / (df + dy))[..., None, None] * schur
    log_t = (
        torch.lgamma(0.5 * (df + dy))
        - torch.lgamma(0.5 * df)
        - 0.5 * dy * torch.log(df * math.pi)
        - 0.5 * logdet_chol(L)
        - 0.5 * (df + dy) * torch.log1p(delta2 / df)
    )
    lw = log_weights + log_t
    lw = lw - torch.logsumexp(lw, -1, keepdim=True)
    return lw, new_loc, new_scale, df + dy
