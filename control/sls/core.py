"""Stacked system and the column-by-column SLS solve (thesis Section 4.2, Appendix A.3), dense.

The public entry points live in :mod:`anticipatory.control.sls` (which re-exports everything here).

Stacking convention (Section 4.2, Eq. 4.1)
------------------------------------------
A horizon of ``N`` time steps ``t = 0..N-1`` (the thesis's ``T + 1``):

* ``x = [x_0; x_1; ...; x_{N-1}]`` (``N*nx``), ``u = [u_0; ...; u_{N-1}]`` (``N*nu``) and
  ``w = [x_0; w_0; ...; w_{N-2}]`` (``N*nx``): the initial state is the first disturbance.
* ``x = Z A_d x + Z B_d u + w`` with the delay operator ``Z`` (identity blocks on the first block
  sub-diagonal), ``A_d = blkdiag(A_0..A_{N-1})``, ``B_d = blkdiag(B_0..B_{N-1})``. ``A_{N-1}`` and
  ``B_{N-1}`` are multiplied by zero rows of ``Z`` and never needed, so the dynamics are given for
  ``t = 0..N-2`` only: ``A`` ``(*B, N-1, nx, nx)`` (time-varying) or ``(*B, nx, nx)`` with
  ``horizon=N``; the last control ``u_{N-1}`` acts on nothing (its precision keeps it at ``u_d``).
* ``Sx = (I - Z A_d)^{-1}`` ``(*B, N*nx, N*nx)`` and ``Su = Sx Z B_d`` ``(*B, N*nx, N*nu)`` (4.4),
  built by the block recursion of Section 2.2.1 (:func:`stacked_transfer_matrices`), never by an
  inverse.
* Precisions are full stacked matrices ``Q`` ``(*B, N*nx, N*nx)`` (off-diagonal blocks from time
  correlations (4.13), see :func:`build_precision`) and ``R`` ``(*B, N*nu, N*nu)``. The state cost
  is ``||x - x_d||^2_Q = x'Qx - 2 q'x + const`` with the linear term ``q = Q x_d``; every solver also
  accepts ``q`` directly (needed when several quadratic terms with different centres add up).

Building blocks for other modules (e.g. nullspace SLS): :func:`stacked_transfer_matrices`,
:func:`delay_operator`, :func:`trailing_cholesky`, :func:`solve_block_columns` (the column-by-column
solve of (A.21-A.23) done for all block columns at once), :func:`sls_feedback`,
:func:`feedback_from_responses` (``K = Φu Φx^{-1}``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from anticipatory.control.sls.common import check_stack, stacked_dynamics
from anticipatory.control.validation import check_psd, check_tensor

__all__ = [
    "stacked_transfer_matrices",
    "delay_operator",
    "trailing_cholesky",
    "solve_block_columns",
    "block_lower_mask",
    "sls_feedback",
    "SLSFeedback",
    "trailing_solve",
    "feedback_from_responses",
]


# --------------------------------------------------------------------------------------------
# stacked system (4.1), (4.4)
# --------------------------------------------------------------------------------------------
def delay_operator(N: int, n: int, dtype: torch.dtype = torch.float64, device=None) -> torch.Tensor:
    """Delay operator ``Z`` of (4.1): ``(N*n, N*n)`` with identity blocks on the first block sub-diagonal."""
    return torch.kron(
        torch.diag(torch.ones(N - 1, dtype=dtype, device=device), -1),
        torch.eye(n, dtype=dtype, device=device),
    )


def stacked_transfer_matrices(
    A: torch.Tensor, B: torch.Tensor, horizon: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``Sx = (I - Z A_d)^{-1}`` and ``Su = Sx Z B_d`` of (4.4), by block recursion (no inverse).

    Block ``(t, s)`` of ``Sx`` is ``A_{t-1} ... A_s`` for ``t > s``, ``I`` for ``t = s``, 0 above; block
    ``(t, s)`` of ``Su`` is ``Sx^{(t, s+1)} B_s`` for ``t > s`` and 0 otherwise. Row block ``t`` is
    ``A_{t-1}`` times row block ``t-1`` plus the new identity / ``B_{t-1}`` block (Section 2.2.1).

    Args:
        A: ``(*B, N-1, nx, nx)`` time-varying, or ``(*B, nx, nx)`` with ``horizon=N``.
        B: ``(*B, N-1, nx, nu)`` or ``(*B, nx, nu)`` likewise.
        horizon: ``N`` (number of stacked time steps) for time-invariant dynamics.

    Returns:
        Sx: ``(*B, N*nx, N*nx)`` unit lower block triangular; Su: ``(*B, N*nx, N*nu)`` strictly
        lower block triangular.
    """
    At, Bt, N = stacked_dynamics(A, B, horizon)
    nx, nu = Bt.shape[-2], Bt.shape[-1]
    batch = At.shape[:-3]
    eye = torch.eye(nx, dtype=At.dtype, device=At.device).expand(*batch, nx, nx)
    zx = At.new_zeros(*batch, nx, N * nx)
    zu = At.new_zeros(*batch, nx, N * nu)
    sx_rows = [torch.cat([eye, zx[..., nx:]], dim=-1)]
    su_rows = [zu]
    for t in range(1, N):
        a = At[..., t - 1, :, :]
        # x_t = A_{t-1} x_{t-1} + B_{t-1} u_{t-1} + w_t  (row block t)
        sx_t = a @ sx_rows[-1] + torch.cat([zx[..., : t * nx], eye, zx[..., (t + 1) * nx :]], dim=-1)
        su_t = a @ su_rows[-1] + torch.cat([zu[..., : (t - 1) * nu], Bt[..., t - 1, :, :], zu[..., t * nu :]], dim=-1)
        sx_rows.append(sx_t)
        su_rows.append(su_t)
    return torch.cat(sx_rows, dim=-2), torch.cat(su_rows, dim=-2)


