"""The three 2D point-mass studies of Section 6.2 (Figs. 6.6-6.8).

A unit point mass (``anticipatory.control.robots.panda.PointMass``, ``M = I``, ``C = 0``, ``g = 0``) is driven by the
proposed probabilistic impedance controller, the original ProMP controller of Paraschos et al.
and the constant-gain *stiff* tracker (``anticipatory.lfd.impedance``); the action is held over each control
period ``dt`` (1 ms in the full run, the 1 kHz loop of Section 6.2.6; 10 ms with ``--quick``) and
the point mass is integrated exactly over it:

1. **drawing** (Fig. 6.6): a single-mode ProMP of a figure-eight-like stroke (16 synthetic
   demonstrations with random amplitude, offset and timing variations), ``K = 500 I``,
   ``D = 3√500 I``. (a) Tolerances ``σ_q = σ_q̇ = 1e-9`` without perturbation: the proposed and
   the original controller should coincide. (b) ``σ_q = 1e-5``, ``σ_q̇ = 1e-3`` under a random
   force ``τ_ext ~ N(0, 10 I)`` drawn at every control step: the proposed controller should
   track far better than the original.
2. **obstacle** (Fig. 6.7): two modes (paths below and above a circular obstacle, demonstrations
   separated in advance, ``π_1 = π_2 = 0.5``), ``K = 100 I``, ``D = 3√100 I``. The point mass
   starts below the centre line; a force of 100 N in ``+q_2`` pushes it for 0.1 s at a quarter
   of the 3 s movement. Every controller
   selects its mode with the proposed beliefs (Eq. 6.24); all should switch to the upper mode after
   the push, the original should not recover, the stiff and the proposed should track well.
3. **target** (Fig. 6.8): a single-mode ProMP over ``[s, w]`` with the reaching target as context
   ``s = q_target``; during a 4 s movement the target jumps at 2.3 s from the lower right to
   the upper right. Three initial positions. ``K = 100 I``, ``D = 3√100 I``.

Metrics (JSON): for every run the RMS tracking error ``sqrt(mean_t ||q(t) − q_ref(t)||²)`` with
``q_ref`` the selected mode's (context-conditioned) prior mean ``Φ μ_w``, the final error to the
goal, the mode sequence, and for the perturbed drawing the RMS deviation from the same controller's
unperturbed run. ``claims`` holds the thesis's qualitative statements evaluated on these numbers.

Run: ``python -m anticipatory.experiments.impedance.adaptive_promp_2d [--quick] [--out DIR] [--seed N]``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from anticipatory.control.robots.panda import PointMass
from anticipatory.experiments.common import experiment_parser, save_results, single_threaded, use_agg
from anticipatory.lfd.impedance import OriginalProMPController, ProbabilisticImpedanceController, StiffController
from anticipatory.lfd.promp import ProMP

__all__ = ["main", "simulate", "drawing_demos", "obstacle_demos", "target_demos"]

NAME = "adaptive_promp_2d"
F64 = torch.float64
CONTROLLERS = {
    "proposed": ProbabilisticImpedanceController,
    "original": OriginalProMPController,
    "stiff": StiffController,
}


# ---------------------------------------------------------------------------------------------
# synthetic demonstrations
# ---------------------------------------------------------------------------------------------
def drawing_demos(n: int, T: int, rng: np.random.Generator) -> np.ndarray:
    """Figure-eight-like strokes ``(n, T, 2)`` with random amplitude, offset and phase warping."""
    z = np.linspace(0, 1, T)
    out = []
    for _ in range(n):
        a = 1.0 + 0.08 * rng.normal(size=2)
        off = 0.05 * rng.normal(size=2)
        warp = z + 0.03 * rng.normal() * np.sin(np.pi * z)  # human-like timing variation
        x = a[0] * np.sin(2 * np.pi * warp) * 0.5
        y = a[1] * (np.sin(4 * np.pi * warp) * 0.25 + 0.6 * warp)
        out.append(np.stack([x, y], -1) + off * z[:, None])
    return np.stack(out)


def obstacle_demos(n: int, T: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Paths from ``(0, 0)`` to ``(1, 0)`` around an obstacle at ``(0.5, 0)`` (radius 0.15):
    half below (label 0), half above (label 1). Returns demos ``(n, T, 2)`` and labels ``(n,)``."""
    z = np.linspace(0, 1, T)
    s = 0.5 - 0.5 * np.cos(np.pi * z)  # smooth progress along the path
    demos, labels = [], []
    for i in range(n):
        side = -1.0 if i < n // 2 else 1.0
        h = 0.3 + 0.04 * rng.normal()
        start = np.array([0.0, 0.05 * side]) + 0.02 * rng.normal(size=2)  # each mode's own start region
        end = np.array([1.0, 0.05 * side]) + 0.02 * rng.normal(size=2)
        line = start[None] * (1 - s[:, None]) + end[None] * s[:, None]
        bump = side * h * np.sin(np.pi * s)
        demos.append(line + np.stack([np.zeros(T), bump], -1))
        labels.append(0 if side < 0 else 1)
    return np.stack(demos), np.array(labels)


