"""Build the pouring demonstration databases of Section 7.4.2 (``python -m
anticipatory.experiments.pouring.make_database``).

* ``data/pouring_1d.npz``: 100 contexts evenly spread in [0.05, 1] (pitcher fill), goal a full mug;
* ``data/pouring_2d.npz``: the 20 x 20 grid of (pitcher fill, mug fill) in [0.05, 1]^2 (400 demos);
* ``data/pouring_test.npz`` (``--test``): 6 contexts of a small scene, committed for the tests.

One demonstration per context by the scripted demonstrator (:mod:`anticipatory.experiments.pouring.demonstrator`),
seeded by ``(seed, context)``, so any subset can be rebuilt identically; episodes run on a process
pool (``--workers``). A file is cached: it is rebuilt only when missing, when its metadata
(scene, demonstrator, contexts, seed) differs from the requested one, or with ``--force``. Written
atomically.

Schema (``numpy.savez``, no pickles):

===================  ============  =============================================================
key                  shape, dtype  meaning
===================  ============  =============================================================
``contexts``         (M, D_s) f8   context of each demonstration, columns ``context_names``
``context_names``    (D_s,) str    ``pitcher_fill`` [, ``mug_fill``]
``trajectories``     (M, T, 1) f8  pitcher tilt (rad) at T evenly spaced times over the episode
``n_spheres``        (M,) i8       spheres in the pitcher (pitcher fill x n_full)
``target``           (M,) i8       desired spheres in the mug
``in_mug``           (M,) i8       spheres in the mug at the end of the demonstration
``in_pitcher``       (M,) i8       spheres left in the pitcher
``spilled``          (M,) i8       spheres elsewhere
``meta``             () str        JSON: ``scene`` (PouringConfig fields), ``demonstrator``
                                   (DemonstratorParams), ``seed``, ``dims``, ``version``
===================  ============  =============================================================
"""

from __future__ import annotations

import argparse
import io
import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path

import numpy as np

from anticipatory.experiments.common import atomic_write_bytes
from anticipatory.experiments.pouring.database import context_seed, load_database

__all__ = ["build_database", "database_contexts", "main", "SCHEMA_VERSION"]

SCHEMA_VERSION = 1


def database_contexts(dims: int, n: int) -> np.ndarray:
    """Section 7.4.2's contexts: ``0.05 + 0.95 k/(n−1)``, k < n, per dimension (a grid in 2D).

    The thesis writes the 2D grid with ``/99`` for ``i, j = 0..19``, which would only span
    [0.05, 0.23]; the evident intent (a 20 x 20 grid over [0.05, 1]) is ``/19``, used here.
    """
    axis = 0.05 + (1.0 - 0.05) / (n - 1) * np.arange(n)
    if dims == 1:
        return axis[:, None]
    if dims == 2:
        return np.stack(np.meshgrid(axis, axis, indexing="ij"), -1).reshape(-1, 2)
    raise ValueError(f"dims must be 1 or 2 for a database, got {dims!r}")


def _one(args) -> dict:
    from anticipatory.experiments.pouring.demonstrator import DemonstratorParams, TiltDemonstrator
    from anticipatory.experiments.pouring.scene import PouringConfig, PouringScene

    s, dims, scene_kw, demo_kw, seed, n_samples = args
    cfg = PouringConfig(**scene_kw)
    with PouringScene(cfg) as scene:
        dem = TiltDemonstrator(scene, DemonstratorParams(**demo_kw), n_samples=n_samples)
        n = int(round(s[0] * cfg.n_full))
        target = cfg.mug_full if dims == 1 else int(round(s[1] * cfg.mug_full))
        t0 = time.process_time()
        d = dem.demonstrate(n, target, seed=context_seed(seed, s))
        cpu = time.process_time() - t0
    o = d.outcome
    return {"tilt": d.tilt, "n": n, "target": target, "in_mug": o.in_mug, "in_pitcher": o.in_pitcher,
            "spilled": o.spilled, "cpu": cpu}


# How an episode is simulated, not what is simulated (PouringConfig's speed settings, issue 10):
# a database recorded before they existed, or with other values, is still the same database.
_SPEED_FIELDS = ("fast", "fast_solver_iterations", "fast_dt", "maximal_coordinates", "early_stop",
                 "freeze_settled", "rest_speed")


