"""Hierarchical viapoint tasks with nullspace structure (thesis Figs. 5.2, 5.3 and 5.6).

Three parts, all on a unit-mass 2D double integrator (``anticipatory.control.dynamics.double_integrator``):

- **Fig. 5.2** (Section 5.3.1): a line viapoint ``V1`` (rank-1 precision, thin ellipse) at ``t = T/2``
  and the goal are the primary task; an isotropic viapoint ``V2`` at ``t`` is secondary; (b) adds a
  tertiary ``V3`` at ``t+1``; (c) adds ``V4`` at ``t+1``, in conflict with ``V3``. Solved by the
  K-level nullspace LQT (5.10–5.13). Expected: ``p_t`` on the line near the projection of ``V2``'s
  centre onto it; ``V3`` reached; ``V4`` changes nothing.
- **Fig. 5.3**: primary goal ``G_T`` at ``T``, secondary viapoint ``V_{T-k}``; the nullspace solution vs
  the standard weighted cost ``c_G + δ c_V`` for ``δ ∈ {1, 0.1, 0.01, 0.001}``.
- **Fig. 5.6** (Section 5.6.1): the eSLS nullspace controller (5.14–5.17). Primary: viapoints at
  ``t = 40, 70``, the correlation ``p_20 = p_50`` (4.13) and the goal state at ``t = 100``; secondary:
  viapoints at ``t = 30`` and ``t = 70``. Both controllers are run from 10 initial positions with
  process noise. Expected: the nullspace controller passes the secondary viapoint at ``t = 30`` and
  ignores the one at ``t = 70`` (that time step is taken by the primary task).

Run: ``python -m anticipatory.experiments.nullspace.viapoints [--quick] [--out DIR] [--seed N]``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import torch

from anticipatory.control.dynamics import double_integrator
from anticipatory.control.feedback import FeedbackLaw
from anticipatory.control.lqt import transfer_matrices
from anticipatory.control.nullspace import nullspace_lqt, nullspace_sls
from anticipatory.control.sls import (
    Correlation,
    Viapoint,
    build_precision,
    feedback_from_responses,
    stacked_transfer_matrices,
)
from anticipatory.experiments.common import experiment_parser, save_results, use_agg

__all__ = ["main", "fig52", "fig53", "fig56"]

NAME = "nullspace_viapoints"
DT = torch.float64


def _stack(T: int, nx: int, items: Sequence[tuple[int, torch.Tensor, torch.Tensor]], offset: int = 1):
    """Stacked ``Q (T nx, T nx)`` and ``μ (T nx)`` from ``(t, W (nx, nx), target (nx,))``; ``x_t`` is block
    ``t - offset`` (``offset=1`` for the LQT stack ``x_1..x_T`` of (2.5))."""
    Q = torch.zeros(T * nx, T * nx, dtype=DT)
    mu = torch.zeros(T * nx, dtype=DT)
    for t, W, target in items:
        s = slice((t - offset) * nx, (t - offset + 1) * nx)
        Q[s, s] += W
        mu[s] = target
    return Q, mu


def _pos_precision(W2: torch.Tensor, nx: int = 4) -> torch.Tensor:
    W = torch.zeros(nx, nx, dtype=DT)
    W[:2, :2] = W2
    return W


def _state(p) -> torch.Tensor:
    return torch.tensor([p[0], p[1], 0.0, 0.0], dtype=DT)


# ---------------------------------------------------------------------------------------------
# Fig. 5.2
# ---------------------------------------------------------------------------------------------


def fig52(T: int = 50, dt: float = 0.1, r: float = 1e-3) -> dict:
    """Line-then-circle viapoints with 2, 3 and 4 prioritised tasks (Fig. 5.2 (a)-(c))."""
    A, B = double_integrator(2, dt)
    Sx, Su = transfer_matrices(A, B, horizon=T)
    x0 = torch.zeros(4, dtype=DT)
    t = T // 2
    prec = 1e4
    c_line = torch.tensor([2.0, 1.0], dtype=DT)
    d_line = torch.tensor([1.0, 1.0], dtype=DT) / math.sqrt(2.0)
    n_line = torch.tensor([-d_line[1], d_line[0]])
    goal = torch.tensor([4.0, 0.0], dtype=DT)
    v2 = torch.tensor([2.5, 2.0], dtype=DT)
    v3 = torch.tensor([2.85, 1.85], dtype=DT)
    v4 = torch.tensor([2.6, 2.1], dtype=DT)
    # V1 (thin ellipse: precision only across the line) and the goal state are the primary task
    Q1, mu1 = _stack(T, 4, [(t, _pos_precision(prec * torch.outer(n_line, n_line)), _state(c_line)),
                            (T, prec * torch.eye(4, dtype=DT), _state(goal))])  # fmt: skip
    iso = _pos_precision(prec * torch.eye(2, dtype=DT))
    Q2, mu2 = _stack(T, 4, [(t, iso, _state(v2))])
    Q3, mu3 = _stack(T, 4, [(t + 1, iso, _state(v3))])
    Q4, mu4 = _stack(T, 4, [(t + 1, iso, _state(v4))])
    R = r * torch.eye(Su.shape[-1], dtype=DT)
    proj = c_line + ((v2 - c_line) @ d_line) * d_line  # projection of V2's centre onto the line
    cases = {"a": ([Q1, Q2], [mu1, mu2]), "b": ([Q1, Q2, Q3], [mu1, mu2, mu3]),
             "c": ([Q1, Q2, Q3, Q4], [mu1, mu2, mu3, mu4])}  # fmt: skip
    out: dict = {"T": T, "t": t, "dt": dt, "r": r, "line_point": c_line, "line_dir": d_line, "goal": goal,
                 "V2": v2, "V3": v3, "V4": v4, "projection_V2_on_line": proj, "cases": {}}  # fmt: skip
    trajs = {}
    for key, (Qs, mus) in cases.items():
        res = nullspace_lqt(Sx, Su, x0, Qs, mus, R)
        x = torch.cat([x0, res.x]).reshape(T + 1, 4)
        trajs[key] = x
        primary = [float(c) for c in _state_costs(res.x_levels, Qs[0], mus[0])]
        pt, pt1 = x[t, :2], x[t + 1, :2]
        out["cases"][key] = {
            "dist_pt_to_line": float(((pt - c_line) @ n_line).abs()),
            "dist_pt_to_projection": float((pt - proj).norm()),
            "dist_pt_to_V2": float((pt - v2).norm()),
            "dist_pt1_to_V3": float((pt1 - v3).norm()),
            "dist_pt1_to_V4": float((pt1 - v4).norm()),
            "goal_error": float((x[T, :2] - goal).norm()),
            "primary_cost_per_level": primary,
            "primary_cost_change": max(abs(c - primary[0]) for c in primary),
        }
    out["max_traj_change_c_vs_b"] = float((trajs["c"] - trajs["b"]).abs().max())
    out["max_traj_change_b_vs_a"] = float((trajs["b"] - trajs["a"]).abs().max())
    out["_trajs"] = trajs
    return out


def _state_costs(xs: Sequence[torch.Tensor], Q: torch.Tensor, mu: torch.Tensor) -> list[torch.Tensor]:
    return [(x - mu) @ Q @ (x - mu) for x in xs]


# ---------------------------------------------------------------------------------------------
# Fig. 5.3
# ---------------------------------------------------------------------------------------------


def fig53(T: int = 50, k: int = 5, dt: float = 0.1, r: float = 1.0,
          deltas: Sequence[float] = (1.0, 0.1, 0.01, 0.001)) -> dict:  # fmt: skip
    """Nullspace vs δ-weighted secondary cost (Fig. 5.3)."""
    A, B = double_integrator(2, dt)
    Sx, Su = transfer_matrices(A, B, horizon=T)
    x0 = torch.zeros(4, dtype=DT)
    sigma = 0.1  # the variance circles: precision 1/σ² on the position
    W = _pos_precision(torch.eye(2, dtype=DT) / sigma**2)
    goal = torch.tensor([2.0, 0.0], dtype=DT)
    via = torch.tensor([1.5, 1.5], dtype=DT)
    QG, muG = _stack(T, 4, [(T, W, _state(goal))])
    QV, muV = _stack(T, 4, [(T - k, W, _state(via))])
    R = r * torch.eye(Su.shape[-1], dtype=DT)

    def errs(x):
        X = torch.cat([x0, x]).reshape(T + 1, 4)
        return {"goal_error": float((X[T, :2] - goal).norm()),
                "via_error": float((X[T - k, :2] - via).norm()),
                "primary_cost": float((x - muG) @ QG @ (x - muG)),
                "secondary_cost": float((x - muV) @ QV @ (x - muV))}, X  # fmt: skip

    ns = nullspace_lqt(Sx, Su, x0, [QG, QV], [muG, muV], R)
    prim_only, X1 = errs(ns.x_levels[0])
    nsm, Xn = errs(ns.x)
    weighted, Xw = {}, {}
    for d in deltas:
        # standard formulation: min c_G + δ c_V + ‖u‖²_R (one batch LQT, level 1 of nullspace_lqt)
        # (QG + δQV)(μG + μV) = QG μG + δ QV μV since the two tasks live on different time steps
        w = nullspace_lqt(Sx, Su, x0, [QG + d * QV], [muG + muV], R)
        weighted[str(d)], Xw[str(d)] = errs(w.x)
    return {"T": T, "k": k, "dt": dt, "r": r, "sigma": sigma, "goal": goal, "via": via,
            "primary_only": prim_only, "nullspace": nsm, "weighted": weighted,
            "_trajs": {"primary": X1, "nullspace": Xn,
                       **{f"delta={d}": X for d, X in Xw.items()}}}  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Fig. 5.6
# ---------------------------------------------------------------------------------------------


def _closed_loop(A, B, K, k, x0, w):
    """Roll out ``u = K x + k`` on ``x_{t+1} = A x_t + B u_t + w_{t+1}``
    (:class:`~anticipatory.control.feedback.FeedbackLaw`).

    Args: K ``(N nu, N nx)`` lower block triangular, k ``(N nu,)``, x0 ``(S, nx)``, w ``(S, N, nx)``
    (``w[:, 0]`` unused). Returns x ``(S, N, nx)``, u ``(S, N, nu)``.
    """
    nx, nu = B.shape
    return FeedbackLaw(K, k, nx, nu).rollout(A, B, x0, w=w[:, 1:])


def fig56(T: int = 100, dt: float = 0.1, n_runs: int = 10, noise: float = 0.01, init_std: float = 0.3,
          r: float = 1e-2, prec: float = 1e2, seed: int = 0) -> dict:  # fmt: skip
    """eSLS nullspace controller from ``n_runs`` initial positions with process noise (Fig. 5.6)."""
    s = T / 100.0  # the thesis's time steps 20, 30, 40, 50, 70, 100 scaled to the horizon
    t20, t30, t40, t50, t70 = (round(a * s) for a in (20, 30, 40, 50, 70))
    N = T + 1  # stacked time steps x_0..x_T (anticipatory.control.sls convention)
    A, B = double_integrator(2, dt)
    Sx, Su = stacked_transfer_matrices(A, B, horizon=N)
    nx = 4
    green40 = torch.tensor([1.0, 1.5], dtype=DT)
    green70 = torch.tensor([2.5, -0.5], dtype=DT)
    goal = torch.tensor([3.5, 0.5], dtype=DT)
    purple30 = torch.tensor([0.0, 1.6], dtype=DT)
    purple70 = torch.tensor([2.0, 1.0], dtype=DT)
    Wp = _pos_precision(prec * torch.eye(2, dtype=DT))
    terms1 = [
        Viapoint(t40, _state(green40), Wp),
        Viapoint(t70, _state(green70), Wp),
        Correlation(t20, t50, Wp),  # ‖p_20 - p_50‖² (4.13)
        Viapoint(T, _state(goal), prec * torch.eye(4, dtype=DT)),
    ]
    terms2 = [Viapoint(t30, _state(purple30), Wp), Viapoint(t70, _state(purple70), Wp)]
    Q1, q1 = build_precision(N, nx, terms1)
    Q2, q2 = build_precision(N, nx, terms2)
    # stacked references μ with Q μ = q (the correlation has no offset, so it needs no reference)
    _, mu1 = _stack(N, nx, [(t40, Wp, _state(green40)), (t70, Wp, _state(green70)),
                            (T, Wp, _state(goal))], offset=0)  # fmt: skip
    _, mu2 = _stack(N, nx, [(t30, Wp, _state(purple30)), (t70, Wp, _state(purple70))], offset=0)
    assert torch.allclose(Q1 @ mu1, q1) and torch.allclose(Q2 @ mu2, q2)  # same linear terms
    R = r * torch.eye(Su.shape[-1], dtype=DT)
    sigma_w = torch.full((N * nx,), noise, dtype=DT)
    sigma_w[:nx] = init_std
    t0 = time.perf_counter()
    res = nullspace_sls(Sx, Su, Q1, mu1, Q2, mu2, R, state_dim=nx, sigma_w=sigma_w, adaptation=True)
    solve_time = time.perf_counter() - t0
    # fast adaptation (Section 5.4): a new secondary viapoint changes only k, by matrix-vector products
    _, mu2_new = _stack(N, nx, [(t30, Wp, _state(purple30 + torch.tensor([0.4, -0.3], dtype=DT))),
                                (t70, Wp, _state(purple70))], offset=0)  # fmt: skip
    t0 = time.perf_counter()
    k_adapt = res.adapt(mu1, mu2_new)
    adapt_time = time.perf_counter() - t0
    t0 = time.perf_counter()
    k_resolve = nullspace_sls(Sx, Su, Q1, mu1, Q2, mu2_new, R, state_dim=nx).k
    resolve_time = time.perf_counter() - t0
    K1 = feedback_from_responses(res.Phi_x1, res.Phi_u1)
    k1 = res.d_u1 - K1 @ (Su @ res.d_u1)
    g = torch.Generator().manual_seed(seed)
    x0 = torch.zeros(n_runs, nx, dtype=DT)
    x0[:, :2] = init_std * torch.randn(n_runs, 2, generator=g, dtype=DT)
    w = noise * torch.randn(n_runs, N, nx, generator=g, dtype=DT)
    X1, _ = _closed_loop(A, B, K1, k1, x0, w)
    Xn, _ = _closed_loop(A, B, res.K, res.k, x0, w)

    def stats(X):
        d = lambda tt, p: (X[:, tt, :2] - p).norm(dim=-1)  # noqa: E731
        return {
            "dist_green40": d(t40, green40), "dist_green70": d(t70, green70),
            "dist_p20_p50": (X[:, t20, :2] - X[:, t50, :2]).norm(dim=-1),
            "goal_error": (X[:, T] - _state(goal)).norm(dim=-1),
            "dist_purple30": d(t30, purple30), "dist_purple70": d(t70, purple70),
        }  # fmt: skip

    s1, sn = stats(X1), stats(Xn)
    summary = {
        ctrl: {key: {"mean": float(v.mean()), "std": float(v.std()), "max": float(v.max())}
               for key, v in st.items()}
        for ctrl, st in (("primary", s1), ("nullspace", sn))
    }  # fmt: skip
    return {
        "T": T, "dt": dt, "n_runs": n_runs, "noise": noise, "init_std": init_std, "r": r, "prec": prec,
        "times": {"t20": t20, "t30": t30, "t40": t40, "t50": t50, "t70": t70},
        "expected_primary_cost": {"primary": float(res.primary_cost_1), "nullspace": float(res.primary_cost)},
        "expected_secondary_cost": {"primary": float(res.secondary_cost_1),
                                    "nullspace": float(res.secondary_cost)},
        "controller_solve_time_s": solve_time, "summary": summary,
        "adaptation": {"time_s": adapt_time, "resolve_time_s": resolve_time,
                       "speedup": resolve_time / max(adapt_time, 1e-12),
                       "max_abs_diff_k": float((k_adapt - k_resolve).abs().max())},
        "targets": {"green40": green40, "green70": green70, "goal": goal, "purple30": purple30,
                    "purple70": purple70},
        "_trajs": {"primary": X1, "nullspace": Xn,
                   "plan_primary": res.d_x1.reshape(N, nx), "plan_nullspace": res.d_x.reshape(N, nx)},
    }  # fmt: skip


# ---------------------------------------------------------------------------------------------
# plotting and main
# ---------------------------------------------------------------------------------------------


def _plot(r52: dict, r53: dict, r56: dict):
    use_agg()
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse

    fig, axes = plt.subplots(2, 3, figsize=(15, 9.5))
    t = r52["t"]
    for ax, key, title in zip(axes[0], "abc", ("(a) V1 > V2", "(b) V1 > V2 > V3", "(c) V1 > V2 > V3 > V4")):
        X = r52["_trajs"][key].numpy()
        c, d = r52["line_point"].numpy(), r52["line_dir"].numpy()
        ang = math.degrees(math.atan2(d[1], d[0]))
        ax.add_patch(Ellipse(c, 4.0, 0.03, angle=ang, color="k", alpha=0.3, label="V1: line viapoint at T/2"))
        ax.add_patch(Ellipse(r52["V2"].numpy(), 0.1, 0.1, color="tab:pink", alpha=0.6, label="V2 at t"))
        if key in "bc":
            ax.add_patch(Ellipse(r52["V3"].numpy(), 0.1, 0.1, color="tab:purple", alpha=0.6, label="V3 at t+1"))
        if key == "c":
            ax.add_patch(Ellipse(r52["V4"].numpy(), 0.1, 0.1, color="c", alpha=0.6, label="V4 at t+1"))
        p = r52["projection_V2_on_line"].numpy()
        ax.plot([r52["V2"][0], p[0]], [r52["V2"][1], p[1]], "--", color="gray", label="V2 projected on V1")
        ax.plot(X[:, 0], X[:, 1], "k.-", ms=3, lw=1, label="nullspace LQT path")
        ax.plot(X[t, 0], X[t, 1], "o", mfc="none", mec="tab:red", ms=8, label="$p_t$")
        ax.plot(X[t + 1, 0], X[t + 1, 1], "s", mfc="none", mec="tab:blue", ms=8, label="$p_{t+1}$")
        ax.plot(0, 0, "kx", ms=10, label="start")
        g = r52["goal"].numpy()
        ax.plot(g[0], g[1], "g*", ms=12, label="goal")
        ax.set_title(f"Fig. 5.2{title}")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_aspect("equal")
        ax.legend(loc="upper left", fontsize=6)
    ax = axes[1, 0]
    for name, X in r53["_trajs"].items():
        X = X.numpy()
        style = "k-" if name == "nullspace" else ("k:" if name == "primary" else "--")
        label = {"nullspace": "nullspace", "primary": "primary task only"}.get(name, name.replace("delta", "δ"))
        ax.plot(X[:, 0], X[:, 1], style, lw=2 if name == "nullspace" else 1, label=label)
    s = r53["sigma"]
    ax.add_patch(Ellipse(r53["goal"].numpy(), 2 * s, 2 * s, color="g", alpha=0.4, label="goal $G_T$ (σ circle)"))
    ax.add_patch(Ellipse(r53["via"].numpy(), 2 * s, 2 * s, color="orange", alpha=0.4,
                         label="viapoint $V_{T-k}$ (σ circle)"))  # fmt: skip
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.legend(fontsize=7)
    ax.set_title("Fig. 5.3: nullspace vs δ-weighted")
    for ax, key in zip(axes[1, 1:], ("primary", "nullspace")):
        X = r56["_trajs"][key].numpy()
        for i in range(X.shape[0]):
            ax.plot(X[i, :, 0], X[i, :, 1], color="tab:orange" if key == "primary" else "k", lw=0.8, alpha=0.8,
                    label=f"{key} controller runs" if i == 0 else None)  # fmt: skip
        tg = r56["targets"]
        for n_, c_, lab in (
            ("green40", "g", "primary: viapoints t = 40, 70 and goal t = 100"),
            ("green70", "g", None),
            ("goal", "g", None),
            ("purple30", "m", "secondary: viapoints t = 30, 70"),
            ("purple70", "m", None),
        ):
            ax.plot(tg[n_][0], tg[n_][1], "x", color=c_, ms=12, mew=3, label=lab)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.legend(fontsize=6, loc="lower left")
        ax.set_aspect("equal")
        ax.set_title(f"Fig. 5.6: {key} controller, {X.shape[0]} runs")
    fig.tight_layout()
    return fig


def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)
    t0 = time.perf_counter()
    r52 = fig52(T=50)
    r53 = fig53(T=50)
    r56 = fig56(T=50 if args.quick else 100, dt=0.2 if args.quick else 0.1, n_runs=10, seed=args.seed)
    metrics = {
        "fig5_2": {k: v for k, v in r52.items() if not k.startswith("_")},
        "fig5_3": {k: v for k, v in r53.items() if not k.startswith("_")},
        "fig5_6": {k: v for k, v in r56.items() if not k.startswith("_")},
        "quick": bool(args.quick),
        "seed": args.seed,
    }
    metrics["runtime_s"] = time.perf_counter() - t0
    save_results(args.out, NAME, metrics, _plot(r52, r53, r56))
    return metrics


if __name__ == "__main__":
    main()
