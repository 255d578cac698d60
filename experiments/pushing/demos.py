"""The pushing demonstrations file and its reader.

``data/pushing_demos.npz``, written by :mod:`anticipatory.experiments.pushing.demonstrator` (schema there).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from anticipatory.control.pushing import PushDemo

__all__ = ['DEMO_PATH', 'load_demos']


DEMO_PATH = Path(__file__).resolve().parents[2] / "data" / "pushing_demos.npz"


def load_demos(path: str | Path = DEMO_PATH) -> list[PushDemo]:
    """Read the demonstrations of ``path`` (schema above); ``ValueError`` naming a bad key."""
    with np.load(path, allow_pickle=False) as f:
        for key in ("x", "u", "dt"):
            if key not in f:
                raise ValueError(f"{path}: missing key {key!r}")
        x, u, dt = f["x"], f["u"], float(f["dt"])
    if x.ndim != 3 or x.shape[-1] != 7:
        raise ValueError(f"{path}: key 'x' must have shape (n_d, T+1, 7), got {x.shape}")
    if u.ndim != 3 or u.shape[-1] != 2 or u.shape[:2] != (x.shape[0], x.shape[1] - 1):
        raise ValueError(f"{path}: key 'u' must have shape (n_d, T, 2), got {u.shape}")
    return [PushDemo(torch.from_numpy(x[i]), torch.from_numpy(u[i]), dt) for i in range(x.shape[0])]
