"""Paired tests of the Section 7.3 claims: exact Wilcoxon signed-rank over seeds, exact McNemar over
test starts (:func:`~anticipatory.experiments.pushing.evaluation.paired_success_test`), Holm's
correction over a study's claims, and the effect sizes reported with them.

Every claim is one-sided ("a is larger than b"), tested on paired raw data (the same seed, or the
same test start, for both arms), and marked ✓ only when its Holm-adjusted p is below α = 0.05.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy import stats

from anticipatory.experiments.pushing.evaluation import paired_success_test
from anticipatory.experiments.stats import holm, rank_biserial

__all__ = ["ALPHA", "wilcoxon_greater", "paired_over_seeds", "paired_over_starts", "finish_claims",
           "claims_markdown", "paired_success_test"]

#: Family-wise level of every claims table.
ALPHA = 0.05




def wilcoxon_greater(d: Sequence[float]) -> dict:
    """Exact one-sided Wilcoxon signed-rank test that the paired differences ``d (n,)`` tend to be
    positive.

    scipy's :func:`scipy.stats.wilcoxon` with ``zero_method="wilcox"`` (zero differences dropped)
    and, for the n' ≤ 16 nonzero differences of these studies, its exact permutation null
    (``PermutationMethod``: all 2^n' sign patterns of the tie-averaged ranks, so ties — frequent
    with success rates — are handled exactly); beyond 16 the normal approximation.

    Returns ``{"n": n, "n_nonzero": n', "T_plus": …, "p": …}``; p = 1 when every difference is 0.
    """
    d = np.asarray(d, dtype=np.float64).reshape(-1)
    if d.size == 0 or not np.all(np.isfinite(d)):
        raise ValueError(f"d must be a non-empty finite array, got {d}")
    nz = d[d != 0]
    out = {"n": int(d.size), "n_nonzero": int(nz.size)}
    if nz.size == 0:
        return {**out, "T_plus": float("nan"), "p": 1.0}
    if nz.size == 1:  # the two sign patterns of one rank (scipy's permutation null needs two or more)
        return {**out, "T_plus": float(nz[0] > 0), "p": 0.5 if nz[0] > 0 else 1.0}
    method = stats.PermutationMethod(n_resamples=2**16) if nz.size <= 16 else "approx"
    r = stats.wilcoxon(nz, zero_method="wilcox", alternative="greater", method=method)
    return {**out, "T_plus": float(r.statistic), "p": float(r.pvalue)}




def _bootstrap_mean_ci(d: np.ndarray, n_boot: int = 10000, seed: int = 0) -> list[float]:
    """95 % percentile-bootstrap interval of the mean of ``d`` (units resampled with replacement)."""
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, (n_boot, d.size))].mean(1)
    return [float(v) for v in np.quantile(means, [0.025, 0.975])]


def paired_over_seeds(a: Sequence[float], b: Sequence[float], description: str) -> dict:
    """The claim "a > b" over seeds, ``a, b (n_seeds,)`` paired by seed: exact one-sided Wilcoxon
    signed-rank on ``d = a − b``, with the effect sizes (mean and median of d, its 95 % bootstrap
    interval, the rank-biserial correlation, the number of seeds with d > 0 / < 0)."""
    a = np.asarray(a, dtype=np.float64).reshape(-1)
    b = np.asarray(b, dtype=np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"a and b must be paired per seed, got shapes {a.shape} and {b.shape}")
    d = a - b
    w = wilcoxon_greater(d)
    return {"claim": description, "test": "exact one-sided Wilcoxon signed-rank over seeds", **w,
            "a_mean": float(a.mean()), "a_std": float(a.std()), "b_mean": float(b.mean()), "b_std": float(b.std()),
            "mean_diff": float(d.mean()), "median_diff": float(np.median(d)), "ci95_mean_diff": _bootstrap_mean_ci(d),
            "rank_biserial": rank_biserial(d), "n_greater": int((d > 0).sum()), "n_less": int((d < 0).sum())}


def paired_over_starts(a: Sequence[bool], bs: Sequence[Sequence[bool]], description: str) -> dict:
    """The claim "arm a succeeds from more test starts than arm b" with ``a (n_starts,)`` and one or
    more runs of arm b, ``bs (R, n_starts)``, on the same starts.

    Exact one-sided McNemar of a against each run of b; with R > 1 runs the claim's p is the largest
    of them (an intersection–union test: "a beats every run of b" is rejected at level α only if
    each test rejects, which is a level-α test without correction). Effect sizes: the success rates,
    their difference (b averaged over its runs) and the discordant counts per run.
    """
    a = np.asarray(a, dtype=bool).reshape(-1)
    bs = np.asarray(bs, dtype=bool)
    if bs.ndim == 1:
        bs = bs[None]
    if bs.ndim != 2 or bs.shape[1] != a.size or bs.shape[0] == 0:
        raise ValueError(f"bs must be (runs, {a.size}) success flags on a's starts, got shape {bs.shape}")
    tests = [paired_success_test(a.tolist(), b.tolist()) for b in bs]
    return {"claim": description, "test": "exact one-sided McNemar over test starts"
            + (f", largest p of {len(bs)} runs (intersection-union)" if len(bs) > 1 else ""),
            "n": int(a.size), "runs": int(len(bs)), "p": float(max(t["p"] for t in tests)),
            "p_per_run": [t["p"] for t in tests], "n10": [t["n10"] for t in tests], "n01": [t["n01"] for t in tests],
            "a_rate": float(a.mean()), "b_rate": float(bs.mean()), "b_rate_per_run": bs.mean(1).tolist(),
            "rate_diff": float(a.mean() - bs.mean())}


def finish_claims(claims: dict[str, dict], alpha: float = ALPHA) -> dict[str, dict]:
    """Add ``p_holm`` (Holm over every claim of the dict) and ``holds`` (p_holm < α) to each claim."""
    if not claims:
        return claims
    names = list(claims)
    adj = holm([claims[k]["p"] for k in names])
    for k, pa in zip(names, adj):
        claims[k]["p_holm"] = float(pa)
        claims[k]["holds"] = bool(pa < alpha)
    return claims


def claims_markdown(title: str, claims: dict[str, dict], note: str = "") -> str:
    """A paragraph (``title: note``) and a Markdown table of ``claims`` (as :func:`finish_claims` leaves
    them), without a heading: the docs pages include it unchanged."""
    lines = [f"{title}: {note}" if note else f"{title}.", "",
             "| claim | a | b | effect | test | p | p (Holm) | holds |", "|---|---|---|---|---|---|---|---|"]
    for c in claims.values():
        if "a_mean" in c:
            a, b = f"{c['a_mean']:.3f} ± {c['a_std']:.3f}", f"{c['b_mean']:.3f} ± {c['b_std']:.3f}"
            lo, hi = c["ci95_mean_diff"]
            eff = (f"mean d = {c['mean_diff']:+.3f} [{lo:+.3f}, {hi:+.3f}], r = {c['rank_biserial']:+.2f}, "
                   f"{c['n_greater']}/{c['n']} seeds up, {c['n_less']} down")
        else:
            a, b = f"{c['a_rate']:.2f}", f"{c['b_rate']:.2f}"
            eff = (f"Δ = {c['rate_diff']:+.2f}; discordant a-only/b-only per run: "
                   + ", ".join(f"{x}/{y}" for x, y in zip(c["n10"], c["n01"])))
        lines.append(f"| {c['claim']} | {a} | {b} | {eff} | {c['test']} | {c['p']:.3g} | {c['p_holm']:.3g} | "
                     f"{'✓' if c['holds'] else '✗'} |")
    return "\n".join(lines) + "\n"
