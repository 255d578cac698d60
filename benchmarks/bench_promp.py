"""ProMP fit + via-point conditioning vs dfki's ``movement_primitives`` ProMP, and one controller step.

1. 100 demonstrations (T = 200, D = 7) are fitted and the model is conditioned on a via-point, by
   ``anticipatory.lfd.promp.ProMP`` and by ``movement_primitives.promp.ProMP`` on the same data with the same
   basis (20 normalised RBFs, dfki's width ``h = −1/(8 M² ln 0.7)``, ridge 1e-12). dfki's
   least-squares pipeline is ``weights()`` per demonstration, the sample mean/covariance
   (``np.cov``) and ``from_weight_distribution`` — its ``imitate()`` is an EM fit of a different
   model and is not compared. Reported: best-of-N wall times, the speed ratio, and the max abs
   difference of the conditioned mean trajectory and variances.
2. One step of the proposed 2-mode controller for the 7-DoF Panda (joint-space ProMP, 12 RBFs per
   dimension, ``anticipatory.control.robots.panda.Panda`` dynamics): with the dynamics model call, and with ``M``,
   ``C``, ``g`` given (the controller's own cost). Goal ≤ 1 ms.

Run: ``OMP_NUM_THREADS=1 python benchmarks/bench_promp.py [--repeat N]``.
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import torch


def best_time(fn, repeat: int) -> float:
    fn()
    ts = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return min(ts)


def bench_fit_condition(repeat: int) -> dict:
    from movement_primitives.promp import ProMP as DfkiProMP

    from anticipatory.lfd.promp import ProMP

    rng = np.random.default_rng(0)
    N, T, D, M = 100, 200, 7, 20
    z = np.linspace(0, 1, T)
    base = np.stack([np.sin(2 * np.pi * (k + 1) * z / 3) for k in range(D)], -1)
    Y = base[None] + 0.1 * rng.normal(size=(N, 1, D)) * z[None, :, None] + 0.01 * rng.normal(size=(N, T, D)).cumsum(1)
    t_via, y_via = 0.6, base[int(0.6 * (T - 1))] + 0.05
    h = -1.0 / (8.0 * M**2 * math.log(0.7))

    Yt = torch.from_numpy(Y)
    yv = torch.from_numpy(y_via)

    def ours():
        p = ProMP(D, M, width=h, ridge=1e-12).fit(Yt, reg_covar=0.0)
        return p.condition_on_viapoint(t_via, yv)

    def dfki():
        mp = DfkiProMP(D, M)
        W = np.stack([mp.weights(z, y, lmbda=1e-12) for y in Y])
        mp.from_weight_distribution(W.mean(0), np.cov(W.T))
        return mp.condition_position(y_via, t=t_via, t_max=1.0)

    t_ours, t_dfki = best_time(ours, repeat), best_time(dfki, repeat)
    po, pd = ours(), dfki()
    m_o, m_d = po.mean_trajectory(T).numpy(), pd.mean_trajectory(z)
    d = po.trajectory_distribution(torch.from_numpy(z))
    v_o = d.cov.diagonal(dim1=-2, dim2=-1)[:, :D].numpy()
    v_d = pd.var_trajectory(z)
    return {
        "ours_ms": t_ours * 1e3,
        "dfki_ms": t_dfki * 1e3,
        "speedup": t_dfki / t_ours,
        "max_abs_diff_mean": float(np.abs(m_o - m_d).max()),
        "max_abs_diff_var": float(np.abs(v_o - v_d).max()),
    }


def bench_controller(repeat: int) -> dict:
    from anticipatory.control.robots.panda import Panda
    from anticipatory.lfd.impedance import ProbabilisticImpedanceController, robot_dynamics
    from anticipatory.lfd.promp import ProMP

    torch.manual_seed(0)
    robot = Panda()
    q0 = robot.q_neutral
    T, N = 100, 16
    z = torch.linspace(0, 1, T, dtype=torch.float64)[None, :, None]
    amp = 0.3 * torch.randn(N, 1, 7, dtype=torch.float64)
    amp[N // 2 :] += 0.5
    Y = q0 + amp * torch.sin(math.pi * z) + 0.02 * torch.randn(N, 1, 7, dtype=torch.float64) * z
    labels = [0] * (N // 2) + [1] * (N - N // 2)
    p = ProMP(7, 12, duration=5.0).fit(Y, weight_model="gmm", labels=labels, reg_covar=1e-6)
    ctl = ProbabilisticImpedanceController(p, robot, 1e3, 3 * math.sqrt(1e3), 1e-5, 1e-3)
    q = q0 + 0.01
    dq = torch.full((7,), 0.05, dtype=torch.float64)
    dyn = robot_dynamics(robot, q, dq)
    with torch.no_grad():
        t_full = best_time(lambda: ctl(q, dq, 2.0), repeat)
        t_ctl = best_time(lambda: ctl(q, dq, 2.0, dynamics=dyn), repeat)
        t_dyn = best_time(lambda: robot_dynamics(robot, q, dq), repeat)
    return {"step_with_dynamics_ms": t_full * 1e3, "step_given_dynamics_ms": t_ctl * 1e3, "dynamics_ms": t_dyn * 1e3}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=20)
    args = parser.parse_args()
    torch.set_num_threads(1)
    r = bench_fit_condition(args.repeat)
    print(
        f"ProMP fit(100×200×7) + via-point: ours {r['ours_ms']:.2f} ms, movement_primitives {r['dfki_ms']:.2f} ms, "
        f"ratio {r['speedup']:.1f}x; max |Δmean| {r['max_abs_diff_mean']:.2e}, max |Δvar| {r['max_abs_diff_var']:.2e}"
    )
    c = bench_controller(max(args.repeat * 10, 100))
    print(
        f"7-DoF 2-mode controller step: {c['step_with_dynamics_ms']:.3f} ms with the dynamics model call "
        f"({c['dynamics_ms']:.3f} ms of it M, C, g), {c['step_given_dynamics_ms']:.3f} ms given M, C, g"
    )


if __name__ == "__main__":
    main()
