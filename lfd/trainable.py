"""Trainable modes of the movement models and policies: ``nn.Parameter`` s for ``torch.optim``.

The fitted models of :mod:`anticipatory.lfd.promp`, :mod:`anticipatory.lfd.policies` and
:mod:`anticipatory.lfd.poe` keep their state in
buffers (a fit is a closed form or scikit-learn's VB-EM, not gradient descent). To train them
through a downstream loss — e.g. a task cost computed on a controller's trajectory (Section 8.3's
outlook) — wrap them here. The fitted values load into the wrappers (the fit stays the
initialiser) and everything downstream (conditioning, products, the controllers of
:mod:`control`) is differentiable in the parameters:

=========================  ==========================================================================
wrapper                    parameters
=========================  ==========================================================================
:class:`TrainableProMP`    weight means ``(K, Dz)``, covariances ``(K, Dz, Dz)`` (log-Cholesky),
                           mixture logits ``(K,)``; Student-t dof and σ² stay buffers
:class:`TrainableBGMMPolicy`  predictive locations ``(K, D)``, scales (log-Cholesky), logits ``(K,)``
                           of the joint Student-t mixture p(x, u); dof stay buffers
:class:`TrainableLQTExpert`  target ``(nx,)``, tracking precision Q (``S Sᵀ``, PSD), control
                           precision R (log-Cholesky, PD), log-temperature
:class:`TrainablePoEPolicy`  those of its policy and expert
=========================  ==========================================================================

Covariances use :mod:`torch.nn.utils.parametrize`: the stored (unconstrained) tensor is
``parametrizations.<name>.original``, a lower-triangular matrix whose diagonal is the log of the
Cholesky factor's diagonal, so every optimiser step gives a symmetric positive-definite matrix.
``state_dict`` round-trips through :meth:`from_state_dict` (``torch.load(..., weights_only=True)``),
and ``.to(device, dtype)`` moves every parameter and buffer.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn.utils import parametrize

from anticipatory.control.lqt import stationary_lqt
from anticipatory.lfd.distributions import Gaussian, GaussianMixture, StudentTMixture
from anticipatory.lfd.linalg import safe_cholesky, sym
from anticipatory.lfd.poe import check_lqt_tensors, product_of_experts
from anticipatory.lfd.policies import BGMMPolicy, MixturePolicy
from anticipatory.lfd.promp import ProMP, WeightModel

__all__ = [
    "LogCholesky",
    "PSDSquareRoot",
    "TrainableProMP",
    "TrainableBGMMPolicy",
    "TrainableLQTExpert",
    "TrainablePoEPolicy",
    "gaussian_kl",
]


# ----------------------------------------------------------------------------- parametrizations
class LogCholesky(nn.Module):
    """``C = L Lᵀ`` with ``L = tril(X, −1) + diag(exp(diag X))``: any real ``X (*, D, D)`` gives an SPD
    ``C``. ``right_inverse`` maps an SPD matrix to its ``X`` (so fitted values load exactly)."""

    def forward(self, X: torch.Tensor) -> torch.Tensor:
        L = torch.tril(X, -1) + torch.diag_embed(torch.exp(torch.diagonal(X, dim1=-2, dim2=-1)))
        return L @ L.transpose(-1, -2)

    def right_inverse(self, C: torch.Tensor) -> torch.Tensor:
        L = safe_cholesky(sym(C), name="covariance")
        return torch.tril(L, -1) + torch.diag_embed(torch.log(torch.diagonal(L, dim1=-2, dim2=-1)))


class PSDSquareRoot(nn.Module):
    """``M = S Sᵀ`` with ``S`` unconstrained: PSD, singular matrices allowed (a tracking precision
    with zero velocity weight). ``right_inverse`` is the symmetric square root."""

    def forward(self, S: torch.Tensor) -> torch.Tensor:
        return S @ S.transpose(-1, -2)

    def right_inverse(self, M: torch.Tensor) -> torch.Tensor:
        vals, vecs = torch.linalg.eigh(sym(M))
        if bool((vals < -1e-9 * vals.abs().max().clamp_min(1.0)).any()):
            raise ValueError("the matrix must be positive semi-definite")
        return (vecs * vals.clamp_min(0.0).sqrt().unsqueeze(-2)) @ vecs.transpose(-1, -2)


def gaussian_kl(mean0: torch.Tensor, cov0: torch.Tensor, mean1: torch.Tensor, cov1: torch.Tensor,
                floor: float = 0.0) -> torch.Tensor:
    """``KL(N(mean0, cov0 + δI) ‖ N(mean1, cov1 + δI))`` for ``(*B, D)`` means and ``(*B, D, D)``
    covariances → ``(*B,)``, with ``δ = floor · tr(cov1)/D`` (``floor = 0``: the exact KL).

    Why the floor: a covariance fitted to N demonstrations of an ``M·D``-dimensional weight vector
    has rank at most ``N − 1`` (7 LASA demonstrations: rank 6 of 40), so the exact KL to it is
    infinite (numerically ~1e8 per unit², the ridge) for any move of ``mean0`` off its support and
    an optimiser regularised by it cannot move at all. Adding the same isotropic ``δI`` to both
    covariances is the KL between the two distributions each blurred by the same noise
    ``N(0, δI)``: a lower bound of the exact KL (data-processing inequality), zero exactly when
    the two Gaussians agree, the exact KL as ``δ → 0``, and finite (``‖Δm‖²/2δ`` off the support).
    ``δ`` is relative to ``cov1``'s mean variance, so it does not depend on the data's units.
    """
    if not (isinstance(floor, (int, float)) and math.isfinite(floor) and floor >= 0):
        raise ValueError(f"floor must be a non-negative finite float, got {floor!r}")
    if floor > 0:
        D1 = cov1.shape[-1]
        eye = torch.eye(D1, dtype=cov1.dtype, device=cov1.device)
        delta = floor * torch.diagonal(cov1, dim1=-2, dim2=-1).sum(-1) / D1  # (*B,)
        cov0 = cov0 + delta.detach()[..., None, None] * eye
        cov1 = cov1 + delta.detach()[..., None, None] * eye
    L1 = safe_cholesky(cov1, name="cov1")
    L0 = safe_cholesky(cov0, name="cov0")
    D = mean0.shape[-1]
    M = torch.linalg.solve_triangular(L1, L0, upper=False)  # L1⁻¹ L0
    d = torch.linalg.solve_triangular(L1, (mean1 - mean0).unsqueeze(-1), upper=False).squeeze(-1)
    diag1, diag0 = torch.diagonal(L1, dim1=-2, dim2=-1), torch.diagonal(L0, dim1=-2, dim2=-1)
    logdet = 2 * (torch.log(diag1).sum(-1) - torch.log(diag0).sum(-1))
    return 0.5 * ((M**2).sum((-1, -2)) + (d**2).sum(-1) - D + logdet)


def _config_promp(cfg: dict) -> ProMP:
    return ProMP(
        int(cfg["n_dims"]),
        int(cfg["n_basis"]),
        width=float(cfg["width"]),
        duration=float(cfg["duration"]),
        normalized=bool(cfg["normalized"]),
        ridge=float(cfg["ridge"]),
    )


# ----------------------------------------------------------------------------- ProMP
class TrainableProMP(nn.Module):
    """A fitted :class:`~anticipatory.lfd.promp.ProMP` whose weight distribution is trainable.

    Args:
        promp: a fitted ProMP without batch dimensions (``means (K, Dz)``); its configuration and
            fitted values are copied.

    :meth:`promp` returns a plain :class:`~anticipatory.lfd.promp.ProMP` whose state tensors are differentiable
    functions of the parameters, so its whole API (``mean_trajectory``, ``condition_on_viapoint``,
    ``condition_on_context``, ``log_likelihood`` …) carries gradients.
    """

    df: torch.Tensor
    noise_var: torch.Tensor

    def __init__(self, promp: ProMP) -> None:
        super().__init__()
        if not isinstance(promp, ProMP):
            raise TypeError(f"promp must be a ProMP, got {type(promp).__name__}")
        if not promp.is_fitted:
            raise ValueError("promp must be fitted (call fit() first)")
        if promp.means.dim() != 2:
            raise ValueError(f"promp must have no batch dimensions, got means of shape {tuple(promp.means.shape)}")
        self._cfg = promp.get_extra_state()
        self.means = nn.Parameter(promp.means.detach().clone())
        self.covs = nn.Parameter(sym(promp.covs.detach().clone()))
        parametrize.register_parametrization(self, "covs", LogCholesky())
        self.logits = nn.Parameter(promp.log_weights.detach().clone())
        self.register_buffer("df", promp.df.detach().clone())
        self.register_buffer("noise_var", promp.noise_var.detach().clone())

    # -- state
    def get_extra_state(self) -> dict:
        return dict(self._cfg)

    def set_extra_state(self, state: dict) -> None:
        self._cfg = dict(state)

    @classmethod
    def from_state_dict(cls, state: dict) -> TrainableProMP:
        """Rebuild from :meth:`state_dict` (e.g. ``torch.load(path, weights_only=True)``)."""
        cfg = state["_extra_state"]
        K, Dz = state["means"].shape
        p = _config_promp(cfg)
        dt = state["means"].dtype
        p.weight_model = WeightModel.parse(cfg["weight_model"])
        p.n_context = int(cfg["n_context"])
        eye = torch.eye(Dz, dtype=dt).expand(K, Dz, Dz).clone()
        p.log_weights, p.means, p.covs = torch.zeros(K, dtype=dt), torch.zeros(K, Dz, dtype=dt), eye
        p.df = state["df"].clone()
        p.noise_var = state["noise_var"].clone()
        out = cls(p)
        out.load_state_dict(state)
        return out

    # -- views
    @property
    def n_dims(self) -> int:
        return int(self._cfg["n_dims"])

    @property
    def n_context(self) -> int:
        return int(self._cfg["n_context"])

    @property
    def log_weights(self) -> torch.Tensor:
        """Normalised ``log π (K,)`` = ``log_softmax(logits)``."""
        return torch.log_softmax(self.logits, -1)

    def promp(self) -> ProMP:
        """The ProMP with the current (differentiable) weight distribution."""
        template = _config_promp(self._cfg).to(self.means.device)
        template.weight_model = WeightModel.parse(self._cfg["weight_model"])
        template.n_context = self.n_context
        template.noise_var = self.noise_var
        df = self.df if self.df.numel() else None
        # _with_state builds a new ProMP holding these tensors (graph intact) as its state.
        return template._with_state(self.log_weights, self.means, self.covs, df, self.n_context)

    def forward(self, n_steps: int) -> torch.Tensor:
        """Mean trajectory ``(T, D)`` of the current model."""
        return self.promp().mean_trajectory(n_steps)

    def weight_gaussian(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Moment-matched mean ``(Dz,)`` and covariance ``(Dz, Dz)`` of the (joint) weight mixture
        (a Student-t component's covariance is ``ν/(ν−2)`` times its scale)."""
        w = torch.softmax(self.logits, -1)
        covs = self.covs
        if self.df.numel():
            covs = (self.df / (self.df - 2.0))[:, None, None] * covs
        mean = (w[:, None] * self.means).sum(0)
        d = self.means - mean
        cov = (w[:, None, None] * (covs + d.unsqueeze(-1) * d.unsqueeze(-2))).sum(0)
        return mean, sym(cov)


