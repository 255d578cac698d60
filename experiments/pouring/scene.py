"""PyBullet pouring scene of thesis Section 7.4.2 (Fig. 7.6): a pitcher full of spheres, a mug, a Panda.

The liquid is ``n`` rigid spheres of radius ``r`` (8 mm by default): PyBullet does not simulate
fluids, as the thesis notes. Pitcher and mug are open boxes built from five box shapes each
(pybullet_data's ``objects/mug.urdf`` is a convex hull that spheres bounce off). The pitcher is a
dynamic body driven by a stiff fixed constraint towards a commanded pose, so the spheres see a
physically moving container.

Two ways to command it, as in the thesis:

* :meth:`PouringScene.rollout_tilt` -- "we control directly the orientation of the edge of the
  pitcher" (1D and 2D studies): a tilt-angle trajectory ``theta(t)`` rotates the pitcher about its
  pouring lip (a horizontal axis through the lip, so the lip stays fixed above the mug).
* :meth:`PouringScene.rollout_pose` -- the 3D study: a 6-D end-effector trajectory (position and
  intrinsic ``YXZ`` Euler angles of the hand relative to its nominal grasp orientation, see
  :func:`ee_pose_from_tilt`); the pitcher hangs from the hand at the grasp height of the context.

When ``with_robot`` is on, a Panda from ``pybullet_data`` follows the hand pose by inverse kinematics
every control step (kinematically, joints reset to the IK solution, collisions of the arm disabled:
the arm shows the motion and exposes its joint trajectory, the physics of the liquid only sees the
pitcher). Everything is deterministic given the seed: every episode starts from
``resetSimulation`` and rebuilds the bodies in the same order. DIRECT mode unless ``gui=True``.

Speed (not in the thesis; issue 10): ``PouringConfig.fast`` (the default) keeps the physical model and
its parameters and changes how it is run: the spheres, the table and the mug are maximal-coordinate
rigid bodies (``btRigidBody`` instead of one-link ``btMultiBody``), no visual shapes in DIRECT mode,
a fresh DIRECT physics server per episode (so no episode depends on the ones before it), and an
open-loop episode stops early once its commanded pose stays constant for the rest of the
episode and no sphere can change its class any more (:meth:`PouringScene._all_decided`); the counts
are those of the full-length episode. ``PouringConfig.reference()`` / ``config.as_reference()`` is the
scene as first committed; ``benchmarks/bench_pouring.py`` compares the two on the same contexts.

Coordinates (metres, world frame): the table is the plane ``z = 0``; the mug's inner floor centre is
at ``(0, 0, wall)``; the pitcher pours towards ``+x``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

__all__ = [
    "check_traj",
    "mat_to_quat",
    "grasp_local",
    "PouringConfig",
    "PouringOutcome",
    "PouringScene",
    "ee_pose_from_tilt",
    "pitcher_pose_from_tilt",
    "pitcher_pose_from_ee",
    "interpolator",
]


# The Panda's IK rest posture per grasp (PouringConfig.robot_grasp).
REST_POSTURES = {"behind": (0.0, 0.3, 0.0, -2.0, 0.0, 2.3, 0.8), "side": (0.0, 0.0, 0.0, -2.0, 0.0, 2.0, 0.8)}


@dataclass(frozen=True)
class PouringConfig:
    """Geometry and simulation settings of the pouring scene.

    ``n_full`` spheres fill the pitcher (context "pitcher fill" 1.0); ``mug_full`` spheres make the
    mug "full" (the thesis's 50 balls, Section 7.4.2). The episode is ``settle`` seconds of resting,
    ``duration`` seconds following the trajectory, ``tail`` seconds for the last spheres to land.
    """

    n_full: int = 100
    mug_full: int = 50
    radius: float = 0.008
    sphere_mass: float = 0.002
    sphere_friction: float = 0.1
    rolling_friction: float = 0.0001
    sphere_damping: float = 0.8  # linear/angular damping, a crude stand-in for viscosity
    pitcher_half: float = 0.045  # inner half width (x and y)
    pitcher_height: float = 0.11  # inner height
    mug_half: float = 0.042
    mug_height: float = 0.035
    wall: float = 0.004
    lip_clearance: float = 0.012  # upright pitcher bottom above the mug rim
    lip_x: float = -0.06  # lip x position (above the mug's -x half)
    handle_offset: float = 0.02  # handle bar behind the back wall
    dt: float = 1.0 / 240.0
    settle: float = 0.4
    duration: float = 4.0
    tail: float = 0.75
    control_hz: float = 60.0
    solver_iterations: int = 20
    max_force: float = 400.0
    with_robot: bool = True
    # Speed settings (not in the thesis; see "Speed" in the module docstring). ``fast=False`` is the
    # scene as first committed (PouringConfig.reference()); the databases' meta['scene'] predates
    # these fields, so loading a database gets the defaults, i.e. the fast scene with its geometry.
    fast: bool = True
    fast_solver_iterations: int = 20
    fast_dt: float | None = None  # physics step of the fast scene (None: ``dt``)
    maximal_coordinates: bool = True
    early_stop: bool = True
    freeze_settled: bool = False
    rest_speed: float = 0.005  # m/s: a sphere slower than this is at rest
    # A perturbation, not a setting: every sphere's initial position is shifted by this along the
    # pitcher's x axis (m). 0 in every study; bench_pouring uses 1e-6 to measure how far the
    # scene's own outcome moves under a 1 µm change of the initial state (its noise floor).
    packing_shift: float = 0.0
    # Where the Panda stands relative to its nominal base (x, y in m). 0 everywhere except the
    # learning-through-controller pouring variant, whose new requirement is a moved robot.
    robot_base_offset: tuple[float, float] = (0.0, 0.0)
    # How the hand holds the handle: "behind" (the thesis-scene default: approach along the pitcher's
    # +x, so a tilt is a pitch of the hand about its finger axis) or "side" (approach along the tilt
    # axis y, so a tilt is a roll of the wrist). With the robot at ``robot_base`` the "behind" grasp
    # of the database's tilts needs joints 5 and 6 beyond their limits (measured: by up to 0.2 and
    # 0.95 rad) and joint speeds up to 11 rad/s -- fine for the kinematic mode (joints reset every
    # step), not for a torque-controlled arm; "side" stays inside every limit
    # (anticipatory.experiments.pouring.robot).
    robot_grasp: str = "behind"

    def __post_init__(self) -> None:
        for name in ("radius", "dt", "duration", "pitcher_half", "pitcher_height", "mug_half", "mug_height"):
            if not getattr(self, name) > 0:
                raise ValueError(f"PouringConfig.{name} must be > 0, got {getattr(self, name)!r}")
        if self.n_full < 1 or self.mug_full < 1:
            raise ValueError("PouringConfig.n_full and mug_full must be >= 1")
        if 2 * self.radius >= self.pitcher_half:
            raise ValueError("PouringConfig.radius too large for the pitcher")
        if self.robot_grasp not in ("behind", "side"):
            raise ValueError(f"PouringConfig.robot_grasp must be 'behind' or 'side', got {self.robot_grasp!r}")

    @classmethod
    def reference(cls, **changes) -> PouringConfig:
        """Today's (first committed) scene: no speed settings, ``changes`` applied on top."""
        return cls(**{**changes, "fast": False})

    def as_reference(self) -> PouringConfig:
        """This geometry with the reference (``fast=False``) simulation."""
        return replace(self, fast=False)

    @property
    def step_dt(self) -> float:
        """The physics time step in use (s): ``fast_dt`` in the fast scene when set, else ``dt``."""
        return self.fast_dt if (self.fast and self.fast_dt is not None) else self.dt

    @property
    def control_every(self) -> int:
        """Physics steps per control step (the control rate ``control_hz`` at ``step_dt``)."""
        return max(1, int(round(1.0 / (self.control_hz * self.step_dt))))

    @property
    def lip_height(self) -> float:
        """World z of the pitcher lip (the tilt axis) when upright."""
        return self.mug_height + self.wall + self.lip_clearance + self.wall + self.pitcher_height

    @property
    def robot_base(self) -> np.ndarray:
        """World position of the Panda's base, (3,), plus ``robot_base_offset``: 0.52 m behind the
        pitcher's handle ("behind" grasp) or 0.5 m beside it (-y) and one pitcher half-width behind it
        ("side")."""
        if self.robot_grasp == "side":
            x, y = self.lip_x - 3 * self.pitcher_half - self.wall - self.handle_offset, -0.5
        else:
            x, y = self.lip_x - 2 * self.pitcher_half - self.handle_offset - 0.52, 0.0
        return np.array([x + self.robot_base_offset[0], y + self.robot_base_offset[1], 0.0])

    @property
    def grasp_rotation(self) -> np.ndarray:
        """The hand's orientation in the pitcher frame, (3, 3) (see ``robot_grasp``)."""
        return _R_GRASP if self.robot_grasp == "behind" else _R_SIDE

    @property
    def lip_position(self) -> np.ndarray:
        """World position of the pouring lip, (3,)."""
        return np.array([self.lip_x, 0.0, self.lip_height])


@dataclass(frozen=True)
class PouringOutcome:
    """Result of one episode.

    ``in_mug`` spheres end inside the mug, ``in_pitcher`` are still in the pitcher, ``spilled`` are
    elsewhere (on the table). ``poured_curve`` (T_sim,) counts spheres that left the pitcher, per physics step
    of the trajectory phase (refreshed at the control rate in closed loop, else only at the end).
    ``joint_trajectory`` (T, 7) is the Panda's IK solution at
    the control samples when the robot is on, else ``None``. ``sim_steps`` counts the physics steps
    run (an early stop of the fast scene runs fewer than ``(settle + duration + tail) / dt``).
    """

    n_spheres: int
    in_mug: int
    in_pitcher: int
    spilled: int
    poured_curve: np.ndarray = field(repr=False)
    joint_trajectory: np.ndarray | None = field(default=None, repr=False)
    sim_steps: int = 0  # physics steps simulated (settle + trajectory + tail, less what an early stop saved)
    tracking: dict | None = field(default=None, repr=False)  # a driven episode's controller statistics


def _ry(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def mat_to_quat(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(R).as_quat()  # (x, y, z, w), PyBullet's convention


def _quat_to_mat(q) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.asarray(q, dtype=float)).as_matrix()


def pitcher_pose_from_tilt(theta: float, config: PouringConfig) -> tuple[np.ndarray, np.ndarray]:
    """Pitcher base pose (inner floor centre) for a tilt ``theta`` (rad) about the lip axis.

    The lip is the top of the pitcher's ``+x`` inner wall, local ``(a, 0, H)``; the rotation is
    ``R_y(theta)`` about the world line through the lip parallel to ``y`` (positive ``theta`` lifts
    the back wall, so the opening turns towards ``+x`` and the mug). Returns ``(position (3,),
    rotation matrix (3, 3))``.
    """
    R = _ry(theta)
    lip_local = np.array([config.pitcher_half, 0.0, config.pitcher_height])
    return config.lip_position - R @ lip_local, R


# The hand's nominal orientation in the pitcher frame: approach (hand z) along the pitcher's +x,
# fingers (hand y) along the pitcher's y, so hand x = -z_pitcher; R_y(pi/2).
_R_GRASP = _ry(math.pi / 2)
# The side grasp: approach (hand z) along the pitcher's +y, fingers (hand y) along its -x, hand x
# down (of the two hand roll choices, the one whose IK keeps every joint >= 0.2 rad inside its
# limits over the database's tilts, measured).
_R_SIDE = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])


