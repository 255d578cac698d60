"""Quick run of the two-arm handover experiment (Section 4.4.3)."""

import json

from anticipatory.experiments.sls.handover import main


def test_sls_handover_quick(tmp_path):
    m = main(["--quick", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "sls_handover.json").read_text())
    assert (tmp_path / "sls_handover.png").exists()
    assert saved["state_dim"] == 62 and saved["control_dim"] == 14
    hist = m["isls"]["cost_history"]
    assert all(b < a for a, b in zip(hist, hist[1:]))
    plan = m["nominal_plan"]
    # the (coarse, quick) plan meets the handover coupling and places relative to arm A's grasp
    assert plan["handover_xy_gap"] < 0.01 and abs(plan["handover_z_A_minus_B"] - 0.05) < 0.01
    assert plan["memory_error"] < 0.01
    run = m["behaviours"]["b_not_perturbed"]
    assert run["handover_xy_gap"] < 0.02
    assert m["adaptation_time_ms"] < 20.0 or m["adaptation_time_ms"] < 0.1 * 1e3 * m["isls"]["solve_time_s"]
