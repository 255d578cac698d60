"""2D reaching among rectangular obstacles: BGMM and PoE policies, active learning (Figs. 7.1–7.4).

Protocol (thesis Sections 7.2.2 and 7.3.4):

1. A point mass ``x_{t+1} = x_t + Δt u_t`` (state x = position, action u = velocity) must reach the
   goal G in the square region ``[0, 10]²`` without touching the rectangular obstacles.
2. Initial demonstrations from 4 fixed starts by the scripted demonstrator (below); the policy
   p(u | x) is a :class:`~anticipatory.lfd.bgmm.BayesianGMM` on ``[x, u]`` (Fig. 7.1 a), every setting pinned
   in :data:`BGMM_KWARGS` (scikit-learn's defaults).
3. Reproductions from 5 test starts by sampling the BGMM policy and the PoE policy (BGMM × a
   stationary LQT expert attracting to G; Fig. 7.1 b–c).
4. Ten iterations of active learning: q(x) (a ``--q-components`` GMM) is fitted by reverse KL to
   ``exp(log p̃(x))`` (Eq. 7.18), warm-started from the previous iteration; the query is the mean
   of q's heaviest component, moved to the closest feasible state if needed; the demonstrator
   demonstrates from there and the BGMM is refitted (Figs. 7.2 d, 7.4). ``--target thesis``:
   ``log p̃ = H₂ᵉᵖ(x) + β log p_sim(x)`` as Eq. (7.17) reads; ``--target feasible`` (default) adds
   :func:`feasibility_log_density` (region bounds and obstacle clearance as soft log-normal-CDF
   inequalities, the ``f_limits`` form of Section 7.3.4). Why: the literal target is largest
   inside the obstacles and outside the region, where no demonstration can start; q keeps its
   heaviest components there (measured: means at (11.6, 5.2), (6.1, 7.3), (4.2, 3.1) at
   iteration 0), the moved query demonstrates next to them without reducing their uncertainty,
   and H₂(q) rose 4.02 → 4.84. This refines Section 7.3.4's "the closest feasible position to the
   mean can be chosen" with Section 7.3.3's "q(x) can represent a more constrained space".
5. Random-query baseline: from the same initial demonstrations, ``--random-reps`` runs per seed
   add as many demonstrations from uniform feasible starts; the H₂(q) monitor (Fig. 7.3 bottom)
   over their first 5 iterations for the first seed.
6. Per iteration: H₂(q), H₂ of the normalised target on a quadrature grid (what q approximates,
   free of q's fit), H₂ of the marginal p(x) (Fig. 7.3), the mean epistemic H₂ at demonstrated
   states and by distance to them, and — at the same checkpoints for active and random runs — the
   success rate (goal reached without collision) of the BGMM and PoE policies from 20 fixed test
   starts (the same for every seed, run and strategy, the same rollout seed).
7. ``--seeds`` seeds (10): each changes the demonstrator noise, the BGMM initialisation, q's
   initialisation and the random queries. One result file per seed in ``--runs``: a re-run skips the
   finished seeds, ``--finished-only`` reports over them without running any.
8. Claims (:func:`seed_claims`): paired one-sided tests over the seeds (exact Wilcoxon signed-rank),
   Holm-corrected over the claims (``reaching_2d_claims.md``).

Scripted demonstrator: the shortest collision-free path on the visibility graph of the obstacle
corners (obstacles inflated by a 0.4 margin), followed at speed 1 with a proportional slow-down
near G (``u = min(1, 1.5‖G − x‖)`` along the path) and N(0, 0.03²) action noise; it stops within
0.05 of G.

Run: ``python -m anticipatory.experiments.policies.reaching_2d [--quick] [--out DIR] [--seed N] [--seeds 10]
[--target feasible] [--runs DIR] [--finished-only]``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from anticipatory.control.options import Option
from anticipatory.experiments.common import (
    atomic_write_json,
    experiment_parser,
    load_arrays,
    save_arrays,
    save_results,
    single_threaded,
    use_agg,
)
from anticipatory.experiments.policies.reaching_scene import (
    BGMM_KWARGS,
    SCENE,
    Scene,
    demonstrate,
    feasibility_log_density,
    segments_hit_rects,
)
from anticipatory.experiments.policies.stats import ALPHA, claims_markdown, finish_claims, paired_over_seeds
from anticipatory.lfd.active import (
    InformationDensity,
    VariationalGMM,
    box_gaussian,
    epistemic_entropy,
    fit_reverse_kl,
    select_query,
    uncertainty_maps,
)
from anticipatory.lfd.bgmm import BayesianGMM
from anticipatory.lfd.entropy import renyi2_entropy
from anticipatory.lfd.poe import LQTExpert, PoEPolicy
from anticipatory.lfd.policies import BGMMPolicy

__all__ = ["QueryTarget", "rollout", "seed_claims", "main"]

NAME = "reaching_2d"
f64 = torch.float64






class QueryTarget(Option):
    """The log target that q(x) is fitted to by reverse KL (Eq. 7.18)."""

    __option__ = "target"

    #: ``H₂ᵉᵖ(x) + β log p_sim(x)``, Eqs. (7.17)–(7.18) as written; infeasible queries are moved to
    #: the closest feasible state afterwards (Section 7.3.4).
    THESIS = "thesis"
    #: the same plus :func:`feasibility_log_density` (soft region bounds and obstacle clearance), the
    #: augmentation Section 7.3.3 allows ("so that q(x) can represent a more constrained space").
    FEASIBLE = "feasible"














def rollout(
    policy: BGMMPolicy | PoEPolicy,
    starts: torch.Tensor,
    n_steps: int,
    generator: torch.Generator,
    scene: Scene = SCENE,
) -> dict[str, np.ndarray]:
    """Sample the policy from each start (M, 2) for ``n_steps``: trajectories and outcome flags.

    A trajectory stops at the goal (within ``goal_radius``), at its first collision, or when it
    leaves the region by more than 5 (diverged); one still running after ``n_steps`` timed out.
    """
    x = starts.clone()
    M = x.shape[0]
    alive = np.ones(M, dtype=bool)
    reached = np.zeros(M, dtype=bool)
    collided = np.zeros(M, dtype=bool)
    diverged = np.zeros(M, dtype=bool)
    traj = [x.numpy().copy()]
    goal = np.asarray(scene.goal)
    for _ in range(n_steps):
        if not alive.any():
            traj.append(traj[-1])
            continue
        idx = torch.from_numpy(np.flatnonzero(alive))
        with torch.no_grad():
            u = policy.sample(x[idx], generator)
        x_new = x.clone()
        x_new[idx] = x[idx] + scene.dt * u
        p0, p1 = x[idx].numpy(), x_new[idx].numpy()
        hit = segments_hit_rects(p0, p1, scene.rects)
        out = np.any((p1 < scene.low - 5) | (p1 > scene.high + 5), axis=1)
        at_goal = np.linalg.norm(p1 - goal, axis=1) < scene.goal_radius
        ii = idx.numpy()
        collided[ii[hit]] = True
        diverged[ii[out & ~hit]] = True
        reached[ii[at_goal & ~hit & ~out]] = True
        alive[ii[hit | out | at_goal]] = False
        x = x_new
        traj.append(x.numpy().copy())
    return {
        "traj": np.stack(traj, 1),
        "success": reached & ~collided,
        "collided": collided,
        "diverged": diverged,
        "timeout": alive,
    }


def _random_feasible(n: int, rng: np.random.Generator, scene: Scene = SCENE) -> np.ndarray:
    out: list[np.ndarray] = []
    while len(out) < n:
        p = rng.uniform(scene.low + 0.2, scene.high - 0.2, (4 * n, 2))
        p = p[scene.feasible(p) & (np.linalg.norm(p - np.asarray(scene.goal), axis=1) > 2.0)]
        out.extend(p)
    return np.asarray(out[:n])


class Learner:
    """Dataset of demonstrations → BGMM policy, PoE policy, H₂ of p(x), q(x) fitting.

    Args:
        target: :class:`QueryTarget` — what q(x) is fitted to.
        q_samples, q_lr: reparameterised samples per component and Adam step of the reverse-KL fit.
    """

    def __init__(self, scene: Scene, n_components: int, seed: int, q_components: int, beta: float,
                 target: QueryTarget | str = QueryTarget.FEASIBLE, q_samples: int = 24, q_lr: float = 0.05) -> None:
        self.scene, self.n_components, self.seed = scene, n_components, seed
        self.target_kind = QueryTarget.parse(target)
        self.X: list[np.ndarray] = []
        self.U: list[np.ndarray] = []
        self.q: VariationalGMM | None = None
        self.q_components, self.beta = q_components, beta
        self.q_samples, self.q_lr = q_samples, q_lr
        lo = torch.full((2,), scene.low, dtype=f64)
        hi = torch.full((2,), scene.high, dtype=f64)
        self.p_sim = box_gaussian(lo, hi)
        ax = torch.linspace(scene.low, scene.high, 101, dtype=f64)
        grid = torch.stack(torch.meshgrid(ax, ax, indexing="xy"), -1).reshape(-1, 2)
        self.candidates = grid[torch.from_numpy(scene.feasible(grid))]
        A = torch.eye(2, dtype=f64)
        B = scene.dt * torch.eye(2, dtype=f64)
        # LQT expert: Q = R = I, temperature 10 → u ≈ −0.95 (x − G) with std ≈ 3 (speed units): it
        # only takes over where the BGMM's epistemic spread exceeds that, i.e. away from the data.
        goal = torch.tensor(scene.goal, dtype=f64)
        self.expert = LQTExpert(A, B, torch.eye(2, dtype=f64), torch.eye(2, dtype=f64), goal, temperature=10.0)

    def add(self, x: np.ndarray, u: np.ndarray) -> None:
        self.X.append(x)
        self.U.append(u)
        self.fit()

    def fit(self) -> None:
        X = torch.from_numpy(np.concatenate(self.X))
        U = torch.from_numpy(np.concatenate(self.U))
        self.policy = BGMMPolicy.fit(X, U, n_components=self.n_components, random_state=self.seed, **BGMM_KWARGS)
        self.poe = PoEPolicy(self.policy, self.expert)

    @property
    def bgmm(self) -> BayesianGMM:
        return self.policy.bgmm

    def marginal_entropy(self) -> float:
        """H₂ of the moment-matched marginal p(x) of the BGMM predictive (Fig. 7.3 b)."""
        marg = self.bgmm.predictive().marginal([0, 1])
        return float(renyi2_entropy(marg.to_gaussian_mixture()))

    def target(self) -> InformationDensity:
        extra = []
        if self.target_kind is QueryTarget.FEASIBLE:
            extra = [lambda x: feasibility_log_density(x, self.scene)]
        return InformationDensity(self.bgmm, [0, 1], self.p_sim, beta=self.beta, extra=extra)

    def fit_q(self, n_steps: int, generator: torch.Generator) -> float:
        """Fit (warm-started) q(x) by reverse KL (Eq. 7.18); returns H₂(q)."""
        if self.q is None:
            if self.target_kind is QueryTarget.FEASIBLE:  # start q on feasible states
                init = self.candidates[torch.randperm(len(self.candidates), generator=generator)[: self.q_components]]
            else:
                init = self.p_sim.sample(self.q_components, generator=generator)
            self.q = VariationalGMM(init, std=1.0)
        fit_reverse_kl(self.q, self.target(), n_steps=n_steps, n_samples=self.q_samples, lr=self.q_lr,
                       generator=generator)
        with torch.no_grad():
            return float(self.q.entropy())

    def query(self) -> np.ndarray:
        feas = lambda x: torch.from_numpy(self.scene.feasible(x))  # noqa: E731
        return select_query(self.q, feasible=feas, candidates=self.candidates).numpy()

    def target_entropy(self, grid: torch.Tensor, cell_area: float) -> float:
        """H₂ = −log ∫ p² of the normalised target p = p̃/Z that q approximates, by quadrature.

        ``grid`` (M, 2) are the centres of cells of area ``cell_area`` covering the region (its
        infeasible cells included: the thesis target is not zero there). This is the entropy q
        would have if it were the target exactly, free of q's fit (K components, mode seeking,
        stochastic gradients), so its trend tells what the target does and H₂(q)'s what q does.
        """
        with torch.no_grad():
            lp = self.target()(grid).double()  # (M,)
        log_z = torch.logsumexp(lp, 0) + math.log(cell_area)
        return float(-(torch.logsumexp(2 * (lp - log_z), 0) + math.log(cell_area)))

    def epistemic_profile(self, grid: torch.Tensor) -> dict[str, float]:
        """Mean H₂ᵉᵖ at the demonstrated states and on feasible grid states by distance to the data."""
        X = np.concatenate(self.X)
        with torch.no_grad():
            h_demo = epistemic_entropy(self.bgmm, torch.from_numpy(X[::3]), [0, 1]).numpy()
            h = epistemic_entropy(self.bgmm, grid, [0, 1]).numpy()
        d = np.min(np.linalg.norm(grid.numpy()[:, None] - X[None, ::3], axis=-1), 1)
        out = {"at_demonstrated_states": float(h_demo.mean())}
        for lo, hi in ((0.0, 0.5), (0.5, 1.5), (1.5, np.inf)):
            sel = (d >= lo) & (d < hi)
            out[f"dist_{lo:g}_{hi:g}"] = float(h[sel].mean()) if sel.any() else float("nan")
        return out


def _evaluate(learner: Learner, starts: torch.Tensor, n_steps: int, seed: int) -> dict[str, float]:
    out = {}
    for name, pol in (("bgmm", learner.policy), ("poe", learner.poe)):
        r = rollout(pol, starts, n_steps, torch.Generator().manual_seed(seed), learner.scene)
        out[f"success_{name}"] = float(r["success"].mean())
        out[f"collided_{name}"] = float(r["collided"].mean())
        out[f"diverged_{name}"] = float(r["diverged"].mean())
        # unstable: neither at the goal nor in an obstacle — it left the region or never arrived
        out[f"unstable_{name}"] = float((r["diverged"] | r["timeout"]).mean())
    return out


def _band(ax, x, runs, color, label, marker):
    """mean ± std over runs (R, len(x)) as a line with a shaded band."""
    runs = np.asarray(runs, dtype=np.float64)
    m, sd = runs.mean(0), runs.std(0)
    ax.plot(x, m, marker=marker, color=color, label=label)
    ax.fill_between(x, m - sd, m + sd, color=color, alpha=0.2)


def _plot(scene, demos0, fig_seed, seeds_out, checkpoints, maps, q_gmm, target_kind):
    use_agg()
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Ellipse, Rectangle

    demos_final, rollouts0, rollouts1 = fig_seed["X_final"], fig_seed["rollouts0"], fig_seed["rollouts1"]
    hist, rand = seeds_out[0]["active"], seeds_out[0]["random"]
    queries = hist["query"]
    fig, axs = plt.subplots(4, 3, figsize=(14, 17.5))
    obstacle_handle = Line2D([], [], ls="--", color="k", label="obstacle")
    goal_handle = Line2D([], [], marker="*", ls="", color="k", ms=10, label="goal G")

    def frame(ax, title):
        for xmin, xmax, ymin, ymax in scene.obstacles:
            ax.add_patch(Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, fill=False, ls="--", color="k"))
        ax.plot(*scene.goal, "k*", ms=12)
        ax.text(scene.goal[0] + 0.2, scene.goal[1] + 0.2, "G")
        ax.set_xlim(scene.low - 0.5, scene.high + 0.5)
        ax.set_ylim(scene.low - 0.5, scene.high + 0.5)
        ax.set_aspect("equal")
        ax.set_xlabel("x₁ (m)")
        ax.set_ylabel("x₂ (m)")
        ax.set_title(title, fontsize=9)

    ax = axs[0, 0]
    frame(ax, "Fig. 7.1a: initial demonstrations")
    for x, _ in demos0:
        ax.plot(x[:, 0], x[:, 1], "r-")
        ax.plot(x[0, 0], x[0, 1], "rx")
    ax.legend(handles=[Line2D([], [], color="r", label="demonstration"),
                       Line2D([], [], marker="x", ls="", color="r", label="demonstration start"),
                       obstacle_handle, goal_handle], fontsize=7, loc="lower right")
    panels = ((axs[0, 1], "bgmm", "Fig. 7.1b: BGMM samples"), (axs[0, 2], "poe", "Fig. 7.1c: PoE samples"))
    for ax, key, title in panels:
        frame(ax, title)
        for x, _ in demos0:
            ax.plot(x[:, 0], x[:, 1], "r-", alpha=0.3)
        for t in rollouts0[key]:
            ax.plot(t[:, 0], t[:, 1], "-", lw=1)
        ax.legend(handles=[Line2D([], [], color="r", alpha=0.3, label="demonstrations"),
                           Line2D([], [], color="C0", label="policy samples (one colour each)")],
                  fontsize=7, loc="lower right")
    ext = (scene.low, scene.high, scene.low, scene.high)
    for ax, key, title in (
        (axs[1, 0], "total", "Fig. 7.2a: total H₂ (nats)"),
        (axs[1, 1], "epistemic", "Fig. 7.2c: epistemic H₂ (nats; b: aleatoric in JSON)"),
    ):
        im = ax.imshow(maps[key], origin="lower", extent=ext, cmap="viridis")
        frame(ax, title)
        fig.colorbar(im, ax=ax, fraction=0.046)
    ax = axs[1, 2]
    dens = maps["density"]  # colour range: the top 8 nats, where the epistemic part varies
    im = ax.imshow(dens, origin="lower", extent=ext, cmap="viridis", vmin=max(np.percentile(dens, 5), dens.max() - 8))
    frame(ax, f"Fig. 7.2d: log target ({target_kind}) + q(x) (1σ ellipses)")
    w, q_means, q_covs = (np.asarray(q_gmm[k]) for k in ("weights", "means", "covs"))
    for k in range(len(w)):
        vals, vecs = np.linalg.eigh(q_covs[k])
        ang = math.degrees(math.atan2(vecs[1, 1], vecs[0, 1]))
        ax.add_patch(Ellipse(q_means[k], 2 * math.sqrt(vals[1]), 2 * math.sqrt(vals[0]), angle=ang,
                             fill=False, color="w", alpha=float(0.3 + 0.7 * w[k] / w.max())))
    ax.legend(handles=[Line2D([], [], color="w", label="q(x) component (alpha ∝ weight)")], fontsize=7,
              loc="lower right", facecolor="0.5")
    fig.colorbar(im, ax=ax, fraction=0.046)
    it = np.arange(len(hist["entropy_q"]))
    ax = axs[2, 0]
    ax.plot(it, hist["entropy_q"], "rx", label="active: H₂(q) (seed 0)")
    if len(it) > 2:
        ax.plot(it, np.polyval(np.polyfit(it, hist["entropy_q"], 2), it), "k-", label="quadratic fit")
    ax2 = ax.twinx()
    ax2.plot(it, hist["entropy_px"], "b.-", label="active: H₂(p(x))")
    if rand.get("entropy_q"):
        ri = np.arange(len(rand["entropy_q_mean"]))
        ax.errorbar(ri + 0.1, rand["entropy_q_mean"], rand["entropy_q_std"], color="orange",
                    label=f"random (seed {seeds_out[0]['seed']}): H₂(q) mean ± std of {len(rand['entropy_q'])} runs")
        ax2.errorbar(ri + 0.2, rand["entropy_px_mean"], rand["entropy_px_std"], color="c",
                     label=f"random: H₂(p(x)) mean ± std of {len(rand['entropy_px'])} runs")
    ax.set_xlabel("iteration (added demonstrations)")
    ax.set_ylabel("H₂(q) (nats)")
    ax2.set_ylabel("H₂(p(x)) (nats)")
    ax.set_title(f"Fig. 7.3, seed {seeds_out[0]['seed']}: H₂(q) (left axis), H₂(p(x)) (right axis)", fontsize=9)
    ax.legend(loc="lower left", fontsize=6)
    ax2.legend(loc="upper right", fontsize=6)
    panels = ((axs[2, 1], "bgmm", "Fig. 7.4a: BGMM after AL"), (axs[2, 2], "poe", "Fig. 7.4b: PoE after AL"))
    for ax, key, title in panels:
        frame(ax, title)
        for x in demos_final:
            ax.plot(x[:, 0], x[:, 1], "r-", alpha=0.3)
        for t in rollouts1[key]:
            ax.plot(t[:, 0], t[:, 1], "-", lw=1)
        for n, qpt in enumerate(queries):
            ax.text(qpt[0], qpt[1], str(n + 1), color="b", fontsize=9, fontweight="bold")
        ax.legend(handles=[Line2D([], [], color="r", alpha=0.3, label="demonstrations"),
                           Line2D([], [], color="C0", label="policy samples"),
                           Line2D([], [], marker="$1$", ls="", color="b", label="query n")],
                  fontsize=7, loc="lower right")
    cp = np.asarray(checkpoints)
    for ax, key in ((axs[3, 0], "bgmm"), (axs[3, 1], "poe")):
        act = [[o["active"][f"success_{key}"][c] for c in checkpoints] for o in seeds_out]
        rnd = [r for o in seeds_out for r in o["random"][f"success_{key}"]]
        _band(ax, cp, act, "r", f"active ({len(seeds_out)} seeds)", "o")
        _band(ax, cp, rnd, "b", f"random queries ({len(rnd)} runs)", "s")
        ax.set_xlabel("added demonstrations")
        ax.set_ylabel("success rate (fixed test starts)")
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(f"{key.upper()} policy success, {len(act)} seeds: band = mean ± 1 std over\n"
                     f"seeds (active) / over the {len(rnd)} random-query runs ({len(rnd) // len(act)} per seed)",
                     fontsize=9)
        ax.legend(fontsize=7)
    ax = axs[3, 2]
    for n, o in enumerate(seeds_out):
        eq, et = o["active"]["entropy_q"], o["active"]["entropy_target"]
        ax.plot(np.arange(len(eq)), eq, "o-", ms=3, color=f"C{n}", label=f"H₂(q), seed {o['seed']}")
        ax.plot(np.arange(len(et)), et, "s--", ms=3, color=f"C{n}", label=f"H₂(target/Z), seed {o['seed']}")
    ax.set_xlabel("iteration (added demonstrations)")
    ax.set_ylabel("H₂ (nats)")
    ax.set_title(f"active: H₂ of q and of the normalised target it fits ({len(seeds_out)} seeds)", fontsize=9)
    ax.legend(fontsize=7)
    fig.suptitle(f"reaching_2d: {len(seeds_out)} seeds ({', '.join(str(o['seed']) for o in seeds_out)}); "
                 f"panels of rows 1–3 show seed {seeds_out[0]['seed']}", fontsize=11)
    fig.tight_layout(rect=(0, 0, 1, 0.985))
    return fig


def _run_seed(seed: int, demos0_starts: np.ndarray, test_starts: torch.Tensor, args, n_iter: int,
              checkpoints: list[int], n_rand_reps: int, n_monitor: int, n_steps: int, q_steps: int,
              figure: bool, quick: bool) -> tuple[dict, dict]:
    """Active learning and ``n_rand_reps`` random-query runs from the same initial demonstrations.

    Every run adds ``n_iter`` demonstrations; success is evaluated at the same ``checkpoints``
    (numbers of added demonstrations) from the same test starts with the same rollout seed. Random
    runs fit q (for the H₂(q) monitor of Fig. 7.3 bottom) over their first ``n_monitor`` iterations.
    """
    scene = SCENE
    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    demos = [demonstrate(s, rng, scene) for s in demos0_starts]
    eval_seed = seed + 7

    def new_learner():
        ln = Learner(scene, args.n_components, seed, args.q_components, args.beta, target=args.target,
                     q_samples=args.q_samples, q_lr=args.q_lr)
        for x, u in demos:
            ln.X.append(x)
            ln.U.append(u)
        ln.fit()
        return ln

    ax = torch.linspace(scene.low, scene.high, 41, dtype=f64)
    prof_grid = torch.stack(torch.meshgrid(ax, ax, indexing="xy"), -1).reshape(-1, 2)
    prof_grid = prof_grid[torch.from_numpy(scene.feasible(prof_grid))]
    n_cells = 50
    h = (scene.high - scene.low) / n_cells
    cax = scene.low + h * (0.5 + torch.arange(n_cells, dtype=f64))
    cell_grid = torch.stack(torch.meshgrid(cax, cax, indexing="xy"), -1).reshape(-1, 2)
    learner = new_learner()
    fig_data: dict = {"demos": demos}
    fig_starts = test_starts[:5]
    if figure:
        fig_data["rollouts0"] = {  # refits replace the policy objects, so these stay the initial ones
            k: rollout(p, fig_starts, n_steps, torch.Generator().manual_seed(seed), scene)["traj"]
            for k, p in (("bgmm", learner.policy), ("poe", learner.poe))
        }
    hist: dict[str, list] = {k: [] for k in ("entropy_q", "entropy_px", "success_bgmm", "success_poe",
                                             "collided_bgmm", "collided_poe", "diverged_bgmm",
                                             "diverged_poe", "unstable_bgmm", "unstable_poe",
                                             "n_components", "query", "query_component_mean",
                                             "query_moved", "epistemic_profile", "entropy_target")}
    for it in tqdm(range(n_iter + 1), desc=f"active learning (seed {seed})", disable=quick):
        hist["entropy_q"].append(learner.fit_q(q_steps, gen))
        hist["entropy_px"].append(learner.marginal_entropy())
        hist["n_components"].append(learner.bgmm.n_fitted_components)
        hist["epistemic_profile"].append(learner.epistemic_profile(prof_grid))
        hist["entropy_target"].append(learner.target_entropy(cell_grid, h * h))
        for k, v in _evaluate(learner, test_starts, n_steps, eval_seed).items():
            hist[k].append(v)
        if figure and it == 0:
            with torch.no_grad():
                gax = torch.linspace(scene.low, scene.high, 60, dtype=f64)
                grid = torch.stack(torch.meshgrid(gax, gax, indexing="xy"), -1)
                m = uncertainty_maps(learner.bgmm, grid, [0, 1])
                fig_data["maps"] = {"total": m.total.numpy(), "aleatoric": m.aleatoric.numpy(),
                                    "epistemic": m.epistemic.numpy(), "density": learner.target()(grid).numpy()}
                qd = learner.q.copy().distribution()
                fig_data["q_gmm0"] = {"weights": qd.weights.detach().numpy(), "means": qd.means.detach().numpy(),
                                      "covs": qd.covs.detach().numpy()}
        if it == n_iter:
            break
        with torch.no_grad():
            dist = learner.q.distribution()
            mean = dist.means[dist.log_weights.argmax()].numpy()
        qpt = learner.query()
        hist["query"].append(qpt.tolist())
        hist["query_component_mean"].append(mean.tolist())
        hist["query_moved"].append(bool(np.linalg.norm(qpt - mean) > 1e-9))
        learner.add(*demonstrate(qpt, rng, scene))
    if figure:
        fig_data["X_final"] = [x.copy() for x in learner.X]
        fig_data["rollouts1"] = {
            k: rollout(p, fig_starts, n_steps, torch.Generator().manual_seed(seed), scene)["traj"]
            for k, p in (("bgmm", learner.policy), ("poe", learner.poe))
        }
    # random-query baseline: same initial demonstrations, same number of added ones, same evaluation
    n_mon_reps = min(n_rand_reps, args.monitor_reps)  # runs with the H₂(q) monitor (the thesis: 5)
    rq, rp = np.zeros((n_mon_reps, n_monitor + 1)), np.zeros((n_mon_reps, n_monitor + 1))
    rs: dict[str, list] = {"success_bgmm": [], "success_poe": [], "query": []}
    for rep in tqdm(range(n_rand_reps), desc=f"random queries (seed {seed})", disable=quick):
        rl = new_learner()
        rrng = np.random.default_rng(seed + 100 + rep)
        rgen = torch.Generator().manual_seed(seed + 100 + rep)
        sb, sp, qs = [], [], []
        for it in range(n_iter + 1):
            if n_monitor and it <= n_monitor and rep < n_mon_reps:
                rq[rep, it] = rl.fit_q(q_steps, rgen)
                rp[rep, it] = rl.marginal_entropy()
            if it in checkpoints:
                ev = hist if it == 0 else _evaluate(rl, test_starts, n_steps, eval_seed)
                sb.append(ev["success_bgmm"][0] if it == 0 else ev["success_bgmm"])
                sp.append(ev["success_poe"][0] if it == 0 else ev["success_poe"])
            if it == n_iter:
                break
            start = _random_feasible(1, rrng, scene)[0]
            qs.append(start.tolist())
            rl.add(*demonstrate(start, rrng, scene))
        rs["success_bgmm"].append(sb)
        rs["success_poe"].append(sp)
        rs["query"].append(qs)
    rand = {
        "entropy_q_mean": rq.mean(0).tolist(), "entropy_q_std": rq.std(0).tolist(),
        "entropy_px_mean": rp.mean(0).tolist(), "entropy_px_std": rp.std(0).tolist(),
        "entropy_q": rq.tolist(), "entropy_px": rp.tolist(), **rs,
    }
    return {"seed": seed, "active": hist, "random": rand}, fig_data


def _mean_std(v) -> list[float]:
    v = np.asarray(v, dtype=np.float64)
    return [float(v.mean()), float(v.std())]


def _unit_path(runs: Path, seed: int) -> Path:
    return runs / f"seed_{seed:03d}.json"


def _figure_path(runs: Path, seed: int) -> Path:
    return runs / f"seed_{seed:03d}_figure.npz"


def _load_unit(runs: Path, seed: int, config: dict, figure: bool) -> tuple[dict, dict | None] | None:
    """A finished seed of this configuration (and, for the figure seed, its figure data), else None."""
    path = _unit_path(runs, seed)
    if not path.exists():
        return None
    unit = json.loads(path.read_text())
    if unit.get("config") != config:
        raise ValueError(f"{path} was run with another configuration ({unit.get('config')} != {config}): "
                         "pass another --runs folder or delete it")
    fig_data = None
    if figure:
        try:
            fig_data = load_arrays(_figure_path(runs, seed))  # no pickles: a folder never runs code
        except (OSError, ValueError, KeyError, EOFError):
            return None  # the figure seed is re-run for its figure data
    return unit["result"], fig_data


def _run_unit(runs: Path, config: dict, job: tuple) -> tuple[dict, dict]:
    """Run one seed (:func:`_run_seed`) and write its result file (the figure data first)."""
    out, fig_data = _run_seed(*job)
    seed, figure = job[0], job[10]
    if figure:
        save_arrays(_figure_path(runs, seed), fig_data)
    atomic_write_json(_unit_path(runs, seed), {"config": config, "result": out})
    return out, fig_data


def seed_claims(seeds_out: list[dict], checkpoints: list[int]) -> dict[str, dict]:
    """Every claim of the study as a paired test over the seeds of ``seeds_out``, Holm-corrected.

    Per seed: the active run and the mean of its random-query runs (same initial demonstrations,
    the same number of added ones, the same test starts and rollout seed). Claims (a > b):
    success of the active run after all its queries vs at the start (Fig. 7.4), vs the random runs
    after as many demonstrations, and averaged over the checkpoints after the start (the learning
    curve); PoE less often unstable (diverged or timed out) and more often successful than BGMM
    (mean over the active iterations, Fig. 7.1 b–c); H₂(q) at iteration 0 above its mean over
    iterations 1–5 (Fig. 7.3a top: it falls during the first iterations); H₂(p(x)) at iteration 0
    above its last value (Fig. 7.3b).
    """
    n_mon = 5
    cl: dict[str, dict] = {}
    act = {k: np.array([[o["active"][f"success_{k}"][c] for c in checkpoints] for o in seeds_out])
           for k in ("bgmm", "poe")}  # (S, C)
    rnd = {k: np.array([np.asarray(o["random"][f"success_{k}"], dtype=np.float64).mean(0) for o in seeds_out])
           for k in ("bgmm", "poe")}  # (S, C): mean over the random runs of each seed
    n = checkpoints[-1]
    for k, name in (("bgmm", "BGMM"), ("poe", "PoE")):
        cl[f"{k}_final_over_initial"] = paired_over_seeds(
            act[k][:, -1], act[k][:, 0], f"{name} success after {n} queries > before (active)")
        cl[f"{k}_active_over_random_final"] = paired_over_seeds(
            act[k][:, -1], rnd[k][:, -1], f"{name} success after {n} demos: active > random queries")
        if len(checkpoints) > 1:
            cl[f"{k}_active_over_random_curve"] = paired_over_seeds(
                act[k][:, 1:].mean(1), rnd[k][:, 1:].mean(1),
                f"{name} success averaged over checkpoints {checkpoints[1:]}: active > random")
    h = [o["active"] for o in seeds_out]
    cl["poe_less_unstable"] = paired_over_seeds(
        [np.mean(a["unstable_bgmm"]) for a in h], [np.mean(a["unstable_poe"]) for a in h],
        "unstable (diverged or timed out) rate, mean over active iterations: BGMM > PoE")
    cl["poe_success_over_bgmm"] = paired_over_seeds(
        [np.mean(a["success_poe"]) for a in h], [np.mean(a["success_bgmm"]) for a in h],
        "success, mean over active iterations: PoE > BGMM")
    if n:
        m = min(n_mon, n)
        cl["entropy_q_falls_first_iters"] = paired_over_seeds(
            [a["entropy_q"][0] for a in h], [np.mean(a["entropy_q"][1 : m + 1]) for a in h],
            f"H2(q): iteration 0 > mean of iterations 1-{m} (active)")
        cl["entropy_px_falls"] = paired_over_seeds(
            [a["entropy_px"][0] for a in h], [a["entropy_px"][-1] for a in h],
            f"H2(p(x)): iteration 0 > iteration {n} (active)")
    return finish_claims(cl)


@single_threaded
def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=None, help="added demonstrations per run (10)")
    parser.add_argument("--seeds", type=int, default=None, help="seeds args.seed, args.seed+1, … (10)")
    parser.add_argument("--random-reps", type=int, default=None, help="random-query runs per seed (3)")
    parser.add_argument("--workers", type=int, default=1, help="processes, one seed each (1)")
    parser.add_argument("--n-test", type=int, default=None, help="fixed test starts (20)")
    parser.add_argument("--rollout-steps", type=int, default=None, help="steps per evaluation rollout (250)")
    parser.add_argument("--q-steps", type=int, default=None, help="reverse-KL steps per q fit (200)")
    parser.add_argument("--monitor-reps", type=int, default=2, help="random runs with the H₂(q) monitor (2)")
    parser.add_argument("--n-components", type=int, default=10, help="BGMM components (max)")
    parser.add_argument("--q-components", type=int, default=5, help="components of q(x)")
    parser.add_argument("--q-samples", type=int, default=24, help="reparameterised samples per q component")
    parser.add_argument("--q-lr", type=float, default=0.05, help="Adam learning rate of the q fit")
    parser.add_argument("--beta", type=float, default=1.0, help="weight β of log p_sim in Eq. (7.17)")
    parser.add_argument("--target", default=QueryTarget.FEASIBLE.value, choices=[t.value for t in QueryTarget],
                        help="log target of q: 'feasible' (default, with feasibility terms) or 'thesis' (Eq. 7.17)")
    parser.add_argument("--runs", type=Path, default=None,
                        help="folder of the per-seed result files (default OUT/reaching_2d_runs); "
                             "a re-run skips the seeds already there")
    parser.add_argument("--finished-only", action="store_true",
                        help="report over the seeds already finished in --runs, running none")
    args = parser.parse_args(argv)
    quick = args.quick
    n_iter = args.iterations if args.iterations is not None else (2 if quick else 10)
    n_seeds = args.seeds if args.seeds is not None else (1 if quick else 10)
    n_rand_reps = args.random_reps if args.random_reps is not None else (1 if quick else 3)
    n_monitor = min(n_iter, 1 if quick else 5)  # thesis: random exploration for 5 iterations (Fig. 7.3)
    n_test = args.n_test if args.n_test is not None else (5 if quick else 20)
    n_steps = args.rollout_steps if args.rollout_steps is not None else (80 if quick else 250)
    q_steps = args.q_steps if args.q_steps is not None else (15 if quick else 200)
    checkpoints = sorted({0, n_iter, *(() if quick else range(0, n_iter + 1, 2))})
    runs = Path(args.runs) if args.runs is not None else Path(args.out) / f"{NAME}_runs"
    runs.mkdir(parents=True, exist_ok=True)
    # everything a seed's result depends on besides the seed: a result file of another one is refused
    config = {"base_seed": args.seed, "target": args.target, "iterations": n_iter, "random_reps": n_rand_reps,
              "n_monitor": n_monitor, "monitor_reps": args.monitor_reps, "n_test": n_test, "rollout_steps": n_steps,
              "q_steps": q_steps, "checkpoints": checkpoints, "n_components": args.n_components,
              "q_components": args.q_components, "q_samples": args.q_samples, "q_lr": args.q_lr, "beta": args.beta}
    t0 = time.time()
    init_starts = np.array([[1.0, 2.0], [1.0, 8.5], [5.2, 1.0], [9.0, 1.5]])
    # fixed test starts: the same for every seed and strategy
    test_starts = torch.from_numpy(_random_feasible(n_test, np.random.default_rng(args.seed + 1000)))
    jobs = [(args.seed + n, init_starts, test_starts, args, n_iter, checkpoints, n_rand_reps,
             n_monitor if n == 0 else 0, n_steps, q_steps, n == 0, quick) for n in range(n_seeds)]
    done = {job[0]: _load_unit(runs, job[0], config, job[10]) for job in jobs}
    pending = [job for job in jobs if done[job[0]] is None]
    if args.finished_only:
        if done[args.seed] is None:
            raise ValueError(f"--finished-only: the figure seed {args.seed} has not finished in {runs}")
    elif args.workers > 1 and len(pending) > 1:  # one process per seed (each single-threaded)
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(min(args.workers, len(pending)), mp_context=mp.get_context("fork")) as pool:
            for job, res in zip(pending, pool.map(_run_unit, [runs] * len(pending), [config] * len(pending), pending)):
                done[job[0]] = res
    else:
        for job in pending:
            done[job[0]] = _run_unit(runs, config, job)
    results = [done[job[0]] for job in jobs if done[job[0]] is not None]
    seeds_out = [r[0] for r in results]
    fig_data = results[0][1]
    for o in seeds_out[1:]:  # the entropy monitor of random runs is only run for the figure seed
        for k in ("entropy_q", "entropy_px", "entropy_q_mean", "entropy_q_std", "entropy_px_mean", "entropy_px_std"):
            o["random"].pop(k, None)
    hist, rand = seeds_out[0]["active"], seeds_out[0]["random"]
    eq = np.asarray(hist["entropy_q"])
    k_drop = min(3, n_iter)
    per_seed = []
    for o in seeds_out:
        a, r = o["active"], o["random"]
        row = {"seed": o["seed"], "entropy_q": a["entropy_q"], "entropy_target": a["entropy_target"]}
        for name in ("entropy_q", "entropy_target"):  # first value minus the lowest of the next 3
            row[f"{name}_drop_first_iters"] = float(a[name][0] - min(a[name][1 : k_drop + 1])) if n_iter else 0.0
        for key in ("bgmm", "poe"):
            act = np.array([a[f"success_{key}"][c] for c in checkpoints])
            rnd = np.asarray(r[f"success_{key}"], dtype=np.float64)  # (reps, checkpoints)
            row[f"{key}_active_final"] = float(act[-1])
            row[f"{key}_random_final"] = _mean_std(rnd[:, -1])
            row[f"{key}_active_mean_over_checkpoints"] = float(act[1:].mean()) if len(act) > 1 else float(act[0])
            row[f"{key}_random_mean_over_checkpoints"] = float(rnd[:, 1:].mean()) if rnd.shape[1] > 1 else 0.0
            row[f"{key}_active_beats_random_final"] = bool(act[-1] > rnd[:, -1].mean())
        per_seed.append(row)
    summary = {"n_seeds_finished": len(seeds_out), "n_seeds_requested": n_seeds}
    for key in ("bgmm", "poe"):
        summary[f"{key}_initial"] = _mean_std([o["active"][f"success_{key}"][0] for o in seeds_out])
        summary[f"{key}_random_final"] = _mean_std(
            [x for o in seeds_out for x in np.asarray(o["random"][f"success_{key}"])[:, -1]]
        )
        for name in ("active_final", "active_mean_over_checkpoints", "random_mean_over_checkpoints"):
            summary[f"{key}_{name}"] = _mean_std([r[f"{key}_{name}"] for r in per_seed])
        summary[f"{key}_active_beats_random_seeds"] = int(sum(r[f"{key}_active_beats_random_final"] for r in per_seed))
    summary["entropy_q_drop_first_iters"] = _mean_std([r["entropy_q_drop_first_iters"] for r in per_seed])
    summary["entropy_q_falls_first_iters_seeds"] = int(sum(r["entropy_q_drop_first_iters"] > 0 for r in per_seed))
    summary["entropy_target_drop_first_iters"] = _mean_std([r["entropy_target_drop_first_iters"] for r in per_seed])
    # the figure seed alone (descriptive; the tested claims over all seeds are in "claims")
    figure_seed = {
        "seed": seeds_out[0]["seed"],
        "poe_diverges_less": float(np.mean(hist["diverged_poe"])) <= float(np.mean(hist["diverged_bgmm"])),
        "unstable_bgmm_mean": float(np.mean(hist["unstable_bgmm"])),
        "unstable_poe_mean": float(np.mean(hist["unstable_poe"])),
        "poe_success_ge_bgmm_mean": float(np.mean(hist["success_poe"])) >= float(np.mean(hist["success_bgmm"])),
        "final_success_bgmm": hist["success_bgmm"][-1],
        "final_success_poe": hist["success_poe"][-1],
        "initial_success_bgmm": hist["success_bgmm"][0],
        "initial_success_poe": hist["success_poe"][0],
        "entropy_q_drop_first_iters": float(eq[0] - eq[1 : k_drop + 1].min()) if n_iter else 0.0,
        "entropy_q_argmin_iteration": int(eq.argmin()),
        "random_entropy_q_drop": float(rand["entropy_q_mean"][0] - min(rand["entropy_q_mean"][1:]))
        if n_monitor else 0.0,
        "entropy_px_active_decreasing": bool(hist["entropy_px"][-1] < hist["entropy_px"][0]),
    }
    claims = seed_claims(seeds_out, checkpoints)
    maps = fig_data["maps"]
    metrics = {
        "quick": quick,
        "seed": args.seed,
        "seeds": [o["seed"] for o in seeds_out],
        "n_seeds_finished": len(seeds_out),
        "n_seeds_requested": n_seeds,
        "target": args.target,
        "iterations": n_iter,
        "checkpoints": checkpoints,
        "random_reps": n_rand_reps,
        "q_steps": q_steps,
        "rollout_steps": n_steps,
        "n_test_starts": n_test,
        "test_starts": test_starts.numpy(),
        "n_initial_demos": len(init_starts),
        "bgmm_kwargs": BGMM_KWARGS,
        "config": config,
        "active": hist,
        "random": rand,
        "per_seed": per_seed,
        "runs": seeds_out,
        "summary": summary,
        "claims": claims,
        "alpha": ALPHA,
        "figure_seed": figure_seed,
        "uncertainty_map_ranges": {k: [float(v.min()), float(v.max())] for k, v in maps.items()},
        "wall_time_s": time.time() - t0,
        "seeds_run_now": [job[0] for job in pending] if not args.finished_only else [],
    }
    save_results(args.out, NAME, metrics)  # the metrics first: a long run is not lost to a plotting error
    note = (f"`python -m anticipatory.experiments.policies.reaching_2d` — {len(seeds_out)} of {n_seeds} seeds "
            f"finished, {n_rand_reps} random-query runs per seed, {n_test} fixed test starts, success at "
            f"checkpoints {checkpoints}. Paired over seeds; Holm over the {len(claims)} claims; "
            f"holds = Holm-adjusted p < {ALPHA}. a ± b: mean ± std over seeds; d = a − b per seed, "
            "[95 % bootstrap interval of its mean], r = matched-pairs rank-biserial correlation.")
    (Path(args.out) / f"{NAME}_claims.md").write_text(claims_markdown("Claims of reaching_2d over seeds", claims, note))
    fig = _plot(SCENE, fig_data["demos"], fig_data, seeds_out, checkpoints, maps, fig_data["q_gmm0"], args.target)
    save_results(args.out, NAME, metrics, fig)
    return metrics


if __name__ == "__main__":
    main()
