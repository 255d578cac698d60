"""Pouring episodes: the fast scene vs the reference (first committed) scene, same process, same contexts.

The 1D/2D active-learning studies (thesis Section 7.4.2, Figs. 7.8-7.9) execute database
trajectories with :meth:`PouringScene.rollout_tilt`; the 3D study executes 6-D hand trajectories with
:meth:`PouringScene.rollout_pose`. This script replays the same episodes as ``PouringTask.execute``
(seed ``context_seed(task_seed + 1, s)``, ``n = round(s_0 n_full)`` spheres) on fixed contexts --
``--contexts`` evenly spaced entries of each committed database (``data/pouring_1d.npz``,
``data/pouring_2d.npz``; 25 + 25 = 50 by default) -- once with ``PouringConfig.reference()`` settings
and once with the default (fast) settings, both with the database's geometry, and reports

* episodes/s (CPU time of this process, i.e. per core, and wall) for each and the ratio, over all
  contexts and over the 100-sphere ones;
* the outcome check: max over contexts of |in_mug(fast) - in_mug(reference)|, pass if <= 2;
* the scene's noise floor: the same statistics for the reference against itself with every sphere
  started 1 µm away (``PouringConfig.packing_shift``): the chaotic granular flow moves the count by
  this much under a change no speed setting can avoid, so the <= 2 check is read against it;
* the same for ``rollout_pose`` on the 100-sphere contexts (the database tilt turned into a hand
  trajectory with :func:`ee_pose_from_tilt`, grasps 0.2 and 0.8).

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_pouring.py [--quick] [--workers N] [--out DIR]
[--fast-dt S] [--fast-iterations N] [--freeze-settled]`` (the last three try candidate fast settings)
(writes ``DIR/bench_pouring.json``, default ``results/``, after every episode pair; each worker process
times its own episodes in CPU seconds, so the ratio does not depend on ``--workers``).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def _contexts(db: dict, k: int) -> np.ndarray:
    M = db["contexts"].shape[0]
    return np.unique(np.linspace(0, M - 1, k).round().astype(int))


def _timed(fn, *args, **kwargs):
    t0, w0 = time.process_time(), time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.process_time() - t0, time.perf_counter() - w0


def _summary(rows: list[dict], label: str) -> dict:
    if not rows:
        return {}
    cpu_r = sum(r["ref_cpu"] for r in rows)
    cpu_f = sum(r["fast_cpu"] for r in rows)
    wall_r = sum(r["ref_wall"] for r in rows)
    wall_f = sum(r["fast_wall"] for r in rows)
    d = [abs(r["fast_in_mug"] - r["ref_in_mug"]) for r in rows]
    out = {
        "episodes": len(rows),
        "ref_episodes_per_cpu_s": len(rows) / cpu_r,
        "fast_episodes_per_cpu_s": len(rows) / cpu_f,
        "ratio_cpu": cpu_r / cpu_f,
        "ref_episodes_per_wall_s": len(rows) / wall_r,
        "fast_episodes_per_wall_s": len(rows) / wall_f,
        "ratio_wall": wall_r / wall_f,
        "max_abs_delta_in_mug": int(max(d)),
        "mean_abs_delta_in_mug": float(np.mean(d)),
        "n_delta_gt_2": int(sum(x > 2 for x in d)),
        "outcome_check_pass": bool(max(d) <= 2),
    }
    if all("ref_shifted_in_mug" in r for r in rows):
        # The scene's noise floor: the reference against itself with every sphere started 1 µm away.
        f = [abs(r["ref_shifted_in_mug"] - r["ref_in_mug"]) for r in rows]
        out.update({"floor_max_abs_delta_in_mug": int(max(f)), "floor_mean_abs_delta_in_mug": float(np.mean(f)),
                    "floor_n_delta_gt_2": int(sum(x > 2 for x in f)),
                    # fast differs from the reference no more than the reference from itself
                    "within_noise_floor": bool(np.mean(d) <= np.mean(f) and max(d) <= max(f))})  # fmt: skip
    print(
        f"{label:<28} {len(rows):>3} ep | reference {out['ref_episodes_per_cpu_s']:.3f} ep/s/core | fast "
        f"{out['fast_episodes_per_cpu_s']:.3f} ep/s/core | ratio {out['ratio_cpu']:.2f}x (wall "
        f"{out['ratio_wall']:.2f}x) | max|d in_mug| {out['max_abs_delta_in_mug']} "
        f"({'pass' if out['outcome_check_pass'] else 'FAIL'}, <= 2)"
        + (f" | noise floor (reference vs 1 µm-shifted reference) max {out['floor_max_abs_delta_in_mug']}, "
           f"mean {out['floor_mean_abs_delta_in_mug']:.2f} vs fast mean {out['mean_abs_delta_in_mug']:.2f}"
           if "floor_max_abs_delta_in_mug" in out else "")
    )
    return out


_CACHE: dict = {}


def _scenes(dims: int, changes: tuple = ()):
    """(database, reference, fast, shifted reference) scenes for a database, built once per process.

    ``changes``: ``((field, value), ...)`` applied to the fast scene's config (``--fast-dt`` …)."""
    key = (dims, changes)
    if key not in _CACHE:
        from anticipatory.experiments.pouring.database import load_database
        from anticipatory.experiments.pouring.scene import PouringConfig, PouringScene

        db = load_database(ROOT / "data" / f"pouring_{dims}d.npz")
        fast_cfg = PouringConfig(**db["meta"]["scene"])  # what PouringTask builds: the fast defaults
        ref_cfg = fast_cfg.as_reference()
        fast_cfg = replace(fast_cfg, **dict(changes))
        _CACHE[key] = (db, PouringScene(ref_cfg), PouringScene(fast_cfg),
                        PouringScene(replace(ref_cfg, packing_shift=1e-6)))  # fmt: skip
    return _CACHE[key]


