"""2D reaching among rectangular obstacles: BGMM and PoE policies, active learning (Figs. 7.1–7.4).

Protocol (thesis Sections 7.2.2 and 7.3.4):

1. A point mass ``x_{t+1} = x_t + Δt u_t`` (state x = position, action u = velocity) must reach the
   goal G in the square region ``[0, 10]²`` without touching the rectangular obstacles.
2. Initial demonstrations from a few starts by the scripted demonstrator (below); the policy
   p(u | x) is a :class:`~lfd.bgmm.BayesianGMM` on ``[x, u]`` (Fig. 7.1 a).
3. Reproductions from 5 random test starts by sampling the BGMM policy and the PoE policy
   (BGMM × a stationary LQT expert attracting to G; Fig. 7.1 b–c).
4. Ten iterations of active learning: q(x) (a ``--q-components`` GMM) is fitted by reverse KL to
   ``exp(H₂ᵉᵖ(x) + β log p_sim(x))`` (Eq. 7.18), warm-started from the previous iteration; the
   query is the mean of q's heaviest component, moved to the closest feasible state; the
   demonstrator demonstrates from there and the BGMM is refitted (Figs. 7.2 d, 7.4).
5. Baseline: 5 repetitions of random exploration (uniform feasible start) for 5 iterations.
6. Per iteration: H₂(q), H₂ of the marginal p(x) (Fig. 7.3), and the success rate (goal reached
   without collision) of the BGMM and PoE policies from 20 fixed random test starts.

Scripted demonstrator: the shortest collision-free path on the visibility graph of the obstacle
corners (obstacles inflated by a 0.4 margin), followed at speed 1 with a proportional slow-down
near G (``u = min(1, 1.5‖G − x‖)`` along the path) and N(0, 0.03²) action noise; it stops within
0.05 of G.

Run: ``python -m experiments.reaching_2d [--quick] [--out DIR] [--seed N]``.
"""

from __future__ import annotations

import heapq
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from experiments.common import experiment_parser, save_results, single_threaded, use_agg
from lfd.active import (
    InformationDensity,
    VariationalGMM,
    box_gaussian,
    fit_reverse_kl,
    select_query,
    uncertainty_maps,
)
from lfd.bgmm import BayesianGMM
from lfd.entropy import renyi2_entropy
from lfd.poe import LQTExpert, PoEPolicy
from lfd.policies import BGMMPolicy

__all__ = ["Scene", "SCENE", "demonstrate", "rollout", "main"]

NAME = "reaching_2d"
f64 = torch.float64


@dataclass(frozen=True)
class Scene:
    """Region ``[low, high]²``, goal, obstacles as ``(xmin, xmax, ymin, ymax)`` rows, time step."""

    low: float = 0.0
    high: float = 10.0
    goal: tuple[float, float] = (8.5, 8.5)
    obstacles: tuple[tuple[float, float, float, float], ...] = (
        (3.0, 4.5, 0.0, 6.0),
        (6.0, 7.5, 4.0, 10.0),
        (0.0, 1.5, 5.0, 6.0),
    )
    dt: float = 0.1
    margin: float = 0.4
    goal_radius: float = 0.5

    @property
    def rects(self) -> np.ndarray:
        return np.asarray(self.obstacles, dtype=np.float64)

    def feasible(self, x: np.ndarray | torch.Tensor, inflate: float | None = None) -> np.ndarray:
        """Points (M, 2) inside the region and outside every obstacle inflated by ``inflate``."""
        x = np.asarray(x.detach() if torch.is_tensor(x) else x, dtype=np.float64).reshape(-1, 2)
        m = self.margin if inflate is None else inflate
        inside = np.all((x >= self.low) & (x <= self.high), axis=1)
        r = self.rects
        hit = (
            (x[:, None, 0] > r[None, :, 0] - m)
            & (x[:, None, 0] < r[None, :, 1] + m)
            & (x[:, None, 1] > r[None, :, 2] - m)
            & (x[:, None, 1] < r[None, :, 3] + m)
        ).any(1)
        return inside & ~hit


SCENE = Scene()


