"""anticipatory.experiments.pushing.tracking --quick and the PyBullet pushing scene."""

import json
import math

import numpy as np
import pytest

from anticipatory.experiments.pushing import tracking as push_tracking
from anticipatory.experiments.pushing.scene import PushingScene, PushingSceneConfig


@pytest.mark.slow  # PyBullet episodes of the 640-step plan (passes, ~36 s for both on the loaded machine)
def test_scene_state_roundtrip_and_push():
    with PushingScene() as scene:
        x0 = np.array([0.05, -0.02, 0.3, -0.09, 0.01, 0.0, 0.0])
        scene.reset(x0)
        np.testing.assert_allclose(scene.state(), x0, atol=2e-3)
        # push the left face straight along the slider's x axis for 1 s at 5 cm/s
        scene.reset(np.array([0.0, 0.0, 0.0, -0.0655, 0.0, 0.05, 0.0]))
        for _ in range(10):
            scene.step(np.zeros(2), 0.1)
        x = scene.state()
    assert 0.02 < x[0] < 0.05 and abs(x[1]) < 0.005 and abs(x[2]) < 0.05
    with pytest.raises(ValueError, match="mu_pusher"):
        PushingSceneConfig(mu_pusher=-1.0)


@pytest.mark.slow  # PyBullet episodes of the 640-step plan (passes, ~36 s for both on the loaded machine)
def test_quick_run(tmp_path):
    res = push_tracking.main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "push_tracking.json").exists() and (tmp_path / "push_tracking.png").exists()
    data = json.loads((tmp_path / "push_tracking.json").read_text())
    assert len(data["sweep"]) == 2 and data["sweep"][0]["x_M"] == 0.0
    assert set(data["sweeps"]) == {"model", "pybullet"} and len(data["sweeps"]["model"]) == 1
    assert set(data["variants"]) == set(push_tracking.VARIANTS)
    dist = {k: v["plan_min_corner_distance_m"] for k, v in data["variants"].items()}
    assert dist["margin"] > dist["thesis"]
    assert data["sweeps"]["pybullet"][str(push_tracking.RADIUS)] == data["sweep"]
    T = data["config"]["horizon"]
    for r in res["runs"].values():
        assert len(r["path"]) == T + 1 and all(math.isfinite(v) for v in r["error"])
    assert res["runs"]["mu0.3_open_loop"]["inside_fraction"] == 1.0  # r = inf: always feedforward
    assert res["runs"]["mu0.3_feedback"]["inside_fraction"] == 0.0  # r = 0: always feedback


def test_model_plant_open_loop_reproduces_the_plan_and_radius_switches_feedback():
    """track_model: with r = inf and no disturbance the plant is the planning model driven by the
    plan's controls, so it ends where the plan ends; r = 0 uses the gains at every step."""
    from dataclasses import replace

    import torch

    from anticipatory.control.pushing import PUSHING_PARAMS, DemoGuidedPushing, plan_push
    from anticipatory.experiments.pushing.demos import DEMO_PATH, load_demos

    params = replace(PUSHING_PARAMS, project_contact=True)
    prob = DemoGuidedPushing(load_demos(DEMO_PATH), params=params)
    plan = plan_push(torch.tensor([push_tracking.TARGET], dtype=torch.float64), prob, "ds", max_iter=2)
    ol = push_tracking.track_model(plan, params, math.inf)
    e_plan = (plan.x[0, -1, :3] - plan.targets[0]).numpy()
    assert ol["inside_fraction"] == 1.0
    np.testing.assert_allclose(ol["error"][:2], e_plan[:2], atol=1e-9)
    fb = push_tracking.track_model(plan, params, 0.0, (0.01, 0.01, 0.03), np.random.default_rng(0))
    assert fb["inside_fraction"] == 0.0 and all(math.isfinite(v) for v in fb["error"])


