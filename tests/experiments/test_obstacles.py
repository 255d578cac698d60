"""experiments.obstacles --quick: files written, all three solvers feasible with comparable costs."""

import json

from experiments import obstacles as exp


def test_quick_run(tmp_path):
    res = exp.main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / f"{exp.NAME}.json").exists() and (tmp_path / f"{exp.NAME}.png").exists()
    data = json.loads((tmp_path / f"{exp.NAME}.json").read_text())
    assert set(data["summary"]) == set(exp.SOLVERS)
    for name in exp.SOLVERS:
        s = data["summary"][name]
        assert s["time_ms"]["mean"] > 0 and s["n_f"]["mean"] >= 1 and s["n_j"]["mean"] >= 1
        assert s["violation"]["mean"] <= 5e-3  # penetration into the rectangles, metres
    # every solver minimises the same problem: final costs agree within 10 %
    for runs in zip(*(res["runs"][name] for name in exp.SOLVERS)):
        costs = [r["cost"] for r in runs]
        assert max(costs) <= 1.1 * min(costs) + 1e-6
    assert data["time_ratios"]["slsqp_over_alspg_proj"] > 0
