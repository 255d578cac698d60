"""The pouring study (Section 7.4.2) in --quick mode, and its aggregation against numpy."""

import json

import numpy as np

from anticipatory.experiments.pouring.active import aggregate, claims, main


def test_quick_1d(tmp_path):
    m = main(["--dims", "1", "--quick", "--out", str(tmp_path)])
    saved = json.loads((tmp_path / "pouring_active_1d.json").read_text())
    assert (tmp_path / "pouring_active_1d.png").stat().st_size > 0
    assert saved["dims"] == 1 and saved["quick"] is True
    assert set(saved["entropy"]) == {"ours", "random", "gp", "conkey19"}
    for st, c in saved["cost"].items():
        assert c["n"] == [0, 1, 2], st
        assert all(0 <= v <= 30 for v in c["mean"])  # |in mug - desired| of a 30-sphere pitcher
    for e in saved["entropy"].values():
        assert e["n"] == [0, 1, 2] and all(np.isfinite(e["mean"]))
    # The same initial demonstrations for every strategy.
    firsts = {tuple(map(tuple, q[:2])) for q in saved["queries"].values()}
    assert len(firsts) == 1
    assert m["job_wall_s_mean"] > 0
    # The physics study records the physics-free proxy too (database reference).
    assert set(saved["traj_error"]) == set(saved["entropy"])
    assert saved["claims"]["cost_ours_below_random_at_5"]["holds"] is None  # 5 requests not run


def test_quick_proxy_and_collect(tmp_path):
    """The physics-free study writes its own files; --collect re-aggregates the checkpointed runs."""
    ck = tmp_path / "ck"
    a = main(["--dims", "1", "--proxy", "--quick", "--out", str(tmp_path), "--checkpoint", str(ck),
              "--strategies", "ours", "random"])
    assert (tmp_path / "pouring_active_1d_proxy.png").exists()
    assert a["cost"]["ours"]["n"] == [0, 1, 2, 3]
    b = main(["--dims", "1", "--proxy", "--quick", "--out", str(tmp_path / "c"), "--checkpoint", str(ck),
              "--strategies", "ours", "random", "--collect"])
    assert b["cost"] == a["cost"] and b["runs_complete"] == 4
    # the raw per-repetition data: every run's per-context costs reproduce the aggregated curve
    raw = json.loads((tmp_path / "pouring_active_1d_proxy_raw.json").read_text())
    assert raw["readout"] == "mode" and raw["n_reps_complete"] == 2 and raw["cost_unit"] == "deg"
    assert len(raw["test_contexts"]) == 3
    for st in ("ours", "random"):
        runs = raw["runs"][st]
        assert len(runs) == 2 and all(r["complete"] and r["n"] == [0, 1, 2, 3] for r in runs.values())
        per_n = np.array([[np.mean(c) for c in r["costs"]] for r in runs.values()])  # (reps, n)
        np.testing.assert_allclose(per_n.mean(0), a["cost"][st]["mean"], rtol=1e-12)
        assert all(len(r["contexts"]) == 5 and len(r["queries"]) == 3 for r in runs.values())
    firsts = {tuple(map(tuple, r["contexts"][:2])) for st in raw["runs"] for r in [raw["runs"][st]["0" if "0" in
              raw["runs"][st] else sorted(raw["runs"][st])[0]]]}
    assert len(firsts) == 1  # the strategies of a repetition share its initial demonstrations
    # the report reads the raw file alone
    from anticipatory.experiments.pouring.report import claim_rows

    rows = claim_rows(tmp_path)
    assert rows and all(r["n_pairs"] == 2 for r in rows)


def test_aggregate_and_claims():
    hist = lambda vals: [{"n_requested": i, "cost": v, "mean_entropy": -v} for i, v in enumerate(vals)]  # noqa: E731
    res = [
        {"strategy": "ours", "history": hist([5.0] + [1.0] * 20)},
        {"strategy": "ours", "history": hist([7.0] + [3.0] * 20)},
        {"strategy": "random", "history": hist([6.0] + [4.0] * 20)},
        {"strategy": "gp", "history": hist([6.0] + [9.0] * 20)},
    ]
    cost = aggregate(res, "cost")
    assert cost["ours"]["n"] == list(range(21))
    np.testing.assert_allclose(cost["ours"]["mean"][:2], [6.0, 2.0])
    np.testing.assert_allclose(cost["ours"]["std"][:2], [np.std([5, 7]), np.std([1, 3])])
    ent = aggregate(res, "mean_entropy")
    c = claims(2, ent, cost)
    assert c["cost_ours5_below_random10"]["holds"] is True and c["cost_ours10_below_random20"]["holds"] is True
    assert c["cost_ours5_below_random10"]["a_mean"] == 2.0 and c["cost_ours5_below_random10"]["b_mean"] == 4.0
    assert c["cost_bgmm_ours_below_gp_mean"]["holds"] is True
    assert c["entropy_ours_below_random_at_5"]["holds"] is False  # -2 vs -4


def test_stopping_analysis():
    from anticipatory.experiments.pouring.active import stopping_analysis

    hist = [{"n_requested": i, "cost": c, "epistemic_ratio_max": r}
            for i, (c, r) in enumerate([(10, 2.0), (6, 1.0), (4, 0.4), (4.1, 0.3), (3.9, 0.2)])]
    out = stopping_analysis([{"strategy": "ours", "seed": 0, "history": hist}], "cost", threshold=0.5)
    assert out["runs"] == [{"seed": 0, "fires_at": 2, "plateau_at": 2}]


def test_aggregate_leaves_out_strategies_without_the_quantity():
    """No curve (not an empty one) for a key no history has, e.g. the trajectory error in 3D."""
    from anticipatory.experiments.pouring.active import aggregate, claims

    results = [{"strategy": "ours", "history": [{"n_requested": 0, "cost": 3.0}, {"n_requested": 5, "cost": 2.0}]}]
    assert aggregate(results, "traj_error") == {}
    cost = aggregate(results, "cost")
    assert cost["ours"]["n"] == [0, 5] and cost["ours"]["mean"] == [3.0, 2.0]
    assert claims(3, {}, aggregate(results, "traj_error"))["entropy_ours_below_random_at_5"]["holds"] is None
