"""Learning through the controller in the pouring scene: a joint-space ProMP corrected by a surrogate.

The pouring variant of :mod:`anticipatory.experiments.learn_through.controller` (issue 15 item 5; beyond the
thesis, whose Section 8.3 names learning through controllers as an outlook). The Panda pours with
the side grasp, torque-controlled through the joint-space LQT of
:mod:`anticipatory.experiments.pouring.robot`; the movement model is a ProMP over the 7 joint angles.

Protocol:

1. Demonstrations: the 1D database's (``data/pouring_1d.npz``) teacher tilts of the ``--n-demos``
   contexts nearest to ``--fill`` (pitcher fill; the mug should receive its 50 spheres), as hand
   trajectories at grasp 0.5 and then joint trajectories (:func:`joint_reference`, 60 Hz, 4 s).
2. A ProMP (``--n-basis`` RBFs per joint, one Gaussian over the weights, ``reg_covar = 1e-4``) is
   fitted; θ₀ is its weight mean.
3. The new requirement the demonstrations miss: the robot now stands ``--offset`` (x, y) away from
   where it was taught, so replaying the demonstrated joint motion pours next to the mug.
4. Surrogate loss (differentiable, no physics): the LQT's *predicted* joint trajectory
   (:meth:`JointLQTTracker.predicted`, Riccati gains and nominal from the reference ``Φθ``) →
   forward kinematics → the pitcher pose over the pour, compared with the pitcher pose the
   teacher produced relative to the mug (the demonstrations' mean tilt about the lip):
   ``L_task = mean_t ‖p_t − p̄_t‖² / cm² + mean_t ‖R_t − R̄_t‖²_F / (0.1 rad)²``, and
   ``L = L_task + λ KL(N(θ, Σ₀) ‖ N(θ₀, Σ₀))`` (``λ = --kl-weight``).
5. Adam on θ through the controller (``--steps``). PyBullet check: the ProMP mean at iterations
   ``--check-at`` is executed by the torque-controlled Panda at the moved base (LQT + computed
   torque, spheres, same seed) and the spheres in the mug are counted; the same for θ₀ at the
   taught base (what the demonstrations achieve). The surrogate is useful when it falls with the
   physics task cost ``|in_mug − 50|``.

Run: ``python -m anticipatory.experiments.pouring.learn_through [--quick] [--out DIR]``; writes
``DIR/learn_through_pouring.json`` and ``.png`` (pitcher lip paths before/after with the
demonstrations' and the mug; surrogate and physics cost vs iteration).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import torch
from torch import Tensor

from anticipatory.experiments.common import experiment_parser, save_results, single_threaded, use_agg

__all__ = ["NAME", "PouringSetup", "main"]

NAME = "learn_through_pouring"
CM = 0.01
D = torch.float64


class PouringSetup:
    """Demonstrations, joint ProMP, moved robot and the surrogate loss of θ (the weight mean)."""

    def __init__(self, fill: float, n_demos: int, n_basis: int, offset: tuple[float, float], kl_weight: float,
                 sweeps: int = 3) -> None:
        from anticipatory.experiments.pouring.database import DEFAULT_DATABASES, load_database
        from anticipatory.experiments.pouring.robot import joint_reference
        from anticipatory.experiments.pouring.scene import PouringConfig, ee_pose_from_tilt, pitcher_pose_from_tilt
        from anticipatory.lfd.promp import ProMP

        db = load_database(DEFAULT_DATABASES[1])
        self.taught = PouringConfig(**{**db["meta"]["scene"], "with_robot": False, "robot_grasp": "side"})
        self.moved = replace(self.taught, robot_base_offset=tuple(float(v) for v in offset))
        self.fill, self.grasp = float(fill), 0.5
        self.n_spheres = int(round(self.fill * self.taught.n_full))
        self.desired = self.taught.mug_full
        order = np.argsort(np.abs(db["contexts"][:, 0] - self.fill))[:n_demos]
        self.demo_contexts = db["contexts"][order, 0]
        tilts = db["trajectories"][order, :, 0]  # (N, 60)
        joints = [joint_reference(ee_pose_from_tilt(th, self.grasp, self.taught), self.grasp, self.taught, sweeps)
                  for th in tilts]  # fmt: skip
        self.demos = torch.as_tensor(np.stack(joints), dtype=D)  # (N, K, 7)
        self.K = self.demos.shape[1]
        self.dt = 1.0 / self.taught.control_hz
        self.promp = ProMP(7, n_basis, duration=1.0).fit(self.demos, reg_covar=1e-4)
        self.theta0 = self.promp.means[0].detach().clone()
        self.cov0_inv = torch.linalg.inv(self.promp.covs[0].detach())
        self.kl_weight = float(kl_weight)
        # The teacher's pitcher pose relative to the mug at the control steps: the mean tilt about the lip.
        times = np.linspace(0.0, self.taught.duration, tilts.shape[1])
        t_ctrl = np.arange(self.K) * self.dt
        mean_tilt = np.interp(t_ctrl, times, tilts.mean(0))
        poses = [pitcher_pose_from_tilt(float(th), self.taught) for th in mean_tilt]
        self.p_bar = torch.as_tensor(np.stack([q[0] for q in poses]), dtype=D)
        self.R_bar = torch.as_tensor(np.stack([q[1] for q in poses]), dtype=D)
        self.tilts = tilts

    def reference(self, theta: Tensor) -> Tensor:
        """The ProMP's mean joint trajectory ``(K, 7)`` for weight mean ``theta``."""
        return self.promp.trajectories_from_weights(theta, self.K)

    def tracker(self, theta: Tensor):
        from anticipatory.experiments.pouring.robot import JointLQTTracker

        return JointLQTTracker(self.reference(theta), self.dt)

    def predicted_pitcher(self, theta: Tensor, config=None) -> tuple[Tensor, Tensor]:
        """Pitcher poses ``(K, 3)``, ``(K, 3, 3)`` the controller predicts (moved base by default)."""
        return self.tracker(theta).predicted_pitcher(self.grasp, config or self.moved)

    def surrogate(self, theta: Tensor, config=None) -> tuple[Tensor, dict[str, float]]:
        """``L_task`` of the module docstring (cm², and (0.1 rad)² for the rotation)."""
        p, R = self.predicted_pitcher(theta, config)
        pos = ((p - self.p_bar) ** 2).sum(-1).mean() / CM**2
        rot = ((R - self.R_bar) ** 2).sum((-1, -2)).mean() / 0.1**2
        return pos + rot, {"position_cm2": float(pos.detach()), "rotation_0.1rad2": float(rot.detach())}

    def kl(self, theta: Tensor) -> Tensor:
        d = theta - self.theta0
        return 0.5 * d @ self.cov0_inv @ d

    def loss(self, theta: Tensor) -> Tensor:
        return self.surrogate(theta)[0] + self.kl_weight * self.kl(theta)

    def execute(self, theta: Tensor, config, seed: int = 1) -> dict:
        """PyBullet: the torque-controlled Panda at ``config``'s base executes the ProMP mean."""
        from anticipatory.experiments.pouring.robot import TrackedPanda
        from anticipatory.experiments.pouring.scene import PouringScene

        with torch.no_grad():
            tr = self.tracker(theta)
        scene = PouringScene(config)
        try:
            out = scene.rollout_driven(TrackedPanda(tr, self.grasp, config), self.n_spheres, self.grasp, seed=seed)
        finally:
            scene.close()
        return {"in_mug": out.in_mug, "in_pitcher": out.in_pitcher, "spilled": out.spilled,
                "cost": abs(out.in_mug - self.desired), **out.tracking}  # fmt: skip