# ----------------------------------------------------------------------------- BGMM policy
class TrainableBGMMPolicy(MixturePolicy):
    """A :class:`~anticipatory.lfd.policies.BGMMPolicy` with its posterior predictive (the joint Student-t mixture
    over ``[x, u]``, Eqs. 7.1–7.5) as trainable parameters; p(u | x) is its conditional (7.6–7.11).

    Args:
        policy: a fitted :class:`~anticipatory.lfd.policies.BGMMPolicy` (its BGMM's predictive is copied).
    """

    df: torch.Tensor

    def __init__(self, policy: BGMMPolicy) -> None:
        super().__init__()
        if not isinstance(policy, BGMMPolicy):
            raise TypeError(f"policy must be a BGMMPolicy, got {type(policy).__name__}")
        log_w, loc, scale, df = policy.bgmm.predictive_params()
        self.dim_x, self.dim_u = int(policy.dim_x), int(policy.dim_u)
        self.loc = nn.Parameter(loc.detach().clone())
        self.scale = nn.Parameter(sym(scale.detach().clone()))
        parametrize.register_parametrization(self, "scale", LogCholesky())
        self.logits = nn.Parameter(log_w.detach().clone())
        self.register_buffer("df", df.detach().clone())

    def get_extra_state(self) -> dict:
        return {"dim_x": self.dim_x, "dim_u": self.dim_u}

    def set_extra_state(self, state: dict) -> None:
        self.dim_x, self.dim_u = int(state["dim_x"]), int(state["dim_u"])

    @classmethod
    def from_state_dict(cls, state: dict) -> TrainableBGMMPolicy:
        """Rebuild from :meth:`state_dict`."""
        obj = cls.__new__(cls)
        MixturePolicy.__init__(obj)
        K, D = state["loc"].shape
        dt = state["loc"].dtype
        obj.dim_x, obj.dim_u = int(state["_extra_state"]["dim_x"]), int(state["_extra_state"]["dim_u"])
        obj.loc = nn.Parameter(torch.zeros(K, D, dtype=dt))
        obj.scale = nn.Parameter(torch.eye(D, dtype=dt).expand(K, D, D).clone())
        parametrize.register_parametrization(obj, "scale", LogCholesky())
        obj.logits = nn.Parameter(torch.zeros(K, dtype=dt))
        obj.register_buffer("df", torch.ones(K, dtype=dt))
        obj.load_state_dict(state)
        return obj

    @property
    def in_idx(self) -> list[int]:
        return list(range(self.dim_x))

    def joint(self) -> StudentTMixture:
        """The joint predictive p(x, u) (batch ``()``)."""
        return StudentTMixture(torch.log_softmax(self.logits, -1), self.loc, self.df, scale=self.scale, validate=False)

    _check_x = BGMMPolicy._check_x  # the same state check as the fitted policy

    def distribution(self, x: torch.Tensor) -> StudentTMixture:
        """p(u | x) at states x (*S, dim_x): a Student-t mixture with batch ``*S`` (Eq. 7.6)."""
        self._check_x(x)
        return self.joint().condition(self.in_idx, x.to(self.loc.dtype))

    def gmm(self, x: torch.Tensor) -> GaussianMixture:
        """p(u | x) moment-matched to a Gaussian mixture (Section 7.3.2), batch ``*S``."""
        self._check_x(x)
        parts = self.joint().conditional_parts(self.in_idx, x.to(self.loc.dtype))
        df_c = parts.df + parts.d_in
        if bool((df_c <= 2).any()):
            raise ValueError("a component has conditional degrees of freedom ≤ 2 (infinite covariance)")
        cov = (df_c / (df_c - 2.0))[..., None, None] * parts.scale()
        return GaussianMixture(parts.log_weights, Gaussian(parts.loc, cov=cov, validate=False))

    def log_prob(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Joint log-density log p(x, u) of state-action pairs (*S, dim_x), (*S, dim_u) → (*S,)."""
        return self.joint().log_prob(torch.cat([x, u], -1).to(self.loc.dtype))


# ----------------------------------------------------------------------------- LQT expert and PoE
class TrainableLQTExpert(nn.Module):
    """:class:`~anticipatory.lfd.poe.LQTExpert` with trainable target, precisions and temperature.

    ``N(u | K x + k, τ (R + BᵀPB)⁻¹)`` of the stationary tracker of ``x_{t+1} = A x + B u``; ``K, k, P``
    are recomputed (differentiably, :func:`anticipatory.control.lqt.stationary_lqt`) at each call.

    Args:
        A: (nx, nx), B: (nx, nu) (buffers); Q: (nx, nx) PSD; R: (nu, nu) PD; target: (nx,);
        temperature: τ > 0.
    """

    A: torch.Tensor
    B: torch.Tensor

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
        nx, nu = B.shape
        if Q.shape != (nx, nx) or R.shape != (nu, nu) or target.shape != (nx,):
            raise ValueError(f"need Q ({nx}, {nx}), R ({nu}, {nu}), target ({nx},); got {tuple(Q.shape)}, "
                             f"{tuple(R.shape)}, {tuple(target.shape)}")  # fmt: skip
        if not (temperature > 0 and math.isfinite(temperature)):
            raise ValueError(f"temperature must be positive, got {temperature!r}")
        self.register_buffer("A", A.detach().clone())
        self.register_buffer("B", B.detach().clone())
        self.Q = nn.Parameter(sym(Q.detach().clone()))
        parametrize.register_parametrization(self, "Q", PSDSquareRoot())
        self.R = nn.Parameter(sym(R.detach().clone()))
        parametrize.register_parametrization(self, "R", LogCholesky())
        self.target = nn.Parameter(target.detach().clone())
        self.log_temperature = nn.Parameter(torch.tensor(math.log(temperature), dtype=target.dtype))

    @classmethod
    def from_state_dict(cls, state: dict) -> TrainableLQTExpert:
        A, B = state["A"], state["B"]
        nx, nu = B.shape
        dt = A.dtype
        obj = cls(A, B, torch.eye(nx, dtype=dt), torch.eye(nu, dtype=dt), torch.zeros(nx, dtype=dt))
        obj.load_state_dict(state)
        return obj

    @property
    def dim_x(self) -> int:
        return int(self.B.shape[0])

    @property
    def dim_u(self) -> int:
        return int(self.B.shape[1])

    def tracker(self):
        """The stationary LQT ``(K, k, P, p)`` at the current parameters."""
        return stationary_lqt(self.A, self.B, self.Q, self.R, self.target)

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """``K x + k`` for x (*S, nx) → (*S, nu)."""
        if not torch.is_tensor(x) or x.shape[-1] != self.dim_x:
            raise ValueError(f"x must be a tensor of shape (*S, {self.dim_x})")
        res = self.tracker()
        return x.to(res.K.dtype) @ res.K.T + res.k

    def distribution(self, x: torch.Tensor) -> Gaussian:
        """``N(u | K x + k, τ (R + BᵀPB)⁻¹)`` with batch ``*S``."""
        if not torch.is_tensor(x) or x.shape[-1] != self.dim_x:
            raise ValueError(f"x must be a tensor of shape (*S, {self.dim_x})")
        res = self.tracker()
        m = x.to(res.K.dtype) @ res.K.T + res.k
        H = sym(self.R + self.B.T @ res.P @ self.B)
        eye = torch.eye(self.dim_u, dtype=H.dtype, device=H.device)
        cov = torch.exp(self.log_temperature) * sym(torch.cholesky_solve(eye, safe_cholesky(H, name="R + BᵀPB")))
        return Gaussian(m, cov=cov.expand(*m.shape, m.shape[-1]), validate=False)


class TrainablePoEPolicy(MixturePolicy):
    """``p(u | x) ∝ p_BGMM(u | x) · p_LQT(u | x)`` (Section 7.2.2) with both experts trainable.

    Args:
        policy: a :class:`TrainableBGMMPolicy` (or a fitted :class:`~anticipatory.lfd.policies.BGMMPolicy`, wrapped).
        expert: a :class:`TrainableLQTExpert` on the same state and action.
    """

    def __init__(self, policy: TrainableBGMMPolicy | BGMMPolicy, expert: TrainableLQTExpert) -> None:
        super().__init__()
        if isinstance(policy, BGMMPolicy):
            policy = TrainableBGMMPolicy(policy)
        if not isinstance(policy, TrainableBGMMPolicy):
            raise TypeError(f"policy must be a (Trainable)BGMMPolicy, got {type(policy).__name__}")
        if not isinstance(expert, TrainableLQTExpert):
            raise TypeError(f"expert must be a TrainableLQTExpert, got {type(expert).__name__}")
        if expert.dim_x != policy.dim_x or expert.dim_u != policy.dim_u:
            raise ValueError(f"expert acts on (x: {expert.dim_x}, u: {expert.dim_u}) but the policy on "
                             f"(x: {policy.dim_x}, u: {policy.dim_u})")  # fmt: skip
        self.policy = policy
        self.expert = expert
        self.dim_x, self.dim_u = policy.dim_x, policy.dim_u

    def distribution(self, x: torch.Tensor) -> GaussianMixture:
        """The product mixture at states x (*S, dim_x), batch ``*S``."""
        return product_of_experts(self.policy.gmm(x), self.expert.distribution(x))

    gmm = distribution
