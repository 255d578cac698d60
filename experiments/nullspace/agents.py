"""Nullspace structure in robot tasks (thesis Figs. 5.4 and 5.5, Section 5.3.2).

- **Fig. 5.4**: two point-mass agents (a joint 2D double integrator, state ``[p_a, p_b, v_a, v_b]``).
  Primary: each agent reaches its goal with zero velocity at ``T``. Secondary: the two agents meet
  at ``T/2`` (the relative cost ``‖p_a - p_b‖²`` at ``T/2``). Both are encoded in a nullspace eSLS
  feedback controller (5.14–5.17); during execution circular obstacles push the agents out of
  their discs (a state perturbation), and the controller — feedback with memory — shifts the
  meeting position instead of giving up the meeting, while still reaching both goals.
- **Fig. 5.5**: a planar 4-DoF arm controlled by joint accelerations over ``T`` steps
  (8-D state). Primary (nullspace LQT level 1): the full joint state at ``T/2`` (pick the cup)
  and at ``T`` (place it), 16 DoF in total. Secondary: hold a 90° angle with each of the last two
  joints after the pick, ``q_3 = q_4 = 90°`` for ``T/2 < t < T`` (2 DoF per step; the thesis's "90
  degree angle with its last 2 joints" read as both joint angles, which is what makes it 2 DoF
  per time step). The pick/place configurations come from the task-priority IK of Section 5.1
  (:func:`anticipatory.control.nullspace.hierarchical_ik`: end-effector position first, a rest posture
  second). Expected: the angles are held only where this does not conflict with the pick and
  place states. The same hierarchy with task-space pick/place costs (nonlinear kinematics) is
  also solved by the bilevel hierarchical iLQR of Section 5.5.

Run: ``python -m anticipatory.experiments.nullspace.agents [--quick] [--out DIR] [--seed N]``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence

import torch

from anticipatory.control.dynamics import double_integrator, planar_arm_fk
from anticipatory.control.feedback import FeedbackLaw
from anticipatory.control.lqt import transfer_matrices
from anticipatory.control.nullspace import bilevel_hierarchical_ilqr, hierarchical_ik, nullspace_lqt, nullspace_sls
from anticipatory.control.sls import feedback_from_responses, stacked_transfer_matrices
from anticipatory.experiments.common import experiment_parser, save_results, use_agg

__all__ = ["main", "two_agents", "planar_arm"]

NAME = "nullspace_agents"
DT = torch.float64


# ---------------------------------------------------------------------------------------------
# Fig. 5.4: two agents meeting at T/2
# ---------------------------------------------------------------------------------------------


def _rollout_obstacles(A, B, K, k, x0, obstacles, n_steps):
    """Closed loop ``u_t = Σ_{s≤t} K_{ts} x_s + k_t`` (SLS controller with memory) for two agents.

    After each step an agent inside an obstacle disc is pushed back to its boundary and its
    inward velocity is removed; the push is the disturbance ``w_{t+1}`` of (4.1) (the ``project``
    hook of :meth:`~anticipatory.control.feedback.FeedbackLaw.rollout`).
    Returns the states ``(N, 8)`` and the number of pushes.
    """
    nx, nu = B.shape
    if K.shape[-2] != n_steps * nu:
        raise ValueError(f"K must have {n_steps} time steps, got shape {tuple(K.shape)}")
    pushes = 0

    def push_out(t, x):
        nonlocal pushes
        x = x.clone()
        for agent in range(2):
            p, v = x[2 * agent : 2 * agent + 2], x[4 + 2 * agent : 4 + 2 * agent + 2]
            for c, rad in obstacles:
                d = p - c
                dist = float(d.norm())
                if dist < rad:
                    n = d / max(dist, 1e-12)
                    x[2 * agent : 2 * agent + 2] = c + rad * n
                    vn = float(v @ n)
                    if vn < 0:
                        x[4 + 2 * agent : 4 + 2 * agent + 2] = v - vn * n
                    pushes += 1
        return x

    xs, _ = FeedbackLaw(K, k, nx, nu).rollout(A, B, x0, project=push_out)
    return xs, pushes


def two_agents(T: int = 50, dt: float = 0.1, r: float = 1e-2, prec: float = 1e3) -> dict:
    """Two agents with a primary goal task and a secondary meeting task (Fig. 5.4)."""
    N = T + 1
    A, B = double_integrator(4, dt)  # state [p_a, p_b, v_a, v_b], control [u_a, u_b]
    nx, nu = 8, 4
    Sx, Su = stacked_transfer_matrices(A, B, horizon=N)
    start = torch.tensor([0.0, 0.0, 0.0, 2.0], dtype=DT)  # p_a, p_b
    goal = torch.tensor([4.0, 2.0, 4.0, 0.0], dtype=DT)
    Q1 = torch.zeros(N * nx, N * nx, dtype=DT)
    mu1 = torch.zeros(N * nx, dtype=DT)
    Q1[T * nx :, T * nx :] = prec * torch.eye(nx, dtype=DT)  # both goals, zero velocity
    mu1[T * nx : T * nx + 4] = goal
    tm = T // 2
    I2 = torch.eye(2, dtype=DT)
    W = torch.zeros(nx, nx, dtype=DT)
    W[:4, :4] = prec * torch.cat([torch.cat([I2, -I2], 1), torch.cat([-I2, I2], 1)], 0)  # ‖p_a - p_b‖²
    Q2 = torch.zeros(N * nx, N * nx, dtype=DT)
    Q2[tm * nx : (tm + 1) * nx, tm * nx : (tm + 1) * nx] = W
    mu2 = torch.zeros(N * nx, dtype=DT)
    R = r * torch.eye(N * nu, dtype=DT)
    t0 = time.perf_counter()
    res = nullspace_sls(Sx, Su, Q1, mu1, Q2, mu2, R, state_dim=nx)
    solve_time = time.perf_counter() - t0
    K1 = feedback_from_responses(res.Phi_x1, res.Phi_u1)
    k1 = res.d_u1 - K1 @ (Su @ res.d_u1)
    x0 = torch.cat([start, torch.zeros(4, dtype=DT)])
    nominal, _ = _rollout_obstacles(A, B, res.K, res.k, x0, [], N)
    # obstacles placed on the nominal paths before the meeting (they push both agents)
    pa, pb = nominal[:, :2], nominal[:, 2:4]
    obstacles = [
        (pa[tm // 3] + torch.tensor([0.05, -0.1], dtype=DT), 0.25),
        (pb[tm // 2] + torch.tensor([-0.1, -0.05], dtype=DT), 0.25),
    ]
    perturbed, n_push = _rollout_obstacles(A, B, res.K, res.k, x0, obstacles, N)
    primary_only, _ = _rollout_obstacles(A, B, K1, k1, x0, obstacles, N)

    def stats(X):
        meet = 0.5 * (X[tm, :2] + X[tm, 2:4])
        return {
            "meeting_distance": float((X[tm, :2] - X[tm, 2:4]).norm()),
            "meeting_point": meet,
            "goal_error_a": float((X[T, :2] - goal[:2]).norm()),
            "goal_error_b": float((X[T, 2:4] - goal[2:]).norm()),
            "final_speed": float(X[T, 4:].norm()),
        }

    s_nom, s_pert, s_prim = stats(nominal), stats(perturbed), stats(primary_only)

    # The same hierarchy by the bilevel hierarchical iLQR (5.19-5.26), KKT merit, from zero
    # controls: residuals of the stacked linear rollout, primary = both goals at rest at T,
    # secondary = the meeting at T/2, the same R. Quadratic costs, so it should stop after one
    # full step at the nullspace solution (up to how each method weighs R at the primary level).
    w = math.sqrt(prec)
    xs0 = Sx[:, :nx] @ x0  # Sx maps the stacked disturbance [x_0, w_1, ...]; here only x_0

    def g1(u):
        return w * ((xs0 + u @ Su.mT)[..., T * nx :] - mu1[T * nx :])

    def g2(u):
        X = xs0 + u @ Su.mT
        return w * (X[..., tm * nx : tm * nx + 2] - X[..., tm * nx + 2 : tm * nx + 4])

    t1 = time.perf_counter()
    il = bilevel_hierarchical_ilqr(g1, g2, torch.zeros(N * nu, dtype=DT), R, max_iter=50, ftol=1e-10, merit="kkt_l1")
    il_time = time.perf_counter() - t1
    X_il = (xs0 + Su @ il.u).reshape(N, nx)
    bilevel = {"converged": bool(il.converged), "iterations": il.iterations, "time_s": il_time,
               "primary_cost": float(il.primary_cost), "secondary_cost": float(il.secondary_cost),
               **{f"{k}": v for k, v in stats(X_il).items() if k != "meeting_point"},
               "max_abs_position_difference_to_nullspace_sls_nominal":
                   float((X_il[:, :4] - nominal[:, :4]).abs().max())}  # fmt: skip
    return {
        "T": T, "dt": dt, "r": r, "prec": prec, "obstacles": [(c, rad) for c, rad in obstacles],
        "n_pushes": n_push, "controller_solve_time_s": solve_time,
        "nominal": s_nom, "perturbed": s_pert, "primary_controller_perturbed": s_prim,
        "meeting_point_shift": float((s_pert["meeting_point"] - s_nom["meeting_point"]).norm()),
        "expected_primary_cost": {"primary": float(res.primary_cost_1), "nullspace": float(res.primary_cost)},
        "bilevel_ilqr_kkt_l1": bilevel,
        "_trajs": {"nominal": nominal, "perturbed": perturbed, "primary_only": primary_only, "bilevel_ilqr": X_il},
    }  # fmt: skip


# ---------------------------------------------------------------------------------------------
# Fig. 5.5: 4-DoF arm holding 90° with its last two joints as a secondary task
# ---------------------------------------------------------------------------------------------

LENGTHS = (1.0, 1.0, 0.6, 0.4)


def _ik(target: torch.Tensor, q_rest: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Task-priority IK (5.6–5.7): end-effector position, then a rest posture."""
    res = hierarchical_ik([lambda q: planar_arm_fk(q, lengths), lambda q: q], [target, q_rest], q_rest,
                          max_iter=200)  # fmt: skip
    if float(res.errors[0]) > 1e-6:
        raise RuntimeError(f"cup position {target.tolist()} not reached by IK (error {float(res.errors[0])})")
    return res.q


