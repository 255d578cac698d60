"""Table 6.1 with the thesis's own solver: Crocoddyl's FDDP on the DS/DC/WS-DDP problems (peer).

Section 6.1.6 solves DS-DDP with Crocoddyl's FDDP; :mod:`anticipatory.experiments.pushing.ddp` solves every method
with the library's iLQR under Crocoddyl's settings. Here the same problems — the hybrid
pusher-slider of Appendix A (the compiled step of :mod:`anticipatory.control.compiled_pushing` and its
Jacobians with the mode held fixed), the costs (6.6)–(6.10) with the gains of Section 6.1.6, the
k-NN retrieved demonstration (6.4)–(6.5), the same targets (``push_ddp.sample_targets``, seed 0)
— are Crocoddyl action models (``ActionModelAbstract`` subclassed in Python, one per node) solved
by ``SolverFDDP.solve(xs, us, maxiter=100)`` with Crocoddyl's defaults:

- ``ddp``: DS-DDP's cost from zero controls; ``ds``: DS-DDP's cost from the demonstrated controls
  (the thesis's DS-DDP); ``dc``: DC-DDP's cost from the demonstrated controls; ``ws``: DS-DDP's cost
  from the DC solution (``dc`` must run first in the same call).

Reported per method: success (|x|, |y| < 1 cm, |θ| < 5°), signed errors mean ± std, iterations and
solve time per target, and — where ``docs/results/push_ddp.json`` holds the same targets — the
per-target agreement with the library's iLQR (an exact McNemar test, ``push_ddp.
paired_success_test``, both directions). The cost and dynamics of the action models equal the
library's (``DemoGuidedPushing``) to round-off (``tests/benchmarks/test_bench_push_fddp.py``).

    python -m benchmarks.bench_push_fddp [--targets 100] [--methods ds,ddp] [--solver fddp|ddp]
        [--json FILE] [--compare docs/results/push_ddp.json]

Needs the ``peers`` extra (``pip install -e ".[peers]"``: Crocoddyl).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from anticipatory.control.compiled import njit
from anticipatory.experiments.common import atomic_write_json

METHODS = ("ds", "dc", "ws", "ddp")


def _crocoddyl():
    try:
        import crocoddyl
    except ImportError as exc:  # pragma: no cover - exercised without the extra
        raise SystemExit("error: Crocoddyl is not installed (pip install -e \".[peers]\")") from exc
    return crocoddyl


@njit(cache=False)  # no on-disk cache: the script is also loaded by path (tests), not as a package
def _running_cost(x, u, mu, w, ud, u_l, R, K, R_dv, R_du, dc, derivs, lx, lu, lxx, luu):  # pragma: no cover
    """Running cost (6.6) (``dc`` False) or (6.7)–(6.10) at one node; with ``derivs`` its gradient and
    (diagonal) Hessian into ``lx (7), lu (2), lxx (7), luu (2)``. Returns the cost."""
    c = 0.0
    for i in range(2):
        a = abs(u[i]) - u_l[i]
        cut = (1.0 if u[i] > 0 else -1.0) * a if a > 0 else 0.0
        c += R * u[i] * u[i] + K * cut * cut
        if derivs:
            lu[i] = 2 * R * u[i] + 2 * K * cut
            luu[i] = 2 * R + (2 * K if a > 0 else 0.0)
    if derivs:
        for i in range(7):
            lx[i] = 0.0
            lxx[i] = 0.0
    if dc:
        for i in range(7):
            e = mu[i] - x[i]
            wi = w[i] + (R_dv if i >= 5 else 0.0)  # (6.8) + (6.9) on the velocity
            c += wi * e * e
            if derivs:
                lx[i] = -2 * wi * e
                lxx[i] = 2 * wi
        for i in range(2):
            e = ud[i] - u[i]  # (6.10)
            c += R_du * e * e
            if derivs:
                lu[i] -= 2 * R_du * e
                luu[i] += 2 * R_du
    return c


def make_models(prob, target: np.ndarray, demo: int, dc: bool) -> tuple[list, object]:
    """Crocoddyl running models (``T``) and the terminal model of ``prob``'s DS (``dc=False``) or DC
    cost for one ``target (3,)`` and retrieved demonstration index ``demo``."""
    from anticipatory.control.compiled_pushing import jacobians_array, kernel_args, step_array

    crocoddyl = _crocoddyl()
    cfg, params, dt = prob.config, prob.params, prob.dt
    args = kernel_args(params, dt)
    u_l = np.ascontiguousarray(prob.u_l.numpy())
    X, U, W = (np.ascontiguousarray(a[demo].numpy()) for a in (prob.X, prob.U, prob.W_sw))
    mu_T = np.concatenate([np.asarray(target, dtype=float), X[-1, 3:]])
    q_T = prob.QT[demo].numpy().copy()
    weights = (float(cfg.R), float(cfg.K), float(cfg.R_dv), float(cfg.R_du))
    zero_u = np.zeros(2)

    class Running(crocoddyl.ActionModelAbstract):
        def __init__(self, t: int) -> None:
            crocoddyl.ActionModelAbstract.__init__(self, crocoddyl.StateVector(7), 2, 1)
            self.node = (X[t], W[t], U[t])
            self.buf = (np.empty((1, 7)), np.empty((1, 7, 7)), np.empty((1, 7, 2)))
            self.d = (np.empty(7), np.empty(2), np.empty(7), np.empty(2))

        def calc(self, data, x, u=None):
            u = zero_u if u is None else u
            x1, u1 = np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(u, dtype=float)
            data.xnext = step_array(x1[None], u1[None], dt, params, args, self.buf[0])[0]
            data.cost = _running_cost(x1, u1, *self.node, u_l, *weights, dc, False, *self.d)

        def calcDiff(self, data, x, u=None):
            u = zero_u if u is None else u
            x1, u1 = np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(u, dtype=float)
            A, B = jacobians_array(x1[None], u1[None], dt, params, args, self.buf[1], self.buf[2])
            data.Fx, data.Fu = A[0], B[0]
            lx, lu, lxx, luu = self.d
            _running_cost(x1, u1, *self.node, u_l, *weights, dc, True, lx, lu, lxx, luu)
            data.Lx, data.Lu, data.Lxx, data.Luu = lx, lu, np.diag(lxx), np.diag(luu)
            data.Lxu = np.zeros((7, 2))

    class Terminal(crocoddyl.ActionModelAbstract):
        def __init__(self) -> None:
            crocoddyl.ActionModelAbstract.__init__(self, crocoddyl.StateVector(7), 2, 1)

        def calc(self, data, x, u=None):
            e = mu_T - x
            data.cost = float(q_T @ (e * e))  # c_re of (6.6)

        def calcDiff(self, data, x, u=None):
            data.Lx = -2 * q_T * (mu_T - x)
            data.Lxx = np.diag(2 * q_T)

    return [Running(t) for t in range(prob.T)], Terminal()


def solve_one(prob, x0: np.ndarray, target: np.ndarray, demo: int, dc: bool, u0: np.ndarray, solver: str,
              max_iter: int) -> dict:  # fmt: skip
    """One Crocoddyl solve from controls ``u0 (T, 2)``; returns states, controls, cost, iterations, time."""
    crocoddyl = _crocoddyl()
    running, terminal = make_models(prob, target, demo, dc)
    problem = crocoddyl.ShootingProblem(np.asarray(x0, dtype=float), running, terminal)
    problem.nthreads = 1  # one thread (issue 26): the OpenMP default oversubscribes a shared machine
    s = (crocoddyl.SolverFDDP if solver == "fddp" else crocoddyl.SolverDDP)(problem)
    us = [np.asarray(u, dtype=float) for u in u0]
    xs = problem.rollout(us)
    t0 = time.perf_counter()
    s.solve(xs, us, max_iter, False)
    dt = time.perf_counter() - t0
    return {"x": np.array(s.xs), "u": np.array(s.us), "cost": float(s.cost), "iterations": int(s.iter),
            "time_s": dt}  # fmt: skip


def run(n_targets: int = 100, methods: tuple[str, ...] = ("ds", "ddp"), solver: str = "fddp", max_iter: int = 100,
        seed: int = 0) -> dict:  # fmt: skip
    """Every method on the first ``n_targets`` of ``push_ddp.sample_targets(100, seed)``."""
    from tqdm import tqdm

    from anticipatory.control.pushing import DemoGuidedPushing, initial_state, knn_retrieve, pose_errors
    from anticipatory.experiments.pushing.demos import DEMO_PATH, load_demos
    from anticipatory.experiments.pushing.evaluation import sample_targets, success_mask

    if "ws" in methods and "dc" not in methods:
        raise ValueError("ws needs dc in the same run (DC's solution starts WS)")
    prob = DemoGuidedPushing(load_demos(DEMO_PATH))
    targets = sample_targets(max(n_targets, 100), seed)[:n_targets]  # push_ddp's first n targets
    demo = knn_retrieve(prob.keys, targets)[0][:, 0]
    x0 = initial_state().numpy()
    out: dict = {"targets": targets.tolist(), "solver": solver, "max_iter": max_iter, "results": {}}
    dc_u: dict[int, np.ndarray] = {}
    for m in [m for m in METHODS if m in methods]:
        recs = []
        for i in tqdm(range(n_targets), desc=f"{solver} {m}"):
            j = int(demo[i])
            u0 = {"ddp": np.zeros((prob.T, 2)), "ds": prob.U[j].numpy(), "dc": prob.U[j].numpy(),
                  "ws": dc_u.get(i)}[m]  # fmt: skip
            r = solve_one(prob, x0, targets[i].numpy(), j, m == "dc", u0, solver, max_iter)
            if m == "dc":
                dc_u[i] = r["u"]
            e = pose_errors(torch.from_numpy(r["x"][-1, :3]), targets[i]).numpy()
            ok = bool(success_mask(e))
            recs.append({"error": e.tolist(), "succeeded": ok, "cost": r["cost"], "iterations": r["iterations"],
                         "time_s": r["time_s"]})  # fmt: skip
        e = np.array([r["error"] for r in recs])
        out["results"][m] = {
            "success": float(np.mean([r["succeeded"] for r in recs])),
            "succeeded": [r["succeeded"] for r in recs],
            "x_cm": (float(100 * e[:, 0].mean()), float(100 * e[:, 0].std())),
            "y_cm": (float(100 * e[:, 1].mean()), float(100 * e[:, 1].std())),
            "theta_rad": (float(e[:, 2].mean()), float(e[:, 2].std())),
            "median_iterations": float(np.median([r["iterations"] for r in recs])),
            "time_per_target_s": float(np.mean([r["time_s"] for r in recs])),
            "per_target": recs,
        }
    return out


def compare(out: dict, path: str | Path) -> dict:
    """Per-target agreement with a ``push_ddp.json`` of the library's iLQR on the same targets."""
    from anticipatory.experiments.pushing.evaluation import paired_success_test

    ref = json.loads(Path(path).read_text())
    n = len(out["targets"])
    if not np.allclose(np.array(ref["config"]["targets"])[:n], np.array(out["targets"])):
        raise ValueError(f"{path} was run on other targets")
    res = {}
    for m, r in out["results"].items():
        if m not in ref["results"]:
            continue
        ours = ref["results"][m]["succeeded"][:n]
        res[m] = {"ilqr_success": float(np.mean(ours)), "crocoddyl_success": r["success"],
                  "crocoddyl_over_ilqr": paired_success_test(r["succeeded"], ours),
                  "ilqr_over_crocoddyl": paired_success_test(ours, r["succeeded"])}  # fmt: skip
    if "ds" in out["results"] and "ddp" in out["results"]:
        res["ds_over_ddp_crocoddyl"] = paired_success_test(out["results"]["ds"]["succeeded"],
                                                           out["results"]["ddp"]["succeeded"])  # fmt: skip
    return res


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--targets", type=int, default=100)
    ap.add_argument("--methods", default="ds,ddp", help="comma-separated subset of ds,dc,ws,ddp")
    ap.add_argument("--solver", choices=("fddp", "ddp"), default="fddp")
    ap.add_argument("--max-iter", type=int, default=100)
    ap.add_argument("--json", default=None)
    ap.add_argument("--compare", default=None, help="a push_ddp.json on the same targets")
    args = ap.parse_args(argv)
    methods = tuple(m.strip() for m in args.methods.split(","))
    if not methods or any(m not in METHODS for m in methods):
        ap.error(f"--methods must be a subset of {','.join(METHODS)}, got {args.methods!r}")
    if "ws" in methods and "dc" not in methods:
        ap.error("--methods: ws needs dc in the same run (DC's solution starts WS)")
    if not 1 <= args.targets <= 100 or args.max_iter < 1:
        ap.error("--targets must be in 1..100 and --max-iter positive")
    torch.set_num_threads(1)
    out = run(args.targets, methods, args.solver, args.max_iter)
    if args.compare:
        out["compare"] = compare(out, args.compare)
    for m, r in out["results"].items():
        print(f"{args.solver} {m}: success {100 * r['success']:.0f} %, x {r['x_cm'][0]:.2f} ± {r['x_cm'][1]:.2f} cm, "
              f"y {r['y_cm'][0]:.2f} ± {r['y_cm'][1]:.2f} cm, θ {r['theta_rad'][0]:.3f} ± {r['theta_rad'][1]:.3f} rad, "
              f"median iterations {r['median_iterations']:.0f}, {r['time_per_target_s']:.1f} s per target")  # fmt: skip
    if args.compare:
        print(json.dumps(out["compare"], indent=1))
    if args.json:
        atomic_write_json(args.json, out)
    return out


if __name__ == "__main__":
    main()