def test_identified_c_matches_its_fit_and_the_margin_variant_wraps_the_costs():
    """IDENTIFIED_C is the best fit recorded by anticipatory.experiments.pushing.identify; the margin variant's
    problem carries anticipatory.control.pushing.CornerMargin on both running costs."""
    from pathlib import Path

    from anticipatory.control.pushing import PUSHING_PARAMS, CornerMargin
    from anticipatory.experiments.pushing.demos import DEMO_PATH, load_demos

    fits = json.loads((Path(__file__).parents[3] / "docs/results/push_identify.json").read_text())["fits"]
    assert push_tracking.IDENTIFIED_C == fits["grid"]["best_c"]
    prob = push_tracking.planning_problem(load_demos(DEMO_PATH), PUSHING_PARAMS, 0.015)
    assert isinstance(prob.running_ds, CornerMargin) and isinstance(prob.running_dc, CornerMargin)
    assert prob.running_ds.d0 == 0.015
    plain = push_tracking.planning_problem(load_demos(DEMO_PATH), PUSHING_PARAMS, 0.0)
    assert not isinstance(plain.running_ds, CornerMargin)


def test_grid_support_touches_the_table_at_many_points():
    """support="grid": the box floats on its sphere grid (a near-uniform pressure), "box": the corners."""
    counts = {}
    for support in ("grid", "box"):
        with PushingScene(PushingSceneConfig(support=support)) as scene:
            scene.reset(np.array([0.0, 0.0, 0.2, -0.2, 0.0, 0.0, 0.0]))
            pts = scene.p.getContactPoints(scene.slider, scene.table, physicsClientId=scene.client)
            counts[support] = len(pts)
            z = scene.p.getBasePositionAndOrientation(scene.slider, physicsClientId=scene.client)[0][2]
            np.testing.assert_allclose(scene.state()[:3], [0.0, 0.0, 0.2], atol=1e-3)
        if support == "grid":
            cfg = scene.cfg
            assert abs(z - (cfg.height / 2 + cfg.support_gap)) < 5e-4
    assert counts["grid"] >= 12 and counts["box"] <= 4  # measured: 17 of the 64 spheres carry it at rest
    with pytest.raises(ValueError, match="support"):
        PushingSceneConfig(support="feet")
    with pytest.raises(ValueError, match="support_gap"):
        PushingSceneConfig(support_radius=0.001, support_gap=0.002)


def test_fit_c_recovers_the_limit_surface_of_synthetic_transitions():
    """Transitions generated by the model with c = 0.07 m: the one-step fit finds 0.07 with zero error."""
    from dataclasses import replace

    import torch

    from anticipatory.control.dynamics import pusher_slider_step
    from anticipatory.control.pushing import PUSHING_PARAMS
    from anticipatory.experiments.pushing.identify import fit_c

    g = torch.Generator().manual_seed(0)
    S = 40
    p = replace(PUSHING_PARAMS, project_contact=True)
    reach = p.r_s + p.r_p
    s0 = torch.zeros(S, 7, dtype=torch.float64)
    s0[:, 2] = torch.rand(S, generator=g, dtype=torch.float64) - 0.5
    s0[:, 3] = -reach  # on the left face, offset along it, pushing inwards
    s0[:, 4] = (torch.rand(S, generator=g, dtype=torch.float64) - 0.5) * p.r_s
    s0[:, 5] = 0.02
    s0[:, 6] = (torch.rand(S, generator=g, dtype=torch.float64) - 0.5) * 0.01
    u = torch.zeros(S, 2, dtype=torch.float64)
    s1 = pusher_slider_step(s0, u, 0.05, replace(p, c=0.07))
    f = fit_c(s0, u, s1, 0.05, np.array([0.046, 0.06, 0.07, 0.085]))
    assert f["best_c"] == 0.07 and f["best_error_m"] < 1e-12 and f["steps"] > 20
    assert f["rotation_ratio"][2] == pytest.approx(1.0)


@pytest.mark.slow  # a 2-iteration plan and 2 × 16 PyBullet one-step replays (~25 s)
def test_push_identify_quick(tmp_path):
    from anticipatory.experiments.pushing import identify as push_identify

    m = push_identify.main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "push_identify.json").exists() and (tmp_path / "push_identify.png").exists()
    for f in m["fits"].values():
        assert f["steps"] > 5 and len(f["one_step_error_m"]) == len(f["c"]) and np.isfinite(f["one_step_error_m"]).all()