def _job(job: tuple) -> dict:
    """One context, reference then fast: ``(kind, dims, index, grasp, task_seed, fast_changes)``."""
    from anticipatory.experiments.pouring.database import context_seed
    from anticipatory.experiments.pouring.scene import ee_pose_from_tilt

    kind, dims, i, grasp, task_seed, changes = job
    db, ref, fast, shifted = _scenes(dims, changes)
    cfg = fast.config
    s = db["contexts"][i]
    theta = db["trajectories"][i][:, 0]
    row = {"dims": dims, "index": int(i), "context": s.tolist()}
    if kind == "tilt":
        n = int(round(float(s[0]) * cfg.n_full))
        seed = context_seed(task_seed + 1, s)  # PouringTask.execute
        o_r, c_r, w_r = _timed(ref.rollout_tilt, theta, n, seed=seed)
        o_f, c_f, w_f = _timed(fast.rollout_tilt, theta, n, seed=seed)
        o_s = shifted.rollout_tilt(theta, n, seed=seed)
    else:  # the 3D study's hand trajectory: the database tilt at grasp height ``grasp``
        n = cfg.n_full
        ee = ee_pose_from_tilt(theta, grasp, cfg)
        seed = context_seed(task_seed + 1, np.r_[s, grasp])
        o_r, c_r, w_r = _timed(ref.rollout_pose, ee, n, grasp, seed=seed)
        o_f, c_f, w_f = _timed(fast.rollout_pose, ee, n, grasp, seed=seed)
        o_s = shifted.rollout_pose(ee, n, grasp, seed=seed)
        row["grasp"] = grasp
    for o in (o_r, o_f):
        if o.in_mug + o.in_pitcher + o.spilled != n:
            raise AssertionError(f"spheres lost at context {s}: {o}")
    row.update({"n_spheres": n, "ref_in_mug": o_r.in_mug, "fast_in_mug": o_f.in_mug,
                "ref_shifted_in_mug": o_s.in_mug,
                "ref_in_pitcher": o_r.in_pitcher, "fast_in_pitcher": o_f.in_pitcher,
                "ref_spilled": o_r.spilled, "fast_spilled": o_f.spilled,
                "ref_steps": o_r.sim_steps, "fast_steps": o_f.sim_steps,
                "ref_cpu": c_r, "fast_cpu": c_f, "ref_wall": w_r, "fast_wall": w_f})
    return row


