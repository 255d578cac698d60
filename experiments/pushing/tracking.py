"""Online tracking of a demonstration-guided pushing plan in PyBullet: Figs. 6.3 and 6.5 (Section 6.1.6).

A WS-DDP plan (:func:`anticipatory.control.pushing.plan_push`) from ``[0, 0, 0]`` to the Fig. 6.5 target
``[20 cm, -20 cm, π/2]`` is executed in the PyBullet scene (:mod:`anticipatory.experiments.pushing.scene`)
with the trust-region tracking law of Section 6.1.5 (:func:`anticipatory.control.pushing.trust_region_control`):
``u = û + K (x - x̂) + k`` with ``x = x̂`` while the measured state is within ``r`` of the plan.

- Fig. 6.5-like run: the trajectory in the scene with the model's friction (``μ_p = 0.3``) and with
  a friction mismatch (scene ``μ_p = 0.5``), for open loop, plain feedback (6.3) and the trust
  region, against the planned path.
- Fig. 6.3: the disturbance ``x = x̄ + ε`` of the thesis, ``ε_x ~ U(-x_M, x_M)``,
  ``ε_y ~ U(-y_M, y_M)``, ``ε_θ ~ U(-θ_M, θ_M)`` drawn at every control step from the beginning to
  the end, acting on the state the controller measures (the slider pose) — how a physical simulator
  can "perturb the state" at every step without teleporting the slider. Amplitudes grow together,
  ``θ_M = x_M · 0.117 rad / 4 cm``; final ``|x|, |y|, |θ|`` errors (mean over seeds) against the
  tolerance lines 3 cm, 3 cm, 5° (thesis: resists 4 cm and 0.117 rad). Run twice: in "numerical
  simulation" (Section 6.1.6's wording: the planning model itself is the plant, :func:`track_model`)
  and in PyBullet, each for the trust-region radii ``RADII`` — the thesis gives no ``r``, and the
  curve is a property of it: a disturbance inside ``B_t(r)`` is ignored (feedforward), one outside
  it switches on the offline feedback gains.

Two planning variants (``VARIANTS``), each run through all of the above:

- ``"thesis"``: costs (6.6)–(6.10) as the thesis writes them, the model's uniform-pressure
  ``c = 0.383 · 2 r_s``.
- ``"margin"`` (not in the thesis): the running costs plus :class:`anticipatory.control.pushing.CornerMargin` (the
pusher centre
  kept ``d₀ = 1.5 cm`` from the slider's corners) and the model's ``c`` set to the scene's identified
  ``IDENTIFIED_C``. Why: the thesis-cost plan passes the pusher round a corner exactly on the
  boundary of the contact region, where the hybrid model is discontinuous, so a 0.01 % model change
  or a 1 cm disturbance flips the contact mode and its own gains lose the slider; and the scene's
  slider turns less than the uniform-pressure model predicts. ``margin_sensitivity`` repeats the
  PyBullet trust-region run for ``d₀`` in ``MARGINS``.

Choices the thesis leaves open (documented here): the trust-region norm weighs the slider position,
its rotation as arc length (``r_s θ``) and the pusher position; ``r`` is swept over ``RADII`` (the
Fig. 6.5-like runs use ``r = 5 mm``); the commanded pusher acceleration is clipped to
``±u_max = 1 m/s²`` (the DDP gains around a 10⁶-weighted target are stiff).

``python -m anticipatory.experiments.pushing.tracking [--quick] [--out DIR] [--gui]``.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import torch

from anticipatory.control.dynamics import pusher_slider_step
from anticipatory.control.pushing import (
    PUSHING_DT,
    PUSHING_PARAMS,
    DemoGuidedPushing,
    PushCostConfig,
    PushPlan,
    plan_push,
    pose_errors,
    slider_corners,
    trust_region_control,
)
from anticipatory.experiments.common import experiment_parser, save_results, single_threaded, use_agg
from anticipatory.experiments.pushing.demos import DEMO_PATH, load_demos
from anticipatory.experiments.pushing.evaluation import TARGET
from anticipatory.experiments.pushing.scene import PushingScene, PushingSceneConfig

__all__ = ["RADII", "VARIANTS", "planning_problem", "track", "track_model", "main"]

NAME = "push_tracking"
TOL = (0.03, 0.03, math.radians(5))  # Section 6.1.6 online-tracking tolerance
THESIS = {"resists_xy_m": 0.04, "resists_theta_rad": 0.117}
RADIUS = 0.005
RADII = (0.005, 0.02, 0.05)  # trust-region radii of the Fig. 6.3 sweeps [m, weighted norm]
#: The scene's limit-surface parameter fitted by ``python -m anticipatory.experiments.pushing.identify`` (support
#: "grid": best c of the one-step replays, docs/results/push_identify.json; a test checks the file).
IDENTIFIED_C = 0.060
CORNER_MARGIN = 0.015  # d₀ of the "margin" variant [m] (pusher centre to corner)
MARGINS = (0.015, 0.02, 0.03)  # the margin-sensitivity runs
#: Planning variants: (corner margin d₀ [m], the model's c [m]).
VARIANTS = {"thesis": (0.0, PUSHING_PARAMS.c), "margin": (CORNER_MARGIN, IDENTIFIED_C)}
U_MAX = 1.0
WEIGHT = torch.tensor([1.0, 1.0, PUSHING_PARAMS.r_s, 1.0, 1.0, 0.0, 0.0], dtype=torch.float64)


def planning_problem(demos, params, corner_margin: float = 0.0) -> DemoGuidedPushing:
    """The DS/DC-DDP problems of :mod:`anticipatory.control.pushing`, their running costs with
    :class:`anticipatory.control.pushing.CornerMargin` (``d₀ = corner_margin``) when ``corner_margin > 0``."""
    return DemoGuidedPushing(demos, params=params, config=PushCostConfig(corner_margin=corner_margin))


def track(
    scene: PushingScene,
    plan: PushPlan,
    radius: float,
    amplitude: tuple[float, float, float] = (0.0, 0.0, 0.0),
    rng: np.random.Generator | None = None,
    dt: float = PUSHING_DT,
) -> dict:
    """Execute ``plan`` (first target) in ``scene`` with the trust-region law; returns the path, the
    final pose error and the fraction of steps inside the trust region."""
    rng = rng or np.random.default_rng(0)
    # The feedforward k of Eq. (6.3) vanishes at a converged DDP solution. The plan's last backward
    # pass's k is the *next*, unaccepted step (no line search) around the accepted nominal (x̂, û);
    # adding it to û is not the plan's policy -- measured: with it even the model as the plant ends
    # 0.72 m from the target, without it 0.1 mm. So the law is û + K (x − x̂) about the nominal.
    x_hat, u_hat, K = plan.x[0], plan.u[0], plan.K[0]
    k = torch.zeros_like(u_hat)
    scene.reset(x_hat[0].numpy())
    path, inside_steps = [scene.state()], 0
    amp = np.asarray(amplitude, dtype=float)
    for t in range(u_hat.shape[0]):
        x = scene.state()
        x[:3] += rng.uniform(-amp, amp)  # x = x̄ + ε (Fig. 6.3)
        u, inside = trust_region_control(torch.from_numpy(x), x_hat[t], u_hat[t], K[t], k[t], radius, WEIGHT)
        inside_steps += int(inside)
        scene.step(np.clip(u.numpy(), -U_MAX, U_MAX), dt)
        path.append(scene.state())
    path = np.array(path)
    e = pose_errors(torch.from_numpy(path[-1, :3]), plan.targets[0]).numpy()
    return {
        "path": path[:, :3].tolist(),
        "error": e.tolist(),
        "within_tolerance": bool(np.all(np.abs(e) < np.array(TOL))),
        "inside_fraction": inside_steps / u_hat.shape[0],
    }


def track_model(
    plan: PushPlan,
    params,
    radius: float,
    amplitude: tuple[float, float, float] = (0.0, 0.0, 0.0),
    rng: np.random.Generator | None = None,
    dt: float = PUSHING_DT,
) -> dict:
    """:func:`track` with the planning model (:func:`anticipatory.control.dynamics.pusher_slider_step` with
    ``params``) as the plant instead of PyBullet: the thesis's "numerical simulation" of Fig. 6.3."""
    rng = rng or np.random.default_rng(0)
    x_hat, u_hat, K = plan.x[0], plan.u[0], plan.K[0]
    zero = torch.zeros(2, dtype=torch.float64)
    x, inside_steps = x_hat[0].clone(), 0
    amp = np.asarray(amplitude, dtype=float)
    for t in range(u_hat.shape[0]):
        xm = x.clone()
        xm[:3] += torch.from_numpy(rng.uniform(-amp, amp))  # x = x̄ + ε (Fig. 6.3)
        u, inside = trust_region_control(xm, x_hat[t], u_hat[t], K[t], zero, radius, WEIGHT)
        inside_steps += int(inside)
        x = pusher_slider_step(x, u.clamp(-U_MAX, U_MAX), dt, params)
    e = pose_errors(x[:3], plan.targets[0]).numpy()
    return {"error": e.tolist(), "within_tolerance": bool(np.all(np.abs(e) < np.array(TOL))),
            "inside_fraction": inside_steps / u_hat.shape[0]}  # fmt: skip