def grasp_local(grasp: float, config: PouringConfig) -> np.ndarray:
    """Handle point held by the hand, pitcher frame; ``grasp`` in [0, 1] from base to top."""
    if not 0.0 <= grasp <= 1.0:
        raise ValueError(f"grasp must lie in [0, 1] (base to top of the pitcher), got {grasp}")
    x = -config.pitcher_half - config.wall - config.handle_offset
    return np.array([x, 0.0, 0.1 * config.pitcher_height + 0.8 * grasp * config.pitcher_height])


def ee_pose_from_tilt(theta: np.ndarray, grasp: float, config: PouringConfig) -> np.ndarray:
    """6-D hand trajectory that realises the tilt trajectory ``theta`` (T,) at grasp height ``grasp``.

    Columns: hand position (x, y, z) and the intrinsic ``YXZ`` Euler angles of the hand orientation
    relative to its nominal (upright-pitcher) orientation, ``R_hand = R_rel R_hand0``. ``YXZ`` keeps
    the tilt (about y) as the unconstrained first angle, so tilts beyond 90 degrees are continuous.
    Returns (T, 6).
    """
    from scipy.spatial.transform import Rotation

    theta = np.asarray(theta, dtype=float).reshape(-1)
    g = grasp_local(grasp, config)
    out = np.empty((theta.shape[0], 6))
    for t, th in enumerate(theta):
        p, R = pitcher_pose_from_tilt(float(th), config)
        out[t, :3] = p + R @ g
        R_rel = R  # R_hand = R_pitcher R_grasp and R_hand0 = R_grasp, so R_rel = R_pitcher
        out[t, 3:] = Rotation.from_matrix(R_rel).as_euler("YXZ")
    return out


