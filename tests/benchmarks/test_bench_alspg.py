"""benchmarks/bench_alspg.py: Table 3.3's common-rule helpers and JSON writer on synthetic data."""

import importlib.util
import json
import math
from pathlib import Path

import numpy as np

_spec = importlib.util.spec_from_file_location(
    "bench_alspg", Path(__file__).resolve().parents[2] / "benchmarks" / "bench_alspg.py"
)
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


def test_reference_cost_and_subsample():
    trace = [(0, 1, 1, 5.0, 1.0), (1, 2, 2, 3.0, 1e-3), (2, 3, 3, 2.0, 5e-5), (3, 4, 4, 2.5, 0.0)]
    assert bench.reference_cost(trace) == 2.0  # lowest cost with violation <= 1e-4
    assert bench.reference_cost(trace, 1e-2) == 2.0 and bench.reference_cost(trace, 1e-6) == 2.5
    assert math.isnan(bench.reference_cost(trace[:2]))
    long = [(i, i, i, 1.0 / (i + 1), 0.0) for i in range(5000)]
    s = bench.subsample(long, 100)
    assert len(s) <= 100 and s[0] == list(long[0]) and s[-1] == list(long[-1])
    assert all(b[0] > a[0] for a, b in zip(s, s[1:]))


def _hit(t, nf, it=9):
    return {"time_ms": t, "n_f": nf, "n_j": nf - 1, "cost": 1.0, "violation": 0.0, "iterate": it}


def test_summarize_obstacles_ratios_over_reached_settings():
    # 2 settings, 3 repeats; SLSQP misses the common optimum on setting 1
    reps = []
    for scale in (1.0, 2.0, 4.0):
        reps.append({
            "alspg_proj": [{"hits": {"common": _hit(10 * scale, 100), "own": _hit(10 * scale, 100)}},
                           {"hits": {"common": _hit(30 * scale, 300), "own": _hit(30 * scale, 300)}}],
            "slsqp_proj": [{"hits": {"common": _hit(5 * scale, 50), "own": _hit(5 * scale, 50)}},
                           {"hits": {"own": _hit(15 * scale, 70)}}],
            "alspg_woproj": [{"hits": {"common": _hit(40 * scale, 200), "own": _hit(40 * scale, 200)}},
                             {"hits": {"common": _hit(120 * scale, 400), "own": _hit(120 * scale, 400)}}],
        })  # fmt: skip
    out = bench.summarize_obstacles({}, reps, 2)
    c, o = out["common"], out["own"]
    assert c["slsqp_proj"]["reached"] == 1 and c["alspg_proj"]["reached"] == 2
    # common: SLSQP/ALSPG over setting 0 only = 5/10; own: (5 + 15) / (10 + 30) = 0.5; WoProj 160/40 = 4
    assert c["ratio_slsqp"] == {"median": 0.5, "min": 0.5, "max": 0.5}
    np.testing.assert_allclose([o["ratio_slsqp"]["median"], c["ratio_woproj"]["median"]], [0.5, 4.0])
    assert c["alspg_proj"]["time_ms"] == {"median": 40.0, "min": 20.0, "max": 80.0}  # means 20, 40, 80
    assert c["alspg_proj"]["n_f"] == 200.0 and c["alspg_proj"]["iterates"] == 10.0
    assert c["slsqp_proj"]["n_f_per_setting"] == [50, None]


def test_write_json_round_trip(tmp_path):
    p = tmp_path / "sub" / "t.json"
    bench.write_json(p, {"a": np.float64(1.5), "b": [1, 2], "c": float("nan"), "d": np.arange(3)})
    data = json.loads(p.read_text())
    assert data["a"] == 1.5 and data["b"] == [1, 2] and data["d"] == [0, 1, 2]
    assert data["c"] is None or (isinstance(data["c"], float) and math.isnan(data["c"]))
