"""System level synthesis: SLS, eSLS (Alg. 4), iSLS (Alg. 5), time correlations, fast adaptation
and robust SLS with chance constraints (thesis Chapter 4, Appendix A.3, Section 8.2).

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

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import torch

from control.lqt import check_psd, riccati_lqt
from control.validation import check_tensor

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
    "esls",
    "ESLSResult",
    "Viapoint",
    "Correlation",
    "build_precision",
    "QuadraticCost",
    "isls",
    "ISLSResult",
    "project_chance_box",
    "sls_admm",
    "lqt_admm",
    "RobustSLSResult",
    "LQTADMMResult",
]


# --------------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------------
_check_tensor = check_tensor


def _mv(M: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Batched matrix-vector product ``(*B, n, m) x (*B, m) -> (*B, n)``."""
    return (M @ v.unsqueeze(-1)).squeeze(-1)


def _dynamics(A: torch.Tensor, B: torch.Tensor, horizon: int | None) -> tuple[torch.Tensor, torch.Tensor, int]:
    """Validate and return ``A_t (*B, N-1, nx, nx)``, ``B_t (*B, N-1, nx, nu)`` and ``N``."""
    _check_tensor("A", A, 2)
    _check_tensor("B", B, 2)
    if A.shape[-1] != A.shape[-2]:
        raise ValueError(f"A must be square (nx, nx) in its last two dimensions, got {tuple(A.shape)}")
    if B.shape[-2] != A.shape[-1]:
        raise ValueError(
            f"B must have shape (..., nx, nu) with nx = {A.shape[-1]} rows matching A, got {tuple(B.shape)}"
        )
    if horizon is None:
        if A.ndim < 3 or B.ndim < 3 or A.shape[-3] != B.shape[-3]:
            raise ValueError(
                "time-varying A (..., N-1, nx, nx) and B (..., N-1, nx, nu) with the same number of "
                "steps are expected when horizon is None; pass horizon=N for time-invariant dynamics"
            )
        At, Bt, N = A, B, A.shape[-3] + 1
    else:
        if not isinstance(horizon, int) or horizon < 2:
            raise ValueError(f"horizon must be an int >= 2 (number of stacked time steps N), got {horizon!r}")
        N = horizon
        At = A.unsqueeze(-3).expand(*A.shape[:-2], N - 1, *A.shape[-2:])
        Bt = B.unsqueeze(-3).expand(*B.shape[:-2], N - 1, *B.shape[-2:])
    batch = torch.broadcast_shapes(At.shape[:-3], Bt.shape[:-3])
    return At.expand(*batch, *At.shape[-3:]), Bt.expand(*batch, *Bt.shape[-3:]), N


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
    At, Bt, N = _dynamics(A, B, horizon)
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


def _check_stack(name: str, M: torch.Tensor, n: int) -> None:
    _check_tensor(name, M, 2)
    if M.shape[-2:] != (n, n):
        raise ValueError(f"{name} must have shape (..., {n}, {n}) (stacked over N time steps), got {tuple(M.shape)}")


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
    _check_tensor("Sx", Sx, 2)
    _check_tensor("Su", Su, 2)
    if Sx.shape[-1] % nx or Sx.shape[-1] != Sx.shape[-2]:
        raise ValueError(f"Sx must be square with a multiple of nx={nx} rows, got {tuple(Sx.shape)}")
    N = Sx.shape[-1] // nx
    if Su.shape[-2:] != (N * nx, N * nu):
        raise ValueError(f"Su must have shape (..., {N * nx}, {N * nu}), got {tuple(Su.shape)}")
    _check_stack("Q", Q, N * nx)
    _check_stack("R", R, N * nu)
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


