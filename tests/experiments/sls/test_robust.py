"""Quick run of the robust SLS experiment (Section 8.2, Fig. 8.1)."""

import json

from anticipatory.experiments.sls.robust import main


def test_robust_sls_quick(tmp_path):
    m = main(["--quick", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "robust_sls.json").read_text())
    assert (tmp_path / "robust_sls.png").exists()
    assert saved["n_init"] == 200
    assert m["admm_converged"] == {"lqt": True, "sls": True}
    # the nominal LQT plan sits on the bound, the robust rows satisfy (8.4)-(8.5)
    assert abs(m["lqt_nominal_u_max"] - 3.0) < 1e-3
    assert m["sls_rows_robust_bound_max"] <= 3.0 + 1e-6
    # satisfaction: about one half without, about eta with the chance constraints
    assert 0.35 < m["satisfaction_lqt_admm"] < 0.65
    assert 0.7 < m["satisfaction_sls_admm"] < 0.9
    assert m["satisfaction_sls_admm"] > m["satisfaction_lqt_admm"] + 0.15
    assert m["final_error_sls_admm_mean"] < 1e-3
