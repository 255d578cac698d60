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
  the end. In PyBullet the disturbance acts on the state the controller measures (the slider pose),
  which is how a physical simulator can "perturb the state" at every step without teleporting the
  slider. Amplitudes grow together, ``θ_M = x_M · 0.117 rad / 4 cm``; final ``|x|, |y|, |θ|``
  errors (mean over seeds) against the tolerance lines 3 cm, 3 cm, 5° (thesis: resists 4 cm and
  0.117 rad).

Choices the thesis leaves open (documented here): the trust-region norm weighs the slider position,
its rotation as arc length (``r_s θ``) and the pusher position, ``r = 5 mm``; the commanded pusher
acceleration is clipped to ``±u_max = 1 m/s²`` (the DDP gains around a 10⁶-weighted target are
stiff).

``python -m experiments.push_tracking [--quick] [--out DIR] [--gui]``.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np
import torch

from control.pushing import PUSHING_DT, PUSHING_PARAMS, DemoGuidedPushing, PushPlan, plan_push, trust_region_control
from experiments.common import experiment_parser, save_results, single_threaded, use_agg
from experiments.push_demonstrator import DEMO_PATH, load_demos
from experiments.scenes.pushing import PushingScene, PushingSceneConfig

__all__ = ["TARGET", "track", "main"]

NAME = "push_tracking"
TARGET = (0.20, -0.20, math.pi / 2)  # Fig. 6.5
TOL = (0.03, 0.03, math.radians(5))  # Section 6.1.6 online-tracking tolerance
THESIS = {"resists_xy_m": 0.04, "resists_theta_rad": 0.117}
RADIUS = 0.005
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
    sweep = []
    with PushingScene(PushingSceneConfig(), gui=args.gui) as scene:
        for a in tqdm(amps_xy, desc="disturbance", disable=args.quick):
            amp = (a, a, a * THESIS["resists_theta_rad"] / THESIS["resists_xy_m"])
            rs = [track(scene, plan, RADIUS, amp, np.random.default_rng(args.seed + s), dt) for s in range(n_seeds)]
            err = np.abs(np.array([r["error"] for r in rs]))  # (seeds, 3)
            sweep.append({"x_M": amp[0], "y_M": amp[1], "theta_M": amp[2], "abs_error_mean": err.mean(0).tolist(),
                          "abs_error_max": err.max(0).tolist(),
                          "within_tolerance": float(np.mean([r["within_tolerance"] for r in rs]))})  # fmt: skip
    resisted = [s["x_M"] for s in sweep if s["within_tolerance"] == 1.0]
    # largest amplitude up to which every run stayed within tolerance
    max_ok = 0.0
    for s in sweep:
        if s["within_tolerance"] < 1.0:
            break
        max_ok = s["x_M"]
    metrics = {
        "config": {"target": TARGET, "plan_iters": iters, "seeds": n_seeds, "radius": RADIUS, "u_max": U_MAX,
                   "horizon": prob.T, "dt": dt, "quick": args.quick, "tolerance": TOL,
                   "project_contact": params.project_contact},  # fmt: skip
        "plan_error": e_plan,
        "plan_demo_index": int(plan.demo_index[0]),
        "planned_path": plan.x[0, :, :3].tolist(),
        "runs": runs,
        "sweep": sweep,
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

    fig, ax = plt.subplots(1, 3, figsize=(15, 4.4))
    sw = m["sweep"]
    xm = [100 * s["x_M"] for s in sw]
    for i, (lab, unit, scale) in enumerate((("x", "cm", 100), ("y", "cm", 100), ("θ", "rad", 1))):
        ys = [scale * s["abs_error_mean"][i] for s in sw]
        ax[0 if i < 2 else 1].plot(xm, ys, "o-", label=f"|{lab}_err| [{unit}]")
    ax[0].axhline(3.0, ls="--", color="k", label="tolerance 3 cm")
    ax[0].set_xlabel("disturbance amplitude x_M = y_M [cm]")
    ax[0].set_ylabel("final error [cm]")
    ax[0].set_title("(a) Fig. 6.3: position errors (PyBullet)")
    ax[0].legend()
    ax[1].axhline(math.radians(5), ls="--", color="k", label="tolerance 5° (0.087 rad)")
    ax[1].set_xlabel(f"disturbance amplitude x_M [cm] (θ_M = x_M·{THESIS['resists_theta_rad']}/4 cm)")
    ax[1].set_ylabel("final |θ_err| [rad]")
    ax[1].set_title("(b) Fig. 6.3: rotation error")
    ax[1].legend()
    p = np.asarray(m["planned_path"])
    ax[2].plot(100 * p[:, 0], 100 * p[:, 1], "k--", label="plan (model)")
    styles = {"open_loop": ":", "feedback": "-.", "trust_region": "-"}
    for key, r in m["runs"].items():
        mu, name = key.split("_", 1)
        q = np.asarray(r["path"])
        ax[2].plot(100 * q[:, 0], 100 * q[:, 1], styles[name], color="C0" if mu == "mu0.3" else "C3",
                   label=f"{name}, μ_p={mu[2:]}")  # fmt: skip
    t = m["config"]["target"]
    ax[2].plot(100 * t[0], 100 * t[1], "k*", ms=12, label="target")
    ax[2].set_xlabel("x [cm]")
    ax[2].set_ylabel("y [cm]")
    ax[2].set_aspect("equal")
    ax[2].set_title("(c) Fig. 6.5-like slider path in PyBullet")
    ax[2].legend(fontsize=7)
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    main()