def _same_build(stored: dict, requested: dict) -> bool:
    """Whether a stored database's meta describes the requested build, speed settings aside."""
    strip = lambda m: {**m, "scene": {k: v for k, v in m.get("scene", {}).items() if k not in _SPEED_FIELDS}}  # noqa: E731
    return strip(stored) == strip(requested)


def build_database(path: str | Path, contexts: np.ndarray, *, scene: dict | None = None,
                   demonstrator: dict | None = None, seed: int = 0, n_samples: int = 60, workers: int = 1,
                   force: bool = False, progress: bool = True) -> dict:
    """Build (or reuse) the database at ``path`` for ``contexts (M, D_s)``; returns its arrays."""
    from anticipatory.experiments.pouring.demonstrator import DemonstratorParams
    from anticipatory.experiments.pouring.scene import PouringConfig

    contexts = np.asarray(contexts, dtype=np.float64)
    if contexts.ndim != 2 or contexts.shape[1] not in (1, 2):
        raise ValueError(f"contexts must be (M, 1) or (M, 2), got {contexts.shape}")
    dims = contexts.shape[1]
    scene_kw = asdict(PouringConfig(**{"with_robot": False, **(scene or {})}))
    demo_kw = asdict(DemonstratorParams(**(demonstrator or {})))
    meta = {"scene": scene_kw, "demonstrator": demo_kw, "seed": int(seed), "dims": dims,
            "version": SCHEMA_VERSION, "n_samples": int(n_samples)}
    path = Path(path)
    if path.exists() and not force:
        try:
            db = load_database(path)
            if _same_build(db["meta"], json.loads(json.dumps(meta))) and np.array_equal(db["contexts"], contexts):
                return db
        except ValueError:
            pass
    jobs = [(s, dims, scene_kw, demo_kw, seed, n_samples) for s in contexts]
    t0 = time.perf_counter()
    from tqdm import tqdm

    if workers > 1:
        with ProcessPoolExecutor(workers) as ex:
            results = list(tqdm(ex.map(_one, jobs, chunksize=1), total=len(jobs), disable=not progress,
                                desc=path.name))
    else:
        results = [_one(j) for j in tqdm(jobs, disable=not progress, desc=path.name)]
    wall = time.perf_counter() - t0
    names = np.array(["pitcher_fill", "mug_fill"][:dims])
    arrays = {
        "contexts": contexts,
        "context_names": names,
        "trajectories": np.stack([r["tilt"] for r in results])[:, :, None],
        "n_spheres": np.array([r["n"] for r in results], dtype=np.int64),
        "target": np.array([r["target"] for r in results], dtype=np.int64),
        "in_mug": np.array([r["in_mug"] for r in results], dtype=np.int64),
        "in_pitcher": np.array([r["in_pitcher"] for r in results], dtype=np.int64),
        "spilled": np.array([r["spilled"] for r in results], dtype=np.int64),
        "meta": np.array(json.dumps(meta)),
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())
    db = load_database(path)
    db["build_wall_s"] = wall
    db["episode_cpu_s"] = float(np.mean([r["cpu"] for r in results]))
    return db


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m anticipatory.experiments.pouring.make_database",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--dims", type=int, nargs="*", default=[1, 2], help="databases to build (1 and/or 2)")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[2] / "data")
    parser.add_argument("--workers", type=int, default=1, help="processes (episodes run in parallel)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--force", action="store_true", help="rebuild even if cached")
    parser.add_argument("--test", action="store_true", help="only the small committed test database")
    args = parser.parse_args(argv)
    out: dict = {}
    if args.test:
        db = build_database(args.out / "pouring_test.npz", database_contexts(1, 6),
                            scene={"n_full": 30, "mug_full": 15, "duration": 3.0, "tail": 0.5},
                            n_samples=30, seed=args.seed, workers=args.workers, force=args.force)
        out["test"] = {"n": int(db["contexts"].shape[0]), "episode_cpu_s": db.get("episode_cpu_s")}
        return out
    for dims in args.dims:
        n = 100 if dims == 1 else 20
        db = build_database(args.out / f"pouring_{dims}d.npz", database_contexts(dims, n), seed=args.seed,
                            workers=args.workers, force=args.force)
        err = np.abs(db["in_mug"] - db["target"])
        out[f"{dims}d"] = {"n": int(db["contexts"].shape[0]), "mean_abs_error": float(err.mean()),
                           "episode_cpu_s": db.get("episode_cpu_s"), "build_wall_s": db.get("build_wall_s")}
        print(f"pouring_{dims}d: {out[f'{dims}d']}")
    return out


if __name__ == "__main__":
    main()
