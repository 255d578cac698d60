"""Claims of the pouring studies (Section 7.4.2) computed from their raw per-repetition data.

``python -m anticipatory.experiments.pouring.report [--results DIR] [--out FILE.md]`` reads every
``pouring_active_*_raw.json`` in ``DIR`` (written by :mod:`anticipatory.experiments.pouring.active`,
schema in :func:`anticipatory.experiments.pouring.active.raw_data`) and nothing else, and writes

* ``FILE.md`` (default ``DIR/pouring_claims.md``): one Markdown table of the thesis's statements
  (and of the targets of issue 23), one row per comparison;
* ``FILE.json`` next to it: the same rows with every number.

Every comparison "a < b" is paired across repetitions (all strategies of one repetition share its
seed and initial demonstrations): ``d_r = a_r − b_r`` per repetition seed present in both, the
one-sided Wilcoxon signed-rank test of "the median of d is below 0" (exact, zeros dropped, ties by
average ranks, :func:`wilcoxon_less`), Holm-corrected over every test of the table
(:func:`holm`); effect sizes are the median paired difference with a 95 % percentile-bootstrap
interval (:func:`bootstrap_median_ci`, seeded) and the matched-pairs rank-biserial correlation
(−1: every repetition favours a). ✓ only when the Holm-adjusted p is below α = 0.05.

Two kinds of rows: ``claim`` rows (the thesis's "a beats b": ✓ when significant after Holm's
correction over every claim row of the table) and ``guard`` rows ("no significant rise / not
significantly worse": the one-sided test of the opposite direction; the row holds (✓) when that test
is *not* significant at α = 0.05 *uncorrected*, the stricter reading — absence of evidence, stated
as such).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from anticipatory.experiments.stats import holm, rank_biserial

__all__ = ["signed_rank_ranks", "wilcoxon_less", "bootstrap_median_ci", "paired",
           "study_comparisons", "claim_rows", "cost_plateau", "stopping_calibration", "stopping_rows", "render",
           "report_text", "main", "ALPHA"]

ALPHA = 0.05
_COUNTS = (0, 5, 10, 15, 20)
_ORDER = ("1d", "2d", "3d", "1d_proxy", "2d_proxy", "1d_thesis", "2d_thesis", "1d_proxy_thesis", "2d_proxy_thesis")


# ----------------------------------------------------------------------------------- statistics
def signed_rank_ranks(d: np.ndarray) -> np.ndarray:
    """Average ranks (1-based) of ``|d|`` for the nonzero entries of ``d (n,)``; returns ``(n',)``."""
    a = np.abs(np.asarray(d, dtype=np.float64))
    order = np.argsort(a, kind="mergesort")
    ranks = np.empty(a.size)
    sa = a[order]
    i = 0
    while i < a.size:  # ties: every member of a run of equal |d| gets the run's mean rank
        j = i
        while j + 1 < a.size and sa[j + 1] == sa[i]:
            j += 1
        ranks[order[i:j + 1]] = 0.5 * (i + j) + 1.0
        i = j + 1
    return ranks


def wilcoxon_less(d: np.ndarray) -> tuple[float, float]:
    """Exact one-sided Wilcoxon signed-rank test of "d tends to be negative" (``d (n,)``).

    Zero differences are dropped (Wilcoxon's convention, scipy's ``zero_method="wilcox"``); ties get
    average ranks and the null distribution of ``T+`` (sum of the ranks of the positive
    differences) is the exact one of the 2^n' equally likely sign patterns of those ranks
    (conditional on the ties), computed by dynamic programming over doubled (integer) ranks.

    Returns:
        ``(T+, p)`` with ``p = P(T+ ≤ observed)``; ``(nan, 1.0)`` when every difference is zero.
    """
    d = np.asarray(d, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(d)):
        raise ValueError("d must be finite")
    d = d[d != 0]
    if d.size == 0:
        return float("nan"), 1.0
    r2 = np.rint(2.0 * signed_rank_ranks(d)).astype(np.int64)  # doubled ranks are integers
    t_obs = int(r2[d > 0].sum())
    total = int(r2.sum())
    counts = np.zeros(total + 1)  # counts[t] = number of sign patterns with doubled T+ = t
    counts[0] = 1.0
    for r in r2:
        counts[r:] = counts[r:] + counts[: total + 1 - r].copy()
    p = float(counts[: t_obs + 1].sum() / counts.sum())
    return t_obs / 2.0, min(p, 1.0)






def bootstrap_median_ci(d: np.ndarray, n_boot: int = 10000, level: float = 0.95, seed: int = 0) -> tuple[float, float]:
    """Percentile-bootstrap interval of the median of ``d (n,)`` (repetitions resampled with
    replacement, ``numpy`` PCG64 seeded with ``seed``)."""
    d = np.asarray(d, dtype=np.float64).reshape(-1)
    if d.size == 0:
        raise ValueError("d must not be empty")
    rng = np.random.default_rng(seed)
    med = np.median(d[rng.integers(0, d.size, size=(n_boot, d.size))], axis=1)
    lo, hi = np.quantile(med, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def paired(a: dict[int, float], b: dict[int, float]) -> dict[str, Any]:
    """The paired statistics of "a < b" over the seeds present in both (``{seed: value}``)."""
    common = sorted(set(a) & set(b))
    av = np.array([a[s] for s in common], dtype=np.float64)
    bv = np.array([b[s] for s in common], dtype=np.float64)
    out: dict[str, Any] = {"n_pairs": len(common)}
    if len(common) < 2:
        return {**out, "p": None}
    d = av - bv
    t, p = wilcoxon_less(d)
    lo, hi = bootstrap_median_ci(d)
    return {**out, "a_mean": float(av.mean()), "a_std": float(av.std()), "b_mean": float(bv.mean()),
            "b_std": float(bv.std()), "median_diff": float(np.median(d)), "ci95": [lo, hi],
            "rank_biserial": rank_biserial(d), "T_plus": t, "p": p}


# ----------------------------------------------------------------------------------- the claims
def _values(raw: dict, strategy: str, n: int, metric: str) -> dict[int, float]:
    """``{seed: value}`` of ``metric`` after ``n`` requests (cost: mean over the test contexts)."""
    out = {}
    for seed, run in raw["runs"].get(strategy, {}).items():
        ns = run["n"]
        if n not in ns:
            continue
        i = ns.index(n)
        if metric == "cost":
            c = run["costs"][i]
            v = None if c is None else float(np.mean(c))
        else:
            v = run[metric][i]
        if v is not None and math.isfinite(v):
            out[int(seed)] = float(v)
    return out


def _cost_ns(raw: dict) -> list[int]:
    ns = set()
    for runs in raw["runs"].values():
        for run in runs.values():
            ns |= {n for n, c in zip(run["n"], run["costs"]) if c is not None}
    return sorted(ns)


def study_comparisons(raw: dict) -> list[dict[str, Any]]:
    """The comparisons of one study: ``kind`` (claim/guard), ``statement``, ``a``/``b`` as
    (strategy, n), ``metric``. The physics studies compare the task cost, the proxy studies their
    task cost (RMS tilt error on the test grid); both compare the mean epistemic entropy too."""
    dims = int(raw["dims"])
    ns = [n for n in _cost_ns(raw) if n in _COUNTS]  # the counts the thesis's claims name
    last = max(ns) if ns else None
    rows: list[dict[str, Any]] = []

    def add(kind, statement, a, b, metric="cost"):
        rows.append({"kind": kind, "statement": statement, "a": a, "b": b, "metric": metric})

    add("claim", "ours reduces the epistemic entropy more than random (at 5)", ("ours", 5), ("random", 5),
        "mean_entropy")
    for b in ("random", "gp", "conkey19"):
        add("claim", f"ours beats {b} at 5 requests", ("ours", 5), (b, 5))
    if dims == 2:
        add("claim", "5 active < 10 random", ("ours", 5), ("random", 10))
        add("claim", "10 active < 20 random", ("ours", 10), ("random", 20))
    for n in ns:
        if n > 0:
            add("claim", f"BGMM (ours) beats GP at {n} requests", ("ours", n), ("gp", n))
    if dims == 3 and last:
        for b in ("random", "gp", "conkey19"):
            add("claim", f"ours beats {b} at {last} requests (3D: 'by a very large margin')", ("ours", last), (b, last))
    # guards (issue 23's "done when"): no significant rise of ours' cost, not significantly worse
    pos = [n for n in ns]
    for n0, n1 in zip(pos[:-1], pos[1:]):
        add("guard", f"ours' cost does not rise from {n0} to {n1} requests", ("ours", n0), ("ours", n1))
    if ns and 0 in ns:
        add("claim", f"ours improves on its start (0 vs {last} requests)", ("ours", last), ("ours", 0))
    if raw.get("teacher_cost") is not None and last:
        add("claim", f"ours within 15 % of the teacher's floor ({raw['teacher_cost']:.2f}) after {last} requests",
            ("ours", last), ("1.15 × teacher", last))
    for b in ("gp", "conkey19"):
        for n in ns:
            if n > 0:
                add("guard", f"ours not worse than {b} at {n} requests", (b, n), ("ours", n))
    return rows


def claim_rows(results_dir: str | Path) -> list[dict[str, Any]]:
    """Every comparison of every raw study in ``results_dir`` with its statistics; claims
    Holm-corrected over every claim row, guards judged uncorrected (see the module docstring)."""
    files = _raw_files(Path(results_dir))
    key = {f: _key(f) for f in files}
    rows = []
    for f in files:
        raw = json.loads(f.read_text())
        for c in study_comparisons(raw):
            va = _values(raw, c["a"][0], c["a"][1], c["metric"])
            if c["b"][0] == "1.15 × teacher":  # a constant: the one-sample signed-rank test of a − 1.15·floor
                vb = {sd: 1.15 * float(raw["teacher_cost"]) for sd in va}
            else:
                vb = _values(raw, c["b"][0], c["b"][1], c["metric"])
            st = paired(va, vb)
            if st["p"] is None:
                continue
            rows.append({"study": key[f], "label": raw.get("label", key[f]), "n_reps": raw.get("n_reps_complete"),
                         "setup": raw.get("setup"), "metric_unit": raw.get("cost_unit") if c["metric"] == "cost"
                         else "nats", **c, "a": f"{c['a'][0]}@{c['a'][1]}", "b": f"{c['b'][0]}@{c['b'][1]}", **st})
    claims_ = [r for r in rows if r["kind"] == "claim"]
    for r, pa in zip(claims_, holm([r["p"] for r in claims_]) if claims_ else []):
        r["p_holm"] = float(pa)
        r["holds"] = bool(pa < ALPHA)
    for r in rows:
        if r["kind"] == "guard":  # uncorrected: the stricter reading of "no significant rise / worse"
            r["p_holm"] = None
            r["holds"] = not bool(r["p"] < ALPHA)
    return rows


# ----------------------------------------------------------------------------------- stopping rule
def cost_plateau(costs: dict[int, dict[int, float]]) -> int | None:
    """The request count from which the cost stops improving significantly: the smallest ``n`` such
    that no later count's cost is significantly lower (paired one-sided Wilcoxon over the
    repetitions, Holm over the later counts, α = 0.05). ``costs``: ``{n: {seed: cost}}``."""
    ns = sorted(costs)
    for i, n in enumerate(ns):
        later = ns[i + 1:]
        ps = []
        for m in later:
            common = sorted(set(costs[n]) & set(costs[m]))
            if len(common) < 2:
                continue
            ps.append(wilcoxon_less(np.array([costs[m][s] - costs[n][s] for s in common]))[1])
        if not ps or bool(np.all(holm(ps) >= ALPHA)):
            return int(n)
    return None


def stopping_calibration(raw: dict, thresholds: np.ndarray | None = None, patiences=(1, 2, 3),
                         tol: int = 3) -> dict[str, Any]:
    """Calibrate the stopping rule (:func:`anticipatory.lfd.context_active.stopping_point`) on half
    of the repetitions of ``ours`` and check it on the other half (issue 23, deliverable 4).

    Seeds sorted; even positions calibrate, odd ones hold out. On each half the cost plateau is
    :func:`cost_plateau`; a run is a hit when its rule fires within ``tol`` requests of its half's
    plateau (a rule that never fires is a miss). The (threshold, patience) with the most calibration
    hits (ties: the larger threshold, i.e. the earlier stop, then the smaller patience) is applied
    unchanged to the hold-out half.
    """
    from anticipatory.lfd.context_active import stopping_point

    runs = raw["runs"].get("ours", {})
    seeds_ = sorted(runs, key=int)
    if thresholds is None:
        thresholds = np.exp(np.linspace(np.log(0.05), np.log(50.0), 61))
    halves = {"calibration": seeds_[0::2], "holdout": seeds_[1::2]}

    def plateau(sds):
        costs: dict[int, dict[int, float]] = {}
        for sd in sds:
            for n, c in zip(runs[sd]["n"], runs[sd]["costs"]):
                if c is not None:
                    costs.setdefault(int(n), {})[int(sd)] = float(np.mean(c))
        return cost_plateau(costs)

    def fires(sd, thr, pat):
        hist = [{"n_requested": n, "epistemic_ratio_max": r} for n, r in zip(runs[sd]["n"],
                                                                             runs[sd]["epistemic_ratio_max"])]
        return stopping_point(hist, float(thr), int(pat))

    def hits(sds, plat, thr, pat):
        f = [fires(sd, thr, pat) for sd in sds]
        return [x is not None and plat is not None and abs(x - plat) <= tol for x in f], f

    out: dict[str, Any] = {"tol": tol, "n_calibration": len(halves["calibration"]),
                           "n_holdout": len(halves["holdout"])}
    if len(halves["holdout"]) < 2:
        return {**out, "calibrated": None}
    pc, ph = plateau(halves["calibration"]), plateau(halves["holdout"])
    best = None
    for pat in patiences:
        for thr in thresholds:
            h, _ = hits(halves["calibration"], pc, thr, pat)
            key = (sum(h), float(thr), -pat)
            if best is None or key > best[0]:
                best = (key, float(thr), int(pat))
    _, thr, pat = best
    hc, fc = hits(halves["calibration"], pc, thr, pat)
    hh, fh = hits(halves["holdout"], ph, thr, pat)
    d1, f1 = hits(halves["holdout"], ph, 1.0, 2)
    return {**out, "plateau_calibration": pc, "plateau_holdout": ph, "threshold": thr, "patience": pat,
            "calibration_hit_rate": float(np.mean(hc)), "holdout_hit_rate": float(np.mean(hh)),
            "holdout_fires_at": fh, "calibration_fires_at": fc,
            "default_rule_holdout_hit_rate": float(np.mean(d1)), "default_rule_holdout_fires_at": f1}


def stopping_rows(results_dir: str | Path) -> list[dict[str, Any]]:
    """:func:`stopping_calibration` of every raw study in ``results_dir``."""
    rows = []
    for f in _raw_files(Path(results_dir)):
        raw = json.loads(f.read_text())
        rows.append({"study": _key(f), "label": raw.get("label", _key(f)), **stopping_calibration(raw)})
    return rows


def _key(f: Path) -> str:
    return f.name[len("pouring_active_"):-len("_raw.json")]


def _raw_files(results_dir: Path) -> list[Path]:
    files = list(results_dir.glob("pouring_active_*_raw.json"))
    files.sort(key=lambda f: (_ORDER.index(_key(f)) if _key(f) in _ORDER else len(_ORDER), _key(f)))
    return files


def _g(x: float) -> str:
    return f"{x:.3g}" if abs(x) < 1e-3 and x != 0 else f"{x:.3f}" if x < 1 else f"{x:.2f}"


def render(rows: list[dict[str, Any]], stopping: list[dict[str, Any]] | None = None) -> str:
    """Markdown table of :func:`claim_rows` (and of :func:`stopping_rows` when given)."""
    m = sum(r["kind"] == "claim" for r in rows)
    out = [f"Claims of the pouring studies from their raw per-repetition data "
           f"(`python -m anticipatory.experiments.pouring.report`). Paired one-sided Wilcoxon signed-rank "
           f"tests over the repetitions (shared seeds and initial demonstrations); claims Holm-corrected over "
           f"all {m} claim rows, ✓ when significant at α = {ALPHA}; guards ✓ when the opposite direction is not "
           f"significant at α = {ALPHA} uncorrected. Δ = median over repetitions of (a − b), 95 % bootstrap CI; "
           f"r = rank-biserial.", "",
           "| study | reps | kind | statement | a | b | metric | a mean ± std | b mean ± std | Δ [95 % CI] | r | p "
           "| p Holm | holds |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        metric = "entropy (nats)" if r["metric"] == "mean_entropy" else f"cost ({r['metric_unit']})"
        out.append(
            f"| {r['label']} | {r['n_pairs']} | {r['kind']} | {r['statement']} | {r['a']} | {r['b']} | {metric} | "
            f"{r['a_mean']:.2f} ± {r['a_std']:.2f} | {r['b_mean']:.2f} ± {r['b_std']:.2f} | "
            f"{r['median_diff']:.2f} [{r['ci95'][0]:.2f}, {r['ci95'][1]:.2f}] | {r['rank_biserial']:.2f} | "
            f"{_g(r['p'])} | {'–' if r['p_holm'] is None else _g(r['p_holm'])} | {'✓' if r['holds'] else '✗'} |")
    if stopping:
        out += ["", "Stopping rule (`lfd-active status`: the largest epistemic/aleatoric ratio below a threshold "
                "for `patience` models) calibrated on the even-ranked seeds of ours, checked on the odd ones; "
                "plateau = first request count after which no later count is significantly cheaper (paired "
                "Wilcoxon, Holm, α = 0.05); hit = the rule fires within ±3 requests of its half's plateau "
                "(target: ≥ 70 % of runs). Default rule: threshold 1, patience 2.", "",
                "| study | runs (cal./hold-out) | plateau (cal./hold-out) | threshold | patience | hits cal. | "
                "hits hold-out | hold-out fires at | default rule: hits hold-out |",
                "|---|---|---|---|---|---|---|---|---|"]
        for r in stopping:
            if r.get("calibrated", True) is None:
                out.append(f"| {r['label']} | {r['n_calibration']}/{r['n_holdout']} | too few runs | | | | | | |")
                continue
            fa = ", ".join("–" if x is None else str(x) for x in r["holdout_fires_at"])
            out.append(f"| {r['label']} | {r['n_calibration']}/{r['n_holdout']} | {r['plateau_calibration']}/"
                       f"{r['plateau_holdout']} | {r['threshold']:.3g} | {r['patience']} | "
                       f"{100 * r['calibration_hit_rate']:.0f} % | {100 * r['holdout_hit_rate']:.0f} % | {fa} | "
                       f"{100 * r['default_rule_holdout_hit_rate']:.0f} % |")
    return "\n".join(out) + "\n"


def report_text(results_dir: str | Path) -> tuple[str, dict[str, Any]]:
    """The Markdown of ``pouring_claims.md`` and the JSON record, from the raw files alone."""
    rows, stop = claim_rows(results_dir), stopping_rows(results_dir)
    return render(rows, stop), {"alpha": ALPHA, "rows": rows, "stopping": stop}


def main(argv=None) -> str:
    parser = argparse.ArgumentParser(prog="python -m anticipatory.experiments.pouring.report",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=Path("docs/results"))
    parser.add_argument("--out", type=Path, default=None,
                        help="markdown file (default RESULTS/pouring_claims.md; '-' prints it)")
    args = parser.parse_args(argv)
    text, record = report_text(args.results)
    rows = record["rows"]
    if str(args.out) == "-":
        print(text, end="")
        return text
    out = args.out if args.out is not None else args.results / "pouring_claims.md"
    from anticipatory.lfd.io import atomic_write_bytes, to_jsonable

    atomic_write_bytes(out, text.encode())
    atomic_write_bytes(out.with_suffix(".json"),
                       json.dumps(to_jsonable(record), indent=1, sort_keys=True).encode())
    print(f"{len(rows)} rows, {sum(r['holds'] for r in rows)} hold -> {out} (+ .json)")
    return text


if __name__ == "__main__":
    main()
