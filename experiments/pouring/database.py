"""The pouring demonstration database: its file format, its reader and the per-context seed.

Written by :mod:`anticipatory.experiments.pouring.make_database` (schema in its docstring), read by
the tasks of :mod:`anticipatory.experiments.pouring.task`. A module of its own so that neither of
the two imports the other.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["DEFAULT_DATABASES", "KEYS", "context_seed", "load_database"]

_DATA = Path(__file__).resolve().parents[2] / "data"
DEFAULT_DATABASES = {1: _DATA / "pouring_1d.npz", 2: _DATA / "pouring_2d.npz"}
KEYS = ("contexts", "context_names", "trajectories", "n_spheres", "target", "in_mug", "in_pitcher", "spilled", "meta")


def context_seed(seed: int, s: np.ndarray) -> int:
    """A seed determined by ``seed`` and the context ``s`` (rounded to 1e-9)."""
    key = [int(seed) & 0xFFFFFFFF] + [int(round(float(v) * 1e9)) & 0xFFFFFFFF for v in np.ravel(s)]
    return int(np.random.SeedSequence(key).generate_state(1)[0])


def load_database(path: str | Path) -> dict:
    """Read and validate a database file; raises ``ValueError`` naming what is wrong."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist; build it with python -m "
            f"anticipatory.experiments.pouring.make_database")
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in KEYS if k not in z.files]
            if missing:
                raise ValueError(f"{path} is not a pouring database: missing keys {missing}")
            db = {k: z[k] for k in KEYS}
    except ValueError as exc:
        if "missing keys" in str(exc):
            raise
        raise ValueError(f"{path} is not a readable .npz file without pickles: {exc}") from exc
    except (OSError, EOFError) as exc:
        raise ValueError(f"{path} is not a readable .npz file: {exc}") from exc
    db["meta"] = json.loads(str(db["meta"]))
    M = db["contexts"].shape[0]
    if db["trajectories"].ndim != 3 or db["trajectories"].shape[0] != M or db["trajectories"].shape[2] != 1:
        raise ValueError(f"{path}: trajectories must be (M, T, 1) with M = {M}")
    if not (np.all(np.isfinite(db["contexts"])) and np.all(np.isfinite(db["trajectories"]))):
        raise ValueError(f"{path}: contexts and trajectories must be finite")
    return db
