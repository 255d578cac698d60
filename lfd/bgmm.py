"""Bayesian Gaussian mixture model: variational posterior, predictive Student-t mixture, conditioning
and the aleatoric/epistemic split of its conditional (thesis Sections 7.2.1 and 7.3.1).

The variational posterior is fitted by scikit-learn's :class:`~sklearn.mixture.BayesianGaussianMixture`
with its default hyperparameters (as the thesis does, Sections 7.3.4 and 7.4.1). The posterior
``q(π) q(μ, Λ)`` (Bishop, PRML Section 10.2) is then kept in torch buffers:

- ``alpha``  Dirichlet concentrations α_k (K,) — or, for the Dirichlet-process prior, the two
  Beta parameters of the stick-breaking variables stacked as (K, 2),
- ``beta``   mean precisions β_k (K,),
- ``m``      posterior means m_k (K, D),
- ``W``      Wishart scale matrices W_k (K, D, D),
- ``nu``     Wishart degrees of freedom ν_k (K,),
- ``log_weights`` the expected mixing weights log π_k (K,) (Eq. 7.2 or the stick-breaking ones).

Everything after :meth:`BayesianGMM.fit` is torch and differentiable in the query point.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from anticipatory.control.options import Option
from anticipatory.lfd.linalg import check_finite, safe_cholesky, sym

__all__ = ["affine_bgmm", "WeightPrior", "BGMMFitInfo", "BayesianGMM", "effective_components"]

_BUFFERS = ("alpha", "beta", "m", "W", "nu", "log_weights")


class WeightPrior(Option):
    """Prior on the mixing weights (scikit-learn's ``weight_concentration_prior_type``)."""

    __option__ = "weight_prior"

    #: Dirichlet process, truncated stick-breaking (scikit-learn's default).
    DIRICHLET_PROCESS = "dirichlet_process"
    #: Finite Dirichlet distribution Dir(π | α_0), π_k = α_k / Σ_j α_j (Eq. 7.2).
    DIRICHLET_DISTRIBUTION = "dirichlet_distribution"



@dataclass(frozen=True)
class BGMMFitInfo:
    """What happened in :meth:`BayesianGMM.fit`."""

    converged: bool
    n_iter: int
    lower_bound: float
    n_components: int  #: components used (after the Section 7.4.1 cap)
    n_samples: int
    n_demos: int


def effective_components(n_components: int, n_demos: int) -> int:
    """Number of mixture components used for ``n_demos`` demonstrations (Section 7.4.1).

    At most ``n_components``; when there are fewer than 6 demonstrations, strictly fewer components
    than demonstrations (``n_demos − 1``), but never fewer than one (a single demonstration gets a
    single component).
    """
    if not isinstance(n_components, int) or n_components < 1:
        raise ValueError(f"n_components must be a positive int, got {n_components!r}")
    if not isinstance(n_demos, int) or n_demos < 1:
        raise ValueError(f"n_demos must be a positive int, got {n_demos!r}")
    k = n_components
    if n_demos < 6:
        k = min(k, n_demos - 1)
    return max(k, 1)


def _check_idx(in_idx: Sequence[int], dim: int) -> tuple[list[int], list[int]]:
    if isinstance(in_idx, torch.Tensor):
        in_idx = in_idx.tolist()
    if isinstance(in_idx, int) or not isinstance(in_idx, Sequence):
        raise TypeError(f"in_idx must be a sequence of ints, got {type(in_idx).__name__}")
    if any(isinstance(i, bool) or not isinstance(i, (int, np.integer)) for i in in_idx):
        raise TypeError(f"in_idx must contain ints, got {list(in_idx)}")
    idx = [int(i) for i in in_idx]
    if len(idx) == 0 or len(idx) >= dim:
        raise ValueError(f"in_idx must select between 1 and {dim - 1} of the {dim} dimensions, got {idx}")
    if len(set(idx)) != len(idx) or min(idx) < 0 or max(idx) >= dim:
        raise ValueError(f"in_idx must hold distinct indices in [0, {dim}), got {idx}")
    out = [i for i in range(dim) if i not in idx]
    return idx, out


class BayesianGMM(nn.Module):
    """Bayesian GMM with a variational (VB-EM) posterior and a Student-t mixture predictive.

    Args:
        n_components: maximum number of components K. :meth:`fit` lowers it for few
            demonstrations (Section 7.4.1: strictly fewer components than demonstrations when
            there are fewer than 6, see :func:`effective_components`).
        weight_prior: :class:`WeightPrior` or its string value; scikit-learn's default is the
            Dirichlet process.
        weight_concentration_prior, mean_precision_prior, mean_prior, degrees_of_freedom_prior,
        covariance_prior: scikit-learn's priors (α_0, β_0, m_0, ν_0, W_0⁻¹); ``None`` keeps its
            defaults (1/K, 1, data mean, D, data covariance). ``covariance_prior`` is a (D, D)
            matrix or a (D,) vector of variances (a diagonal prior).
        prior_std: (D,) standard deviations of a diagonal covariance prior, the form used in the
            pouring study of Section 7.4.1 (0.1 for contexts, 1 for ProMP weights); exclusive
            with ``covariance_prior``.
        max_iter, tol, reg_covar, n_init, init_params, random_state: passed to scikit-learn.
        prune_below: components whose expected weight is below this are dropped after the fit
            and the remaining weights renormalised (0 keeps all K components, as scikit-learn does).
        min_count: components supported by fewer than this many samples (effective count
            ``N_k = ν_k − ν_0``) are dropped after the fit. Such prior-only components have
            ``ν_k ≈ ν_0 = D`` under scikit-learn's default prior, so the predictive degrees of
            freedom of a conditional (Eq. 7.8) are ≈ 2 + ε and their variance ``ν/(ν−2)`` explodes:
            on 7 demonstrations (time-driven GMR, K = 10) the median predicted σ is then ~35× the
            spread of the demonstrations, with ``min_count=1`` ~2× (``tests/lfd/test_bgmm_small_data.py``).
            Default 1 (issue 14, item 12: the default must work on small real datasets); 0 keeps
            every component, i.e. scikit-learn's posterior exactly (the sklearn-parity tests and the
            pinned Section 7.4.1 context models use it). Pruning only removes components that no
            sample supports, so with enough data per component both settings agree.
    """

    alpha: torch.Tensor
    beta: torch.Tensor
    m: torch.Tensor
    W: torch.Tensor
    nu: torch.Tensor
    log_weights: torch.Tensor

    def __init__(
        self,
        n_components: int = 5,
        *,
        weight_prior: WeightPrior | str = WeightPrior.DIRICHLET_PROCESS,
        weight_concentration_prior: float | None = None,
        mean_precision_prior: float | None = None,
        mean_prior: Any = None,
        degrees_of_freedom_prior: float | None = None,
        covariance_prior: Any = None,
        prior_std: Any = None,
        max_iter: int = 100,
        tol: float = 1e-3,
        reg_covar: float = 1e-6,
        n_init: int = 1,
        init_params: str = "kmeans",
        random_state: int | None = None,
        prune_below: float = 0.0,
        min_count: float = 1.0,
    ) -> None:
        super().__init__()
        if not isinstance(n_components, int) or n_components < 1:
            raise ValueError(f"n_components must be a positive int, got {n_components!r}")
        if covariance_prior is not None and prior_std is not None:
            raise ValueError("give at most one of covariance_prior and prior_std")
        if not (0.0 <= prune_below < 1.0):
            raise ValueError(f"prune_below must be in [0, 1), got {prune_below!r}")
        if not (isinstance(min_count, (int, float)) and 0.0 <= min_count):
            raise ValueError(f"min_count must be a number >= 0, got {min_count!r}")
        self.min_count = min_count
        self.n_components = n_components
        self.weight_prior = WeightPrior.parse(weight_prior)
        self.weight_concentration_prior = weight_concentration_prior
        self.mean_precision_prior = mean_precision_prior
        self.mean_prior = mean_prior
        self.degrees_of_freedom_prior = degrees_of_freedom_prior
        self.covariance_prior = covariance_prior
        self.prior_std = prior_std
        self.max_iter = max_iter
        self.tol = tol
        self.reg_covar = reg_covar
        self.n_init = n_init
        self.init_params = init_params
        self.random_state = random_state
        self.prune_below = prune_below
        self.fit_info: BGMMFitInfo | None = None
        for name in _BUFFERS:
            self.register_buffer(name, torch.empty(0, dtype=torch.float64))

    # ------------------------------------------------------------------ state
    def _load_from_state_dict(self, state_dict, prefix, local_metadata, strict, missing, unexpected, errors):
        # The buffer shapes are only known after a fit: adopt the stored shapes before loading.
        for name in _BUFFERS:
            key = prefix + name
            if key in state_dict:
                src = state_dict[key]
                setattr(self, name, torch.empty_like(src, device=getattr(self, name).device))
        super()._load_from_state_dict(state_dict, prefix, local_metadata, strict, missing, unexpected, errors)

    @property
    def is_fitted(self) -> bool:
        return self.m.numel() > 0

    def _require_fit(self) -> None:
        if not self.is_fitted:
            raise RuntimeError("BayesianGMM is not fitted: call fit(X) or load a state dict first")

    @property
    def dim(self) -> int:
        """Data dimension D."""
        self._require_fit()
        return int(self.m.shape[-1])

    @property
    def n_fitted_components(self) -> int:
        """Number of components K kept after the fit."""
        self._require_fit()
        return int(self.m.shape[0])

    @property
    def weights(self) -> torch.Tensor:
        """Expected mixing weights π_k (K,)."""
        self._require_fit()
        return self.log_weights.exp()

    # ------------------------------------------------------------------ fit
    def _sklearn_model(self, X: np.ndarray, k: int):
        from sklearn.mixture import BayesianGaussianMixture

        d = X.shape[1]
        cov_prior = None
        if self.prior_std is not None:
            std = np.asarray(torch.as_tensor(self.prior_std).detach().cpu(), dtype=np.float64).reshape(-1)
            if std.shape != (d,) or not np.all(np.isfinite(std)) or np.any(std <= 0):
                raise ValueError(f"prior_std must be {d} positive finite standard deviations, got {std}")
            cov_prior = np.diag(std**2)
        elif self.covariance_prior is not None:
            c = np.asarray(torch.as_tensor(self.covariance_prior).detach().cpu(), dtype=np.float64)
            if c.shape == (d,):
                c = np.diag(c)
            if c.shape != (d, d) or not np.all(np.isfinite(c)):
                raise ValueError(f"covariance_prior must be a finite ({d}, {d}) matrix or ({d},) vector")
            if np.linalg.eigvalsh(0.5 * (c + c.T)).min() <= 0:
                raise ValueError("covariance_prior must be positive definite")
            cov_prior = c
        mean_prior = None
        if self.mean_prior is not None:
            mean_prior = np.asarray(torch.as_tensor(self.mean_prior).detach().cpu(), dtype=np.float64)
            if mean_prior.shape != (d,):
                raise ValueError(f"mean_prior must have shape ({d},), got {mean_prior.shape}")
        return BayesianGaussianMixture(
            n_components=k,
            covariance_type="full",
            weight_concentration_prior_type=self.weight_prior.value,
            weight_concentration_prior=self.weight_concentration_prior,
            mean_precision_prior=self.mean_precision_prior,
            mean_prior=mean_prior,
            degrees_of_freedom_prior=self.degrees_of_freedom_prior,
            covariance_prior=cov_prior,
            max_iter=self.max_iter,
            tol=self.tol,
            reg_covar=self.reg_covar,
            n_init=self.n_init,
            init_params=self.init_params,
            random_state=self.random_state,
        )

    def fit(self, X: torch.Tensor | np.ndarray, n_demos: int | None = None) -> BayesianGMM:
        """Fit the variational posterior to the samples ``X`` (N, D).

        Args:
            X: (N, D) samples (e.g. joint state-action points of all demonstrations, or one ProMP
                weight/context vector per demonstration). The buffers take its dtype (float64
                recommended) and device; a numpy array gives float64 on the CPU.
            n_demos: number of demonstrations the samples come from, for the component cap of
                Section 7.4.1 (strictly fewer components than demonstrations when fewer than 6);
                ``None`` means every sample is one demonstration.

        Returns:
            ``self``; :attr:`fit_info` tells whether VB-EM converged.

        Raises:
            ValueError: ``X`` not 2-D or non-finite, ``n_demos`` above the number of samples, or
                fewer samples than components.
        """
        from sklearn.exceptions import ConvergenceWarning

        if isinstance(X, np.ndarray):
            if X.dtype == bool or not (np.issubdtype(X.dtype, np.floating) or np.issubdtype(X.dtype, np.integer)):
                raise TypeError(f"X must be a real numeric array, got dtype {X.dtype}")
            X = torch.from_numpy(np.asarray(X, dtype=np.float64))
        if not torch.is_tensor(X):
            raise TypeError(f"X must be a torch.Tensor or numpy array, got {type(X).__name__}")
        if X.dim() != 2 or X.shape[1] < 1:
            raise ValueError(f"X must have shape (N, D), got {tuple(X.shape)}")
        if X.shape[0] < 2:
            raise ValueError(f"X must hold at least 2 samples (N, D), got {tuple(X.shape)}")
        if not X.is_floating_point():
            raise TypeError(f"X must be floating point, got {X.dtype}")
        check_finite(X, "X")
        # scikit-learn forms squared deviations and covariances: beyond ~1e150 they overflow float64.
        biggest = float(X.detach().abs().max())
        if biggest > 1e150:
            raise ValueError(f"X has values up to {biggest:.3g}: its covariances overflow float64 (squares beyond "
                             f"1e300); rescale the data")
        self._check_priors()
        n = int(X.shape[0])
        if n_demos is None:
            n_demos = n
        if not isinstance(n_demos, int) or n_demos < 1:
            raise ValueError(f"n_demos must be a positive int or None, got {n_demos!r}")
        if n_demos > n:
            raise ValueError(f"n_demos ({n_demos}) cannot exceed the number of samples ({n})")
        k = effective_components(self.n_components, n_demos)
        if n < k or n < 2:
            raise ValueError(f"X has {n} samples, fewer than the {max(k, 2)} needed for {k} components")
        Xn = X.detach().cpu().numpy().astype(np.float64)
        skm = self._sklearn_model(Xn, k)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", ConvergenceWarning)
            skm.fit(Xn)
        self._sklearn_warnings = [str(w.message) for w in caught]
        if not bool(skm.converged_):  # scikit-learn's own warning was caught above: say which fit it was
            warnings.warn(ConvergenceWarning(
                f"BayesianGMM.fit ({k} components, {n} samples of dimension {X.shape[1]}, {n_demos} "
                f"demonstrations) stopped at max_iter={self.max_iter} before the lower bound converged "
                f"(tol={self.tol}); raise max_iter or check the data's scale"), stacklevel=2)
        self.load_sklearn(skm, dtype=X.dtype, device=X.device)
        self.fit_info = BGMMFitInfo(
            converged=bool(skm.converged_),
            n_iter=int(skm.n_iter_),
            lower_bound=float(skm.lower_bound_),
            n_components=k,
            n_samples=n,
            n_demos=n_demos,
        )
        return self

    def _check_priors(self) -> None:
        """The scalar priors must be positive finite floats and ``mean_prior`` finite (named errors
        instead of scikit-learn's)."""
        for name in ("weight_concentration_prior", "mean_precision_prior", "degrees_of_freedom_prior"):
            v = getattr(self, name)
            if v is None:
                continue
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
                raise TypeError(f"{name} must be a float or None, got {type(v).__name__}")
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite float or None, got {v!r}")
        for name in ("mean_prior", "covariance_prior", "prior_std"):
            v = getattr(self, name)
            if v is None:
                continue
            try:
                a = np.asarray(torch.as_tensor(v).detach().cpu(), dtype=np.float64)
            except (TypeError, ValueError, RuntimeError) as exc:
                raise TypeError(f"{name} must be numeric, got {type(v).__name__}") from exc
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} must be finite, got {a}")

    def load_sklearn(self, skm: Any, dtype: torch.dtype = torch.float64, device: Any = None) -> BayesianGMM:
        """Copy the posterior of a fitted full-covariance ``BayesianGaussianMixture`` into the buffers."""
        if getattr(skm, "covariance_type", None) != "full":
            raise ValueError("load_sklearn needs a BayesianGaussianMixture with covariance_type='full'")
        kw = {"dtype": dtype, "device": device}
        nu = torch.as_tensor(skm.degrees_of_freedom_, **kw)
        beta = torch.as_tensor(skm.mean_precision_, **kw)
        m = torch.as_tensor(skm.means_, **kw)
        # scikit-learn stores covariances_ = W_k⁻¹ / ν_k and its Cholesky-like factor U_k with
        # U_k U_kᵀ = ν_k W_k (the expected precision); W_k = U_k U_kᵀ / ν_k needs no inversion.
        U = torch.as_tensor(skm.precisions_cholesky_, **kw)
        W = sym(U @ U.transpose(-1, -2)) / nu[:, None, None]
        if skm.weight_concentration_prior_type == WeightPrior.DIRICHLET_PROCESS.value:
            g1, g2 = (torch.as_tensor(a, **kw) for a in skm.weight_concentration_)
            alpha = torch.stack([g1, g2], dim=-1)  # (K, 2)
            # Expected stick-breaking weights: E[v_k] Π_{j<k} (1 − E[v_j]), E[v] = γ1/(γ1+γ2).
            log_ev = torch.log(g1) - torch.log(g1 + g2)
            log_1mev = torch.log(g2) - torch.log(g1 + g2)
            log_w = log_ev + torch.cat([log_1mev.new_zeros(1), torch.cumsum(log_1mev, 0)[:-1]])
        else:
            alpha = torch.as_tensor(skm.weight_concentration_, **kw)  # (K,)
            log_w = torch.log(alpha)  # Eq. (7.2): π_k = α_k / Σ_j α_j
        log_w = log_w - torch.logsumexp(log_w, 0)
        keep = log_w.exp() >= self.prune_below
        min_count = float(self.min_count)
        if min_count > 0:
            nu0 = float(getattr(skm, "degrees_of_freedom_prior_", m.shape[-1]))
            support = nu - nu0  # N_k: the responsibilities summed over the samples (Bishop 10.63)
            if bool((support >= min_count).any()):
                keep = keep & (support >= min_count)
        if not bool(keep.any()):
            raise ValueError("prune_below removes every component")
        log_w = log_w[keep] - torch.logsumexp(log_w[keep], 0)
        self.alpha, self.beta, self.m, self.W, self.nu = alpha[keep], beta[keep], m[keep], W[keep], nu[keep]
        self.log_weights = log_w
        return self

    # ------------------------------------------------------------------ predictive
    def predictive_params(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Parameters of the posterior predictive Student-t mixture (Eqs. 7.1–7.5, Bishop 10.81).

        Returns:
            log_weights (K,), loc (K, D) (Eq. 7.5), scale (K, D, D) and df (K,) (Eq. 7.3). The
            thesis's L_k of Eq. (7.4) is the *precision* (ν_k + 1 − D) β_k / (1 + β_k) · W_k; the
            scale matrix returned here is its inverse, obtained by a Cholesky solve.
        """
        self._require_fit()
        d = self.dim
        df = self.nu + 1.0 - d  # Eq. (7.3)
        prec = (df * self.beta / (1.0 + self.beta))[:, None, None] * self.W  # Eq. (7.4)
        L = safe_cholesky(prec, name="predictive precision")
        eye = torch.eye(d, dtype=prec.dtype, device=prec.device).expand_as(prec)
        scale = sym(torch.cholesky_solve(eye, L))  # (K, D, D) = L_k⁻¹
        return self.log_weights, self.m, scale, df

    def predictive(self):
        """Posterior predictive p(x̂ | X) = Σ_k π_k t(x̂ | m_k, L_k⁻¹, ν_k + 1 − D), Eqs. (7.1)–(7.5).

        Returns:
            :class:`anticipatory.lfd.distributions.StudentTMixture` over D dims, batch shape ().
        """
        from anticipatory.lfd.distributions import StudentTMixture

        log_w, loc, scale, df = self.predictive_params()
        return StudentTMixture(log_w, loc, scale=scale, df=df)

    def _check_query(self, x_in: torch.Tensor, in_idx: Sequence[int]) -> tuple[list[int], list[int]]:
        self._require_fit()
        if not torch.is_tensor(x_in):
            raise TypeError(f"x_in must be a torch.Tensor, got {type(x_in).__name__}")
        idx, out = _check_idx(in_idx, self.dim)
        if x_in.dim() < 1 or x_in.shape[-1] != len(idx):
            raise ValueError(
                f"x_in must have shape (*S, {len(idx)}) for in_idx={idx}, got {tuple(x_in.shape)}"
            )
        check_finite(x_in, "x_in")
        return idx, out

    def conditional_parts(self, x_in: torch.Tensor, in_idx: Sequence[int]):
        """The pieces of p(x̂ᵒ | x̂ⁱ, X) (Eqs. 7.6–7.11) at the query points ``x_in`` (*S, D_in).

        Returns:
            :class:`anticipatory.lfd.distributions.TConditional` with batch shape ``*S`` (components last):
            log_weights (Eq. 7.7), loc (Eq. 7.9), schur (Eq. 7.10), delta2, df (= ν_k + 1 − D).
        """
        idx, _ = self._check_query(x_in, in_idx)
        return self.predictive().conditional_parts(idx, x_in.to(self.m.dtype))

    def condition(self, x_in: torch.Tensor, in_idx: Sequence[int]):
        """Conditional predictive p(x̂ᵒ | x̂ⁱ = x_in, X), a Student-t mixture (Eqs. 7.6–7.11).

        Args:
            x_in: (*S, D_in) input points, D_in = len(in_idx).
            in_idx: indices of the input dimensions; the output is the remaining ones, ascending.

        Returns:
            :class:`anticipatory.lfd.distributions.StudentTMixture` with batch shape ``*S`` over the D − D_in
            output dimensions: weights (7.7), dof ν_k + D_in (7.8), mean (7.9) and scale
            (ν_k + δ_k²)/(ν_k + D_in) · S_k (7.10–7.11) with S_k the Schur complement of the scale
            matrix. (The thesis reuses the letter L for scale and precision in 7.9–7.11; this is the
            standard multivariate-t conditional written with scale matrices.)
        """
        idx, _ = self._check_query(x_in, in_idx)
        return self.predictive().condition(idx, x_in.to(self.m.dtype))

    def decompose(self, x_in: torch.Tensor, in_idx: Sequence[int]):
        """Aleatoric and epistemic parts of the conditional predictive (Eqs. 7.12–7.14).

        Eq. (7.11)'s conditional scale is split as
        ``(ν + δ²)/(ν + D_in) · S = ν/(ν + D_in) · S  +  δ²(x_in)/(ν + D_in) · S``
        (aleatoric + epistemic), with S the Schur complement (7.10) and δ² the Mahalanobis distance
        of ``x_in`` to the component's input marginal. Eqs. (7.13)–(7.14) as typeset lack the
        brackets around ``L^oo − L^oi L^ii⁻¹ L^oiᵀ``; the reading here is the one whose parts sum to
        (7.11). Each part is moment-matched to a Gaussian mixture (Section 7.3.2): covariance
        ν^{o|i}/(ν^{o|i} − 2) · part, ν^{o|i} = ν + D_in, same weights (7.7) and means (7.9).

        Args:
            x_in: (*S, D_in) query points; differentiable.
            in_idx: input dimensions.

        Returns:
            (aleatoric, epistemic): two :class:`anticipatory.lfd.distributions.GaussianMixture` with batch shape
            ``*S`` over the output dimensions.

        Raises:
            ValueError: a component has conditional dof ν + D_in ≤ 2 (no finite covariance; raise
                ``degrees_of_freedom_prior`` or use ``prune_below`` to drop empty components).
        """
        from anticipatory.lfd.distributions import Gaussian, GaussianMixture

        parts = self.conditional_parts(x_in, in_idx)
        df_c = parts.df + parts.d_in  # Eq. (7.8), (*S, K)
        if bool((df_c <= 2).any()):
            raise ValueError(
                "a component has conditional degrees of freedom ν + D_in ≤ 2, so its moment-matched "
                "covariance is infinite; raise degrees_of_freedom_prior or set prune_below"
            )
        mm = (df_c / (df_c - 2.0))[..., None, None]  # moment matching ν/(ν − 2), (*S, K, 1, 1)
        aleatoric_cov = mm * parts.aleatoric_scale()  # Eq. (7.13), bracketed reading: ν/(ν+D_in) · S
        epistemic_cov = mm * parts.epistemic_scale()  # Eq. (7.14), bracketed reading: δ²/(ν+D_in) · S
        aleatoric = GaussianMixture(parts.log_weights, Gaussian(parts.loc, cov=aleatoric_cov, validate=False))
        epistemic = GaussianMixture(parts.log_weights, Gaussian(parts.loc, cov=epistemic_cov, validate=False))
        return aleatoric, epistemic

    def conditional_gmm(self, x_in: torch.Tensor, in_idx: Sequence[int]):
        """The conditional predictive (7.6–7.11) moment-matched to a Gaussian mixture (Section 7.3.2).

        Its component covariances are the sums of :meth:`decompose`'s two parts.

        Returns:
            :class:`anticipatory.lfd.distributions.GaussianMixture` with batch shape ``*S``.
        """
        from anticipatory.lfd.distributions import Gaussian, GaussianMixture

        parts = self.conditional_parts(x_in, in_idx)
        df_c = parts.df + parts.d_in
        if bool((df_c <= 2).any()):
            raise ValueError("a component has conditional degrees of freedom ≤ 2 (infinite covariance)")
        cov = (df_c / (df_c - 2.0))[..., None, None] * parts.scale()  # ν/(ν−2) · Eq. (7.11)
        return GaussianMixture(parts.log_weights, Gaussian(parts.loc, cov=cov, validate=False))

    def marginal_log_prob(self, x: torch.Tensor, idx: Sequence[int]) -> torch.Tensor:
        """log p(x̂_idx | X) of the predictive's marginal over ``idx`` at x (*S, len(idx)) → (*S,)."""
        self._require_fit()
        idx = [int(i) for i in idx]
        if x.shape[-1] != len(idx):
            raise ValueError(f"x must have shape (*S, {len(idx)}), got {tuple(x.shape)}")
        check_finite(x, "x")
        return self.predictive().marginal(idx).log_prob(x.to(self.m.dtype))

    def extra_repr(self) -> str:
        k = self.n_fitted_components if self.is_fitted else "unfitted"
        return f"n_components={self.n_components}, weight_prior={self.weight_prior.value}, K={k}"


def affine_bgmm(bgmm: BayesianGMM, scale: torch.Tensor, shift: torch.Tensor) -> BayesianGMM:
    """The posterior of ``x = scale · z + shift`` given a BayesianGMM over ``z`` (scale (D,) > 0).

    A Normal-Wishart posterior is equivariant under an affine change of variables: ``m ↦ A m + b``,
    ``W ↦ A⁻ᵀ W A⁻¹``, with α, β, ν and the mixing weights unchanged (Bishop, PRML 10.2). Every
    quantity downstream (the predictive (7.1)–(7.5), conditioning (7.6)–(7.11) and the split
    (7.12)–(7.14)) is then the one of the model fitted in the original coordinates.
    """
    out = BayesianGMM(bgmm.n_components, weight_prior=bgmm.weight_prior)
    state = {k: v.clone() for k, v in bgmm.state_dict().items()}
    state["m"] = bgmm.m * scale + shift  # (K, D)
    state["W"] = bgmm.W / (scale[:, None] * scale[None, :])  # (K, D, D): A⁻ᵀ W A⁻¹, A = diag(scale)
    out.load_state_dict(state)
    out.fit_info = bgmm.fit_info
    return out
