"""Table 6.1's evaluation: the sampled targets, the success rule of Section 6.1.6 and the paired test.

Shared by DDP, DS-MIP and the FDDP peer benchmark.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch

TASK_SPACE = (0.25, 0.25, math.pi)
TARGET = (0.20, -0.20, math.pi / 2)  # the tracking target of Fig. 6.5

__all__ = ["TARGET", "TASK_SPACE", "paired_success_test", "sample_targets", "success_mask"]


def sample_targets(n: int, seed: int = 0) -> torch.Tensor:
    """``n`` targets uniform in the task space ``T`` of Section 6.1.6, ``(n, 3)`` float64."""
    if not isinstance(n, int) or n < 1:
        raise ValueError(f"n must be a positive int, got {n!r}")
    g = torch.Generator().manual_seed(seed)
    return (2 * torch.rand(n, 3, generator=g, dtype=torch.float64) - 1) * torch.tensor(TASK_SPACE, dtype=torch.float64)


def success_mask(e: np.ndarray) -> np.ndarray:
    """Section 6.1.6's success rule on final pose errors ``e (..., 3)`` (x, y in m, θ in rad):
    ``|x|, |y| < 1 cm`` and ``|θ| < 5°``; returns a boolean ``(...)`` array."""
    e = np.asarray(e)
    return (np.abs(e[..., 0]) < 0.01) & (np.abs(e[..., 1]) < 0.01) & (np.abs(e[..., 2]) < math.radians(5))


def paired_success_test(a: Sequence[bool], b: Sequence[bool]) -> dict:
    """Exact one-sided McNemar test that method ``a`` succeeds more often than ``b`` on the same
    targets: under H₀ the discordant targets split Binomial(n₁₀ + n₀₁, ½); returns ``n10`` (a only),
    ``n01`` (b only) and ``p = P(X ≥ n10)``."""
    if len(a) != len(b):
        raise ValueError(f"a and b must be per-target lists of one length, got {len(a)} and {len(b)}")
    n10 = sum(bool(x) and not bool(y) for x, y in zip(a, b))
    n01 = sum(bool(y) and not bool(x) for x, y in zip(a, b))
    n = n10 + n01
    p = sum(math.comb(n, k) for k in range(n10, n + 1)) / 2**n if n else 1.0
    return {"n10": n10, "n01": n01, "p": float(p)}
