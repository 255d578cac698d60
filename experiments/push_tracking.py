"""Online tracking of a demonstration-guided pushing plan in PyBullet: Figs. 6.3 and 6.5 (Section 6.1.6).

A WS-DDP plan (:func:`control.pushing.plan_push`) from ``[0, 0, 0]`` to the Fig. 6.5 target
``[20 cm, -20 cm, π/2]`` is executed in the PyBullet scene (:mod:`experiments.scenes.pushing`)
with the trust-region tracking law of Section 6.1.5 (:func:`control.pushing.trust_region_control`):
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

Choices the thesis leaves open (documented here): the trust-region norm weighs the slider position,
its rotation as arc length (``r_s θ``) and the pusher position; ``r`` is swept over ``RADII`` (the
Fig. 6.5-like runs use ``r = 5 mm``); the commanded pusher acceleration is clipped to
``±u_max = 1 m/s²`` (the DDP gains around a 10⁶-weighted target are stiff).

``python -m experiments.push_tracking [--quick] [--out DIR] [--gui]``.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import torch

from control.dynamics import pusher_slider_step
from control.pushing import PUSHING_DT, PUSHING_PARAMS, DemoGuidedPushing, PushPlan, plan_push, trust_region_control
from experiments.common import experiment_parser, save_results, single_threaded, use_agg
from experiments.push_demonstrator import DEMO_PATH, load_demos
from experiments.scenes.pushing import PushingScene, PushingSceneConfig

__all__ = ["TARGET", "RADII", "track", "track_model", "main"]

NAME = "push_tracking"
TARGET = (0.20, -0.20, math.pi / 2)  # Fig. 6.5
TOL = (0.03, 0.03, math.radians(5))  # Section 6.1.6 online-tracking tolerance
THESIS = {"resists_xy_m": 0.04, "resists_theta_rad": 0.117}
RADIUS = 0.005
RADII = (0.005, 0.02, 0.05)  # trust-region radii of the Fig. 6.3 sweeps [m, weighted norm]
U_MAX = 1.0
WEIGHT = torch.tensor([1.0, 1.0, PUSHING_PARAMS.r_s, 1.0, 1.0, 0.0, 0.0], dtype=torch.float64)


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
    tgt = plan.targets[0].numpy()
    e = path[-1, :3] - tgt
    e[2] = math.atan2(math.sin(e[2]), math.cos(e[2]))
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
    """:func:`track` with the planning model (:func:`control.dynamics.pusher_slider_step` with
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
    e = (x[:3] - plan.targets[0]).numpy()
    e[2] = math.atan2(math.sin(e[2]), math.cos(e[2]))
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
    # A physical pusher cannot end inside the slider; plan with the model that says so
    # (PusherSliderParams.project_contact), or the plan starts sticking contacts 4 mm deep.
    params = replace(PUSHING_PARAMS, project_contact=not args.no_project_contact)
    prob = DemoGuidedPushing(load_demos(args.demos), params=params)
    target = torch.tensor([TARGET], dtype=torch.float64)
    plan = plan_push(target, prob, "ws", max_iter=iters, max_line_search=3 if args.quick else 6, recursion="sequential")
    e_plan = (plan.x[0, -1, :3] - target[0]).tolist()
    dt = prob.dt
    runs: dict = {}
    from tqdm import tqdm

    for mu in (0.3, 0.5):  # the model's μ_p and a mismatch
        cfg = PushingSceneConfig(mu_pusher=mu, mu_table=0.35 if mu == 0.3 else 0.5)
        with PushingScene(cfg, gui=args.gui) as scene:
            for name, r in (("open_loop", math.inf), ("feedback", 0.0), ("trust_region", RADIUS)):
                runs[f"mu{mu}_{name}"] = track(scene, plan, r, dt=dt)
    radii = RADII[:2] if args.quick else RADII
    sweeps: dict = {"model": {}, "pybullet": {}}
    for r in tqdm(radii, desc="Fig. 6.3 radii", disable=args.quick):
        sweeps["model"][str(r)] = _sweep(lambda amp, rng, r=r: track_model(plan, params, r, amp, rng, dt),
                                         amps_xy, n_seeds, args.seed)  # fmt: skip
        with PushingScene(PushingSceneConfig(), gui=args.gui) as scene:
            sweeps["pybullet"][str(r)] = _sweep(lambda amp, rng, r=r: track(scene, plan, r, amp, rng, dt),
                                                amps_xy, n_seeds, args.seed)  # fmt: skip
    sweep = sweeps["pybullet"][str(RADIUS)]
    resisted = [s["x_M"] for s in sweep if s["within_tolerance"] == 1.0]
    max_ok = _resisted(sweep)
    metrics = {
        "config": {"target": TARGET, "plan_iters": iters, "seeds": n_seeds, "radius": RADIUS, "radii": list(radii),
                   "u_max": U_MAX, "horizon": prob.T, "dt": dt, "quick": args.quick, "tolerance": TOL,
                   "project_contact": params.project_contact},  # fmt: skip
        "plan_error": e_plan,
        "plan_demo_index": int(plan.demo_index[0]),
        "planned_path": plan.x[0, :, :3].tolist(),
        "runs": runs,
        "sweep": sweep,
        "sweeps": sweeps,
        "resisted": {kind: {r: _resisted(rows) for r, rows in v.items()} for kind, v in sweeps.items()},
        "resisted_xy_m": max_ok,
        "resisted_theta_rad": max_ok * THESIS["resists_theta_rad"] / THESIS["resists_xy_m"],
        "amplitudes_within_tolerance": resisted,
        "thesis": THESIS,
        "wall_s": time.perf_counter() - start,
    }
    save_results(args.out, NAME, metrics, _figure(metrics))
    return metrics


def _figure(m: dict):
    use_agg()
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 5, figsize=(25, 4.6))
    tol_xy = "tolerance 3 cm"
    for col, kind, where in ((0, "model", "numerical simulation (model as plant)"), (2, "pybullet", "PyBullet")):
        for j, (r, rows) in enumerate(m["sweeps"][kind].items()):
            xm = [100 * s["x_M"] for s in rows]
            e = np.asarray([s["abs_error_mean"] for s in rows])  # (amps, 3)
            c = f"C{j}"
            ax[col].plot(xm, 100 * e[:, 0], "o-", color=c, label=f"|x_err|, r = {1000 * float(r):.0f} mm")
            ax[col].plot(xm, 100 * e[:, 1], "s--", color=c, label=f"|y_err|, r = {1000 * float(r):.0f} mm")
            ax[col + 1].plot(xm, e[:, 2], "o-", color=c, label=f"|θ_err|, r = {1000 * float(r):.0f} mm")
        ax[col].axhline(100 * TOL[0], ls=":", color="k", label=tol_xy)
        ax[col].set_xlabel("disturbance amplitude x_M = y_M [cm]")
        ax[col].set_ylabel("final position error (mean over seeds) [cm]")
        ax[col].set_yscale("symlog", linthresh=1.0)
        ax[col].set_title(f"Fig. 6.3 position errors, {where}", fontsize=9)
        ax[col].legend(fontsize=7)
        ax[col + 1].axhline(TOL[2], ls=":", color="k", label="tolerance 5° (0.087 rad)")
        ax[col + 1].set_xlabel(f"disturbance amplitude x_M [cm] (θ_M = x_M·{THESIS['resists_theta_rad']}/4 cm)")
        ax[col + 1].set_ylabel("final |θ_err| (mean over seeds) [rad]")
        ax[col + 1].set_title(f"Fig. 6.3 rotation error, {where}", fontsize=9)
        ax[col + 1].legend(fontsize=7)
    p = np.asarray(m["planned_path"])
    ax[4].plot(100 * p[:, 0], 100 * p[:, 1], "k--", label="plan (model)")
    styles = {"open_loop": ":", "feedback": "-.", "trust_region": "-"}
    for key, r in m["runs"].items():
        mu, name = key.split("_", 1)
        q = np.asarray(r["path"])
        ax[4].plot(100 * q[:, 0], 100 * q[:, 1], styles[name], color="C0" if mu == "mu0.3" else "C3",
                   label=f"{name}, μ_p={mu[2:]}")  # fmt: skip
    t = m["config"]["target"]
    ax[4].plot(100 * t[0], 100 * t[1], "k*", ms=12, label="target")
    ax[4].set_xlabel("x [cm]")
    ax[4].set_ylabel("y [cm]")
    ax[4].set_aspect("equal")
    ax[4].set_title("Fig. 6.5-like slider path in PyBullet (r = 5 mm)", fontsize=9)
    ax[4].legend(fontsize=7)
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    main()
