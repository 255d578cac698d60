"""DS-MIP: the mixed-integer baseline of Section 6.1.6 (Figs. 6.1-6.2), CasADi + Bonmin.

The thesis: "planar pushing tasks are often formulated as Mixed-Integer Programming (MIP) problems
[107, 114, 108]. To compare with our method, we use demonstrations as the initialization for MIP as
well, which is called as DS-MIP. CasADi [115] with the Bonmin solver [116] [is] used", and reports
that DS-MIP "can almost get the same result as DS-DDP but needs 10 times more time".

The thesis gives no formulation; this is the standard hybrid one (Hogan & Rodriguez 2016, [107])
on exactly the model DS-DDP plans with (:func:`anticipatory.control.dynamics.pusher_slider_xdot`, explicit
Euler, the same ``dt`` and horizon) and exactly DS-DDP's cost (6.6)
(:meth:`anticipatory.control.pushing.DemoGuidedPushing.cost_ds` / ``terminal``):

* decision variables: states ``x_0..x_T`` (7), controls ``u_0..u_{T-1}`` (2), and per step 13 binary
  mode indicators ``w_{t,k}`` -- sticking / sliding up / sliding down on each of the 4 faces, and
  separation -- with ``Σ_k w_{t,k} = 1`` (SOS1), plus 4 binaries ``s_{t,g}`` for the separation's
  non-penetration disjunction;
* dynamics ``x_{t+1} = x_t + dt Σ_k w_{t,k} g_k(x_t, u_t)``, ``g_k`` the mode's smooth vector field
  (Eq. A.3 with the face fixed);
* mode consistency by big-M inequalities (Table A.1): a contact mode on face ``f`` needs the pusher
  touching that face (``-p_x ≤ r_s + r_p + tol``, ``|p_y| ≤ r_s``), that face the closest one,
  ``v_n ≥ 0``, and the velocity inside (sticking) / above (sliding up) / below (sliding down) the
  motion cone; separation needs the pusher outside the inflated square along some face normal
  (``p_x^g ≤ -(r_s + r_p) + tol`` for a ``g`` with ``s_{t,g} = 1``; this is the usual non-penetration
  constraint, slightly stricter than Table A.1's "not touching or not pushing");
* initial guess (the "DS" of DS-MIP): the retrieved demonstration's states, controls and modes
  (k-NN, Eq. 6.4), as DS-DDP's ``u⁰ = ũ``.

Bonmin's B-BB (NLP-based branch and bound, Ipopt relaxations) runs with a wall-clock limit per
target (``--time-limit``). Bonmin checks the limit only now and then: measured on the loaded 2-core
machine at T = 30, 298 s for a 20 s limit, the root relaxation alone (Ipopt) 3.3 s. The result is
the best integer-feasible point it found (or none), its final-pose error, and the time. Bonmin's
default B-Hyb (outer approximation, exact only for convex MINLPs) reports this nonconvex problem
infeasible although the DS initial guess is feasible (measured), so B-BB is used. The same
targets are solved by DS-DDP (the library's iLQR, :func:`anticipatory.control.pushing.plan_push`) in the same run.

Run: ``python -m anticipatory.experiments.pushing.mip [--quick] [--out DIR] [--targets 10] [--time-limit S]``
(needs ``pip install -e ".[peers]"`` for casadi); writes ``DIR/push_mip.json`` and ``.png``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import numpy as np
import torch

from anticipatory.control.dynamics import contact_motion
from anticipatory.experiments.common import experiment_parser, save_results, single_threaded, use_agg

__all__ = ["NAME", "MODES", "build_ds_mip", "solve_ds_mip", "main"]

NAME = "push_mip"
#: (face, mode) of the 13 binaries per step; mode 0 sticking, 1 sliding up, 2 sliding down; face
#: None is separation.
MODES: tuple[tuple[int | None, int], ...] = tuple((f, j) for f in range(4) for j in range(3)) + ((None, 3),)


def _face_frame(x, face: int):
    """``cos θ_f, sin θ_f``, the pusher position ``p_x, p_y`` and velocity ``v_n, v_t`` in face ``face``'s frame."""
    th_f = face * math.pi / 2
    cf, sf = math.cos(th_f), math.sin(th_f)
    return cf, sf, cf * x[3] + sf * x[4], -sf * x[3] + cf * x[4], cf * x[5] + sf * x[6], -sf * x[5] + cf * x[6]


