"""Pseudoinverse, nullspace projector and rank tolerances (thesis Appendix A.2, A.4–A.8, Eq. 5.8).

Rank decisions that hold on any BLAS
------------------------------------
A pseudoinverse inverts the singular values above a threshold and treats the others as zero. If
the threshold is below the round-off of the matrix actually decomposed, a round-off singular
value (``1e-16``, pointing in a direction that depends on the last bits of a BLAS kernel) is
inverted into a step of ``1e16``. The classic default ``max(m, n) · eps · σ_max`` is relative to
the *product* that is decomposed, whereas its round-off is relative to its *factors*: for the
projected Jacobian ``J N`` of a task that conflicts with a higher one, ``J N`` is round-off only
(``σ_max ≈ 1e-16``), yet any relative threshold keeps it. This happened on an AMD EPYC with MKL:
``hierarchical_ik`` returned task errors of 1e12 (issue 24).

The round-off model used here (``ε`` = machine epsilon, ``C`` = :data:`ROUNDOFF_SAFETY`):

- a matrix given by the caller is decomposed with a backward error ``≲ max(m, n) ε ‖J‖``
  (Golub & Van Loan, Section 8.6): default ``rtol = C max(m, n) ε``;
- a product ``F_1 ⋯ F_k`` carries ``≲ size · ε · ‖F_1‖ ⋯ ‖F_k‖`` (:func:`roundoff_atol` with
  ``scale = Π ‖F_i‖``), whatever its own ``σ_max``;
- a projector ``N = I - X^† X`` computed with round-off deviates from the exact one by
  ``≲ n ε κ(X)``, ``κ`` the condition number of the inverted part of ``X`` (the perturbation of
  an invariant subspace is inversely proportional to its gap), so a product with ``N`` gets
  ``cond = κ`` in :func:`roundoff_atol`.

The absolute threshold ``atol`` of :func:`pinv` / :func:`nullspace` carries these bounds; the
solvers of this package pass it for every product they decompose. Norms in the bounds are
Frobenius norms (an upper bound of the spectral norm; a larger threshold only cuts directions
that the product cannot resolve anyway).
"""

from __future__ import annotations

import torch

from anticipatory.control.validation import check_nonneg, check_tensor

__all__ = [
    "ROUNDOFF_SAFETY",
    "default_rtol",
    "roundoff_atol",
    "matrix_scale",
    "pinv",
    "pinv_and_condition",
    "nullspace",
    "nullspace_and_condition",
    "nullspace_from_pinv",
    "quad",
]

ROUNDOFF_SAFETY = 10.0
"""Factor between a round-off bound and the rank threshold built on it."""


def default_rtol(J: torch.Tensor) -> float:
    """Default relative rank tolerance ``C · max(m, n) · eps`` for a given ``J (*B, m, n)``."""
    return ROUNDOFF_SAFETY * max(J.shape[-2], J.shape[-1]) * torch.finfo(J.dtype).eps


def matrix_scale(A: torch.Tensor) -> torch.Tensor:
    """Detached Frobenius norm ``(*B,)`` of ``A (*B, m, n)`` (an upper bound of ``‖A‖_2``)."""
    return torch.linalg.matrix_norm(A.detach(), ord="fro")


def roundoff_atol(
    scale: torch.Tensor | float, size: int, dtype: torch.dtype, cond: torch.Tensor | float = 0.0
) -> torch.Tensor | float:
    """Absolute rank threshold ``C · size · eps · scale · (1 + cond)`` for a computed product.

    Args:
        scale: ``(*B,)`` or a float, the product of the factors' norms (:func:`matrix_scale`).
        size: the longest inner/outer dimension of the product (``max`` of the shapes involved).
        dtype: floating dtype of the computation (its ``eps``).
        cond: ``(*B,)`` or a float, the condition number of the pseudoinverted factor behind a
            projector in the product (0 if there is none).

    Returns:
        ``(*B,)`` tensor (or a float), detached.
    """
    eps = torch.finfo(dtype).eps
    out = ROUNDOFF_SAFETY * max(int(size), 1) * eps * (1.0 + cond) * scale
    return out.detach() if isinstance(out, torch.Tensor) else out


