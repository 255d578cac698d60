"""Results tables of the documentation, generated from the committed ``docs/results/*.json`` at build time.

A page writes ``{{ table("NAME") }}`` (expanded by ``docs/hooks.py``); ``{{ value("FILE.json", "a.b.0",
"{:.2f}") }}`` inserts one number, ``{{ ratio("FILE.json", "num.key", "den.key", "{:.1f}") }}`` the ratio of
two. Nothing here holds a result: every cell is read from the file named in the generator.
``python docs/tables.py NAME`` prints a table.
"""

from __future__ import annotations

import json
import sys
from functools import cache
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"
LABELS = {"ds": "DS-DDP (Eq. 6.6)", "dc": "DC-DDP (Eqs. 6.7–6.10)", "ws": "WS-DDP (DC, then Eq. 6.6)",
          "ddp": "DDP from zero controls"}


@cache
def load(name: str) -> dict:
    path = RESULTS / name
    if not path.exists():
        raise FileNotFoundError(f"docs/results/{name} (named by a docs page) does not exist")
    return json.loads(path.read_text())


def lookup(name: str, key: str):
    """``load(name)`` at the dotted ``key`` (list indices as numbers)."""
    obj = load(name)
    for part in key.split("."):
        obj = obj[int(part)] if isinstance(obj, list) else obj[part]
    return obj


def value(name: str, key: str, fmt: str = "{}") -> str:
    return fmt.format(lookup(name, key))


def ratio(name: str, num: str, den: str, fmt: str = "{:.1f}") -> str:
    """``lookup(name, num) / lookup(name, den)``, formatted (e.g. the thesis's ratio of two recorded values)."""
    return fmt.format(lookup(name, num) / lookup(name, den))


