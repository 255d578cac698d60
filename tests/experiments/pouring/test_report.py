"""The pouring claims report: its statistics against scipy and hand-written references, and the
committed claims table against what the report computes from the committed raw data."""

import itertools
import json
from pathlib import Path

import numpy as np
import pytest
import scipy.stats as ss

from anticipatory.experiments.pouring import report as rp

RESULTS = Path(__file__).resolve().parents[3] / "docs" / "results"


def _brute_force_p(d):
    """P(T+ <= observed) by enumerating every sign pattern of the (average) ranks of the nonzero d."""
    d = np.asarray(d, float)
    d = d[d != 0]
    r = ss.rankdata(np.abs(d))
    t = r[d > 0].sum()
    hits = sum(1 for signs in itertools.product((0, 1), repeat=d.size) if (r * np.array(signs)).sum() <= t + 1e-9)
    return hits / 2**d.size


@pytest.mark.parametrize("seed", range(6))
def test_wilcoxon_exact_matches_scipy_without_ties(seed):
    rng = np.random.default_rng(seed)
    n = int(rng.integers(5, 21))
    d = rng.normal(-0.4, 1.0, n)
    t, p = rp.wilcoxon_less(d)
    ref = ss.wilcoxon(d, alternative="less", method="exact")
    assert p == pytest.approx(ref.pvalue, rel=1e-10)
    assert t == pytest.approx(ss.rankdata(np.abs(d))[d > 0].sum())


def test_wilcoxon_with_ties_and_zeros_matches_enumeration_and_scipy_permutation():
    # integer-valued costs averaged over a few contexts: ties and zero differences are the rule
    d = np.array([-1.2, -0.4, 0.0, -0.4, 0.8, -2.0, -1.2, 0.0, -0.4, 1.2, -2.0, -0.8])
    t, p = rp.wilcoxon_less(d)
    assert p == pytest.approx(_brute_force_p(d), rel=1e-12)
    nz = d[d != 0]
    ref = ss.wilcoxon(nz, alternative="less", method=ss.PermutationMethod(n_resamples=np.inf))
    assert p == pytest.approx(ref.pvalue, rel=1e-10)
    assert rp.wilcoxon_less(np.zeros(5)) == (pytest.approx(float("nan"), nan_ok=True), 1.0)
    with pytest.raises(ValueError, match="finite"):
        rp.wilcoxon_less(np.array([1.0, np.nan]))


def _holm_reference(p):
    """Holm (1979) from its definition: reject H_(1..k) while p_(i) <= alpha/(m - i + 1); the
    adjusted p of H_(i) is the smallest alpha at which it is rejected."""
    p = list(p)
    m = len(p)
    out = []
    for j in range(m):
        # smallest alpha such that every hypothesis with p <= p_j (in sorted order up to j) is rejected
        order = sorted(range(m), key=lambda i: (p[i], i))
        pos = order.index(j)
        out.append(min(1.0, max((m - i) * p[order[i]] for i in range(pos + 1))))
    return np.array(out)


@pytest.mark.parametrize("seed", range(5))
def test_holm_matches_definition(seed):
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 0.2, int(rng.integers(1, 15)))
    np.testing.assert_allclose(rp.holm(p), _holm_reference(p), rtol=1e-12)
    # the step-down procedure itself: at every alpha, adjusted p <= alpha is exactly the set it rejects
    adj = rp.holm(p)
    for alpha in (0.01, 0.05, 0.1, 0.2):
        rejected, order = set(), np.argsort(p, kind="mergesort")
        for i, j in enumerate(order):
            if p[j] > alpha / (len(p) - i):
                break
            rejected.add(int(j))
        assert {int(j) for j in np.flatnonzero(adj <= alpha)} == rejected
    # monotone in the sorted order, never below the raw p
    assert np.all(adj >= p - 1e-15)
    o = np.argsort(p)
    assert np.all(np.diff(adj[o]) >= -1e-15)


def test_rank_biserial_and_bootstrap():
    d = np.array([-3.0, -2.0, -1.0, 0.5, -4.0])
    r = ss.rankdata(np.abs(d))
    tp, tm = r[d > 0].sum(), r[d < 0].sum()
    assert rp.rank_biserial(d) == pytest.approx((tp - tm) / (tp + tm))
    assert rp.rank_biserial(-np.arange(1.0, 6)) == -1.0
    lo, hi = rp.bootstrap_median_ci(d, seed=3)
    assert lo <= np.median(d) <= hi
    # the interval of scipy's percentile bootstrap of the median (same resamples are not drawn:
    # compare loosely, both are ~ +-0.5 around the same endpoints for this sample)
    ref = ss.bootstrap((d,), np.median, n_resamples=10000, method="percentile", rng=np.random.default_rng(0))
    assert abs(lo - ref.confidence_interval.low) <= 1.0 and abs(hi - ref.confidence_interval.high) <= 1.0


