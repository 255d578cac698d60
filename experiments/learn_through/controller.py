"""Learning through controllers: a ProMP fine-tuned through LQT, eSLS and joint-space iLQR on the Panda.

Beyond the thesis (its Section 8.3 outlook, issue 15): the demonstrations miss a requirement that
appears after they were recorded, and the movement model is corrected *through the controller that
executes it*, with gradients, while a KL term keeps it near the demonstrations.

Protocol:

1. Demonstrations: ``--n-demos`` (20) hand paths of the Panda over 2 s (41 samples, 20 Hz) from the
   hand position at ``q_neutral`` to a goal 15 cm forward, 30 cm left and 20 cm down, each a
   minimum-jerk profile plus a random sideways/vertical bulge ``sin(π s) b_i``,
   ``b_i ~ N((0, −8, 0) cm, diag(1, 1.5, 1)² cm²)``, and 2 mm noise.
2. A ProMP (8 RBFs per axis, one Gaussian over the 24 weights, ``reg_covar = 1e-4``) is fitted.
3. The new requirement the demonstrations violate: pass through a via-point 10 cm above the
   demonstrations' mean at phase 0.5 (clear an obstacle) and stay in the workspace half-space
   ``y ≥ −1 cm`` (the demonstrations bulge to ``y ≈ −4 cm``).
4. Controllers that execute the ProMP's mean trajectory (the executed path is what the loss sees):

   * ``lqt``: batch LQT (Eqs. 2.6–2.7) on a Cartesian double integrator (the operational-space
     model), closed form; ``esls``: the eSLS controller (Algorithm 4) on the same model, its
     closed-loop trajectory;
   * ``ilqr``: iLQR on the arm's joint-space double integrator (``x = [q, q̇]``, ``u = q̈``, 14 + 7
     dimensions) with the cost ``Σ_t w_p ‖FK(q_t) − p̂_t‖² + w_v ‖q̇_t‖² + w_q ‖q_t − q_n‖² + r ‖u_t‖²``
     (FK: :func:`anticipatory.control.robots.panda.panda_hand_position`), differentiated implicitly at the converged
     solution with the second-order terms (:func:`anticipatory.control.implicit.ilqr_differentiable`).

5. Loss, the same for every method: ``L(θ) = task + λ KL``, ``task = ‖p(0.5) − v‖² / cm² +
   Σ_t violation_t² / cm²`` on the executed path, ``KL = KL(N(θ, Σ₀) ‖ N(θ₀, Σ₀))`` (nats), ``λ``
   = ``--kl-weight`` (1). The parameters θ are the 24 weight means (the covariance stays fitted).
6. Methods on the same θ and the same loss: Adam through the controller (``--steps``), hyperopt's
   TPE in the box ``θ₀ ± 15 cm``, and CMA-ES (Hansen's (μ/μ_w, λ) update, ``σ₀ = 3 cm``, from θ₀).
   Each loss evaluation is one controller solve; a gradient step is one solve plus its backward
   pass. The evaluations to reach the target ``L* = L₀ − 0.95 (L₀ − L_grad)`` (95 % of the
   gradient run's reduction) are reported per method, "not reached" within the budget
   (``--budget-factor`` × the gradient's count: 20 for LQT/eSLS, 10 for iLQR, whose solve costs
   ~2 s; "not reached in 10×" already means ≥ 10× fewer evaluations for the gradient).
7. PyBullet check: each final plan is executed by the torque-controlled PyBullet Panda with
   computed torque (Eq. 2.8, MuJoCo's M, C, g; 240 Hz): the iLQR plan directly, the Cartesian
   LQT/eSLS paths after damped-least-squares IK; the loss is recomputed on the measured hand path.

Run: ``python -m anticipatory.experiments.learn_through.controller [--quick] [--out DIR] [--controllers lqt esls
ilqr]``.
Writes ``DIR/learn_through_controller.json`` and ``.png`` (paths before/after with the
demonstrations, via-point and workspace boundary; best loss vs controller evaluations).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from anticipatory.experiments.common import experiment_parser, save_results, single_threaded, use_agg

__all__ = ["NAME", "Setup", "make_setup", "controller_path", "cma_es", "main"]

NAME = "learn_through_controller"
CONTROLLERS = ("lqt", "esls", "ilqr")
CM = 0.01


class Setup:
    """Demonstrations, fitted ProMP, requirement and the loss of θ (the ProMP's weight mean)."""

    def __init__(self, n_demos: int, n_steps: int, seed: int, kl_weight: float) -> None:
        from anticipatory.control.robots.panda import Panda, panda_hand_position
        from anticipatory.lfd.promp import ProMP

        self.T = n_steps
        self.duration = 2.0
        self.dt = self.duration / (n_steps - 1)
        self.q0 = Panda().q_neutral.clone()
        self.p0 = panda_hand_position(self.q0)
        g = torch.Generator().manual_seed(seed)
        s = torch.linspace(0, 1, n_steps, dtype=torch.float64)
        mj = 10 * s**3 - 15 * s**4 + 6 * s**5
        delta = torch.tensor([0.15, 0.30, -0.20], dtype=torch.float64)
        b_mean = torch.tensor([0.0, -0.08, 0.0], dtype=torch.float64)
        b_std = torch.tensor([0.01, 0.015, 0.01], dtype=torch.float64)
        b = b_mean + b_std * torch.randn(n_demos, 3, generator=g, dtype=torch.float64)
        noise = 0.002 * torch.randn(n_demos, n_steps, 3, generator=g, dtype=torch.float64)
        noise[:, 0] = 0.0
        self.demos = self.p0 + mj[None, :, None] * delta + torch.sin(math.pi * s)[None, :, None] * b[:, None] + noise
        self.promp = ProMP(3, 8, duration=1.0).fit(self.demos, reg_covar=1e-4)
        self.theta0 = self.promp.means[0].detach().clone()  # (24,)
        self.cov0 = self.promp.covs[0].detach().clone()
        self.cov0_inv = torch.linalg.inv(self.cov0)
        mid = self.demos[:, (n_steps - 1) // 2].mean(0)
        self.via = mid + torch.tensor([0.0, 0.0, 0.10], dtype=torch.float64)
        self.via_phase = 0.5
        self.y_min = -0.01
        self.kl_weight = float(kl_weight)

    def reference(self, theta: Tensor) -> Tensor:
        """The ProMP's mean trajectory ``(T, 3)`` with weight mean ``theta (24,)`` (linear in θ)."""
        return self.promp.trajectories_from_weights(theta, self.T)

    def task(self, path: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Task loss (cm²) of an executed hand path ``(T, 3)`` and its parts."""
        from anticipatory.lfd.training import viapoint_loss

        via = viapoint_loss(path, self.via_phase, self.via) / CM**2
        box = (torch.relu(self.y_min - path[:, 1]) ** 2).sum() / CM**2
        return via + box, {"via_cm2": via, "box_cm2": box}

    def kl(self, theta: Tensor) -> Tensor:
        """``KL(N(θ, Σ₀) ‖ N(θ₀, Σ₀)) = ½ (θ − θ₀)ᵀ Σ₀⁻¹ (θ − θ₀)`` (nats)."""
        d = theta - self.theta0
        return 0.5 * d @ self.cov0_inv @ d


def make_setup(n_demos: int = 20, n_steps: int = 41, seed: int = 0, kl_weight: float = 1.0) -> Setup:
    """The experiment's :class:`Setup` (demonstrations, ProMP, requirement, loss)."""
    return Setup(n_demos, n_steps, seed, kl_weight)


# ----------------------------------------------------------------------------- controllers
class _TrackingCost:
    """``w_p ‖FK(q) − p̂_t‖² + w_v ‖q̇‖² + w_q ‖q − q_n‖² [+ r ‖u‖²]`` of the joint-space iLQR.

    ``ref (T, 3)``: a running cost ``(x, u, t)``; ``ref (3,)``: the terminal cost ``(x)`` (no
    posture or control term). ``derivatives`` gives the exact gradient and the Gauss–Newton Hessian
    (``2 w_p JᵀJ``, FK's second derivatives dropped) that the iLQR iterations use: the minimiser is
    the same, each iteration is ~5× cheaper than the vmapped exact Hessians and the ill-conditioned
    redundant directions converge faster. The implicit gradient at the solution
    (:func:`anticipatory.control.implicit.ilqr_implicit`) differentiates ``__call__`` itself, exact Hessians included.
    """

    def __init__(self, ilqr: _JointILQR, ref: Tensor) -> None:
        self.c, self.ref = ilqr, ref
        self.terminal = ref.dim() == 1
        self.steps = torch.arange(ref.shape[0]) if not self.terminal else None

    def _target(self, t):
        if self.terminal:
            return self.ref
        sel = (t[..., None] == self.steps).to(self.ref.dtype)  # one-hot of t (vmap-safe indexing)
        return sel @ self.ref

    def __call__(self, x, u=None, t=None):
        c = self.c
        e = c.fk(x[..., :7]) - self._target(t)
        val = c.w_p * (e**2).sum(-1) + c.w_v * (x[..., 7:] ** 2).sum(-1)
        if not self.terminal:
            val = val + c.w_q * ((x[..., :7] - c.setup.q0) ** 2).sum(-1) + c.r * (u**2).sum(-1)
        return val

    def derivatives(self, x, u=None, t=None):
        from torch.func import jacrev, vmap

        c = self.c
        q, dq = x[..., :7], x[..., 7:]
        lead = x.shape[:-1]
        qf = q.reshape(-1, 7)
        J = vmap(jacrev(c.fk))(qf).reshape(*lead, 3, 7)
        e = c.fk(q) - self._target(t)
        eye7 = torch.eye(7, dtype=x.dtype)
        gq = 2 * c.w_p * (J.mT @ e.unsqueeze(-1)).squeeze(-1)
        Hq = 2 * c.w_p * J.mT @ J
        if not self.terminal:
            gq = gq + 2 * c.w_q * (q - c.setup.q0)
            Hq = Hq + 2 * c.w_q * eye7
        lx = torch.cat([gq, 2 * c.w_v * dq], -1)
        Hx = x.new_zeros(*lead, 14, 14)
        Hx[..., :7, :7] = Hq
        Hx[..., 7:, 7:] = 2 * c.w_v * eye7
        if self.terminal:
            return lx, Hx
        Huu = (2 * c.r * torch.eye(7, dtype=x.dtype)).expand(*lead, 7, 7)
        return lx, 2 * c.r * u, Hx, x.new_zeros(*lead, 7, 14), Huu


class _JointILQR:
    """Joint-space iLQR tracking a Cartesian reference on the Panda, warm-started from the last solution."""

    w_p, w_v, w_q, r = 1e3, 1e-1, 1e-1, 1e-3
    tol = 1e-7  # iLQR's expected-decrease tolerance (the tests tighten it for finite differences)

    def __init__(self, setup: Setup) -> None:
        from anticipatory.control.dynamics import double_integrator
        from anticipatory.control.robots.panda import panda_hand_position

        self.setup = setup
        self.fk = panda_hand_position
        A, B = double_integrator(7, setup.dt, dtype=torch.float64)
        self.A, self.B = A, B
        self.x0 = torch.cat([setup.q0, torch.zeros(7, dtype=torch.float64)])
        # Initial guess: accelerations of the IK solution of the fitted ProMP's mean (iLQR from zero
        # controls needs ~30 iterations from the arm at rest; from here a few).
        q_ik = torch.as_tensor(_ik_path(setup.reference(setup.theta0).detach().numpy(), setup.q0.numpy()))
        dq = torch.diff(q_ik, dim=0) / setup.dt
        self.u_init = torch.diff(torch.cat([torch.zeros(1, 7, dtype=torch.float64), dq]), dim=0) / setup.dt
        self.last = None  # the last DifferentiableSolution (for inspection)
        with torch.no_grad():  # the plan of the fitted ProMP
            self.u_init = self.solve(setup.reference(setup.theta0))[1].detach()

    def solve(self, ref: Tensor) -> tuple[Tensor, Tensor]:
        from anticipatory.control.implicit import ilqr_differentiable

        A, B = self.A, self.B
        lt, lT = _TrackingCost(self, ref[:-1]), _TrackingCost(self, ref[-1])

        def f(x, u):
            return x @ A.T + u @ B.T

        def jac(x, u):
            return A.expand(*x.shape[:-1], *A.shape), B.expand(*x.shape[:-1], *B.shape)

        sol = ilqr_differentiable(f, lt, lT, self.x0, self.u_init, params=(ref,), tol=self.tol, max_iter=200,
                                  jacobians=jac)  # fmt: skip
        self.last = sol
        if bool(sol.converged.all()):
            # Warm start the next solve here: consecutive evaluations (gradient steps, CMA-ES
            # generations) have nearby references, and a converged solve does not depend on its
            # start (up to tol), so the loss stays a function of θ.
            self.u_init = sol.u.detach().clone()
        return sol.x, sol.u


def controller_path(setup: Setup, name: str, ilqr: _JointILQR | None = None) -> Callable[[Tensor], Tensor]:
    """``theta (24,) -> executed hand path (T, 3)`` through controller ``name`` (lqt | esls | ilqr)."""
    from anticipatory.lfd.training import track_reference

    if name in ("lqt", "esls"):
        x0 = torch.cat([setup.p0, torch.zeros(3, dtype=torch.float64)])

        def run(theta: Tensor) -> Tensor:
            return track_reference(setup.reference(theta), name, dt=setup.dt, x0=x0)

        return run
    if name == "ilqr":
        solver = ilqr or _JointILQR(setup)

        def run_ilqr(theta: Tensor) -> Tensor:
            x, _ = solver.solve(setup.reference(theta))
            return solver.fk(x[:, :7])

        return run_ilqr
    raise ValueError(f"controller must be one of {CONTROLLERS}, got {name!r}")


# ----------------------------------------------------------------------------- optimisers
def _adam(loss: Callable[[Tensor], Tensor], theta0: Tensor, steps: int, lr: float, desc: str) -> list[float]:
    """Adam on θ; returns the loss at every evaluation (one per step, then the final one)."""
    from tqdm.auto import tqdm

    theta = theta0.clone().requires_grad_(True)
    opt = torch.optim.Adam([theta], lr=lr)
    hist = []
    for _ in tqdm(range(steps), desc=desc, leave=False):
        opt.zero_grad()
        val = loss(theta)
        hist.append(float(val.detach()))
        val.backward()
        opt.step()
    with torch.no_grad():
        hist.append(float(loss(theta)))
    return hist, theta.detach()


def _tpe(loss_np: Callable[[np.ndarray], float], theta0: np.ndarray, half: float, evals: int, seed: int) -> list[float]:
    """hyperopt TPE in the box ``θ₀ ± half``; the loss of every evaluation in order."""
    from hyperopt import STATUS_OK, fmin, hp, tpe
    from hyperopt.fmin import generate_trials_to_calculate

    space = [hp.uniform(f"w{i}", float(c - half), float(c + half)) for i, c in enumerate(theta0)]
    # θ₀ first: every method starts from the fitted model's loss (the gradient run's evaluation 1).
    trials = generate_trials_to_calculate([{f"w{i}": float(c) for i, c in enumerate(theta0)}])
    fmin(lambda v: {"loss": loss_np(np.asarray(v, dtype=np.float64)), "status": STATUS_OK}, space,
         algo=tpe.suggest, max_evals=evals, trials=trials, rstate=np.random.default_rng(seed),
         show_progressbar=False)  # fmt: skip
    return [t["result"]["loss"] for t in trials.trials]


def cma_es(
    f: Callable[[np.ndarray], float], x0: np.ndarray, sigma0: float, evals: int, seed: int
) -> tuple[list[float], np.ndarray]:
    """CMA-ES (Hansen, "The CMA Evolution Strategy: A Tutorial", 2016, default parameters).

    Returns the loss of every evaluation in order (``x0`` first, at most ``evals``) and the best point.
    """
    rng = np.random.default_rng(seed)
    n = x0.size
    lam = 4 + int(3 * math.log(n))
    mu = lam // 2
    w = math.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    w /= w.sum()
    mueff = 1.0 / (w**2).sum()
    cc = (4 + mueff / n) / (n + 4 + 2 * mueff / n)
    cs = (mueff + 2) / (n + mueff + 5)
    c1 = 2 / ((n + 1.3) ** 2 + mueff)
    cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff))
    damps = 1 + 2 * max(0.0, math.sqrt((mueff - 1) / (n + 1)) - 1) + cs
    chin = math.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n**2))
    m, sigma = x0.astype(np.float64).copy(), float(sigma0)
    C, pc, ps = np.eye(n), np.zeros(n), np.zeros(n)
    hist: list[float] = [f(m)]  # the start point first, as for the other methods
    best, best_x = hist[0], m.copy()
    gen = 0
    while len(hist) < evals:
        vals, Bm = np.linalg.eigh(C)
        Dm = np.sqrt(np.maximum(vals, 1e-20))
        z = rng.standard_normal((lam, n))
        y = z * Dm @ Bm.T
        X = m + sigma * y
        fx = []
        for x in X[: evals - len(hist)]:
            fx.append(f(x))
            hist.append(fx[-1])
            if fx[-1] < best:
                best, best_x = fx[-1], x.copy()
        if len(fx) < lam:
            break
        idx = np.argsort(fx)[:mu]
        yw = w @ y[idx]
        m = m + sigma * yw
        invsqrt = Bm @ np.diag(1 / Dm) @ Bm.T
        ps = (1 - cs) * ps + math.sqrt(cs * (2 - cs) * mueff) * invsqrt @ yw
        gen += 1
        hsig = np.linalg.norm(ps) / math.sqrt(1 - (1 - cs) ** (2 * gen)) / chin < 1.4 + 2 / (n + 1)
        pc = (1 - cc) * pc + hsig * math.sqrt(cc * (2 - cc) * mueff) * yw
        C = ((1 - c1 - cmu) * C + c1 * (np.outer(pc, pc) + (1 - hsig) * cc * (2 - cc) * C)
             + cmu * (y[idx].T * w) @ y[idx])  # fmt: skip
        sigma *= math.exp((cs / damps) * (np.linalg.norm(ps) / chin - 1))
    return hist, best_x


