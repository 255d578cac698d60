"""Robust SLS with control-bound chance constraints vs non-robust LQT-ADMM (thesis Section 8.2, Fig. 8.1).

A 1D double integrator (state ``[p, ṗ]``, acceleration control, ``dt = 0.02``, 0.9 s, ``N = 46``
stacked steps) must reach ``p = 0.5`` with zero velocity under the control bounds ``-3 <= u <= 3``.
The initial position is uncertain, ``p_0 ~ N(0, σ_0^2)``; the rest-to-rest minimum-effort motion
needs ``u_0 ≈ 6·0.5/0.9^2 ≈ 3.7``, so the bound is active at the start.

* LQT-ADMM: ADMM on the box with an LQT (Riccati) primal step; only the nominal trajectory from
  the mean initial state respects the bounds, the feedback gains know nothing about them.
* SLS-ADMM: ADMM over ``Ψu = [d̄_u, Φu]`` with the robust (chance) constraints (8.4)-(8.5),
  ``P(b <= u_t <= c) >= η = 0.8`` for every row, projected as a pair of second-order cones.

Both controllers are run (noise free, as in the thesis) from ``n`` (1000) initial positions drawn
from the same distribution; a run satisfies the constraint if ``|u_t| <= 3`` at every step.
Thesis: LQT-ADMM ≈ 50 %, SLS-ADMM ≈ 80 % constraint satisfaction.
"""

from __future__ import annotations

import numpy as np
import torch

from anticipatory.control.dynamics import double_integrator
from anticipatory.control.sls import Viapoint, build_precision, lqt_admm, sls_admm
from anticipatory.experiments.common import experiment_parser, save_results, use_agg

__all__ = ["main"]

D = torch.float64
NAME = "robust_sls"


def _problem(N: int, dt: float, goal_precision: float, r: float):
    A, B = double_integrator(1, dt)
    goal = torch.tensor([0.5, 0.0], dtype=D)
    Q, q = build_precision(N, 2, [Viapoint(N - 1, goal, goal_precision * torch.eye(2, dtype=D))])
    R = r * torch.eye(N, dtype=D)
    return A, B, Q, q, R, goal


def _simulate_sls(A, B, K, k, x0s, N):
    """Closed loop with memory ``u_t = sum_s K_ts x_s + k_t`` for a batch of initial states ``(M, 2)``."""
    xs = [x0s]
    us = []
    for t in range(N - 1):
        hist = torch.cat(xs, dim=-1)  # (M, (t+1)*2)
        u = hist @ K[t, : 2 * (t + 1)].unsqueeze(-1) + k[t]
        us.append(u)
        xs.append(xs[-1] @ A.T + u @ B.T)
    return torch.stack(xs, 1), torch.stack(us, 1)


def _simulate_lqt(A, B, K, k, x0s):
    xs = [x0s]
    us = []
    for t in range(K.shape[0]):
        u = xs[-1] @ K[t].T + k[t]
        us.append(u)
        xs.append(xs[-1] @ A.T + u @ B.T)
    return torch.stack(xs, 1), torch.stack(us, 1)