class _PinvSVD(torch.autograd.Function):
    """SVD pseudoinverse (A.5) / damped pseudoinverse (A.7) with a rank-robust backward.

    torch's SVD backward divides by differences of singular values and is undefined for the
    repeated zero singular values of the rank-deficient matrices this chapter works with
    (e.g. ``Q⁽¹⁾ Su`` with a sparse ``Q⁽¹⁾``). We therefore differentiate the closed forms instead:

    - undamped, rank locally constant: the Golub–Pereyra derivative
      ``dX = -X dJ X + X Xᵀ dJᵀ (I - J X) + (I - X J) dJᵀ Xᵀ X`` with ``X = J^†``;
    - damped: ``X = (JᵀJ + λI)^-1 Jᵀ`` (5.8), which is smooth in ``J``; its derivative is
      ``dX = M^-1 dJᵀ - M^-1 (dJᵀ J + Jᵀ dJ) X`` with ``M = JᵀJ + λI``.

    The backward is written with differentiable torch operations, so double backward works.
    The second output, the condition number ``σ_max / σ_min`` of the inverted singular values
    ``(*B,)`` (0 where none is inverted), is not differentiable.
    """

    @staticmethod
    def forward(ctx, J, damping, rtol, atol):  # type: ignore[override]
        # Eq. (A.4): J = U Σ Vᵀ (reduced SVD; the zero block is cut by the rank threshold)
        U, S, Vh = torch.linalg.svd(J, full_matrices=False)  # (*B,m,k), (*B,k), (*B,k,n)
        smax = S.amax(dim=-1, keepdim=True)  # (*B, 1)
        thr = rtol * smax
        if atol is not None:
            thr = torch.maximum(thr, torch.as_tensor(atol, dtype=S.dtype, device=S.device).unsqueeze(-1))
        keep = S > thr  # non-zero singular values Σ_1
        safe = torch.where(keep, S, torch.ones_like(S))
        if damping > 0.0:
            # Eq. (A.7): Σ_1^‡ = Σ_1 (Σ_1² + λ I)^-1 (zero singular values give 0 as well)
            s_inv = torch.where(keep, S / (S * S + damping), torch.zeros_like(S))
        else:
            # Eq. (A.5): Σ_1^-1 on the non-zero singular values
            s_inv = torch.where(keep, 1.0 / safe, torch.zeros_like(S))
        X = Vh.mT @ (s_inv.unsqueeze(-1) * U.mT)  # (*B, n, m) = V_1 Σ_1^† U_1ᵀ
        smin = torch.where(keep, S, torch.full_like(S, torch.inf)).amin(dim=-1)  # (*B,)
        cond = torch.where(keep.any(-1), smax.squeeze(-1) / smin, torch.zeros_like(smin))
        ctx.damping = damping
        ctx.save_for_backward(J, X)
        ctx.mark_non_differentiable(cond)
        return X, cond

    @staticmethod
    def backward(ctx, G, _g_cond):  # type: ignore[override]
        J, X = ctx.saved_tensors  # J (*B, m, n), X (*B, n, m), G (*B, n, m)
        lam = ctx.damping
        if lam > 0.0:
            n = J.shape[-1]
            eye = torch.eye(n, dtype=J.dtype, device=J.device)
            M = J.mT @ J + lam * eye  # (*B, n, n), symmetric positive definite
            MiG = torch.linalg.solve(M, G)  # (*B, n, m) = M^-1 G
            grad = MiG.mT - J @ X @ MiG.mT - J @ MiG @ X.mT
        else:
            m, n = J.shape[-2], J.shape[-1]
            Im = torch.eye(m, dtype=J.dtype, device=J.device)
            In = torch.eye(n, dtype=J.dtype, device=J.device)
            grad = -X.mT @ G @ X.mT + (Im - J @ X) @ G.mT @ X @ X.mT + X.mT @ X @ G.mT @ (In - X @ J)
        return grad, None, None, None


def _check_atol(atol: object) -> torch.Tensor | float | None:
    if atol is None:
        return None
    if isinstance(atol, torch.Tensor):
        atol = atol.detach()
        if not bool(torch.isfinite(atol).all()) or bool((atol < 0).any()):
            raise ValueError("atol must be finite and non-negative")
        return atol
    return check_nonneg("atol", atol)