def pitcher_pose_from_ee(pose6: np.ndarray, grasp: float, config: PouringConfig) -> tuple[np.ndarray, np.ndarray]:
    """Pitcher base pose held by a hand at ``pose6`` (6,) (see :func:`ee_pose_from_tilt`)."""
    from scipy.spatial.transform import Rotation

    pose6 = np.asarray(pose6, dtype=float)
    R = Rotation.from_euler("YXZ", pose6[3:]).as_matrix()  # R_pitcher = R_rel
    g = grasp_local(grasp, config)
    return pose6[:3] - R @ g, R


class PouringScene:
    """The pouring world. One instance owns one PyBullet client (DIRECT unless ``gui``).

    Use :meth:`rollout_tilt` or :meth:`rollout_pose` for whole episodes; each rebuilds the world, so
    episodes are independent and deterministic given ``seed``. Call :meth:`close` (or use ``with``).
    """

    def __init__(self, config: PouringConfig | None = None, *, gui: bool = False) -> None:
        import pybullet as p

        self.config = config if config is not None else PouringConfig()
        self._p = p
        self._cid = p.connect(p.GUI if gui else p.DIRECT)
        if self._cid < 0:
            raise RuntimeError("could not connect to PyBullet")
        self.gui = gui
        self._spheres: list[int] = []
        self._pitcher = -1
        self._constraint = -1
        self._robot = -1
        self._visuals = True
        self._frozen = np.zeros(0, dtype=bool)

    # ----------------------------------------------------------------- lifecycle
    def close(self) -> None:
        """Disconnect the PyBullet client (idempotent)."""
        if self._cid >= 0:
            try:
                self._p.disconnect(physicsClientId=self._cid)
            finally:
                self._cid = -1

    def __enter__(self) -> PouringScene:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:
            pass

    # ----------------------------------------------------------------- building
    def _box_container(self, half: float, height: float, mass: float, base_pos, handle: bool,
                       maximal: bool = False) -> int:
        """Open-top box: floor + 4 walls (+ an optional handle bar), frame at the inner floor centre."""
        p, c, w = self._p, self._cid, self.config.wall
        halves, offsets = [], []
        halves.append([half + w, half + w, w / 2])
        offsets.append([0.0, 0.0, -w / 2])  # floor
        for sx in (-1, 1):
            halves.append([w / 2, half + w, height / 2])
            offsets.append([sx * (half + w / 2), 0.0, height / 2])
        for sy in (-1, 1):
            halves.append([half, w / 2, height / 2])
            offsets.append([0.0, sy * (half + w / 2), height / 2])
        if handle:
            hx = -half - w - self.config.handle_offset
            halves.append([0.006, 0.012, 0.45 * height])
            offsets.append([hx, 0.0, 0.5 * height])
            halves.append([(self.config.handle_offset) / 2, 0.012, 0.01])
            offsets.append([-half - w - self.config.handle_offset / 2, 0.0, 0.8 * height])
        n = len(halves)
        col = p.createCollisionShapeArray(
            [p.GEOM_BOX] * n, halfExtents=halves, collisionFramePositions=offsets, physicsClientId=c
        )
        vis = -1
        if self._visuals:
            vis = p.createVisualShapeArray(
                [p.GEOM_BOX] * n,
                halfExtents=halves,
                visualFramePositions=offsets,
                rgbaColors=[[0.8, 0.8, 0.9, 0.6]] * n,
                physicsClientId=c,
            )
        body = p.createMultiBody(
            baseMass=mass,
            baseCollisionShapeIndex=col,
            baseVisualShapeIndex=vis,
            basePosition=list(base_pos),
            useMaximalCoordinates=maximal,
            physicsClientId=c,
        )
        p.changeDynamics(body, -1, lateralFriction=0.4, restitution=0.0, physicsClientId=c)
        return body

    def _build(self, n_spheres: int, pitcher_pos: np.ndarray, pitcher_R: np.ndarray, seed: int) -> None:
        p, cfg = self._p, self.config
        fast = cfg.fast
        maximal = fast and cfg.maximal_coordinates
        # The reference scene builds visual shapes even in DIRECT mode; they do not touch the physics.
        self._visuals = self.gui or not fast
        if fast and not self.gui:
            # A fresh physics server per episode: with rigid-body spheres, resetSimulation leaves state
            # behind that changes later episodes (measured: one sphere more or less in the mug after
            # other episodes on the same client), and episodes must not depend on their order.
            p.disconnect(physicsClientId=self._cid)
            self._cid = p.connect(p.DIRECT)
            if self._cid < 0:
                raise RuntimeError("could not connect to PyBullet")
        c = self._cid
        p.resetSimulation(physicsClientId=c)
        p.setGravity(0, 0, -9.81, physicsClientId=c)
        p.setPhysicsEngineParameter(
            fixedTimeStep=cfg.step_dt,
            numSolverIterations=cfg.fast_solver_iterations if fast else cfg.solver_iterations,
            deterministicOverlappingPairs=1,
            physicsClientId=c,
        )
        plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
        ground = p.createMultiBody(0, plane, useMaximalCoordinates=maximal, physicsClientId=c)
        p.changeDynamics(ground, -1, lateralFriction=0.6, restitution=0.0, physicsClientId=c)
        self._box_container(cfg.mug_half, cfg.mug_height, 0.0, [0.0, 0.0, cfg.wall], handle=False, maximal=maximal)
        q = mat_to_quat(pitcher_R)
        self._pitcher = self._box_container(cfg.pitcher_half, cfg.pitcher_height, 0.5, pitcher_pos, handle=True)
        p.resetBasePositionAndOrientation(self._pitcher, list(pitcher_pos), list(q), physicsClientId=c)
        self._constraint = p.createConstraint(
            self._pitcher, -1, -1, -1, p.JOINT_FIXED, [0, 0, 0], [0, 0, 0], list(pitcher_pos), physicsClientId=c
        )
        p.changeConstraint(
            self._constraint, list(pitcher_pos), jointChildFrameOrientation=list(q), maxForce=cfg.max_force,
            physicsClientId=c,
        )
        # Spheres at random non-overlapping positions in the upright pitcher (random sequential
        # placement, seeded), dropped during the settle phase: a lattice start would form a jammed
        # crystal (only ~5 diameters across) that does not flow over the lip like a liquid.
        rng = np.random.default_rng(seed)
        r = cfg.radius
        sphere_col = p.createCollisionShape(p.GEOM_SPHERE, radius=r, physicsClientId=c)
        sphere_vis = -1
        if self._visuals:
            sphere_vis = p.createVisualShape(
                p.GEOM_SPHERE, radius=r, rgbaColor=[0.2, 0.4, 1.0, 1], physicsClientId=c
            )
        self._spheres = []
        shift = np.array([cfg.packing_shift, 0.0, 0.0])
        for local in _random_packing(n_spheres, cfg, rng):
            pos = pitcher_pos + pitcher_R @ (local + shift)
            b = p.createMultiBody(
                cfg.sphere_mass, sphere_col, sphere_vis, basePosition=list(pos), useMaximalCoordinates=maximal,
                physicsClientId=c,
            )
            p.changeDynamics(
                b, -1, lateralFriction=cfg.sphere_friction, restitution=0.0, rollingFriction=cfg.rolling_friction,
                linearDamping=cfg.sphere_damping, angularDamping=cfg.sphere_damping,
                activationState=p.ACTIVATION_STATE_DISABLE_SLEEPING, physicsClientId=c,
            )
            self._spheres.append(b)
        self._robot = -1
        if cfg.with_robot:
            import pybullet_data

            self._robot = p.loadURDF(
                pybullet_data.getDataPath() + "/franka_panda/panda.urdf", list(cfg.robot_base), useFixedBase=True,
                physicsClientId=c,
            )
            for j in range(-1, p.getNumJoints(self._robot, physicsClientId=c)):
                p.setCollisionFilterGroupMask(self._robot, j, 0, 0, physicsClientId=c)
            self._rest = list(REST_POSTURES[cfg.robot_grasp])
            for j, qj in enumerate(self._rest):
                p.resetJointState(self._robot, j, qj, physicsClientId=c)

    # ----------------------------------------------------------------- queries
    def sphere_positions(self) -> np.ndarray:
        """World positions of the spheres, (n, 3)."""
        p, c = self._p, self._cid
        return np.array([p.getBasePositionAndOrientation(b, physicsClientId=c)[0] for b in self._spheres]).reshape(
            -1, 3
        )

    def _pitcher_pose(self) -> tuple[np.ndarray, np.ndarray]:
        pos, q = self._p.getBasePositionAndOrientation(self._pitcher, physicsClientId=self._cid)
        return np.asarray(pos), _quat_to_mat(q)

    def count(self, positions: np.ndarray | None = None) -> tuple[int, int, int]:
        """``(in_mug, in_pitcher, elsewhere)`` for the current (or given, (n, 3)) sphere centres.

        In the mug: centre within the mug's inner footprint and below its rim plus one radius. In the
        pitcher: centre within the pitcher's inner volume (its own frame) grown by one radius.
        """
        cfg = self.config
        x = self.sphere_positions() if positions is None else np.asarray(positions, dtype=float)
        in_mug = (
            (np.abs(x[:, 0]) < cfg.mug_half)
            & (np.abs(x[:, 1]) < cfg.mug_half)
            & (x[:, 2] > cfg.wall)
            & (x[:, 2] < cfg.wall + cfg.mug_height + cfg.radius)
        )
        pos, R = self._pitcher_pose()
        loc = (x - pos) @ R  # (n, 3) pitcher-frame coordinates: R^T (x - pos) row-wise
        h = cfg.pitcher_half + cfg.radius
        in_pitcher = (
            (np.abs(loc[:, 0]) < h)
            & (np.abs(loc[:, 1]) < h)
            & (loc[:, 2] > -cfg.radius)
            & (loc[:, 2] < cfg.pitcher_height + cfg.radius)
        )
        in_pitcher &= ~in_mug
        n_mug, n_pit = int(in_mug.sum()), int(in_pitcher.sum())
        return n_mug, n_pit, int(x.shape[0] - n_mug - n_pit)

    # ----------------------------------------------------------------- stepping
    def _command(self, pos: np.ndarray, R: np.ndarray, hand: np.ndarray | None) -> np.ndarray | None:
        p, c = self._p, self._cid
        p.changeConstraint(
            self._constraint, list(pos), jointChildFrameOrientation=list(mat_to_quat(R)),
            maxForce=self.config.max_force, physicsClientId=c,
        )
        if self._robot < 0 or hand is None:
            return None
        hand_pos, hand_R = hand[:3], hand[3:].reshape(3, 3)
        q = p.calculateInverseKinematics(
            self._robot, 11, list(hand_pos), list(mat_to_quat(hand_R)), restPoses=self._rest + [0.04, 0.04],
            maxNumIterations=30, physicsClientId=c,
        )
        for j in range(7):
            p.resetJointState(self._robot, j, q[j], physicsClientId=c)
        return np.asarray(q[:7])

    def _episode(
        self, n_spheres: int, seed: int, pose_at, grasp: float, controller=None, t_const: float | None = None,
        drive=None,
    ) -> PouringOutcome:
        """Run an episode; ``pose_at(t_s) -> (pos, R)`` gives the pitcher pose at time ``t_s``.

        ``controller`` (optional) is called as ``controller(t_s, scene)`` once per control step
        before the pose is read, so a closed-loop demonstrator can observe the scene. ``t_const``
        (open loop): the time from which ``pose_at`` is constant; with ``config.early_stop`` (fast
        scene) the episode ends at the first control step from then on at which every sphere's
        class is decided (:meth:`_all_decided`), and the counts are taken there. A closed-loop
        episode can only stop early in the tail.

        ``drive`` (optional, see :meth:`rollout_driven`): the pitcher hangs from a torque-controlled
        robot instead of the commanded constraint; ``drive.attach(scene)`` runs after the bodies are
        built, ``drive.before_step(t_s)`` before every physics step (settle phase: ``t_s < 0``) and
        ``drive.joints()`` at the control steps; ``pose_at`` is then only the reference the early stop
        compares with.
        """
        cfg = self.config
        if not (isinstance(n_spheres, (int, np.integer)) and n_spheres >= 0):
            raise ValueError(f"n_spheres must be a non-negative int, got {n_spheres!r}")
        pos0, R0 = pose_at(0.0)
        self._build(int(n_spheres), pos0, R0, seed)
        p, c = self._p, self._cid
        g_local = grasp_local(grasp, cfg)
        early = cfg.fast and cfg.early_stop
        freeze = cfg.fast and cfg.freeze_settled and cfg.maximal_coordinates
        self._frozen = np.zeros(len(self._spheres), dtype=bool)
        self._slow = np.zeros(len(self._spheres), dtype=bool)

        def hand_of(pos, R):
            return np.concatenate([pos + R @ g_local, (R @ cfg.grasp_rotation).reshape(-1)])

        dt = cfg.step_dt
        if drive is not None:
            drive.attach(self)

        def step(t_s: float) -> None:
            if drive is not None:
                drive.before_step(t_s)
            p.stepSimulation(physicsClientId=c)

        n_settle = int(round(cfg.settle / dt))
        for i in range(n_settle):
            step((i - n_settle) * dt)
        n_steps = int(round(cfg.duration / dt))
        n_tail = int(round(cfg.tail / dt))
        every = cfg.control_every
        poured = np.zeros(n_steps, dtype=np.int64)
        joints = []
        t_stop = cfg.duration if (controller is not None or t_const is None) else float(t_const)
        decided_run = 0  # consecutive control steps at which every sphere was decided
        stopped = False
        k = 0
        for k in range(n_steps):
            t_s = k * dt
            if k % every == 0:
                if controller is not None:
                    controller(t_s, self)
                pos, R = pose_at(t_s)
                qj = self._command(pos, R, hand_of(pos, R)) if drive is None else drive.joints()
                if qj is not None:
                    joints.append(qj)
                if freeze:
                    self._freeze_settled()
                if early and t_s >= t_stop + 1e-12:
                    decided_run = decided_run + 1 if self._all_decided(pos, R) else 0
                    if decided_run >= 2:
                        stopped = True
                        break
            step(t_s)
            if (controller is not None and k % every == 0) or k == n_steps - 1:
                poured[k] = n_spheres - self.count()[1]
            elif k > 0:
                poured[k] = poured[k - 1]
        steps = n_settle + (k if stopped else n_steps)
        if stopped:
            # The pose is constant from here on and every sphere's class is final.
            poured[k:] = n_spheres - self.count()[1]
        else:
            pos, R = pose_at(cfg.duration)
            for j in range(n_tail):
                if j % every == 0:
                    if freeze:
                        self._freeze_settled()
                    if early:
                        decided_run = decided_run + 1 if self._all_decided(pos, R) else 0
                        if decided_run >= 2:
                            break
                step(cfg.duration + j * dt)
                steps += 1
        in_mug, in_pit, other = self.count()
        return PouringOutcome(
            n_spheres=int(n_spheres), in_mug=in_mug, in_pitcher=in_pit, spilled=other, poured_curve=poured,
            joint_trajectory=np.asarray(joints) if joints else None, sim_steps=steps,
        )

    def _sphere_states(self) -> tuple[np.ndarray, np.ndarray]:
        """Positions (n, 3) and linear speeds (n,) of the spheres (frozen ones at speed 0)."""
        p, c = self._p, self._cid
        pos = self.sphere_positions()
        speed = np.zeros(len(self._spheres))
        for i, b in enumerate(self._spheres):
            if not self._frozen[i]:
                speed[i] = math.sqrt(sum(v * v for v in p.getBaseVelocity(b, physicsClientId=c)[0]))
        return pos, speed

    def _all_decided(self, pos_cmd: np.ndarray, R_cmd: np.ndarray) -> bool:
        """Whether no sphere can change its class (mug / pitcher / elsewhere) any more.

        Called only while the commanded pitcher pose stays constant for the rest of the episode.
        A sphere is decided when it is at rest (speed < ``rest_speed``), or inside the mug with its
        centre below the rim less one radius (the mug walls keep it there), or on the table outside the
        mug, or, the pitcher being upright and at its commanded pose, inside the pitcher below its rim
        less one radius. In flight (between pitcher and mug) it is undecided.
        """
        cfg = self.config
        r = cfg.radius
        p, c = self._p, self._cid
        lin, ang = p.getBaseVelocity(self._pitcher, physicsClientId=c)
        if max(abs(v) for v in lin) > cfg.rest_speed or max(abs(w) for w in ang) > 0.1:
            return False  # the pitcher is still swinging towards its commanded pose
        x, speed = self._sphere_states()
        decided = speed < cfg.rest_speed
        inner = (np.abs(x[:, 0]) < cfg.mug_half) & (np.abs(x[:, 1]) < cfg.mug_half)
        decided |= inner & (x[:, 2] > cfg.wall) & (x[:, 2] < cfg.wall + cfg.mug_height - r)
        outer = (np.abs(x[:, 0]) > cfg.mug_half + cfg.wall + r) | (np.abs(x[:, 1]) > cfg.mug_half + cfg.wall + r)
        decided |= outer & (x[:, 2] < 1.5 * r)
        if R_cmd[2, 2] > 0.95:  # upright within ~18 degrees
            ppos, pR = self._pitcher_pose()
            loc = (x - ppos) @ pR
            h = cfg.pitcher_half
            decided |= (
                (np.abs(loc[:, 0]) < h) & (np.abs(loc[:, 1]) < h) & (loc[:, 2] < cfg.pitcher_height - r)
            )
        return bool(np.all(decided))

    def _freeze_settled(self) -> None:
        """Make spheres at rest inside the mug or on the table static (mass 0); they stay obstacles."""
        cfg = self.config
        p, c = self._p, self._cid
        x, speed = self._sphere_states()
        r = cfg.radius
        inner = (np.abs(x[:, 0]) < cfg.mug_half) & (np.abs(x[:, 1]) < cfg.mug_half)
        in_mug = inner & (x[:, 2] > cfg.wall) & (x[:, 2] < cfg.wall + cfg.mug_height - r)
        outer = (np.abs(x[:, 0]) > cfg.mug_half + cfg.wall + r) | (np.abs(x[:, 1]) > cfg.mug_half + cfg.wall + r)
        on_table = outer & (x[:, 2] < 1.5 * r)
        slow = (in_mug | on_table) & (speed < 0.25 * cfg.rest_speed) & ~self._frozen
        new = slow & self._slow  # slow at two control steps in a row: at rest, not at a bounce's apex
        self._slow = slow
        for i in np.flatnonzero(new):
            p.changeDynamics(self._spheres[i], -1, mass=0.0, physicsClientId=c)
            p.resetBaseVelocity(self._spheres[i], [0, 0, 0], [0, 0, 0], physicsClientId=c)
        self._frozen |= new

    def _constant_from(self, traj: np.ndarray) -> float:
        """Time (s) from which the linear interpolation of ``traj`` (T, D) over ``duration`` is constant."""
        T = traj.shape[0]
        moving = np.flatnonzero(np.any(traj != traj[-1], axis=1))
        last = int(moving[-1]) + 1 if moving.size else 0
        return self.config.duration * last / (T - 1)

    def _interp(self, traj: np.ndarray):
        """Linear interpolation of a (T, D) trajectory over ``[0, duration]``."""
        return interpolator(traj, self.config.duration)

    def rollout_tilt(self, theta: np.ndarray, n_spheres: int, *, seed: int = 0) -> PouringOutcome:
        """Pour with the tilt trajectory ``theta`` (T,) in radians, spread evenly over ``duration``."""
        theta = check_traj(theta, "theta", 1)
        at = self._interp(theta)
        return self._episode(
            n_spheres, seed, lambda t: pitcher_pose_from_tilt(float(at(t)[0]), self.config), 0.5,
            t_const=self._constant_from(theta),
        )

    def rollout_pose(self, ee: np.ndarray, n_spheres: int, grasp: float, *, seed: int = 0) -> PouringOutcome:
        """Pour with the 6-D hand trajectory ``ee`` (T, 6) (see :func:`ee_pose_from_tilt`)."""
        ee = check_traj(ee, "ee", 6)
        at = self._interp(ee)
        return self._episode(
            n_spheres, seed, lambda t: pitcher_pose_from_ee(at(t), grasp, self.config), grasp,
            t_const=self._constant_from(ee),
        )

    def rollout_controller(
        self, controller, n_spheres: int, *, grasp: float = 0.5, seed: int = 0
    ) -> tuple[PouringOutcome, np.ndarray]:
        """Closed-loop episode: ``controller(t_s, scene) -> theta`` is called at the control rate.

        Returns the outcome and the tilt commanded at the control steps, (n_control,).
        """
        state = {"theta": 0.0}
        thetas: list[float] = []

        def ctrl(t_s, scene):
            state["theta"] = float(controller(t_s, scene))
            thetas.append(state["theta"])

        out = self._episode(
            n_spheres, seed, lambda t: pitcher_pose_from_tilt(state["theta"], self.config), grasp, controller=ctrl
        )
        return out, np.asarray(thetas)

    def rollout_driven(self, drive, n_spheres: int, grasp: float, *, seed: int = 0) -> PouringOutcome:
        """Pour with the pitcher held by a robot that a controller drives (issue 15; not in the thesis).

        ``drive`` (e.g. :class:`anticipatory.experiments.pouring.robot.TrackedPanda`) provides
        ``pose_at(t_s) -> (pos, R)`` (the pitcher pose its reference implies), ``t_const`` (the time
        from which the reference is constant), ``attach(scene)``, ``before_step(t_s)`` and
        ``joints()``; the outcome's ``joint_trajectory`` is the measured joints at the control steps and
        its ``tracking`` the drive's ``summary()`` when it has one.
        """
        out = self._episode(n_spheres, seed, drive.pose_at, grasp, t_const=drive.t_const, drive=drive)
        return replace(out, tracking=drive.summary()) if hasattr(drive, "summary") else out

    def with_config(self, **changes) -> PouringScene:
        """A new scene (new client) with some config fields changed."""
        return PouringScene(replace(self.config, **changes), gui=self.gui)


