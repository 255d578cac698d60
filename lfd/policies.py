"""State-feedback control policies p(u | x) learned with a Bayesian GMM (thesis Section 7.2.1).

A :class:`~anticipatory.lfd.bgmm.BayesianGMM` is fitted on joint state-action points ``[x, u]``; the policy is
its conditional predictive p(u | x, X), a Student-t mixture (Eqs. 7.6–7.11). Three ways to act:

- :meth:`BGMMPolicy.mean`: the conditional mean Σ_k π_k(x) m_k(x) (Eqs. 7.7, 7.9),
- :meth:`BGMMPolicy.sample`: a draw from the Student-t mixture,
- :meth:`BGMMPolicy.most_likely`: the highest-density component location (an approximate mode).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from anticipatory.control.options import Option
from anticipatory.lfd.bgmm import BayesianGMM
from anticipatory.lfd.distributions import GaussianMixture, StudentTMixture
from anticipatory.lfd.linalg import check_finite

__all__ = ["ActionMode", "MixturePolicy", "BGMMPolicy", "mixture_mode"]


class ActionMode(Option):
    """How :meth:`BGMMPolicy.act` turns p(u | x) into an action."""

    __option__ = "mode"

    MEAN = "mean"
    SAMPLE = "sample"
    MOST_LIKELY = "most_likely"



def mixture_mode(dist: StudentTMixture | GaussianMixture) -> torch.Tensor:
    """The component location with the highest mixture density → ``(*B, D)``.

    The exact mode of a mixture has no closed form; for well-separated components it lies next to a
    component location, so each location is scored under the whole mixture and the best is kept.
    """
    locs = dist.loc if isinstance(dist, StudentTMixture) else dist.means  # (*B, K, D)
    lp = dist.log_prob(locs.movedim(-2, 0))  # (K, *B)
    best = lp.argmax(0)  # (*B,)
    idx = best[..., None, None].expand(*best.shape, 1, locs.shape[-1])
    return torch.gather(locs, -2, idx).squeeze(-2)


class MixturePolicy(nn.Module):
    """Common interface of mixture policies p(u | x): subclasses implement :meth:`distribution`.

    ``mean``, ``sample``, ``most_likely`` and ``act`` are then defined for any policy whose
    ``distribution(x)`` is a :class:`~anticipatory.lfd.distributions.StudentTMixture` or
    :class:`~anticipatory.lfd.distributions.GaussianMixture` with batch ``*S``.
    """

    def distribution(self, x: torch.Tensor) -> StudentTMixture | GaussianMixture:
        raise NotImplementedError

    def mean(self, x: torch.Tensor) -> torch.Tensor:
        """Mean action (*S, dim_u) = Σ_k π_k(x) m_k(x) (Eqs. 7.7, 7.9)."""
        return self.distribution(x).mean

    def sample(self, x: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """One action per state (*S, dim_u) drawn from p(u | x)."""
        return self.distribution(x).sample(1, generator)[0]

    def most_likely(self, x: torch.Tensor) -> torch.Tensor:
        """The most probable action (*S, dim_u) (see :func:`mixture_mode`)."""
        return mixture_mode(self.distribution(x))

    def act(
        self,
        x: torch.Tensor,
        mode: ActionMode | str = ActionMode.MEAN,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Action (*S, dim_u) by ``mode`` (:class:`ActionMode`)."""
        mode = ActionMode.parse(mode)
        if mode is ActionMode.MEAN:
            return self.mean(x)
        if mode is ActionMode.SAMPLE:
            return self.sample(x, generator)
        return self.most_likely(x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.mean(x)


class BGMMPolicy(MixturePolicy):
    """p(u | x) from a Bayesian GMM on the joint ``[x, u]`` (state first).

    Args:
        bgmm: a fitted :class:`~anticipatory.lfd.bgmm.BayesianGMM` over ``D = dim_x + dim_u`` dimensions.
        dim_x: number of state dimensions (the first ``dim_x`` of the joint).
    """

    def __init__(self, bgmm: BayesianGMM, dim_x: int) -> None:
        super().__init__()
        if not isinstance(bgmm, BayesianGMM):
            raise TypeError(f"bgmm must be a BayesianGMM, got {type(bgmm).__name__}")
        if not bgmm.is_fitted:
            raise ValueError("bgmm must be fitted")
        if not isinstance(dim_x, int) or not 1 <= dim_x < bgmm.dim:
            raise ValueError(f"dim_x must be an int in [1, {bgmm.dim - 1}], got {dim_x!r}")
        self.bgmm = bgmm
        self.dim_x = dim_x
        self.dim_u = bgmm.dim - dim_x

    @classmethod
    def fit(
        cls,
        X: torch.Tensor,
        U: torch.Tensor,
        n_components: int = 5,
        n_demos: int | None = None,
        **bgmm_kwargs: Any,
    ) -> BGMMPolicy:
        """Fit a BGMM on ``[X, U]``; X (N, dim_x), U (N, dim_u) (all demonstrations' time steps)."""
        if not (torch.is_tensor(X) and torch.is_tensor(U)):
            raise TypeError("X and U must be torch tensors")
        if X.dim() != 2 or U.dim() != 2 or X.shape[0] != U.shape[0]:
            raise ValueError(
                f"X (N, dim_x) and U (N, dim_u) must share N, got {tuple(X.shape)}, {tuple(U.shape)}"
            )
        bgmm = BayesianGMM(n_components, **bgmm_kwargs).fit(torch.cat([X, U], -1), n_demos=n_demos)
        return cls(bgmm, X.shape[1])

    @property
    def in_idx(self) -> list[int]:
        return list(range(self.dim_x))

    def _check_x(self, x: torch.Tensor) -> None:
        if not torch.is_tensor(x):
            raise TypeError(f"x must be a torch.Tensor, got {type(x).__name__}")
        if x.dim() < 1 or x.shape[-1] != self.dim_x:
            raise ValueError(f"x must have shape (*S, {self.dim_x}), got {tuple(x.shape)}")
        check_finite(x, "x")

    def distribution(self, x: torch.Tensor) -> StudentTMixture:
        """p(u | x, X) at states x (*S, dim_x): a Student-t mixture with batch ``*S`` (Eq. 7.6)."""
        self._check_x(x)
        return self.bgmm.condition(x, self.in_idx)

    def gmm(self, x: torch.Tensor) -> GaussianMixture:
        """p(u | x, X) moment-matched to a Gaussian mixture (Section 7.3.2), batch ``*S``."""
        self._check_x(x)
        return self.bgmm.conditional_gmm(x, self.in_idx)
