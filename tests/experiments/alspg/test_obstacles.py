"""anticipatory.experiments.alspg.obstacles --quick: files written, all three solvers feasible with comparable costs."""

import json

from anticipatory.experiments.alspg import obstacles as exp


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


def test_first_hit_against_closed_form():
    import math

    import pytest

    # cost c_k = c*(1 + 0.5^k), violation v_k = 0.05·0.5^k: the 1 %-and-1e-3 rule first holds at
    # k = max(ceil(log 0.01 / log 0.5), ceil(log(1e-3 / 0.05) / log 0.5)) = max(7, 6) = 7
    c_star = 2.5e-4
    trace = [(0.1 * k, 3 * k, 2 * k, c_star * (1 + 0.5**k), 0.05 * 0.5**k) for k in range(30)]
    rule = exp.FirstHit(c_star, 0.01, 1e-3)
    k_closed = max(math.ceil(math.log(0.01) / math.log(0.5)), math.ceil(math.log(1e-3 / 0.05) / math.log(0.5)))
    assert rule.first(trace) == k_closed == 7
    assert exp.FirstHit(c_star, 0.01, 1e-4).first(trace) == math.ceil(math.log(1e-4 / 0.05) / math.log(0.5))
    assert exp.FirstHit(c_star / 2, 0.01, 1e-3).first(trace) is None  # a better optimum elsewhere: never
    with pytest.raises(ValueError, match="c_ref"):
        exp.FirstHit(float("nan"))


def test_tracker_stops_at_the_first_hit_of_the_untimed_trace():
    (st,) = exp.make_settings(1, 0, T=10)
    full = exp.solve_slsqp(st, tracker=exp.Tracker(st), max_outer=2)
    t = [row[0] for row in full["trace"]]
    assert len(t) > 5 and all(b >= a for a, b in zip(t, t[1:]))
    # a rule met midway through the untimed trace: the stopped solve ends exactly there
    k = len(full["trace"]) // 2
    rule = exp.FirstHit(full["trace"][k][3], 0.0, full["trace"][k][4])
    k_hit = rule.first(full["trace"])
    stopped = exp.solve_slsqp(st, tracker=exp.Tracker(st, {"r": rule}, stop=True), max_outer=2)
    assert stopped["hits"]["r"]["iterate"] == k_hit == len(stopped["trace"]) - 1
    assert stopped["n_f"] == full["trace"][k_hit][1] and stopped["cost"] == full["trace"][k_hit][3]
    # ALSPG through its iterate_callback: one row per inner iteration, counters up to the result's
    a_full = exp.solve_alspg(st, True, tracker=exp.Tracker(st), max_outer=2, max_inner=15)
    assert 2 <= len(a_full["trace"]) <= 30
    assert a_full["trace"][-1][1] <= a_full["n_f"] and a_full["trace"][-1][2] <= a_full["n_j"]
