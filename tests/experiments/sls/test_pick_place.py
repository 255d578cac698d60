"""Quick run of the Panda pick-and-place iSLS experiment (Section 4.4.2)."""

import json

import torch

from anticipatory.experiments.sls.pick_place import PickPlaceTask, quat_log


def test_quat_log_matches_sphere_formula():
    from anticipatory.control.robots.panda import EEFrame, Panda

    model = Panda(ee_frame=EEFrame.GRASP)
    task = PickPlaceTask(model, N=6)
    g = torch.Generator().manual_seed(0)
    q = model.q_neutral + 0.4 * torch.randn(7, generator=g, dtype=torch.float64)
    quat = model.fk(q).quaternion
    c = (task.q0 * quat).sum()
    quat, c = quat * torch.sign(c), c.abs()
    v = quat - c * task.q0
    ref = torch.arccos(c) * v / v.norm()  # Log map of S^3 at q0 in R^4 ([89])
    assert torch.allclose(quat_log(task.q0, task.R0, model.fk(q).rotation), ref, atol=1e-6)
    # rotating about the world z axis is free: the log moves only along v_z, outside the precision
    assert abs(float(task.P_orn.trace()) - 2.0) < 1e-6


def test_sls_pick_place_quick(tmp_path):
    from anticipatory.experiments.sls.pick_place import main

    m = main(["--quick", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "sls_pick_place.json").read_text())
    assert (tmp_path / "sls_pick_place.png").exists()
    assert saved["state_dim"] == 31 and saved["control_dim"] == 7
    assert 0 < saved["peak_rss_gb"] < 4.0 and saved["isls"]["solver"].startswith("structured")
    hist = m["isls"]["cost_history"]
    assert all(b < a for a, b in zip(hist, hist[1:]))
    # the plan grasps at the object and places at the target with z_place = z_grasp
    assert m["nominal_plan"]["grasp_xy_error"] < 1e-3 and m["nominal_plan"]["place_xy_error"] < 1e-3
    assert abs(m["nominal_plan"]["z_place_minus_grasp"]) < 1e-3
    # executed in PyBullet: placing remembers the grasp height (within 2 cm) for every run
    runs = m["initial_configurations"] + m["pushes"] + list(m["replanning"].values())
    for r in runs:
        assert r["memory_error"] < 0.02, r
        assert r["place_xy_error"] < 0.03, r
    # re-planning k is a matrix-vector product: far below the 20 ms of a 50 Hz loop
    assert m["adaptation_time_ms_min"] < 20.0
