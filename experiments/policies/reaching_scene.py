"""The 2-D reaching scene of Section 7.3 and the BGMM settings shared by the policy experiments.

Region, obstacles, feasibility density and the scripted demonstrator.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass

import numpy as np
import torch

from anticipatory.lfd.active import (
    box_signed_distance,
    clearance_log_density,
    joint_limit_log_density,
)

__all__ = ["BGMM_KWARGS", "SCENE", "Scene", "demonstrate", "feasibility_log_density", "rect_signed_distance",
           "segments_hit_rects", "shortest_path"]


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


#: Every BayesianGMM setting of the policy, pinned so that the library's defaults never change this
#: experiment: scikit-learn's defaults (Section 7.3.4 uses them; the mean prior β₀ = 1 at the data
#: mean, the Wishart prior ν₀ = D, W₀⁻¹ = the data covariance are all data-derived, hence affine
#: equivariant: rescaling x or u rescales the posterior and shifts every H₂ by a constant), and
#: components below 1 % weight dropped (they hold almost no data, and their predictive dof
#: ν + 1 − D ≈ 1 makes the moment-matched marginal p(x) infinite, Section 7.3.2).
BGMM_KWARGS: dict = {
    "weight_prior": "dirichlet_process",
    "weight_concentration_prior": None,
    "mean_precision_prior": 1.0,
    "mean_prior": None,
    "degrees_of_freedom_prior": None,
    "covariance_prior": None,
    "max_iter": 100,
    "tol": 1e-3,
    "reg_covar": 1e-6,
    "n_init": 1,
    "init_params": "kmeans",
    "prune_below": 0.01,
    "min_count": 0.0,  # keep every component the 1 % pruning keeps (the library may add such options)
}


def rect_signed_distance(x: torch.Tensor, rects: np.ndarray, inflate: float = 0.0) -> torch.Tensor:
    """Signed distance of points x (*S, 2) to each rectangle (R, 4) inflated by ``inflate`` → (*S, R)
    (positive outside, negative inside; :func:`~anticipatory.lfd.active.box_signed_distance`)."""
    r = torch.as_tensor(rects, dtype=x.dtype, device=x.device)  # (R, 4): xmin, xmax, ymin, ymax
    return box_signed_distance(x, r[:, [0, 2]] - inflate, r[:, [1, 3]] + inflate)


def feasibility_log_density(x: torch.Tensor, scene: Scene = SCENE, margin: float = 0.2) -> torch.Tensor:
    """Soft log density of the states a demonstration can start from, x (*S, 2) → (*S,).

    ``f_limits`` of Section 7.3.4 (:func:`~anticipatory.lfd.active.joint_limit_log_density`) on the region
    bounds plus :func:`~anticipatory.lfd.active.clearance_log_density` of the signed distance to every obstacle
    inflated by the scene's margin (the demonstrator's feasible set, :meth:`Scene.feasible`): ≈ 0
    at clearances beyond ``margin``, ≈ −6.6 at ``margin·e^{−1.5}``, then falling linearly and steeply
    (≈ 150 per unit at margin 0.2) into infeasible states.
    """
    lo = x.new_full((2,), scene.low)
    hi = x.new_full((2,), scene.high)
    out = joint_limit_log_density(x, lo, hi, margin=margin, sigma=0.5)
    sd = rect_signed_distance(x, scene.rects, scene.margin)  # (*S, R)
    return out + clearance_log_density(sd, margin=margin, sigma=0.5).sum(-1)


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
