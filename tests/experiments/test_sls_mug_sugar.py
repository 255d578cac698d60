"""Quick run of the mug-and-sugar eSLS experiment (Section 4.4.1)."""

import json

from experiments.sls_mug_sugar import main


def test_sls_mug_sugar_quick(tmp_path):
    m = main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "sls_mug_sugar.json").exists() and (tmp_path / "sls_mug_sugar.png").exists()
    saved = json.loads((tmp_path / "sls_mug_sugar.json").read_text())
    assert saved["n_init"] == 3
    # eSLS is the joint optimum of the full cost: never worse than either MPC-LQT variant
    assert m["esls_better_fraction"] == 1.0 and m["esls_better_than_viapoints_fraction"] == 1.0
    assert m["cost_ratio_mpc_over_esls"] > 1.2
    # memory: the drop follows the (pushed) mug with the memory terms, not without them
    for rec in m["memory_under_push"]:
        assert rec["drop_error_memory"] < 0.01 < rec["drop_error_no_memory"]
    assert m["memory_gain_K_t_20_absmax"] > 1.0
