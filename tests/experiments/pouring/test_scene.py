"""Pouring scene, scripted demonstrator and database builder (thesis Section 7.4.2)."""

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from anticipatory.experiments.pouring.database import load_database
from anticipatory.experiments.pouring.demonstrator import TiltDemonstrator
from anticipatory.experiments.pouring.make_database import build_database, database_contexts
from anticipatory.experiments.pouring.scene import (
    PouringConfig,
    PouringScene,
    ee_pose_from_tilt,
    pitcher_pose_from_ee,
    pitcher_pose_from_tilt,
)

SMALL = PouringConfig(n_full=30, mug_full=15, duration=3.0, tail=0.5, with_robot=False)
TINY = PouringConfig(n_full=10, mug_full=5, settle=0.2, duration=1.0, tail=0.3, with_robot=False)


@pytest.fixture(scope="module")
def tiny_scene():
    with PouringScene(TINY) as sc:
        yield sc


def test_deterministic_given_seed(tiny_scene):
    theta = np.linspace(0.0, 2.3, 12)
    a = tiny_scene.rollout_tilt(theta, 10, seed=3)
    pa = tiny_scene.sphere_positions()
    b = tiny_scene.rollout_tilt(theta, 10, seed=3)
    pb = tiny_scene.sphere_positions()
    assert (a.in_mug, a.in_pitcher, a.spilled) == (b.in_mug, b.in_pitcher, b.spilled)
    np.testing.assert_array_equal(pa, pb)
    tiny_scene.rollout_tilt(theta, 10, seed=4)
    assert not np.array_equal(tiny_scene.sphere_positions(), pa)  # the seed matters


def test_counts_upright_and_emptied(tiny_scene):
    up = tiny_scene.rollout_tilt(np.zeros(5), 10, seed=0)
    assert (up.in_pitcher, up.in_mug, up.spilled) == (10, 0, 0)
    emptied = tiny_scene.rollout_tilt(np.r_[np.linspace(0, 2.3, 6), np.full(6, 2.3)], 10, seed=0)
    assert emptied.in_pitcher == 0
    assert emptied.in_mug + emptied.spilled == 10


def test_count_known_positions(tiny_scene):
    tiny_scene.rollout_tilt(np.zeros(3), 2, seed=0)  # upright pitcher in place
    c = TINY
    r = c.radius
    # Upright pitcher inner floor centre, by hand: the lip is the top of the +x inner wall.
    floor = np.array([c.lip_x - c.pitcher_half, 0.0, c.lip_height - c.pitcher_height])
    pts = np.array(
        [
            [0.0, 0.0, c.wall + r],  # mug floor
            [0.7 * c.mug_half, -0.7 * c.mug_half, c.wall + c.mug_height - r],  # mug, near the rim
            floor + [0.0, 0.0, r],  # pitcher floor
            floor + [0.5 * c.pitcher_half, 0.5 * c.pitcher_half, 0.5 * c.pitcher_height],  # pitcher
            [0.3, 0.0, r],  # on the table
            [0.0, c.mug_half + 2 * r, r],  # beside the mug
            [0.0, 0.0, c.wall + c.mug_height + 3 * r],  # above the mug rim (in flight)
        ]
    )
    assert tiny_scene.count(pts) == (2, 2, 3)


@pytest.mark.parametrize("theta", [0.0, 0.4, 1.3, 2.2])
def test_tilt_rotates_about_the_lip(theta):
    pos, R = pitcher_pose_from_tilt(theta, TINY)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    lip_local = np.array([TINY.pitcher_half, 0.0, TINY.pitcher_height])
    np.testing.assert_allclose(pos + R @ lip_local, TINY.lip_position, atol=1e-12)
    # Positive tilt turns the opening (local +z) towards +x, the mug.
    assert (R @ [0, 0, 1])[0] == pytest.approx(math.sin(theta))


def test_hand_trajectory_round_trip():
    theta = np.linspace(0.0, 2.2, 7)
    for grasp in (0.0, 0.6, 1.0):
        ee = ee_pose_from_tilt(theta, grasp, TINY)
        assert ee.shape == (7, 6)
        np.testing.assert_allclose(ee[:, 3], theta, atol=1e-9)  # YXZ: the tilt is the first angle
        for t in range(7):
            p1, R1 = pitcher_pose_from_ee(ee[t], grasp, TINY)
            p0, R0 = pitcher_pose_from_tilt(theta[t], TINY)
            np.testing.assert_allclose(p1, p0, atol=1e-9)
            np.testing.assert_allclose(R1, R0, atol=1e-9)
    with pytest.raises(ValueError, match="grasp"):
        ee_pose_from_tilt(theta, 1.5, TINY)


