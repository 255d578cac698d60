"""PyBullet planar-pushing scene of thesis Section 6.1.6 (Figs. 6.4–6.5).

A table (the plane ``z = 0``), a 3-D box slider of half side ``r_s = 6 cm`` and a cylindrical pusher
of radius ``r_p = 0.5 cm``. The pusher is a velocity-controlled body: a dynamic cylinder held by a
stiff fixed constraint whose pivot moves with the commanded velocity (it floats 5 mm above the
table, so only the slider touches it). The controller's state and control are those of the model
(:mod:`anticipatory.control.dynamics`, Appendix A.1): ``x = [x, y, θ, q_f, v]`` with the pusher position ``q_f``
and velocity ``v`` in the slider frame, ``u`` the pusher acceleration in the slider frame; the
scene integrates ``v += u dt`` and drives the pusher at the world velocity ``R_θ v`` for ``dt``.

Friction: PyBullet multiplies the coefficients of the two touching bodies, so the table's lateral
friction is 1, the slider's is ``mu_table`` (slider-table) and the pusher's ``mu_pusher /
mu_table``, giving the pusher-slider coefficient ``μ_p = mu_pusher`` of the model. DIRECT mode
unless ``gui=True``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["PushingSceneConfig", "PushingScene"]


@dataclass(frozen=True)
class PushingSceneConfig:
    """Geometry, masses, friction and time steps (SI units).

    ``mu_pusher`` is the pusher-slider friction ``μ_p`` (the model's
    :data:`anticipatory.control.pushing.PUSHING_PARAMS` uses 0.3); ``mu_table`` the slider-table friction.

    ``support``: how the slider rests on the table. ``"box"``: the box's own face — PyBullet then
    touches the table at (up to) the four corners, a pressure distribution whose limit surface has
    ``c = m_max/f_max ≈ √2 r_s`` instead of the model's uniform-pressure ``0.383 · 2 r_s``.
    ``"grid"`` (default): the box floats ``support_gap`` above the table on a
    ``support_grid × support_grid`` grid of spheres of radius ``support_radius`` at the cell centres
    of its footprint, closer to the uniform pressure the model (Appendix A.1) assumes (the contact is
    statically indeterminate: at rest 17 of the 64 spheres carry the load). Measured by
    ``python -m anticipatory.experiments.pushing.identify`` (one-step replays along a WS-DDP plan): with the model's
    c the slider turns 0.61× (box) and 0.81× (grid) as much as the model predicts; the best-fitting
    c is 0.080 m (box, 0.175 mm error per 50 ms step) and 0.060 m (grid, 0.113 mm).
    """

    r_s: float = 0.06
    r_p: float = 0.005
    height: float = 0.04
    slider_mass: float = 0.2
    pusher_height: float = 0.03
    pusher_clearance: float = 0.005
    mu_pusher: float = 0.3
    mu_table: float = 0.35
    sim_dt: float = 1.0 / 240.0
    max_force: float = 200.0
    support: str = "grid"
    support_grid: int = 8
    support_radius: float = 0.002
    support_gap: float = 0.001

    def __post_init__(self) -> None:
        for name in ("r_s", "r_p", "height", "slider_mass", "pusher_height", "sim_dt", "max_force", "mu_table"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite float, got {v!r}")
        if self.support not in ("grid", "box"):
            raise ValueError(f"support must be 'grid' or 'box', got {self.support!r}")
        if not (isinstance(self.support_grid, int) and self.support_grid >= 2):
            raise ValueError(f"support_grid must be an int >= 2, got {self.support_grid!r}")
        if not (0 < self.support_radius < self.r_s / self.support_grid and 0 < self.support_gap < self.support_radius):
            raise ValueError("need 0 < support_gap < support_radius < r_s / support_grid")
        if not (math.isfinite(self.mu_pusher) and self.mu_pusher >= 0):
            raise ValueError(f"mu_pusher must be a non-negative float, got {self.mu_pusher!r}")


class PushingScene:
    """The slider, the pusher and the table in one PyBullet client.

    Args:
        config: scene parameters.
        gui: open the PyBullet GUI instead of DIRECT mode.
    """

    def __init__(self, config: PushingSceneConfig | None = None, gui: bool = False) -> None:
        import pybullet as p

        self.p, self.cfg = p, config or PushingSceneConfig()
        self.client = p.connect(p.GUI if gui else p.DIRECT)
        self.v = np.zeros(2)  # commanded pusher velocity in the slider frame (state v)
        self._build()

    def _build(self) -> None:
        p, c, cid = self.p, self.cfg, self.client
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0, 0, -9.81, physicsClientId=cid)
        p.setTimeStep(c.sim_dt, physicsClientId=cid)
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        self.table = p.createMultiBody(0, plane, physicsClientId=cid)
        p.changeDynamics(self.table, -1, lateralFriction=1.0, physicsClientId=cid)
        half = [c.r_s, c.r_s, c.height / 2]
        if c.support == "box":
            box = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=cid)
            self.z_s = c.height / 2
        else:  # the box on a grid of small spheres (uniform pressure), ``support_gap`` above the table
            k = c.support_grid
            g = (np.arange(k) + 0.5) / k * 2 * c.r_s - c.r_s  # cell centres
            zc = -c.height / 2 - c.support_gap + c.support_radius
            pos = [[0.0, 0.0, 0.0]] + [[float(a), float(b), zc] for a in g for b in g]
            box = p.createCollisionShapeArray(
                [p.GEOM_BOX] + [p.GEOM_SPHERE] * (k * k), radii=[0.0] + [c.support_radius] * (k * k),
                halfExtents=[half] + [[0.0, 0.0, 0.0]] * (k * k), collisionFramePositions=pos, physicsClientId=cid,
            )  # fmt: skip
            self.z_s = c.height / 2 + c.support_gap
        vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=[0.9, 0.6, 0.2, 1], physicsClientId=cid)
        self.slider = p.createMultiBody(c.slider_mass, box, vis, [0, 0, self.z_s], physicsClientId=cid)
        p.changeDynamics(self.slider, -1, lateralFriction=c.mu_table, spinningFriction=0.0, rollingFriction=0.0,
                         linearDamping=0.0, angularDamping=0.0, physicsClientId=cid)  # fmt: skip
        cyl = p.createCollisionShape(p.GEOM_CYLINDER, radius=c.r_p, height=c.pusher_height, physicsClientId=cid)
        cvis = p.createVisualShape(p.GEOM_CYLINDER, radius=c.r_p, length=c.pusher_height, rgbaColor=[0.2, 0.2, 0.8, 1],
                                   physicsClientId=cid)  # fmt: skip
        self.z_p = c.pusher_clearance + c.pusher_height / 2
        self.pusher = p.createMultiBody(0.5, cyl, cvis, [-0.1, 0, self.z_p], physicsClientId=cid)
        p.changeDynamics(self.pusher, -1, lateralFriction=c.mu_pusher / c.mu_table, physicsClientId=cid)
        p.setCollisionFilterPair(self.pusher, self.table, -1, -1, 0, physicsClientId=cid)
        self.cons = p.createConstraint(self.pusher, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0],
                                       [-0.1, 0, self.z_p], physicsClientId=cid)  # fmt: skip
        p.changeConstraint(self.cons, maxForce=c.max_force, physicsClientId=cid)
        self.pivot = np.array([-0.1, 0.0])

    # ------------------------------------------------------------------ state
    def reset(self, x0: np.ndarray) -> None:
        """Place the slider at ``x0[:3]`` and the pusher at ``q_f = x0[3:5]`` (slider frame), both at
        rest; the commanded velocity starts at ``x0[5:7]``."""
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (7,) or not np.isfinite(x0).all():
            raise ValueError(f"x0 must be a finite (7,) state, got shape {x0.shape}")
        p, cid = self.p, self.client
        self._build()
        q = p.getQuaternionFromEuler([0, 0, x0[2]])
        p.resetBasePositionAndOrientation(self.slider, [x0[0], x0[1], self.z_s], q, physicsClientId=cid)
        pw = x0[:2] + _rot(x0[2]) @ x0[3:5]
        p.resetBasePositionAndOrientation(self.pusher, [pw[0], pw[1], self.z_p], [0, 0, 0, 1], physicsClientId=cid)
        self.pivot = pw.copy()
        p.changeConstraint(self.cons, [pw[0], pw[1], self.z_p], maxForce=self.cfg.max_force, physicsClientId=cid)
        self.v = x0[5:7].copy()
        for _ in range(10):  # let the slider settle on the table
            p.stepSimulation(physicsClientId=cid)

    def slider_pose(self) -> np.ndarray:
        """``[x, y, θ]`` of the slider (θ unwrapped against the last read)."""
        pos, q = self.p.getBasePositionAndOrientation(self.slider, physicsClientId=self.client)
        th = self.p.getEulerFromQuaternion(q)[2]
        prev = getattr(self, "_theta", th)
        th = prev + math.atan2(math.sin(th - prev), math.cos(th - prev))
        self._theta = th
        return np.array([pos[0], pos[1], th])

    def state(self) -> np.ndarray:
        """The model's state ``[x, y, θ, q_f, v]`` (7,) measured in the scene."""
        qs = self.slider_pose()
        pp = np.array(self.p.getBasePositionAndOrientation(self.pusher, physicsClientId=self.client)[0][:2])
        q_f = _rot(qs[2]).T @ (pp - qs[:2])
        return np.concatenate([qs, q_f, self.v])

    def step(self, u: np.ndarray, dt: float) -> None:
        """Apply the pusher acceleration ``u`` (slider frame) for ``dt`` seconds."""
        u = np.asarray(u, dtype=float)
        if u.shape != (2,) or not np.isfinite(u).all():
            raise ValueError(f"u must be a finite (2,) acceleration, got {u}")
        if not dt > 0:
            raise ValueError(f"dt must be positive, got {dt!r}")
        p, cid = self.p, self.client
        self.v = self.v + dt * u  # v̇ = u (Eq. A.3)
        th = self.slider_pose()[2]
        vw = _rot(th) @ self.v  # world velocity of the pusher
        n = max(1, int(round(dt / self.cfg.sim_dt)))
        h = dt / n
        for _ in range(n):
            self.pivot = self.pivot + h * vw
            p.changeConstraint(self.cons, [self.pivot[0], self.pivot[1], self.z_p], maxForce=self.cfg.max_force,
                               physicsClientId=cid)  # fmt: skip
            p.stepSimulation(physicsClientId=cid)

    def close(self) -> None:
        try:
            self.p.disconnect(physicsClientId=self.client)
        except Exception:  # already disconnected
            pass

    def __enter__(self) -> PushingScene:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _rot(th: float) -> np.ndarray:
    return np.array([[math.cos(th), -math.sin(th)], [math.sin(th), math.cos(th)]])
