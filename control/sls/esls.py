"""eSLS, Algorithm 4 of the thesis (Section 4.3, Appendix A.3), dense and structured.

:func:`esls` returns the controller ``u = K x + k`` with memory and, on request, the fast
adaptation maps of Section 4.3.2. ``method="dense"`` is the stacked-matrix solver of
:mod:`anticipatory.control.sls.core`; ``method="structured"`` (:mod:`anticipatory.control.sls.structured`) solves
the same
problem without ``(N*nx)^2`` matrices. Stacking conventions: :mod:`anticipatory.control.sls.core`.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from anticipatory.control.feedback import FeedbackLaw
from anticipatory.control.options import Option
from anticipatory.control.sls.common import check_stack, mv, stacked_dynamics
from anticipatory.control.sls.core import sls_feedback, stacked_transfer_matrices, trailing_solve
from anticipatory.control.sls.precision import BlockPrecision, Precision, precision_matmul
from anticipatory.control.sls.structured import structured_esls
from anticipatory.control.validation import check_batch_shapes, check_psd, check_same_dtype, check_tensor

__all__ = ["esls", "ESLSResult", "SLSMethod"]


def _block_sparse_mv(M: torch.Tensor, v: torch.Tensor, n: int, transpose: bool) -> torch.Tensor:
    """``M v`` (or ``M' v``) using only the nonzero ``n``-blocks of an unbatched ``v`` ``(N*n,)``.

    ``M`` is ``(m, N*n)`` (``transpose=False``) or ``(N*n, m)`` (``transpose=True``); batched ``v``
    or ``v`` with more than half of its blocks nonzero use the full product.
    """
    if v.ndim == 1:
        nz = torch.nonzero(v.reshape(-1, n).abs().amax(-1) > 0).squeeze(-1)  # (b,) nonzero blocks
        if 2 * nz.numel() <= v.shape[0] // n:
            idx = (nz.unsqueeze(-1) * n + torch.arange(n, device=v.device)).reshape(-1)
            return M[idx].transpose(0, 1) @ v[idx] if transpose else M[:, idx] @ v[idx]
    return mv(M.transpose(-1, -2), v) if transpose else mv(M, v)


class SLSMethod(Option):
    """Solver of :func:`esls`/:func:`anticipatory.control.sls.isls`: dense stacked matrices or block-structured."""

    __option__ = "method"
    AUTO = "auto"
    DENSE = "dense"
    STRUCTURED = "structured"


@dataclass(frozen=True)
class ESLSResult:
    """Extended SLS controller ``u = K x + k = K (x - d_x) + d_u`` (Alg. 4, (4.7)-(4.9)).

    Attributes:
        K: ``(*B, N*nu, N*nx)`` lower block-triangular feedback with memory.
        k: ``(*B, N*nu)`` feedforward ``(I - K Su) d_u``.
        d_x: ``(*B, N*nx)``, d_u: ``(*B, N*nu)`` planned states/controls from zero initial state (A.26-A.27).
        Phi_x, Phi_u: closed-loop responses; Sx, Su: transfer matrices. With the structured solver
            (``method="structured"``) ``Phi_x`` and ``Sx`` ``(N*nx)^2`` are not formed (``None``; see
            :meth:`phi_x`).
        F_x: ``(*B, N*nu, N*nx)``, F_u: ``(*B, N*nu, N*nu)`` adaptation maps ``k = F_x x_d + F_u u_d``
            (Section 4.3.2); F_q ``(*B, N*nu, N*nx)``, F_r ``(*B, N*nu, N*nu)``: the same maps for the
            linear terms, ``k = F_q q + F_r r`` with ``F_q = (I - K Su) H^{-1} Su'``,
            ``F_r = (I - K Su) H^{-1}``, ``F_x = F_q Q``, ``F_u = F_r R``. ``None`` unless
            ``adaptation=True``. The structured solver keeps ``F_r, F_u`` only (``F_x, F_q`` are
            ``(N*nu, N*nx)``) and applies ``F_q q = F_r Su' q`` with the adjoint recursion.
        nx, nu, N: sizes. A_t, B_t: the dynamics ``(N-1, nx, nx)``, ``(N-1, nx, nu)`` and Q, R the
        precisions (kept by the structured solver for :meth:`adapt`; references, not copies).
    """

    K: torch.Tensor
    k: torch.Tensor
    d_x: torch.Tensor
    d_u: torch.Tensor
    Phi_x: torch.Tensor | None
    Phi_u: torch.Tensor
    Sx: torch.Tensor | None
    Su: torch.Tensor
    nx: int
    nu: int
    N: int
    F_x: torch.Tensor | None = None
    F_u: torch.Tensor | None = None
    F_q: torch.Tensor | None = None
    F_r: torch.Tensor | None = None
    A_t: torch.Tensor | None = None
    B_t: torch.Tensor | None = None
    Q: Precision | None = None
    R: torch.Tensor | None = None

    def phi_x(self) -> torch.Tensor:
        """``Φx`` ``(*B, N*nx, N*nx)``; formed on demand (``Sx + Su Φu``) when the solver did not keep it."""
        if self.Phi_x is not None:
            return self.Phi_x
        Sx, _ = stacked_transfer_matrices(self.A_t, self.B_t)
        return Sx + self.Su @ self.Phi_u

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

        A matrix-vector product only (Section 4.3.2); exact in the linear-quadratic case. Only the
        nonzero time blocks of an unbatched ``q`` enter the product (a target that moves at a few
        time steps costs a few columns of ``F_q``), so ``k + adapt(q=Δq)`` is the cheap update for a
        change ``Δq`` of the linear term.

        Args:
            x_d: ``(*B, N, nx)`` or q: ``(*B, N*nx)`` (exactly one); u_d: ``(*B, N, nu)`` or r: ``(*B, N*nu)``
            (at most one, default zero).

        Returns:
            k: ``(*B, N*nu)``.
        """
        if self.F_r is None:
            raise ValueError("adapt needs the F_x, F_u maps: solve with adaptation=True")
        if (x_d is None) == (q is None):
            raise ValueError("give exactly one of x_d and q")
        if u_d is not None and r is not None:
            raise ValueError("give at most one of u_d and r")
        if self.F_q is not None:  # dense maps (Section 4.3.2)
            if x_d is not None:
                k = mv(self.F_x, x_d.reshape(*x_d.shape[:-2], -1))
            else:
                k = _block_sparse_mv(self.F_q, q, self.nx, transpose=False)
            if u_d is not None:
                k = k + mv(self.F_u, u_d.reshape(*u_d.shape[:-2], -1))
            elif r is not None:
                k = k + mv(self.F_r, r)
            return k
        # structured: k = F_r (Su' q + r) with q = Q x_d, r = R u_d
        if x_d is not None:
            q = precision_matmul(self.Q, x_d.reshape(-1))
        if u_d is not None:
            r = mv(self.R, u_d.reshape(-1))
        rhs = _block_sparse_mv(self.Su, q, self.nx, transpose=True)
        if r is not None:
            rhs = rhs + r
        return mv(self.F_r, rhs)

    def feedback(self, k: torch.Tensor | None = None) -> FeedbackLaw:
        """The controller ``u = K x + k`` as a :class:`~anticipatory.control.feedback.FeedbackLaw`
        (``k`` overrides the feedforward, e.g. from :meth:`adapt`)."""
        return FeedbackLaw(self.K, self.k if k is None else k, self.nx, self.nu)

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
            x: ``(*B, N, nx)``; u: ``(*B, N, nu)`` (:meth:`FeedbackLaw.rollout
            <anticipatory.control.feedback.FeedbackLaw.rollout>`).
        """
        At, Bt, _ = stacked_dynamics(A, B, horizon)
        return self.feedback(k).rollout(At, Bt, x0, w=w)


def _references(
    N: int, nx: int, nu: int, Q: torch.Tensor, R: torch.Tensor, x_d, u_d, q, r
) -> tuple[torch.Tensor, torch.Tensor]:
    """Linear terms ``q = Q x_d`` ``(*B, N*nx)`` and ``r = R u_d`` ``(*B, N*nu)``."""
    if (x_d is None) == (q is None):
        raise ValueError("give exactly one of x_d (*B, N, nx) and q (*B, N*nx)")
    if x_d is not None:
        check_tensor("x_d", x_d, 2)
        if x_d.shape[-2:] != (N, nx):
            raise ValueError(f"x_d must have shape (..., {N}, {nx}), got {tuple(x_d.shape)}")
        xd = x_d.reshape(*x_d.shape[:-2], N * nx)
        q = precision_matmul(Q, xd) if isinstance(Q, BlockPrecision) else mv(Q, xd)
    else:
        check_tensor("q", q, 1)
        if q.shape[-1] != N * nx:
            raise ValueError(f"q must have shape (..., {N * nx}), got {tuple(q.shape)}")
    if u_d is not None and r is not None:
        raise ValueError("give at most one of u_d and r")
    if u_d is not None:
        check_tensor("u_d", u_d, 2)
        if u_d.shape[-2:] != (N, nu):
            raise ValueError(f"u_d must have shape (..., {N}, {nu}), got {tuple(u_d.shape)}")
        r = mv(R, u_d.reshape(*u_d.shape[:-2], N * nu))
    elif r is None:
        r = q.new_zeros(N * nu)
    else:
        check_tensor("r", r, 1)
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
    method: SLSMethod | str = "auto",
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
        method: ``"dense"`` (stacked ``Sx``, ``Φx`` ``(N*nx)^2``), ``"structured"``
            (:func:`anticipatory.control.sls.structured.structured_esls`: no ``(N*nx)^2`` matrix, unbatched, equal to
            the dense solver) or ``"auto"`` (structured iff ``Q`` is a
            :class:`~anticipatory.control.sls.precision.BlockPrecision`).

    Returns:
        :class:`ESLSResult`.
    """
    At, Bt, N = stacked_dynamics(A, B, horizon)
    nx, nu = Bt.shape[-2], Bt.shape[-1]
    check_same_dtype(A=At, B=Bt, Q=Q.diag if isinstance(Q, BlockPrecision) else Q, R=R, x_d=x_d, u_d=u_d, q=q, r=r)
    method = SLSMethod.parse(method, "method")
    structured = method is SLSMethod.STRUCTURED or (method is SLSMethod.AUTO and isinstance(Q, BlockPrecision))
    if isinstance(Q, BlockPrecision):
        if Q.shape != (N * nx, N * nx):
            raise ValueError(
                f"Q must have shape ({N * nx}, {N * nx}) (stacked over N time steps), got {tuple(Q.shape)}"
            )
        if not structured:
            Q = Q.to_dense()
    else:
        check_stack("Q", Q, N * nx)
    check_stack("R", R, N * nu)
    shapes = {"A": At.shape[:-3], "Q": Q.shape[:-2], "R": R.shape[:-2]}
    for name, v, nd in (("x_d", x_d, 2), ("q", q, 1), ("u_d", u_d, 2), ("r", r, 1)):
        if torch.is_tensor(v):
            shapes[name] = v.shape[:-nd]
    q, r = _references(N, nx, nu, Q, R, x_d, u_d, q, r)
    check_batch_shapes(**shapes)  # a ValueError naming the argument, not torch's RuntimeError deep inside
    if structured:
        if At.ndim != 3 or (not isinstance(Q, BlockPrecision) and Q.ndim != 2) or R.ndim != 2 or q.ndim != 1:
            raise ValueError("method='structured' takes unbatched A (N-1, nx, nx), B, Q, R, q and r")
        if validate:
            check_psd("R", R, strict=True)
            if isinstance(Q, BlockPrecision):
                check_psd("Q", Q.diag)  # necessary (diagonal blocks of a PSD matrix are PSD)
            else:
                check_psd("Q", Q)
        s = structured_esls(At, Bt, Q, R, q, r.expand(N * nu), adaptation=adaptation)
        return ESLSResult(
            K=s.K, k=s.k, d_x=s.d_x, d_u=s.d_u, Phi_x=None, Phi_u=s.Phi_u, Sx=None, Su=s.Su, nx=nx, nu=nu, N=N,
            F_u=s.F_u, F_r=s.F_r, A_t=At, B_t=Bt, Q=Q, R=R,
        )  # fmt: skip
    Sx, Su = stacked_transfer_matrices(At, Bt)
    fb = sls_feedback(Sx, Su, Q, R, nx, nu, validate=validate)
    U, K = fb.U, fb.K
    rhs = mv(Su.transpose(-1, -2), q) + r  # (*B, N*nu): Su'Q x_d + R u_d
    batch = torch.broadcast_shapes(U.shape[:-2], rhs.shape[:-1])
    Ub = U.expand(*batch, *U.shape[-2:])
    d_u = trailing_solve(Ub, rhs.expand(*batch, rhs.shape[-1]).unsqueeze(-1)).squeeze(-1)  # (A.26)
    d_x = mv(Su, d_u)  # (A.27)
    k = d_u - mv(K, d_x)  # k = (I - K Su) d_u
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