def interpolator(traj: np.ndarray, duration: float):
    """``at(t_s) -> (D,)``: the linear interpolation of a (T, D) trajectory spread over ``[0, duration]``."""
    times = np.linspace(0.0, duration, traj.shape[0])

    def at(t_s: float) -> np.ndarray:
        return np.array([np.interp(t_s, times, traj[:, d]) for d in range(traj.shape[1])])

    return at


def _random_packing(n: int, cfg: PouringConfig, rng: np.random.Generator) -> np.ndarray:
    """``n`` non-overlapping sphere centres inside the pitcher (its frame), lowest first, (n, 3).

    Random sequential placement in a column of the pitcher's cross-section at a loose packing
    fraction (0.3), so the column may rise above the rim; the spheres settle under gravity.
    """
    r, a = cfg.radius, cfg.pitcher_half
    lo, hi = -a + r + 0.0005, a - r - 0.0005
    height = max(n * (4.0 / 3.0) * math.pi * r**3 / 0.3 / (hi - lo) ** 2, 2 * r)
    pts = np.empty((n, 3))
    m = 0  # spheres placed so far (pts[:m])
    min_d2 = (2 * r + 0.0005) ** 2
    z_cap = r + 0.0005 + height
    tries = 0
    while m < n:
        cand = np.array([rng.uniform(lo, hi), rng.uniform(lo, hi), rng.uniform(r + 0.0005, z_cap)])
        if m == 0 or np.min(np.sum((pts[:m] - cand) ** 2, axis=1)) > min_d2:
            pts[m] = cand
            m += 1
        tries += 1
        if tries > 200 * n:  # grow the column rather than loop forever
            z_cap += 2 * r
            tries = 0
    return pts[np.argsort(pts[:, 2])]


def check_traj(x, name: str, dim: int) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if dim == 1 and x.ndim == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[1] != dim or x.shape[0] < 2:
        raise ValueError(f"{name} must have shape (T, {dim}) with T >= 2, got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} must be finite")
    return x