def main(argv=None) -> dict:
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    from anticipatory.experiments.pouring.database import load_database
    from anticipatory.experiments.pouring.scene import PouringConfig

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--contexts", type=int, default=25, help="contexts per database (default 25 + 25)")
    parser.add_argument("--pose", type=int, default=2, help="100-sphere contexts per database for rollout_pose")
    parser.add_argument("--quick", action="store_true", help="3 contexts per database, 1 for rollout_pose")
    parser.add_argument("--seed", type=int, default=0, help="task seed (PouringTask's seed; executions use seed + 1)")
    parser.add_argument("--workers", type=int, default=1, help="processes; times are CPU seconds per process")
    parser.add_argument("--out", type=Path, default=ROOT / "results")
    parser.add_argument("--fast-dt", type=float, default=None, help="physics step of the fast scene (s)")
    parser.add_argument("--fast-iterations", type=int, default=None, help="solver iterations of the fast scene")
    parser.add_argument("--freeze-settled", action="store_true", help="fast scene: freeze spheres at rest")
    args = parser.parse_args(argv)
    changes = tuple(sorted({**({"fast_dt": args.fast_dt} if args.fast_dt else {}),
                            **({"fast_solver_iterations": args.fast_iterations} if args.fast_iterations else {}),
                            **({"freeze_settled": True} if args.freeze_settled else {})}.items()))  # fmt: skip
    if args.quick:
        args.contexts, args.pose = 3, 1

    jobs = []
    fast_cfg = None
    for dims in (1, 2):
        db = load_database(ROOT / "data" / f"pouring_{dims}d.npz")
        fast_cfg = replace(PouringConfig(**db["meta"]["scene"]), **dict(changes))
        jobs += [("tilt", dims, int(i), None, args.seed, changes) for i in _contexts(db, args.contexts)]
        full = [i for i in range(db["contexts"].shape[0])
                if round(float(db["contexts"][i, 0]) * fast_cfg.n_full) == fast_cfg.n_full]
        if full and args.pose > 0:
            pick = sorted({full[j] for j in np.linspace(0, len(full) - 1, args.pose).round().astype(int)})
            jobs += [("pose", dims, int(i), g, args.seed, changes) for i in pick for g in (0.2, 0.8)]
    args.out.mkdir(parents=True, exist_ok=True)
    suffix = "".join(f"_{k}{v}" for k, v in changes)  # candidate settings do not overwrite the default's file
    path = args.out / f"bench_pouring{suffix}.json"
    done: dict[int, dict] = {}

    def write(final: bool) -> dict:
        tilt = [done[k] for k in sorted(done) if jobs[k][0] == "tilt"]
        pose = [done[k] for k in sorted(done) if jobs[k][0] == "pose"]
        summary = {}
        if final:
            print()
            summary = {
                "rollout_tilt, all contexts": _summary(tilt, "rollout_tilt, all contexts"),
                "rollout_tilt, 100 spheres": _summary([r for r in tilt if r["n_spheres"] == 100],
                                                      "rollout_tilt, 100 spheres"),
                "rollout_pose, 100 spheres": _summary(pose, "rollout_pose, 100 spheres"),
            }
        result = {
            "summary": summary,
            "complete": final,
            "fast_config": asdict(fast_cfg),
            "reference_config": asdict(replace(fast_cfg, fast=False)),
            "fast_changes": dict(changes),
            "rollout_tilt": tilt,
            "rollout_pose": pose,
            "quick": bool(args.quick),
            "workers": int(args.workers),
        }
        path.write_text(json.dumps(result, indent=1))  # partial results after every episode pair
        return result

    if args.workers > 1:
        with ProcessPoolExecutor(args.workers) as ex:
            futures = {ex.submit(_job, j): k for k, j in enumerate(jobs)}
            for fut in tqdm(as_completed(futures), total=len(jobs), desc="episodes"):
                done[futures[fut]] = fut.result()
                write(False)
    else:
        for k, j in enumerate(tqdm(jobs, desc="episodes")):
            done[k] = _job(j)
            write(False)
    result = write(True)
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
