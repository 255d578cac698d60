"""Shared plumbing for the runnable experiments: CLI flags, atomic result files, plotting backend.

The file writers are :mod:`anticipatory.lfd.io`'s (``atomic_write_bytes``, ``atomic_write_json``,
``to_jsonable``; re-exported here): one atomic writer for sessions and experiments.

Every experiment module ``experiments/FAMILY/NAME.py`` exposes ``main(argv=None) -> dict`` and is run as
``python -m anticipatory.experiments.FAMILY.NAME [--quick] [--out DIR] [--seed N] [--gui]``. It writes
``DIR/NAME.json`` (metrics) and ``DIR/NAME.png`` (the thesis-style plot) through
:func:`save_results`.
"""

from __future__ import annotations

import argparse
import functools
import io
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from anticipatory.lfd.io import atomic_write_bytes, atomic_write_json, to_jsonable

__all__ = [
    "save_arrays",
    "load_arrays",
    "experiment_parser",
    "save_results",
    "atomic_write_bytes",
    "atomic_write_json",
    "to_jsonable",
    "use_agg",
    "seeds",
    "single_threaded",
]


def experiment_parser(name: str, description: str) -> argparse.ArgumentParser:
    """An ``argparse`` parser with the flags every experiment shares.

    ``--quick`` (a reduced run, under a minute on 2 cores), ``--out`` (results folder, default
    ``results/``), ``--seed`` (base seed of every random generator), ``--gui`` (PyBullet GUI instead
    of DIRECT, for scenes that have one).
    """
    parser = argparse.ArgumentParser(prog=f"python -m experiments.{name}", description=description)
    parser.add_argument("--quick", action="store_true", help="reduced run (< 1 min on 2 cores)")
    parser.add_argument("--out", type=Path, default=Path("results"), help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="base random seed")
    parser.add_argument("--gui", action="store_true", help="PyBullet GUI instead of DIRECT mode")
    return parser


def save_results(out: str | os.PathLike, name: str, metrics: dict, fig: Any | None = None,
                 quiet: bool = False) -> dict[str, Path]:  # fmt: skip
    """Write ``out/name.json`` and, when ``fig`` (a matplotlib Figure) is given, ``out/name.png``,
    with the one atomic writer of :mod:`anticipatory.lfd.io`, and print one line naming what was
    written (unless ``quiet``).

    Returns the written paths, ``{"json": ..., "png": ...}``.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"json": out / f"{name}.json"}
    atomic_write_json(paths["json"], metrics)
    if fig is not None:
        import io

        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
        atomic_write_bytes(out / f"{name}.png", buf.getvalue())
        paths["png"] = out / f"{name}.png"
        import matplotlib.pyplot as plt

        plt.close(fig)
    if not quiet:
        print(f"{name}: wrote " + " and ".join(str(p) for p in paths.values()), flush=True)
    return paths


def use_agg() -> None:
    """Select the non-interactive matplotlib backend unless the user chose one."""
    if "MPLBACKEND" not in os.environ:
        import matplotlib

        matplotlib.use("Agg")


def seeds(base: int, n: int) -> Sequence[int]:
    """``n`` distinct, reproducible seeds derived from ``base``."""
    return [int(s) for s in np.random.SeedSequence(base).generate_state(n)]


def single_threaded(fn):
    """Decorate an experiment's ``main`` to run with one torch intra-op thread, restoring the
    caller's setting afterwards: the control loops use tiny matrices, for which intra-op threads
    only add overhead (about 10x slower on a loaded 2-core machine)."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        import torch

        n_threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return fn(*args, **kwargs)
        finally:
            torch.set_num_threads(n_threads)

    return wrapper


def _flatten(obj: Any, key: str, arrays: dict[str, np.ndarray]) -> Any:
    """The layout of ``obj`` (nested dicts / lists / tuples of arrays and numbers) with its arrays
    moved into ``arrays`` under path keys."""
    if isinstance(obj, dict):
        return {"dict": {str(k): _flatten(v, f"{key}/{k}", arrays) for k, v in obj.items()}}
    if isinstance(obj, (list, tuple)):
        return {type(obj).__name__: [_flatten(v, f"{key}/{i}", arrays) for i, v in enumerate(obj)]}
    arrays[key] = np.asarray(obj)
    return {"array": key}


def _unflatten(layout: dict, z) -> Any:
    (kind, body), = layout.items()
    if kind == "dict":
        return {k: _unflatten(v, z) for k, v in body.items()}
    if kind in ("list", "tuple"):
        items = [_unflatten(v, z) for v in body]
        return items if kind == "list" else tuple(items)
    if kind == "array":
        return z[body]
    raise ValueError(f"unknown layout entry {kind!r}")


def save_arrays(path: str | os.PathLike, obj: Any) -> None:
    """Write nested dicts / lists / tuples of numpy arrays atomically as one ``.npz`` (no pickles:
    the layout is a JSON string, read back by :func:`load_arrays` with ``allow_pickle=False``)."""
    arrays: dict[str, np.ndarray] = {}
    layout = _flatten(obj, "", arrays)
    if any(a.dtype == object for a in arrays.values()):
        raise TypeError("save_arrays stores numeric arrays only")
    buf = io.BytesIO()
    np.savez_compressed(buf, __layout__=np.array(json.dumps(layout)), **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_arrays(path: str | os.PathLike) -> Any:
    """Read what :func:`save_arrays` wrote (never runs code: no pickles are allowed)."""
    with np.load(path, allow_pickle=False) as z:
        return _unflatten(json.loads(str(z["__layout__"])), z)
