"""Benchmark of control/sls.py (thesis Chapter 4): eSLS and the 31-D Panda iSLS iteration against a
dense numpy direct solve of (4.9), and fast feedforward adaptation (Section 4.3.2) against a re-solve.

Reference ("numpy direct"): the same maths done the straightforward way in numpy — ``H = Su'QSu + R``
and ``G = Su'QSx`` formed densely, one ``np.linalg.solve`` per block column on its trailing block
(A.22), ``Φx = Sx + Su Φu`` (A.23), ``K = Φu Φx^{-1}`` by a dense general solve and the feedforward
(A.26) by a dense solve. Ours: :func:`control.sls.esls` (one trailing Cholesky factor, two triangular
solves for all columns, a unit-triangular solve for ``K``).

Run: ``python -m benchmarks.bench_sls [--quick] [--panda-N 101]``.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from control.sls import esls

D = torch.float64


def _timeit(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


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
    from control.dynamics import double_integrator
    from control.sls import Correlation, Viapoint, build_precision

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
    """The 31-D linearised Panda problem of experiments/sls_pick_place.py at the initial nominal."""
    from control.robot import EEFrame, Panda
    from control.sls import _linearize  # the iSLS linearisation step (torch.func)
    from experiments.sls_pick_place import NU, PickPlaceTask

    model = Panda(ee_frame=EEFrame.GRASP, finger_width=0.04)
    task = PickPlaceTask(model, N=N)
    z0 = task.observe(model.q_neutral, torch.zeros(7, dtype=D)).detach()
    u = torch.zeros(N, NU, dtype=D)
    xs = [z0]
    for t in range(N - 1):
        xs.append(task.f(xs[-1], u[t]).detach())
    x = torch.stack(xs)
    t0 = time.perf_counter()
    A, B = _linearize(task.f, x, u)
    t_lin = time.perf_counter() - t0
    q = task.q - task.Q @ x.reshape(-1)
    return A, B, task.Q, task.R, q, t_lin


def run(A, B, Q, R, q, label: str, repeat: int, numpy_ref: bool = True) -> dict:
    t_ours = _timeit(lambda: esls(A, B, Q, R, q=q, validate=False), repeat)
    res = esls(A, B, Q, R, q=q, validate=False, adaptation=True)
    out = {"ours_s": t_ours}
    if numpy_ref:
        An, Bn, Qn, Rn, qn = (t.numpy() for t in (A, B, Q, R, q))
        t_np = _timeit(lambda: numpy_direct_esls(An, Bn, Qn, Rn, qn), max(1, repeat // 2))
        K_np, k_np = numpy_direct_esls(An, Bn, Qn, Rn, qn)
        out["numpy_s"] = t_np
        out["max_abs_diff_K"] = float(np.abs(K_np - res.K.numpy()).max())
        out["max_abs_diff_k"] = float(np.abs(k_np - res.k.numpy()).max() / max(1.0, np.abs(k_np).max()))
    q2 = q.clone()
    q2[-A.shape[-1] :] += 1.0  # a new target at the last step
    t_adapt = _timeit(lambda: res.adapt(q=q2), 20 * repeat)
    t_resolve = _timeit(lambda: esls(A, B, Q, R, q=q2, validate=False), repeat)
    out.update(adapt_s=t_adapt, resolve_s=t_resolve)
    print(f"[{label}] eSLS ours {1e3 * t_ours:9.2f} ms", end="")
    if numpy_ref:
        print(f" | numpy direct {1e3 * out['numpy_s']:9.2f} ms | ratio numpy/ours {out['numpy_s'] / t_ours:6.2f}"
              f" | |ΔK| {out['max_abs_diff_K']:.1e}", end="")  # fmt: skip
    print(f"\n[{label}] adapt k {1e3 * t_adapt:8.3f} ms | re-solve {1e3 * t_resolve:9.2f} ms", end="")
    print(f" | ratio {t_resolve / t_adapt:8.1f}")
    return out


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--panda-N", type=int, default=101, help="stacked steps of the Panda problem")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--no-numpy-panda", action="store_true", help="skip the (slow) numpy Panda reference")
    args = parser.parse_args(argv)
    torch.set_num_threads(max(1, torch.get_num_threads()))
    out = {"mug_T100": run(*mug_problem(), "eSLS T=100, nx=6", args.repeat)}
    N = 26 if args.quick else args.panda_N
    A, B, Q, R, q, t_lin = panda_problem(N)
    print(f"[Panda 31-D, N={N}] linearisation (torch.func) {1e3 * t_lin:.1f} ms")
    out["panda"] = run(A, B, Q, R, q, f"Panda 31-D iSLS iteration, N={N}", 1 if not args.quick else args.repeat,
                       numpy_ref=not args.no_numpy_panda)  # fmt: skip
    out["panda"]["linearize_s"] = t_lin
    return out


if __name__ == "__main__":
    main()
