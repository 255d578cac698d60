"""Quick run of experiments/nullspace/viapoints.py (Figs. 5.2, 5.3, 5.6)."""

import json

from anticipatory.experiments.nullspace.viapoints import main


def test_nullspace_viapoints_quick(tmp_path):
    m = main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "nullspace_viapoints.png").stat().st_size > 0
    saved = json.loads((tmp_path / "nullspace_viapoints.json").read_text())
    assert set(saved) >= {"fig5_2", "fig5_3", "fig5_6", "quick", "runtime_s"}
    f52 = m["fig5_2"]
    for case in ("a", "b", "c"):
        c = f52["cases"][case]
        assert c["primary_cost_change"] < 1e-8  # Definition 1
        assert c["dist_pt_to_line"] < 1e-3 and c["goal_error"] < 1e-3
        assert c["dist_pt_to_projection"] < 1e-3  # p_t at the projection of V2 onto the line
    assert f52["cases"]["b"]["dist_pt1_to_V3"] < 1e-2 < f52["cases"]["a"]["dist_pt1_to_V3"]
    assert f52["max_traj_change_c_vs_b"] < 1e-4 < f52["max_traj_change_b_vs_a"]  # V4 is ignored
    f53 = m["fig5_3"]
    assert abs(f53["nullspace"]["primary_cost"] - f53["primary_only"]["primary_cost"]) < 1e-8
    for d, w in f53["weighted"].items():  # no δ gets both the goal of the nullspace and its viapoint
        assert w["goal_error"] > f53["nullspace"]["goal_error"]
        if float(d) < 1.0:
            assert w["via_error"] > f53["nullspace"]["via_error"]
    s = m["fig5_6"]["summary"]
    assert s["nullspace"]["dist_purple30"]["max"] < 0.1 < s["primary"]["dist_purple30"]["mean"]
    assert s["nullspace"]["dist_purple70"]["mean"] > 1.0  # ignored: t = 70 belongs to the primary task
    for key in ("dist_green40", "dist_green70", "goal_error", "dist_p20_p50"):
        assert abs(s["nullspace"][key]["mean"] - s["primary"][key]["mean"]) < 1e-6
        assert s["nullspace"][key]["max"] < 0.1
    assert m["fig5_6"]["adaptation"]["max_abs_diff_k"] < 1e-6
    e = m["fig5_6"]["expected_primary_cost"]
    assert abs(e["nullspace"] - e["primary"]) < 1e-8 * (1 + e["primary"])