# --------------------------------------------------------------------------------------------
# eSLS (Algorithm 4)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ESLSResult:
    """Extended SLS controller ``u = K x + k = K (x - d_x) + d_u`` (Alg. 4, (4.7)-(4.9)).

    Attributes:
        K: ``(*B, N*nu, N*nx)`` lower block-triangular feedback with memory.
        k: ``(*B, N*nu)`` feedforward ``(I - K Su) d_u``.
        d_x: ``(*B, N*nx)``, d_u: ``(*B, N*nu)`` planned states/controls from zero initial state (A.26-A.27).
        Phi_x, Phi_u: closed-loop responses; Sx, Su: transfer matrices.
        F_x: ``(*B, N*nu, N*nx)``, F_u: ``(*B, N*nu, N*nu)`` adaptation maps ``k = F_x x_d + F_u u_d``
            (Section 4.3.2); F_q ``(*B, N*nu, N*nx)``, F_r ``(*B, N*nu, N*nu)``: the same maps for the
            linear terms, ``k = F_q q + F_r r`` with ``F_q = (I - K Su) H^{-1} Su'``,
            ``F_r = (I - K Su) H^{-1}``, ``F_x = F_q Q``, ``F_u = F_r R``. ``None`` unless
            ``adaptation=True``.
        nx, nu, N: sizes.
    """

    K: torch.Tensor
    k: torch.Tensor
    d_x: torch.Tensor
    d_u: torch.Tensor
    Phi_x: torch.Tensor
    Phi_u: torch.Tensor
    Sx: torch.Tensor
    Su: torch.Tensor
    nx: int
    nu: int
    N: int
    F_x: torch.Tensor | None = None
    F_u: torch.Tensor | None = None
    F_q: torch.Tensor | None = None
    F_r: torch.Tensor | None = None

    def K_blocks(self) -> torch.Tensor:
        """``K`` as blocks ``(*B, N, N, nu, nx)``: ``[..., t, s, :, :]`` acts on ``x_s`` to give ``u_t``."""
        K = self.K.reshape(*self.K.shape[:-2], self.N, self.nu, self.N, self.nx)
        return K.transpose(-3, -2)

    def adapt(
        self,
        x_d: torch.Tensor | None = None,
        u_d: torch.Tensor | None = None,
        q: torch.Tensor | None = None,
        r: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """New feedforward ``k = F_x x_d + F_u u_d`` (or ``F_q q + F_r r``) for new references, same ``K``.

        A matrix-vector product only (Section 4.3.2); exact in the linear-quadratic case.

        Args:
            x_d: ``(*B, N, nx)`` or q: ``(*B, N*nx)`` (exactly one); u_d: ``(*B, N, nu)`` or r: ``(*B, N*nu)``
            (at most one, default zero).

        Returns:
            k: ``(*B, N*nu)``.
        """
        if self.F_x is None:
            raise ValueError("adapt needs the F_x, F_u maps: solve with adaptation=True")
        if (x_d is None) == (q is None):
            raise ValueError("give exactly one of x_d and q")
        k = _mv(self.F_x, x_d.reshape(*x_d.shape[:-2], -1)) if x_d is not None else _mv(self.F_q, q)
        if u_d is not None:
            k = k + _mv(self.F_u, u_d.reshape(*u_d.shape[:-2], -1))
        elif r is not None:
            k = k + _mv(self.F_r, r)
        return k

    def rollout(
        self,
        A: torch.Tensor,
        B: torch.Tensor,
        x0: torch.Tensor,
        w: torch.Tensor | None = None,
        k: torch.Tensor | None = None,
        horizon: int | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Closed loop of the linear system under ``u_t = sum_{s<=t} K_{t,s} x_s + k_t`` (memory).

        Args:
            A, B: dynamics as for :func:`esls`. x0: ``(*B, nx)``. w: ``(*B, N-1, nx)`` additive
            disturbances ``w_0..w_{N-2}`` (zeros if ``None``). k: feedforward override (e.g. from
            :meth:`adapt`), ``(*B, N*nu)``.

        Returns:
            x: ``(*B, N, nx)``; u: ``(*B, N, nu)``.
        """
        At, Bt, N = _dynamics(A, B, horizon)
        k = self.k if k is None else k
        nx, nu = self.nx, self.nu
        xs = [x0]
        us = []
        for t in range(N):
            hist = torch.cat(xs, dim=-1)  # (*B, (t+1)*nx)
            u = _mv(self.K[..., t * nu : (t + 1) * nu, : (t + 1) * nx], hist) + k[..., t * nu : (t + 1) * nu]
            us.append(u)
            if t < N - 1:
                xn = _mv(At[..., t, :, :], xs[-1]) + _mv(Bt[..., t, :, :], u)
                if w is not None:
                    xn = xn + w[..., t, :]
                xs.append(xn)
        return torch.stack(xs, dim=-2), torch.stack(us, dim=-2)


def _references(
    N: int, nx: int, nu: int, Q: torch.Tensor, R: torch.Tensor, x_d, u_d, q, r
) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear terms ``q = Q x_d`` ``(*B, N*nx)`` and ``r = R u_d`` ``(*B, N*nu)``."""
    if (x_d is None) == (q is None):
        raise ValueError("give exactly one of x_d (*B, N, nx) and q (*B, N*nx)")
    if x_d is not None:
        _check_tensor("x_d", x_d, 2)
        if x_d.shape[-2:] != (N, nx):
            raise ValueError(f"x_d must have shape (..., {N}, {nx}), got {tuple(x_d.shape)}")
        q = _mv(Q, x_d.reshape(*x_d.shape[:-2], N * nx))
    else:
        _check_tensor("q", q, 1)
        if q.shape[-1] != N * nx:
            raise ValueError(f"q must have shape (..., {N * nx}), got {tuple(q.shape)}")
    if u_d is not None and r is not None:
        raise ValueError("give at most one of u_d and r")
    if u_d is not None:
        _check_tensor("u_d", u_d, 2)
        if u_d.shape[-2:] != (N, nu):
            raise ValueError(f"u_d must have shape (..., {N}, {nu}), got {tuple(u_d.shape)}")
        r = _mv(R, u_d.reshape(*u_d.shape[:-2], N * nu))
    elif r is None:
        r = q.new_zeros(N * nu)
    else:
        _check_tensor("r", r, 1)
        if r.shape[-1] != N * nu:
            raise ValueError(f"r must have shape (..., {N * nu}), got {tuple(r.shape)}")
    return q, r


def esls(
    A: torch.Tensor,
    B: torch.Tensor,
    Q: torch.Tensor,
    R: torch.Tensor,
    x_d: torch.Tensor | None = None,
    u_d: torch.Tensor | None = None,
    q: torch.Tensor | None = None,
    r: torch.Tensor | None = None,
    horizon: int | None = None,
    adaptation: bool = False,
    validate: bool = True,
) -> ESLSResult:
    """Extended system level synthesis, Algorithm 4.

    Minimises ``E ||Φx w + d_x - x_d||^2_Q + ||Φu w + d_u - u_d||^2_R`` s.t. (4.9):
    feedforward ``d_u = (Su'Q Su + R)^{-1} (Su'Q x_d + R u_d)`` (A.26), ``d_x = Su d_u`` (A.27);
    feedback by :func:`sls_feedback` (A.22-A.23); ``K = Φu Φx^{-1}``, ``k = (I - K Su) d_u``.
    With ``adaptation=True`` also ``F_x = (I - K Su) H^{-1} Su'Q`` and ``F_u = (I - K Su) H^{-1} R``
    (Section 4.3.2).

    Args:
        A: ``(*B, N-1, nx, nx)`` or ``(*B, nx, nx)`` with ``horizon=N``; B likewise ``(.., nx, nu)``.
        Q: ``(*B, N*nx, N*nx)`` PSD (full: time correlations allowed); R: ``(*B, N*nu, N*nu)`` PD.
        x_d: ``(*B, N, nx)`` or q: ``(*B, N*nx)`` (linear term, cost ``x'Qx - 2q'x``), exactly one.
        u_d: ``(*B, N, nu)`` or r: ``(*B, N*nu)`` (linear term), at most one (default zero).
        horizon: ``N`` for time-invariant dynamics.
        adaptation: precompute ``F_x, F_u, F_q`` for :meth:`ESLSResult.adapt`.
        validate: check ``Q`` PSD and ``R`` PD (one Cholesky each).

    Returns:
        :class:`ESLSResult`.
    """
    At, Bt, N = _dynamics(A, B, horizon)
    nx, nu = Bt.shape[-2], Bt.shape[-1]
    _check_stack("Q", Q, N * nx)
    _check_stack("R", R, N * nu)
    q, r = _references(N, nx, nu, Q, R, x_d, u_d, q, r)
    Sx, Su = stacked_transfer_matrices(At, Bt)
    fb = sls_feedback(Sx, Su, Q, R, nx, nu, validate=validate)
    U, K = fb.U, fb.K
    rhs = _mv(Su.transpose(-1, -2), q) + r  # (*B, N*nu): Su'Q x_d + R u_d
    batch = torch.broadcast_shapes(U.shape[:-2], rhs.shape[:-1])
    Ub = U.expand(*batch, *U.shape[-2:])
    d_u = trailing_solve(Ub, rhs.expand(*batch, rhs.shape[-1]).unsqueeze(-1)).squeeze(-1)  # (A.26)
    d_x = _mv(Su, d_u)  # (A.27)
    k = d_u - _mv(K, d_x)  # k = (I - K Su) d_u
    F_x = F_u = F_q = F_r = None
    if adaptation:
        eye = torch.eye(N * nu, dtype=U.dtype, device=U.device).expand(*batch, N * nu, N * nu)
        Hinv = trailing_solve(Ub, eye)  # H^{-1} from the factor (the map itself is needed)
        F_r = Hinv - K @ (Su @ Hinv)  # (I - K Su) H^{-1}
        F_q = F_r @ Su.transpose(-1, -2)  # (I - K Su) H^{-1} Su'
        F_x = F_q @ Q  # Section 4.3.2
        F_u = F_r @ R
    return ESLSResult(
        K=K, k=k, d_x=d_x, d_u=d_u, Phi_x=fb.Phi_x, Phi_u=fb.Phi_u, Sx=Sx, Su=Su, nx=nx, nu=nu, N=N,
        F_x=F_x, F_u=F_u, F_q=F_q, F_r=F_r,
    )  # fmt: skip


# --------------------------------------------------------------------------------------------
# time correlations (4.13)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Viapoint:
    """State cost ``(x_t - target)' Q (x_t - target)``; ``target`` ``(nx,)``, ``Q`` ``(nx, nx)`` PSD."""

    t: int
    target: torch.Tensor
    Q: torch.Tensor


@dataclass(frozen=True)
class Correlation:
    """Correlation cost (4.13) ``(C x_{t1} + c - x_{t2})' Q_c (C x_{t1} + c - x_{t2})``.

    ``C`` ``(nx, nx)`` (identity if ``None``), ``c`` ``(nx,)`` (zero if ``None``), ``Q_c`` ``(nx, nx)`` PSD.
    """

    t1: int
    t2: int
    Q_c: torch.Tensor
    C: torch.Tensor | None = None
    c: torch.Tensor | None = None


def build_precision(
    N: int,
    nx: int,
    terms: Sequence[Viapoint | Correlation],
    dtype=torch.float64,
    device=None,
    return_constant: bool = False,
) -> tuple[torch.Tensor, torch.Tensor] | tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Stacked precision ``Q`` ``(N*nx, N*nx)`` and linear term ``q`` ``(N*nx,)``: terms ``= x'Qx - 2q'x + c``.

    A :class:`Viapoint` adds ``Q`` to block ``(t, t)`` and ``Q target`` to ``q_t``. A
    :class:`Correlation` adds, as in (4.13), ``Q(t1,t1) += C'Q_c C``, ``Q(t2,t2) += Q_c``,
    ``Q(t1,t2) += -C'Q_c``, ``Q(t2,t1) += -Q_c C`` and the linear terms of the offset ``c``:
    ``q_{t1} += -C'Q_c c``, ``q_{t2} += Q_c c`` (the thesis writes the cross terms with an extra
    factor 2 in the second line of (4.13); the block form of its last line, used here, is the
    correct expansion). Several terms may share time steps; they add up.

    Returns:
        Q: ``(N*nx, N*nx)`` symmetric PSD; q: ``(N*nx,)``. Pass ``q`` to :func:`esls`/:func:`isls`.
        With ``return_constant`` also the constant ``c`` (a 0-d tensor), so that ``x'Qx - 2q'x + c``
        is the exact sum of the terms.
    """
    Q = torch.zeros(N * nx, N * nx, dtype=dtype, device=device)
    q = torch.zeros(N * nx, dtype=dtype, device=device)
    eye = torch.eye(nx, dtype=dtype, device=device)
    const = torch.zeros((), dtype=dtype, device=device)

    def blk(t: int) -> slice:
        if not (isinstance(t, int) and 0 <= t < N):
            raise ValueError(f"time index must be an int in [0, {N - 1}], got {t!r}")
        return slice(t * nx, (t + 1) * nx)

    for i, term in enumerate(terms):
        if isinstance(term, Viapoint):
            _check_tensor(f"terms[{i}].Q", term.Q)
            if term.Q.shape != (nx, nx) or term.target.shape != (nx,):
                raise ValueError(f"terms[{i}]: Viapoint Q must be ({nx}, {nx}) and target ({nx},)")
            check_psd(f"terms[{i}].Q", term.Q)
            s = blk(term.t)
            Q[s, s] += term.Q
            q[s] += term.Q @ term.target
            const = const + term.target @ term.Q @ term.target
        elif isinstance(term, Correlation):
            C = eye if term.C is None else term.C
            c = torch.zeros(nx, dtype=dtype, device=device) if term.c is None else term.c
            if term.Q_c.shape != (nx, nx) or C.shape != (nx, nx) or c.shape != (nx,):
                raise ValueError(f"terms[{i}]: Correlation Q_c and C must be ({nx}, {nx}) and c ({nx},)")
            check_psd(f"terms[{i}].Q_c", term.Q_c)
            s1, s2 = blk(term.t1), blk(term.t2)
            Qc = term.Q_c
            Q[s1, s1] += C.T @ Qc @ C
            Q[s2, s2] += Qc
            Q[s1, s2] += -C.T @ Qc
            Q[s2, s1] += -Qc @ C
            q[s1] += -C.T @ Qc @ c
            q[s2] += Qc @ c
            const = const + c @ Qc @ c
        else:
            raise TypeError(f"terms[{i}] must be a Viapoint or a Correlation, got {type(term).__name__}")
    if return_constant:
        return 0.5 * (Q + Q.T), q, const
    return 0.5 * (Q + Q.T), q


# --------------------------------------------------------------------------------------------
# iSLS (Algorithm 5)
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class QuadraticCost:
    """Stacked quadratic cost ``x'Qx - 2q'x + u'Ru - 2r'u + const`` (``= ||x - x_d||^2_Q + ||u - u_d||^2_R``).

    Attributes:
        Q: ``(N*nx, N*nx)`` PSD; q: ``(N*nx,)``; R: ``(N*nu, N*nu)`` PD; r: ``(N*nu,)``;
        const: constant (only changes reported values, e.g. from ``build_precision(return_constant=True)``).
    """

    Q: torch.Tensor
    q: torch.Tensor
    R: torch.Tensor
    r: torch.Tensor
    const: float = 0.0

    @staticmethod
    def tracking(Q: torch.Tensor, R: torch.Tensor, x_d: torch.Tensor, u_d: torch.Tensor | None = None) -> QuadraticCost:
        """From references ``x_d`` ``(N, nx)`` and ``u_d`` ``(N, nu)``."""
        q = Q @ x_d.reshape(-1)
        r = R @ u_d.reshape(-1) if u_d is not None else R.new_zeros(R.shape[-1])
        return QuadraticCost(Q=Q, q=q, R=R, r=r)

    def __call__(self, x: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
        """Value for ``x`` ``(*B, N, nx)``, ``u`` ``(*B, N, nu)``; returns ``(*B,)``."""
        xs = x.reshape(*x.shape[:-2], -1)
        us = u.reshape(*u.shape[:-2], -1)
        quad = (xs * (_mv(self.Q, xs) - 2 * self.q)).sum(-1) + (us * (_mv(self.R, us) - 2 * self.r)).sum(-1)
        return quad + self.const


@dataclass(frozen=True)
class ISLSResult:
    """Result of :func:`isls`.

    The controller is ``u = u_hat + K (x - x_hat) + k`` on the stacked history. ``controller``
    holds the eSLS solve at the final nominal (its ``k`` is the last Newton step, ~0 at
    convergence) with the adaptation maps, so a new target only changes ``k``
    (:meth:`adapt`, Section 4.3.2).

    Attributes:
        x: ``(N, nx)`` nominal states; u: ``(N, nu)`` nominal controls.
        controller: :class:`ESLSResult` of the final linearisation (``F_x, F_u`` included).
        cost: final cost; converged: ``|Δc| <= tol``; iterations; history: costs of accepted iterates
        (monotonically decreasing); n_rollouts: number of nonlinear closed-loop rollouts; times:
        seconds per iteration; Qx, Ru: ``Q x_hat`` and ``R u_hat`` of a :class:`QuadraticCost`, cached
        so that :meth:`adapt` costs two matrix-vector products only.
    """

    x: torch.Tensor
    u: torch.Tensor
    controller: ESLSResult
    cost: float
    converged: bool
    iterations: int
    history: list[float] = field(default_factory=list)
    n_rollouts: int = 0
    times: list[float] = field(default_factory=list)
    Qx: torch.Tensor | None = None
    Ru: torch.Tensor | None = None

    @property
    def K(self) -> torch.Tensor:
        return self.controller.K

    @property
    def k(self) -> torch.Tensor:
        return self.controller.k

    def adapt(self, cost: QuadraticCost) -> torch.Tensor:
        """Feedforward ``k`` ``(N*nu,)`` for a new quadratic cost with the same ``Q``, ``R`` (new ``q, r``).

        In the increments ``Δx = x - x_hat``: ``q_Δ = q - Q x_hat``, ``r_Δ = r - R u_hat`` and
        ``k = F_q q_Δ + F_r r_Δ`` (Section 4.3.2). Exact for linear dynamics; for nonlinear ones only
        valid near the nominal. ``cost.Q`` and ``cost.R`` must be those of the solve.
        """
        c = self.controller
        Qx = _mv(cost.Q, self.x.reshape(-1)) if self.Qx is None else self.Qx
        Ru = _mv(cost.R, self.u.reshape(-1)) if self.Ru is None else self.Ru
        q_d, r_d = cost.q - Qx, cost.r - Ru
        return _mv(c.F_q, q_d) + _mv(c.F_r, r_d)

    def rollout(
        self, f: Callable, x0: torch.Tensor, k: torch.Tensor | None = None, w: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Nonlinear closed loop ``u_t = u_hat_t + sum_s K_ts (x_s - x_hat_s) + k_t`` from ``x0`` ``(nx,)``.

        ``w`` ``(N-1, nx)``: additive disturbances. Returns ``x (N, nx)``, ``u (N, nu)``.
        """
        k = self.k if k is None else k
        return _closed_loop(f, x0, self.x, self.u, self.controller.K, k, w)


def _closed_loop(f, x0, x_hat, u_hat, K, k, w=None):
    N, nx = x_hat.shape
    nu = u_hat.shape[-1]
    xs, us, dxs = [x0], [], [x0 - x_hat[0]]
    for t in range(N):
        du = _mv(K[t * nu : (t + 1) * nu, : (t + 1) * nx], torch.cat(dxs)) + k[t * nu : (t + 1) * nu]
        u = u_hat[t] + du
        us.append(u)
        if t < N - 1:
            xn = f(xs[-1], u)
            if w is not None:
                xn = xn + w[t]
            xs.append(xn)
            dxs.append(xn - x_hat[t + 1])
    return torch.stack(xs), torch.stack(us)


def _rollout_open(f, x0, u):
    xs = [x0]
    for t in range(u.shape[0] - 1):
        xs.append(f(xs[-1], u[t]))
    return torch.stack(xs)


def _linearize(f, x, u):
    """Jacobians ``A_t = df/dx``, ``B_t = df/du`` at ``(x_t, u_t)``, ``t = 0..N-2``, by ``torch.func``.

    ``f`` must map ``(nx,), (nu,) -> (nx,)``; it is vmapped over time. If ``f`` is not vmap-able,
    falls back to reverse mode on the time-batched sum (``f`` must then accept ``(T, nx), (T, nu)``).
    """
    xs, us = x[:-1].detach(), u[:-1].detach()
    try:
        A, B = torch.func.vmap(torch.func.jacrev(f, argnums=(0, 1)))(xs, us)
    except (RuntimeError, NotImplementedError, TypeError):
        A, B = _jacobian_batched(f, xs, us)
    return A, B


def _jacobian_batched(f, xs, us):
    """Per-step Jacobians of a time-batched ``f((T, nx), (T, nu)) -> (T, nx)`` (steps independent)."""
    xs = xs.clone().requires_grad_(True)
    us = us.clone().requires_grad_(True)
    with torch.enable_grad():
        y = f(xs, us)
        rows_x, rows_u = [], []
        for i in range(y.shape[-1]):
            gx, gu = torch.autograd.grad(y[:, i].sum(), (xs, us), retain_graph=True)
            rows_x.append(gx)
            rows_u.append(gu)
    return torch.stack(rows_x, dim=-2).detach(), torch.stack(rows_u, dim=-2).detach()


def _quadratize(cost, x, u):
    """Stacked quadratic model of ``cost`` at ``(x, u)`` in the increments (4.10)-(4.11).

    Returns ``(Q, q_Δ, R, r_Δ)`` with ``cost(x+Δx, u+Δu) ≈ c + Δx'QΔx - 2q_Δ'Δx + Δu'RΔu - 2r_Δ'Δu``:
    for a :class:`QuadraticCost` this is exact; otherwise ``Q = C_xx / 2``, ``q_Δ = -c_x / 2`` (and
    likewise for ``u``), with ``C_ux = 0`` as in the thesis and the Hessians projected onto the PSD
    cone (eigenvalue clipping) so that (4.12) stays convex. Writing the model with linear terms avoids
    the thesis's ``x_d = -C_xx^{-1} c_x``, which needs an invertible ``C_xx``.
    """
    xs, us = x.reshape(-1), u.reshape(-1)
    if isinstance(cost, QuadraticCost):
        return cost.Q, cost.q - _mv(cost.Q, xs), cost.R, cost.r - _mv(cost.R, us)
    N, nx = x.shape
    nu = u.shape[-1]

    def c(xv, uv):
        return cost(xv.reshape(N, nx), uv.reshape(N, nu))

    gx, gu = torch.func.grad(c, argnums=(0, 1))(xs, us)
    Cxx = torch.func.hessian(c, argnums=0)(xs, us)
    Cuu = torch.func.hessian(c, argnums=1)(xs, us)

    def psd(M, floor):
        ev, V = torch.linalg.eigh(0.5 * (M + M.T))
        return (V * ev.clamp_min(floor)) @ V.T

    Q = 0.5 * psd(Cxx, 0.0)
    R = 0.5 * psd(Cuu, 1e-9 * max(1.0, float(Cuu.diagonal().abs().max())))
    return Q, -0.5 * gx, R, -0.5 * gu


def isls(
    f: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    x0: torch.Tensor,
    u_init: torch.Tensor,
    cost: QuadraticCost | Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    max_iter: int = 50,
    tol: float = 1e-8,
    alphas: Sequence[float] = (1.0, 0.5, 0.25, 0.125, 0.0625, 0.03125, 0.015625, 0.0078125),
    validate: bool = True,
) -> ISLSResult:
    """Iterative system level synthesis, Algorithm 5.

    Each iteration linearises ``f`` around the nominal (``A_t, B_t`` by ``torch.func``), quadratises
    the cost (4.10)-(4.11), solves the eSLS problem (4.12) in ``Δx, Δu`` (:func:`esls` with linear
    terms) and line-searches the feedforward term: the nonlinear closed loop
    ``Δu = K Δx + α k`` is rolled out for ``α`` in ``alphas`` and the first ``α`` that decreases the
    true cost is accepted (the thesis's ``d_u <- α d_u``, equivalently ``k <- α k``). Stops when the
    accepted decrease ``|Δc| <= tol * max(1, |c|)``, when no ``α`` decreases the cost, or after
    ``max_iter`` iterations.

    Args:
        f: one-step dynamics ``x_{t+1} = f(x_t, u_t)``, ``(nx,), (nu,) -> (nx,)`` (vmap-able, or
            also accepting time batches ``(T, nx), (T, nu)``).
        x0: ``(nx,)`` initial state. u_init: ``(N, nu)`` initial controls (``u_{N-1}`` is unused by
            the dynamics).
        cost: :class:`QuadraticCost` (exact quadratic model) or a callable
            ``cost(x (N, nx), u (N, nu)) -> ()`` (derivatives by ``torch.func``).
        max_iter, tol, alphas: stopping and line-search settings.

    Returns:
        :class:`ISLSResult` (the final eSLS controller carries ``F_x, F_u`` for fast adaptation).
    """
    _check_tensor("x0", x0, 1)
    _check_tensor("u_init", u_init, 2)
    if not callable(f):
        raise TypeError("f must be callable f(x, u) -> x_next")
    if not (isinstance(cost, QuadraticCost) or callable(cost)):
        raise TypeError("cost must be a QuadraticCost or a callable cost(x, u) -> scalar")
    nx = x0.shape[-1]
    N, nu = u_init.shape
    if N < 2:
        raise ValueError("u_init must have at least 2 time steps")
    if isinstance(cost, QuadraticCost):
        _check_stack("cost.Q", cost.Q, N * nx)
        _check_stack("cost.R", cost.R, N * nu)
        if validate:
            check_psd("cost.Q", cost.Q)
            check_psd("cost.R", cost.R, strict=True)

    def total(x, u):
        return float(cost(x, u))

    u = u_init.detach().clone()
    with torch.no_grad():
        x = _rollout_open(f, x0, u)
    if not torch.isfinite(x).all():
        raise ValueError("the initial rollout of u_init diverged (NaN/Inf states)")
    c = total(x, u)
    history, times = [c], []
    converged, n_roll, iterations = False, 1, 0
    ctrl = None
    for it in range(1, max_iter + 1):
        iterations = it
        t0 = time.perf_counter()
        A, B = _linearize(f, x, u)
        Q, q, R, r = _quadratize(cost, x, u)
        ctrl = esls(A, B, Q, R, q=q, r=r, validate=False)
        accepted = False
        with torch.no_grad():
            for a in alphas:
                xn, un = _closed_loop(f, x0, x, u, ctrl.K, a * ctrl.k)
                n_roll += 1
                if not torch.isfinite(xn).all():
                    continue
                cn = total(xn, un)
                if cn < c:
                    accepted = True
                    break
        times.append(time.perf_counter() - t0)
        if not accepted:
            converged = True  # no descent along the Newton direction: a (local) optimum to precision
            break
        dc = c - cn
        x, u, c = xn, un, cn
        history.append(c)
        if dc <= tol * max(1.0, abs(c)):
            converged = True
            break
    # final controller at the returned nominal, with the adaptation maps (Section 4.3.2)
    A, B = _linearize(f, x, u)
    Q, q, R, r = _quadratize(cost, x, u)
    ctrl = esls(A, B, Q, R, q=q, r=r, adaptation=True, validate=False)
    return ISLSResult(
        x=x, u=u, controller=ctrl, cost=c, converged=converged, iterations=iterations, history=history,
        n_rollouts=n_roll, times=times, Qx=_mv(Q, x.reshape(-1)) if isinstance(cost, QuadraticCost) else None,
        Ru=_mv(R, u.reshape(-1)) if isinstance(cost, QuadraticCost) else None,
    )  # fmt: skip


# --------------------------------------------------------------------------------------------
# robust SLS with chance constraints (Section 8.2)
# --------------------------------------------------------------------------------------------
def project_chance_box(z0: torch.Tensor, zw: torch.Tensor, lower, upper, kappa: float):
    """Euclidean projection of rows ``(z0, zw)`` onto ``{lower + κ||zw|| <= z0 <= upper - κ||zw||}``.

    The set is the intersection of the two second-order cones of (8.4)-(8.5) in the scaled
    coordinates ``z0 = μ_v'Ψu^i`` and ``zw = Σ_w^{1/2} Ψu^{i,w}`` with ``κ = Ψ^{-1}(η)``. It is
    rotationally symmetric in ``zw``, so the projection keeps the direction of ``zw`` and reduces to
    projecting ``(z0, ρ = ||zw||)`` onto the triangle with vertices ``(lower, 0)``, ``(upper, 0)`` and
    apex ``((lower+upper)/2, (upper-lower)/(2κ))``: the nearest point of its three edges when outside.

    Args:
        z0: ``(*B,)``; zw: ``(*B, m)``; lower, upper: floats or ``(*B,)`` with ``lower < upper``;
        kappa: ``>= 0``.

    Returns:
        ``(z0_proj (*B,), zw_proj (*B, m))``.
    """
    rho = zw.norm(dim=-1)
    lower = torch.as_tensor(lower, dtype=z0.dtype, device=z0.device).expand_as(z0)
    upper = torch.as_tensor(upper, dtype=z0.dtype, device=z0.device).expand_as(z0)
    inside = (z0 + kappa * rho <= upper) & (z0 - kappa * rho >= lower)
    mid = 0.5 * (lower + upper)
    h = (upper - lower) / (2 * kappa) if kappa > 0 else torch.full_like(z0, math.inf)

    def seg(p0, p1, d0, d1):  # nearest point of the segment p + s (d), s in [0, 1]
        v0, v1 = d0 - p0, d1 - p1
        s = (((z0 - p0) * v0 + (rho - p1) * v1) / (v0 * v0 + v1 * v1).clamp_min(1e-300)).clamp(0, 1)
        return p0 + s * v0, p1 + s * v1

    cands = [(z0.clamp(min=lower, max=upper), torch.zeros_like(rho))]  # base edge rho = 0
    if kappa > 0:
        cands.append(seg(upper, torch.zeros_like(rho), mid, h))
        cands.append(seg(lower, torch.zeros_like(rho), mid, h))
    else:  # κ = 0: a slab in z0, rho free
        cands = [(z0.clamp(min=lower, max=upper), rho)]
    best0, best1 = cands[0]
    bestd = (best0 - z0) ** 2 + (best1 - rho) ** 2
    for a, b in cands[1:]:
        d = (a - z0) ** 2 + (b - rho) ** 2
        better = d < bestd
        best0, best1, bestd = (
            torch.where(better, a, best0),
            torch.where(better, b, best1),
            torch.where(better, d, bestd),
        )
    p0 = torch.where(inside, z0, best0)
    prho = torch.where(inside, rho, best1)
    scale = torch.where(rho > 0, prho / rho.clamp_min(1e-300), torch.zeros_like(rho))
    return p0, zw * scale.unsqueeze(-1)


@dataclass(frozen=True)
class RobustSLSResult:
    """SLS-ADMM result: controller ``u = K x + k`` with ``P(b <= u_t <= c) >= η`` row-wise (8.4)-(8.5).

    Attributes:
        K: ``(N*nu, N*nx)``; k: ``(N*nu,)``; d_u: ``(N*nu,)`` mean control plan (``Ψu``'s first column);
        Phi_u: ``(N*nu, N*nx)``; Phi_x: ``(N*nx, N*nx)``; mean_u, std_u: ``(N*nu,)`` predicted mean and
        standard deviation of each control; iterations; converged; primal_residual.
    """

    K: torch.Tensor
    k: torch.Tensor
    d_u: torch.Tensor
    Phi_u: torch.Tensor
    Phi_x: torch.Tensor
    mean_u: torch.Tensor
    std_u: torch.Tensor
    iterations: int
    converged: bool
    primal_residual: float


def sls_admm(
    A: torch.Tensor,
    B: torch.Tensor,
    Q: torch.Tensor,
    R: torch.Tensor,
    x_d: torch.Tensor,
    w_mean: torch.Tensor,
    w_std: torch.Tensor,
    u_min: float,
    u_max: float,
    eta: float = 0.8,
    horizon: int | None = None,
    rho: float = 1.0,
    max_iter: int = 2000,
    tol: float = 1e-7,
) -> RobustSLSResult:
    """Robust SLS with control-bound chance constraints (Section 8.2) solved by ADMM (SLS-ADMM).

    Decision variable ``Ψu = [d̄_u, Φu]`` ``(N*nu, 1 + N*nx)`` (the thesis's ``[d_u' Φu']'`` read as
    a horizontal stack so that ``u = Ψu v`` with ``v = [1; w - μ_w]``); ``Ψx = [Sx μ_w, Sx] + Su Ψu``.
    Expected cost ``E ||Ψx v - x_d||^2_Q + ||Ψu v||^2_R`` with ``Σ_v = blkdiag(0, Σ_w)``, constraints:
    each row ``Ψu^i`` satisfies (8.4) and (8.5), ``b <= μ_v'Ψu^i ± Ψ^{-1}(η) ||Σ_v^{1/2} Ψu^i|| <= c``,
    and ``Φu`` is lower block triangular. ADMM on the scaled copy ``Z = Ψu D``, ``D = Σ_v^{1/2}`` with
    ``D_00 = 1``: the ``Ψu``-update is, column by column, the trailing-block solve of
    :func:`solve_block_columns` with ``H + ρ/2 I`` (the same structure as (A.22)); the ``Z``-update is
    the row-wise projection :func:`project_chance_box`.

    Args:
        A, B: dynamics (``(*, nx, nx)`` with ``horizon=N`` or time-varying ``(N-1, ...)``), unbatched.
        Q: ``(N*nx, N*nx)`` PSD; R: ``(N*nu, N*nu)`` PD; x_d: ``(N, nx)``.
        w_mean: ``(N*nx,)`` mean of ``w`` (its first block is the mean initial state);
        w_std: ``(N*nx,)`` positive standard deviations of ``w`` (diagonal ``Σ_w``).
        u_min, u_max: control bounds; eta: safety probability in ``[0.5, 1)``.
        rho, max_iter, tol: ADMM settings (stop when primal and dual residuals ``< tol`` relative).

    Returns:
        :class:`RobustSLSResult`.
    """
    At, Bt, N = _dynamics(A, B, horizon)
    if At.ndim != 3:
        raise ValueError("sls_admm takes unbatched dynamics")
    nx, nu = Bt.shape[-2], Bt.shape[-1]
    _check_stack("Q", Q, N * nx)
    _check_stack("R", R, N * nu)
    check_psd("Q", Q)
    check_psd("R", R, strict=True)
    _check_tensor("w_mean", w_mean, 1)
    _check_tensor("w_std", w_std, 1)
    if w_mean.shape != (N * nx,) or w_std.shape != (N * nx,):
        raise ValueError(f"w_mean and w_std must have shape ({N * nx},)")
    if (w_std <= 0).any():
        raise ValueError("w_std must be positive (diagonal Σ_w)")
    if not (0.5 <= eta < 1.0):
        raise ValueError(f"eta must be in [0.5, 1), got {eta}")
    if not u_min < u_max:
        raise ValueError(f"u_min must be < u_max, got {u_min}, {u_max}")
    kappa = float(torch.distributions.Normal(0.0, 1.0).icdf(torch.tensor(eta, dtype=torch.float64)))
    Sx, Su = stacked_transfer_matrices(At, Bt)
    xd = x_d.reshape(-1)
    SuT_Q = Su.T @ Q
    H = SuT_Q @ Su + R
    eye = torch.eye(N * nu, dtype=H.dtype, device=H.device)
    U = trailing_cholesky(H + 0.5 * rho * eye, "Su'Q Su + R + ρ/2 I")
    # linear terms g_j of each column: mean column  Su'Q (x_d - Sx μ_w); noise columns  -Su'Q Sx[:, j]
    g = torch.cat([(SuT_Q @ (xd - Sx @ w_mean)).unsqueeze(-1), -(SuT_Q @ Sx)], dim=-1)  # (N*nu, 1+N*nx)
    Dg = torch.cat([w_std.new_ones(1), w_std])  # diag of D = Σ_v^{1/2} with the mean column scaled by 1
    col_starts = torch.cat([torch.zeros(1, dtype=torch.long), torch.arange(N * nx) // nx])
    Z = torch.zeros_like(g)
    Lam = torch.zeros_like(g)
    converged, r_norm, iterations = False, math.inf, 0
    for it in range(1, max_iter + 1):
        iterations = it
        # Ψ-update: per column j, (H + ρ/2 I) ψ = g_j + ρ/2 (Z_j - Λ_j)/D_j on the allowed rows
        Psi = solve_block_columns(U, g + 0.5 * rho * (Z - Lam) / Dg, nu, col_starts)
        PD = Psi * Dg
        Z_old = Z
        z0, zw = project_chance_box(PD[:, 0] + Lam[:, 0], PD[:, 1:] + Lam[:, 1:], u_min, u_max, kappa)
        Z = torch.cat([z0.unsqueeze(-1), zw], dim=-1)
        Lam = Lam + PD - Z
        r_norm = float((PD - Z).norm())
        s_norm = float(rho * (Z - Z_old).norm())
        scale = max(1.0, float(PD.norm()), float(Z.norm()))
        if r_norm <= tol * scale and s_norm <= tol * scale:
            converged = True
            break
    # feasible controller from the projected copy Z (rows satisfy (8.4)-(8.5) exactly)
    Psi = Z / Dg
    d_u = Psi[:, 0]
    Phi_u = Psi[:, 1:] * block_lower_mask(N, N, nu, nx, dtype=Psi.dtype)
    Phi_x = Sx + Su @ Phi_u
    K = feedback_from_responses(Phi_x, Phi_u)
    d_x = Su @ d_u + Sx @ w_mean  # mean state plan
    k = d_u - K @ d_x  # u = K (x - d̄_x) + d̄_u
    std_u = (Phi_u * w_std).norm(dim=-1)
    return RobustSLSResult(
        K=K, k=k, d_u=d_u, Phi_u=Phi_u, Phi_x=Phi_x, mean_u=d_u, std_u=std_u, iterations=iterations,
        converged=converged, primal_residual=r_norm,
    )  # fmt: skip


@dataclass(frozen=True)
class LQTADMMResult:
    """LQT-ADMM result: affine feedback ``u_t = K_t x_t + k_t``, ``K (T, nu, nx)``, ``k (T, nu)``.

    Only the nominal controls ``u`` ``(T, nu)`` (from the mean initial state) satisfy the bounds.
    """

    K: torch.Tensor
    k: torch.Tensor
    u: torch.Tensor
    iterations: int
    converged: bool


def lqt_admm(
    A: torch.Tensor,
    B: torch.Tensor,
    Q: torch.Tensor,
    R: torch.Tensor,
    x_d: torch.Tensor,
    x0: torch.Tensor,
    u_min: float,
    u_max: float,
    horizon: int,
    rho: float = 1.0,
    max_iter: int = 2000,
    tol: float = 1e-7,
) -> LQTADMMResult:
    """Non-robust LQT-ADMM baseline (Section 8.2): ``b <= u_t <= c`` on the nominal trajectory only.

    ADMM with the split ``u = z``, ``z`` in the box: the ``u``-update is an LQT with control cost
    ``||u||^2_R + ρ/2 ||u - (z - λ)||^2`` solved by the Riccati recursion
    (:func:`control.lqt.riccati_lqt` with ``R' = R + ρ/2 I`` and ``u_d' = R'^{-1} ρ/2 (z - λ)``); the
    gains of the last update give the feedback controller, which only knows the nominal constraint.

    Args:
        A: ``(nx, nx)``; B: ``(nx, nu)``; Q: ``(T, nx, nx)`` blocks of ``x_1..x_T``; R: ``(T, nu, nu)``;
        x_d: ``(T, nx)``; x0: ``(nx,)`` nominal initial state; horizon: ``T`` (number of controls).

    Returns:
        :class:`LQTADMMResult`.
    """
    if not u_min < u_max:
        raise ValueError(f"u_min must be < u_max, got {u_min}, {u_max}")
    nu = B.shape[-1]
    T = horizon
    eye = torch.eye(nu, dtype=R.dtype, device=R.device)
    Rp = R + 0.5 * rho * eye
    z = x0.new_zeros(T, nu)
    lam = x0.new_zeros(T, nu)
    converged, it = False, 0
    for it in range(1, max_iter + 1):
        ud = torch.linalg.solve(Rp, 0.5 * rho * (z - lam).unsqueeze(-1)).squeeze(-1)
        ric = riccati_lqt(A, B, Q, Rp, x_d, ud, horizon=T, validate=(it == 1))
        _, u = ric.rollout(A, B, x0, horizon=T)
        z_old = z
        z = (u + lam).clamp(u_min, u_max)
        lam = lam + u - z
        scale = max(1.0, float(u.norm()))
        if float((u - z).norm()) <= tol * scale and float(rho * (z - z_old).norm()) <= tol * scale:
            converged = True
            break
    return LQTADMMResult(K=ric.K, k=ric.k, u=u, iterations=it, converged=converged)