def test_bad_inputs(tiny_scene):
    with pytest.raises(ValueError, match=r"theta must have shape \(T, 1\)"):
        tiny_scene.rollout_tilt(np.zeros((4, 2)), 3)
    with pytest.raises(ValueError, match="finite"):
        tiny_scene.rollout_tilt(np.array([0.0, np.nan]), 3)
    with pytest.raises(ValueError, match="n_spheres"):
        tiny_scene.rollout_tilt(np.zeros(3), -1)
    with pytest.raises(ValueError, match="radius"):
        PouringConfig(radius=-1.0)


def test_robot_follows_the_hand():
    cfg = PouringConfig(n_full=5, settle=0.1, duration=0.5, tail=0.1, with_robot=True)
    with PouringScene(cfg) as sc:
        out = sc.rollout_tilt(np.linspace(0.0, 0.5, 4), 3, seed=0)
        assert out.joint_trajectory is not None and out.joint_trajectory.shape[1] == 7
        import pybullet as p

        hand = np.asarray(p.getLinkState(sc._robot, 11, computeForwardKinematics=True, physicsClientId=sc._cid)[4])
        target = ee_pose_from_tilt(np.array([0.5]), 0.5, cfg)[0, :3]
        assert np.linalg.norm(hand - target) < 0.03


@pytest.mark.parametrize("n, target, tol", [(30, 15, 5), (20, 6, 5)])
def test_demonstrator_reaches_target(n, target, tol):
    with PouringScene(SMALL) as sc:
        demo = TiltDemonstrator(sc, n_samples=30).demonstrate(n, target, seed=1)
    assert abs(demo.outcome.in_mug - target) <= tol
    assert demo.tilt.shape == (30,) and demo.ee.shape == (30, 6)
    assert demo.tilt[0] < 0.1 and demo.tilt.max() > 1.0


def test_demonstrator_imperfect_when_impossible():
    with PouringScene(SMALL) as sc:
        demo = TiltDemonstrator(sc, n_samples=30).demonstrate(4, 15, seed=0)
    assert demo.outcome.in_pitcher == 0  # pours everything it has
    assert demo.outcome.in_mug <= 4 < 15
    assert demo.tilt[-1] > 1.5  # and keeps the empty pitcher tilted


def test_database_contexts_formula():
    k = np.arange(100)
    np.testing.assert_allclose(database_contexts(1, 100)[:, 0], 0.05 + (1 - 0.05) / 99 * k)
    g = database_contexts(2, 20)
    assert g.shape == (400, 2)
    assert g.min() == pytest.approx(0.05) and g.max() == pytest.approx(1.0)


def test_committed_test_database_schema():
    db = load_database("data/pouring_test.npz")
    M = db["contexts"].shape[0]
    assert db["trajectories"].shape[0] == M and db["trajectories"].shape[2] == 1
    for key in ("n_spheres", "target", "in_mug", "in_pitcher", "spilled"):
        assert db[key].shape == (M,)
    np.testing.assert_array_equal(db["in_mug"] + db["in_pitcher"] + db["spilled"], db["n_spheres"])
    assert db["meta"]["version"] == 1 and db["meta"]["dims"] == 1


def test_database_cache_and_bad_file(tmp_path):
    path = tmp_path / "db.npz"
    scene = {"n_full": 8, "mug_full": 4, "settle": 0.2, "duration": 1.0, "tail": 0.2}
    ctx = np.array([[0.5], [1.0]])
    db = build_database(path, ctx, scene=scene, n_samples=10, progress=False)
    assert db["trajectories"].shape == (2, 10, 1)
    stamp = path.stat().st_mtime_ns
    build_database(path, ctx, scene=scene, n_samples=10, progress=False)
    assert path.stat().st_mtime_ns == stamp  # cached
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip file")
    with pytest.raises(ValueError, match="not a readable"):
        load_database(bad)
    np.savez(tmp_path / "wrong.npz", contexts=ctx)
    with pytest.raises(ValueError, match="missing keys"):
        load_database(tmp_path / "wrong.npz")


# ------------------------------------------------------------------ fast scene (issue 10, item 3)
def test_database_config_gets_the_fast_scene_with_its_geometry():
    meta = load_database("data/pouring_test.npz")["meta"]["scene"]
    assert "fast" not in meta  # the committed databases predate the speed settings
    cfg = PouringConfig(**meta)
    assert cfg.fast and cfg.early_stop
    ref = cfg.as_reference()
    assert not ref.fast and ref == PouringConfig.reference(**meta)
    for name, value in meta.items():  # geometry and physics parameters are the database's
        assert getattr(cfg, name) == value and getattr(ref, name) == value