# ------------------------------------------------------------------------------ geometry
def segments_hit_rects(p0: np.ndarray, p1: np.ndarray, rects: np.ndarray, inflate: float = 0.0) -> np.ndarray:
    """Whether each segment p0→p1 (M, 2) meets any rectangle (Liang–Barsky clipping) → (M,)."""
    d = p1 - p0  # (M, 2)
    hit = np.zeros(len(p0), dtype=bool)
    for xmin, xmax, ymin, ymax in rects:
        lo = np.array([xmin - inflate, ymin - inflate])
        hi = np.array([xmax + inflate, ymax + inflate])
        t0 = np.zeros(len(p0))
        t1 = np.ones(len(p0))
        ok = np.ones(len(p0), dtype=bool)
        for a in range(2):
            with np.errstate(divide="ignore", invalid="ignore"):
                ta = (lo[a] - p0[:, a]) / d[:, a]
                tb = (hi[a] - p0[:, a]) / d[:, a]
            par = np.abs(d[:, a]) < 1e-15
            inside = (p0[:, a] > lo[a]) & (p0[:, a] < hi[a])
            ok &= ~par | inside
            tmin = np.where(par, -np.inf, np.minimum(ta, tb))
            tmax = np.where(par, np.inf, np.maximum(ta, tb))
            t0 = np.maximum(t0, tmin)
            t1 = np.minimum(t1, tmax)
        hit |= ok & (t0 < t1)
    return hit


def shortest_path(start: np.ndarray, scene: Scene = SCENE) -> np.ndarray:
    """Waypoints (P, 2) of the shortest path start → goal on the visibility graph (Dijkstra)."""
    goal = np.asarray(scene.goal)
    m = scene.margin
    corners = [
        np.array([x, y])
        for xmin, xmax, ymin, ymax in scene.rects
        for x in (xmin - m, xmax + m)
        for y in (ymin - m, ymax + m)
    ]
    corners = [c for c in corners if scene.feasible(c[None], inflate=0.99 * m)[0]]
    nodes = np.stack([start, goal, *corners])
    n = len(nodes)
    i, j = np.triu_indices(n, 1)
    blocked = segments_hit_rects(nodes[i], nodes[j], scene.rects, inflate=0.9 * m)
    adj: list[list[tuple[int, float]]] = [[] for _ in range(n)]
    for a, b, bl in zip(i, j, blocked):
        if not bl:
            w = float(np.linalg.norm(nodes[a] - nodes[b]))
            adj[a].append((b, w))
            adj[b].append((a, w))
    dist = np.full(n, np.inf)
    prev = -np.ones(n, dtype=int)
    dist[0] = 0.0
    heap = [(0.0, 0)]
    while heap:
        dcur, u = heapq.heappop(heap)
        if dcur > dist[u]:
            continue
        for v, w in adj[u]:
            if dcur + w < dist[v]:
                dist[v], prev[v] = dcur + w, u
                heapq.heappush(heap, (dist[v], v))
    if not np.isfinite(dist[1]):
        raise ValueError(f"no collision-free path from {start.tolist()} to the goal")
    path, u = [], 1
    while u != -1:
        path.append(nodes[u])
        u = prev[u]
    return np.stack(path[::-1])


