"""Pouring tasks for :mod:`anticipatory.lfd.context_active` (thesis Section 7.4.2) and a synthetic stand-in.

* :class:`PouringTask` -- the PyBullet pouring scene. ``dims=1``: context = pitcher fill, the goal is
  a full mug (50 spheres); ``dims=2``: + desired mug fill; both with the tilt angle as trajectory,
  demonstrations from a database (:mod:`anticipatory.experiments.pouring.make_database`) or generated online.
  ``dims=3``: + grasp height on the pitcher, 6-D hand trajectory, demonstrations generated online
  (as in the thesis). Task cost: |spheres in the mug − desired spheres|.
* :class:`SyntheticTiltTask` -- no physics: the "demonstrations" are a closed-form tilt profile of
  the context plus seeded noise, the cost is the mean absolute error to that profile in degrees.
  For tests, the CLI tutorial and quick runs.

Every method is deterministic: a demonstration or an execution for context ``s`` uses a seed derived
from ``(seed, s)``, whatever order the contexts are asked in.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from anticipatory.experiments.pouring.database import DEFAULT_DATABASES, context_seed, load_database
from anticipatory.lfd.context_active import ContextSpace

__all__ = ["PouringTask", "PouringDatabaseTask", "SyntheticTiltTask", "context_seed", "DEFAULT_DATABASES"]

_LO = 0.05


def _grid(dims: int, n: int, lo=_LO, hi=1.0) -> np.ndarray:
    return ContextSpace(np.array([[lo, hi]] * dims)).grid(n)


class SyntheticTiltTask:
    """Closed-form pouring-like task (no physics), any context dimension.

    Ground truth tilt for context ``s`` in ``[0.05, 1]^dims`` at phase ``z`` in ``[0, 1]``:
    ``θ(z) = A(s) sin(π z)^(1 + s_1)`` with amplitude ``A = 2.2 − 0.8 s_0 (+ 0.6 s_1 − 0.3)`` -- a fuller
    pitcher needs less tilt, a fuller mug more (Fig. 7.7's trends). Demonstrations add a seeded
    smooth perturbation of amplitude ``noise``. ``n_candidates`` per dimension gives a finite
    candidate set (a "database"); 0 gives a continuous space. ``delay`` makes each demonstration
    take that many seconds (a slow teacher, to test interrupted runs).
    """

    def __init__(self, dims: int = 1, T: int = 30, noise: float = 0.02, seed: int = 0, n_candidates: int = 20,
                 n_test: int = 5, delay: float = 0.0) -> None:
        if dims not in (1, 2, 3):
            raise ValueError(f"dims must be 1, 2 or 3, got {dims!r}")
        self.dims, self.T, self.noise, self.seed, self.n_test = int(dims), int(T), float(noise), int(seed), int(n_test)
        self.delay = float(delay)  # seconds a demonstration takes (a slow teacher, for interruption tests)
        cand = _grid(dims, n_candidates) if n_candidates else None
        names = ("pitcher_fill", "mug_fill", "grasp")[:dims]
        self.context_space = ContextSpace(np.array([[_LO, 1.0]] * dims), cand, names)
        self.trajectory_shape = (self.T, 1)

    def ground_truth(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64).reshape(-1)
        z = np.linspace(0.0, 1.0, self.T)
        amp = 2.2 - 0.8 * s[0] + (0.6 * s[1] - 0.3 if self.dims > 1 else 0.0)
        expo = 1.0 + (s[1] if self.dims > 1 else 0.5)
        base = amp * np.sin(np.pi * z) ** expo
        if self.dims > 2:
            base = base + 0.2 * (s[2] - 0.5) * np.sin(2 * np.pi * z)
        return base[:, None]

    def demonstrate(self, s: np.ndarray) -> np.ndarray:
        if self.delay > 0:
            import time

            time.sleep(self.delay)
        rng = np.random.default_rng(context_seed(self.seed, s))
        z = np.linspace(0.0, 1.0, self.T)
        a, ph = rng.normal(0.0, self.noise, 2)
        return self.ground_truth(s) + (a * np.sin(np.pi * z) + ph * np.sin(3 * np.pi * z))[:, None]

    def execute(self, trajectory: np.ndarray, s: np.ndarray) -> np.ndarray:
        return np.asarray(trajectory, dtype=np.float64)

    def cost(self, s: np.ndarray, outcome: Any) -> float:
        return float(np.degrees(np.mean(np.abs(np.asarray(outcome) - self.ground_truth(s)))))

    def test_contexts(self) -> np.ndarray:
        return _grid(self.dims, self.n_test)

    def entropy_contexts(self) -> np.ndarray:
        cand = self.context_space.candidates
        return cand if cand is not None else _grid(self.dims, 10)

    def reference(self) -> tuple[np.ndarray, np.ndarray]:
        """Held-out reference for the proxy metric: the candidates (or a grid) and their noisy
        demonstrations, ``((M, D_s), (M, T, 1))``."""
        S = self.entropy_contexts()
        return S, np.stack([self.demonstrate(s) for s in S])


class PouringTask:
    """The PyBullet pouring task of Section 7.4.2 (see the module docstring).

    Args:
        dims: 1, 2 or 3 context dimensions.
        database: ``.npz`` file of :mod:`anticipatory.experiments.pouring.make_database` (dims 1 and 2); its
            contexts are the candidate set and ``demonstrate`` looks them up. ``None`` generates
            demonstrations online with the scripted demonstrator (always for ``dims=3``).
        n_test: test contexts per dimension for the task cost (a grid of ``n_test ** dims``).
        n_entropy: contexts per dimension for the mean epistemic entropy when there is no database.
        quick: a small scene (30 spheres fill the pitcher, 15 fill the mug, shorter episode, no
            robot) for smoke tests.
        seed: base seed of the demonstrator's variation and of the executions.
        with_robot: show/follow with the Panda (IK), default off for speed.
        test: explicit test contexts (M, D_s) instead of the ``n_test`` grid.
        execution: ``"kinematic"`` (the thesis: the pitcher follows the trajectory exactly) or
            ``"lqt"`` (issue 15: the torque-controlled Panda, side grasp, executes the hand trajectory
            through a joint-space LQT with computed torque,
            :mod:`anticipatory.experiments.pouring.robot`; 1D/2D tilts become hand trajectories at grasp 0.5).
    """

    def __init__(self, dims: int = 1, database: str | Path | None = None, n_test: int = 5, n_entropy: int = 10,
                 quick: bool = False, seed: int = 0, with_robot: bool = False, gui: bool = False,
                 test: list | None = None, physics: bool = True, execution: str = "kinematic") -> None:
        from anticipatory.experiments.pouring.demonstrator import TiltDemonstrator
        from anticipatory.experiments.pouring.scene import PouringConfig, PouringScene

        if dims not in (1, 2, 3):
            raise ValueError(f"dims must be 1, 2 or 3, got {dims!r}")
        self.dims, self.seed, self.n_test, self.n_entropy = int(dims), int(seed), int(n_test), int(n_entropy)
        self._test = None if test is None else np.asarray(test, dtype=np.float64).reshape(-1, dims)
        self.db = None
        self.n_samples = 60
        if database is not None:
            if dims == 3:
                raise ValueError("the 3D study generates its demonstrations online (database must be None)")

            self.db = load_database(database)
            if self.db["contexts"].shape[1] != dims:
                raise ValueError(f"database {database} has {self.db['contexts'].shape[1]}-D contexts, expected {dims}")
            cfg = PouringConfig(**self.db["meta"]["scene"])
            self.n_samples = int(self.db["trajectories"].shape[1])
        elif quick:
            cfg = PouringConfig(n_full=30, mug_full=15, duration=3.0, tail=0.5, with_robot=False)
        else:
            cfg = PouringConfig(with_robot=with_robot)
        if execution not in ("kinematic", "lqt"):
            raise ValueError(f"execution must be 'kinematic' or 'lqt', got {execution!r}")
        self.execution = execution
        if execution == "lqt":
            from dataclasses import replace

            cfg = replace(cfg, robot_grasp="side", with_robot=False)
        if not physics and self.db is None:
            raise ValueError("physics=False needs a database (its demonstrations are the reference)")
        self.physics = bool(physics)
        self.config = cfg
        self.scene = PouringScene(cfg, gui=gui) if self.physics else None
        self.demonstrator = TiltDemonstrator(self.scene, n_samples=self.n_samples) if self.physics else None
        names = ("pitcher_fill", "mug_fill", "grasp")[:dims]
        bounds = np.array([[_LO, 1.0], [_LO, 1.0], [0.0, 1.0]][:dims])
        cand = self.db["contexts"] if self.db is not None else None
        self.context_space = ContextSpace(bounds, cand, names)
        self.trajectory_shape = (self.n_samples, 6 if dims == 3 else 1)

    # -------------------------------------------------------------- context -> physical quantities
    def n_spheres(self, s: np.ndarray) -> int:
        """Spheres in the pitcher for context ``s`` (pitcher fill x n_full)."""
        return int(round(float(s[0]) * self.config.n_full))

    def desired(self, s: np.ndarray) -> int:
        """Desired spheres in the mug: a full mug in 1D (Section 7.4.2), mug fill x mug_full else."""
        full = self.config.mug_full
        return full if self.dims == 1 else int(round(float(s[1]) * full))

    def grasp(self, s: np.ndarray) -> float:
        return float(s[2]) if self.dims == 3 else 0.5

    # -------------------------------------------------------------- Task protocol
    def demonstrate(self, s: np.ndarray) -> np.ndarray:
        s = np.asarray(s, dtype=np.float64).reshape(-1)
        if self.db is not None:
            return self.db["trajectories"][self._lookup(s)].copy()
        demo = self.demonstrator.demonstrate(self.n_spheres(s), self.desired(s), grasp=self.grasp(s),
                                             seed=context_seed(self.seed, s))
        return demo.ee if self.dims == 3 else demo.tilt[:, None]

    def _lookup(self, s: np.ndarray) -> int:
        d = np.abs(self.db["contexts"] - np.asarray(s, dtype=np.float64).reshape(-1)).max(1)
        i = int(np.argmin(d))
        if d[i] > 1e-9:
            raise ValueError(f"context {np.ravel(s).tolist()} is not in the database")
        return i

    def execute(self, trajectory: np.ndarray, s: np.ndarray):
        s = np.asarray(s, dtype=np.float64).reshape(-1)
        if not self.physics:
            return np.asarray(trajectory, dtype=np.float64)
        seed = context_seed(self.seed + 1, s)
        if self.execution == "lqt":
            from anticipatory.experiments.pouring.robot import JointLQTTracker, TrackedPanda, joint_reference
            from anticipatory.experiments.pouring.scene import ee_pose_from_tilt

            ee = trajectory if self.dims == 3 else ee_pose_from_tilt(np.asarray(trajectory)[:, 0], 0.5, self.config)
            tracker = JointLQTTracker(joint_reference(ee, self.grasp(s), self.config), 1.0 / self.config.control_hz)
            drive = TrackedPanda(tracker, self.grasp(s), self.config)
            return self.scene.rollout_driven(drive, self.n_spheres(s), self.grasp(s), seed=seed)
        if self.dims == 3:
            return self.scene.rollout_pose(trajectory, self.n_spheres(s), self.grasp(s), seed=seed)
        return self.scene.rollout_tilt(np.asarray(trajectory)[:, 0], self.n_spheres(s), seed=seed)

    def cost(self, s: np.ndarray, outcome) -> float:
        """|spheres in the mug − desired| (physics), or without physics the RMS tilt error in degrees
        to the database demonstration of ``s`` (which must then be a database context)."""
        if not self.physics:
            ref = self.db["trajectories"][self._lookup(s)]
            return float(np.degrees(np.sqrt(np.mean((np.asarray(outcome) - ref) ** 2))))
        return float(abs(outcome.in_mug - self.desired(s)))

    def test_contexts(self) -> np.ndarray:
        if self._test is not None:
            return self._test.copy()
        g = _grid(min(self.dims, 2), self.n_test)
        if self.dims == 3:
            g = np.concatenate([np.repeat(g, 2, 0), np.tile([[0.2], [0.8]], (g.shape[0], 1))], 1)
        return g

    def entropy_contexts(self) -> np.ndarray:
        if self.db is not None:
            return self.db["contexts"]
        g = _grid(self.dims, self.n_entropy)
        if self.dims == 3:
            g[:, 2] = (g[:, 2] - _LO) / (1 - _LO)
        return g

    def reference(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The database, ``((M, D_s), (M, T, D))``: the held-out demonstrations of the proxy metric
        (:func:`anticipatory.lfd.context_active.held_out_error`)."""
        if self.db is None:
            return None  # online demonstrations: no reference, no proxy
        return self.db["contexts"], self.db["trajectories"]

    def close(self) -> None:
        if self.scene is not None:
            self.scene.close()


class PouringDatabaseTask(PouringTask):
    """The pouring task answered from a committed database without physics (the library's default
    demo and the fast proxy of the studies).

    ``demonstrate`` looks the context up in the database; ``execute`` returns the trajectory;
    ``cost`` is the RMS tilt error in degrees to the database's demonstration of that context; the
    test contexts are an ``n_test``-per-dimension subset of the database grid. ``physics=True``
    runs the PyBullet scene instead, exactly as :class:`PouringTask`.
    """

    def __init__(self, dims: int = 1, database: str | Path | None = None, n_test: int = 10, seed: int = 0,
                 physics: bool = False) -> None:
        if dims not in (1, 2):
            raise ValueError(f"dims must be 1 or 2 (the committed databases), got {dims!r}")
        db = DEFAULT_DATABASES[dims] if database is None else database
        super().__init__(dims=dims, database=db, n_test=n_test, seed=seed, physics=physics)
        if not physics:
            C = self.db["contexts"]
            axes = [np.unique(C[:, j]) for j in range(dims)]
            picks = [a[np.unique(np.linspace(0, len(a) - 1, min(int(n_test), len(a))).round().astype(int))]
                     for a in axes]
            grid = np.stack(np.meshgrid(*picks, indexing="ij"), -1).reshape(-1, dims)
            self._test = grid
