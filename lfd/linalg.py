"""Batched linear algebra shared by every distribution and controller in :mod:`lfd`.

Covariances are stored as Cholesky factors; everything solves, nothing inverts. All functions
broadcast over leading batch dimensions and keep the dtype/device of their inputs.
"""

from __future__ import annotations

import torch

# The input checks live in the one validation module of both packages (re-exported here for lfd's callers).
from anticipatory.control.validation import check_finite, check_square

__all__ = [
    "sym",
    "check_finite",
    "check_square",
    "safe_cholesky",
    "cho_solve",
    "solve_tril_vec",
    "mahalanobis_sq",
    "logdet_chol",
    "chol_to_cov",
    "block_diag",
    "kron_eye",
    "batch_outer",
]


def sym(A: torch.Tensor) -> torch.Tensor:
    """Symmetric part ``(A + Aᵀ)/2`` of ``A`` (*B, D, D)."""
    return 0.5 * (A + A.transpose(-1, -2))


def safe_cholesky(
    A: torch.Tensor,
    *,
    name: str = "matrix",
    jitter: float | None = None,
    max_tries: int = 8,
) -> torch.Tensor:
    """Lower Cholesky factor of the symmetric positive-definite ``A`` (*B, D, D).

    ``A`` is symmetrised first. When the factorisation fails (round-off makes a PSD matrix
    numerically indefinite), a jitter ``ε·I`` is added, starting at ``jitter`` (default
    ``1e-10·mean|diag|`` for float64, ``1e-6`` relative for float32) and multiplied by 10 up to
    ``max_tries`` times. The jitter is only a numerical safeguard: a matrix that still fails — a
    genuinely indefinite one — raises ``ValueError`` naming ``name``.

    Returns:
        L: ``(*B, D, D)`` lower triangular with ``L Lᵀ ≈ A``.
    """
    check_square(A, name)
    check_finite(A, name)
    A = sym(A)
    L, info = torch.linalg.cholesky_ex(A)
    if not bool((info != 0).any()):
        return L
    scale = A.diagonal(dim1=-2, dim2=-1).abs().mean(-1, keepdim=True).clamp_min(torch.finfo(A.dtype).tiny)
    eps = jitter if jitter is not None else (1e-10 if A.dtype == torch.float64 else 1e-6)
    eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    for _ in range(max_tries):
        L, info = torch.linalg.cholesky_ex(A + (eps * scale)[..., None] * eye)
        if not bool((info != 0).any()):
            return L
        eps *= 10.0
    raise ValueError(
        f"{name} is not positive definite (Cholesky failed even with jitter {eps / 10:.1e}·mean|diag|)"
    )


def cho_solve(L: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``(L Lᵀ)⁻¹ b`` for L (*B, D, D) lower triangular and b (*B, D, M)."""
    return torch.cholesky_solve(b, L)


def solve_tril_vec(L: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``L⁻¹ x`` for L (*B, D, D) lower triangular and vectors x (*B, D); broadcasts."""
    shape = torch.broadcast_shapes(L.shape[:-2], x.shape[:-1])
    L = L.expand(*shape, *L.shape[-2:])
    x = x.expand(*shape, x.shape[-1])
    return torch.linalg.solve_triangular(L, x.unsqueeze(-1), upper=False).squeeze(-1)


def mahalanobis_sq(L: torch.Tensor, diff: torch.Tensor) -> torch.Tensor:
    """``diffᵀ (L Lᵀ)⁻¹ diff`` for L (*B, D, D), diff (*B, D) → (*B,)."""
    z = solve_tril_vec(L, diff)
    return (z * z).sum(-1)


def logdet_chol(L: torch.Tensor) -> torch.Tensor:
    """``log |L Lᵀ|`` for a Cholesky factor L (*B, D, D) → (*B,)."""
    return 2.0 * torch.log(L.diagonal(dim1=-2, dim2=-1)).sum(-1)


def chol_to_cov(L: torch.Tensor) -> torch.Tensor:
    """``L Lᵀ`` for L (*B, D, D)."""
    return L @ L.transpose(-1, -2)


def block_diag(*mats: torch.Tensor) -> torch.Tensor:
    """Batched block-diagonal matrix of ``mats`` each (*B, n_i, m_i) → (*B, Σn_i, Σm_i).

    Batch dims broadcast; unlike :func:`torch.block_diag` this works on batches.
    """
    if not mats:
        raise ValueError("block_diag needs at least one matrix")
    batch = torch.broadcast_shapes(*(m.shape[:-2] for m in mats))
    rows = sum(m.shape[-2] for m in mats)
    cols = sum(m.shape[-1] for m in mats)
    out = mats[0].new_zeros(*batch, rows, cols)
    r = c = 0
    for m in mats:
        out[..., r : r + m.shape[-2], c : c + m.shape[-1]] = m
        r += m.shape[-2]
        c += m.shape[-1]
    return out


def kron_eye(M: torch.Tensor, n: int) -> torch.Tensor:
    """``M ⊗ I_n`` for M (*B, p, q) → (*B, p·n, q·n)."""
    eye = torch.eye(n, dtype=M.dtype, device=M.device)
    p, q = M.shape[-2:]
    # (*B, p, 1, q, 1) * (n, 1, n) -> (*B, p, n, q, n)
    out = M[..., :, None, :, None] * eye[:, None, :]
    return out.reshape(*M.shape[:-2], p * n, q * n)


def batch_outer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Outer product ``a bᵀ`` for a (*B, D), b (*B, E) → (*B, D, E)."""
    return a.unsqueeze(-1) * b.unsqueeze(-2)