def test_fast_scene_matches_the_reference_on_database_trajectories():
    from anticipatory.experiments.pouring.database import context_seed

    db = load_database("data/pouring_test.npz")
    cfg = PouringConfig(**db["meta"]["scene"])
    with PouringScene(cfg) as fast, PouringScene(cfg.as_reference()) as ref:
        for i in (3, 5):  # partial pours: 19 and 30 spheres, some stay in the pitcher
            s, n, theta = db["contexts"][i], int(db["n_spheres"][i]), db["trajectories"][i][:, 0]
            seed = context_seed(1, s)  # PouringTask.execute's seed for task seed 0
            a = ref.rollout_tilt(theta, n, seed=seed)
            b = fast.rollout_tilt(theta, n, seed=seed)
            assert a.in_mug + a.in_pitcher + a.spilled == n
            assert b.in_mug + b.in_pitcher + b.spilled == n
            assert abs(a.in_mug - b.in_mug) <= 2, (i, a, b)
            length = cfg.settle + cfg.duration + cfg.tail
            assert a.sim_steps == int(round(length / cfg.dt))
            assert b.sim_steps < int(round(length / cfg.step_dt))


def _pour_and_return(t_return: float, T: int = 31, up: float = 1.8) -> np.ndarray:
    """Tilt to ``up`` rad in 1 s, back to upright by ``t_return`` s, then upright (duration 3 s)."""
    t = np.linspace(0.0, 3.0, T)
    return np.interp(t, [0.0, 1.0, 1.3, t_return, 3.0], [0.0, up, up, 0.0, 0.0])


@pytest.mark.parametrize("n, theta", [(20, _pour_and_return(1.8)),
                                      (12, np.interp(np.linspace(0, 3, 31), [0, 1.2, 3], [0, 2.3, 2.3]))])
def test_early_stop_counts_like_the_full_episode(n, theta):
    full_cfg = replace(SMALL, early_stop=False)
    with PouringScene(SMALL) as early, PouringScene(full_cfg) as full:
        a = early.rollout_tilt(theta, n, seed=2)
        b = full.rollout_tilt(theta, n, seed=2)
    assert a.in_mug + a.in_pitcher + a.spilled == n
    assert (a.in_mug, a.in_pitcher, a.spilled) == (b.in_mug, b.in_pitcher, b.spilled)
    assert b.sim_steps == int(round((SMALL.settle + SMALL.duration + SMALL.tail) / SMALL.step_dt))
    assert a.sim_steps < b.sim_steps
    assert a.poured_curve.shape == b.poured_curve.shape
    assert a.poured_curve[-1] == n - a.in_pitcher


def test_constant_from():
    with PouringScene(TINY) as sc:
        assert sc._constant_from(np.array([[0.0], [1.0], [0.5], [0.5], [0.5]])) == pytest.approx(0.5 * TINY.duration)
        assert sc._constant_from(np.zeros((4, 1))) == 0.0
        assert sc._constant_from(np.array([[0.0], [1.0]])) == pytest.approx(TINY.duration)


@pytest.mark.parametrize("cfg", [TINY, TINY.as_reference()], ids=["fast", "reference"])
def test_episode_does_not_depend_on_earlier_episodes(cfg):
    theta = np.r_[np.linspace(0.0, 2.0, 8), np.linspace(2.0, 0.0, 4), np.zeros(4)]
    with PouringScene(cfg) as used, PouringScene(cfg) as fresh:
        used.rollout_tilt(np.linspace(0.0, 2.3, 6), 9, seed=7)  # another episode first
        a = used.rollout_tilt(theta, 10, seed=3)
        b = fresh.rollout_tilt(theta, 10, seed=3)
        np.testing.assert_array_equal(used.sphere_positions(), fresh.sphere_positions())
    assert (a.in_mug, a.in_pitcher, a.spilled, a.sim_steps) == (b.in_mug, b.in_pitcher, b.spilled, b.sim_steps)


def test_committed_databases_stay_cached_under_the_speed_settings():
    """The committed databases predate PouringConfig's speed fields: building them again with the
    same request must reuse them (no hours-long rebuild), whatever the speed settings."""
    from anticipatory.experiments.pouring.database import load_database
    from anticipatory.experiments.pouring.make_database import _same_build

    for name in ("pouring_1d.npz", "pouring_2d.npz", "pouring_test.npz"):
        meta = load_database(Path(__file__).resolve().parents[3] / "data" / name)["meta"]
        requested = {**meta, "scene": {**meta["scene"], "fast": True, "rest_speed": 0.005, "fast_dt": None}}
        assert _same_build(meta, requested)
        assert not _same_build(meta, {**meta, "scene": {**meta["scene"], "radius": 0.009}})
