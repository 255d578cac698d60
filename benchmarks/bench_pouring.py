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
* the same for ``rollout_pose`` on the 100-sphere contexts (the database tilt turned into a hand
  trajectory with :func:`ee_pose_from_tilt`, grasps 0.2 and 0.8).

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_pouring.py [--quick] [--out DIR]`` (writes
``DIR/bench_pouring.json``, default ``results/``).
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
    print(
        f"{label:<28} {len(rows):>3} ep | reference {out['ref_episodes_per_cpu_s']:.3f} ep/s/core | fast "
        f"{out['fast_episodes_per_cpu_s']:.3f} ep/s/core | ratio {out['ratio_cpu']:.2f}x (wall "
        f"{out['ratio_wall']:.2f}x) | max|d in_mug| {out['max_abs_delta_in_mug']} "
        f"({'pass' if out['outcome_check_pass'] else 'FAIL'}, <= 2)"
    )
    return out


def main(argv=None) -> dict:
    from tqdm import tqdm

    from experiments.pouring.make_database import load_database
    from experiments.pouring.task import context_seed
    from experiments.scenes.pouring import PouringConfig, PouringScene, ee_pose_from_tilt

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--contexts", type=int, default=25, help="contexts per database (default 25 + 25)")
    parser.add_argument("--pose", type=int, default=2, help="100-sphere contexts per grasp for rollout_pose")
    parser.add_argument("--quick", action="store_true", help="3 contexts per database, 1 per grasp for rollout_pose")
    parser.add_argument("--seed", type=int, default=0, help="task seed (PouringTask's seed; executions use seed + 1)")
    parser.add_argument("--out", type=Path, default=ROOT / "results")
    args = parser.parse_args(argv)
    if args.quick:
        args.contexts, args.pose = 3, 1

    rows: list[dict] = []
    pose_rows: list[dict] = []
    fast_cfg = None
    for dims in (1, 2):
        db = load_database(ROOT / "data" / f"pouring_{dims}d.npz")
        fast_cfg = PouringConfig(**db["meta"]["scene"])  # what PouringTask builds: the fast defaults
        ref_cfg = fast_cfg.as_reference()
        with PouringScene(ref_cfg) as ref, PouringScene(fast_cfg) as fast:
            idx = _contexts(db, args.contexts)
            for i in tqdm(idx, desc=f"rollout_tilt {dims}D"):
                s = db["contexts"][i]
                n = int(round(float(s[0]) * fast_cfg.n_full))
                theta = db["trajectories"][i][:, 0]
                seed = context_seed(args.seed + 1, s)
                o_r, c_r, w_r = _timed(ref.rollout_tilt, theta, n, seed=seed)
                o_f, c_f, w_f = _timed(fast.rollout_tilt, theta, n, seed=seed)
                if o_f.in_mug + o_f.in_pitcher + o_f.spilled != n:
                    raise AssertionError(f"fast scene lost spheres at context {s}")
                rows.append({"dims": dims, "index": int(i), "context": s.tolist(), "n_spheres": n,
                             "ref_in_mug": o_r.in_mug, "fast_in_mug": o_f.in_mug,
                             "ref_in_pitcher": o_r.in_pitcher, "fast_in_pitcher": o_f.in_pitcher,
                             "ref_spilled": o_r.spilled, "fast_spilled": o_f.spilled,
                             "ref_cpu": c_r, "fast_cpu": c_f, "ref_wall": w_r, "fast_wall": w_f})
            # rollout_pose (3D study): 100-sphere contexts, the database tilt as a hand trajectory.
            full = [i for i in range(db["contexts"].shape[0]) if round(float(db["contexts"][i, 0]) * fast_cfg.n_full)
                    == fast_cfg.n_full]
            pick = [full[j] for j in np.linspace(0, len(full) - 1, args.pose).round().astype(int)] if full else []
            for i in tqdm(pick, desc=f"rollout_pose {dims}D"):
                s = db["contexts"][i]
                theta = db["trajectories"][i][:, 0]
                for grasp in (0.2, 0.8):
                    ee = ee_pose_from_tilt(theta, grasp, fast_cfg)
                    seed = context_seed(args.seed + 1, np.r_[s, grasp])
                    n = fast_cfg.n_full
                    o_r, c_r, w_r = _timed(ref.rollout_pose, ee, n, grasp, seed=seed)
                    o_f, c_f, w_f = _timed(fast.rollout_pose, ee, n, grasp, seed=seed)
                    pose_rows.append({"dims": dims, "index": int(i), "grasp": grasp, "n_spheres": n,
                                      "ref_in_mug": o_r.in_mug, "fast_in_mug": o_f.in_mug,
                                      "ref_cpu": c_r, "fast_cpu": c_f, "ref_wall": w_r, "fast_wall": w_f})
    print()
    summary = {
        "rollout_tilt, all contexts": _summary(rows, "rollout_tilt, all contexts"),
        "rollout_tilt, 100 spheres": _summary([r for r in rows if r["n_spheres"] == 100], "rollout_tilt, 100 spheres"),
        "rollout_pose, 100 spheres": _summary(pose_rows, "rollout_pose, 100 spheres"),
    }
    result = {
        "summary": summary,
        "fast_config": asdict(fast_cfg),
        "reference_config": asdict(replace(fast_cfg, fast=False)),
        "rollout_tilt": rows,
        "rollout_pose": pose_rows,
        "quick": bool(args.quick),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "bench_pouring.json"
    path.write_text(json.dumps(result, indent=1))
    print(f"wrote {path}")
    return result


if __name__ == "__main__":
    main()