def block_lower_mask(
    n_rows: int,
    n_cols: int,
    row_block: int,
    col_block: int,
    dtype=torch.float64,
    device=None,
    strict: bool = False,
) -> torch.Tensor:
    """Mask ``(n_rows*row_block, n_cols*col_block)`` of the (strictly) lower block-triangular set L."""
    r = torch.arange(n_rows, device=device).repeat_interleave(row_block)
    c = torch.arange(n_cols, device=device).repeat_interleave(col_block)
    keep = r[:, None] > c[None, :] if strict else r[:, None] >= c[None, :]
    return keep.to(dtype)


def trailing_cholesky(H: torch.Tensor, name: str = "H") -> torch.Tensor:
    """Upper-triangular ``U`` with ``H = U U'``, so that each trailing block is ``U[i:, i:] U[i:, i:]'``.

    Obtained from the ordinary Cholesky factor of the index-reversed matrix (``P H P = L L'``,
    ``U = P L P``). Args: ``H`` ``(*B, n, n)`` symmetric positive definite. Returns ``U`` ``(*B, n, n)``.
    """
    L, info = torch.linalg.cholesky_ex(H.flip(-2, -1))
    if (info != 0).any():
        raise ValueError(f"{name} is not positive definite; increase the control precision R")
    return L.flip(-2, -1)


def solve_block_columns(U: torch.Tensor, G: torch.Tensor, row_block: int, col_starts: torch.Tensor) -> torch.Tensor:
    """Solve ``H[r_j:, r_j:] y_j = G[r_j:, j]`` for all columns ``j`` at once (``y_j = 0`` above ``r_j``).

    This is the column-by-column solve of (A.21-A.22): column ``j`` of the response may only use
    rows from block ``col_starts[j]`` on (lower block-triangularity), so its normal equations are
    the trailing principal block of ``H``. With the trailing factor ``H = U U'`` of
    :func:`trailing_cholesky`: back substitution ``U Y = G`` yields ``U[r:, r:]^{-1} G[r:, j]`` in the
    rows ``r:`` of column ``j`` (rows below never see rows above); zeroing the rows above ``r_j`` and
    forward substitution ``U' X = Y`` then yields ``H[r:, r:]^{-1} G[r:, j]`` with zeros above. Cost:
    two triangular solves instead of ``N`` separate factorizations.

    Args:
        U: ``(*B, n, n)`` from :func:`trailing_cholesky`.
        G: ``(*B, n, m)`` right-hand sides.
        row_block: rows per block (``nu``).
        col_starts: ``(m,)`` integer tensor, first allowed row *block* of each column.

    Returns:
        ``(*B, n, m)`` solutions, zero above each column's start block.
    """
    n = U.shape[-1]
    Y = torch.linalg.solve_triangular(U, G, upper=True)
    rows = torch.arange(n, device=U.device) // row_block
    mask = (rows[:, None] >= col_starts.to(U.device)[None, :]).to(U.dtype)  # (n, m)
    return torch.linalg.solve_triangular(U.transpose(-1, -2), Y * mask, upper=False)


