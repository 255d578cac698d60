"""Quick run of experiments/nullspace/agents.py (Figs. 5.4, 5.5)."""

import json

from anticipatory.experiments.nullspace.agents import main


def test_nullspace_agents_quick(tmp_path):
    m = main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "nullspace_agents.png").stat().st_size > 0
    saved = json.loads((tmp_path / "nullspace_agents.json").read_text())
    assert set(saved) >= {"fig5_4", "fig5_5", "quick", "runtime_s"}
    a = m["fig5_4"]
    assert a["n_pushes"] > 0
    assert a["nominal"]["meeting_distance"] < 1e-3
    assert a["perturbed"]["meeting_distance"] < 0.05 < a["primary_controller_perturbed"]["meeting_distance"]
    assert a["meeting_point_shift"] > 0.1  # the meeting position moves instead of the meeting failing
    for key in ("goal_error_a", "goal_error_b"):
        assert a["perturbed"][key] < 1e-2
    bi = a["bilevel_ilqr_kkt_l1"]  # the bilevel iLQR (KKT merit) on the same LQ hierarchy
    assert bi["converged"] and bi["iterations"] <= 3
    assert bi["meeting_distance"] < 1e-6 and bi["goal_error_a"] < 1e-6 and bi["goal_error_b"] < 1e-6
    # the independent nullspace SLS (finite primary precision) reaches the same paths
    assert bi["max_abs_position_difference_to_nullspace_sls_nominal"] < 1e-3
    e = a["expected_primary_cost"]
    assert abs(e["nullspace"] - e["primary"]) < 1e-8 * (1 + e["primary"])
    b = m["fig5_5"]
    lqt = b["lqt"]
    assert lqt["primary_cost_change"] < 1e-8
    assert lqt["pick_error"] < 1e-2 and lqt["place_error"] < 1e-2
    assert lqt["with_secondary"]["mean_abs_error_middle_half_deg"] < 1.0
    assert lqt["without_secondary"]["mean_abs_error_middle_half_deg"] > 10.0
    # held only where it does not conflict with the pick and place states
    assert lqt["with_secondary"]["error_first_hold_step_deg"] > 5.0
    il = b["bilevel_ilqr"]
    # With the SQP option the KKT merit converges within --quick's 30 iterations (the Gauss-Newton
    # step of (5.25) as printed does not; it needs ~150 on the full problem).
    assert il["kkt_l1"]["converged"] and not il["kkt_l1_gauss_newton"]["converged"]
    assert il["kkt_l1"]["iterations"] < il["kkt_l1_gauss_newton"]["iterations"]
    for merit, tol in (("kkt_l1", 1e-3), ("penalty", 2e-2)):  # 30 iterations in --quick
        assert il[merit]["pick_error"] < tol and il[merit]["place_error"] < tol
        mid = il[merit]["with_secondary"]["mean_abs_error_middle_half_deg"]
        assert mid < 0.2 * il["without_secondary"]["mean_abs_error_middle_half_deg"]