def _plot(setup: PouringSetup, theta0: Tensor, theta: Tensor, hist: list[float], checks: list[dict]):
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    fig, axs = plt.subplots(1, 2, figsize=(12, 4.5))
    cfg = setup.taught
    lip_local = torch.tensor([cfg.pitcher_half, 0.0, cfg.pitcher_height], dtype=D)
    ax = axs[0]
    h = cfg.mug_half
    ax.add_patch(Rectangle((-h, -h), 2 * h, 2 * h, fill=False, color="k", lw=2, label="mug (inner rim)"))
    with torch.no_grad():
        lip_bar = setup.p_bar + setup.R_bar @ lip_local
        ax.plot(lip_bar[:, 0], lip_bar[:, 1], "k*", ms=10, label="teacher's lip (relative to the mug)")
        for th, lab, st in ((theta0, "before (demonstrated motion, moved robot)", "C3-"),
                            (theta, "after fine-tuning through the LQT", "C2-")):  # fmt: skip
            p, R = setup.predicted_pitcher(th)
            lip = p + R @ lip_local
            ax.plot(lip[:, 0], lip[:, 1], st, label=f"predicted lip path, {lab}")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal")
    ax.set_title("pitcher lip over the pour (LQT prediction)")
    ax.legend(fontsize=7, loc="lower right")
    ax = axs[1]
    ax.semilogy(np.arange(len(hist)), hist, "C0-", label="surrogate loss L (LQT prediction)")
    ax.set_xlabel("Adam iteration")
    ax.set_ylabel("L [cm² + (0.1 rad)² + λ nats]")
    ax2 = ax.twinx()
    its = [c["iteration"] for c in checks]
    ax2.plot(its, [c["cost"] for c in checks], "C3o--", label="PyBullet |in mug − 50|")
    ax2.set_ylabel("PyBullet task cost [spheres]")
    h1, l1 = ax.get_legend_handles_labels()
    h2, l2 = ax2.get_legend_handles_labels()
    ax.legend(h1 + h2, l1 + l2, fontsize=8)
    ax.set_title("surrogate vs the physics outcome")
    fig.suptitle("Fine-tuning a joint-space ProMP through the pouring controller (moved robot)")
    fig.tight_layout()
    return fig


