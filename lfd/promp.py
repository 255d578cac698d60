"""Probabilistic movement primitives (Section 6.2.1; contexts and BGMM weights, Section 7.4).

A demonstration ``τ_i (T, D)`` is approximated as ``τ_i = Φ w_i + ε`` with ``Φ = Φ¹ᵈ ⊗ I_D``
(Eq. 6.11) and least-squares weights ``w_i = (ΦᵀΦ + λI)⁻¹ Φᵀ τ_i`` (Eq. 6.12, a small ridge λ
for conditioning). A distribution over the weights — a Gaussian, a GMM (Eq. 6.22) or a Bayesian
GMM whose posterior predictive is a Student-t mixture (Section 7.4) — or, with contexts, over the
joint vector ``w̃ = [s, w]`` (Section 7.4's ordering: context first) is the ProMP.

Weight vectors use the row-major ``(M, D)`` flattening of :mod:`anticipatory.lfd.basis`:
``w[m*D + d]`` multiplies basis ``m`` in dimension ``d``.

The model's state lives in buffers (``log_weights (*B, K)``, ``means (*B, K, Dz)``,
``covs (*B, K, Dz, Dz)``, ``df (*B, K)`` for the Student-t case, ``noise_var ()``) and its
configuration in ``get_extra_state`` (plain ints/floats/strings), so ``torch.save(promp.state_dict())``
reloads with ``torch.load(..., weights_only=True)`` into a fresh ``ProMP(n_dims, n_basis)``.
``*B`` is a batch of conditioned models (e.g. one per context of a batch of contexts).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from torch import nn

from anticipatory.control.options import Option
from anticipatory.lfd.basis import RBFBasis
from anticipatory.lfd.distributions import (
    Gaussian,
    GaussianMixture,
    StudentTMixture,
    condition_linear_gaussian,
    condition_linear_student_t,
)
from anticipatory.lfd.linalg import check_finite, cho_solve, logdet_chol, safe_cholesky, sym

__all__ = [
    "WeightModel",
    "ProMP",
    "resample_trajectory",
]

_LOG_2PI = math.log(2.0 * math.pi)


class WeightModel(Option):
    """Distribution over the (context, weight) vectors."""

    __option__ = "weight_model"

    GAUSSIAN = "gaussian"
    GMM = "gmm"
    BGMM = "bgmm"



def _broadcastable(a: tuple[int, ...], b: tuple[int, ...]) -> bool:
    try:
        torch.broadcast_shapes(torch.Size(a), torch.Size(b))
    except RuntimeError:
        return False
    return True


def resample_trajectory(traj: torch.Tensor, n_steps: int) -> torch.Tensor:
    """Linear interpolation of a ``(T_i, D)`` trajectory onto ``n_steps`` evenly spaced phases.

    Phase ``z = k/(T_i − 1)`` for sample ``k`` (Section 7.4.2's time alignment). Returns
    ``(n_steps, D)``.
    """
    T = traj.shape[0]
    if T == n_steps:
        return traj
    z = torch.linspace(0.0, T - 1.0, n_steps, dtype=traj.dtype, device=traj.device)
    i0 = z.floor().long().clamp(0, T - 2)
    a = (z - i0.to(traj.dtype)).unsqueeze(-1)
    return traj[i0] * (1.0 - a) + traj[i0 + 1] * a


# ---------------------------------------------------------------------------------------------
class ProMP(nn.Module):
    """Probabilistic movement primitive over ``D = n_dims`` dimensions (Eqs. 6.11–6.13).

    Args:
        n_dims: ``D``.
        n_basis: ``M`` RBFs per dimension (20 in Section 7.4.1, 12 in Section 6.2.6).
        width: squared RBF width in phase units (default ``1/M²`` ≙ ``((T−1)/M)²`` time steps).
        duration: movement duration in seconds (time derivatives are w.r.t. seconds).
        normalized: normalise the RBFs (default ``True``).
        ridge: λ of the least-squares weights (Eq. 6.12), default ``1e-10``.

    After :meth:`fit` (or :meth:`fit_weights`), the model holds ``K`` components over
    ``Dz = D_s + M·D`` dims (``D_s`` context dims first).
    """

    log_weights: torch.Tensor
    means: torch.Tensor
    covs: torch.Tensor
    df: torch.Tensor
    noise_var: torch.Tensor

    def __init__(
        self,
        n_dims: int,
        n_basis: int = 20,
        width: float | None = None,
        duration: float = 1.0,
        normalized: bool = True,
        ridge: float = 1e-10,
    ) -> None:
        super().__init__()
        if not isinstance(n_dims, int) or isinstance(n_dims, bool) or n_dims < 1:
            raise ValueError(f"n_dims must be a positive int, got {n_dims!r}")
        if not (isinstance(ridge, (int, float)) and ridge >= 0 and math.isfinite(ridge)):
            raise ValueError(f"ridge must be a non-negative finite float, got {ridge!r}")
        self.n_dims = n_dims
        self.basis = RBFBasis(n_basis, width=width, normalized=normalized, duration=duration)
        self.ridge = float(ridge)
        self.weight_model = WeightModel.GAUSSIAN
        self.n_context = 0
        self.bgmm_model: Any = None  # the fitted anticipatory.lfd.bgmm.BayesianGMM (not part of the state dict)
        for name in ("log_weights", "means", "covs", "df"):
            self.register_buffer(name, torch.empty(0, dtype=torch.float64))
        self.register_buffer("noise_var", torch.zeros((), dtype=torch.float64))

    # ------------------------------------------------------------------ configuration & state
    @property
    def n_basis(self) -> int:
        return self.basis.n_basis

    @property
    def duration(self) -> float:
        return self.basis.duration

    @property
    def n_weights(self) -> int:
        """``M·D``."""
        return self.n_basis * self.n_dims

    @property
    def dim(self) -> int:
        """``Dz = D_s + M·D``."""
        return self.n_context + self.n_weights

    @property
    def is_fitted(self) -> bool:
        return self.means.dim() >= 2

    @property
    def n_components(self) -> int:
        self._require_fit()
        return int(self.means.shape[-2])

    @property
    def batch_shape(self) -> torch.Size:
        self._require_fit()
        return self.means.shape[:-2]

    def _require_fit(self) -> None:
        if not self.is_fitted:
            raise RuntimeError("ProMP is not fitted: call fit() or fit_weights() first")

    def get_extra_state(self) -> dict:
        return {
            "n_dims": self.n_dims,
            "n_basis": self.n_basis,
            "width": self.basis.width,
            "duration": self.basis.duration,
            "normalized": self.basis.normalized,
            "ridge": self.ridge,
            "weight_model": self.weight_model.value,
            "n_context": self.n_context,
        }

    def set_extra_state(self, state: dict) -> None:
        if int(state["n_dims"]) != self.n_dims:
            raise ValueError(f"state has n_dims={state['n_dims']}, this ProMP has n_dims={self.n_dims}")
        self.basis = RBFBasis(
            int(state["n_basis"]),
            width=float(state["width"]),
            normalized=bool(state["normalized"]),
            duration=float(state["duration"]),
        )
        self.ridge = float(state["ridge"])
        self.weight_model = WeightModel.parse(state["weight_model"])
        self.n_context = int(state["n_context"])

    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing, unexpected, errors):
        # Fitted buffers have data-dependent shapes: adopt the saved shapes before copying.
        for name in ("log_weights", "means", "covs", "df", "noise_var"):
            key = prefix + name
            if key in state_dict:
                setattr(self, name, torch.empty_like(state_dict[key]))
        for key, value in state_dict.items():  # a NaN/inf buffer would silently poison every prediction
            if key.startswith(prefix) and isinstance(value, torch.Tensor) and value.is_floating_point() \
                    and not bool(torch.isfinite(value).all()):
                raise ValueError(f"state_dict[{key!r}] contains NaN or Inf")
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing, unexpected, errors)

    def extra_repr(self) -> str:
        k = self.n_components if self.is_fitted else 0
        return (
            f"n_dims={self.n_dims}, n_basis={self.n_basis}, n_context={self.n_context}, "
            f"weight_model={self.weight_model.value!r}, n_components={k}"
        )

    def _with_state(
        self,
        log_weights: torch.Tensor,
        means: torch.Tensor,
        covs: torch.Tensor,
        df: torch.Tensor | None,
        n_context: int,
    ) -> ProMP:
        """A new ProMP with this configuration and the given weight distribution."""
        new = ProMP(
            self.n_dims,
            self.n_basis,
            width=self.basis.width,
            duration=self.basis.duration,
            normalized=self.basis.normalized,
            ridge=self.ridge,
        )
        new.weight_model = self.weight_model
        new.n_context = n_context
        new.log_weights, new.means, new.covs = log_weights, means, covs
        new.df = df if df is not None else means.new_empty(0)
        new.noise_var = self.noise_var
        return new

    # ------------------------------------------------------------------ weight space
    def basis_matrix(
        self,
        n_steps: int,
        order: int = 0,
        kron: bool = False,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> torch.Tensor:
        """``Φ¹ᵈ`` (T, M) at ``n_steps`` evenly spaced phases, or ``Φ = Φ¹ᵈ ⊗ I_D`` (T·D, M·D)
        when ``kron=True``; ``order`` 1/2 gives the time derivatives (Eq. 6.13)."""
        phi = self.basis.matrix(n_steps, order=order, dtype=dtype, device=device)
        if kron:
            return torch.kron(phi, torch.eye(self.n_dims, dtype=dtype, device=phi.device))
        return phi

    def _check_traj_tensor(self, trajectories: torch.Tensor, name: str = "trajectories") -> None:
        if not torch.is_tensor(trajectories):
            raise TypeError(f"{name} must be a torch.Tensor, got {type(trajectories).__name__}")
        if not trajectories.is_floating_point():
            raise TypeError(f"{name} must be floating point, got {trajectories.dtype}")
        if trajectories.dim() < 2 or trajectories.shape[-1] != self.n_dims:
            raise ValueError(
                f"{name} must have shape (*B, T, {self.n_dims}) (D = n_dims = {self.n_dims}), "
                f"got {tuple(trajectories.shape)}"
            )
        if trajectories.shape[-2] < 2:
            raise ValueError(f"{name} needs at least 2 time steps, got T = {trajectories.shape[-2]}")
        check_finite(trajectories, name)

    def weights_from_trajectories(self, trajectories: torch.Tensor) -> torch.Tensor:
        """Least-squares weights (Eq. 6.12) of trajectories ``(*B, T, D)`` sampled at evenly spaced
        phases: ``(*B, M·D)``. Uses ``Φ = Φ¹ᵈ ⊗ I_D`` so it solves one ``M × M`` system for all
        dimensions: ``W = (Φ¹ᵈᵀΦ¹ᵈ + λI)⁻¹ Φ¹ᵈᵀ Y``."""
        self._check_traj_tensor(trajectories)
        T = trajectories.shape[-2]
        phi = self.basis.matrix(T, dtype=trajectories.dtype, device=trajectories.device)  # (T, M)
        G = phi.T @ phi + self.ridge * torch.eye(self.n_basis, dtype=phi.dtype, device=phi.device)
        L = safe_cholesky(G, name="ΦᵀΦ + λI")
        W = cho_solve(L, phi.T @ trajectories)  # (*B, M, D)
        return W.reshape(*W.shape[:-2], self.n_weights)

    def trajectories_from_weights(self, weights: torch.Tensor, n_steps: int, order: int = 0) -> torch.Tensor:
        """``Φ w`` (or ``Φ̇ w``, ``Φ̈ w``) for weights ``(*B, M·D)`` at ``n_steps`` phases:
        ``(*B, T, D)``."""
        if not torch.is_tensor(weights) or weights.shape[-1:] != (self.n_weights,):
            raise ValueError(
                f"weights must have shape (*B, {self.n_weights}) (M·D), got {getattr(weights, 'shape', None)}"
            )
        phi = self.basis.matrix(n_steps, order=order, dtype=weights.dtype, device=weights.device)
        W = weights.reshape(*weights.shape[:-1], self.n_basis, self.n_dims)
        return phi @ W  # (T, M) @ (*B, M, D) -> (*B, T, D)

    def features(self, t: torch.Tensor | float, max_order: int = 2) -> tuple[torch.Tensor, ...]:
        """``(Φ(t), Φ̇(t), Φ̈(t))`` blocks at phases ``t (*T,)``, each ``(*T, D, M·D)``, padded
        with zero columns for the context dims when ``n_context > 0`` (so they act on ``z``)."""
        blocks = self.basis.block(self._phase(t), self.n_dims, max_order=max_order)
        if self.n_context:
            blocks = tuple(torch.cat([b.new_zeros(*b.shape[:-1], self.n_context), b], dim=-1) for b in blocks)
        return blocks

    def _phase(self, t: torch.Tensor | float) -> torch.Tensor:
        dtype = self.means.dtype if self.is_fitted else torch.float64
        if not torch.is_tensor(t):
            t = torch.as_tensor(float(t), dtype=dtype, device=self.means.device)
        if not t.is_floating_point():
            raise TypeError(f"t (phase) must be a floating-point tensor, got {t.dtype}")
        check_finite(t, "t")
        return t

    # ------------------------------------------------------------------ fitting
    def _prepare(
        self, trajectories: torch.Tensor | Sequence[torch.Tensor], n_steps: int | None
    ) -> torch.Tensor:
        if torch.is_tensor(trajectories):
            if trajectories.dim() != 3:
                raise ValueError(
                    f"trajectories must be a (N, T, D) tensor or a list of (T_i, D) tensors, "
                    f"got shape {tuple(trajectories.shape)}"
                )
            self._check_traj_tensor(trajectories)
            if n_steps is not None and n_steps != trajectories.shape[1]:
                return torch.stack([resample_trajectory(tr, n_steps) for tr in trajectories])
            return trajectories
        if not isinstance(trajectories, Sequence) or len(trajectories) == 0:
            raise TypeError("trajectories must be a (N, T, D) tensor or a non-empty list of (T_i, D) tensors")
        for i, tr in enumerate(trajectories):
            if not torch.is_tensor(tr) or tr.dim() != 2:
                raise ValueError(
                    f"trajectories[{i}] must be a (T_i, D) tensor, got {getattr(tr, 'shape', tr)}"
                )
            self._check_traj_tensor(tr, f"trajectories[{i}]")
        if len({tr.dtype for tr in trajectories}) > 1:
            raise TypeError("all trajectories must share a dtype")
        T = n_steps if n_steps is not None else max(tr.shape[0] for tr in trajectories)
        return torch.stack([resample_trajectory(tr, T) for tr in trajectories])

    def fit(
        self,
        trajectories: torch.Tensor | Sequence[torch.Tensor],
        contexts: torch.Tensor | None = None,
        weight_model: WeightModel | str = WeightModel.GAUSSIAN,
        n_components: int = 2,
        labels: torch.Tensor | Sequence[int] | None = None,
        n_steps: int | None = None,
        reg_covar: float = 1e-8,
        seed: int = 0,
        standardize: bool = False,
        **bgmm_kwargs: Any,
    ) -> ProMP:
        """Fit the weight distribution to demonstrations.

        Args:
            trajectories: ``(N, T, D)`` or a list of ``(T_i, D)`` demonstrations (resampled by
                linear interpolation onto ``n_steps`` phases, default ``max T_i``).
            contexts: optional ``(N, D_s)``; the distribution is then over ``[s, w]``.
            weight_model: ``"gaussian"``, ``"gmm"`` (scikit-learn ``GaussianMixture``, full
                covariances) or ``"bgmm"`` (:class:`anticipatory.lfd.bgmm.BayesianGMM`; its posterior
                predictive Student-t mixture is stored; extra keyword arguments go to it).
            n_components: components of the GMM/BGMM (ignored for ``"gaussian"``).
            labels: optional ``(N,)`` mode labels for ``"gmm"``: one Gaussian per label fitted on
                its own demonstrations, mixing weights by demonstration counts (the pre-separated
                modes of Sections 6.2.4 and 6.2.6).
            reg_covar: added to covariance diagonals (Gaussian and GMM).
            seed: random state of scikit-learn.
            standardize: fit in affine-invariant coordinates (as the context models of
                :mod:`anticipatory.lfd.context_models` do): contexts mapped to the unit box of their
                range, weights centred and divided by their pooled standard deviation (one scalar,
                so correlations and relative scales are kept); ``reg_covar`` and the BGMM priors
                (``prior_std``, ``covariance_prior``, ``mean_prior``) are then in those units, and
                the fitted model is mapped back exactly, so the result does not depend on the
                data's units (metres or millimetres).

        Returns:
            ``self``.
        """
        Y = self._prepare(trajectories, n_steps)
        W = self.weights_from_trajectories(Y)  # (N, M·D)
        T = Y.shape[1]
        resid = Y - self.trajectories_from_weights(W, T)
        self.noise_var = resid.pow(2).mean().clamp_min(1e-12).detach()
        return self.fit_weights(
            W,
            contexts=contexts,
            weight_model=weight_model,
            n_components=n_components,
            labels=labels,
            reg_covar=reg_covar,
            seed=seed,
            standardize=standardize,
            **bgmm_kwargs,
        )

    def fit_weights(
        self,
        weights: torch.Tensor,
        contexts: torch.Tensor | None = None,
        weight_model: WeightModel | str = WeightModel.GAUSSIAN,
        n_components: int = 2,
        labels: torch.Tensor | Sequence[int] | None = None,
        reg_covar: float = 1e-8,
        seed: int = 0,
        standardize: bool = False,
        **bgmm_kwargs: Any,
    ) -> ProMP:
        """Fit the weight distribution to weight vectors ``(N, M·D)`` directly (see :meth:`fit`)."""
        model = WeightModel.parse(weight_model)
        if not isinstance(standardize, bool):
            raise TypeError(f"standardize must be a bool, got {standardize!r}")
        if not torch.is_tensor(weights) or weights.dim() != 2 or weights.shape[1] != self.n_weights:
            raise ValueError(
                f"weights must have shape (N, {self.n_weights}) (M·D), got {getattr(weights, 'shape', None)}"
            )
        check_finite(weights, "weights")
        N = weights.shape[0]
        if contexts is not None:
            if not torch.is_tensor(contexts):
                raise TypeError(f"contexts must be a torch.Tensor, got {type(contexts).__name__}")
            if contexts.dim() == 1:
                contexts = contexts.unsqueeze(-1)
            if contexts.dim() != 2 or contexts.shape[0] != N:
                raise ValueError(f"contexts must have shape ({N}, D_s), got {tuple(contexts.shape)}")
            check_finite(contexts, "contexts")
            X = torch.cat([contexts.to(weights), weights], dim=-1)
            n_ctx = contexts.shape[1]
        else:
            X, n_ctx = weights, 0
        if not (reg_covar >= 0 and math.isfinite(reg_covar)):
            raise ValueError(f"reg_covar must be a non-negative finite float, got {reg_covar!r}")
        if labels is not None and model is not WeightModel.GMM:
            raise ValueError("labels are only used with weight_model='gmm'")
        if standardize:
            return self._fit_standardized(X, n_ctx, model, n_components, labels, reg_covar, seed, bgmm_kwargs)
        if model is WeightModel.GAUSSIAN:
            if N < 2:
                raise ValueError(f"a Gaussian weight model needs at least 2 demonstrations, got {N}")
            mean, cov = self._gaussian_stats(X, reg_covar)
            lw, means, covs, df = X.new_zeros(1), mean[None], cov[None], None
        elif model is WeightModel.GMM:
            lw, means, covs = self._fit_gmm(X, n_components, labels, reg_covar, seed)
            df = None
        else:
            try:
                from anticipatory.lfd.bgmm import BayesianGMM
            except ImportError as exc:  # pragma: no cover - anticipatory.lfd.bgmm is part of the package
                raise ImportError("weight_model='bgmm' needs anticipatory.lfd.bgmm.BayesianGMM") from exc
            bg = BayesianGMM(n_components, random_state=seed, **bgmm_kwargs).fit(X)
            return self.adopt_bgmm(bg, n_ctx)
        self.weight_model = model
        self.n_context = n_ctx
        self.log_weights, self.means, self.covs = lw, means, covs
        self.df = df if df is not None else X.new_empty(0)
        return self

    def adopt_bgmm(self, bgmm: Any, n_context: int = 0) -> ProMP:
        """Use a fitted :class:`anticipatory.lfd.bgmm.BayesianGMM` over ``[s, w]`` (``n_context`` contexts first,
        then the ``M·D`` weights) as the weight model: its posterior predictive Student-t mixture
        (Eqs. 7.1–7.5) becomes this ProMP's weight distribution. Returns ``self``."""
        if not getattr(bgmm, "is_fitted", False):
            raise ValueError("bgmm must be a fitted anticipatory.lfd.bgmm.BayesianGMM")
        if bgmm.dim != int(n_context) + self.n_weights:
            raise ValueError(f"bgmm must be over {int(n_context)} + {self.n_weights} dims, got {bgmm.dim}")
        self.weight_model = WeightModel.BGMM
        self.n_context = int(n_context)
        self.log_weights, self.means, self.covs, self.df = bgmm.predictive_params()
        object.__setattr__(self, "bgmm_model", bgmm)  # kept out of the state dict
        return self

    def _fit_standardized(self, X, n_ctx, model, n_components, labels, reg_covar, seed, bgmm_kwargs) -> ProMP:
        """Fit on ``z = (x − shift) / scale`` and map the model back (see :meth:`fit`)."""
        S, W = X[:, :n_ctx], X[:, n_ctx:]
        lo, width = S.min(0).values, S.max(0).values - S.min(0).values
        width = torch.where(width > 0, width, torch.ones_like(width))
        w_mean = W.mean(0)
        w_std = (W - w_mean).pow(2).mean().sqrt()  # pooled over demonstrations and weights
        if not bool(w_std > 1e-12 * W.abs().max().clamp_min(1.0)):
            w_std = torch.ones_like(w_std)
        scale = torch.cat([width, w_std.expand(W.shape[1])])  # (Dz,)
        shift = torch.cat([lo, w_mean])  # (Dz,)
        Z = (X - shift) / scale
        if not bool(torch.isfinite(Z).all()) or not bool(torch.isfinite(scale).all()):
            raise ValueError("weights/contexts overflow when standardised (values too large?)")
        self.fit_weights(Z[:, n_ctx:], contexts=Z[:, :n_ctx] if n_ctx else None, weight_model=model,
                         n_components=n_components, labels=labels, reg_covar=reg_covar, seed=seed,
                         standardize=False, **bgmm_kwargs)
        if model is WeightModel.BGMM:
            from anticipatory.lfd.bgmm import affine_bgmm

            return self.adopt_bgmm(affine_bgmm(self.bgmm_model, scale, shift), n_ctx)
        # x = A z + b with A = diag(scale): means A m + b, covariances A Σ A (exact)
        self.means = self.means * scale + shift
        self.covs = sym(self.covs * (scale[:, None] * scale[None, :]))
        return self

    @staticmethod
    def _gaussian_stats(X: torch.Tensor, reg_covar: float) -> tuple[torch.Tensor, torch.Tensor]:
        mean = X.mean(0)
        d = X - mean
        cov = d.T @ d / (X.shape[0] - 1)  # unbiased sample covariance
        cov = sym(cov) + reg_covar * torch.eye(X.shape[1], dtype=X.dtype, device=X.device)
        return mean, cov

    def _fit_gmm(self, X, n_components, labels, reg_covar, seed):
        if labels is not None:
            lab = torch.as_tensor(labels, device=X.device).long().reshape(-1)
            if lab.shape[0] != X.shape[0]:
                raise ValueError(f"labels must have shape ({X.shape[0]},), got {tuple(lab.shape)}")
            ids = torch.unique(lab)
            stats = []
            for k in ids.tolist():
                Xk = X[lab == k]
                if Xk.shape[0] < 2:
                    raise ValueError(
                        f"mode label {k} has {Xk.shape[0]} demonstration(s); each needs at least 2"
                    )
                stats.append(self._gaussian_stats(Xk, reg_covar))
            counts = torch.stack([(lab == k).sum() for k in ids.tolist()]).to(X)
            lw = torch.log(counts / counts.sum())
            return lw, torch.stack([s[0] for s in stats]), torch.stack([s[1] for s in stats])
        if not isinstance(n_components, int) or n_components < 1:
            raise ValueError(f"n_components must be a positive int, got {n_components!r}")
        if X.shape[0] < max(2, n_components):
            raise ValueError(
                f"a {n_components}-component GMM needs at least {max(2, n_components)} demonstrations, "
                f"got {X.shape[0]}"
            )
        from sklearn.mixture import GaussianMixture as SkGMM

        skm = SkGMM(n_components, covariance_type="full", reg_covar=max(reg_covar, 1e-12), random_state=seed)
        skm.fit(X.detach().cpu().numpy().astype("float64"))
        kw = {"dtype": X.dtype, "device": X.device}
        return (
            torch.log(torch.as_tensor(skm.weights_, **kw)),
            torch.as_tensor(skm.means_, **kw),
            sym(torch.as_tensor(skm.covariances_, **kw)),
        )

    # ------------------------------------------------------------------ distributions
    @property
    def is_student_t(self) -> bool:
        return self.df.numel() > 0

    def _dist(self, log_weights, means, covs, df):
        if df is not None and df.numel() > 0:
            return StudentTMixture(log_weights, means, df, scale=covs, validate=False)
        if self.weight_model is WeightModel.GAUSSIAN and means.shape[-2] == 1:
            return Gaussian(means[..., 0, :], cov=covs[..., 0, :, :], validate=False)
        return GaussianMixture(log_weights, Gaussian(means, cov=covs, validate=False))

    def joint_distribution(self) -> Gaussian | GaussianMixture | StudentTMixture:
        """Distribution over ``z = [s, w]`` (Gaussian for the ``"gaussian"`` model, else a mixture)."""
        self._require_fit()
        return self._dist(self.log_weights, self.means, self.covs, self.df)

    def weight_distribution(self) -> Gaussian | GaussianMixture | StudentTMixture:
        """Marginal distribution over the weights ``w`` (batch ``*B``)."""
        self._require_fit()
        w = slice(self.n_context, None)
        return self._dist(self.log_weights, self.means[..., w], self.covs[..., w, w], self.df)

    def context_distribution(self) -> Gaussian | GaussianMixture | StudentTMixture:
        """Marginal over the contexts ``s`` (needs ``n_context > 0``)."""
        self._require_fit()
        if not self.n_context:
            raise ValueError("this ProMP has no context dims")
        c = slice(0, self.n_context)
        return self._dist(self.log_weights, self.means[..., c], self.covs[..., c, c], self.df)

    def trajectory_distribution(
        self, t: torch.Tensor | float
    ) -> Gaussian | GaussianMixture | StudentTMixture:
        """Distribution of the state ``y = [q, q̇] = Ψ(t) w`` with ``Ψ = [Φᵀ, Φ̇ᵀ]ᵀ`` at phases
        ``t (*T,)`` (Eq. 6.13): event dim ``2D``, batch ``(*B, *T)``; a Gaussian for the
        ``"gaussian"`` model, else a (Gaussian or Student-t) mixture with the same weights.
        Velocities are per second (``duration``)."""
        self._require_fit()
        phi, dphi = self.features(t, max_order=1)
        psi = torch.cat([phi, dphi], dim=-2)  # (*T, 2D, Dz)
        nb, nt = len(self.batch_shape), psi.dim() - 2
        idx = (slice(None),) * nb + (None,) * nt
        means = self.means[idx]  # (*B, 1.., K, Dz)
        covs = self.covs[idx]
        psi_k = psi.unsqueeze(-3)  # (*T, 1, 2D, Dz)
        m = (psi_k @ means.unsqueeze(-1)).squeeze(-1)  # (*B, *T, K, 2D)
        S = sym(psi_k @ covs @ psi_k.transpose(-1, -2))  # (*B, *T, K, 2D, 2D)
        lw = self.log_weights[idx].expand(m.shape[:-1])
        df = self.df[idx].expand(m.shape[:-1]) if self.is_student_t else None
        return self._dist(lw, m, S, df)

    def _mixture_weight_means(self) -> torch.Tensor:
        """Mean weight vector ``E[w]`` (*B, M·D) (Student-t loc is its mean for ν > 1)."""
        w = torch.softmax(self.log_weights, -1)
        return (w.unsqueeze(-1) * self.means[..., self.n_context :]).sum(-2)

    def mean_trajectory(self, n_steps: int, order: int = 0) -> torch.Tensor:
        """``E[Φ w]`` at ``n_steps`` evenly spaced phases: ``(*B, T, D)`` (``order`` 1/2:
        velocities/accelerations per second)."""
        self._require_fit()
        return self.trajectories_from_weights(self._mixture_weight_means(), n_steps, order=order)

    def sample(
        self, n: int, n_steps: int = 100, generator: torch.Generator | None = None, order: int = 0
    ) -> torch.Tensor:
        """``n`` trajectories ``Φ w``, ``w ~ p(w)``: ``(n, *B, T, D)``."""
        self._require_fit()
        dist = self.weight_distribution()
        if isinstance(dist, StudentTMixture):
            w = self._sample_student_t(n, generator)
        else:
            w = dist.sample(n, generator=generator)
        return self.trajectories_from_weights(w, n_steps, order=order)

    def _sample_student_t(self, n: int, generator: torch.Generator | None) -> torch.Tensor:
        """Weight samples (n, *B, Dw) from the Student-t mixture's weight marginal."""
        w = slice(self.n_context, None)
        dist = StudentTMixture(
            self.log_weights, self.means[..., w], self.df, scale=self.covs[..., w, w], validate=False
        )
        return dist.sample(n, generator)

    def log_likelihood(self, trajectories: torch.Tensor) -> torch.Tensor:
        """``log p(τ) = log Σ_k π_k N(τ | Φ μ_k, Φ Σ_k Φᵀ + σ² I)`` for trajectories
        ``(*S, T, D)`` at evenly spaced phases → ``(*S, *B)``.

        ``σ²`` is the least-squares residual variance of :meth:`fit` (``noise_var``). Computed with
        the Woodbury identity and the matrix determinant lemma in the ``M·D``-dim weight space. A
        Student-t weight model is moment-matched to a Gaussian mixture here (needs ν > 2).
        """
        self._require_fit()
        self._check_traj_tensor(trajectories)
        T = trajectories.shape[-2]
        dist = self.weight_distribution()
        if isinstance(dist, StudentTMixture):
            dist = dist.to_gaussian_mixture()
        if isinstance(dist, Gaussian):
            lw, means, covs = self.log_weights, dist.mean.unsqueeze(-2), dist.cov.unsqueeze(-3)
        else:
            lw, means, covs = dist.log_weights, dist.means, dist.covs
        s2 = self.noise_var.to(trajectories)
        phi = self.basis_matrix(
            T, kron=True, dtype=trajectories.dtype, device=trajectories.device
        )  # (TD, MD)
        nb = len(self.batch_shape)
        tau = trajectories.reshape(*trajectories.shape[:-2], 1, 1, T * self.n_dims)  # (*S, 1, 1, TD)
        tau = tau.reshape(*trajectories.shape[:-2], *([1] * nb), 1, T * self.n_dims)  # (*S, 1*nb, 1, TD)
        r = tau - means @ phi.T  # (*S, *B, K, TD)
        Lw = safe_cholesky(covs, name="weight covariance")  # (*B, K, MD, MD)
        G = phi @ Lw  # (*B, K, TD, MD)
        A = G.transpose(-1, -2) @ G + s2 * torch.eye(G.shape[-1], dtype=G.dtype, device=G.device)
        LA = safe_cholesky(A, name="σ²I + GᵀG")
        Gr = (G.transpose(-1, -2) @ r.unsqueeze(-1)).squeeze(-1)  # (*S, *B, K, MD)
        z = torch.linalg.solve_triangular(LA.expand(*Gr.shape, Gr.shape[-1]), Gr.unsqueeze(-1), upper=False)
        quad = ((r * r).sum(-1) - (z.squeeze(-1) ** 2).sum(-1)) / s2
        n, m = T * self.n_dims, G.shape[-1]
        logdet = (n - m) * torch.log(s2) + logdet_chol(LA)
        lp = -0.5 * (n * _LOG_2PI + logdet + quad)
        return torch.logsumexp(lp + lw, -1)

    # ------------------------------------------------------------------ conditioning
    def condition_on_viapoint(
        self, t: torch.Tensor | float, y: torch.Tensor, cov: torch.Tensor | float | None = None
    ) -> ProMP:
        """Condition on passing through ``y`` at phase ``t``: ``y = Φ(t) w + e``, ``e ~ N(0, cov)``.

        Args:
            t: phase in ``[0, 1]``, a float or a tensor broadcasting with the batch ``(*B,)``.
            y: ``(*B, D)`` via-point positions.
            cov: ``(*B, D, D)`` (or a scalar variance, or ``None`` for 0 — an exact via-point).

        Returns:
            A new ProMP over the same dims (Kalman update of every component; mixture weights
            re-weighted by the via-point evidence; Student-t components via Eqs. 7.6–7.11).
        """
        self._require_fit()
        t = self._phase(t)
        if bool(((t < 0) | (t > 1)).any()):
            raise ValueError("t (phase) must lie in [0, 1]")
        if not torch.is_tensor(y) or y.shape[-1:] != (self.n_dims,):
            raise ValueError(f"y must have shape (*B, {self.n_dims}), got {getattr(y, 'shape', None)}")
        check_finite(y, "y")
        y = y.to(self.means)
        eye = torch.eye(self.n_dims, dtype=y.dtype, device=y.device)
        if cov is None:
            R = eye * 0.0
        elif torch.is_tensor(cov) and cov.dim() >= 2:
            if cov.shape[-2:] != (self.n_dims, self.n_dims):
                raise ValueError(
                    f"cov must have shape (*B, {self.n_dims}, {self.n_dims}), got {tuple(cov.shape)}"
                )
            check_finite(cov, "cov")
            R = sym(cov.to(y))
        else:
            c = torch.as_tensor(cov, dtype=y.dtype, device=y.device)
            if c.dim() > 1 or not bool(torch.isfinite(c).all()) or bool((c < 0).any()):
                raise ValueError(f"cov must be a non-negative scalar or a (*B, D, D) matrix, got {cov!r}")
            R = c[..., None, None] * eye
        # Every batch shape must broadcast with the model's: name the argument instead of torch's
        # "size of tensor a must match" from deep inside the Kalman update.
        shapes = {"batch of the ProMP": tuple(self.batch_shape), "t": tuple(t.shape), "y": tuple(y.shape[:-1]),
                  "cov": tuple(R.shape[:-2])}
        try:
            torch.broadcast_shapes(*(torch.Size(v) for v in shapes.values()))
        except RuntimeError:
            bad = [k for k in ("t", "y", "cov") if not _broadcastable(shapes[k], shapes["batch of the ProMP"])]
            raise ValueError(
                f"{' and '.join(bad) or 't, y and cov'}: batch shapes must broadcast with each other and with the "
                f"ProMP's batch {shapes['batch of the ProMP']}, got t {shapes['t']}, y {shapes['y']} "
                f"(+ ({self.n_dims},)), cov {shapes['cov']} (+ ({self.n_dims}, {self.n_dims}))"
            ) from None
        H = self.features(t, max_order=0)[0]  # (*B, D, Dz)
        return self._observe(H, y, R)

    def _observe(self, H: torch.Tensor, y: torch.Tensor, R: torch.Tensor) -> ProMP:
        if self.is_student_t:
            lw, m, S, df = condition_linear_student_t(
                self.log_weights, self.means, self.covs, self.df, H, y, R
            )
        else:
            lw, m, S, _ = condition_linear_gaussian(self.log_weights, self.means, self.covs, H, y, R)
            df = None
        return self._with_state(lw, m, S, df, self.n_context)

    def condition_on_context(self, s: torch.Tensor) -> ProMP:
        """``p(w | s)`` for contexts ``s (*S, D_s)`` (Gaussian / GMR / Student-t conditioning,
        Eqs. 6.28–6.29 and 7.6–7.11): a new context-free ProMP with batch ``(*S, *B)``."""
        self._require_fit()
        if not self.n_context:
            raise ValueError("this ProMP was fitted without contexts")
        if not torch.is_tensor(s) or s.shape[-1:] != (self.n_context,):
            raise ValueError(f"s must have shape (*S, {self.n_context}), got {getattr(s, 'shape', None)}")
        check_finite(s, "s")
        s = s.to(self.means)
        idx = list(range(self.n_context))
        if self.is_student_t:
            d = StudentTMixture(self.log_weights, self.means, self.df, scale=self.covs, validate=False)
            c = d.condition(idx, s)
            return self._with_state(c.log_weights, c.loc, c.scale, c.df, 0)
        d = GaussianMixture(self.log_weights, Gaussian(self.means, cov=self.covs, validate=False))
        c = d.condition(idx, s)
        return self._with_state(c.log_weights, c.means, c.covs, None, 0)
