"""3D pouring executed by a controller: the torque-controlled Panda vs the kinematic pitcher (issue 15).

Not in the thesis: its 3D study (Section 7.4.2) moves the pitcher kinematically, and so does
``PouringTask(dims=3)`` by default. Here the same hand trajectories are also executed by the
torque-controlled Panda through a joint-space LQT with computed torque
(``PouringTask(execution="lqt")``, :mod:`anticipatory.experiments.pouring.robot`): the pitcher hangs from the
hand, the controller's model does not know the pitcher and its spheres, and the reference starts at
the demonstration's full tilt speed from rest.

Protocol: the 3D task's test contexts (pitcher fill × mug fill grid, ``--n-test`` per dimension, ×
grasps 0.2 and 0.8); for each, the scripted teacher's demonstration (the hand trajectory the 3D
study learns from) is executed in both modes with the same seeds; reported per context are the
spheres in the mug, the task cost ``|in_mug − desired|`` of both, and the controller's tracking
(grasp-frame error to the LQT plan, clipped torques, joint-limit margin). The granular flow is
chaotic (``benchmarks/bench_pouring.py``: a 1 µm change of the initial packing moves the count by
1.3 spheres on average, up to 10), so per-context differences are read against that floor.

Run: ``python -m anticipatory.experiments.pouring.controlled [--quick] [--out DIR] [--n-test N]``; writes
``DIR/pouring_controlled.json`` and ``.png``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from anticipatory.experiments.common import experiment_parser, save_results, use_agg

__all__ = ["NAME", "compare", "main"]

NAME = "pouring_controlled"


def compare(contexts: np.ndarray, quick: bool = False, seed: int = 0) -> list[dict]:
    """Kinematic vs LQT execution of the teacher's demonstration for each context (M, 3)."""
    from tqdm import tqdm

    from anticipatory.experiments.pouring.task import PouringTask

    kw = {"dims": 3, "quick": quick, "seed": seed}
    kin, ctl = PouringTask(**kw), PouringTask(**kw, execution="lqt")
    rows = []
    try:
        for s in tqdm(np.asarray(contexts, dtype=np.float64), desc="contexts"):
            demo = kin.demonstrate(s)
            out_k, out_c = kin.execute(demo, s), ctl.execute(demo, s)
            rows.append({
                "context": s.tolist(), "n_spheres": kin.n_spheres(s), "desired": kin.desired(s),
                "in_mug_kinematic": out_k.in_mug, "in_mug_lqt": out_c.in_mug,
                "cost_kinematic": kin.cost(s, out_k), "cost_lqt": ctl.cost(s, out_c), **out_c.tracking,
            })  # fmt: skip
    finally:
        kin.close()
        ctl.close()
    return rows


def _summary(rows: list[dict]) -> dict:
    ck = np.array([r["cost_kinematic"] for r in rows])
    cc = np.array([r["cost_lqt"] for r in rows])
    d = np.abs(np.array([r["in_mug_lqt"] - r["in_mug_kinematic"] for r in rows]))
    return {
        "contexts": len(rows),
        "cost_kinematic_mean": float(ck.mean()), "cost_kinematic_std": float(ck.std()),
        "cost_lqt_mean": float(cc.mean()), "cost_lqt_std": float(cc.std()),
        "abs_in_mug_difference_mean": float(d.mean()), "abs_in_mug_difference_max": int(d.max()),
        "hand_error_mean_mm": float(np.mean([r["hand_error_mean_mm"] for r in rows])),
        "hand_error_max_mm": float(np.max([r["hand_error_max_mm"] for r in rows])),
        "torque_clipped_fraction_mean": float(np.mean([r["torque_clipped_fraction"] for r in rows])),
        "joint_limit_margin_min_rad": float(np.min([r["joint_limit_margin_rad"] for r in rows])),
    }  # fmt: skip


def _plot(rows: list[dict]):
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(11, 4.2))
    idx = np.arange(len(rows))
    axs[0].plot(idx, [r["desired"] for r in rows], "k_", ms=14, mew=2, label="desired")
    axs[0].plot(idx - 0.1, [r["in_mug_kinematic"] for r in rows], "o", label="kinematic pitcher (thesis)")
    axs[0].plot(idx + 0.1, [r["in_mug_lqt"] for r in rows], "s", label="Panda, joint LQT + computed torque")
    axs[0].set_xlabel("test context (pitcher fill / mug fill / grasp)")
    axs[0].set_ylabel("spheres in the mug [-]")
    axs[0].set_title("same teacher trajectory, two executions")
    axs[0].legend(fontsize=8)
    axs[1].bar(idx - 0.2, [r["hand_error_mean_mm"] for r in rows], 0.4, label="mean")
    axs[1].bar(idx + 0.2, [r["hand_error_max_mm"] for r in rows], 0.4, label="max")
    for ax in axs:
        ax.set_xticks(idx)
        ax.set_xticklabels([f"{r['context'][0]:.2f}/{r['context'][1]:.2f}/{r['context'][2]:.1f}" for r in rows],
                           rotation=90, fontsize=6)  # fmt: skip
    axs[1].set_xlabel("test context (pitcher fill / mug fill / grasp)")
    axs[1].set_ylabel("grasp-frame error to the LQT plan [mm]")
    axs[1].set_title("tracking (unmodelled pitcher and spheres)")
    axs[1].legend(fontsize=8)
    fig.suptitle("3D pouring: kinematic vs controller-driven execution (issue 15)")
    fig.tight_layout()
    return fig


def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--n-test", type=int, default=3, help="test contexts per fill dimension (x 2 grasps)")
    args = parser.parse_args(argv)
    if args.quick:
        contexts = np.array([[1.0, 0.5, 0.2]])
    else:
        from anticipatory.experiments.pouring.task import PouringTask

        contexts = PouringTask(dims=3, n_test=args.n_test, physics=True).test_contexts()
    rows = compare(contexts, quick=args.quick, seed=args.seed)
    metrics = {"quick": args.quick, "summary": _summary(rows), "rows": rows,
               "controller": "joint-space LQT (riccati_lqt, w_q/w_u = 1.6e5, w_dq/w_u = 1e2, 60 Hz) + "
                             "computed torque (MuJoCo model of the arm alone), 240 Hz"}  # fmt: skip
    use_agg()
    save_results(args.out, NAME, metrics, _plot(rows))
    s = metrics["summary"]
    print(f"{NAME}: {s['contexts']} contexts | cost kinematic {s['cost_kinematic_mean']:.2f} ± "
          f"{s['cost_kinematic_std']:.2f} | LQT {s['cost_lqt_mean']:.2f} ± {s['cost_lqt_std']:.2f} | "
          f"|Δ in_mug| mean {s['abs_in_mug_difference_mean']:.2f} max {s['abs_in_mug_difference_max']} | "
          f"hand error mean {s['hand_error_mean_mm']:.1f} mm, max {s['hand_error_max_mm']:.1f} mm")  # fmt: skip
    return metrics


if __name__ == "__main__":
    main()