@single_threaded
def main(argv: Sequence[str] | None = None) -> dict:
    from tqdm.auto import tqdm

    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--fill", type=float, default=1.0, help="pitcher fill of the task (database context)")
    parser.add_argument("--n-demos", type=int, default=8)
    parser.add_argument("--n-basis", type=int, default=20)
    parser.add_argument("--offset", type=float, nargs=2, default=(-0.04, 0.03), help="robot base moved by (x, y) m")
    parser.add_argument("--kl-weight", type=float, default=1e-3)
    parser.add_argument("--steps", type=int, default=80)
    parser.add_argument("--lr", type=float, default=0.01)
    parser.add_argument("--check-at", type=int, nargs="+", default=None, help="iterations checked in PyBullet")
    args = parser.parse_args(argv)
    if args.quick:  # 30 spheres, 3 demonstrations, 8 steps, two PyBullet checks, no taught-base episode
        args.fill, args.n_demos, args.steps = 0.3, 3, 8
    checks_at = sorted(set(args.check_at or ([0, args.steps] if args.quick else
                                             [0, args.steps // 8, args.steps // 4, args.steps // 2, args.steps])))
    torch.manual_seed(args.seed)
    t0 = time.perf_counter()
    setup = PouringSetup(args.fill, args.n_demos, args.n_basis, tuple(args.offset), args.kl_weight,
                         sweeps=1 if args.quick else 3)  # fmt: skip
    t_setup = time.perf_counter() - t0
    taught = {} if args.quick else setup.execute(setup.theta0, setup.taught)
    theta = setup.theta0.clone().requires_grad_(True)
    opt = torch.optim.Adam([theta], lr=args.lr)
    hist, snapshots = [], {}
    t1 = time.perf_counter()
    for it in tqdm(range(args.steps + 1), desc="Adam through the LQT", leave=False):
        if it in checks_at:
            snapshots[it] = theta.detach().clone()
        opt.zero_grad()
        val = setup.loss(theta)
        hist.append(float(val.detach()))
        if it == args.steps:
            break
        val.backward()
        opt.step()
    t_train = time.perf_counter() - t1
    checks = []
    for it in tqdm(checks_at, desc="PyBullet checks", leave=False):
        th = snapshots[it]
        with torch.no_grad():
            sur, parts = setup.surrogate(th)
            kl = float(setup.kl(th))
        checks.append({"iteration": it, "surrogate": float(sur), **parts, "kl_nats": kl,
                       **setup.execute(th, setup.moved)})  # fmt: skip
    with torch.no_grad():
        sur_taught = float(setup.surrogate(setup.theta0, setup.taught)[0])
    c0, c1 = checks[0], checks[-1]
    metrics = {
        "quick": args.quick, "fill": setup.fill, "n_spheres": setup.n_spheres, "desired": setup.desired,
        "demo_contexts": setup.demo_contexts.tolist(), "n_basis": args.n_basis, "offset_m": list(args.offset),
        "kl_weight": args.kl_weight, "steps": args.steps, "lr": args.lr,
        "taught_base": {"surrogate": sur_taught, **taught},  # the demonstrated motion where it was taught
        "checks": checks, "loss_history": hist,
        "setup_time_s": t_setup, "train_time_s": t_train, "train_time_per_step_s": t_train / max(args.steps, 1),
        "surrogate_and_physics_agree": bool(c1["surrogate"] < c0["surrogate"] and c1["cost"] <= c0["cost"]),
    }  # fmt: skip
    use_agg()
    save_results(args.out, NAME, metrics, _plot(setup, setup.theta0, snapshots[checks_at[-1]], hist, checks))
    print(f"{NAME}: taught base |in mug - {setup.desired}| = {taught.get('cost')} | moved base: before "
          f"{c0['cost']} (surrogate {c0['surrogate']:.1f}), after {args.steps} Adam steps {c1['cost']} "
          f"(surrogate {c1['surrogate']:.2f}, KL {c1['kl_nats']:.1f} nats) | {t_train / max(args.steps, 1):.2f} "
          f"s/step")  # fmt: skip
    return metrics


if __name__ == "__main__":
    main()