def _mode_field(ca, x, u, face: int | None, mode: int, params):
    """The vector field ``g_k(x, u)`` (7,) of one (face, mode) in CasADi (as pusher_slider_xdot)."""
    if face is None:
        return ca.vertcat(0, 0, 0, x[5], x[6], u[0], u[1])
    cf, sf, _, p_y, v_n, v_t = _face_frame(x, face)
    g_up, g_dn, yc = _cone(ca, p_y, params)
    w_t = (v_t, g_up * v_n, g_dn * v_n)[mode]
    out = contact_motion(v_n, w_t, v_n, v_t, yc, cf, sf, ca.cos(x[2]), ca.sin(x[2]), params)
    return ca.vertcat(*out, u[0], u[1])


def _cone(ca, p_y, params):
    """Motion-cone edges (Eqs. A.1-A.2, :func:`anticipatory.control.dynamics.motion_cone`) and the clamped y_c."""
    mu, c2, xc = params.mu_p, params.c**2, -params.r_s
    yc = ca.fmin(ca.fmax(p_y, -params.r_s), params.r_s)
    g_up = (mu * c2 - xc * yc + mu * xc**2) / (c2 + yc**2 - mu * xc * yc)
    g_dn = (-mu * c2 - xc * yc - mu * xc**2) / (c2 + yc**2 + mu * xc * yc)
    return g_up, g_dn, yc