def target_demos(n: int, T: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Reaching movements from around ``(0, 0)`` to targets in ``[0.8, 1.2] × [−0.6, 0.6]``:
    demos ``(n, T, 2)`` and the target contexts ``(n, 2)``."""
    z = np.linspace(0, 1, T)
    s = 10 * z**3 - 15 * z**4 + 6 * z**5  # minimum-jerk profile
    targets = np.stack([rng.uniform(0.8, 1.2, n), rng.uniform(-0.6, 0.6, n)], -1)
    demos = []
    for g in targets:
        start = 0.05 * rng.normal(size=2)
        via = 0.15 * rng.normal(size=2) * np.sin(np.pi * z)[:, None]
        demos.append(start[None] * (1 - s[:, None]) + g[None] * s[:, None] + via)
    return np.stack(demos), targets


# ---------------------------------------------------------------------------------------------
# simulation
# ---------------------------------------------------------------------------------------------
def simulate(
    controller: Any,
    q0: torch.Tensor,
    dq0: torch.Tensor,
    duration: float,
    dt: float,
    force: Any = None,
    context: Any = None,
    mass: float = 1.0,
) -> dict[str, np.ndarray]:
    """Roll out ``m q̈ = u + τ_ext``, the action held constant over each control period ``dt``
    (zero-order hold, integrated exactly for the point mass).

    Args:
        controller: ``controller(q, dq, t, s)`` → :class:`anticipatory.lfd.impedance.ControlOutput`.
        q0, dq0: ``(*B, 2)`` initial state.
        force: ``force(k, t) -> (*B, 2)`` external force or ``None``.
        context: ``context(t) -> (*B, D_s)`` or ``None``.

    Returns:
        ``q (T+1, *B, 2)``, ``q_ref (T, *B, 2)``, ``mode (T, *B)``, ``u (T, *B, 2)``, ``t (T+1,)``.
    """
    n_steps = int(round(duration / dt))
    q, dq = q0.clone(), dq0.clone()
    qs, refs, modes, us = [q.numpy().copy()], [], [], []
    for k in range(n_steps):
        t = k * dt
        s = context(t) if context is not None else None
        out = controller(q, dq, t, s)
        tau = out.u + (force(k, t) if force is not None else 0.0)
        acc = tau / mass  # exact zero-order-hold integration of the point mass
        q = q + dt * dq + 0.5 * dt**2 * acc
        dq = dq + dt * acc
        qs.append(q.numpy().copy())
        refs.append(out.q_ref.numpy().copy())
        modes.append(out.mode.numpy().copy())
        us.append(out.u.numpy().copy())
    return {
        "q": np.stack(qs),
        "q_ref": np.stack(refs),
        "mode": np.stack(modes),
        "u": np.stack(us),
        "t": np.arange(n_steps + 1) * dt,
    }


def rms(x: np.ndarray) -> float:
    """``sqrt(mean ||x||²)`` over all leading axes (last axis = vector)."""
    return float(np.sqrt(np.mean(np.sum(x**2, axis=-1))))


def _ctl(name: str, promp: ProMP, robot: PointMass, k: float, sq: float, sdq: float, dt: float):
    kw: dict[str, Any] = {"stiffness": k, "damping": 3 * math.sqrt(k), "sigma_q": sq, "sigma_dq": sdq}
    if name == "original":
        kw["dt"] = dt
    return CONTROLLERS[name](promp, robot, **kw)


# ---------------------------------------------------------------------------------------------
# studies
# ---------------------------------------------------------------------------------------------
def study_drawing(rng: np.random.Generator, gen: torch.Generator, dt: float, duration: float, n_demos: int):
    """Fig. 6.6."""
    demos = torch.from_numpy(drawing_demos(n_demos, 200, rng))
    promp = ProMP(2, 20, duration=duration).fit(demos)
    robot = PointMass(2, 1.0)
    d0 = promp.trajectory_distribution(0.0).mean
    q0, dq0 = d0[:2].clone(), d0[2:].clone()
    n_steps = int(round(duration / dt))
    forces = torch.randn(n_steps, 2, generator=gen, dtype=F64) * math.sqrt(10.0)  # τ_ext ~ N(0, 10 I)
    ref = promp.mean_trajectory(n_steps + 1).numpy()
    res: dict[str, Any] = {"zero_tolerance": {}, "perturbed": {}}
    res["extent"] = float(np.linalg.norm(ref.max(0) - ref.min(0)))  # bounding-box diagonal of Φ μ_w
    runs: dict[str, Any] = {"demos": demos.numpy(), "ref": ref}
    # (a) tolerances -> 0, no perturbation: proposed vs original
    for name in ("proposed", "original"):
        r = simulate(_ctl(name, promp, robot, 500.0, 1e-9, 1e-9, dt), q0, dq0, duration, dt)
        runs[f"zero_{name}"] = r["q"]
        res["zero_tolerance"][name] = {"tracking_rms": rms(r["q"] - ref)}
    res["zero_tolerance"]["max_distance_proposed_original"] = float(
        np.max(np.linalg.norm(runs["zero_proposed"] - runs["zero_original"], axis=-1))
    )
    # (b) σ_q = 1e-5, σ_q̇ = 1e-3 with and without the random force
    for name in CONTROLLERS:
        ctl = _ctl(name, promp, robot, 500.0, 1e-5, 1e-3, dt)
        clean = simulate(ctl, q0, dq0, duration, dt)
        pert = simulate(ctl, q0, dq0, duration, dt, force=lambda k, t: forces[k])
        runs[f"pert_{name}"] = pert["q"]
        res["perturbed"][name] = {
            "tracking_rms": rms(pert["q"] - ref),
            "tracking_rms_unperturbed": rms(clean["q"] - ref),
            "deviation_from_unperturbed_rms": rms(pert["q"] - clean["q"]),
        }
    return res, runs


def study_obstacle(rng: np.random.Generator, dt: float, duration: float, n_demos: int, push_force: float = 100.0):
    """Fig. 6.7."""
    demos, labels = obstacle_demos(n_demos, 200, rng)
    promp = ProMP(2, 15, duration=duration).fit(torch.from_numpy(demos), weight_model="gmm", labels=labels)
    robot = PointMass(2, 1.0)
    q0 = torch.tensor([0.0, -0.06], dtype=F64)  # the lower mode's start region
    dq0 = torch.zeros(2, dtype=F64)
    push_t0, push_t1, push_f = 0.25 * duration, 0.25 * duration + 0.1, push_force

    def push(k, t):
        return torch.tensor([0.0, push_f if push_t0 <= t < push_t1 else 0.0], dtype=F64)

    res: dict[str, Any] = {}
    runs: dict[str, Any] = {"demos": demos, "labels": labels}
    center, radius = np.array([0.5, 0.0]), 0.15
    for name in CONTROLLERS:
        ctl = _ctl(name, promp, robot, 100.0, 1e-5, 1e-3, dt)
        entry = {}
        for tag, f in (("unperturbed", None), ("pushed", push)):
            r = simulate(ctl, q0, dq0, duration, dt, force=f)
            runs[f"{tag}_{name}"] = r["q"]
            t = r["t"][:-1]
            before = r["mode"][t < push_t0]
            after = r["mode"][t >= push_t1 + 0.2]
            entry[tag] = {
                "tracking_rms": rms(r["q"][1:] - r["q_ref"]),
                "final_error": float(np.linalg.norm(r["q"][-1] - r["q_ref"][-1])),
                "mode_before_push": int(np.bincount(before).argmax()) if before.size else -1,
                "mode_after_push": int(np.bincount(after).argmax()) if after.size else -1,
                "n_switches": int(np.sum(np.diff(r["mode"]) != 0)),
                "min_obstacle_clearance": float(np.min(np.linalg.norm(r["q"] - center, axis=-1)) - radius),
            }
        res[name] = entry
    return res, runs


def study_target(rng: np.random.Generator, dt: float, duration: float, n_demos: int):
    """Fig. 6.8."""
    demos, targets = target_demos(n_demos, 200, rng)
    promp = ProMP(2, 15, duration=duration).fit(torch.from_numpy(demos), contexts=torch.from_numpy(targets))
    robot = PointMass(2, 1.0)
    s1, s2 = np.array([1.1, -0.5]), np.array([1.1, 0.5])  # lower right -> upper right
    t_jump = 2.3 * duration / 4.0
    q0 = torch.tensor([[0.0, 0.0], [-0.1, 0.15], [0.1, -0.15]], dtype=F64)  # three initial positions
    dq0 = torch.zeros_like(q0)

    def context(t):
        return torch.from_numpy(np.tile(s1 if t < t_jump else s2, (3, 1)))

    res: dict[str, Any] = {}
    runs: dict[str, Any] = {"demos": demos, "targets": targets, "s1": s1, "s2": s2}
    for name in CONTROLLERS:
        r = simulate(_ctl(name, promp, robot, 100.0, 1e-5, 1e-3, dt), q0, dq0, duration, dt, context=context)
        runs[name] = r["q"]
        res[name] = {
            "tracking_rms": rms(r["q"][1:] - r["q_ref"]),
            "final_target_error": [float(e) for e in np.linalg.norm(r["q"][-1] - s2, axis=-1)],
            "final_reference_error": [float(e) for e in np.linalg.norm(r["q"][-1] - r["q_ref"][-1], axis=-1)],
        }
    return res, runs


def _plot(draw_runs, obs_runs, tgt_runs):
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 4, figsize=(18, 4.2))
    colors = {"proposed": "tab:blue", "original": "tab:red", "stiff": "tab:green"}
    for a in ax:
        a.set_aspect("equal")
    for d in draw_runs["demos"]:
        ax[0].plot(d[:, 0], d[:, 1], color="orange", lw=0.6, alpha=0.6)
        ax[1].plot(d[:, 0], d[:, 1], color="orange", lw=0.6, alpha=0.6)
    ax[0].plot(*draw_runs["zero_original"].T, color="tab:red", lw=2.5, label="original")
    ax[0].plot(*draw_runs["zero_proposed"].T, "--", color="tab:blue", lw=1.5, label="proposed")
    ax[0].set_title("Fig. 6.6 left: tolerances → 0")
    for name, c in colors.items():
        ax[1].plot(*draw_runs[f"pert_{name}"].T, color=c, lw=1.2, label=name)
    ax[1].set_title("Fig. 6.6 right: τ_ext ~ N(0, 10 I)")
    for d in obs_runs["demos"]:
        ax[2].plot(d[:, 0], d[:, 1], color="orange", lw=0.6, alpha=0.6)
    ax[2].add_patch(plt.Circle((0.5, 0.0), 0.15, color="k"))
    for name, c in colors.items():
        ax[2].plot(*obs_runs[f"unperturbed_{name}"].T, "--", color=c, lw=1.0)
        ax[2].plot(*obs_runs[f"pushed_{name}"].T, color=c, lw=1.5, label=name)
    ax[2].set_title("Fig. 6.7: two modes, 0.1 s push")
    ax[2].set_xlim(-0.3, 1.3)
    ax[2].set_ylim(-0.8, 0.8)  # the original controller's pushed run leaves the plot
    for d in tgt_runs["demos"]:
        ax[3].plot(d[:, 0], d[:, 1], color="orange", lw=0.6, alpha=0.5)
    ax[3].plot(*tgt_runs["s1"], "o", color="grey", ms=10)
    ax[3].plot(*tgt_runs["s2"], "ko", ms=10)
    for name, c in colors.items():
        q = tgt_runs[name]
        for b in range(q.shape[1]):
            ax[3].plot(q[:, b, 0], q[:, b, 1], color=c, lw=1.2, label=name if b == 0 else None)
    ax[3].set_title("Fig. 6.8: target jumps at 2.3 s")
    for a in ax:
        a.legend(fontsize=7)
    fig.tight_layout()
    return fig


@single_threaded
def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    args = parser.parse_args(argv)
    use_agg()
    rng = np.random.default_rng(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    dt = 0.01 if args.quick else 1e-3
    n_demos = 16
    draw, draw_runs = study_drawing(rng, gen, dt, 2.0 if args.quick else 3.0, n_demos)
    obs, obs_runs = study_obstacle(rng, dt, 3.0, n_demos)
    tgt, tgt_runs = study_target(rng, dt, 4.0, n_demos)
    claims = {
        # Fig. 6.6 left: same behaviour when the tolerances go to zero
        # (max distance between the two rollouts below 2 % of the drawing's extent)
        "zero_tolerance_coincide": draw["zero_tolerance"]["max_distance_proposed_original"]
        < 0.02 * draw["extent"],
        # Fig. 6.6 right: more robust to the random force than the original
        "perturbed_proposed_better_than_original": draw["perturbed"]["proposed"]["deviation_from_unperturbed_rms"]
        < draw["perturbed"]["original"]["deviation_from_unperturbed_rms"],
        # Fig. 6.7: every controller switches to the upper mode after the push
        "all_switch_mode_after_push": all(
            obs[n]["pushed"]["mode_before_push"] == 0 and obs[n]["pushed"]["mode_after_push"] == 1 for n in CONTROLLERS
        ),
        # Fig. 6.7: proposed and stiff track better than the original after the push
        "pushed_proposed_and_stiff_track_better_than_original": max(
            obs["proposed"]["pushed"]["tracking_rms"], obs["stiff"]["pushed"]["tracking_rms"]
        )
        < obs["original"]["pushed"]["tracking_rms"],
        # Fig. 6.8: the proposed controller reaches the jumped target
        "target_proposed_reaches_new_target": max(tgt["proposed"]["final_target_error"]) < 0.1,
    }
    metrics = {
        "quick": bool(args.quick),
        "seed": args.seed,
        "dt": dt,
        "drawing": draw,
        "obstacle": obs,
        "target": tgt,
        "claims": claims,
    }
    fig = _plot(draw_runs, obs_runs, tgt_runs)
    save_results(args.out, NAME, metrics, fig)
    return metrics


if __name__ == "__main__":
    main()
