"""Stacked precisions: viapoints, time correlations (4.13) and the block-sparse precision operator.

:func:`build_precision` assembles ``x'Qx - 2q'x + c`` from :class:`Viapoint` and
:class:`Correlation` terms, either as a dense ``(N*nx, N*nx)`` matrix or, with
``structured=True``, as a :class:`BlockPrecision`: the ``N`` diagonal blocks plus the few
off-diagonal blocks that correlations create. The structured eSLS/iSLS solvers
(:mod:`anticipatory.control.sls.structured`) only ever multiply by ``Q``, so a horizon of ``N = 401`` steps of a
31-D state (Section 4.4.2) never materialises the ``12431^2`` dense matrix (1.2 GB in float64).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from anticipatory.control.validation import check_psd, check_tensor

__all__ = ["Viapoint", "Correlation", "BlockPrecision", "build_precision", "precision_matmul"]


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


@dataclass(frozen=True)
class BlockPrecision:
    """Symmetric stacked precision ``(N*n, N*n)`` stored as its nonzero ``(n, n)`` blocks.

    Attributes:
        diag: ``(N, n, n)`` diagonal blocks ``Q(t, t)``.
        rows, cols: ``(K,)`` long tensors, block indices of the off-diagonal blocks (``rows != cols``;
            both ``(t1, t2)`` and ``(t2, t1)`` are stored, so the operator is symmetric).
        blocks: ``(K, n, n)`` with ``blocks[k] = Q(rows[k], cols[k])``.

    Only products are needed by the structured solvers: :meth:`matmul` costs ``O(N n^2 m)`` for an
    ``(N*n, m)`` right-hand side instead of ``O(N^2 n^2 m)``.
    """

    diag: torch.Tensor
    rows: torch.Tensor
    cols: torch.Tensor
    blocks: torch.Tensor

    @property
    def N(self) -> int:
        return self.diag.shape[0]

    @property
    def n(self) -> int:
        return self.diag.shape[-1]

    @property
    def shape(self) -> torch.Size:
        return torch.Size((self.N * self.n, self.N * self.n))

    @property
    def dtype(self) -> torch.dtype:
        return self.diag.dtype

    @property
    def device(self) -> torch.device:
        return self.diag.device

    @property
    def T(self) -> BlockPrecision:  # noqa: N802  (symmetric: the transpose is itself)
        return self

    def matmul(self, M: torch.Tensor) -> torch.Tensor:
        """``Q @ M`` for ``M`` ``(N*n,)`` or ``(N*n, m)``; returns the same shape."""
        N, n = self.N, self.n
        if M.shape[0] != N * n:
            raise ValueError(f"BlockPrecision.matmul expects {N * n} rows, got {tuple(M.shape)}")
        Mb = M.reshape(N, n, -1)  # (N, n, m)
        Y = self.diag @ Mb  # (N, n, m)
        if self.rows.numel():
            Y = Y.index_add(0, self.rows, self.blocks @ Mb[self.cols])  # off-diagonal blocks (4.13)
        return Y.reshape(M.shape)

    def __matmul__(self, M: torch.Tensor) -> torch.Tensor:
        return self.matmul(M)

    def __rmatmul__(self, M: torch.Tensor) -> torch.Tensor:
        """``M @ Q`` for ``M`` ``(m, N*n)`` (``= (Q M')'``, ``Q`` symmetric)."""
        return self.matmul(M.transpose(-1, -2)).transpose(-1, -2)

    def to_dense(self) -> torch.Tensor:
        """The dense ``(N*n, N*n)`` matrix."""
        N, n = self.N, self.n
        Q = self.diag.new_zeros(N, N, n, n)  # (t, s, n, n) blocks
        idx = torch.arange(N, device=self.device)
        Q = Q.index_put((idx, idx), self.diag)
        if self.rows.numel():
            Q = Q.index_put((self.rows, self.cols), self.blocks, accumulate=True)
        return Q.transpose(1, 2).reshape(N * n, N * n)

    def diagonal_blocks(self) -> torch.Tensor:
        """``(N, n, n)`` diagonal blocks (what dynamic programming can use)."""
        return self.diag


Precision = torch.Tensor | BlockPrecision
"""A stacked precision: a dense ``(*B, N*n, N*n)`` tensor or a :class:`BlockPrecision`."""


def precision_matmul(Q: Precision, M: torch.Tensor) -> torch.Tensor:
    """``Q @ M`` for a dense ``Q`` ``(N*n, N*n)`` or a :class:`BlockPrecision`; ``M`` ``(N*n,)`` or ``(N*n, m)``."""
    if isinstance(Q, BlockPrecision):
        return Q.matmul(M)
    return Q @ M


def build_precision(
    N: int,
    nx: int,
    terms: Sequence[Viapoint | Correlation],
    dtype=torch.float64,
    device=None,
    return_constant: bool = False,
    structured: bool = False,
) -> (
    tuple[torch.Tensor | BlockPrecision, torch.Tensor]
    | tuple[torch.Tensor | BlockPrecision, torch.Tensor, torch.Tensor]
):
    """Stacked precision ``Q`` ``(N*nx, N*nx)`` and linear term ``q`` ``(N*nx,)``: terms ``= x'Qx - 2q'x + c``.

    A :class:`Viapoint` adds ``Q`` to block ``(t, t)`` and ``Q target`` to ``q_t``. A
    :class:`Correlation` adds, as in (4.13), ``Q(t1,t1) += C'Q_c C``, ``Q(t2,t2) += Q_c``,
    ``Q(t1,t2) += -C'Q_c``, ``Q(t2,t1) += -Q_c C`` and the linear terms of the offset ``c``:
    ``q_{t1} += -C'Q_c c``, ``q_{t2} += Q_c c`` (the thesis writes the cross terms with an extra
    factor 2 in the second line of (4.13); the block form of its last line, used here, is the
    correct expansion). Several terms may share time steps; they add up.

    Args:
        structured: return ``Q`` as a :class:`BlockPrecision` (no dense ``(N*nx)^2`` matrix).

    Returns:
        Q: ``(N*nx, N*nx)`` symmetric PSD (or a :class:`BlockPrecision`); q: ``(N*nx,)``. Pass ``q``
        to :func:`esls`/:func:`isls`. With ``return_constant`` also the constant ``c`` (a 0-d
        tensor), so that ``x'Qx - 2q'x + c`` is the exact sum of the terms.
    """
    diag = torch.zeros(N, nx, nx, dtype=dtype, device=device)
    off: dict[tuple[int, int], torch.Tensor] = {}
    q = torch.zeros(N, nx, dtype=dtype, device=device)
    eye = torch.eye(nx, dtype=dtype, device=device)
    const = torch.zeros((), dtype=dtype, device=device)

    def blk(t: int) -> int:
        if not (isinstance(t, int) and 0 <= t < N):
            raise ValueError(f"time index must be an int in [0, {N - 1}], got {t!r}")
        return t

    def add_off(t1: int, t2: int, M: torch.Tensor) -> None:
        if t1 == t2:
            diag[t1] += M
        else:
            off[(t1, t2)] = off[(t1, t2)] + M if (t1, t2) in off else M.clone()

    for i, term in enumerate(terms):
        if isinstance(term, Viapoint):
            check_tensor(f"terms[{i}].Q", term.Q)
            if term.Q.shape != (nx, nx) or term.target.shape != (nx,):
                raise ValueError(f"terms[{i}]: Viapoint Q must be ({nx}, {nx}) and target ({nx},)")
            check_psd(f"terms[{i}].Q", term.Q)
            s = blk(term.t)
            diag[s] += term.Q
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
            diag[s1] += C.T @ Qc @ C
            diag[s2] += Qc
            add_off(s1, s2, -C.T @ Qc)
            add_off(s2, s1, -Qc @ C)
            q[s1] += -C.T @ Qc @ c
            q[s2] += Qc @ c
            const = const + c @ Qc @ c
        else:
            raise TypeError(f"terms[{i}] must be a Viapoint or a Correlation, got {type(term).__name__}")
    diag = 0.5 * (diag + diag.transpose(-1, -2))
    keys = sorted(off)
    rows = torch.tensor([a for a, _ in keys], dtype=torch.long, device=device)
    cols = torch.tensor([b for _, b in keys], dtype=torch.long, device=device)
    blocks = (
        torch.stack([0.5 * (off[(a, b)] + off[(b, a)].T) for a, b in keys]) if keys else diag.new_zeros(0, nx, nx)
    )  # symmetrised: Q(t1, t2) = Q(t2, t1)'
    Qs = BlockPrecision(diag=diag, rows=rows, cols=cols, blocks=blocks)
    Q = Qs if structured else Qs.to_dense()
    q = q.reshape(-1)
    if return_constant:
        return Q, q, const
    return Q, q