def _evals_to(hist: Sequence[float], target: float) -> int | None:
    """1-based index of the first evaluation whose best-so-far loss is ≤ ``target`` (None if never)."""
    best = math.inf
    for i, v in enumerate(hist):
        best = min(best, v)
        if best <= target:
            return i + 1
    return None


# ----------------------------------------------------------------------------- PyBullet check
def _ik_path(path: np.ndarray, q_start: np.ndarray, iters: int = 50) -> np.ndarray:
    """Damped least-squares IK of a hand path ``(T, 3)`` → joint angles ``(T, 7)`` (sequential warm start)."""
    from anticipatory.control.robots.panda import Panda

    pa = Panda()
    q = torch.as_tensor(q_start, dtype=torch.float64).clone()
    qn = q.clone()
    out = []
    for p_t in torch.as_tensor(path, dtype=torch.float64):
        for _ in range(iters):
            e = p_t - pa.position(q)
            if float(e.norm()) < 1e-6:
                break
            J = pa.jacobian(q)[:3]
            # a small null-space pull to the start posture keeps the redundant arm near it
            dq = J.T @ torch.linalg.solve(J @ J.T + 1e-4 * torch.eye(3, dtype=torch.float64), e)
            N = torch.eye(7, dtype=torch.float64) - torch.linalg.pinv(J) @ J
            q = q + dq + 0.1 * N @ (qn - q)
        out.append(q.clone())
    return torch.stack(out).numpy()


