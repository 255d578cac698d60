"""Claims table of the pouring studies (Section 7.4.2) from their JSON results.

``python -m anticipatory.experiments.pouring.report [--results DIR] [--out FILE.md]`` reads
``pouring_active_{1,2,3}d[_proxy][_thesis].json`` written by :mod:`anticipatory.experiments.pouring.active` and
writes a markdown table, one row per thesis statement: the thesis's words, the measured numbers
(mean ± std over repetitions) and ✓ / ✗ (— where the study is missing).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

__all__ = ["claim_rows", "render", "main"]

_FILES = {
    "1D physics": "pouring_active_1d.json",
    "2D physics": "pouring_active_2d.json",
    "3D physics": "pouring_active_3d.json",
    "1D proxy": "pouring_active_1d_proxy.json",
    "1D proxy, thesis set-up": "pouring_active_1d_proxy_thesis.json",
    "2D proxy": "pouring_active_2d_proxy.json",
}


def _fmt(c: dict) -> str:
    if c.get("holds") is None:
        return "not measured", "—"
    if "a_mean" in c and "b_mean" in c and "a_std" in c:
        nums = f"{c['a']}: {c['a_mean']:.2f} ± {c['a_std']:.2f} vs {c['b']}: {c['b_mean']:.2f} ± {c['b_std']:.2f}"
    elif "a_std" in c:
        nums = f"std {c['a_std']:.2f} (ours) vs {c['b_std']:.2f} (random)"
    else:
        ns = c.get("over_n") or [0]
        nums = f"{c['a_mean']:.2f} vs {c['b_mean']:.2f} (mean over n = {min(ns)}…{max(ns)})"
        if "holds_at_every_n" in c:
            nums += f"; at every n: {'yes' if c['holds_at_every_n'] else 'no'}"
    return nums, "✓" if c["holds"] else "✗"


def claim_rows(results_dir: str | Path) -> list[dict]:
    """One dict per (study, claim): ``study``, ``claim``, ``thesis``, ``measured``, ``mark``, ``reps``."""
    rows = []
    for study, name in _FILES.items():
        path = Path(results_dir) / name
        if not path.exists():
            continue
        d = json.loads(path.read_text())
        for key, c in d.get("claims", {}).items():
            measured, mark = _fmt(c)
            rows.append({"study": study, "claim": key, "thesis": c.get("thesis", key), "measured": measured,
                         "mark": mark, "reps": d.get("reps"), "runs_complete": d.get("runs_complete"),
                         "n_runs": d.get("n_runs")})
    return rows


def render(rows: list[dict]) -> str:
    """Markdown table of :func:`claim_rows`."""
    out = ["| study | thesis statement | measured (mean ± std over reps) | holds |", "|---|---|---|---|"]
    for r in rows:
        runs = f" ({r['runs_complete']}/{r['n_runs']} runs complete)" if r.get("n_runs") else ""
        out.append(f"| {r['study']}{runs} | {r['thesis']} (`{r['claim']}`) | {r['measured']} | {r['mark']} |")
    return "\n".join(out) + "\n"


def main(argv=None) -> str:
    parser = argparse.ArgumentParser(prog="python -m anticipatory.experiments.pouring.report",
        description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=Path("docs/results"))
    parser.add_argument("--out", type=Path, default=None, help="markdown file (default: print)")
    args = parser.parse_args(argv)
    text = render(claim_rows(args.results))
    if args.out is not None:
        from anticipatory.lfd.io import atomic_write_bytes

        atomic_write_bytes(args.out, text.encode())
    else:
        print(text, end="")
    return text


if __name__ == "__main__":
    main()
