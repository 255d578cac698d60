"""Section 7.3 claim statistics against independent references: brute-force sign-flip enumeration,
scipy's exact Wilcoxon (no ties), scipy's binomial test (McNemar), Holm's procedure as written."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy import stats as sps

from anticipatory.experiments.policies import reaching_2d, stats


def _brute_signed_rank_p(d):
    """P(T+ ≥ observed) over all 2^n sign patterns of the tie-averaged ranks of the nonzero d."""
    d = np.asarray(d, dtype=float)
    d = d[d != 0]
    r = sps.rankdata(np.abs(d))
    t = r[d > 0].sum()
    ts = np.array([sum(ri for ri, s in zip(r, signs) if s) for signs in itertools.product([0, 1], repeat=len(d))])
    return float(np.mean(ts >= t - 1e-9))


@pytest.mark.parametrize("seed", range(5))
def test_wilcoxon_exact_with_ties_and_zeros_vs_enumeration(seed):
    rng = np.random.default_rng(seed)
    d = rng.choice([-0.1, 0.0, 0.05, 0.1, 0.15, 0.2], size=10, p=[0.15, 0.2, 0.15, 0.2, 0.15, 0.15])
    r = stats.wilcoxon_greater(d)
    assert r["n"] == 10 and r["n_nonzero"] == int((d != 0).sum())
    assert r["p"] == pytest.approx(_brute_signed_rank_p(d), abs=1e-12)


def test_wilcoxon_no_ties_vs_scipy_exact_and_edge_cases():
    d = np.array([0.3, -0.1, 0.25, 0.7, 0.05, -0.02, 0.4, 0.33, 0.12, 0.9])
    ref = sps.wilcoxon(d, alternative="greater", method="exact")
    assert stats.wilcoxon_greater(d)["p"] == pytest.approx(ref.pvalue, abs=1e-12)
    assert stats.wilcoxon_greater(np.zeros(5))["p"] == 1.0
    assert stats.wilcoxon_greater([0.0, 0.2])["p"] == 0.5 and stats.wilcoxon_greater([-0.2, 0.0])["p"] == 1.0
    assert stats.wilcoxon_greater(np.ones(10))["p"] == pytest.approx(2.0**-10)
    with pytest.raises(ValueError, match="d must"):
        stats.wilcoxon_greater([])
    with pytest.raises(ValueError, match="d must"):
        stats.wilcoxon_greater([1.0, np.nan])


def test_holm_vs_step_down_procedure():
    rng = np.random.default_rng(3)
    for _ in range(50):
        p = rng.uniform(0, 0.2, rng.integers(1, 9))
        adj = stats.holm(p)
        for alpha in (0.01, 0.05, 0.1):
            # Holm as written: reject sorted hypotheses while p_(i) ≤ α/(m − i)
            order = np.argsort(p)
            reject = np.zeros(p.size, dtype=bool)
            for i, j in enumerate(order):
                if p[j] > alpha / (p.size - i):
                    break
                reject[j] = True
            np.testing.assert_array_equal(adj <= alpha, reject)
        assert np.all(adj >= p) and np.all(adj <= 1)
    with pytest.raises(ValueError, match="p must"):
        stats.holm([0.5, 1.5])


def test_paired_over_starts_is_mcnemar_and_intersection_union():
    rng = np.random.default_rng(0)
    a = rng.random(50) < 0.6
    bs = rng.random((3, 50)) < 0.35
    r = stats.paired_over_starts(a, bs, "a > b")
    for k, b in enumerate(bs):
        n10, n01 = int(np.sum(a & ~b)), int(np.sum(~a & b))
        ref = sps.binomtest(n10, n10 + n01, 0.5, alternative="greater").pvalue
        assert r["p_per_run"][k] == pytest.approx(ref, rel=1e-10)
        assert (r["n10"][k], r["n01"][k]) == (n10, n01)
    assert r["p"] == max(r["p_per_run"])
    assert r["a_rate"] == pytest.approx(a.mean()) and r["b_rate"] == pytest.approx(bs.mean())
    with pytest.raises(ValueError, match="bs must"):
        stats.paired_over_starts(a, bs[:, :10], "x")


def test_paired_over_seeds_effects_and_finish_claims():
    a, b = np.array([0.7, 0.8, 0.6, 0.9, 0.75]), np.array([0.5, 0.8, 0.65, 0.6, 0.7])
    c = stats.paired_over_seeds(a, b, "a > b")
    d = a - b
    assert c["p"] == pytest.approx(_brute_signed_rank_p(d))
    assert c["mean_diff"] == pytest.approx(d.mean()) and (c["n_greater"], c["n_less"]) == (3, 1)
    lo, hi = c["ci95_mean_diff"]
    assert lo <= d.mean() <= hi
    r = sps.rankdata(np.abs(d[d != 0]))
    nz = d[d != 0]
    assert c["rank_biserial"] == pytest.approx((r[nz > 0].sum() - r[nz < 0].sum()) / r.sum())
    claims = stats.finish_claims({"x": dict(c), "y": {**c, "p": 0.001}})
    assert claims["y"]["p_holm"] == pytest.approx(0.002) and claims["y"]["holds"]
    assert claims["x"]["p_holm"] == pytest.approx(stats.holm([c["p"], 0.001])[0])
    with pytest.raises(ValueError, match="paired"):
        stats.paired_over_seeds(a, b[:3], "x")


def test_reaching_seed_claims_on_a_fixture():
    """seed_claims pairs the active run with the mean of its random runs, per seed."""
    rng = np.random.default_rng(1)
    cps = [0, 2, 4]
    seeds_out = []
    for s in range(6):
        act = {k: list(rng.uniform(0, 1, 5)) for k in ("success_bgmm", "success_poe", "unstable_bgmm",
                                                       "unstable_poe", "entropy_q", "entropy_px")}
        rnd = {k: rng.uniform(0, 1, (3, len(cps))).tolist() for k in ("success_bgmm", "success_poe")}
        seeds_out.append({"seed": s, "active": act, "random": rnd})
    cl = reaching_2d.seed_claims(seeds_out, cps)
    a = [o["active"]["success_poe"][4] for o in seeds_out]
    b = [np.mean(np.asarray(o["random"]["success_poe"])[:, -1]) for o in seeds_out]
    assert cl["poe_active_over_random_final"]["p"] == pytest.approx(_brute_signed_rank_p(np.subtract(a, b)))
    a = [o["active"]["entropy_q"][0] for o in seeds_out]
    b = [np.mean(o["active"]["entropy_q"][1:5]) for o in seeds_out]
    assert cl["entropy_q_falls_first_iters"]["p"] == pytest.approx(_brute_signed_rank_p(np.subtract(a, b)))
    np.testing.assert_allclose([c["p_holm"] for c in cl.values()], stats.holm([c["p"] for c in cl.values()]))