def pybullet_execute(q_plan: np.ndarray, dt: float, ddq: np.ndarray | None = None) -> np.ndarray:
    """Track a joint plan ``(T, 7)`` (knots every ``dt``) with computed torque on the PyBullet Panda.

    Returns the measured hand positions at the knots ``(T, 3)``.
    """
    from anticipatory.experiments.panda_scene import PandaScene, computed_torque

    T = q_plan.shape[0]
    dq_plan = np.gradient(q_plan, dt, axis=0)
    if ddq is None:
        ddq = np.gradient(dq_plan, dt, axis=0)
    else:
        ddq = np.vstack([ddq, np.zeros((1, 7))])
    measured = []
    with PandaScene() as scene:
        scene.reset(q_plan[0])
        n_sub = int(round(dt / scene.dt))
        K, D = 400.0, 40.0
        for t in range(T):
            measured.append(scene.ee_pose()[0])
            if t == T - 1:
                break
            for k in range(n_sub):
                a = k / n_sub
                qd = (1 - a) * q_plan[t] + a * q_plan[t + 1]
                dqd = (1 - a) * dq_plan[t] + a * dq_plan[t + 1]
                q, dq = scene.get_joint_states()
                tau = computed_torque(scene.model, torch.as_tensor(q), torch.as_tensor(dq), torch.as_tensor(qd),
                                      torch.as_tensor(dqd), torch.as_tensor(ddq[t]), K, D)  # fmt: skip
                scene.apply_torques(tau.numpy())
                scene.step()
    return np.asarray(measured)


