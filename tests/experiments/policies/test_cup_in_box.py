"""cup_in_box: tilt and demonstrator against independent geometry, collision checker sanity, --quick run."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from anticipatory.experiments.policies import cup_in_box as exp


@pytest.fixture(scope="module")
def scene():
    cb = exp.CupBoxScene()
    yield cb
    cb.close()


def test_tilt_angle_vs_scipy():
    R = Rotation.from_euler("xyz", [np.pi + 0.3, 0.2, 1.0])  # hand roughly pointing down, tilted
    tilt = exp.tilt_angle(torch.from_numpy(R.as_matrix()))
    ref = np.arccos(np.clip(-(R.as_matrix()[:, 2] @ [0, 0, 1.0]), -1, 1))
    assert abs(tilt.item() - ref) < 1e-12
    assert exp.tilt_angle(torch.from_numpy(Rotation.from_euler("x", np.pi).as_matrix())).item() < 1e-7


def test_demonstration_reaches_goal_upright_without_collision(scene):
    model = scene.model
    starts = exp._start_configs(2, np.random.default_rng(5), model, scene)
    assert starts.shape == (2, 7)
    for q0 in starts:
        qd, dqd = exp.demonstrate(model, q0)
        pose = model.fk(torch.from_numpy(qd))
        final = model.fk(torch.from_numpy(qd[-1] + exp.DT * dqd[-1])).position.numpy()
        assert np.linalg.norm(final - exp.GOAL) < 0.01
        assert exp.tilt_angle(pose.rotation).max().item() < math.radians(10)
        np.testing.assert_allclose(qd[1:], qd[:-1] + exp.DT * dqd[:-1])  # the kinematic model
        # the goal (cup at the box centre) is inside the interior and collision free
        assert np.all(final > exp.BOX_LO) and np.all(final < exp.BOX_HI)


def test_collision_checker_detects_box_and_floor(scene):
    model = scene.model
    assert not scene.in_collision(model.q_neutral.numpy())
    # joint 2 folded forward and down drives the hand into the floor
    q = model.q_neutral.numpy().copy()
    q[1], q[3] = 1.7, -0.2
    assert model.fk(torch.from_numpy(q)).position[2].item() < 0.05
    assert scene.in_collision(q)


def test_cup_clearance_density(scene):
    """≈ 0 with the cup well outside the box and above the floor, far lower with the cup inside."""
    model = scene.model
    starts = torch.from_numpy(exp._start_configs(3, np.random.default_rng(5), model, scene))
    qd, _ = exp.demonstrate(model, starts[0].numpy())
    inside = torch.from_numpy(qd[-1:])  # the demonstration ends with the cup in the box
    f_out = exp.cup_clearance_log_density(model, starts)
    f_in = exp.cup_clearance_log_density(model, inside)
    pos = model.fk(starts).position.numpy()
    clear = ~np.all((pos > exp.BOX_LO - 0.15) & (pos < exp.BOX_HI + 0.15), axis=1) & (pos[:, 2] > 0.25)
    assert clear.any() and (f_out.numpy()[clear] > -0.2).all() and f_in.item() < -6.0


@pytest.mark.slow  # about 1 min on a loaded 2-core machine (two runs: fresh and resumed)
def test_quick_run(tmp_path):
    m = exp.main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "cup_in_box.json").read_text())
    assert (tmp_path / "cup_in_box.png").stat().st_size > 10_000
    for key in ("before", "after", "before_poe", "after_poe"):
        for v in data[key].values():
            assert v is not None and np.isfinite(v)
        assert 0.0 <= data[key]["success_rate"] <= 1.0
    assert 0.0 <= data["query_within_joint_limits"] <= 1.0
    assert 0.0 <= data["query_tilt_deg_mean"] <= 180.0
    assert np.asarray(data["query_configurations"]).shape == (data["n_queries"], 7)
    assert data["queries_added"] + data["queries_skipped_collision"] == data["n_queries"]
    assert data["queries_moved_to_closest_feasible"] <= data["queries_added"]
    assert m["n_initial_demos"] == 4
    # every policy × action mode evaluated before, after the queries and after as many random demos
    assert set(data["success_change"]) == {"bgmm_sample", "poe_sample", "bgmm_mean", "poe_mean"}
    for v in data["success_change"].values():
        assert abs(v["change_queries"] - (v["after_queries"] - v["before"])) < 1e-12
    assert data["target"] == "feasible"
    # raw per-start outcomes of every arm, and the claims computed from them (McNemar, Holm)
    ps = data["per_start_success"]
    assert len(ps["after_random"]) == data["random_reps_finished"] == 1
    for arm in (ps["before"], ps["after_queries"], ps["after_random"][0]):
        assert set(arm) == set(exp.VARIANTS) and all(len(v) == data["n_test"] for v in arm.values())
    assert data["success_change"]["bgmm_sample"]["after_queries"] == np.mean(ps["after_queries"]["bgmm_sample"])
    assert len(data["claims"]) == 2 * len(exp.VARIANTS)
    for c in data["claims"].values():
        assert 0 < c["p"] <= c["p_holm"] <= 1 and c["holds"] == (c["p_holm"] < data["alpha"])
    # resumable: a re-run loads the finished units and runs none; another configuration is refused
    assert m["units_run_now"] == ["active", "random_00"]
    m2 = exp.main(["--quick", "--out", str(tmp_path)])
    assert m2["units_run_now"] == [] and m2["per_start_success"] == json.loads(json.dumps(m["per_start_success"]))
    with pytest.raises(ValueError, match="another configuration"):
        exp.main(["--quick", "--out", str(tmp_path), "--q-steps", "3"])
