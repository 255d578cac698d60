"""Cup in a box with the Panda (thesis Section 7.3.4, in PyBullet simulation instead of the real robot).

Task: a cup held upright in the gripper must be put into a box that is covered at the top and the
bottom and open on its sides, starting from anywhere, without tilting the cup and without collisions.

Protocol:

1. Scene (PyBullet, DIRECT unless ``--gui``): the Panda of ``experiments/panda_scene.py``, a box
   (interior x ∈ [0.5, 0.7], y ∈ [−0.15, 0.15], z ∈ [0.08, 0.62] m; top and bottom plates, two
   posts at the back corners, the right side walled — see ``CupBoxScene``) and a cup (cylinder,
   radius 3 cm, height 9 cm) attached at the grasp frame. Motion is kinematic: the policy commands
   joint velocities, ``q_{t+1} = q_t + Δt q̇_t``; PyBullet is the collision checker (arm links and
   cup against the box and the floor).
2. Scripted demonstrator (documented stand-in for kinesthetic teaching): task-space waypoints —
   lift above the box if the cup starts over it, move to an approach point 12 cm outside the
   open side facing the start (front or left; from the right, in front of the box first), at the
   goal height, then into the box to the goal (0.6, 0, 0.15) — tracked at 0.2 m/s by damped
   least-squares differential IK on the grasp position and the hand's tilt (z axis down), with a
   nullspace pull to the neutral posture.
3. Policy: a BGMM on ``[q, q̇]`` (14-D), p(q̇ | q) (Sections 7.2.1, 7.3.4), learned from the
   demonstrations of 11 initial configurations (Fig. 7.5 b, left).
4. Queries: q(x) with 10 components in joint space fitted by reverse KL (Eq. 7.18) to
   ``exp(H₂ᵉᵖ(q) + β log p_sim(q) + β_lim f_limits(q) + α log p_upright(FK(q)))`` (Section 7.3.4);
   the queried configurations are the means of its heaviest components (Fig. 7.5 b, right). A
   query (or initial start) whose demonstration would collide is skipped (counted in the JSON).
5. Report: the fraction of query configurations (and of 200 samples of q) within the joint
   limits, their deviation from upright (angle between the hand z axis and −z), and the success
   rate (cup within 4 cm of the goal, no collision, tilt < 25° all along) of the BGMM policy and
   of the PoE policy (BGMM × a joint-space LQT expert, Section 7.2.2) from fixed random test
   configurations (50) before and after adding the queried demonstrations, and after adding as
   many random ones (``--random-reps`` runs, 5) — every arm from the same starts with the same
   rollout seed per start; the per-start outcomes are the raw data.
6. Claims (:func:`start_claims`): per policy × action mode, success after the queries > before,
   and > after the random demonstrations (against every random run), each an exact one-sided
   McNemar test over the starts, Holm-corrected over the claims (``cup_in_box_claims.md``).
7. Resumable: the units (``active.json``, ``random_RR.json``) are files in ``--runs``; a re-run
   skips the finished ones, ``--finished-only`` reports over them without running any.

Run: ``python -m anticipatory.experiments.policies.cup_in_box [--quick] [--out DIR] [--seed N] [--random-reps 5]
[--runs DIR] [--finished-only] [--gui]``.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pybullet as p
import torch
from tqdm import tqdm

from anticipatory.control.options import Option
from anticipatory.control.robots.panda import EEFrame, Panda
from anticipatory.experiments.common import atomic_write_json, experiment_parser, save_results, single_threaded, use_agg
from anticipatory.experiments.panda_scene import PandaScene
from anticipatory.experiments.policies.reaching_scene import BGMM_KWARGS as _REACHING_BGMM_KWARGS
from anticipatory.experiments.policies.stats import ALPHA, claims_markdown, finish_claims, paired_over_starts
from anticipatory.lfd.active import (
    InformationDensity,
    VariationalGMM,
    box_gaussian,
    box_signed_distance,
    clearance_log_density,
    fit_reverse_kl,
    joint_limit_log_density,
    upright_log_density,
)
from anticipatory.lfd.poe import LQTExpert, PoEPolicy
from anticipatory.lfd.policies import ActionMode, BGMMPolicy

__all__ = ["QueryTarget", "BGMM_KWARGS", "VARIANTS", "CupBoxScene", "demonstrate", "rollout", "tilt_angle",
           "cup_clearance_log_density", "start_claims", "main"]

NAME = "cup_in_box"
f64 = torch.float64

BOX_LO = np.array([0.5, -0.15, 0.08])  # interior
BOX_HI = np.array([0.7, 0.15, 0.62])
PLATE = 0.02
GOAL = np.array([0.6, 0.0, 0.15])
APPROACH = 0.12
CUP_RADIUS, CUP_HEIGHT = 0.03, 0.09
DT = 0.05
DOWN = np.array([0.0, 0.0, -1.0])
FLOOR_CLEARANCE = 0.1  # start configurations keep the cup at least this high (m)

#: Every BayesianGMM setting of the policy, pinned: the same as the 2D reaching experiment's
#: (scikit-learn's defaults, Section 7.3.4; components below 1 % weight dropped).
BGMM_KWARGS: dict = dict(_REACHING_BGMM_KWARGS)


class QueryTarget(Option):
    """The log target of q(x) (Eq. 7.18 with the Section 7.3.4 terms)."""

    __option__ = "target"

    #: ``H₂ᵉᵖ + β log p_sim + β_lim f_limits + α log p_upright`` (Section 7.3.4 as written).
    THESIS = "thesis"
    #: the same plus :func:`cup_clearance_log_density`: a demonstration can only start with the cup
    #: outside the box and above the floor (Section 7.3.3, "away from an undesirable region").
    FEASIBLE = "feasible"


def cup_clearance_log_density(model: Panda, q: torch.Tensor, margin: float = 0.03) -> torch.Tensor:
    """Soft log density of configurations q (*S, 7) whose cup is outside the box and above the floor.

    :func:`~anticipatory.lfd.active.clearance_log_density` of the signed distance (forward kinematics of the
    grasp frame) to the box interior inflated by 5 cm (the start condition of the closest-feasible
    search in :func:`main`; it contains the plates), plus the same of the height above
    ``FLOOR_CLEARANCE``; ≈ 0 beyond ``margin`` of clearance, steeply falling inside. → (*S,).
    """
    pos = model.fk(q).position  # (*S, 3)
    lo = torch.as_tensor(BOX_LO - 0.05, dtype=q.dtype)[None]
    hi = torch.as_tensor(BOX_HI + 0.05, dtype=q.dtype)[None]
    sd = box_signed_distance(pos, lo, hi)[..., 0]
    return clearance_log_density(sd, margin=margin) + clearance_log_density(pos[..., 2] - FLOOR_CLEARANCE,
                                                                             margin=margin)


def tilt_angle(rotation: torch.Tensor) -> torch.Tensor:
    """Angle (rad) between the hand z axis (the cup axis) and the world −z, rotation (*B, 3, 3) → (*B,)."""
    z = rotation[..., :, 2]
    return torch.arccos((-z[..., 2]).clamp(-1.0, 1.0))


class CupBoxScene:
    """The Panda scene plus the box and the cup; kinematic teleporting and collision queries."""

    def __init__(self, gui: bool = False, seed: int = 0) -> None:
        self.scene = PandaScene(gui=gui, seed=seed, ee_frame=EEFrame.GRASP)
        self.model = Panda(ee_frame=EEFrame.GRASP)
        cid = self.scene.client
        self.cid = cid
        cx, cy = (BOX_LO[:2] + BOX_HI[:2]) / 2
        hx, hy = (BOX_HI[:2] - BOX_LO[:2]) / 2 + PLATE
        shapes, pos = [], []
        for z in (BOX_LO[2] - PLATE / 2, BOX_HI[2] + PLATE / 2):  # bottom and top plates
            shapes.append([hx, hy, PLATE / 2])
            pos.append([cx, cy, z])
        hz = (BOX_HI[2] - BOX_LO[2]) / 2
        for sy in (-1, 1):  # two posts at the back corners hold the top plate
            shapes.append([PLATE / 2, PLATE / 2, hz])
            pos.append([cx + hx - PLATE / 2, cy + sy * (hy - PLATE / 2), BOX_LO[2] + hz])
        # the right side (−y) is closed by a wall: with the Panda's elbow, an entry from −y under the
        # top plate is not reachable without collision; the front and the left side stay open
        shapes.append([hx, PLATE / 2, hz])
        pos.append([cx, BOX_LO[1] - PLATE / 2, BOX_LO[2] + hz])
        col = p.createCollisionShapeArray(
            [p.GEOM_BOX] * len(shapes), halfExtents=shapes, collisionFramePositions=pos, physicsClientId=cid
        )
        vis = p.createVisualShapeArray(
            [p.GEOM_BOX] * len(shapes), halfExtents=shapes, visualFramePositions=pos,
            rgbaColors=[[0.9, 0.9, 0.9, 1.0]] * len(shapes), physicsClientId=cid,
        )
        self.box = p.createMultiBody(0.0, col, vis, physicsClientId=cid)
        ccol = p.createCollisionShape(p.GEOM_CYLINDER, radius=CUP_RADIUS, height=CUP_HEIGHT, physicsClientId=cid)
        cvis = p.createVisualShape(p.GEOM_CYLINDER, radius=CUP_RADIUS, length=CUP_HEIGHT,
                                   rgbaColor=[0.8, 0.2, 0.2, 1.0], physicsClientId=cid)
        self.cup = p.createMultiBody(0.0, ccol, cvis, physicsClientId=cid)

    def close(self) -> None:
        self.scene.close()

    def set(self, q: np.ndarray) -> None:
        """Teleport the arm to q (7,) and the cup to the grasp frame (cup axis = hand z axis)."""
        self.scene.set_joint_states(q)
        ls = p.getLinkState(self.scene.robot, self.scene.ee_link, computeForwardKinematics=True,
                            physicsClientId=self.cid)
        p.resetBasePositionAndOrientation(self.cup, ls[4], ls[5], physicsClientId=self.cid)

    def in_collision(self, q: np.ndarray) -> bool:
        """Arm links or cup touching the box, or arm links (beyond the base) or cup touching the floor."""
        self.set(q)
        cid = self.cid
        if p.getClosestPoints(self.scene.robot, self.box, 0.0, physicsClientId=cid):
            return True
        if p.getClosestPoints(self.cup, self.box, 0.0, physicsClientId=cid):
            return True
        plane = self.scene.plane
        if p.getClosestPoints(self.cup, plane, 0.0, physicsClientId=cid):
            return True
        return any(c[3] > 0 for c in p.getClosestPoints(self.scene.robot, plane, 0.0, physicsClientId=cid))


def _ik_step(model: Panda, q: torch.Tensor, v: torch.Tensor, k_tilt: float = 2.0, k_null: float = 0.5):
    """Joint velocity (*B, 7) for grasp velocity v (*B, 3) + tilt correction (hand z → −z) + nullspace
    pull to the neutral posture, by damped least squares on [position; roll/pitch rate] (yaw free)."""
    pose, J = model.fk_jacobian(q)
    z = pose.rotation[..., :, 2]
    down = torch.tensor(DOWN, dtype=q.dtype).expand_as(z)
    w = k_tilt * torch.linalg.cross(z, down, dim=-1)  # angular velocity aligning z with −z
    Jt = torch.cat([J[..., :3, :], J[..., 3:5, :]], -2)  # (*B, 5, 7)
    et = torch.cat([v, w[..., :2]], -1)
    JJt = Jt @ Jt.transpose(-1, -2) + 1e-4 * torch.eye(5, dtype=q.dtype)
    dq = (Jt.transpose(-1, -2) @ torch.linalg.solve(JJt, et.unsqueeze(-1))).squeeze(-1)
    null = k_null * (model.q_neutral.to(q.dtype) - q)
    proj = Jt.transpose(-1, -2) @ torch.linalg.solve(JJt, (Jt @ null.unsqueeze(-1)))
    return dq + null - proj.squeeze(-1), pose


def _waypoints(start: np.ndarray) -> list[np.ndarray]:
    """Task-space waypoints from the start grasp position: (lift), approach side, goal."""
    wps = []
    z = start[2]
    over = np.all((start[:2] > BOX_LO[:2] - 0.08) & (start[:2] < BOX_HI[:2] + 0.08))
    if over:  # above the box: lift clear of the top plate first
        z = max(z, BOX_HI[2] + 0.15)
        wps.append(np.array([start[0], start[1], z]))
    if start[1] > BOX_HI[1] and (start[0] > BOX_LO[0] or start[1] - BOX_HI[1] > BOX_LO[0] - start[0]):
        side = np.array([GOAL[0], BOX_HI[1] + APPROACH])  # left opening
    else:
        side = np.array([BOX_LO[0] - APPROACH, GOAL[1]])  # front opening
        if start[0] > BOX_LO[0] - APPROACH:  # beside the box (right wall side): first step in front of it
            wps.append(np.array([BOX_LO[0] - APPROACH, start[1], z]))
    wps.append(np.array([side[0], side[1], z]))
    wps.append(np.array([side[0], side[1], GOAL[2]]))
    wps.append(GOAL.copy())
    return wps


def demonstrate(model: Panda, q0: np.ndarray, speed: float = 0.2, max_steps: int = 400):
    """The scripted demonstrator from configuration q0 (7,): joint states (T, 7) and velocities (T, 7)."""
    q = torch.as_tensor(q0, dtype=f64).clone()
    start = model.fk(q).position.numpy()
    wps = _waypoints(start)
    k = 0
    qs, dqs = [], []
    for _ in range(max_steps):
        pos = model.fk(q).position.numpy()
        while k < len(wps) - 1 and np.linalg.norm(wps[k] - pos) < 0.02:
            k += 1
        d = wps[k] - pos
        dist = np.linalg.norm(d)
        vmag = speed if k < len(wps) - 1 else min(speed, 2.0 * dist)
        v = torch.as_tensor(vmag * d / max(dist, 1e-9), dtype=f64)
        dq, _ = _ik_step(model, q, v)
        qs.append(q.numpy().copy())
        dqs.append(dq.numpy().copy())
        q = q + DT * dq
        if k == len(wps) - 1 and dist < 0.005:
            break
    return np.asarray(qs), np.asarray(dqs)


def _start_configs(n: int, rng: np.random.Generator, model: Panda, cb: CupBoxScene) -> np.ndarray:
    """Upright collision-free configurations whose cup is outside the box, cycling over the front,
    left and right open sides; batched differential IK from perturbed neutral postures."""
    out: list[np.ndarray] = []
    while len(out) < n:
        m = 4 * n
        side = np.arange(m) % 3
        front = np.stack([rng.uniform(0.25, 0.42, m), rng.uniform(-0.3, 0.3, m), rng.uniform(0.15, 0.55, m)], 1)
        sgn = np.where(side == 1, 1.0, -1.0)
        lateral = np.stack([rng.uniform(0.4, 0.7, m), sgn * rng.uniform(0.28, 0.45, m), rng.uniform(0.15, 0.55, m)], 1)
        target = np.where((side == 0)[:, None], front, lateral)
        q = model.q_neutral + torch.as_tensor(rng.normal(0, 0.15, (m, 7)), dtype=f64)
        tt = torch.as_tensor(target, dtype=f64)
        for _ in range(60):
            v = (2.0 * (tt - model.fk(q).position)).clamp(-0.5, 0.5)
            dq, _ = _ik_step(model, q, v, k_tilt=4.0, k_null=0.2)
            q = q + 0.5 * dq
        pose = model.fk(q)
        good = (
            ((pose.position - tt).norm(dim=-1) < 0.02)
            & (tilt_angle(pose.rotation) < math.radians(5))
            & (q > model.q_min + 0.05).all(-1)
            & (q < model.q_max - 0.05).all(-1)
        )
        idx = np.flatnonzero(good.numpy())
        rank = np.array([np.sum(side[idx[:j]] == side[i]) for j, i in enumerate(idx)], dtype=int)
        for i in idx[np.lexsort((side[idx], rank))]:  # round robin over the three sides
            if len(out) < n and not cb.in_collision(q[i].numpy()):
                out.append(q[i].numpy())
    return np.asarray(out)


def rollout(policy: BGMMPolicy, model: Panda, cb: CupBoxScene, q0: np.ndarray, n_steps: int,
            generator: torch.Generator, mode: ActionMode | str = ActionMode.SAMPLE) -> dict:
    """Run the policy from q0 (7,) — sampled actions, or the conditional mean (GMR) with
    ``mode="mean"`` — : success, collision, max tilt, final distance to the goal."""
    mode = ActionMode.parse(mode)
    q = torch.as_tensor(q0, dtype=f64)
    max_tilt, collided, reached = 0.0, False, False
    dist = float("inf")
    traj = [q.numpy().copy()]
    for _ in range(n_steps):
        with torch.no_grad():
            dq = policy.act(q[None], mode, generator)[0]
        q = q + DT * dq
        traj.append(q.numpy().copy())
        pose = model.fk(q)
        max_tilt = max(max_tilt, float(tilt_angle(pose.rotation)))
        dist = float(np.linalg.norm(pose.position.numpy() - GOAL))
        if cb.in_collision(q.numpy()):
            collided = True
            break
        if dist < 0.04:
            reached = True
            break
        if not bool(torch.isfinite(q).all()) or float(q.abs().max()) > 10:
            break
    success = reached and not collided and max_tilt < math.radians(25)
    return {"success": success, "collided": collided, "reached": reached, "max_tilt": max_tilt,
            "final_dist": dist, "traj": np.asarray(traj)}


#: The evaluated policies × action modes: BGMM and PoE, sampled actions (as in Figs. 7.1/7.4) and the
#: conditional mean.
VARIANTS = ("bgmm_sample", "poe_sample", "bgmm_mean", "poe_mean")


def _evaluate(policy, model, cb, starts, n_steps, seed, mode=ActionMode.SAMPLE):
    """Rollouts from every start (start i with the rollout seed ``seed + i``, the same for every
    arm): per-start raw outcomes ``{"success": [bool]*M, "collided", "reached", "max_tilt_deg",
    "final_dist"}`` and the rollouts."""
    res = [rollout(policy, model, cb, q0, n_steps, torch.Generator().manual_seed(seed + i), mode)
           for i, q0 in enumerate(starts)]
    raw = {"success": [bool(r["success"]) for r in res], "collided": [bool(r["collided"]) for r in res],
           "reached": [bool(r["reached"]) for r in res],
           "max_tilt_deg": [float(np.degrees(r["max_tilt"])) for r in res],
           "final_dist": [float(r["final_dist"]) for r in res]}
    return raw, res


def _rates(raw: dict) -> dict:
    """Success, collision and reach rates and the mean max tilt of per-start outcomes."""
    return {"success_rate": float(np.mean(raw["success"])), "collision_rate": float(np.mean(raw["collided"])),
            "reach_rate": float(np.mean(raw["reached"])), "mean_max_tilt_deg": float(np.mean(raw["max_tilt_deg"]))}


def _collision_free(cb: CupBoxScene, qd: np.ndarray) -> bool:
    return not any(cb.in_collision(q) for q in qd[::2])


def _fit(qs: list[np.ndarray], dqs: list[np.ndarray], seed: int, n_components: int) -> BGMMPolicy:
    X = torch.from_numpy(np.concatenate(qs))
    U = torch.from_numpy(np.concatenate(dqs))
    return BGMMPolicy.fit(X, U, n_components=n_components, random_state=seed, **BGMM_KWARGS)


def _poe(policy: BGMMPolicy, qs: list[np.ndarray], temperature: float = 1.0) -> PoEPolicy:
    """PoE (Section 7.2.2) with a joint-space stationary LQT expert attracting q to the mean final
    demonstrated configuration (A = I, B = Δt I, Q = R = I: u ≈ −(q − q_goal), std ≈ 1 rad/s)."""
    eye = torch.eye(7, dtype=f64)
    q_goal = torch.from_numpy(np.mean([a[-1] for a in qs], 0))
    return PoEPolicy(policy, LQTExpert(eye, DT * eye, eye, eye, q_goal, temperature=temperature))


def _evaluate_all(policy, demos_q, model, cb, test, n_steps, seed) -> tuple[dict, list]:
    """Every variant of :data:`VARIANTS` from the same starts and rollout seeds: ``{variant: raw}``
    and the BGMM sampled-action rollouts."""
    out, res = {}, None
    for v in VARIANTS:
        name, mode = v.split("_")
        pol = policy if name == "bgmm" else _poe(policy, demos_q)
        out[v], r = _evaluate(pol, model, cb, test, n_steps, seed, mode)
        if v == "bgmm_sample":
            res = r
    return out, res


def _initial_demos(cb: CupBoxScene, seed: int, n_init: int):
    """The initial demonstrations: a start whose scripted demonstration collides is replaced (a
    teacher would not demonstrate a collision). → (qs, dqs, starts (n_init, 7), rejected)."""
    model, rng = cb.model, np.random.default_rng(seed)
    qs, dqs, start_list, rejected = [], [], [], 0
    while len(qs) < n_init:
        for q0 in _start_configs(n_init, rng, model, cb):
            qd, dqd = demonstrate(model, q0)
            if len(qs) < n_init and _collision_free(cb, qd):
                qs.append(qd)
                dqs.append(dqd)
                start_list.append(q0)
            else:
                rejected += 1
    return qs, dqs, np.asarray(start_list), rejected


def _active_unit(cb, cfg: dict, test: np.ndarray, qs, dqs, starts, quick: bool) -> dict:
    """Before and after the queried demonstrations (Section 7.3.4): the per-start outcomes of every
    variant, the queries and their statistics, and the positions the figure draws."""
    model = cb.model
    seed, n_steps, eval_seed = cfg["seed"], cfg["rollout_steps"], cfg["seed"] + 7
    qs, dqs = list(qs), list(dqs)
    policy = _fit(qs, dqs, seed, cfg["n_components"])
    before, _ = _evaluate_all(policy, qs, model, cb, test, n_steps, eval_seed)
    # q(x) in joint space: Eq. (7.17) + joint limits + upright orientation (Section 7.3.4)
    lo, hi = model.q_min, model.q_max
    q_ref = model.fk(model.q_neutral).quaternion
    std_up = torch.tensor([0.15, 0.15, 10.0], dtype=f64)  # tilt penalised, yaw about vertical free

    def f_limits(x):
        return cfg["beta_limits"] * joint_limit_log_density(x, lo, hi, margin=0.1, sigma=0.5)

    def f_upright(x):
        return cfg["alpha"] * upright_log_density(model.fk(x).quaternion, q_ref, std_up)

    extra = [f_limits, f_upright]
    if QueryTarget.parse(cfg["target"]) is QueryTarget.FEASIBLE:
        extra.append(lambda x: cup_clearance_log_density(model, x))
    target = InformationDensity(policy.bgmm, list(range(7)), box_gaussian(lo, hi), beta=cfg["beta"], extra=extra)
    gen = torch.Generator().manual_seed(seed)
    nq = cfg["q_components"]
    init = torch.from_numpy(np.concatenate(qs))[torch.randperm(sum(len(a) for a in qs), generator=gen)]
    qgmm = VariationalGMM(init[:nq] + 0.3 * torch.randn(nq, 7, generator=gen, dtype=f64), std=0.3)
    kl = fit_reverse_kl(qgmm, target, n_steps=cfg["q_steps"], n_samples=8, lr=0.03, generator=gen)
    with torch.no_grad():
        dist = qgmm.distribution()
        order = dist.log_weights.argsort(descending=True)
        queries = dist.means[order[: cfg["n_queries"]]].clone()
        samples = dist.sample(200, generator=gen)

    def stats(Q):
        Q = Q.detach()
        within = ((Q >= lo) & (Q <= hi)).all(-1).double().mean().item()
        tilt = torch.rad2deg(tilt_angle(model.fk(Q).rotation))
        return within, tilt.mean().item(), tilt.max().item()

    qw, qt_mean, qt_max = stats(queries)
    sw, st_mean, st_max = stats(samples)
    query_np = queries.numpy()
    # a query whose configuration (or demonstration) is not feasible moves to the closest feasible
    # configuration (Section 7.3.4): the nearest sample of q, in joint space, that is collision
    # free, within the limits, upright (< 15°), with the cup outside the box, and whose
    # demonstration is collision free
    cand = samples.numpy()
    cand_pos = model.fk(samples).position.numpy()
    cand_tilt = np.degrees(tilt_angle(model.fk(samples).rotation).numpy())
    outside = ~np.all((cand_pos > BOX_LO - 0.05) & (cand_pos < BOX_HI + 0.05), axis=1)
    cand_ok = outside & (cand_tilt < 15) & np.all((cand > lo.numpy() + 0.02) & (cand < hi.numpy() - 0.02), axis=1)
    added, moved, skipped, used = 0, 0, 0, set()
    executed = []
    for q0 in tqdm(query_np, desc="queried demonstrations", disable=quick):
        order_c = np.argsort(np.linalg.norm(cand - q0, axis=1))
        options = [(-1, q0)] + [(int(j), cand[j]) for j in order_c if cand_ok[j] and int(j) not in used]
        for j, qc in options[:30]:
            if np.any(qc < lo.numpy()) or np.any(qc > hi.numpy()) or cb.in_collision(qc):
                continue
            qd, dqd = demonstrate(model, qc)
            if _collision_free(cb, qd):
                qs.append(qd)
                dqs.append(dqd)
                executed.append(qc)
                added += 1
                if j >= 0:
                    moved += 1
                    used.add(j)
                break
        else:
            skipped += 1
    after, res_after = _evaluate_all(_fit(qs, dqs, seed, cfg["n_components"]), qs, model, cb, test, n_steps,
                                     eval_seed)
    return {
        "before": before, "after_queries": after,
        "queries_added": added, "queries_moved_to_closest_feasible": moved, "queries_skipped_collision": skipped,
        "executed_query_configurations": np.asarray(executed), "query_configurations": query_np,
        "query_within_joint_limits": qw, "query_tilt_deg_mean": qt_mean, "query_tilt_deg_max": qt_max,
        "q_samples_within_joint_limits": sw, "q_samples_tilt_deg_mean": st_mean, "q_samples_tilt_deg_max": st_max,
        "q_entropy": kl.entropy[-1], "q_fit_steps": kl.n_steps,
        # for the figure: cup positions of the demonstrations, starts, queries, 10 test rollouts
        "plot": {"start_pos": model.fk(torch.from_numpy(starts)).position.numpy(),
                 "query_pos": model.fk(queries).position.numpy(),
                 "demo_pos": [model.fk(torch.from_numpy(a)).position.numpy() for a in qs],
                 "traj_pos": [model.fk(torch.from_numpy(r["traj"])).position.numpy() for r in res_after[:10]]},
    }


def _random_unit(cb, cfg: dict, test: np.ndarray, qs, dqs, added: int, rep: int) -> dict:
    """Random-query run ``rep``: as many added demonstrations as the active run, from random start
    configurations (the distribution of the initial and test starts, rng seed + 100 + rep), with the
    same collision rule and evaluation."""
    model = cb.model
    rqs, rdqs, rstarts = list(qs), list(dqs), []
    rrng = np.random.default_rng(cfg["seed"] + 100 + rep)
    while len(rqs) < len(qs) + added:
        for q0 in _start_configs(max(added, 1), rrng, model, cb):
            qd, dqd = demonstrate(model, q0)
            if len(rqs) < len(qs) + added and _collision_free(cb, qd):
                rqs.append(qd)
                rdqs.append(dqd)
                rstarts.append(q0)
    raw, _ = _evaluate_all(_fit(rqs, rdqs, cfg["seed"], cfg["n_components"]), rqs, model, cb, test,
                           cfg["rollout_steps"], cfg["seed"] + 7)
    return {"after_random": raw, "rep": rep, "random_starts": np.asarray(rstarts).reshape(-1, 7)}


def _load(path: Path, cfg: dict) -> dict | None:
    if not path.exists():
        return None
    unit = json.loads(path.read_text())
    if unit.get("config") != cfg:
        raise ValueError(f"{path} was run with another configuration ({unit.get('config')} != {cfg}): "
                         "pass another --runs folder or delete it")
    return unit["result"]


def start_claims(active: dict, randoms: list[dict]) -> dict[str, dict]:
    """The claims of the study as exact one-sided McNemar tests over the shared test starts, Holm-
    corrected over all of them: per variant, success after the queries > before, and > after as
    many random demonstrations (against every random run: the largest p, intersection–union)."""
    cl = {}
    for v in VARIANTS:
        after = active["after_queries"][v]["success"]
        cl[f"{v}_queries_over_before"] = paired_over_starts(
            after, [active["before"][v]["success"]], f"{v}: success after the queries > before")
        if randoms:
            cl[f"{v}_queries_over_random"] = paired_over_starts(
                after, [r["after_random"][v]["success"] for r in randoms],
                f"{v}: success after the queries > after as many random demos")
    return finish_claims(cl)


def _clopper_pearson(k: int, n: int) -> tuple[float, float]:
    """Exact 95 % interval of a binomial proportion k/n."""
    from scipy.stats import beta

    lo = 0.0 if k == 0 else float(beta.ppf(0.025, k, n - k + 1))
    hi = 1.0 if k == n else float(beta.ppf(0.975, k + 1, n - k))
    return lo, hi


@single_threaded
def main(argv: Sequence[str] | None = None) -> dict:
    parser = experiment_parser(NAME, __doc__.splitlines()[0])
    parser.add_argument("--n-components", type=int, default=10, help="BGMM components (max)")
    parser.add_argument("--q-components", type=int, default=10, help="components of q(x)")
    parser.add_argument("--n-queries", type=int, default=None, help="queried demonstrations (5)")
    parser.add_argument("--beta", type=float, default=1.0, help="weight of log p_sim")
    parser.add_argument("--beta-limits", type=float, default=1.0, help="weight of f_limits")
    parser.add_argument("--alpha", type=float, default=1.0, help="weight of log p_upright")
    parser.add_argument("--target", default=QueryTarget.FEASIBLE.value, choices=[t.value for t in QueryTarget],
                        help="log target of q: 'feasible' (default, + cup clearance) or 'thesis' (Section 7.3.4)")
    parser.add_argument("--n-init", type=int, default=None, help="initial demonstrations (11)")
    parser.add_argument("--q-steps", type=int, default=None, help="reverse-KL steps of the q fit (300)")
    parser.add_argument("--n-test", type=int, default=None, help="fixed test configurations (50)")
    parser.add_argument("--rollout-steps", type=int, default=None, help="steps per evaluation rollout (200)")
    parser.add_argument("--random-reps", type=int, default=None, help="random-query runs (5)")
    parser.add_argument("--runs", type=Path, default=None,
                        help="folder of the per-unit result files (default OUT/cup_in_box_runs: active.json, "
                             "random_RR.json); a re-run skips the units already there")
    parser.add_argument("--finished-only", action="store_true",
                        help="report over the units already finished in --runs, running none")
    args = parser.parse_args(argv)
    quick = args.quick
    cfg = {
        "seed": args.seed, "target": QueryTarget.parse(args.target).value,
        "n_init": args.n_init if args.n_init is not None else (4 if quick else 11),
        "n_queries": args.n_queries if args.n_queries is not None else (2 if quick else 5),
        "n_test": args.n_test if args.n_test is not None else (2 if quick else 50),
        "rollout_steps": args.rollout_steps if args.rollout_steps is not None else (80 if quick else 200),
        "q_steps": args.q_steps if args.q_steps is not None else (20 if quick else 300),
        "n_components": args.n_components, "q_components": args.q_components, "beta": args.beta,
        "beta_limits": args.beta_limits, "alpha": args.alpha,
    }
    n_reps = args.random_reps if args.random_reps is not None else (1 if quick else 5)
    runs = Path(args.runs) if args.runs is not None else Path(args.out) / f"{NAME}_runs"
    runs.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    active = _load(runs / "active.json", cfg)
    randoms = {r: _load(runs / f"random_{r:02d}.json", cfg) for r in range(n_reps)}
    ran = []
    if args.finished_only:
        if active is None:
            raise ValueError(f"--finished-only: the active run has not finished in {runs}")
    elif active is None or any(v is None for v in randoms.values()):
        cb = CupBoxScene(gui=args.gui, seed=args.seed)
        try:
            test = _start_configs(cfg["n_test"], np.random.default_rng(args.seed + 1000), cb.model, cb)
            qs, dqs, starts, rejected = _initial_demos(cb, args.seed, cfg["n_init"])
            if active is None:
                active = _active_unit(cb, cfg, test, qs, dqs, starts, quick)
                active.update(initial_starts_rejected=rejected, test_configurations=test)
                atomic_write_json(runs / "active.json", {"config": cfg, "result": active})
                active = _load(runs / "active.json", cfg)
                ran.append("active")
            for r in tqdm(range(n_reps), desc="random-query runs", disable=quick):
                if randoms[r] is None:
                    unit = _random_unit(cb, cfg, test, qs, dqs, active["queries_added"], r)
                    atomic_write_json(runs / f"random_{r:02d}.json", {"config": cfg, "result": unit})
                    randoms[r] = _load(runs / f"random_{r:02d}.json", cfg)
                    ran.append(f"random_{r:02d}")
        finally:
            cb.close()
    finished = [randoms[r] for r in range(n_reps) if randoms[r] is not None]
    claims = start_claims(active, finished)
    ev_before = {v: _rates(active["before"][v]) for v in VARIANTS}
    ev_after = {v: _rates(active["after_queries"][v]) for v in VARIANTS}
    ev_random = [{v: _rates(r["after_random"][v]) for v in VARIANTS} for r in finished]
    rand_mean = {v: float(np.mean([e[v]["success_rate"] for e in ev_random])) if ev_random else float("nan")
                 for v in VARIANTS}
    metrics = {
        "quick": quick,
        "seed": args.seed,
        "config": cfg,
        "n_initial_demos": cfg["n_init"],
        "initial_starts_rejected": active["initial_starts_rejected"],
        "n_queries": cfg["n_queries"],
        **{k: active[k] for k in ("queries_added", "queries_moved_to_closest_feasible", "queries_skipped_collision",
                                  "executed_query_configurations", "query_configurations",
                                  "query_within_joint_limits", "query_tilt_deg_mean", "query_tilt_deg_max",
                                  "q_samples_within_joint_limits", "q_samples_tilt_deg_mean",
                                  "q_samples_tilt_deg_max", "q_entropy", "q_fit_steps")},
        "target": cfg["target"],
        "bgmm_kwargs": BGMM_KWARGS,
        # sampled actions (as in Figs. 7.1/7.4) — the historical keys; random: the first run
        "before": ev_before["bgmm_sample"],
        "after": ev_after["bgmm_sample"],
        "before_poe": ev_before["poe_sample"],
        "after_poe": ev_after["poe_sample"],
        # every policy × action mode: rates before, after the queried demonstrations, after as many
        # random ones (per random run)
        "evaluation": {"before": ev_before, "after_queries": ev_after, "after_random": ev_random},
        "success_change": {
            v: {"before": ev_before[v]["success_rate"], "after_queries": ev_after[v]["success_rate"],
                "after_random": rand_mean[v],
                "after_random_per_run": [e[v]["success_rate"] for e in ev_random],
                "change_queries": ev_after[v]["success_rate"] - ev_before[v]["success_rate"],
                "change_random": rand_mean[v] - ev_before[v]["success_rate"]}
            for v in VARIANTS
        },
        # raw per-test-start success flags of every arm (the claims are computed from these)
        "per_start_success": {
            "before": {v: active["before"][v]["success"] for v in VARIANTS},
            "after_queries": {v: active["after_queries"][v]["success"] for v in VARIANTS},
            "after_random": [{v: r["after_random"][v]["success"] for v in VARIANTS} for r in finished],
        },
        "claims": claims,
        "alpha": ALPHA,
        "n_test": cfg["n_test"],
        "rollout_steps": cfg["rollout_steps"],
        "random_reps_requested": n_reps,
        "random_reps_finished": len(finished),
        "units_run_now": ran,
        "wall_time_s": time.time() - t0,
    }
    save_results(args.out, NAME, metrics)  # the metrics first: a long run is not lost to a plotting error
    note = (f"`python -m anticipatory.experiments.policies.cup_in_box` — {cfg['n_test']} fixed test starts (the same "
            f"for every arm and the same rollout seed per start), {len(finished)} of {n_reps} random-query runs "
            f"finished, {active['queries_added']} demonstrations added per arm. a, b: success rates (b: mean over "
            f"the random runs); exact one-sided McNemar per pair of arms; Holm over the {len(claims)} claims; "
            f"holds = Holm-adjusted p < {ALPHA}.")
    (Path(args.out) / f"{NAME}_claims.md").write_text(claims_markdown("Claims of cup_in_box over test starts", claims,
                                                                      note))
    use_agg()
    import matplotlib.pyplot as plt

    pl = active["plot"]
    start_pos, query_pos = np.asarray(pl["start_pos"]), np.asarray(pl["query_pos"])
    demo_pos = [np.asarray(a) for a in pl["demo_pos"]]
    fig = plt.figure(figsize=(19, 5.5))
    ax = fig.add_subplot(1, 3, 1, projection="3d")
    n_init = cfg["n_init"]
    for dp in demo_pos[:n_init]:
        ax.plot(dp[:, 0], dp[:, 1], dp[:, 2], "r-", lw=1)
    for dp in demo_pos[n_init:]:
        ax.plot(dp[:, 0], dp[:, 1], dp[:, 2], "b-", lw=1)
    ax.scatter(*start_pos.T, c="r", marker="x", label="initial configurations (Fig. 7.5b left)")
    ax.scatter(*query_pos.T, c="b", marker="o", label="queried configurations (Fig. 7.5b right)")
    xs, ys = [BOX_LO[0], BOX_HI[0], BOX_HI[0], BOX_LO[0], BOX_LO[0]], [BOX_LO[1], BOX_LO[1], BOX_HI[1], BOX_HI[1],
                                                                      BOX_LO[1]]
    for z in (BOX_LO[2], BOX_HI[2]):
        ax.plot(xs, ys, [z] * 5, "k-")
    ax.set_title("cup positions of the demonstrations (red: initial, blue: queried)", fontsize=9)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.legend(fontsize=7)
    ax = fig.add_subplot(1, 3, 2, projection="3d")
    for tp in pl["traj_pos"]:
        tp = np.asarray(tp)
        ax.plot(tp[:, 0], tp[:, 1], tp[:, 2], "-", lw=1)
    for z in (BOX_LO[2], BOX_HI[2]):
        ax.plot(xs, ys, [z] * 5, "k-")
    ax.set_title(f"BGMM policy (sampled actions) after the queries: cup paths from the first {len(pl['traj_pos'])} "
                 f"of the {cfg['n_test']} test starts", fontsize=8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax = fig.add_subplot(1, 3, 3)
    n = cfg["n_test"]
    width = 0.27
    for j, (arm, color) in enumerate((("before", "0.6"), ("after_queries", "C3"), ("after_random", "C0"))):
        for i, v in enumerate(VARIANTS):
            if arm == "after_random":
                if not finished:
                    continue
                runs_k = [int(np.sum(r["after_random"][v]["success"])) for r in finished]
                k_tot, n_tot = sum(runs_k), n * len(runs_k)
                ax.scatter(np.full(len(runs_k), i + (j - 1) * width), np.asarray(runs_k) / n, s=10, c="k", zorder=3)
            else:
                k_tot, n_tot = int(np.sum(active[arm][v]["success"])), n
            lo, hi = _clopper_pearson(k_tot, n_tot)
            rate = k_tot / n_tot
            ax.bar(i + (j - 1) * width, rate, width, color=color, label=arm.replace("_", " ") if i == 0 else None)
            ax.errorbar(i + (j - 1) * width, rate, [[rate - lo], [hi - rate]], color="k", capsize=3)
    for i, v in enumerate(VARIANTS):
        c = claims[f"{v}_queries_over_random"] if finished else claims[f"{v}_queries_over_before"]
        ax.text(i, 1.02, f"p_Holm={c['p_holm']:.2g}", ha="center", fontsize=7)
    ax.set_xticks(range(len(VARIANTS)), [v.replace("_", "\n") for v in VARIANTS])
    ax.set_ylim(0, 1.1)
    ax.set_ylabel("success rate")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(0.0, 0.92))
    ax.set_title(f"success from {n} fixed test starts; bars: 95 % Clopper-Pearson interval over the starts\n"
                 f"(random: {len(finished)} runs pooled, dots = each run); text: McNemar p (Holm), queries > random",
                 fontsize=8)
    fig.suptitle(f"cup_in_box: one active run (seed {args.seed}) and {len(finished)} random-query runs of "
                 f"{active['queries_added']} added demonstrations each, {n} test starts", fontsize=10)
    save_results(args.out, NAME, metrics, fig)
    return metrics


if __name__ == "__main__":
    main()
