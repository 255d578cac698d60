"""Benchmark of control/sls/__init__.py (thesis Chapter 4): dense vs structured eSLS/iSLS on the 31-D Panda
problem at N = 26, 101, 201, 401 (time and peak memory), eSLS against a dense numpy direct solve of
(4.9), and fast feedforward adaptation (Section 4.3.2) against a re-solve.

* "dense": :func:`anticipatory.control.sls.esls` with ``method="dense"`` — stacked ``Sx``, ``Φx`` and ``Q``
  ``(N*nx)^2`` (1.2 GB each in float64 at N = 401, 31-D state).
* "structured": ``method="structured"`` (:mod:`anticipatory.control.sls.structured`) — no ``(N*nx)^2`` matrix.
* "numpy direct" (mug problem): the same maths the straightforward way in numpy — ``H`` and
  ``G = Su'QSx`` formed densely, one ``np.linalg.solve`` per block column on its trailing block
  (A.22), ``Φx = Sx + Su Φu`` (A.23), ``K = Φu Φx^{-1}`` by a dense general solve.

Each (N, method) of the Panda sweep runs in its own subprocess so that the peak resident memory
(``resource.getrusage(RUSAGE_SELF).ru_maxrss``, a per-process high-water mark) is that of the solve
alone; the process's baseline (torch, the robot model) is reported too. One eSLS solve at the
initial nominal is what one iSLS iteration costs (plus the linearisation, reported separately).

Run: ``python -m benchmarks.bench_sls [--quick] [--Ns 26 101 201 401] [--dense-max-N 201]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time

import numpy as np
import torch

from anticipatory.control.sls import esls, precision_matmul

D = torch.float64


def _timeit(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _peak_rss_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024**2  # ru_maxrss is in KiB on Linux


def numpy_direct_esls(A_t: np.ndarray, B_t: np.ndarray, Q: np.ndarray, R: np.ndarray, q: np.ndarray):
    """Dense numpy reference of eSLS (4.9): per-column solves (A.22), dense inverse-free K, d_u (A.26)."""
    N = A_t.shape[0] + 1
    nx, nu = B_t.shape[1:]
    Sx = np.zeros((N * nx, N * nx))
    Su = np.zeros((N * nx, N * nu))
    Sx[:nx, :nx] = np.eye(nx)
    for t in range(1, N):
        Sx[t * nx : (t + 1) * nx] = A_t[t - 1] @ Sx[(t - 1) * nx : t * nx]
        Sx[t * nx : (t + 1) * nx, t * nx : (t + 1) * nx] = np.eye(nx)
        Su[t * nx : (t + 1) * nx] = A_t[t - 1] @ Su[(t - 1) * nx : t * nx]
        Su[t * nx : (t + 1) * nx, (t - 1) * nu : t * nu] = B_t[t - 1]
    SuTQ = Su.T @ Q
    H = SuTQ @ Su + R
    G = SuTQ @ Sx
    Phi_u = np.zeros((N * nu, N * nx))
    for i in range(N):
        Phi_u[i * nu :, i * nx : (i + 1) * nx] = -np.linalg.solve(
            H[i * nu :, i * nu :], G[i * nu :, i * nx : (i + 1) * nx]
        )
    Phi_x = Sx + Su @ Phi_u
    K = np.linalg.solve(Phi_x.T, Phi_u.T).T
    d_u = np.linalg.solve(H, Su.T @ q)
    k = d_u - K @ (Su @ d_u)
    return K, k


def mug_problem():
    from anticipatory.control.dynamics import double_integrator
    from anticipatory.control.sls import Correlation, Viapoint, build_precision

    N, nx = 101, 6
    A, B = double_integrator(3, 0.01)
    Q20 = torch.diag(torch.tensor([1e3, 1e3, 1e5, 1e5, 1e5, 1e5], dtype=D))
    Q, q = build_precision(N, nx, [
        Viapoint(20, torch.tensor([0.5, 0, 0, 0, 0, 0], dtype=D), Q20),
        Viapoint(70, torch.tensor([0.25, 0.4, 0, 0, 0, 0], dtype=D), 1e5 * torch.eye(6, dtype=D)),
        Correlation(20, 100, torch.diag(torch.tensor([1e5] * 3 + [0.0] * 3, dtype=D))),
    ])  # fmt: skip
    R = 1e-2 * torch.eye(N * 3, dtype=D)
    return A.expand(N - 1, 6, 6).contiguous(), B.expand(N - 1, 6, 3).contiguous(), Q, R, q


def panda_problem(N: int):
    """The 31-D linearised Panda problem of experiments/sls/pick_place.py at the initial nominal."""
    from anticipatory.control.robots.panda import EEFrame, Panda
    from anticipatory.control.sls import linearize  # the iSLS linearisation step (torch.func)
    from anticipatory.experiments.sls.pick_place import NU, PickPlaceTask

    model = Panda(ee_frame=EEFrame.GRASP, finger_width=0.04)
    task = PickPlaceTask(model, N=N)  # Q is a BlockPrecision
    z0 = task.observe(model.q_neutral, torch.zeros(7, dtype=D)).detach()
    u = torch.zeros(N, NU, dtype=D)
    xs = [z0]
    for t in range(N - 1):
        xs.append(task.f(xs[-1], u[t]).detach())
    x = torch.stack(xs)
    t0 = time.perf_counter()
    A, B = linearize(task.f, x, u)
    t_lin = time.perf_counter() - t0
    q = task.q - precision_matmul(task.Q, x.reshape(-1))
    return A, B, task.Q, task.R, q, t_lin


def run_mug(repeat: int) -> dict:
    A, B, Q, R, q = mug_problem()
    t_ours = _timeit(lambda: esls(A, B, Q, R, q=q, validate=False), repeat)
    t_str = _timeit(lambda: esls(A, B, Q, R, q=q, validate=False, method="structured"), repeat)
    res = esls(A, B, Q, R, q=q, validate=False, adaptation=True)
    An, Bn, Qn, Rn, qn = (t.numpy() for t in (A, B, Q, R, q))
    t_np = _timeit(lambda: numpy_direct_esls(An, Bn, Qn, Rn, qn), max(1, repeat // 2))
    K_np, k_np = numpy_direct_esls(An, Bn, Qn, Rn, qn)
    q2 = q.clone()
    q2[-6:] += 1.0
    t_adapt = _timeit(lambda: res.adapt(q=q2), 20 * repeat)
    t_resolve = _timeit(lambda: esls(A, B, Q, R, q=q2, validate=False), repeat)
    out = {"dense_s": t_ours, "structured_s": t_str, "numpy_s": t_np, "adapt_s": t_adapt, "resolve_s": t_resolve,
           "max_abs_diff_K_vs_numpy": float(np.abs(K_np - res.K.numpy()).max())}  # fmt: skip
    print(f"[mug eSLS T=100, nx=6] dense {1e3 * t_ours:.2f} ms | structured {1e3 * t_str:.2f} ms | numpy direct "
          f"{1e3 * t_np:.2f} ms (numpy/dense {t_np / t_ours:.2f}) | |ΔK| {out['max_abs_diff_K_vs_numpy']:.1e} | "
          f"adapt {1e3 * t_adapt:.3f} ms vs re-solve {1e3 * t_resolve:.2f} ms "
          f"({t_resolve / t_adapt:.0f}x)")  # fmt: skip
    return out


def one(N: int, method: str, check: bool) -> dict:
    """One Panda (N, method) measurement, in this process (called by the subprocess)."""
    A, B, Q, R, q, t_lin = panda_problem(N)
    base = _peak_rss_gb()
    t0 = time.perf_counter()
    res = esls(A, B, Q, R, q=q, validate=False, adaptation=True, method=method)
    t_solve = time.perf_counter() - t0
    peak = _peak_rss_gb()
    q2 = q.clone()
    q2[-31:] += 1.0
    t_adapt = _timeit(lambda: res.adapt(q=q2), 20)
    out = {"N": N, "method": method, "solve_with_adaptation_s": t_solve, "adapt_ms": 1e3 * t_adapt,
           "peak_rss_gb": peak, "baseline_rss_gb": base, "linearize_s": t_lin}  # fmt: skip
    if check:  # structured vs dense, same process (small N only)
        other = esls(A, B, Q, R, q=q, validate=False, adaptation=True, method="dense")
        out["max_rel_diff_vs_dense"] = {
            n: float((getattr(res, n) - getattr(other, n)).abs().max() / getattr(other, n).abs().max().clamp_min(1))
            for n in ("K", "k", "d_u", "Phi_u", "F_r", "F_u")
        }
        out["max_rel_diff_vs_dense"]["adapt"] = float(
            (res.adapt(q=q2) - other.adapt(q=q2)).abs().max() / other.adapt(q=q2).abs().max().clamp_min(1)
        )
        # the dense solver against itself with another association order of H = Su'Q Su: the
        # rounding floor of this problem (cond(H) ~ 7e7 at N = 101)
        from anticipatory.control.sls import stacked_transfer_matrices, trailing_cholesky, trailing_solve

        Qd = Q.to_dense()
        _, Su = stacked_transfer_matrices(A, B)
        rhs = (Su.T @ q).unsqueeze(-1)
        d1 = trailing_solve(trailing_cholesky((Su.T @ Qd) @ Su + R), rhs)
        d2 = trailing_solve(trailing_cholesky(Su.T @ (Qd @ Su) + R), rhs)
        out["dense_vs_dense_reordered_rel_diff_d_u"] = float((d1 - d2).abs().max() / d1.abs().max())
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="N = 26, 101 only")
    parser.add_argument("--Ns", type=int, nargs="+", default=[26, 101, 201, 401])
    parser.add_argument("--dense-max-N", type=int, default=201,
                        help="skip the dense solver above this N ((N*31)^2 matrices: ~12 GB at N=401)")  # fmt: skip
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--one", nargs=2, metavar=("N", "METHOD"), help=argparse.SUPPRESS)
    parser.add_argument("--check", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--json", type=str, default=None, help="also write the results to this file")
    args = parser.parse_args(argv)
    if args.one:
        print(json.dumps(one(int(args.one[0]), args.one[1], args.check)))
        return {}
    out: dict = {"mug_T100": run_mug(args.repeat), "panda": []}
    Ns = [n for n in args.Ns if n <= 101] if args.quick else args.Ns
    print(f"{'N':>5} {'method':>11} {'solve+adapt maps [s]':>21} {'peak RSS [GB]':>14} {'adapt k [ms]':>13}  notes")
    for N in Ns:
        for method in ("dense", "structured"):
            if method == "dense" and N > args.dense_max_N:
                print(f"{N:>5} {method:>11} {'skipped':>21} {'':>14} {'':>13}  dense (N*31)^2 matrices exceed "
                      f"the memory budget (--dense-max-N {args.dense_max_N})")  # fmt: skip
                out["panda"].append({"N": N, "method": method, "skipped": True})
                continue
            cmd = [sys.executable, "-m", "benchmarks.bench_sls", "--one", str(N), method]
            if method == "structured" and N <= 101:
                cmd.append("--check")
            env = dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
            proc = subprocess.run(cmd, capture_output=True, text=True, env=env)
            if proc.returncode != 0:
                print(f"{N:>5} {method:>11} failed: {proc.stderr.strip().splitlines()[-1:]}")
                out["panda"].append({"N": N, "method": method, "failed": proc.stderr[-500:]})
                continue
            r = json.loads(proc.stdout.strip().splitlines()[-1])
            note = ""
            if "max_rel_diff_vs_dense" in r:
                note = f"max rel. diff vs dense {max(r['max_rel_diff_vs_dense'].values()):.1e}"
            print(f"{N:>5} {method:>11} {r['solve_with_adaptation_s']:>21.2f} {r['peak_rss_gb']:>14.2f} "
                  f"{r['adapt_ms']:>13.3f}  baseline RSS {r['baseline_rss_gb']:.2f} GB {note}")  # fmt: skip
            out["panda"].append(r)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(out, fh, indent=2)
    return out


if __name__ == "__main__":
    main()