def trailing_solve(U: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """Solve ``H X = rhs`` with ``H = U U'`` from :func:`trailing_cholesky`; ``rhs`` ``(*B, n, m)``."""
    Y = torch.linalg.solve_triangular(U, rhs, upper=True)
    return torch.linalg.solve_triangular(U.transpose(-1, -2), Y, upper=False)


def feedback_from_responses(Phi_x: torch.Tensor, Phi_u: torch.Tensor) -> torch.Tensor:
    """``K = Φu Φx^{-1}`` by a unit lower-triangular solve (``Φx`` has identity diagonal blocks, (4.4)).

    Args:
        Phi_x: ``(*B, N*nx, N*nx)`` unit lower block triangular; Phi_u: ``(*B, N*nu, N*nx)``.

    Returns:
        K: ``(*B, N*nu, N*nx)`` lower block triangular (the controller with memory).
    """
    return torch.linalg.solve_triangular(Phi_x, Phi_u, upper=False, left=False, unitriangular=True)


@dataclass(frozen=True)
class SLSFeedback:
    """Closed-loop responses of the SLS problem (4.6) and its controller.

    Attributes:
        Phi_x: ``(*B, N*nx, N*nx)``, Phi_u: ``(*B, N*nu, N*nx)`` lower block triangular, (4.2)-(4.4).
        K: ``(*B, N*nu, N*nx)`` ``= Φu Φx^{-1}``.
        Sx, Su: transfer matrices (4.4). H: ``(*B, N*nu, N*nu)`` ``= Su'Q Su + R``; U: its trailing
        Cholesky factor (:func:`trailing_cholesky`).
    """

    Phi_x: torch.Tensor
    Phi_u: torch.Tensor
    K: torch.Tensor
    Sx: torch.Tensor
    Su: torch.Tensor
    H: torch.Tensor
    U: torch.Tensor


def sls_feedback(
    Sx: torch.Tensor,
    Su: torch.Tensor,
    Q: torch.Tensor,
    R: torch.Tensor,
    nx: int,
    nu: int,
    validate: bool = True,
) -> SLSFeedback:
    """Solve SLS (4.6) column by column (A.19-A.23).

    For block column ``i``: ``Φu^i = -(Su^{i:}' Q^{i:} Su^{i:} + R^{i:})^{-1} Su^{i:}' Q^{i:} Sx^i`` (A.22),
    ``Φx^i = Sx^i + Su^{i:} Φu^i`` (A.23). Because ``Su`` is strictly lower block triangular,
    ``Su^{i:}' Q^{i:} Su^{i:} + R^{i:}`` is the trailing block ``H[i:, i:]`` of ``H = Su'Q Su + R`` and the
    right-hand side is ``(Su'Q Sx)[i:, i]`` (this holds for *full* ``Q`` and ``R``), so all columns
    are solved by :func:`solve_block_columns` from one factorization. ``Σ_w`` (diagonal) scales
    each column and does not change the minimiser (A.20).

    Args:
        Sx: ``(*B, N*nx, N*nx)``; Su: ``(*B, N*nx, N*nu)`` from :func:`stacked_transfer_matrices`.
        Q: ``(*B, N*nx, N*nx)`` PSD; R: ``(*B, N*nu, N*nu)`` PD; nx, nu: block sizes.

    Returns:
        :class:`SLSFeedback`.
    """
    check_tensor("Sx", Sx, 2)
    check_tensor("Su", Su, 2)
    if Sx.shape[-1] % nx or Sx.shape[-1] != Sx.shape[-2]:
        raise ValueError(f"Sx must be square with a multiple of nx={nx} rows, got {tuple(Sx.shape)}")
    N = Sx.shape[-1] // nx
    if Su.shape[-2:] != (N * nx, N * nu):
        raise ValueError(f"Su must have shape (..., {N * nx}, {N * nu}), got {tuple(Su.shape)}")
    check_stack("Q", Q, N * nx)
    check_stack("R", R, N * nu)
    if validate:
        check_psd("Q", Q)
        check_psd("R", R, strict=True)
    SuT_Q = Su.transpose(-1, -2) @ Q  # (*B, N*nu, N*nx)
    H = SuT_Q @ Su + R  # (*B, N*nu, N*nu)
    U = trailing_cholesky(H, "Su' Q Su + R")
    G = SuT_Q @ Sx  # (*B, N*nu, N*nx): column i holds Su' Q Sx^i
    col_starts = torch.arange(N * nx, device=Sx.device) // nx
    batch = torch.broadcast_shapes(U.shape[:-2], G.shape[:-2])
    Phi_u = -solve_block_columns(U.expand(*batch, *U.shape[-2:]), G.expand(*batch, *G.shape[-2:]), nu, col_starts)
    Phi_x = Sx + Su @ Phi_u  # (4.4)
    K = feedback_from_responses(Phi_x, Phi_u)
    return SLSFeedback(Phi_x=Phi_x, Phi_u=Phi_u, K=K, Sx=Sx, Su=Su, H=H, U=U)