# ----------------------------------------------------------------------------- plotting
def _plot(setup: Setup, rows: dict, curves: dict, target: dict):
    use_agg()
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 1 + len(curves), figsize=(5.2 * (1 + len(curves)), 4.3))
    ax = axes[0]
    for i, d in enumerate(setup.demos.numpy()):
        ax.plot(d[:, 1] * 100, d[:, 2] * 100, color="0.75", lw=0.8, label="demonstrations" if i == 0 else None)
    ref0 = setup.reference(setup.theta0).detach().numpy()
    ax.plot(ref0[:, 1] * 100, ref0[:, 2] * 100, "k--", lw=1.5, label="ProMP mean (fitted)")
    colors = {"lqt": "tab:blue", "esls": "tab:green", "ilqr": "tab:red"}
    for name, r in rows.items():
        after = np.asarray(r["path_after"])
        meas = np.asarray(r["pybullet_path_after"])
        ax.plot(
            after[:, 1] * 100,
            after[:, 2] * 100,
            color=colors[name],
            lw=1.8,
            label=f"{name}: executed after fine-tuning",
        )
        ax.plot(meas[:, 1] * 100, meas[:, 2] * 100, ":", color=colors[name], lw=1.5, label=f"{name}: PyBullet Panda")
    v = setup.via.numpy()
    ax.plot(v[1] * 100, v[2] * 100, "*", ms=15, color="gold", mec="k", label="via-point (phase 0.5)")
    ax.axvline(setup.y_min * 100, color="tab:purple", lw=1.2, label="workspace boundary y = −1 cm")
    ax.set_xlabel("hand y (cm)")
    ax.set_ylabel("hand z (cm)")
    ax.set_title("hand paths (side view)")
    ax.legend(fontsize=6.5, loc="best")
    for ax, (name, cv) in zip(axes[1:], curves.items()):
        for meth, style in (("gradient", "-"), ("tpe", "--"), ("cma_es", "-.")):
            if meth in cv:
                best = np.minimum.accumulate(np.asarray(cv[meth]))
                ax.plot(np.arange(1, best.size + 1), best, style, label=f"{meth} (best so far)")
        ax.axhline(target[name], color="k", lw=0.8, ls=":", label="target L* (95 % of gradient's reduction)")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("controller evaluations")
        ax.set_ylabel("loss L = task (cm²) + λ KL (nats)")
        ax.set_title(f"{name}: loss vs evaluations")
        ax.legend(fontsize=7)
    fig.suptitle("Fine-tuning a ProMP through controllers (beyond the thesis, Section 8.3 outlook)")
    fig.tight_layout()
    return fig