def _sweep(run, amps_xy: list[float], n_seeds: int, seed: int) -> list[dict]:
    """Fig. 6.3 rows: ``run(amplitude, rng) -> dict`` over amplitudes and seeds."""
    rows = []
    for a in amps_xy:
        amp = (a, a, a * THESIS["resists_theta_rad"] / THESIS["resists_xy_m"])
        rs = [run(amp, np.random.default_rng(seed + s)) for s in range(n_seeds)]
        err = np.abs(np.array([r["error"] for r in rs]))  # (seeds, 3)
        rows.append({"x_M": amp[0], "y_M": amp[1], "theta_M": amp[2], "abs_error_mean": err.mean(0).tolist(),
                     "abs_error_max": err.max(0).tolist(),
                     "within_tolerance": float(np.mean([r["within_tolerance"] for r in rs])),
                     "inside_fraction": float(np.mean([r["inside_fraction"] for r in rs]))})  # fmt: skip
    return rows


def _resisted(rows: list[dict]) -> float:
    """Largest amplitude up to which every run stayed within tolerance (0 if the first fails)."""
    max_ok = 0.0
    for s in rows:
        if s["within_tolerance"] < 1.0:
            break
        max_ok = s["x_M"]
    return max_ok


@single_threaded
def main(argv: list[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__)
    parser.add_argument("--plan-iters", type=int, default=None, help="iLQR iterations per WS stage (30; quick 2)")
    parser.add_argument("--seeds", type=int, default=None, help="seeds per disturbance amplitude (3; quick 1)")
    parser.add_argument("--demos", default=str(DEMO_PATH))
    parser.add_argument("--no-project-contact", action="store_true",
                        help="plan with the plain Euler model (the pusher may end a step inside the slider)")
    args = parser.parse_args(argv)
    iters = args.plan_iters or (2 if args.quick else 30)
    n_seeds = args.seeds or (1 if args.quick else 3)
    amps_xy = [0.0, 0.04] if args.quick else [0.0, 0.01, 0.02, 0.03, 0.04, 0.05, 0.06]
    start = time.perf_counter()
    from tqdm import tqdm

    demos = load_demos(args.demos)
    target = torch.tensor([TARGET], dtype=torch.float64)
    radii = (RADIUS,) if args.quick else RADII
    ls = 3 if args.quick else 6

    def make_plan(margin: float, c: float):
        # A physical pusher cannot end inside the slider; plan with the model that says so
        # (PusherSliderParams.project_contact), or the plan starts sticking contacts 4 mm deep.
        params = replace(PUSHING_PARAMS, project_contact=not args.no_project_contact, c=c)
        prob = planning_problem(demos, params, margin)
        return params, prob, plan_push(target, prob, "ws", max_iter=iters, max_line_search=ls)

    variants: dict = {}
    plans: dict = {}
    for name, (margin, c) in VARIANTS.items():
        params, prob, plan = make_plan(margin, c)
        plans[name] = plan
        dt = prob.dt
        runs: dict = {}
        for mu in (0.3, 0.5):  # the model's μ_p and a mismatch
            cfg = PushingSceneConfig(mu_pusher=mu, mu_table=0.35 if mu == 0.3 else 0.5)
            with PushingScene(cfg, gui=args.gui) as scene:
                for law, r in (("open_loop", math.inf), ("feedback", 0.0), ("trust_region", RADIUS)):
                    runs[f"mu{mu}_{law}"] = track(scene, plan, r, dt=dt)
        sweeps: dict = {"model": {}, "pybullet": {}}
        for r in tqdm(radii, desc=f"Fig. 6.3 radii ({name})", disable=args.quick):
            def on_model(amp, rng, r=r, plan=plan, params=params, dt=dt):
                return track_model(plan, params, r, amp, rng, dt)

            sweeps["model"][str(r)] = _sweep(on_model, amps_xy, n_seeds, args.seed)
            with PushingScene(PushingSceneConfig(), gui=args.gui) as scene:

                def on_scene(amp, rng, r=r, plan=plan, dt=dt, scene=scene):
                    return track(scene, plan, r, amp, rng, dt)

                sweeps["pybullet"][str(r)] = _sweep(on_scene, amps_xy, n_seeds, args.seed)
        qf = plan.x[0, :, 3:5].unsqueeze(-2) - slider_corners(params.r_s)
        variants[name] = {
            "corner_margin_m": margin, "model_c_m": c,
            "plan_error": (plan.x[0, -1, :3] - target[0]).tolist(),
            "plan_demo_index": int(plan.demo_index[0]),
            "plan_min_corner_distance_m": float(qf.norm(dim=-1).min()),
            "planned_path": plan.x[0, :, :3].tolist(),
            "runs": runs,
            "sweeps": sweeps,
            "resisted": {kind: {r: _resisted(rows) for r, rows in v.items()} for kind, v in sweeps.items()},
        }  # fmt: skip
    # How much the margin variant's outcome depends on d₀: the PyBullet trust-region run, no disturbance.
    sensitivity = []
    for margin in () if args.quick else MARGINS:
        params, prob, plan = make_plan(margin, IDENTIFIED_C)
        with PushingScene(PushingSceneConfig(), gui=args.gui) as scene:
            r = track(scene, plan, RADIUS, dt=prob.dt)
        sensitivity.append({"corner_margin_m": margin, "error": r["error"], "within_tolerance": r["within_tolerance"]})
    th = variants["thesis"]
    sweep = th["sweeps"]["pybullet"][str(RADIUS)]
    max_ok = _resisted(sweep)
    metrics = {
        "config": {"target": TARGET, "plan_iters": iters, "seeds": n_seeds, "radius": RADIUS, "radii": list(radii),
                   "u_max": U_MAX, "horizon": plans["thesis"].x.shape[1] - 1, "dt": PUSHING_DT, "quick": args.quick,
                   "tolerance": TOL, "project_contact": not args.no_project_contact,
                   "variants": {k: {"corner_margin_m": v[0], "model_c_m": v[1]} for k, v in VARIANTS.items()}},
        "variants": variants,
        "margin_sensitivity": sensitivity,
        # the thesis variant at the top level (as before the variants were added)
        "plan_error": th["plan_error"],
        "plan_demo_index": th["plan_demo_index"],
        "planned_path": th["planned_path"],
        "runs": th["runs"],
        "sweep": sweep,
        "sweeps": th["sweeps"],
        "resisted": th["resisted"],
        "resisted_xy_m": max_ok,
        "resisted_theta_rad": max_ok * THESIS["resists_theta_rad"] / THESIS["resists_xy_m"],
        "amplitudes_within_tolerance": [s["x_M"] for s in sweep if s["within_tolerance"] == 1.0],
        "thesis": THESIS,
        "wall_s": time.perf_counter() - start,
    }  # fmt: skip
    save_results(args.out, NAME, metrics, _figure(metrics))
    return metrics


def _figure(m: dict):
    use_agg()
    import matplotlib.pyplot as plt

    names = list(m["variants"])
    fig, axes = plt.subplots(len(names), 5, figsize=(25, 4.6 * len(names)), squeeze=False)
    for ax, name in zip(axes, names):
        v = m["variants"][name]
        tag = f"{name}: d₀ = {100 * v['corner_margin_m']:.1f} cm, c = {100 * v['model_c_m']:.1f} cm"
        tag += "" if m["config"].get("project_contact", True) else ", variant: plain Euler plan"
        for col, kind, where in ((0, "model", "model as plant"), (2, "pybullet", "PyBullet")):
            for j, (r, rows) in enumerate(v["sweeps"][kind].items()):
                xm = [100 * s["x_M"] for s in rows]
                e = np.asarray([s["abs_error_mean"] for s in rows])  # (amps, 3)
                c, rl = f"C{j}", f"r = {1000 * float(r):.0f} mm"
                ax[col].plot(xm, 100 * e[:, 0], "o-", color=c, label=f"|x_err|, {rl}")
                ax[col].plot(xm, 100 * e[:, 1], "s--", color=c, label=f"|y_err|, {rl}")
                ax[col + 1].plot(xm, e[:, 2], "o-", color=c, label=f"|θ_err|, {rl}")
            ax[col].axhline(100 * TOL[0], ls=":", color="k", label="tolerance 3 cm")
            ax[col].set_xlabel("disturbance amplitude x_M = y_M [cm]")
            ax[col].set_ylabel("final position error (mean over seeds) [cm]")
            ax[col].set_yscale("symlog", linthresh=1.0)
            ax[col].set_title(f"Fig. 6.3 position, {where} ({tag})", fontsize=8)
            ax[col].legend(fontsize=7)
            ax[col + 1].axhline(TOL[2], ls=":", color="k", label="tolerance 5° (0.087 rad)")
            ax[col + 1].set_xlabel(f"disturbance amplitude x_M [cm] (θ_M = x_M·{THESIS['resists_theta_rad']}/4 cm)")
            ax[col + 1].set_ylabel("final |θ_err| (mean over seeds) [rad]")
            ax[col + 1].set_title(f"Fig. 6.3 rotation, {where} ({tag})", fontsize=8)
            ax[col + 1].legend(fontsize=7)
        p = np.asarray(v["planned_path"])
        ax[4].plot(100 * p[:, 0], 100 * p[:, 1], "k--", label="plan (model)")
        styles = {"open_loop": ":", "feedback": "-.", "trust_region": "-"}
        for key, r in v["runs"].items():
            mu, law = key.split("_", 1)
            q = np.asarray(r["path"])
            ax[4].plot(100 * q[:, 0], 100 * q[:, 1], styles[law], color="C0" if mu == "mu0.3" else "C3",
                       label=f"{law}, μ_p={mu[2:]}")  # fmt: skip
        t = m["config"]["target"]
        ax[4].plot(100 * t[0], 100 * t[1], "k*", ms=12, label="target")
        ax[4].set_xlabel("x [cm]")
        ax[4].set_ylabel("y [cm]")
        ax[4].set_aspect("equal")
        ax[4].set_title(f"Fig. 6.5-like path in PyBullet, r = 5 mm ({tag})", fontsize=8)
        ax[4].legend(fontsize=7)
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    main()
