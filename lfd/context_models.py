"""Context models of Section 7.4.1: the BGMM-ProMP (Ours, Random) and the GP and Conkey19 baselines.

Each model fits ``p(w | s)`` (or a regression context → trajectory) on demonstrations, predicts
the mean trajectory the robot executes for a context and scores contexts for the next query
(larger = ask there first). :mod:`anticipatory.lfd.context_active` runs the active-learning loop over them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

from anticipatory.control.options import Option

__all__ = [
    "Strategy",
    "ContextModel",
    "ModelSetup",
    "Readout",
    "BGMMContextModel",
    "GPContextModel",
    "Conkey19Model",
    "make_model",
    "epistemic_entropy",
]

class Strategy(Option):
    """Which context to ask for next (Section 7.4.1)."""

    OURS = "ours"  #: max epistemic entropy of the BGMM-ProMP (Eqs. 7.19–7.21)
    RANDOM = "random"  #: uniform, same BGMM-ProMP
    GP = "gp"  #: max GP predictive variance (adaptation of [18])
    CONKEY19 = "conkey19"  #: max Mahalanobis distance to the GMM components (adaptation of [19])



# ------------------------------------------------------------------------------------ models
def _as_t(x: np.ndarray | torch.Tensor) -> torch.Tensor:
    if torch.is_tensor(x):
        return x.to(torch.float64)
    return torch.as_tensor(np.asarray(x, dtype=np.float64))


def _check_data(S: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    S = np.asarray(S, dtype=np.float64)
    Y = np.asarray(Y, dtype=np.float64)
    if S.ndim != 2 or Y.ndim != 3 or S.shape[0] != Y.shape[0]:
        raise ValueError(f"contexts must be (N, D_s) and trajectories (N, T, D), got {S.shape} and {Y.shape}")
    if S.shape[0] < 2:
        raise ValueError(f"at least 2 demonstrations are needed, got {S.shape[0]}")
    if not (np.all(np.isfinite(S)) and np.all(np.isfinite(Y))):
        raise ValueError("contexts and trajectories must be finite")
    return S, Y


class ContextModel:
    """Interface of the four strategies' models: fit on demonstrations, predict, score contexts.

    ``fit(S (N, D_s), Y (N, T, D), seed)``; ``trajectory(s (M, D_s)) -> (M, T, D)`` (the mean
    trajectory the robot executes); ``score(s (M, D_s)) -> (M,)`` (larger = ask there first).
    """

    strategy: Strategy

    def fit(self, S: np.ndarray, Y: np.ndarray, seed: int = 0) -> ContextModel:  # pragma: no cover
        raise NotImplementedError

    def trajectory(self, s: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError

    def score(self, s: np.ndarray) -> np.ndarray:  # pragma: no cover
        raise NotImplementedError


def epistemic_entropy(bgmm, s: torch.Tensor, n_context: int, alpha: float = 0.5) -> torch.Tensor:
    """Entropy lower bound of the epistemic part of ``p(w | s)``, Eqs. (7.19)–(7.21).

    Args:
        bgmm: a fitted :class:`anticipatory.lfd.bgmm.BayesianGMM` over ``[s, w]`` (contexts first).
        s: (*S, D_s) contexts; differentiable.
        n_context: ``D_s``.
        alpha: Chernoff α (1/2: Bhattacharyya, as in the thesis).

    Returns:
        (*S,) ``H_lower(p^ep(w | s))``.
    """
    from anticipatory.lfd.entropy import chernoff_entropy_lower_bound

    _, epistemic = bgmm.decompose(s, list(range(n_context)))  # Eq. (7.19): moment-matched GMM
    return chernoff_entropy_lower_bound(epistemic, alpha=alpha)  # Eqs. (7.20)-(7.21)


class ModelSetup(Option):
    """How the BGMM-ProMP of Section 7.4.1 is set up (see :class:`BGMMContextModel`)."""

    __option__ = "setup"

    THESIS = "thesis"  #: scikit-learn's defaults on the raw [s, w] (the thesis read literally)
    STANDARDIZED = "standardized"  #: affine-invariant coordinates and a vague mean prior (default)


class Readout(Option):
    """Which trajectory of the conditional ``p(w | s)`` the robot executes (see :class:`BGMMContextModel`)."""

    __option__ = "readout"

    MEAN = "mean"  #: the mixture mean Σ_k π_k(s) μ_k(s) (GMR; the earlier default)
    MODE = "mode"  #: the mean of the most likely component, argmax_k π_k(s) (Sections 6.2.4–6.2.5)




class BGMMContextModel(ContextModel):
    """BGMM-ProMP of Section 7.4.1; ``score`` is the epistemic entropy (Ours; Random ignores it).

    ``setup="thesis"`` fits scikit-learn's ``BayesianGaussianMixture`` with its defaults on the raw
    ``w̃ = [s, w]`` and the diagonal covariance prior of std ``context_std`` (contexts) and
    ``weight_std`` (weights), as Section 7.4.1 reads. Two of its consequences contradict what the
    section asks of the epistemic uncertainty ("it must be low where demonstrations are"):

    * the mean prior ``N(m | m₀, (β₀ Λ)⁻¹)`` with β₀ = 1 and m₀ = the data mean counts as one
      pseudo-demonstration at the data mean, so a component that holds one demonstration has its
      mean half-way between that demonstration and the data mean: at a demonstrated context near
      the edge of the context space δ² (Eq. 7.14) is then larger than between demonstrations, and
      the learner asks for the same edge again and again;
    * the priors are in the data's units, so the behaviour depends on the scale of the contexts
      and trajectories (radians or degrees, metres or millimetres).

    ``setup="standardized"`` (the default) refines the section's "default hyperparameters" reading:
    the fit runs in affine-invariant coordinates, contexts mapped to the unit box (``context_bounds``,
    the task's context space, else the data range) and weights centred and divided by their pooled
    standard deviation (one scalar, so correlations and relative scales between weights are kept),
    the covariance prior of std 0.1 / 1 then being relative to those scales; the mean precision prior
    is vague (``mean_precision_prior`` β₀ = 1e-3, the non-informative limit of the same conjugate
    prior), so components sit on their demonstrations. The posterior is mapped back exactly
    (:func:`affine_bgmm`), so predictions and entropies are in the task's units.

    ``readout`` is the trajectory executed for a context (Section 7.4 does not say which). With
    ``"mean"`` it is the mean of the conditional mixture (GMR, Eq. 7.9 mixed with the weights 7.7):
    where two components with different pours overlap in context (a tilt returned at different
    times) their average is a trajectory no demonstration resembles, and the closer a trajectory is
    in RMS the better it need not pour (issue 23). ``"mode"`` (the default) is the thesis's own
    readout of a context-conditioned mixture, Section 6.2.5 (refining 6.2.4): "we propose to
    approximate the Gaussian mixture distribution by the most likely component and to use the
    corresponding mean", i.e. μ_{w|s}^{k*} with k* = argmax_k π_k(s) of Eq. (7.7). The entropies,
    the query scores and the epistemic/aleatoric split do not depend on the readout.
    """

    def __init__(self, strategy: Strategy = Strategy.OURS, n_basis: int = 20, n_components: int = 5,
                 context_std: float = 0.1, weight_std: float = 1.0,
                 setup: ModelSetup | str = ModelSetup.STANDARDIZED, mean_precision_prior: float | None = None,
                 context_bounds: np.ndarray | None = None, readout: Readout | str = Readout.MODE) -> None:
        self.strategy = Strategy.parse(strategy, "strategy")
        self.setup = ModelSetup.parse(setup, "setup")
        self.readout = Readout.parse(readout, "readout")
        self.n_basis, self.n_components = int(n_basis), int(n_components)
        self.context_std, self.weight_std = float(context_std), float(weight_std)
        if mean_precision_prior is None:
            mean_precision_prior = 1e-3 if self.setup is ModelSetup.STANDARDIZED else None
        if mean_precision_prior is not None and not (mean_precision_prior > 0 and math.isfinite(mean_precision_prior)):
            raise ValueError(f"mean_precision_prior must be a positive float, got {mean_precision_prior!r}")
        self.mean_precision_prior = mean_precision_prior
        if context_bounds is not None:
            b = np.asarray(context_bounds, dtype=np.float64)
            if b.ndim != 2 or b.shape[1] != 2 or not np.all(b[:, 1] > b[:, 0]):
                raise ValueError(f"context_bounds must be a (D_s, 2) array with low < high, got {b.tolist()}")
            context_bounds = b
        self.context_bounds = context_bounds
        self.promp = None

    def _standardizer(self, S: np.ndarray, W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(scale (D,), shift (D,)) with ``[s, w] = scale · z + shift``."""
        if self.setup is ModelSetup.THESIS:
            return np.ones(S.shape[1] + W.shape[1]), np.zeros(S.shape[1] + W.shape[1])
        if self.context_bounds is not None and self.context_bounds.shape[0] == S.shape[1]:
            lo, width = self.context_bounds[:, 0], self.context_bounds[:, 1] - self.context_bounds[:, 0]
        else:
            lo, width = S.min(0), S.max(0) - S.min(0)
            width = np.where(width > 0, width, 1.0)
        w_mean = W.mean(0)
        w_std = float(np.sqrt(((W - w_mean) ** 2).mean()))  # pooled over demonstrations and weights
        w_std = w_std if w_std > 1e-12 * max(1.0, float(np.abs(W).max())) else 1.0
        scale = np.concatenate([width, np.full(W.shape[1], w_std)])
        shift = np.concatenate([lo, w_mean])
        return scale, shift

    def fit(self, S: np.ndarray, Y: np.ndarray, seed: int = 0) -> BGMMContextModel:
        from anticipatory.lfd.bgmm import BayesianGMM, affine_bgmm
        from anticipatory.lfd.promp import ProMP

        S, Y = _check_data(S, Y)
        self.T, D = Y.shape[1], Y.shape[2]
        self.n_context = S.shape[1]
        # Width h = ((T-1)/M)^2 time steps is ProMP's default (1/M^2 in phase units).
        promp = ProMP(n_dims=D, n_basis=self.n_basis)
        W = promp.weights_from_trajectories(_as_t(Y)).numpy()  # Eq. (6.12), (N, M·D)
        scale, shift = self._standardizer(S, W)
        Z = (np.concatenate([S, W], 1) - shift) / scale  # (N, D_s + M·D)
        prior_std = [self.context_std] * self.n_context + [self.weight_std] * promp.n_weights
        # Every BGMM setting pinned here, so that the library's BayesianGMM defaults never change
        # this model (the thesis: scikit-learn's defaults, Section 7.4.1).
        bg = BayesianGMM(self.n_components, weight_prior="dirichlet_process",
                         mean_precision_prior=self.mean_precision_prior, prior_std=prior_std, max_iter=100, tol=1e-3,
                         reg_covar=1e-6, n_init=1, init_params="kmeans", random_state=int(seed), min_count=0.0)
        bg.fit(_as_t(Z), n_demos=Z.shape[0])
        if self.setup is not ModelSetup.THESIS:
            bg = affine_bgmm(bg, _as_t(scale), _as_t(shift))
        self.promp = promp.adopt_bgmm(bg, self.n_context)
        self.bgmm = bg
        return self

    def mean_weights(self, s: np.ndarray) -> torch.Tensor:
        """ProMP weights ``(M, M_w)`` executed at contexts ``s (M, D_s)`` under :attr:`readout`."""
        parts = self.bgmm.conditional_parts(_as_t(s).reshape(-1, self.n_context), list(range(self.n_context)))
        if self.readout is Readout.MEAN:
            return (torch.softmax(parts.log_weights, -1).unsqueeze(-1) * parts.loc).sum(-2)  # GMR mean, Eq. (7.9)
        # Section 6.2.5: the mean of the most likely component k* = argmax_k π_k(s), Eq. (7.7)
        k = parts.log_weights.argmax(-1)  # (M,)
        return parts.loc.gather(-2, k[:, None, None].expand(-1, 1, parts.loc.shape[-1]))[:, 0]  # (M, M_w)

    def trajectory(self, s: np.ndarray) -> np.ndarray:
        return self.promp.trajectories_from_weights(self.mean_weights(s), self.T).detach().numpy()

    def score(self, s: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return epistemic_entropy(self.bgmm, _as_t(s).reshape(-1, self.n_context), self.n_context).numpy()

    def epistemic_ratio(self, s: np.ndarray) -> np.ndarray:
        """Epistemic-to-aleatoric variance ratio of ``p(w | s)`` at contexts ``s (M, D_s)`` → (M,).

        Per component the split (7.12)–(7.14) of the conditional scale is ``δ²/(ν + D_in) · S``
        (epistemic) against ``ν/(ν + D_in) · S`` (aleatoric); mixed with the conditional weights
        (7.7), ``ρ(s) = Σ_k π_k δ_k² tr S_k / Σ_k π_k ν_k tr S_k``. Scale-free: how much the model's
        ignorance at ``s`` adds to the demonstrations' own variability there. A demonstration at
        ``s`` can remove at most the epistemic part, so a small ``max_s ρ(s)`` says more
        demonstrations are unlikely to change the policy (the stopping rule of
        :func:`anticipatory.lfd.context_active.stopping_point`, beyond the thesis, Section 7.5's outlook).
        """
        with torch.no_grad():
            parts = self.bgmm.conditional_parts(_as_t(s).reshape(-1, self.n_context), list(range(self.n_context)))
            pi = torch.softmax(parts.log_weights, -1)  # (M, K), Eq. (7.7)
            tr = parts.schur.diagonal(dim1=-2, dim2=-1).sum(-1)  # (M, K)
            num = (pi * parts.delta2 * tr).sum(-1)
            den = (pi * parts.df * tr).sum(-1)
            return (num / den).numpy()

    def state_dict(self) -> dict[str, Any]:
        """Tensors of the fitted model (ProMP predictive and BGMM posterior) for ``torch.save``."""
        return {"promp": self.promp.state_dict(), "bgmm": self.bgmm.state_dict()}


class GPContextModel(ContextModel):
    """GP regression context → trajectory (the GP baseline, adaptation of [18], Section 7.4.1).

    Squared-exponential kernel with length scale 1 and output variance 0.1² (the thesis's optimised
    values, kept fixed), one GP per output with a shared kernel (scikit-learn multi-output), zero
    prior mean after removing the demonstrations' mean trajectory, a small observation noise
    ``noise`` (variance) for numerical stability. ``score`` is the predictive variance.
    """

    strategy = Strategy.GP

    def __init__(self, length_scale: float = 1.0, variance: float = 0.1**2, noise: float = 1e-4) -> None:
        self.length_scale, self.variance, self.noise = float(length_scale), float(variance), float(noise)

    def fit(self, S: np.ndarray, Y: np.ndarray, seed: int = 0) -> GPContextModel:
        from sklearn.gaussian_process import GaussianProcessRegressor
        from sklearn.gaussian_process.kernels import RBF, ConstantKernel

        S, Y = _check_data(S, Y)
        self.shape = Y.shape[1:]
        flat = Y.reshape(Y.shape[0], -1)
        self.mean = flat.mean(0)
        kernel = ConstantKernel(self.variance, "fixed") * RBF(self.length_scale, "fixed")
        self.gp = GaussianProcessRegressor(kernel, alpha=self.noise, optimizer=None, normalize_y=False)
        self.gp.fit(S, flat - self.mean)
        return self

    def trajectory(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64).reshape(-1, self.gp.X_train_.shape[1])
        return (self.gp.predict(s) + self.mean).reshape(-1, *self.shape)

    def score(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64).reshape(-1, self.gp.X_train_.shape[1])
        _, std = self.gp.predict(s, return_std=True)
        std = np.asarray(std)
        return (std if std.ndim == 1 else std[:, 0]) ** 2


class Conkey19Model(ContextModel):
    """Adaptation of Conkey & Hermans (2019) to external contexts (the Conkey19 baseline).

    A GMM over ``[s, w]`` grown one demonstration at a time. Each component keeps its own
    demonstrations; its mean is their mean and its covariance the convex combination
    ``δ Σ_prior + (1 − δ) Σ_MLE`` with ``δ = exp(−n_k)`` (the reference implementation's estimate),
    ``Σ_prior`` the diagonal prior of our model (std 0.1 for contexts, 1 for weights). A new
    demonstration joins the nearest component (Mahalanobis distance) if it lies within that
    component's threshold, else it starts a new component. The threshold (Eq. 7 of [19]) is the
    largest Mahalanobis distance of ``n_threshold`` samples of the component once outliers, samples
    farther than β standard deviations from the samples' mean distance, are discarded (β = 3).
    Query score: the Mahalanobis distance in the context space to the nearest component's context
    marginal. Trajectory: GMR with weights proportional to the component sizes.
    """

    strategy = Strategy.CONKEY19

    def __init__(self, n_basis: int = 20, beta: float = 3.0, context_std: float = 0.1, weight_std: float = 1.0,
                 n_threshold: int = 200) -> None:
        self.n_basis, self.beta = int(n_basis), float(beta)
        self.context_std, self.weight_std, self.n_threshold = float(context_std), float(weight_std), int(n_threshold)

    def _component(self, Z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n = Z.shape[0]
        mean = Z.mean(0)
        mle = (Z - mean).T @ (Z - mean) / n
        delta = math.exp(-n)
        return mean, delta * self.prior + (1.0 - delta) * mle

    @staticmethod
    def _maha(z: np.ndarray, mean: np.ndarray, cov: np.ndarray) -> np.ndarray:
        import scipy.linalg as sla

        L = np.linalg.cholesky(cov)  # PD: the prior term δ Σ_prior keeps it so
        d = sla.solve_triangular(L, (np.atleast_2d(z) - mean).T, lower=True)
        return np.sqrt(np.sum(d**2, axis=0))

    def _threshold(self, mean: np.ndarray, cov: np.ndarray, rng: np.random.Generator) -> float:
        x = rng.multivariate_normal(mean, cov, size=self.n_threshold, method="cholesky")
        d = self._maha(x, mean, cov)
        keep = np.abs(d - d.mean()) < self.beta * d.std()  # outlier rejection with beta
        return float(d[keep].max()) if keep.any() else float(d.max())

    def fit(self, S: np.ndarray, Y: np.ndarray, seed: int = 0) -> Conkey19Model:
        from anticipatory.lfd.promp import ProMP

        S, Y = _check_data(S, Y)
        self.T, self.n_context = Y.shape[1], S.shape[1]
        self.promp = ProMP(n_dims=Y.shape[2], n_basis=self.n_basis)
        W = self.promp.weights_from_trajectories(_as_t(Y)).numpy()
        Z = np.concatenate([S, W], 1)
        self.prior = np.diag([self.context_std**2] * self.n_context + [self.weight_std**2] * W.shape[1])
        rng = np.random.default_rng(seed)
        members: list[list[int]] = [[0]]
        for i in range(1, Z.shape[0]):  # incremental, in demonstration order
            params = [self._component(Z[m]) for m in members]
            dist = np.array([self._maha(Z[i], mu, cov)[0] for mu, cov in params])
            k = int(np.argmin(dist))
            if dist[k] <= self._threshold(*params[k], rng):
                members[k].append(i)
            else:
                members.append([i])
        self.members = members
        params = [self._component(Z[m]) for m in members]
        self.means = np.stack([p[0] for p in params])
        self.covs = np.stack([p[1] for p in params])
        self.log_weights = np.log(np.array([len(m) for m in members], dtype=np.float64) / Z.shape[0])
        return self

    def trajectory(self, s: np.ndarray) -> np.ndarray:
        from anticipatory.lfd.distributions import Gaussian, GaussianMixture

        gmm = GaussianMixture(_as_t(self.log_weights), Gaussian(_as_t(self.means), cov=_as_t(self.covs)))
        cond = gmm.condition(list(range(self.n_context)), _as_t(s).reshape(-1, self.n_context))
        w = (cond.weights.unsqueeze(-1) * cond.means).sum(-2)  # GMR mean
        return self.promp.trajectories_from_weights(w, self.T).numpy()

    def score(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64).reshape(-1, self.n_context)
        c = slice(0, self.n_context)
        d = np.stack([self._maha(s, m[c], S[c, c]) for m, S in zip(self.means, self.covs)])  # (K, M)
        return d.min(0)


def make_model(strategy: Strategy | str, n_basis: int = 20, n_components: int = 5,
               setup: ModelSetup | str = ModelSetup.STANDARDIZED,
               context_bounds: np.ndarray | None = None, readout: Readout | str = Readout.MODE) -> ContextModel:
    """The model of a strategy (``ours`` and ``random`` share the BGMM-ProMP, set up as ``setup``
    and read out as ``readout``).

    The GP and Conkey19 baselines keep the thesis's settings in the task's units (Section 7.4.1).
    """
    st = Strategy.parse(strategy, "strategy")
    if st in (Strategy.OURS, Strategy.RANDOM):
        return BGMMContextModel(st, n_basis=n_basis, n_components=n_components, setup=setup,
                                context_bounds=context_bounds, readout=readout)
    if st is Strategy.GP:
        return GPContextModel()
    return Conkey19Model(n_basis=n_basis)
