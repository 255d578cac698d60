"""Hierarchical batch LQT in the nullspace of the higher priorities (thesis Section 5.2, Eqs. 5.10–5.13).

Stacked trajectories follow Section 2.2.1: ``x = Sx x0 + Su u`` with ``Sx (*B, N, nx)`` and
``Su (*B, N, M)`` (``N = T nx`` stacked states, ``M = T nu`` stacked controls). The rank decisions
use thresholds at the round-off of the products that are decomposed (``Q⁽ᵏ⁾ Su`` and
``N H N``, see :mod:`anticipatory.control.nullspace.linalg`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from anticipatory.control.nullspace.linalg import (
    matrix_scale,
    nullspace_and_condition,
    pinv,
    quad,
    roundoff_atol,
)
from anticipatory.control.validation import check_nonneg, check_psd, check_tensor

__all__ = ["NullspaceLQTResult", "nullspace_lqt", "check_hierarchy_inputs"]


@dataclass
class NullspaceLQTResult:
    """Result of :func:`nullspace_lqt`.

    Attributes:
        u: ``(*B, M)`` stacked control of the full hierarchy; x: ``(*B, N)`` stacked states.
        u_levels, x_levels: K tensors, the solution after levels ``1..k`` (``u_levels[0]`` is the
            primary batch-LQT solution ``u⁽¹⁾``).
        nullspaces: K-1 projectors ``(*B, M, M)``: ``nullspaces[k-1]`` is the augmented nullspace of
            ``[Q⁽¹⁾Su; ...; Q⁽ᵏ⁾Su]`` in which level ``k+1`` was optimised.
        state_costs: ``(*B, K)`` final ``‖x - μ⁽ᵏ⁾‖²_{Q⁽ᵏ⁾}`` of every level.
    """

    u: torch.Tensor
    x: torch.Tensor
    u_levels: list[torch.Tensor]
    x_levels: list[torch.Tensor]
    nullspaces: list[torch.Tensor]
    state_costs: torch.Tensor


def check_hierarchy_inputs(Sx, Su, x0, Qs, mus, R, q_names=None, mu_names=None):
    """Validate the inputs of :func:`nullspace_lqt` (shapes in its docstring); returns them as tensors.

    ``q_names``/``mu_names`` name the precisions/references in the messages (default ``Qs[k]``, ``mus[k]``).
    """
    Su = check_tensor("Su", Su, 2)
    Sx = check_tensor("Sx", Sx, 2)
    x0 = check_tensor("x0", x0, 1)
    N, M = Su.shape[-2], Su.shape[-1]
    if Sx.shape[-2] != N:
        raise ValueError(f"Sx must have {N} rows like Su, got shape {tuple(Sx.shape)}")
    if x0.shape[-1] != Sx.shape[-1]:
        raise ValueError(f"x0 must have last dimension {Sx.shape[-1]} (columns of Sx), got {tuple(x0.shape)}")
    R = check_tensor("R", R, 2)
    if R.shape[-2:] != (M, M):
        raise ValueError(f"R must have shape (*B, {M}, {M}), got {tuple(R.shape)}")
    check_psd("R", R, strict=True)
    if len(Qs) == 0 or len(Qs) != len(mus):
        raise ValueError(f"Qs and mus must be non-empty lists of equal length, got {len(Qs)} and {len(mus)}")
    qn = q_names or [f"Qs[{k}]" for k in range(len(Qs))]
    mn = mu_names or [f"mus[{k}]" for k in range(len(mus))]
    Qs = [check_tensor(qn[k], Q, 2) for k, Q in enumerate(Qs)]
    mus = [check_tensor(mn[k], mu, 1) for k, mu in enumerate(mus)]
    for k, (Q, mu) in enumerate(zip(Qs, mus)):
        if Q.shape[-2:] != (N, N):
            raise ValueError(f"{qn[k]} must have shape (*B, {N}, {N}), got {tuple(Q.shape)}")
        check_psd(qn[k], Q)
        if mu.shape[-1] != N:
            raise ValueError(f"{mn[k]} must have last dimension {N}, got {tuple(mu.shape)}")
    return Sx, Su, x0, Qs, mus, R


def nullspace_lqt(
    Sx: torch.Tensor,
    Su: torch.Tensor,
    x0: torch.Tensor,
    Qs: Sequence[torch.Tensor],
    mus: Sequence[torch.Tensor],
    R: torch.Tensor,
    damping: float = 0.0,
    rtol: float | None = None,
) -> NullspaceLQTResult:
    """Hierarchical batch LQT with nullspace structure (Section 5.2).

    Level 1 is the batch LQT (2.7) ``u⁽¹⁾ = (Suᵀ Q⁽¹⁾ Su + R)^-1 Suᵀ Q⁽¹⁾ (μ⁽¹⁾ - Sx x0)``.
    Level ``k ≥ 2`` adds ``δu = N y`` with ``N`` the nullspace of the augmented matrix
    ``[Q⁽¹⁾Su; ...; Q⁽ᵏ⁻¹⁾Su]`` (for K = 2, ``N = N_{Q⁽¹⁾Su}`` of (5.10); ``N_{Q Su} = N_{Q^{1/2} Su}``
    since ``Q`` is PSD) and ``y`` from (5.11), whose solution is Eq. (5.13):

        ``δu* = (N (Suᵀ Q⁽ᵏ⁾ Su + R) N)^† (Suᵀ Q⁽ᵏ⁾ (μ⁽ᵏ⁾ - x⁽ᵏ⁻¹⁾) - R u⁽ᵏ⁻¹⁾)``.

    So every state cost ``‖x - μ⁽ʲ⁾‖²_{Q⁽ʲ⁾}``, ``j < k``, is unchanged by level ``k``
    (Definition 1); only the control cost is traded. The augmented nullspace is the natural
    K-level extension of (5.11), in the same way as (5.6) extends (5.5).

    Args:
        Sx: ``(*B, N, nx)``; Su: ``(*B, N, M)`` transfer matrices (2.5); x0: ``(*B, nx)``.
        Qs: K PSD precisions ``(*B, N, N)`` (highest priority first; correlations allowed).
        mus: K stacked references ``(*B, N)``.
        R: ``(*B, M, M)`` positive-definite control precision (used at every level).
        damping, rtol: pseudoinverse/nullspace options (A.7–A.8); the absolute rank thresholds are
            the round-off bounds of the decomposed products (module docstring).

    Returns:
        :class:`NullspaceLQTResult`. Differentiable w.r.t. all tensor inputs (references, precision
        values, x0).
    """
    Sx, Su, x0, Qs, mus, R = check_hierarchy_inputs(Sx, Su, x0, Qs, mus, R)
    damping = check_nonneg("damping", damping)
    x_free = (Sx @ x0.unsqueeze(-1)).squeeze(-1)  # (*B, N)
    Q1, mu1 = Qs[0], mus[0]
    # Eq. (2.7): batch LQT of the primary task
    H1 = Su.mT @ Q1 @ Su + R  # (*B, M, M)
    g1 = (Su.mT @ (Q1 @ (mu1 - x_free).unsqueeze(-1))).squeeze(-1)  # (*B, M)
    u = torch.linalg.solve(H1, g1.unsqueeze(-1)).squeeze(-1)
    x = x_free + (Su @ u.unsqueeze(-1)).squeeze(-1)
    u_levels, x_levels, nulls = [u], [x], []
    A_aug = Q1 @ Su  # (*B, N, M) rows of the augmented "Jacobian" of the state costs
    Su_scale = matrix_scale(Su)  # (*B,)
    Q_scale = matrix_scale(Q1)  # (*B,) the largest ‖Q⁽ʲ⁾‖ so far
    size = max(Su.shape[-2], Su.shape[-1])
    for k in range(1, len(Qs)):
        Qk, muk = Qs[k], mus[k]
        # Eq. (5.10): the rank of [Q⁽¹⁾Su; ...] is decided at the round-off of those products
        atol_A = roundoff_atol(Q_scale * Su_scale, size, Su.dtype)
        N, cond = nullspace_and_condition(A_aug, damping=damping, rtol=rtol, atol=atol_A)  # (*B, M, M), (*B,)
        Hk = Su.mT @ Qk @ Su + R
        gk = (Su.mT @ (Qk @ (muk - x).unsqueeze(-1))).squeeze(-1) - (R @ u.unsqueeze(-1)).squeeze(-1)
        # N H N carries the round-off of H and that of N (≲ M ε κ(A_aug))
        atol_H = roundoff_atol(matrix_scale(Hk), size, Su.dtype, cond=cond)
        Pk = pinv(N @ Hk @ N, damping=0.0, rtol=rtol, atol=atol_H)  # (*B, M, M)
        if damping == 0.0:
            # (N H N)^† = (N H N)^† N for the projector N: projecting g first keeps its (large)
            # components along the fixed directions from meeting the round-off of the inverse
            Pk = Pk @ N
        du = (Pk @ gk.unsqueeze(-1)).squeeze(-1)  # Eq. (5.13)
        u = u + du
        x = x + (Su @ du.unsqueeze(-1)).squeeze(-1)
        u_levels.append(u)
        x_levels.append(x)
        nulls.append(N)
        A_aug = torch.cat([A_aug, Qk @ Su], dim=-2)
        Q_scale = torch.maximum(Q_scale, matrix_scale(Qk))
    costs = torch.stack([quad(x - mu, Q) for Q, mu in zip(Qs, mus)], dim=-1)
    return NullspaceLQTResult(u=u, x=x, u_levels=u_levels, x_levels=x_levels, nullspaces=nulls, state_costs=costs)
