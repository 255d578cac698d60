"""anticipatory.experiments.alspg.spg_vs_ilqr_horizon --quick: files written, metrics present and sane."""

import json

from anticipatory.experiments.alspg import spg_vs_ilqr_horizon as exp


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
            assert ri["own"]["converged"]
            assert abs(ri["own"]["cost"] - rs["own"]["cost"]) <= 0.05 * ri["own"]["cost"] + 1e-6
            # equal-cost rule: each timed run stops at the same accuracy, within 1 % of the better cost
            for r in (ri, rs):
                assert r["reached_target"] and r["cost"] <= r["target"] * (1 + 1e-12)
                assert r["limit"] <= r["own"]["iterations"]
    assert set(data["time_ratio_ilqr_over_spg"]) == {str(T) for T in data["horizons"]}


def test_iteration_limit():
    assert exp.iteration_limit([5.0, 3.0, 2.5, 2.0], 2.6) == 2
    assert exp.iteration_limit([5.0, 3.0], 1.0) is None
    assert exp.iteration_limit([1.0, 3.0], 1.0) == 0
