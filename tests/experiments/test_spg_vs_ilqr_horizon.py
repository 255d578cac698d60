"""experiments.spg_vs_ilqr_horizon --quick: files written, metrics present and sane."""

import json

from experiments import spg_vs_ilqr_horizon as exp


def test_quick_run(tmp_path):
    res = exp.main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / f"{exp.NAME}.json").exists() and (tmp_path / f"{exp.NAME}.png").exists()
    data = json.loads((tmp_path / f"{exp.NAME}.json").read_text())
    for solver in ("ilqr", "spg"):
        for T in data["horizons"]:
            s = data["summary"][solver][str(T)]
            assert s["time_s"]["mean"] > 0 and s["n_j"]["mean"] >= 1
    # Both solvers minimise the same objective from the same start: their optima agree.
    for T in data["horizons"]:
        for ri, rs in zip(res["runs"]["ilqr"][str(T)], res["runs"]["spg"][str(T)]):
            assert ri["converged"]
            assert abs(ri["cost"] - rs["cost"]) <= 0.05 * ri["cost"] + 1e-6
    assert set(data["time_ratio_ilqr_over_spg"]) == {str(T) for T in data["horizons"]}