def build_ds_mip(prob, target: np.ndarray, demo: int, x0: np.ndarray, big_m: float = 2.0) -> dict:
    """The DS-MIP of one target as a CasADi NLP dict with the discrete flags and the DS initial guess.

    Args:
        prob: :class:`anticipatory.control.pushing.DemoGuidedPushing` (demonstrations, dt, horizon, weights).
        target: ``(3,)`` slider pose; demo: index of the retrieved demonstration; x0: ``(7,)``.

    Returns:
        ``{"nlp", "discrete", "x0", "lbx", "ubx", "lbg", "ubg", "unpack"}`` for ``ca.nlpsol``.
    """
    import casadi as ca

    from anticipatory.control.dynamics import contact_face, pusher_slider_mode

    T, dt, pr, cfg = prob.T, prob.dt, prob.params, prob.config
    nk = len(MODES)
    Xs = ca.SX.sym("x", 7, T + 1)
    Us = ca.SX.sym("u", 2, T)
    Ws = ca.SX.sym("w", nk, T)
    Ss = ca.SX.sym("s", 4, T)
    g, lbg, ubg = [], [], []

    def add(expr, lo, hi):
        g.append(expr)
        lbg.append(lo)
        ubg.append(hi)

    add(Xs[:, 0] - x0, [0.0] * 7, [0.0] * 7)
    reach = pr.r_s + pr.r_p
    u_l = np.asarray(cfg.u_l)
    cost = 0
    for t in range(T):
        x, u, w, s = Xs[:, t], Us[:, t], Ws[:, t], Ss[:, t]
        xdot = sum(w[k] * _mode_field(ca, x, u, f, j, pr) for k, (f, j) in enumerate(MODES))
        add(Xs[:, t + 1] - (x + dt * xdot), [0.0] * 7, [0.0] * 7)
        add(ca.sum1(w), 1.0, 1.0)
        frames = [_face_frame(x, f) for f in range(4)]
        cones = [_cone(ca, fr[3], pr) for fr in frames]
        p_x = [fr[2] for fr in frames]
        for k, (f, j) in enumerate(MODES):
            off = big_m * (1 - w[k])
            if f is None:
                continue
            _, _, _, p_y, v_n, v_t = frames[f]
            g_up, g_dn, _ = cones[f]
            add(-p_x[f] - (reach + pr.contact_tol) - off, -ca.inf, 0.0)  # touching
            add(ca.fabs(p_y) - pr.r_s - off, -ca.inf, 0.0)  # on the face
            add(-v_n - off, -ca.inf, 0.0)  # pushing
            for h in range(4):
                if h != f:  # face f is the closest one: depth_h ≤ depth_f with depth = -p_x
                    add(-p_x[h] + p_x[f] - off, -ca.inf, 0.0)
            if j == 0:
                add(v_t - g_up * v_n - off, -ca.inf, 0.0)
                add(g_dn * v_n - v_t - off, -ca.inf, 0.0)
            elif j == 1:
                add(g_up * v_n - v_t - off, -ca.inf, 0.0)
            else:
                add(v_t - g_dn * v_n - off, -ca.inf, 0.0)
        # separation: outside the inflated square along some face normal
        add(ca.sum1(s) - w[nk - 1], 0.0, ca.inf)
        for h in range(4):
            add(p_x[h] + reach - pr.contact_tol - big_m * (1 - s[h]), -ca.inf, 0.0)
        cut = ca.fmax(u - u_l, 0) - ca.fmax(-u - u_l, 0)  # f^cut of (6.6)
        cost = cost + cfg.R * ca.sumsqr(u) + cfg.K * ca.sumsqr(cut)
    qt = prob.QT[demo].numpy()
    mu_T = np.concatenate([np.asarray(target, dtype=float), prob.X[demo, -1, 3:].numpy()])
    cost = cost + ca.sum1(qt * (mu_T - Xs[:, T]) ** 2)  # c_re of (6.6)

    z = ca.vertcat(ca.vec(Xs), ca.vec(Us), ca.vec(Ws), ca.vec(Ss))
    nx, nu, nw = 7 * (T + 1), 2 * T, nk * T
    discrete = [False] * (nx + nu) + [True] * (nw + 4 * T)
    # Initial guess: the demonstration, its modes and faces (Table A.1 on the demonstrated states).
    Xd, Ud = prob.X[demo].numpy(), prob.U[demo].numpy()
    xt = torch.as_tensor(Xd[:-1])
    modes = pusher_slider_mode(xt, pr).numpy()
    faces = contact_face(xt[:, 3:5], pr).numpy()
    W0 = np.zeros((nk, T))
    S0 = np.zeros((4, T))
    for t in range(T):
        k = nk - 1 if modes[t] == 3 else MODES.index((int(faces[t]), int(modes[t])))
        W0[k, t] = 1.0
        S0[int(faces[t]), t] = 1.0 if modes[t] == 3 else 0.0
    guess = np.concatenate([Xd.T.reshape(-1, order="F"), Ud.T.reshape(-1, order="F"), W0.reshape(-1, order="F"),
                            S0.reshape(-1, order="F")])  # fmt: skip
    lbx = np.concatenate([np.tile([-1, -1, -50, -0.5, -0.5, -1, -1], T + 1), np.full(nu, -10.0), np.zeros(nw + 4 * T)])
    ubx = np.concatenate([np.tile([1, 1, 50, 0.5, 0.5, 1, 1], T + 1), np.full(nu, 10.0), np.ones(nw + 4 * T)])

    def unpack(zv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        zv = np.asarray(zv).reshape(-1)
        return zv[:nx].reshape(T + 1, 7), zv[nx : nx + nu].reshape(T, 2)

    return {"nlp": {"x": z, "f": cost, "g": ca.vertcat(*g)}, "discrete": discrete, "x0": guess,
            "lbx": lbx, "ubx": ubx, "lbg": np.concatenate([np.atleast_1d(v) for v in lbg]),
            "ubg": np.concatenate([np.atleast_1d(v) for v in ubg]), "unpack": unpack}  # fmt: skip


def solve_ds_mip(prob, target: np.ndarray, demo: int, x0: np.ndarray, time_limit: float) -> dict:
    """Bonmin (B-BB) on :func:`build_ds_mip`; returns the best point's final pose, cost, status, times."""
    import casadi as ca

    from anticipatory.control.dynamics import pusher_slider_step

    t0 = time.perf_counter()
    mip = build_ds_mip(prob, target, demo, x0)
    t_build = time.perf_counter() - t0
    opts = {"discrete": mip["discrete"], "print_time": False, "bonmin.time_limit": float(time_limit),
            "bonmin.algorithm": "B-BB", "bonmin.print_level": 0, "bonmin.bb_log_level": 0,
            "bonmin.nlp_log_level": 0}  # fmt: skip
    solver = ca.nlpsol("ds_mip", "bonmin", mip["nlp"], opts)
    t1 = time.perf_counter()
    sol = solver(x0=mip["x0"], lbx=mip["lbx"], ubx=mip["ubx"], lbg=mip["lbg"], ubg=mip["ubg"])
    t_solve = time.perf_counter() - t1
    stats = solver.stats()
    X, U = mip["unpack"](sol["x"].full())
    # The plan's controls rolled out through the library's hybrid model (what DS-DDP is judged on).
    x = torch.as_tensor(x0, dtype=torch.float64)
    with torch.no_grad():
        for t in range(U.shape[0]):
            x = pusher_slider_step(x, torch.as_tensor(U[t]), prob.dt, prob.params)
    g = np.asarray(sol["g"].full()).reshape(-1)
    viol = float(np.max(np.concatenate([mip["lbg"] - g, g - mip["ubg"], [0.0]])))
    return {"status": str(stats.get("return_status")), "success": bool(stats.get("success", False)),
            "time_build_s": t_build, "time_solve_s": t_solve, "cost": float(sol["f"]),
            "final_pose_mip": X[-1, :3].tolist(), "final_pose_rollout": x[:3].tolist(),
            "max_constraint_violation": viol}  # fmt: skip


def _errors(pose: Sequence[float], target: np.ndarray) -> list[float]:
    from anticipatory.control.pushing import pose_errors

    p = torch.as_tensor(np.asarray(pose, dtype=float)[None], dtype=torch.float64)
    return pose_errors(p, torch.as_tensor(np.asarray(target, dtype=float)[None]))[0].tolist()


@single_threaded
def main(argv: Sequence[str] | None = None) -> dict:
    from tqdm.auto import tqdm

    from anticipatory.control.pushing import DemoGuidedPushing, initial_state, knn_retrieve, plan_push
    from anticipatory.experiments.pushing.demos import DEMO_PATH, load_demos
    from anticipatory.experiments.pushing.evaluation import sample_targets

    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--targets", type=int, default=10, help="random targets (Fig. 6.1/6.2: 10)")
    parser.add_argument("--time-limit", type=float, default=600.0, help="Bonmin wall-clock limit per target (s)")
    parser.add_argument("--ddp-iters", type=int, default=30, help="DS-DDP iLQR iterations (push_ddp's 30)")
    parser.add_argument("--horizon", type=int, default=None,
                        help="truncate the demonstrations to their first H steps and aim 1 cm / 1 cm / 3 "
                             "deg beyond where demonstration 0 is then (a small smoke test; --quick: 4)")  # fmt: skip
    args = parser.parse_args(argv)
    if args.quick:
        args.targets, args.time_limit, args.ddp_iters, args.horizon = 1, 10.0, 3, args.horizon or 4
    demos = load_demos(DEMO_PATH)
    if args.horizon is not None:
        from anticipatory.control.pushing import PushDemo

        H = int(args.horizon)
        demos = [PushDemo(d.x[: H + 1].clone(), d.u[:H].clone(), d.dt) for d in demos]
    prob = DemoGuidedPushing(demos)
    if args.horizon is not None:
        off = torch.tensor([0.01, 0.01, math.radians(3)], dtype=torch.float64)
        targets = (prob.keys[:1] + off).expand(args.targets, 3).clone()
    else:
        targets = sample_targets(args.targets, args.seed)  # push_ddp's targets (its first n)
    demo_index = knn_retrieve(prob.keys, targets)[0][:, 0]
    x0 = initial_state(params=prob.params).numpy()
    ddp = plan_push(targets, prob, "ds", max_iter=args.ddp_iters)
    ddp_err = [_errors(p, t) for p, t in zip(ddp.x[:, -1, :3].tolist(), targets.numpy())]
    rows = []
    for i in tqdm(range(args.targets), desc="DS-MIP (Bonmin)"):
        tgt, j = targets[i].numpy(), int(demo_index[i])
        r = solve_ds_mip(prob, tgt, j, x0, args.time_limit)
        demo_err = _errors(prob.X[j, -1, :3].tolist(), tgt)
        rows.append({"target": tgt.tolist(), "demo": j, **r, "errors_rollout": _errors(r["final_pose_rollout"], tgt),
                     "errors_mip": _errors(r["final_pose_mip"], tgt), "errors_initial_guess": demo_err,
                     "ds_ddp_errors": ddp_err[i]})  # fmt: skip

    def norm_xy(e):
        return float(math.hypot(e[0], e[1]))

    t_ddp = ddp.time_s / args.targets
    t_mip = float(np.mean([r["time_build_s"] + r["time_solve_s"] for r in rows]))
    metrics = {
        "quick": args.quick, "horizon": prob.T, "dt": prob.dt, "binaries_per_target": prob.T * (len(MODES) + 4),
        "time_limit_s": args.time_limit, "ds_ddp_iterations": args.ddp_iters, "rows": rows,
        "ds_ddp_time_per_target_s": t_ddp, "ds_mip_time_per_target_s": t_mip,
        "time_ratio_mip_over_ddp": t_mip / t_ddp,
        "ds_mip_solved": sum(r["success"] for r in rows),
        "xy_error_cm_ds_ddp_mean": 100 * float(np.mean([norm_xy(r["ds_ddp_errors"]) for r in rows])),
        "xy_error_cm_ds_mip_mean": 100 * float(np.mean([norm_xy(r["errors_rollout"]) for r in rows])),
        "xy_error_cm_initial_mean": 100 * float(np.mean([norm_xy(r["errors_initial_guess"]) for r in rows])),
        "thesis": "DS-MIP almost the same result as DS-DDP, about 10x the time (Figs. 6.1-6.2)",
    }  # fmt: skip
    use_agg()
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 2, figsize=(11, 4.2))
    idx = np.arange(len(rows))
    axs[0].bar(idx - 0.2, [t_ddp] * len(rows), 0.4, label="DS-DDP (batch time / targets)")
    axs[0].bar(idx + 0.2, [r["time_build_s"] + r["time_solve_s"] for r in rows], 0.4,
               label=f"DS-MIP, Bonmin (limit {args.time_limit:.0f} s)")  # fmt: skip
    axs[0].set_xlabel("target index")
    axs[0].set_ylabel("solve time [s]")
    axs[0].set_yscale("log")
    axs[0].legend(fontsize=8)
    axs[0].set_title("cf. Fig. 6.2: solving time")
    for key, lab, mk in (("errors_initial_guess", "demonstration (initial guess)", "k_"),
                         ("ds_ddp_errors", "DS-DDP", "o"), ("errors_rollout", "DS-MIP (rolled out)", "s")):  # fmt: skip
        axs[1].plot(idx, [100 * norm_xy(r[key]) for r in rows], mk, ms=9, label=lab)
    axs[1].set_xlabel("target index")
    axs[1].set_ylabel("final x-y error [cm]")
    axs[1].set_yscale("log")
    axs[1].legend(fontsize=8)
    axs[1].set_title("reaching error after the solve")
    fig.suptitle(f"Section 6.1.6: DS-MIP (CasADi + Bonmin) vs DS-DDP, T = {prob.T}")
    fig.tight_layout()
    save_results(args.out, NAME, metrics, fig)
    print(f"{NAME}: DS-DDP {t_ddp:.1f} s/target, xy error {metrics['xy_error_cm_ds_ddp_mean']:.2f} cm | DS-MIP "
          f"{t_mip:.1f} s/target ({metrics['ds_mip_solved']}/{len(rows)} solved within {args.time_limit:.0f} s), "
          f"xy error {metrics['xy_error_cm_ds_mip_mean']:.2f} cm | ratio {metrics['time_ratio_mip_over_ddp']:.1f}x")
    return metrics


if __name__ == "__main__":
    main()
