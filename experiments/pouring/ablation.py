"""Controlled experiments on the BGMM-ProMP of the pouring studies (issue 23): the same
demonstrations, one change of the model at a time.

``python -m anticipatory.experiments.pouring.ablation --dims 1|2 --checkpoint DIR [--physics]
[--seeds K] [--out DIR]``

``--checkpoint`` is the session folder of a proxy study (``pouring.active --proxy --checkpoint``):
its ``ours`` and ``random`` runs give, per repetition, the demonstrations in the order they were
asked (the queries do not depend on the readout or on the physics, so they are also the physics
study's). For the first ``K`` repetitions and after 0, 5, 10 and 20 requests every variant is fitted
on exactly those demonstrations and scored by the held-out RMS tilt error (degrees, the proxy,
:func:`anticipatory.lfd.context_active.held_out_error`); with ``--physics`` the ``mode`` and
``mean`` readouts of the ``ours`` demonstrations are also executed in PyBullet on the study's test
contexts (task cost, spheres). Variants (each one change from the fixed model ``mode``: standardized
set-up, most-likely-component readout):

* ``mean``: GMR-mean readout (the earlier default); ``thesis``: raw coordinates and GMR mean
  (Section 7.4.1 literally);
* ``cap10`` / ``capN``: the component cap min(5, n − 1) of Section 7.4.1 raised to 10 / n − 1;
* ``ctx0.03`` / ``ctx0.3``: the context prior std 0.1 (in the unit box) changed;
* ``beta1``: the mean-precision prior β₀ = 1 (scikit-learn's default) instead of 1e-3;
* ``conkey19``, ``gp``: the baselines' models on the same demonstrations.

The teacher's own noise is measured on the database: the leave-one-out RMS difference between
each demonstration and its nearest neighbour in context (``teacher_nn_deg``).

Writes ``DIR/pouring_ablation_{dims}d[_physics].json``: per variant, sequence type and request
count the per-repetition values, and the paired one-sided Wilcoxon p of "variant < mode" and of
"mode < variant" (:func:`anticipatory.experiments.pouring.report.wilcoxon_less`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from anticipatory.experiments.common import atomic_write_json, experiment_parser

__all__ = ["variants", "teacher_noise", "render", "main"]

COUNTS = (0, 5, 10, 20)


def variants(dims: int) -> dict[str, Any]:
    """``name -> factory(n_demos)`` of the compared models (see the module docstring)."""
    from anticipatory.lfd.context_models import BGMMContextModel, Conkey19Model, GPContextModel

    b = np.array([[0.05, 1.0]] * dims)
    return {
        "mode": lambda n: BGMMContextModel(context_bounds=b),
        "mean": lambda n: BGMMContextModel(context_bounds=b, readout="mean"),
        "thesis": lambda n: BGMMContextModel(setup="thesis", readout="mean"),
        "cap10": lambda n: BGMMContextModel(context_bounds=b, n_components=min(10, n - 1)),
        "capN": lambda n: BGMMContextModel(context_bounds=b, n_components=max(1, n - 1)),
        "ctx0.03": lambda n: BGMMContextModel(context_bounds=b, context_std=0.03),
        "ctx0.3": lambda n: BGMMContextModel(context_bounds=b, context_std=0.3),
        "beta1": lambda n: BGMMContextModel(context_bounds=b, mean_precision_prior=1.0),
        "conkey19": lambda n: Conkey19Model(),
        "gp": lambda n: GPContextModel(),
    }


def teacher_noise(C: np.ndarray, Y: np.ndarray) -> float:
    """Mean over the database of the RMS difference (degrees) between a demonstration ``Y (M, T, 1)``
    and the one of its nearest other context ``C (M, D_s)``."""
    d = np.abs(C[:, None, :] - C[None, :, :]).sum(-1)
    np.fill_diagonal(d, np.inf)
    nn = d.argmin(1)
    return float(np.degrees(np.sqrt(((Y - Y[nn]) ** 2).mean((1, 2))).mean()))


def _sequences(checkpoint: Path, strategy: str, k: int) -> dict[int, np.ndarray]:
    out = {}
    for d in sorted(checkpoint.glob(f"{strategy}_*"), key=lambda p: int(p.name.split("_")[1])):
        with np.load(d / "state.npz", allow_pickle=False) as z:
            out[int(d.name.split("_")[1])] = np.asarray(z["contexts"])
    seeds_ = sorted(out)[:k]
    return {s: out[s] for s in seeds_}


def _tests(values: dict[str, dict[int, dict[int, float]]]) -> dict[str, Any]:
    from anticipatory.experiments.pouring.report import wilcoxon_less

    out: dict[str, Any] = {}
    base = values["mode"]
    for name, per_n in values.items():
        if name == "mode":
            continue
        for n, v in per_n.items():
            common = sorted(set(v) & set(base.get(n, {})))
            if len(common) < 2:
                continue
            d = np.array([v[s] - base[n][s] for s in common])
            out[f"{name}@{n}"] = {"n_pairs": len(common), "mean_variant": float(np.mean([v[s] for s in common])),
                                  "mean_mode": float(np.mean([base[n][s] for s in common])),
                                  "p_variant_below_mode": wilcoxon_less(d)[1],
                                  "p_mode_below_variant": wilcoxon_less(-d)[1]}
    return out


def render(record: dict[str, Any]) -> str:
    """Markdown tables of a record written by :func:`main` (means over the repetitions; p: paired
    one-sided Wilcoxon against the fixed model ``mode`` on the same demonstrations, uncorrected)."""
    out = [f"Controlled experiments, {record['dims']}D pouring database (`python -m "
           f"anticipatory.experiments.pouring.ablation`): the same demonstrations, one model change at a time. "
           f"Teacher noise: a demonstration differs from its nearest neighbour's by "
           f"{record['teacher_nn_deg']:.2f} deg RMS.", ""]
    for strategy, per in record.get("proxy", {}).items():
        tests = record["proxy_tests"][strategy]
        out += [f"Held-out RMS tilt error (deg) on {strategy}'s demonstrations; p< / p>: variant below / above "
                "mode", "", "| variant | " + " | ".join(f"n = {n}" for n in record["counts"]) + " |",
                "|---|" + "---|" * len(record["counts"])]
        for name, vals in per.items():
            cells = []
            for n in record["counts"]:
                v = vals.get(str(n))
                if not v:
                    cells.append("")
                    continue
                t = tests.get(f"{name}@{n}")
                ps = "" if t is None else f" (p< {t['p_variant_below_mode']:.2g}, p> {t['p_mode_below_variant']:.2g})"
                cells.append(f"{np.mean(list(v.values())):.2f}{ps}")
            out.append(f"| {name} | " + " | ".join(cells) + " |")
        out.append("")
    if "physics_costs" in record:
        out += ["PyBullet task cost (spheres, mean over the test contexts) on ours' demonstrations", "",
                "| readout | " + " | ".join(f"n = {n}" for n in record["counts"]) + " |",
                "|---|" + "---|" * len(record["counts"])]
        for ro, per in record["physics_costs"].items():
            cells = []
            for n in record["counts"]:
                v = per.get(str(n), {})
                t = record["physics_tests"].get(f"mean@{n}") if ro == "mean" else None
                ps = "" if t is None else f" (p> {t['p_mode_below_variant']:.2g})"
                cells.append(f"{np.mean([np.mean(c) for c in v.values()]):.2f} [{len(v)} reps]{ps}" if v else "")
            out.append(f"| {ro} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"


def main(argv=None) -> dict:
    from anticipatory.experiments.pouring.database import DEFAULT_DATABASES
    from anticipatory.lfd.context_active import held_out_error

    parser = experiment_parser("pouring.ablation", "Controlled experiments on the pouring BGMM-ProMP (issue 23).")
    parser.add_argument("--dims", type=int, choices=[1, 2], default=1)
    parser.add_argument("--checkpoint", type=Path, required=True, help="session folder of a proxy study")
    parser.add_argument("--seeds", type=int, default=20, help="repetitions used (the first K seeds)")
    parser.add_argument("--physics", action="store_true", help="also the PyBullet cost of mode vs mean (ours)")
    parser.add_argument("--sequences", nargs="+", default=["ours", "random"], choices=["ours", "random"],
                        help="whose demonstration sequences (strategies of the proxy study)")
    parser.add_argument("--variants", nargs="+", default=None, help="subset of the variants (default: all)")
    parser.add_argument("--counts", type=int, nargs="+", default=list(COUNTS), help="request counts compared")
    args = parser.parse_args(argv)
    with np.load(DEFAULT_DATABASES[args.dims], allow_pickle=False) as z:
        C, Y = np.asarray(z["contexts"]), np.asarray(z["trajectories"])
    idx_of = {tuple(np.round(c, 9)): i for i, c in enumerate(C)}
    facs = variants(args.dims)
    if args.variants:
        bad = sorted(set(args.variants) - set(facs))
        if bad:
            raise SystemExit(f"error: unknown variants {bad}; valid: {sorted(facs)}")
        facs = {k: v for k, v in facs.items() if k in set(args.variants) | {"mode", "mean"}}
    counts = tuple(args.counts)
    # the proxy study the sequences come from, by its folder name (no machine path in a committed result)
    record: dict[str, Any] = {"dims": args.dims, "checkpoint": args.checkpoint.name, "counts": list(counts),
                              "teacher_nn_deg": teacher_noise(C, Y), "proxy": {}, "proxy_tests": {}}
    for strategy in args.sequences:
        seqs = _sequences(args.checkpoint, strategy, args.seeds)
        vals: dict[str, dict[int, dict[int, float]]] = {k: {} for k in facs}
        for r, (seed, S) in enumerate(seqs.items()):
            idx = np.array([idx_of[tuple(np.round(s, 9))] for s in S])
            for n in counts:
                sel = idx[: 2 + n]
                if len(sel) < 2 + n:
                    continue
                for name, fac in facs.items():
                    m = fac(len(sel)).fit(C[sel], Y[sel], seed=r)
                    vals[name].setdefault(n, {})[seed] = float(np.degrees(held_out_error(m, C, Y, C[sel])))
        record["proxy"][strategy] = {k: {str(n): {str(s): x for s, x in v.items()} for n, v in per.items()}
                                     for k, per in vals.items()}
        record["proxy_tests"][strategy] = _tests(vals)
        print(strategy, "proxy (deg):", {k: [round(float(np.mean(list(v[n].values()))), 2) for n in counts if n in v]
                                        for k, v in vals.items()}, flush=True)
    name = f"pouring_ablation_{args.dims}d"
    if args.physics:
        from anticipatory.experiments.pouring.task import PouringTask

        task = PouringTask(dims=args.dims, database=DEFAULT_DATABASES[args.dims], n_test=5 if args.dims == 1 else 3)
        test = task.test_contexts()
        pv: dict[str, dict[int, dict[int, float]]] = {"mode": {}, "mean": {}}
        costs: dict[str, Any] = {"mode": {}, "mean": {}}
        for r, (seed, S) in enumerate(_sequences(args.checkpoint, "ours", args.seeds).items()):
            idx = np.array([idx_of[tuple(np.round(s, 9))] for s in S])
            for n in counts:
                sel = idx[: 2 + n]
                if len(sel) < 2 + n:
                    continue
                for ro in ("mode", "mean"):
                    m = facs[ro](len(sel)).fit(C[sel], Y[sel], seed=r)
                    c = [float(task.cost(s, task.execute(tr, s))) for s, tr in zip(test, m.trajectory(test))]
                    costs[ro].setdefault(str(n), {})[str(seed)] = c
                    pv[ro].setdefault(n, {})[seed] = float(np.mean(c))
            print("physics", seed, {ro: [round(pv[ro][n][seed], 1) for n in counts if seed in pv[ro].get(n, {})]
                                    for ro in pv}, flush=True)
            record.update(physics_costs=costs, physics_tests=_tests(pv), test_contexts=test.tolist())
            atomic_write_json(Path(args.out) / f"{name}_physics.json", record)  # after every repetition
        task.close()
        name += "_physics"
    Path(args.out).mkdir(parents=True, exist_ok=True)
    atomic_write_json(Path(args.out) / f"{name}.json", record)
    from anticipatory.lfd.io import atomic_write_bytes

    atomic_write_bytes(Path(args.out) / f"{name}.md", render(record).encode())
    print(f"{name}: -> {Path(args.out) / (name + '.json')}")
    return record


if __name__ == "__main__":
    main()