def main(argv=None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--n-init", type=int, default=1000, help="number of initial positions")
    parser.add_argument("--eta", type=float, default=0.8, help="safety probability of SLS-ADMM")
    parser.add_argument("--sigma0", type=float, default=0.1, help="std of the initial position")
    args = parser.parse_args(argv)
    n_init = 200 if args.quick else args.n_init
    dt, N = 0.02, 46
    u_max = 3.0
    A, B, Q, q, R, goal = _problem(N, dt, goal_precision=1e4, r=1e-4)

    # --- LQT-ADMM (non-robust) on x_1..x_{N-1}, controls u_0..u_{N-2}
    T = N - 1
    Qb = torch.stack([Q[2 * (t + 1) : 2 * (t + 2), 2 * (t + 1) : 2 * (t + 2)] for t in range(T)])
    xd = goal.expand(T, 2)
    Rb = R[0, 0] * torch.eye(1, dtype=D).expand(T, 1, 1)
    x0_mean = torch.zeros(2, dtype=D)
    lqt = lqt_admm(A, B, Qb, Rb, xd, x0_mean, -u_max, u_max, horizon=T, rho=1e-3, max_iter=20000, tol=1e-8)

    # --- SLS-ADMM (robust): w = [x_0, w_0, ...], x_0 ~ N([0, 0], diag(σ0², small)), tiny process noise
    w_mean = torch.zeros(2 * N, dtype=D)
    w_std = torch.full((2 * N,), 1e-4, dtype=D)
    w_std[0] = args.sigma0
    x_d = torch.linalg.lstsq(Q, q.unsqueeze(-1), driver="gelsd").solution.reshape(N, 2)  # Q x_d = q
    rob = sls_admm(A, B, Q, R, x_d, w_mean, w_std, -u_max, u_max, eta=args.eta, horizon=N, rho=1e-3,
                   max_iter=50000, tol=1e-8)  # fmt: skip

    g = torch.Generator().manual_seed(args.seed)
    p0 = args.sigma0 * torch.randn(n_init, generator=g, dtype=D)
    X0 = torch.stack([p0, torch.zeros_like(p0)], dim=-1)
    K = rob.K.reshape(N, N * 2)  # nu = 1: row t acts on the history
    xs_s, us_s = _simulate_sls(A, B, K, rob.k, X0, N)
    xs_l, us_l = _simulate_lqt(A, B, lqt.K, lqt.k, X0)
    tol = 1e-6
    sat_s = (us_s.abs() <= u_max + tol).all(dim=1).squeeze(-1)
    sat_l = (us_l.abs() <= u_max + tol).all(dim=1).squeeze(-1)
    err_s = (xs_s[:, -1] - goal).norm(dim=-1)
    err_l = (xs_l[:, -1] - goal).norm(dim=-1)
    kappa = float(torch.distributions.Normal(0.0, 1.0).icdf(torch.tensor(args.eta, dtype=D)))
    metrics = {
        "n_init": n_init,
        "eta": args.eta,
        "sigma0": args.sigma0,
        "satisfaction_lqt_admm": float(sat_l.double().mean()),
        "satisfaction_sls_admm": float(sat_s.double().mean()),
        "max_abs_u_lqt_admm_mean": float(us_l.abs().amax(dim=(1, 2)).mean()),
        "max_abs_u_sls_admm_mean": float(us_s.abs().amax(dim=(1, 2)).mean()),
        "final_error_lqt_admm_mean": float(err_l.mean()),
        "final_error_sls_admm_mean": float(err_s.mean()),
        "sls_rows_robust_bound_max": float((rob.mean_u[:-1].abs() + kappa * rob.std_u[:-1]).max()),
        "lqt_nominal_u_max": float(lqt.u.abs().max()),
        "admm_iterations": {"lqt": lqt.iterations, "sls": rob.iterations},
        "admm_converged": {"lqt": lqt.converged, "sls": rob.converged},
        "thesis": {"satisfaction_lqt_admm": 0.5, "satisfaction_sls_admm": 0.8},
    }

    use_agg()
    import matplotlib.pyplot as plt

    t = np.arange(N) * dt
    fig, axs = plt.subplots(2, 2, figsize=(11, 6.5), sharex=True)
    for j in range(5):
        axs[0, 0].plot(t, xs_l[j, :, 0].numpy(), color=f"C{j}")
        axs[0, 1].plot(t, xs_s[j, :, 0].numpy(), color=f"C{j}")
        axs[1, 0].plot(t[:-1], us_l[j, :, 0].numpy(), color=f"C{j}")
        axs[1, 1].plot(t[:-1], us_s[j, :, 0].numpy(), color=f"C{j}")
    for ax in axs[1]:
        ax.axhline(u_max, color="k", ls="--")
        ax.axhline(-u_max, color="k", ls="--")
        ax.set_xlabel("t [s]")
    axs[0, 0].set_ylabel("position")
    axs[1, 0].set_ylabel("control u")
    axs[0, 0].set_title(f"LQT-ADMM (satisfied {100 * metrics['satisfaction_lqt_admm']:.0f} %)")
    axs[0, 1].set_title(f"SLS-ADMM, η = {args.eta} (satisfied {100 * metrics['satisfaction_sls_admm']:.0f} %)")
    fig.suptitle(f"Section 8.2 / Fig. 8.1: {n_init} initial positions, 5 shown")
    save_results(args.out, NAME, metrics, fig)
    return metrics


if __name__ == "__main__":
    main()
