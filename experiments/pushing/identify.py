"""Which limit surface does the PyBullet pushing scene follow? One-step identification of ``c`` (issue 11).

The quasi-static model (Appendix A.1, :mod:`anticipatory.control.dynamics`) assumes an ellipsoidal limit surface
with ``c = m_max / f_max``; :data:`anticipatory.control.pushing.PUSHING_PARAMS` uses the uniform-pressure value
``0.383 · 2 r_s``. A physics engine decides the pressure distribution itself. Measured here along a
WS-DDP plan to the Fig. 6.5 target: at every ``stride``-th step the scene is reset to the plan's
state, one warm-up step is run (the slider starts at rest), and the next 50 ms step is compared
with the model's Euler step from the measured state, for each ``c`` of a grid and each slider
support of :class:`~anticipatory.experiments.pushing.scene.PushingSceneConfig` (``"box"``: the box's face,
``"grid"``: a grid of support spheres). Reported per support: the one-step error
``‖Δ[x, y, r_s θ]‖`` (mean over the steps where the model moves the slider) against ``c``, the best
``c``, and the ratio of the slider's rotation in the scene to the model's (median) at the model's
``c``.

Sensitivity of the plan (``sensitivity`` in the JSON): the model itself as the plant with
``c × (1 + δ)``, open loop and with the plan's feedback law ``û + K (x − x̂)`` (Eq. 6.3), final
errors and the first step at which the state leaves the plan by more than 1 mm, with the plan's
contact coordinates there (``p_y`` along the face, the gap to the face) — where the plan crosses a
discontinuity of the hybrid model (a face corner ``|p_y| = r_s``, or a push from inside the
contact tolerance), a tiny model change flips the contact mode.

``python -m anticipatory.experiments.pushing.identify [--quick] [--out DIR] [--plan-iters N] [--stride S]``
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import torch

from anticipatory.control.dynamics import pusher_slider_step
from anticipatory.control.pushing import PUSHING_PARAMS, DemoGuidedPushing, plan_push
from anticipatory.experiments.common import experiment_parser, save_results, single_threaded, use_agg
from anticipatory.experiments.pushing.demos import DEMO_PATH, load_demos
from anticipatory.experiments.pushing.evaluation import TARGET
from anticipatory.experiments.pushing.scene import PushingScene, PushingSceneConfig

__all__ = ["transitions", "fit_c", "sensitivity", "main"]

NAME = "push_identify"
SUPPORTS = ("box", "grid")


def transitions(plan_x: torch.Tensor, plan_u: torch.Tensor, dt: float, support: str, stride: int):
    """Measured one-step transitions along a plan: states ``(S, 7)``, controls ``(S, 2)``, next ``(S, 7)``.

    Args:
        plan_x: ``(T+1, 7)``; plan_u: ``(T, 2)``; dt: control step [s]; support: scene support;
        stride: every ``stride``-th step is measured.
    """
    s0, u1, s1 = [], [], []
    with PushingScene(PushingSceneConfig(support=support)) as scene:
        for t in range(0, plan_u.shape[0] - 1, stride):
            scene.reset(plan_x[t].numpy())
            scene.step(plan_u[t].numpy(), dt)  # warm-up: the slider starts at rest
            a = scene.state()
            scene.step(plan_u[t + 1].numpy(), dt)
            s0.append(a)
            u1.append(plan_u[t + 1].numpy())
            s1.append(scene.state())
    return tuple(torch.tensor(np.array(v), dtype=torch.float64) for v in (s0, u1, s1))


def fit_c(s0: torch.Tensor, u: torch.Tensor, s1: torch.Tensor, dt: float, cs: np.ndarray) -> dict:
    """One-step error of the model for each ``c`` of ``cs`` (mean over steps where the slider moves)."""
    base = replace(PUSHING_PARAMS, project_contact=True)
    w = torch.tensor([1.0, 1.0, base.r_s], dtype=torch.float64)
    ref = pusher_slider_step(s0, u, dt, base)
    moves = (ref[:, :2] - s0[:, :2]).norm(dim=1) > 1e-4
    errors, ratios = [], []
    for c in cs:
        m = pusher_slider_step(s0, u, dt, replace(base, c=float(c)))
        errors.append(float(((m[:, :3] - s1[:, :3]) * w).norm(dim=1)[moves].mean()))
        dth_m, dth_s = (m[:, 2] - s0[:, 2])[moves], (s1[:, 2] - s0[:, 2])[moves]
        ratios.append(float((dth_s / dth_m).median()))
    i = int(np.argmin(errors))
    at_model = (ref[:, 2] - s0[:, 2])[moves]
    return {
        "c": [float(c) for c in cs], "one_step_error_m": errors, "rotation_ratio": ratios,
        "best_c": float(cs[i]), "best_error_m": errors[i], "steps": int(moves.sum()),
        "rotation_ratio_model_c": float(((s1[:, 2] - s0[:, 2])[moves] / at_model).median()),
    }  # fmt: skip


def sensitivity(plan_x: torch.Tensor, plan_u: torch.Tensor, K: torch.Tensor, dt: float, deltas) -> list[dict]:
    """The model as the plant with ``c × (1 + δ)``: open loop and feedback (6.3) replays of a plan.

    Args:
        plan_x ``(T+1, 7)``, plan_u ``(T, 2)``, K ``(T, 2, 7)``; dt [s]; deltas: relative changes of c.
    """
    from anticipatory.control.dynamics import push_frames

    base = replace(PUSHING_PARAMS, project_contact=True)
    _, _, px, py, _, _ = push_frames(plan_x, base)
    gap = -px - (base.r_s + base.r_p)
    out = []
    for delta in deltas:
        p = replace(base, c=base.c * (1 + delta))
        row: dict = {"delta": float(delta)}
        for law in ("open_loop", "feedback"):
            x, dev = plan_x[0].clone(), []
            for t in range(plan_u.shape[0]):
                u = plan_u[t] + (K[t] @ (x - plan_x[t]) if law == "feedback" else 0.0)
                x = pusher_slider_step(x, u, dt, p)
                dev.append(float((x[:2] - plan_x[t + 1, :2]).norm()))
            dev = np.array(dev)
            first = int(np.argmax(dev > 1e-3)) if (dev > 1e-3).any() else None
            row[law] = {"final_error": (x[:3] - plan_x[-1, :3]).tolist(), "first_step_off_1mm": first,
                        "plan_p_y_there_m": None if first is None else float(py[first]),
                        "plan_gap_there_m": None if first is None else float(gap[first])}  # fmt: skip
        out.append(row)
    return out


@single_threaded
def main(argv: list[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__)
    parser.add_argument("--plan-iters", type=int, default=None, help="iLQR iterations per WS stage (30; quick 2)")
    parser.add_argument("--stride", type=int, default=None, help="measure every S-th step (2; quick 40)")
    args = parser.parse_args(argv)
    iters = args.plan_iters or (2 if args.quick else 30)
    stride = args.stride or (40 if args.quick else 2)
    start = time.perf_counter()
    params = replace(PUSHING_PARAMS, project_contact=True)
    prob = DemoGuidedPushing(load_demos(str(DEMO_PATH)), params=params)
    plan = plan_push(torch.tensor([TARGET], dtype=torch.float64), prob, "ws", max_iter=iters,
                     max_line_search=3 if args.quick else 6)  # fmt: skip
    cs = np.round(np.linspace(0.03, 0.12, 7 if args.quick else 19), 4)
    fits = {}
    for support in SUPPORTS:
        s0, u, s1 = transitions(plan.x[0], plan.u[0], prob.dt, support, stride)
        fits[support] = fit_c(s0, u, s1, prob.dt, cs)
    sens = sensitivity(plan.x[0], plan.u[0], plan.K[0], prob.dt, (0.0, 1e-4, 1e-3, 1e-2, 0.3))
    metrics = {
        "config": {"plan_iters": iters, "stride": stride, "quick": args.quick, "dt": prob.dt,
                   "model_c": params.c, "r_s": params.r_s, "contact_tol": params.contact_tol},  # fmt: skip
        "fits": fits,
        "sensitivity": sens,
        "plan_final": plan.x[0, -1, :3].tolist(),
        "wall_s": time.perf_counter() - start,
    }
    save_results(args.out, NAME, metrics, _figure(metrics))
    for s, f in fits.items():
        print(f"{s}: best c = {f['best_c']:.4f} m (error {f['best_error_m'] * 1e3:.3f} mm per step), "
              f"rotation scene/model at the model's c {f['rotation_ratio_model_c']:.2f}")  # fmt: skip
    for r in sens:
        fb = r["feedback"]
        print(f"model plant c x (1 + {r['delta']:g}): open loop off by {np.round(r['open_loop']['final_error'], 3)}, "
              f"feedback {np.round(fb['final_error'], 3)} (off 1 mm at step {fb['first_step_off_1mm']})")  # fmt: skip
    return metrics


def _figure(m: dict):
    use_agg()
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for s, f in m["fits"].items():
        axes[0].plot(f["c"], np.array(f["one_step_error_m"]) * 1e3, "o-", label=f"support = {s}")
        axes[1].plot(f["c"], f["rotation_ratio"], "o-", label=f"support = {s}")
    for ax in axes:
        ax.axvline(m["config"]["model_c"], color="k", ls=":", label="model c (uniform pressure)")
        ax.set_xlabel("limit-surface parameter c (m)")
        ax.legend()
    axes[0].set_ylabel("one-step error ‖Δ[x, y, r_s θ]‖ (mm)")
    axes[1].axhline(1.0, color="gray", lw=0.8, label="_")
    axes[1].set_ylabel("rotation per step, scene / model (median)")
    fig.suptitle("PyBullet pushing scene vs the quasi-static model along a WS-DDP plan")
    fig.tight_layout()
    return fig


if __name__ == "__main__":
    main()