def demonstrate(
    start: np.ndarray, rng: np.random.Generator, scene: Scene = SCENE, speed: float = 1.0, noise: float = 0.03
) -> tuple[np.ndarray, np.ndarray]:
    """The scripted demonstrator from ``start`` (2,): states (T, 2) and velocity commands (T, 2)."""
    wps = shortest_path(np.asarray(start, dtype=np.float64), scene)
    goal = np.asarray(scene.goal)
    x = wps[0].copy()
    k = 1
    xs, us = [], []
    for _ in range(1000):
        while k < len(wps) - 1 and np.linalg.norm(wps[k] - x) < 0.15:
            k += 1
        d = wps[k] - x
        dist = np.linalg.norm(d)
        v = speed if k < len(wps) - 1 else min(speed, 1.5 * np.linalg.norm(goal - x))
        u = v * d / max(dist, 1e-9) + noise * rng.standard_normal(2)
        xs.append(x.copy())
        us.append(u)
        x = x + scene.dt * u
        if np.linalg.norm(goal - x) < 0.05:
            break
    return np.asarray(xs), np.asarray(us)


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
    """Dataset of demonstrations → BGMM policy, PoE policy, H₂ of p(x), q(x) fitting."""

    def __init__(self, scene: Scene, n_components: int, seed: int, q_components: int, beta: float) -> None:
        self.scene, self.n_components, self.seed = scene, n_components, seed
        self.X: list[np.ndarray] = []
        self.U: list[np.ndarray] = []
        self.q: VariationalGMM | None = None
        self.q_components, self.beta = q_components, beta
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
        # Components below 1 % weight are dropped: they hold (almost) no data, and their predictive
        # dof ν + 1 − D ≈ 1 would make the moment-matched marginal p(x) infinite (Section 7.3.2).
        self.policy = BGMMPolicy.fit(X, U, n_components=self.n_components, random_state=self.seed,
                                     prune_below=0.01)
        self.poe = PoEPolicy(self.policy, self.expert)

    @property
    def bgmm(self) -> BayesianGMM:
        return self.policy.bgmm

    def marginal_entropy(self) -> float:
        """H₂ of the moment-matched marginal p(x) of the BGMM predictive (Fig. 7.3 b)."""
        marg = self.bgmm.predictive().marginal([0, 1])
        return float(renyi2_entropy(marg.to_gaussian_mixture()))

    def target(self) -> InformationDensity:
        return InformationDensity(self.bgmm, [0, 1], self.p_sim, beta=self.beta)

    def fit_q(self, n_steps: int, generator: torch.Generator) -> float:
        """Fit (warm-started) q(x) by reverse KL (Eq. 7.18); returns H₂(q)."""
        if self.q is None:
            init = self.p_sim.sample(self.q_components, generator=generator)
            self.q = VariationalGMM(init, std=1.0)
        fit_reverse_kl(self.q, self.target(), n_steps=n_steps, n_samples=24, lr=0.05, generator=generator)
        with torch.no_grad():
            return float(self.q.entropy())

    def query(self) -> np.ndarray:
        feas = lambda x: torch.from_numpy(self.scene.feasible(x))  # noqa: E731
        return select_query(self.q, feasible=feas, candidates=self.candidates).numpy()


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


def _plot(scene, demos0, learner, rollouts0, rollouts1, queries, hist, rand, maps, q_gmm):
    use_agg()
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse, Rectangle

    fig, axs = plt.subplots(3, 3, figsize=(14, 13))

    def frame(ax, title):
        for xmin, xmax, ymin, ymax in scene.obstacles:
            ax.add_patch(Rectangle((xmin, ymin), xmax - xmin, ymax - ymin, fill=False, ls="--", color="k"))
        ax.plot(*scene.goal, "k*", ms=12)
        ax.text(scene.goal[0] + 0.2, scene.goal[1] + 0.2, "G")
        ax.set_xlim(scene.low - 0.5, scene.high + 0.5)
        ax.set_ylim(scene.low - 0.5, scene.high + 0.5)
        ax.set_aspect("equal")
        ax.set_title(title, fontsize=9)

    ax = axs[0, 0]
    frame(ax, "Fig. 7.1a: initial demonstrations")
    for x, _ in demos0:
        ax.plot(x[:, 0], x[:, 1], "r-")
        ax.plot(x[0, 0], x[0, 1], "rx")
    panels = ((axs[0, 1], "bgmm", "Fig. 7.1b: BGMM samples"), (axs[0, 2], "poe", "Fig. 7.1c: PoE samples"))
    for ax, key, title in panels:
        frame(ax, title)
        for x, _ in demos0:
            ax.plot(x[:, 0], x[:, 1], "r-", alpha=0.3)
        for t in rollouts0[key]:
            ax.plot(t[:, 0], t[:, 1], "-", lw=1)
    ext = (scene.low, scene.high, scene.low, scene.high)
    for ax, key, title in (
        (axs[1, 0], "total", "Fig. 7.2a: total H₂"),
        (axs[1, 1], "epistemic", "Fig. 7.2c: epistemic H₂ (b: aleatoric in JSON)"),
    ):
        im = ax.imshow(maps[key], origin="lower", extent=ext, cmap="viridis")
        frame(ax, title)
        fig.colorbar(im, ax=ax, fraction=0.046)
    ax = axs[1, 2]
    im = ax.imshow(maps["density"], origin="lower", extent=ext, cmap="viridis")
    frame(ax, "Fig. 7.2d: information density + q(x)")
    w = q_gmm.weights.detach().numpy()
    q_means, q_covs = q_gmm.means.detach().numpy(), q_gmm.covs.detach().numpy()
    for k in range(q_gmm.n_components):
        vals, vecs = np.linalg.eigh(q_covs[k])
        ang = math.degrees(math.atan2(vecs[1, 1], vecs[0, 1]))
        ax.add_patch(Ellipse(q_means[k], 2 * math.sqrt(vals[1]), 2 * math.sqrt(vals[0]), angle=ang,
                             fill=False, color="w", alpha=float(0.3 + 0.7 * w[k] / w.max())))
    fig.colorbar(im, ax=ax, fraction=0.046)
    it = np.arange(len(hist["entropy_q"]))
    ax = axs[2, 0]
    ax.plot(it, hist["entropy_q"], "rx", label="active: H₂(q)")
    if len(it) > 2:
        ax.plot(it, np.polyval(np.polyfit(it, hist["entropy_q"], 2), it), "k-")
    ax2 = ax.twinx()
    ax2.plot(it, hist["entropy_px"], "b.-", label="active: H₂(p(x))")
    ri = np.arange(len(rand["entropy_q_mean"]))
    ax.errorbar(ri + 0.1, rand["entropy_q_mean"], rand["entropy_q_std"], color="orange", label="random: H₂(q)")
    ax2.errorbar(ri + 0.2, rand["entropy_px_mean"], rand["entropy_px_std"], color="c", label="random: H₂(p(x))")
    ax.set_xlabel("iteration")
    ax.set_title("Fig. 7.3: H₂(q) (left axis), H₂(p(x)) (right axis)", fontsize=9)
    ax.legend(loc="upper left", fontsize=7)
    ax2.legend(loc="upper right", fontsize=7)
    panels = ((axs[2, 1], "bgmm", "Fig. 7.4a: BGMM after AL"), (axs[2, 2], "poe", "Fig. 7.4b: PoE after AL"))
    for ax, key, title in panels:
        frame(ax, title)
        for x in learner.X:
            ax.plot(x[:, 0], x[:, 1], "r-", alpha=0.3)
        for t in rollouts1[key]:
            ax.plot(t[:, 0], t[:, 1], "-", lw=1)
        for n, qpt in enumerate(queries):
            ax.text(qpt[0], qpt[1], str(n + 1), color="b", fontsize=9, fontweight="bold")
    fig.tight_layout()
    return fig