# ----------------------------------------------------------------------------- main
@single_threaded
def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--controllers", nargs="+", default=None, choices=list(CONTROLLERS))
    parser.add_argument(
        "--steps", type=int, default=None, help="Adam steps through the controller (LQT/eSLS 100, iLQR 40)"
    )
    parser.add_argument("--lr", type=float, default=1e-2, help="Adam learning rate (m)")
    parser.add_argument("--kl-weight", type=float, default=1.0, help="λ of the KL term")
    parser.add_argument("--n-demos", type=int, default=20)
    parser.add_argument(
        "--budget-factor",
        type=float,
        default=None,
        help="gradient-free budget: this many times the gradient's evaluations to the target "
        "(LQT/eSLS 20, iLQR 10: an iLQR solve costs ~2 s)",
    )
    parser.add_argument("--no-baselines", action="store_true", help="skip TPE and CMA-ES")
    args = parser.parse_args(argv)
    if args.steps is not None and args.steps < 1:
        parser.error("--steps must be >= 1")
    quick = args.quick
    ctrls = args.controllers or (["lqt", "ilqr"] if quick else list(CONTROLLERS))
    t_start = time.time()
    setup = make_setup(args.n_demos, 21 if quick else 41, args.seed, args.kl_weight)
    rows: dict[str, Any] = {}
    curves: dict[str, dict] = {}
    targets: dict[str, float] = {}
    for name in ctrls:
        t0 = time.time()
        ilqr = _JointILQR(setup) if name == "ilqr" else None
        run = controller_path(setup, name, ilqr)

        def loss(theta: Tensor, run=run) -> Tensor:
            task, _ = setup.task(run(theta))
            return task + setup.kl_weight * setup.kl(theta)

        def loss_np(theta: np.ndarray, loss=loss) -> float:
            with torch.no_grad():
                return float(loss(torch.as_tensor(theta, dtype=torch.float64)))

        steps = args.steps or ((20 if name != "ilqr" else 2) if quick else (100 if name != "ilqr" else 40))
        hist, theta = _adam(loss, setup.theta0, steps, args.lr, f"{name} gradient")
        t_grad = time.time() - t0
        L0, Lg = hist[0], min(hist)
        target = L0 - 0.95 * (L0 - Lg)
        n_grad = _evals_to(hist, target)
        cv = {"gradient": hist}
        row: dict[str, Any] = {"loss_before": L0, "loss_after_gradient": hist[-1], "target": target,
                               "gradient_evals_to_target": n_grad, "gradient_steps": steps,
                               "gradient_wall_s": t_grad}  # fmt: skip
        run_baselines = not args.no_baselines and not (quick and name == "ilqr")
        if run_baselines:
            factor = args.budget_factor or (3.0 if quick else (10.0 if name == "ilqr" else 20.0))
            budget = int(math.ceil(factor * (n_grad or steps)))
            t1 = time.time()
            cv["tpe"] = _tpe(loss_np, setup.theta0.numpy(), 0.15, budget, args.seed)
            t_tpe = time.time() - t1
            t1 = time.time()
            cv["cma_es"], _ = cma_es(loss_np, setup.theta0.numpy(), 0.03, budget, args.seed)
            t_cma = time.time() - t1
            for meth, tm in (("tpe", t_tpe), ("cma_es", t_cma)):
                n = _evals_to(cv[meth], target)
                row[meth] = {"budget": budget, "evals_to_target": n, "best_loss": float(min(cv[meth])),
                             "wall_s": tm,
                             "ratio_vs_gradient": (None if n is None else n / n_grad) if n_grad else None,
                             "at_least_ratio": budget / n_grad if (n is None and n_grad) else None}  # fmt: skip
        with torch.no_grad():
            p_before = run(setup.theta0)
            p_after = run(theta)
            task_b, parts_b = setup.task(p_before)
            task_a, parts_a = setup.task(p_after)
        if name == "ilqr":
            with torch.no_grad():
                x, u = ilqr.solve(setup.reference(theta))
            q_plan, ddq = x[:, :7].numpy(), u.numpy()
            xb, ub = ilqr.solve(setup.reference(setup.theta0))
            q_plan_b, ddq_b = xb[:, :7].detach().numpy(), ub.detach().numpy()
        else:
            q_plan = _ik_path(p_after.numpy(), setup.q0.numpy())
            q_plan_b = _ik_path(p_before.numpy(), setup.q0.numpy())
            ddq = ddq_b = None
        meas_after = pybullet_execute(q_plan, setup.dt, ddq)
        meas_before = pybullet_execute(q_plan_b, setup.dt, ddq_b)
        pb_a, pb_parts_a = setup.task(torch.as_tensor(meas_after))
        pb_b, _ = setup.task(torch.as_tensor(meas_before))
        row.update({
            "task_before": float(task_b), "task_after": float(task_a),
            "via_miss_cm_before": math.sqrt(float(parts_b["via_cm2"])),
            "via_miss_cm_after": math.sqrt(float(parts_a["via_cm2"])),
            "box_cm2_before": float(parts_b["box_cm2"]), "box_cm2_after": float(parts_a["box_cm2"]),
            "kl_after": float(setup.kl(theta)),
            "pybullet_task_before": float(pb_b), "pybullet_task_after": float(pb_a),
            "pybullet_via_miss_cm_after": math.sqrt(float(pb_parts_a["via_cm2"])),
            "path_after": p_after.numpy(), "pybullet_path_after": meas_after,
            "wall_s": time.time() - t0,
        })  # fmt: skip
        rows[name] = row
        curves[name] = cv
        targets[name] = target
    table = []
    print(f"\n{'controller':<6} {'loss before':>11} {'after':>8} {'task b/a (cm²)':>16} {'via miss b/a (cm)':>18} "
          f"{'KL':>6} {'PyBullet task b/a':>18} {'evals→L* grad':>13} {'TPE':>10} {'CMA-ES':>10}")  # fmt: skip
    for name, r in rows.items():

        def fmt(meth, r=r):
            if meth not in r:
                return "–"
            m = r[meth]
            return str(m["evals_to_target"]) if m["evals_to_target"] is not None else f">{m['budget']}"

        line = (f"{name:<6} {r['loss_before']:>11.1f} {r['loss_after_gradient']:>8.2f} "
                f"{r['task_before']:>7.1f}/{r['task_after']:<8.2f} "
                f"{r['via_miss_cm_before']:>8.2f}/{r['via_miss_cm_after']:<9.2f} "
                f"{r['kl_after']:>6.2f} {r['pybullet_task_before']:>8.1f}/{r['pybullet_task_after']:<9.2f} "
                f"{str(r['gradient_evals_to_target']):>13} {fmt('tpe'):>10} {fmt('cma_es'):>10}")  # fmt: skip
        print(line)
        table.append(line)
    fig = _plot(setup, rows, curves, targets)
    metrics = {"quick": bool(quick), "controllers": ctrls, "rows": rows, "curves": curves, "table": table,
               "settings": {"n_demos": args.n_demos, "T": setup.T, "dt": setup.dt, "lr": args.lr,
                            "kl_weight": args.kl_weight, "budget_factor": args.budget_factor,
                            "via": setup.via.numpy(), "y_min": setup.y_min},
               "wall_s": time.time() - t_start}  # fmt: skip
    save_results(args.out, NAME, metrics, fig)
    print(f"wrote {args.out}/{NAME}.json ({metrics['wall_s']:.0f} s)")
    return metrics


if __name__ == "__main__":
    main()