def _fixture_raw(tmp_path):
    """A small raw study: ours better than random by 2 in every one of 8 repetitions, GP equal."""
    rng = np.random.default_rng(0)
    runs = {}
    base = rng.normal(20, 2, 8)
    for st, shift in (("ours", -2.0), ("random", 0.0), ("gp", 0.0), ("conkey19", 0.0)):
        runs[st] = {}
        for i, b in enumerate(base):
            ns = [0, 5, 10, 20]
            costs = [[float(b + (0 if n == 0 else shift) + rng.normal(0, 0.1))] for n in ns]
            runs[st][str(100 + i)] = {"n": ns, "mean_entropy": [float(10 - n + (shift if st == "ours" else 0))
                                                                 for n in ns],
                                      "traj_error": [None] * 4, "epistemic_ratio_max": [None] * 4, "costs": costs,
                                      "queries": [None] * 3, "scores": [None] * 3, "contexts": [], "complete": True}
    raw = {"dims": 1, "proxy": False, "setup": "standardized", "readout": "mode", "iterations": 20, "label": "1D test",
           "cost_unit": "spheres", "test_contexts": [[0.5]], "n_reps_complete": 8, "runs": runs}
    (tmp_path / "pouring_active_1d_raw.json").write_text(json.dumps(raw))
    return raw


def test_claim_rows_on_fixture(tmp_path):
    raw = _fixture_raw(tmp_path)
    rows = rp.claim_rows(tmp_path)
    by = {(r["statement"], r["a"], r["b"]): r for r in rows}
    r = by[("ours beats random at 5 requests", "ours@5", "random@5")]
    a = np.array([np.mean(raw["runs"]["ours"][s]["costs"][1]) for s in sorted(raw["runs"]["ours"])])
    b = np.array([np.mean(raw["runs"]["random"][s]["costs"][1]) for s in sorted(raw["runs"]["random"])])
    assert r["n_pairs"] == 8
    assert r["p"] == pytest.approx(ss.wilcoxon(a - b, alternative="less", method="exact").pvalue)
    assert r["p"] == pytest.approx(1 / 256)
    assert r["median_diff"] == pytest.approx(np.median(a - b))
    assert r["rank_biserial"] == -1.0
    claims = [x for x in rows if x["kind"] == "claim"]
    np.testing.assert_allclose([x["p_holm"] for x in claims], rp.holm([x["p"] for x in claims]))
    assert r["holds"] is (r["p_holm"] < 0.05)
    assert all(x["holds"] is (x["p"] >= 0.05) for x in rows if x["kind"] == "guard")
    # guards: no rise of ours' cost, not worse than GP -> hold (tests of the opposite direction)
    g = by[("ours not worse than gp at 5 requests", "gp@5", "ours@5")]
    assert g["kind"] == "guard" and g["holds"] is True
    # the teacher's floor: one-sample signed-rank test of ours@20 - 1.15 * floor
    raw["teacher_cost"] = 18.0
    (tmp_path / "pouring_active_1d_raw.json").write_text(json.dumps(raw))
    rows = rp.claim_rows(tmp_path)
    t = next(x for x in rows if x["statement"].startswith("ours within 15 %"))
    a20 = np.array([np.mean(raw["runs"]["ours"][s]["costs"][3]) for s in sorted(raw["runs"]["ours"])])
    assert t["p"] == pytest.approx(ss.wilcoxon(a20 - 1.15 * 18.0, alternative="less", method="exact").pvalue)
    text = rp.render(rows)
    assert text.count("\n| 1D test |") == len(rows)


def test_committed_claims_table_is_the_report_output():
    """docs/results/pouring_claims.md is exactly what the report computes from the committed raw data."""
    if not list(RESULTS.glob("pouring_active_*_raw.json")):
        pytest.skip("no raw study committed")
    expected, _ = rp.report_text(RESULTS)
    assert (RESULTS / "pouring_claims.md").read_text() == expected, (
        "regenerate with `python -m anticipatory.experiments.pouring.report --results docs/results`")
