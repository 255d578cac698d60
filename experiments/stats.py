"""Statistics shared by the experiment families' claims tables: Holm's correction and the rank-biserial effect size.

One implementation for the pouring report (:mod:`anticipatory.experiments.pouring.report`) and the
Section 7.3 studies (:mod:`anticipatory.experiments.policies.stats`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import stats

__all__ = ["holm", "rank_biserial"]


def holm(p: Sequence[float]) -> np.ndarray:
    """Holm's step-down adjusted p-values of ``p (m,)``, in the input order (each ≤ 1).

    The i-th smallest p is multiplied by ``m − i`` (i from 0) and the running maximum is taken, so an
    adjusted p is below α exactly when Holm's procedure rejects that hypothesis at level α.
    """
    p = np.asarray(p, dtype=np.float64).reshape(-1)
    if np.any(~np.isfinite(p)) or np.any((p < 0) | (p > 1)):
        raise ValueError(f"p must be probabilities in [0, 1], got {p}")
    adj = np.empty_like(p)
    running = 0.0
    for i, j in enumerate(np.argsort(p, kind="mergesort")):
        running = max(running, min(1.0, (p.size - i) * p[j]))
        adj[j] = running
    return adj


def rank_biserial(d: np.ndarray) -> float:
    """Matched-pairs rank-biserial correlation (T₊ − T₋)/(T₊ + T₋) of the nonzero ``d``; 0 if none."""
    d = np.asarray(d, dtype=np.float64).reshape(-1)
    nz = d[d != 0]
    if nz.size == 0:
        return 0.0
    r = stats.rankdata(np.abs(nz))
    return float((r[nz > 0].sum() - r[nz < 0].sum()) / r.sum())