@single_threaded
def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--iterations", type=int, default=None, help="active-learning iterations (10)")
    parser.add_argument("--n-components", type=int, default=10, help="BGMM components (max)")
    parser.add_argument("--q-components", type=int, default=5, help="components of q(x)")
    parser.add_argument("--beta", type=float, default=1.0, help="weight β of log p_sim in Eq. (7.17)")
    args = parser.parse_args(argv)
    quick = args.quick
    n_iter = args.iterations if args.iterations is not None else (2 if quick else 10)
    n_rand_reps, n_rand_iter = (1, 1) if quick else (5, 5)
    n_test = 6 if quick else 20
    n_steps = 120 if quick else 300
    q_steps = 40 if quick else 300
    scene = SCENE
    t0 = time.time()
    rng = np.random.default_rng(args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    init_starts = np.array([[1.0, 2.0], [1.0, 8.5], [5.2, 1.0], [9.0, 1.5]])
    test_starts = torch.from_numpy(_random_feasible(n_test, np.random.default_rng(args.seed + 1000)))
    fig_starts = test_starts[:5]
    demos = [demonstrate(s, rng, scene) for s in init_starts]

    def new_learner(seed):
        ln = Learner(scene, args.n_components, seed, args.q_components, args.beta)
        for x, u in demos:
            ln.X.append(x)
            ln.U.append(u)
        ln.fit()
        return ln

    learner = new_learner(args.seed)
    rollouts0 = {  # refits replace the policy objects, so these stay the initial ones
        k: rollout(p, fig_starts, n_steps, torch.Generator().manual_seed(args.seed), scene)["traj"]
        for k, p in (("bgmm", learner.policy), ("poe", learner.poe))
    }
    hist: dict[str, list] = {k: [] for k in ("entropy_q", "entropy_px", "success_bgmm", "success_poe",
                                             "collided_bgmm", "collided_poe", "diverged_bgmm",
                                             "diverged_poe", "unstable_bgmm", "unstable_poe",
                                             "n_components", "query")}
    for it in tqdm(range(n_iter + 1), desc="active learning", disable=quick):
        hist["entropy_q"].append(learner.fit_q(q_steps, gen))
        hist["entropy_px"].append(learner.marginal_entropy())
        hist["n_components"].append(learner.bgmm.n_fitted_components)
        for k, v in _evaluate(learner, test_starts, n_steps, args.seed + 7).items():
            hist[k].append(v)
        if it == 0:
            with torch.no_grad():
                ax = torch.linspace(scene.low, scene.high, 60, dtype=f64)
                grid = torch.stack(torch.meshgrid(ax, ax, indexing="xy"), -1)
                m = uncertainty_maps(learner.bgmm, grid, [0, 1])
                maps = {"total": m.total.numpy(), "aleatoric": m.aleatoric.numpy(),
                        "epistemic": m.epistemic.numpy(), "density": learner.target()(grid).numpy()}
                q_gmm0 = learner.q.copy().distribution()
        if it == n_iter:
            break
        qpt = learner.query()
        hist["query"].append(qpt.tolist())
        learner.add(*demonstrate(qpt, rng, scene))
    rollouts1 = {
        k: rollout(p, fig_starts, n_steps, torch.Generator().manual_seed(args.seed), scene)["traj"]
        for k, p in (("bgmm", learner.policy), ("poe", learner.poe))
    }
    # random exploration baseline
    rq = np.zeros((n_rand_reps, n_rand_iter + 1))
    rp = np.zeros_like(rq)
    rs = {"bgmm": [], "poe": []}
    for rep in tqdm(range(n_rand_reps), desc="random baseline", disable=quick):
        rl = new_learner(args.seed)
        rrng = np.random.default_rng(args.seed + 100 + rep)
        rgen = torch.Generator().manual_seed(args.seed + 100 + rep)
        for it in range(n_rand_iter + 1):
            rq[rep, it] = rl.fit_q(q_steps, rgen)
            rp[rep, it] = rl.marginal_entropy()
            if it == n_rand_iter:
                break
            rl.add(*demonstrate(_random_feasible(1, rrng, scene)[0], rrng, scene))
        ev = _evaluate(rl, test_starts, n_steps, args.seed + 7)
        rs["bgmm"].append(ev["success_bgmm"])
        rs["poe"].append(ev["success_poe"])
    rand = {
        "entropy_q_mean": rq.mean(0).tolist(), "entropy_q_std": rq.std(0).tolist(),
        "entropy_px_mean": rp.mean(0).tolist(), "entropy_px_std": rp.std(0).tolist(),
        "entropy_q": rq.tolist(), "entropy_px": rp.tolist(),
        "final_success_bgmm": rs["bgmm"], "final_success_poe": rs["poe"],
    }

    eq = np.asarray(hist["entropy_q"])
    k_drop = min(3, n_iter)
    claims = {
        # Fig. 7.1 / 7.4: PoE is more stable than BGMM (fewer diverging samples, averaged over iterations)
        "poe_diverges_less": float(np.mean(hist["diverged_poe"])) <= float(np.mean(hist["diverged_bgmm"])),
        "unstable_bgmm_mean": float(np.mean(hist["unstable_bgmm"])),
        "unstable_poe_mean": float(np.mean(hist["unstable_poe"])),
        "poe_success_ge_bgmm_mean": float(np.mean(hist["success_poe"])) >= float(np.mean(hist["success_bgmm"])),
        # Fig. 7.4: after active learning both policies avoid the obstacles on average
        "final_success_bgmm": hist["success_bgmm"][-1],
        "final_success_poe": hist["success_poe"][-1],
        "initial_success_bgmm": hist["success_bgmm"][0],
        "initial_success_poe": hist["success_poe"][0],
        # Fig. 7.3: H₂(q) falls over the first iterations; random exploration gives no such reduction
        "entropy_q_drop_first_iters": float(eq[0] - eq[1 : k_drop + 1].min()) if n_iter else 0.0,
        "entropy_q_argmin_iteration": int(eq.argmin()),
        "random_entropy_q_drop": float(rq.mean(0)[0] - rq.mean(0)[1:].min()) if n_rand_iter else 0.0,
        "entropy_px_active_decreasing": bool(hist["entropy_px"][-1] < hist["entropy_px"][0]),
    }
    metrics = {
        "quick": quick,
        "seed": args.seed,
        "iterations": n_iter,
        "n_test_starts": n_test,
        "n_initial_demos": len(init_starts),
        "active": hist,
        "random": rand,
        "claims": claims,
        "uncertainty_map_ranges": {k: [float(v.min()), float(v.max())] for k, v in maps.items()},
        "wall_time_s": time.time() - t0,
    }
    fig = _plot(scene, demos, learner, rollouts0, rollouts1, hist["query"], hist, rand, maps, q_gmm0)
    save_results(args.out, NAME, metrics, fig)
    return metrics


if __name__ == "__main__":
    main()