def _md(header: list[str], rows: list[list[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def _pm(pair, fmt="{:.2f}") -> str:
    return f"{fmt.format(pair[0])} ± {fmt.format(pair[1])}".replace("-", "−")


def push_ddp() -> str:
    """Table 6.1 (``push_ddp.json``): success and signed errors (mean ± std), median |error|; thesis in ()."""
    d = load("push_ddp.json")
    rows = []
    for m in d["config"]["methods"]:
        r, th = d["results"][m], d["thesis"].get(m)
        succ = f"{100 * r['success']:.0f} %" + (f" ({100 * th['success']:.0f} %)" if th else " (–)")
        cells = [LABELS[m], succ]
        for k, f in (("x_cm", "{:.2f}"), ("y_cm", "{:.2f}"), ("theta_rad", "{:.3f}")):
            cell = _pm(r[k], f) + (f" ({_pm(th[k], '{:.2f}')})" if th else "")
            cells.append(cell)
        med = r["abs_median"]
        cells.append(f"{med['x_cm']:.1f} / {med['y_cm']:.1f} / {med['theta_rad']:.3f}")
        rows.append(cells)
    return _md(["method", "success (thesis)", "x error, cm", "y error, cm", "θ error, rad",
                "median abs x / y (cm) / θ (rad)"], rows)


def push_ddp_tests() -> str:
    """The paired one-sided McNemar tests of Table 6.1's ordering (``push_ddp.json`` → ``ordering``)."""
    d = load("push_ddp.json")["ordering"]
    rows = [[k.replace("_over_", " over ").upper().replace(" OVER ", " over "), str(t["n10"]), str(t["n01"]),
             f"{t['p']:.2g}", "yes" if t["p"] < d["alpha"] else "no"] for k, t in d["paired_tests"].items()]
    return _md(["claim", "targets only the first solves", "only the second", "p (one-sided)",
                f"significant at {d['alpha']}"], rows)


def push_fddp() -> str:
    """Table 6.1 with Crocoddyl FDDP (``bench_push_fddp.json``) next to the library's iLQR (``push_ddp.json``)."""
    d = load("bench_push_fddp.json")
    rows = []
    for m in ("ds", "dc", "ws", "ddp"):
        if m not in d["results"]:
            continue
        r, c = d["results"][m], d["compare"][m]
        rows.append([LABELS[m], f"{100 * r['success']:.0f} %", f"{100 * c['ilqr_success']:.0f} %",
                     f"{c['crocoddyl_over_ilqr']['n10']} / {c['ilqr_over_crocoddyl']['n10']}",
                     f"{c['crocoddyl_over_ilqr']['p']:.2f} / {c['ilqr_over_crocoddyl']['p']:.2f}",
                     f"{r['median_iterations']:.0f}", f"{r['time_per_target_s']:.1f}"])
    t = d["compare"].get("ds_over_ddp_crocoddyl")
    out = _md(["method", "FDDP success", "iLQR success", "targets only FDDP / only iLQR solves",
               "p: FDDP better / iLQR better", "FDDP median iterations", "FDDP s per target"], rows)
    if t:
        out += (f"\n\nWith FDDP, DS over DDP: {t['n10']} targets solved by DS only vs {t['n01']} by DDP only, "
                f"p = {t['p']:.2f} (one-sided McNemar).")
    return out


def _rng(r: dict, fmt: str = "{:.2f}") -> str:
    return f"**{fmt.format(r['median'])}** [{fmt.format(r['min'])}, {fmt.format(r['max'])}]"


def bench_ocp() -> str:
    """iLQR / box-DDP vs Crocoddyl (``bench_ocp.json``, ``bench_ocp_bounded.json``): ratio = Crocoddyl time /
    ours, median [min, max] over the repeats."""
    rows = []
    for name in ("bench_ocp.json", "bench_ocp_bounded.json"):
        for c in load(name)["cases"]:
            ours, croc = c["ours"], c["crocoddyl"]
            prob = ("\\|u\\| ≤ 2" if c["bounded"] else "LQ") + f", T = {c['T']}, {c['P']} problem"
            prob += "s" if c["P"] > 1 else ""
            solver = "BoxFDDP" if c["bounded"] else "FDDP"
            r = ours["ratio"]
            torch_cols = []
            for k in ("ours_sequential", "ours_scan"):
                torch_cols.append(f"{sorted(c[k]['ratio'])[1]:.2f}" if k in c else "–")
            rows.append([prob, f"{solver} {croc['time_s']:.3f} s, {croc['iterations']} it",
                         f"{ours['time_s']:.3f} s, {ours['iterations']} it",
                         f"**{sorted(r)[len(r) // 2]:.2f}** [{min(r):.2f}, {max(r):.2f}]", " / ".join(torch_cols)])
    return _md(["problem", "Crocoddyl", "ours (compiled)", "ratio", "torch sequential / scan ratio"], rows)


def bench_push_mpc() -> str:
    """Table 3.2 (``bench_push_mpc.json``): MPC on the pusher-slider, iLQR vs ALSPG, same per-step budget."""
    d = load("bench_push_mpc.json")
    s, th = d["summary"], d["thesis"]
    rows = [[name, _rng(s[k]["time_per_goal_s"], "{:.1f}") + " s", f"{s[k]['reached']} / {d['config']['goals']}",
             f"{s[k]['n_f']:.0f}", f"{s[k]['n_j']:.0f}", f"{th[k + '_s']:.2f} s"]
            for name, k in (("iLQR", "ilqr"), ("ALSPG", "alspg"))]
    out = _md(["solver", "time per goal, median [min, max] over repeats", "goals reached", "n_f per goal",
               "n_j per goal", "thesis time"], rows)
    return out + (f"\n\niLQR time / ALSPG time: {_rng(s['ratio'])} (thesis {th['ilqr_s']} s / {th['alspg_s']} s = "
                  f"{th['ratio']:.1f}×; > 1 means ALSPG faster).")


def bench_alspg_table33() -> str:
    """Table 3.3 under one stopping rule (``bench_alspg_table33.json``): time ratios and n_f per setting."""
    d = load("bench_alspg_table33.json")

    def nf(xs):
        return ", ".join("–" if x is None else f"{x:.0f}" for x in xs)

    def cell(k, ratio, solver):
        return _rng(d[k][ratio]) + f" ({d[k][solver]['reached']} settings)"

    rows = [["SLSQP-Proj / ALSPG-Proj time"] + [cell(k, "ratio_slsqp", "alspg_proj") for k in ("common", "own")],
            ["ALSPG-WoProj / ALSPG-Proj time"] + [cell(k, "ratio_woproj", "alspg_woproj") for k in ("common", "own")]]
    for label, k in (("ALSPG-Proj", "alspg_proj"), ("SLSQP-Proj", "slsqp_proj"), ("ALSPG-WoProj", "alspg_woproj")):
        rows.append([f"n_f per setting, {label}"] + [nf(d[r][k]["n_f_per_setting"]) for r in ("common", "own")])
    header = ["Table 3.3", "common c* (the best limit any solver reached)", "own c_s (each solver's own limit)"]
    return _md(header, rows)


def bench_sls() -> str:
    """Structured vs dense iSLS on the 31-D Panda (``bench_sls.json``): one eSLS solve + adaptation maps."""
    d = load("bench_sls.json")
    by_n: dict = {}
    for r in d["panda"]:
        by_n.setdefault(r["N"], {})[r["method"]] = r
    rows = []
    for n, r in sorted(by_n.items()):
        cells = [str(n)]
        for m in ("dense", "structured"):
            x = r.get(m, {})
            cells.append("not run (memory budget)" if x.get("skipped") or not x else
                         f"{x['solve_with_adaptation_s']:.2f} s, {x['peak_rss_gb']:.2f} GB")
        diff = r.get("structured", {}).get("max_rel_diff_vs_dense")
        cells.append(f"{max(diff.values()):.1e}" if diff else "–")
        rows.append(cells)
    m = d["mug_T100"]
    return _md(["N", "dense: time, peak RSS", "structured: time, peak RSS", "max relative difference"], rows) + (
        f"\n\nMug problem (T = 100): adaptation {1e3 * m['adapt_s']:.2f} ms vs re-solve {1e3 * m['resolve_s']:.0f} ms.")


def spg_vs_ilqr_horizon() -> str:
    """Fig. 3.2 under one stopping rule (``spg_vs_ilqr_horizon.json``): per horizon, over the goals."""
    d = load("spg_vs_ilqr_horizon.json")
    s, ratio = d["summary"], d["time_ratio_ilqr_over_spg"]
    rows = []
    for h in d["horizons"]:
        k = str(h)
        r = ratio[k] if not isinstance(ratio[k], dict) else ratio[k].get("mean")
        rows.append([k, f"{r:.2f}"] + [f"{s[m][k]['iterations']['mean']:.1f}" for m in ("ilqr", "spg")]
                    + [f"{s[m][k]['time_s']['mean']:.2f}" for m in ("ilqr", "spg")])
    return _md(["horizon T", "iLQR time / SPG time", "iLQR iterations (mean)", "SPG iterations (mean)",
                "iLQR time, s", "SPG time, s"], rows)


def push_tracking_runs() -> str:
    """Fig. 6.5-like runs in PyBullet per planning variant (``push_tracking.json`` → ``variants.*.runs``):
    final error (x, y) in cm and θ in rad, ✓ within the tolerance."""
    d = load("push_tracking.json")
    names = list(d["variants"])
    laws = {"open_loop": "open loop", "feedback": "feedback (Eq. 6.3)", "trust_region": "trust region"}
    rows = []
    for key in d["variants"][names[0]]["runs"]:
        mu, law = key.split("_", 1)
        label = f"{laws.get(law, law)}, scene μ_p = {mu[2:]}"
        cells = [label]
        for name in names:
            r = d["variants"][name]["runs"][key]
            e = r["error"]
            ok = "✓" if r["within_tolerance"] else "✗"
            cells.append(f"({100 * e[0]:.1f}, {100 * e[1]:.1f}) cm, {abs(e[2]):.3f} rad {ok}".replace("-", "−"))
        rows.append(cells)
    t = d["config"]["target"]
    head = f"run to [{100 * t[0]:.0f} cm, {100 * t[1]:.0f} cm, {t[2]:.2f} rad]"
    head += f", trust region r = {1000 * d['config']['radius']:.0f} mm"
    return _md([head.replace("-", "−")] + [f"{n} variant" for n in names], rows)


def push_tracking_resisted() -> str:
    """Fig. 6.3 per trust-region radius (``push_tracking.json`` → ``variants.*.resisted``): the largest
    disturbance amplitude x_M = y_M (cm) up to which every seed ends within the tolerance."""
    d = load("push_tracking.json")
    names = list(d["variants"])
    radii = list(d["variants"][names[0]]["resisted"]["model"])
    rows = []
    for r in radii:
        cells = [f"{1000 * float(r):.0f} mm"]
        for name in names:
            v = d["variants"][name]
            for where in ("model", "pybullet"):
                amp = v["resisted"][where][r]
                first = v["sweeps"][where][r][0]
                note = " (fails at 0)" if amp == 0 and first["within_tolerance"] < 1 else ""
                cells.append(f"{100 * amp:.0f} cm{note}")
        rows.append(cells)
    header = ["r"] + [f"{n} variant, {w}" for n in names for w in ("model as plant", "PyBullet")]
    return _md(header, rows)


def reaching_2d() -> str:
    """Section 7.3 (``reaching_2d.json`` → ``summary``, ``per_seed``): success from the fixed test starts,
    active queries vs the same number of random ones; mean ± std over the seeds."""
    d = load("reaching_2d.json")
    s, seeds = d["summary"], d["per_seed"]
    rows = []
    for key, label in (("bgmm", "BGMM policy"), ("poe", "PoE with LQT expert")):
        beats_mean = sum(p[f"{key}_active_mean_over_checkpoints"] > p[f"{key}_random_mean_over_checkpoints"][0]
                         if isinstance(p[f"{key}_random_mean_over_checkpoints"], list)
                         else p[f"{key}_active_mean_over_checkpoints"] > p[f"{key}_random_mean_over_checkpoints"]
                         for p in seeds)
        rows.append([label, _pm(s[f"{key}_initial"]), _pm(s[f"{key}_active_mean_over_checkpoints"]),
                     _pm(s[f"{key}_random_mean_over_checkpoints"]), f"{beats_mean} of {len(seeds)}",
                     _pm(s[f"{key}_active_final"]), _pm(s[f"{key}_random_final"]),
                     f"{s[f'{key}_active_beats_random_seeds']} of {len(seeds)}"])
    last = d["checkpoints"][-1]
    return _md(["policy", "success, initial", "active, mean over checkpoints", "random, mean over checkpoints",
                "seeds: active above random (mean)", f"active after {last}", f"random after {last}",
                f"seeds: active above random (after {last})"], rows)


def cup_in_box() -> str:
    """Section 7.3.4 (``cup_in_box.json`` → ``success_change``): success rate from the test starts before the
    queries, after the queried demonstrations and after as many random ones."""
    d = load("cup_in_box.json")
    rows = [[k.replace("_", " (") + " action)", f"{v['before']:.2f}", f"{v['after_queries']:.2f}",
             f"{v['after_random']:.2f}"] for k, v in d["success_change"].items()]
    return _md(["policy", "before", f"after {d['n_queries']} queried demonstrations",
                f"after {d['n_queries']} random ones"], rows)


def _median(v) -> float:
    v = sorted(v)
    return v[len(v) // 2] if len(v) % 2 else 0.5 * (v[len(v) // 2 - 1] + v[len(v) // 2])


def bench_nonlinear() -> str:
    """Issue 26 (``bench_nonlinear.json``): torch-callable unicycle vs Crocoddyl FDDP, our time / FDDP's."""
    d = load("bench_nonlinear.json")
    rows = []
    for r in d["rows"]:
        ms, ss = r["ours"], r["ours_single"]
        rows.append([r["row"], f"{1e3 * _median(r['crocoddyl_time_s']):.2f} ms, {r['crocoddyl_iterations']} it",
                     f"{1e3 * _median(ms['time_s']):.1f} ms, {ms['iterations']} it",
                     f"{ms['ratio_median']:.1f} [{ms['ratio_min']:.1f}, {ms['ratio_max']:.1f}]",
                     f"{ss['ratio_median']:.0f}", f"{ms['cost_rel_diff_max']:.0e}",
                     f"{ms['same_cost_1e-6']}/{r['P']}"])
    return _md(["problem", "Crocoddyl FDDP (median)", "ours, multiple shooting (median)",
                "ratio (ours / FDDP) median [min, max]", "ratio, single shooting", "largest cost gap (rel.)",
                "same cost to 1e-6"], rows)


def bench_cold_start() -> str:
    """Issue 26 (``bench_cold_start.json``): the first ``ilqr`` call after an install (empty numba cache)."""
    d = load("bench_cold_start.json")
    rows = [[r["case"].replace("|", "\\|"), f"{r['empty_cache']['first_call_s']:.1f} s",
             f"{r['empty_cache']['second_call_s']:.2f} s", f"{r['filled_cache']['first_call_s']:.1f} s",
             f"{r['empty_cache']['import_s']:.1f} s"] for r in d["rows"]]
    return _md(["case", "first call, empty cache", "second call", "first call, kernels cached",
                "import of torch + anticipatory"], rows)


TABLES = {"push_ddp": push_ddp, "push_ddp_tests": push_ddp_tests, "push_fddp": push_fddp, "bench_ocp": bench_ocp,
          "bench_push_mpc": bench_push_mpc, "bench_alspg_table33": bench_alspg_table33, "bench_sls": bench_sls,
          "spg_vs_ilqr_horizon": spg_vs_ilqr_horizon, "push_tracking_runs": push_tracking_runs,
          "push_tracking_resisted": push_tracking_resisted, "reaching_2d": reaching_2d, "cup_in_box": cup_in_box,
          "bench_nonlinear": bench_nonlinear, "bench_cold_start": bench_cold_start}


def render(name: str) -> str:
    if name not in TABLES:
        raise KeyError(f"no results table {name!r} (known: {', '.join(sorted(TABLES))})")
    return TABLES[name]()


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        print(render(arg), end="\n\n")