def planar_arm(
    T: int = 50,
    dt: float = 0.05,
    r: float = 1e-3,
    prec: float = 1e4,
    prec2: float = 1e3,
    ilqr_iters: int = 100,
    ilqr_w2: float = 10.0,
    ilqr_r: float = 1e-2,
) -> dict:
    """4-DoF arm: pick at ``T/2``, place at ``T``, last two joints at 90° as a secondary task (Fig. 5.5)."""
    lengths = torch.tensor(LENGTHS, dtype=DT)
    A, B = double_integrator(4, dt)  # joint positions and velocities, joint-acceleration control
    nx, nu = 8, 4
    Sx, Su = transfer_matrices(A, B, horizon=T)  # x = [x_1..x_T]
    q_init = torch.tensor([0.3, 0.6, 0.4, 0.3], dtype=DT)
    q_rest = torch.tensor([0.8, -0.6, -0.5, -0.4], dtype=DT)
    cup_pick = torch.tensor([1.8, 0.9], dtype=DT)
    cup_place = torch.tensor([-0.6, 2.0], dtype=DT)
    q_pick = _ik(cup_pick, q_rest, lengths)
    q_place = _ik(cup_place, q_rest, lengths)
    tm = T // 2
    x0 = torch.cat([q_init, torch.zeros(4, dtype=DT)])
    Q1 = torch.zeros(T * nx, T * nx, dtype=DT)
    mu1 = torch.zeros(T * nx, dtype=DT)
    for t, q in ((tm, q_pick), (T, q_place)):  # full 8-D state at t (x_t is block t-1)
        s = slice((t - 1) * nx, t * nx)
        Q1[s, s] = prec * torch.eye(nx, dtype=DT)
        mu1[s] = torch.cat([q, torch.zeros(4, dtype=DT)])
    Q2 = torch.zeros(T * nx, T * nx, dtype=DT)
    mu2 = torch.zeros(T * nx, dtype=DT)
    hold = list(range(tm + 1, T))  # after the pick, before the place
    for t in hold:
        for j in (2, 3):
            i = (t - 1) * nx + j
            Q2[i, i] = prec2
            mu2[i] = math.pi / 2
    R = r * torch.eye(T * nu, dtype=DT)
    res = nullspace_lqt(Sx, Su, x0, [Q1, Q2], [mu1, mu2], R)
    X1 = torch.cat([x0, res.x_levels[0]]).reshape(T + 1, nx)
    X2 = torch.cat([x0, res.x]).reshape(T + 1, nx)
    c1 = [float((x - mu1) @ Q1 @ (x - mu1)) for x in res.x_levels]

    def angle_stats(X):
        err = (X[hold][:, 2:4] - math.pi / 2).abs() * 180 / math.pi  # (len(hold), 2) degrees
        mid = err[len(hold) // 4 : (3 * len(hold)) // 4]
        return {
            "mean_abs_error_deg": float(err.mean()),
            "mean_abs_error_middle_half_deg": float(mid.mean()),
            "max_abs_error_deg": float(err.max()),
            "fraction_within_5deg": float((err.max(-1).values < 5).double().mean()),
            "error_first_hold_step_deg": float(err[0].max()),
            "error_last_hold_step_deg": float(err[-1].max()),
        }

    # the same hierarchy with task-space pick/place (nonlinear kinematics) by bilevel iLQR (5.19-5.26)
    Sxt, Sut = Sx, Su

    def states(u):  # (*B, T*nu) -> (*B, T, nx)
        x = (Sxt @ x0) + u @ Sut.mT
        return x.reshape(*u.shape[:-1], T, nx)

    w1 = math.sqrt(prec)  # the primary's scale only matters for the merit function
    R_il = ilqr_r * torch.eye(T * nu, dtype=DT)

    def g1(u):  # pick/place the cup with the end effector and stop there: 2 x (2 + 4) residuals
        X = states(u)
        rs = []
        for t, cup in ((tm, cup_pick), (T, cup_place)):
            rs += [planar_arm_fk(X[..., t - 1, :4], lengths) - cup, X[..., t - 1, 4:]]
        return w1 * torch.cat(rs, dim=-1)

    def g2(u):  # hold 90° with the last two joints after the pick
        X = states(u)
        return ilqr_w2 * (X[..., tm : T - 1, 2:4] - math.pi / 2).reshape(*u.shape[:-1], -1)

    # cold start: the arm resting at q_init (zero accelerations); both merit functions of Chapter 5
    u0 = torch.zeros(T * nu, dtype=DT)
    ee = lambda X, t: planar_arm_fk(X[t, :4], lengths)  # noqa: E731
    ilqr_out, ilqr_X = {}, {}
    # "kkt_l1"/"penalty": the SQP step (primary curvature λᵀ∇²g_1 in the nullspace Hessian);
    # "*_gauss_newton": the thesis's step (5.25) as printed (crawls at α ≈ 1/32 here, see
    # anticipatory.control.nullspace.bilevel_hierarchical_ilqr's lagrangian_hessian).
    for key, merit, lag in (("kkt_l1", "kkt_l1", True), ("penalty", "penalty", True),
                            ("kkt_l1_gauss_newton", "kkt_l1", False), ("penalty_gauss_newton", "penalty", False)):
        t0 = time.perf_counter()
        il = bilevel_hierarchical_ilqr(g1, g2, u0, R_il, max_iter=ilqr_iters, ftol=1e-8, merit=merit,
                                       lagrangian_hessian=lag)  # fmt: skip
        ilqr_time = time.perf_counter() - t0
        X3 = torch.cat([x0, states(il.u).reshape(-1)]).reshape(T + 1, nx)
        ilqr_X[key] = X3
        ilqr_out[key] = {
            "iterations": il.iterations, "converged": bool(il.converged), "time_s": ilqr_time,
            "primary_cost": float(il.primary_cost), "secondary_cost": float(il.secondary_cost),
            "pick_error": float((ee(X3, tm) - cup_pick).norm()),
            "place_error": float((ee(X3, T) - cup_place).norm()),
            "with_secondary": angle_stats(X3),
        }  # fmt: skip
    # the same iLQR without the secondary task (empty g2) as a reference for the primary-only motion
    il0 = bilevel_hierarchical_ilqr(g1, lambda u: u[..., :0], u0, R_il, max_iter=ilqr_iters, ftol=1e-8,
                                    lagrangian_hessian=True)  # fmt: skip
    X0 = torch.cat([x0, states(il0.u).reshape(-1)]).reshape(T + 1, nx)
    X3 = ilqr_X["kkt_l1"]
    return {
        "T": T, "dt": dt, "r": r, "prec": prec, "prec2": prec2, "lengths": lengths, "q_init": q_init,
        "q_pick": q_pick, "q_place": q_place, "cup_pick": cup_pick, "cup_place": cup_place,
        "lqt": {
            "primary_cost_per_level": c1, "primary_cost_change": abs(c1[1] - c1[0]),
            "without_secondary": angle_stats(X1), "with_secondary": angle_stats(X2),
            "pick_error": float((ee(X2, tm) - cup_pick).norm()),
            "place_error": float((ee(X2, T) - cup_place).norm()),
        },
        "bilevel_ilqr": {
            "w2": ilqr_w2, "r": ilqr_r, "max_iter": ilqr_iters, "without_secondary": angle_stats(X0),
            "primary_only_iterations": il0.iterations, **ilqr_out,
        },
        "_trajs": {"primary": X1, "nullspace": X2, "ilqr_primary": X0, "ilqr": X3},
    }  # fmt: skip


# ---------------------------------------------------------------------------------------------
# plotting and main
# ---------------------------------------------------------------------------------------------


def _plot(ra: dict, rb: dict):
    use_agg()
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    fig, axes = plt.subplots(2, 3, figsize=(15, 9))
    ax = axes[0, 0]
    tm = ra["T"] // 2
    for name, style in (("nominal", ":"), ("perturbed", "-"), ("primary_only", "--")):
        X = ra["_trajs"][name].numpy()
        lw = 2 if name == "perturbed" else 1
        ax.plot(X[:, 0], X[:, 1], style, color="k", lw=lw, label=f"agent a, {name}")
        ax.plot(X[:, 2], X[:, 3], style, color="tab:red", lw=lw, label=f"agent b, {name}")
        ax.plot([X[tm, 0], X[tm, 2]], [X[tm, 1], X[tm, 3]], "o", color="tab:blue" if name != "nominal" else "gray")
    X = ra["_trajs"]["bilevel_ilqr"].numpy()
    ax.plot(X[:, 0], X[:, 1], "-.", color="tab:green", lw=1,
            label="agents a, b: bilevel iLQR (KKT merit), no obstacles")
    ax.plot(X[:, 2], X[:, 3], "-.", color="tab:green", lw=1)
    ax.plot([], [], "o", color="gray", label="positions at T/2 (nominal)")
    ax.plot([], [], "o", color="tab:blue", label="positions at T/2 (pushed runs)")
    for i, (c, rad) in enumerate(ra["obstacles"]):
        ax.add_patch(Circle(c.numpy(), rad, color="tab:brown", alpha=0.4,
                            label="obstacle (pushes)" if i == 0 else None))
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.legend(fontsize=6, loc="upper center", bbox_to_anchor=(0.5, -0.28), ncol=2)
    ax.set_title("Fig. 5.4: meeting at T/2 (secondary) under obstacle pushes")
    axes[0, 1].axis("off")
    txt = (
        f"meeting distance: nominal {ra['nominal']['meeting_distance']:.3f}, "
        f"perturbed {ra['perturbed']['meeting_distance']:.3f},\n"
        f"  primary-only controller {ra['primary_controller_perturbed']['meeting_distance']:.3f}\n"
        f"meeting point shift {ra['meeting_point_shift']:.3f}\n"
        f"goal errors (perturbed) a {ra['perturbed']['goal_error_a']:.4f}, b {ra['perturbed']['goal_error_b']:.4f}\n\n"
        f"arm, nullspace LQT: mean |q3,q4 - 90°| (middle half of hold)\n"
        f"  without {rb['lqt']['without_secondary']['mean_abs_error_middle_half_deg']:.1f}°, "
        f"with {rb['lqt']['with_secondary']['mean_abs_error_middle_half_deg']:.2f}°\n"
        f"  primary cost change {rb['lqt']['primary_cost_change']:.2e}\n"
        f"arm, bilevel iLQR (KKT merit): with "
        f"{rb['bilevel_ilqr']['kkt_l1']['with_secondary']['mean_abs_error_middle_half_deg']:.2f}°"
    )
    axes[0, 1].text(0.0, 0.5, txt, fontsize=9, va="center", family="monospace")
    lengths = rb["lengths"]
    T = rb["T"]
    for ax, key, title in ((axes[0, 2], "primary", "(a) primary only"), (axes[1, 0], "nullspace", "(b) + 90° task"),
                           (axes[1, 1], "ilqr", "(b') bilevel iLQR, task-space pick/place")):  # fmt: skip
        X = rb["_trajs"][key]
        for t in range(0, T + 1, max(1, T // 10)):
            pts = planar_arm_fk(X[t, :4], lengths, all_links=True).numpy()
            col = plt.cm.viridis(t / T)
            ax.plot(pts[:, 0], pts[:, 1], "-o", color=col, ms=2, lw=1.2, alpha=0.8)
        for i, cup in enumerate((rb["cup_pick"], rb["cup_place"])):
            ax.plot(cup[0], cup[1], "s", color="tab:orange", ms=10, label="cup pick / place" if i == 0 else None)
        ax.plot([], [], "-o", color=plt.cm.viridis(0.5), ms=2, label="arm every T/10 (dark → light: time)")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.legend(fontsize=6, loc="lower left")
        ax.set_aspect("equal")
        ax.set_title(f"Fig. 5.5{title}")
    ax = axes[1, 2]
    ts = torch.arange(T + 1).numpy()
    for key, style in (("primary", ":"), ("nullspace", "-"), ("ilqr", "--")):
        X = rb["_trajs"][key].numpy()
        ax.plot(ts, X[:, 2] * 180 / math.pi, style, color="tab:blue", label=f"q3 {key}")
        ax.plot(ts, X[:, 3] * 180 / math.pi, style, color="tab:green", label=f"q4 {key}")
    ax.axhline(90, color="gray", lw=0.5)
    ax.axvspan(T // 2, T, color="gray", alpha=0.1)
    ax.set_xlabel(f"time step (dt = {rb['dt']} s)")
    ax.set_ylabel("joint angle [deg]")
    ax.legend(fontsize=6)
    ax.set_title("last two joints (secondary window shaded)")
    fig.tight_layout()
    return fig


def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)
    t0 = time.perf_counter()
    ra = two_agents(T=30 if args.quick else 50)
    rb = planar_arm(T=30 if args.quick else 60, ilqr_iters=30 if args.quick else 150)
    metrics = {
        "fig5_4": {k: v for k, v in ra.items() if not k.startswith("_")},
        "fig5_5": {k: v for k, v in rb.items() if not k.startswith("_")},
        "quick": bool(args.quick),
        "seed": args.seed,
    }
    metrics["runtime_s"] = time.perf_counter() - t0
    save_results(args.out, NAME, metrics, _plot(ra, rb))
    return metrics


if __name__ == "__main__":
    main()
