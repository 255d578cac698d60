"""Nullspace feedback controller in system level synthesis (thesis Section 5.4, Eqs. 5.14–5.17).

The primary task is solved by eSLS (Algorithm 4, :mod:`anticipatory.control.sls`); the secondary
task is optimised in the nullspace of the primary one, feedforward (5.16) and feedback column by
column (5.17). The SLS stacking uses the square ``Sx = (I - Z A_d)^-1`` of (4.4) (``Sx (*B, N, N)``).
Rank thresholds are the round-off bounds of the decomposed products (``Q⁽¹⁾ Su`` and ``N H N``,
see :mod:`anticipatory.control.nullspace.linalg`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from anticipatory.control.nullspace.linalg import (
    matrix_scale,
    nullspace_and_condition,
    pinv,
    quad,
    roundoff_atol,
)
from anticipatory.control.nullspace.lqt import check_hierarchy_inputs
from anticipatory.control.sls.core import feedback_from_responses, sls_feedback, trailing_solve
from anticipatory.control.validation import check_nonneg, check_tensor

__all__ = ["NullspaceSLSResult", "nullspace_sls"]


@dataclass
class NullspaceSLSResult:
    """Result of :func:`nullspace_sls` (stacked SLS quantities, Section 4.3.1).

    Attributes:
        Phi_x: ``(*B, N, N)``; Phi_u: ``(*B, M, N)`` closed-loop maps of the hierarchical controller.
        d_x: ``(*B, N)``; d_u: ``(*B, M)`` feedforward plans.
        K: ``(*B, M, N)`` lower block-triangular feedback ``Φu Φx^-1``; k: ``(*B, M)`` with
            ``k = (I - K Su) d_u``; the controller is ``u = K x + k = K (x - d_x) + d_u``.
        Phi_x1, Phi_u1, d_x1, d_u1: the primary (eSLS) solution.
        primary_cost, primary_cost_1: ``(*B,)`` expected primary state cost
            ``‖Φx Σ_w^{1/2}‖²_{Q⁽¹⁾} + ‖d_x - μ⁽¹⁾‖²_{Q⁽¹⁾}`` with and without the secondary task.
        secondary_cost, secondary_cost_1: the same for task 2 (state and control parts).
        F_1: ``(*B, M, N)``, F_2: ``(*B, M, N)``, F_u2: ``(*B, M, M)`` adaptation maps (with
            ``adaptation=True``, else ``None``): ``k = F_1 μ⁽¹⁾ + F_2 μ⁽²⁾ + F_u2 μ_u⁽²⁾``, see :meth:`adapt`.
    """

    Phi_x: torch.Tensor
    Phi_u: torch.Tensor
    d_x: torch.Tensor
    d_u: torch.Tensor
    K: torch.Tensor
    k: torch.Tensor
    Phi_x1: torch.Tensor
    Phi_u1: torch.Tensor
    d_x1: torch.Tensor
    d_u1: torch.Tensor
    primary_cost: torch.Tensor
    primary_cost_1: torch.Tensor
    secondary_cost: torch.Tensor
    secondary_cost_1: torch.Tensor
    F_1: torch.Tensor | None = None
    F_2: torch.Tensor | None = None
    F_u2: torch.Tensor | None = None

    def adapt(self, mu1: torch.Tensor, mu2: torch.Tensor, mu_u2: torch.Tensor | None = None) -> torch.Tensor:
        """Feedforward ``k (*B, M)`` for new references by matrix–vector products (Section 5.4).

        The references enter ``δd_u*`` (5.16) and ``d_u⁽¹⁾`` (A.26) linearly while ``K`` does not
        depend on them, so ``k = (I - K Su) d_u`` is a fixed linear map of ``(μ⁽¹⁾, μ⁽²⁾, μ_u⁽²⁾)``
        (the same observation as Section 4.3.2's adaptation of eSLS).

        Args:
            mu1, mu2: ``(*B, N)`` new stacked references; mu_u2: optional ``(*B, M)``.
        """
        if self.F_1 is None:
            raise ValueError("adapt needs the maps: call nullspace_sls(..., adaptation=True)")
        mu1 = check_tensor("mu1", mu1, 1)
        mu2 = check_tensor("mu2", mu2, 1)
        if mu1.shape[-1] != self.F_1.shape[-1] or mu2.shape[-1] != self.F_2.shape[-1]:
            raise ValueError(f"mu1 and mu2 must have last dimension {self.F_1.shape[-1]}")
        k = (self.F_1 @ mu1.unsqueeze(-1) + self.F_2 @ mu2.unsqueeze(-1)).squeeze(-1)
        if mu_u2 is not None:
            mu_u2 = check_tensor("mu_u2", mu_u2, 1)
            if mu_u2.shape[-1] != self.F_u2.shape[-1]:
                raise ValueError(f"mu_u2 must have last dimension {self.F_u2.shape[-1]}")
            k = k + (self.F_u2 @ mu_u2.unsqueeze(-1)).squeeze(-1)
        return k


def nullspace_sls(
    Sx: torch.Tensor,
    Su: torch.Tensor,
    Q1: torch.Tensor,
    mu1: torch.Tensor,
    Q2: torch.Tensor,
    mu2: torch.Tensor,
    R: torch.Tensor,
    state_dim: int,
    mu_u2: torch.Tensor | None = None,
    sigma_w: torch.Tensor | None = None,
    damping: float = 0.0,
    rtol: float | None = None,
    adaptation: bool = False,
) -> NullspaceSLSResult:
    """Nullspace feedback controller in system level synthesis (Section 5.4).

    Primary: eSLS (Algorithm 4) with ``Q⁽¹⁾, μ⁽¹⁾, R`` (no control reference). Secondary, in the
    nullspace of the primary (Definition 1, here in expectation over ``w``):

    - feedforward, Eq. (5.16): ``δd_u = (N (Suᵀ Q⁽²⁾ Su + R) N)^† (Suᵀ Q⁽²⁾ (μ⁽²⁾ - d_x⁽¹⁾) +
      R (μ_u⁽²⁾ - d_u⁽¹⁾))`` with ``N = N_{Q⁽¹⁾ Su}``. The thesis's (5.16) omits ``R`` inside the
      pseudoinverse although ``J_2(y)`` contains ``‖d_u - μ_u⁽²⁾‖²_R``; we use the minimiser of
      ``J_2(y)`` (with ``R``), which is also what (5.13) gives in the LQT case.
    - feedback, Eq. (5.17), block column ``i``: ``δΦu^i = -(N^i (S_u^{i:ᵀ} Q⁽²ⁱ⁾ S_u^{i:} + R^{i:}) N^i)^†
      (S_u^{i:ᵀ} Q⁽²ⁱ⁾ Φx⁽¹ⁱ⁾ + R^{i:} Φu⁽¹ⁱ⁾)`` with ``N^i = N_{Q⁽¹ⁱ⁾ S_u^{i:}}``; ``Q⁽ʲⁱ⁾`` and ``R^{i:}``
      are the blocks from time ``i`` on (rows and columns), ``S_u^{i:}`` the rows and columns of
      ``Su`` from time ``i`` on. The noise scale ``σ_w^i`` multiplies column ``i`` from the right and
      does not change the minimiser.

    Stacking (Section 4.2, the convention of :mod:`anticipatory.control.sls`): ``x = [x_0 .. x_{T-1}]``,
    ``u = [u_0 .. u_{T-1}]`` (the last control acts on nothing), ``w = [x_0, w_0, ..., w_{T-2}]``,
    ``Φx = Sx + Su Φu``, ``d_x = Su d_u``; ``Sx, Su`` from :func:`anticipatory.control.sls.stacked_transfer_matrices`.
    The primary feedback is :func:`anticipatory.control.sls.sls_feedback` and ``K`` comes from
    :func:`anticipatory.control.sls.feedback_from_responses`.

    Args:
        Sx: ``(*B, N, N)`` with ``N = T·state_dim``, ``Sx = (I - Z A_d)^-1`` (4.4).
        Su: ``(*B, N, M)`` with ``M = T·nu``, ``Su = Sx Z B_d``.
        Q1, Q2: ``(*B, N, N)`` PSD precisions of the primary/secondary task.
        mu1, mu2: ``(*B, N)`` stacked references.
        R: ``(*B, M, M)`` positive definite, block diagonal in time.
        state_dim: ``nx``.
        mu_u2: optional ``(*B, M)`` control reference of the secondary task (default 0).
        sigma_w: optional ``(*B, N)`` noise standard deviations for the reported expected costs
            (default 1).
        damping, rtol: nullspace/pseudoinverse options (absolute thresholds: module docstring).
        adaptation: also return the maps ``F_1, F_2, F_u2`` of :meth:`NullspaceSLSResult.adapt`.

    Returns:
        :class:`NullspaceSLSResult`. Differentiable w.r.t. the references and precision values.
    """
    Sx = check_tensor("Sx", Sx, 2)
    Su = check_tensor("Su", Su, 2)
    N_, M_ = Su.shape[-2], Su.shape[-1]
    if Sx.shape[-2:] != (N_, N_):
        raise ValueError(f"Sx must be square (*B, {N_}, {N_}) for SLS, got {tuple(Sx.shape)}")
    if not isinstance(state_dim, int) or state_dim < 1 or N_ % state_dim != 0:
        raise ValueError(f"state_dim must be a positive int dividing {N_}, got {state_dim!r}")
    T = N_ // state_dim
    if M_ % T != 0:
        raise ValueError(f"Su must have T·nu columns with T={T}, got {M_}")
    nx, nu = state_dim, M_ // T
    _, _, _, Qs, mus, R = check_hierarchy_inputs(
        Sx, Su, Sx.new_zeros(N_), [Q1, Q2], [mu1, mu2], R, ["Q1", "Q2"], ["mu1", "mu2"]
    )
    Q1, Q2 = Qs
    mu1, mu2 = mus
    damping = check_nonneg("damping", damping)
    if mu_u2 is None:
        mu_u2 = Su.new_zeros(M_)
    mu_u2 = check_tensor("mu_u2", mu_u2, 1)
    if mu_u2.shape[-1] != M_:
        raise ValueError(f"mu_u2 must have last dimension {M_}, got {tuple(mu_u2.shape)}")
    if sigma_w is None:
        sigma_w = Su.new_ones(N_)
    sigma_w = check_tensor("sigma_w", sigma_w, 1)
    if sigma_w.shape[-1] != N_:
        raise ValueError(f"sigma_w must have last dimension {N_}, got {tuple(sigma_w.shape)}")
    batch = torch.broadcast_shapes(
        Sx.shape[:-2],
        Su.shape[:-2],
        Q1.shape[:-2],
        Q2.shape[:-2],
        R.shape[:-2],
        mu1.shape[:-1],
        mu2.shape[:-1],
    )
    Sx = Sx.expand(*batch, N_, N_)
    Su = Su.expand(*batch, N_, M_)
    Q1 = Q1.expand(*batch, N_, N_)
    Q2 = Q2.expand(*batch, N_, N_)
    R = R.expand(*batch, M_, M_)
    mv = lambda A, v: (A @ v.unsqueeze(-1)).squeeze(-1)  # noqa: E731

    # --- primary eSLS, Algorithm 4: feedback by the column-wise SLS solve (A.22)-(A.23) of
    # anticipatory.control.sls, feedforward (A.26)-(A.27) from the same trailing Cholesky factor of Suᵀ Q⁽¹⁾ Su + R.
    fb = sls_feedback(Sx, Su, Q1, R, nx, nu, validate=False)
    Phi_u1, Phi_x1 = fb.Phi_u, fb.Phi_x
    d_u1 = trailing_solve(fb.U.expand(*batch, M_, M_), mv(Su.mT @ Q1, mu1).unsqueeze(-1)).squeeze(-1)
    d_x1 = mv(Su, d_u1)
    Phi_u = Phi_u1
    for i in range(T):
        r0, c0 = i * nx, i * nu
        Sui = Su[..., r0:, c0:]  # (*B, N-r0, M-c0)  S_u^{i:}
        Q1i, Q2i = Q1[..., r0:, r0:], Q2[..., r0:, r0:]
        Ri = R[..., c0:, c0:]
        P1 = Phi_u1[..., c0:, r0 : r0 + nx]  # (*B, M-c0, nx)  Φu⁽¹ⁱ⁾, Eq. (A.22)
        Px1 = Phi_x1[..., r0:, r0 : r0 + nx]  # (*B, N-r0, nx)  Φx⁽¹ⁱ⁾, Eq. (A.23)
        # Eq. (5.17): feedback in the nullspace of Q⁽¹ⁱ⁾ S_u^{i:}
        size_i = max(Sui.shape[-2], Sui.shape[-1])
        atol_i = roundoff_atol(matrix_scale(Q1i) * matrix_scale(Sui), size_i, Su.dtype)
        Ni, cond_i = nullspace_and_condition(Q1i @ Sui, damping=damping, rtol=rtol, atol=atol_i)
        H2i = Sui.mT @ Q2i @ Sui + Ri
        Hi = Ni @ H2i @ Ni
        atol_Hi = roundoff_atol(matrix_scale(H2i), size_i, Su.dtype, cond=cond_i)
        Pi = pinv(Hi, rtol=rtol, atol=atol_Hi)
        if damping == 0.0:
            Pi = Pi @ Ni  # = Pi for the projector Ni; projects the right-hand side first (see nullspace_lqt)
        dP = -Pi @ (Sui.mT @ Q2i @ Px1 + Ri @ P1)
        Phi_u = _set_block(Phi_u, c0, r0, nx, P1 + dP)
    Phi_x = Sx + Su @ Phi_u  # Eq. (4.4)
    # Eq. (5.16): feedforward in N = N_{Q⁽¹⁾ Su}
    size = max(N_, M_)
    atol_1 = roundoff_atol(matrix_scale(Q1) * matrix_scale(Su), size, Su.dtype)
    N, cond_1 = nullspace_and_condition(Q1 @ Su, damping=damping, rtol=rtol, atol=atol_1)
    H2full = Su.mT @ Q2 @ Su + R
    H2 = N @ H2full @ N
    g2 = mv(Su.mT @ Q2, mu2 - d_x1) + mv(R, mu_u2 - d_u1)
    H2p = pinv(H2, rtol=rtol, atol=roundoff_atol(matrix_scale(H2full), size, Su.dtype, cond=cond_1))
    if damping == 0.0:
        H2p = H2p @ N  # = H2p for the projector N; projects the right-hand sides first (see nullspace_lqt)
    d_u = d_u1 + mv(H2p, g2)
    d_x = mv(Su, d_u)
    # K = Φu Φx^-1 (Φx is lower block triangular with identity diagonal blocks): solve, not invert
    K = feedback_from_responses(Phi_x, Phi_u)
    k = d_u - mv(K @ Su, d_u)  # k = (I - K Su) d_u
    F_1 = F_2 = F_u2 = None
    if adaptation:
        # d_u⁽¹⁾ = G_1 μ⁽¹⁾ with G_1 = H_1^-1 Suᵀ Q⁽¹⁾; d_u = [G_1 - P (Suᵀ Q⁽²⁾ Su + R) G_1] μ⁽¹⁾
        # + P Suᵀ Q⁽²⁾ μ⁽²⁾ + P R μ_u⁽²⁾ with P = (N (Suᵀ Q⁽²⁾ Su + R) N)^†, and k = (I - K Su) d_u.
        G1 = trailing_solve(fb.U.expand(*batch, M_, M_), Su.mT @ Q1)  # (*B, M, N)
        IKS = torch.eye(M_, dtype=Su.dtype, device=Su.device) - K @ Su  # (*B, M, M)
        F_1 = IKS @ (G1 - H2p @ (H2full @ G1))
        F_2 = IKS @ (H2p @ (Su.mT @ Q2))
        F_u2 = IKS @ (H2p @ R)

    def exp_cost(Px, dx, Q, mu):
        Pw = Px * sigma_w.unsqueeze(-2)  # (*B, N, N) Φx Σ_w^{1/2}
        return (Pw * (Q @ Pw)).sum((-2, -1)) + quad(dx - mu, Q)

    def exp_ucost(Pu, du):
        Pw = Pu * sigma_w.unsqueeze(-2)
        return (Pw * (R @ Pw)).sum((-2, -1)) + quad(du - mu_u2, R)

    return NullspaceSLSResult(
        Phi_x=Phi_x,
        Phi_u=Phi_u,
        d_x=d_x,
        d_u=d_u,
        K=K,
        k=k,
        Phi_x1=Phi_x1,
        Phi_u1=Phi_u1,
        d_x1=d_x1,
        d_u1=d_u1,
        primary_cost=exp_cost(Phi_x, d_x, Q1, mu1),
        primary_cost_1=exp_cost(Phi_x1, d_x1, Q1, mu1),
        secondary_cost=exp_cost(Phi_x, d_x, Q2, mu2) + exp_ucost(Phi_u, d_u),
        secondary_cost_1=exp_cost(Phi_x1, d_x1, Q2, mu2) + exp_ucost(Phi_u1, d_u1),
        F_1=F_1,
        F_2=F_2,
        F_u2=F_u2,
    )


def _set_block(P: torch.Tensor, r0: int, c0: int, width: int, block: torch.Tensor) -> torch.Tensor:
    """Out-of-place ``P[..., r0:, c0:c0+width] = block`` (keeps autograd simple)."""
    pad_top = P.new_zeros(*P.shape[:-2], r0, width)
    col = torch.cat([pad_top, block], dim=-2)  # (*B, rows, width)
    left = P[..., :, :c0]
    right = P[..., :, c0 + width :]
    return torch.cat([left, col, right], dim=-1)