def pinv_and_condition(
    J: torch.Tensor, damping: float = 0.0, rtol: float | None = None, atol: torch.Tensor | float | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`pinv` and the condition number ``(*B,)`` of the inverted singular values (detached).

    The condition number enters :func:`roundoff_atol` for products with the projector ``I - J^† J``.
    """
    J = check_tensor("J", J, 2)
    damping = check_nonneg("damping", damping)
    rtol = default_rtol(J) if rtol is None else check_nonneg("rtol", rtol)
    atol = _check_atol(atol)
    if J.shape[-1] == 0 or J.shape[-2] == 0:
        return J.new_zeros(*J.shape[:-2], J.shape[-1], J.shape[-2]), J.new_zeros(J.shape[:-2])
    return _PinvSVD.apply(J, damping, rtol, atol)


def pinv(
    J: torch.Tensor, damping: float = 0.0, rtol: float | None = None, atol: torch.Tensor | float | None = None
) -> torch.Tensor:
    """Moore–Penrose pseudoinverse by SVD, optionally damped.

    Eq. (A.5) ``J^† = V_1 Σ_1^-1 U_1ᵀ`` (undamped) and Eq. (A.7)/(5.8)
    ``J^‡ = V_1 Σ_1 (Σ_1² + λ I)^-1 U_1ᵀ = Jᵀ (J Jᵀ + λ I)^-1`` (damped).

    Args:
        J: ``(*B, m, n)`` matrices.
        damping: damping factor ``λ ≥ 0`` of (5.8).
        rtol: singular values ``≤ rtol · σ_max`` count as zero (default :func:`default_rtol`,
            ``10 · max(m, n) · eps``).
        atol: ``(*B,)`` tensor or float; singular values ``≤ atol`` count as zero too. Give the
            round-off bound of how ``J`` was computed (:func:`roundoff_atol`) when ``J`` is a
            product: its round-off does not scale with its own ``σ_max`` (see the module note).

    Returns:
        ``(*B, n, m)``. Differentiable (valid where the rank is locally constant when ``λ = 0``).
    """
    return pinv_and_condition(J, damping=damping, rtol=rtol, atol=atol)[0]


def nullspace_from_pinv(J: torch.Tensor, Jp: torch.Tensor) -> torch.Tensor:
    """``I - J^† J`` ``(*B, n, n)`` from ``J (*B, m, n)`` and its (damped) pseudoinverse ``Jp (*B, n, m)``."""
    eye = torch.eye(J.shape[-1], dtype=J.dtype, device=J.device)
    return eye - Jp @ J


def nullspace_and_condition(
    J: torch.Tensor, damping: float = 0.0, rtol: float | None = None, atol: torch.Tensor | float | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`nullspace` and the condition number ``(*B,)`` of the inverted part of ``J`` (detached)."""
    Jp, cond = pinv_and_condition(J, damping=damping, rtol=rtol, atol=atol)
    return nullspace_from_pinv(J, Jp), cond


def nullspace(
    J: torch.Tensor, damping: float = 0.0, rtol: float | None = None, atol: torch.Tensor | float | None = None
) -> torch.Tensor:
    """Nullspace projector ``N = I - J^† J``.

    Undamped this is Eq. (A.6) ``N = V_2 V_2ᵀ``; damped it is Eq. (A.8)
    ``N = V_2 V_2ᵀ + V_1 (I - Σ_1^‡ Σ_1) V_1ᵀ`` (identical to ``I - J^‡ J``), which is no longer an
    exact projector (the second term is the damping error).

    Args:
        J: ``(*B, m, n)``.
        damping, rtol, atol: as in :func:`pinv`.

    Returns:
        ``(*B, n, n)``, symmetric. Differentiable like :func:`pinv`.
    """
    return nullspace_and_condition(J, damping=damping, rtol=rtol, atol=atol)[0]


def quad(v: torch.Tensor, Q: torch.Tensor) -> torch.Tensor:
    """``vᵀ Q v`` for ``v (*B, n)``, ``Q (*B, n, n)`` -> ``(*B,)``."""
    return (v.unsqueeze(-2) @ Q @ v.unsqueeze(-1)).squeeze(-1).squeeze(-1)
