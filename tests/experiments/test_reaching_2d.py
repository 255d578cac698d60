"""reaching_2d: the scripted demonstrator and geometry against brute force; --quick run sanity."""

from __future__ import annotations

import json

import numpy as np
import torch

from experiments import reaching_2d as exp


def test_segment_rect_intersection_vs_dense_sampling():
    rng = np.random.default_rng(0)
    p0 = rng.uniform(0, 10, (400, 2))
    p1 = rng.uniform(0, 10, (400, 2))
    rects = exp.SCENE.rects
    hit = exp.segments_hit_rects(p0, p1, rects)
    t = np.linspace(0, 1, 2001)[None, :, None]
    pts = p0[:, None] + t * (p1 - p0)[:, None]  # (M, 2001, 2)
    inside = np.zeros(pts.shape[:2], dtype=bool)
    for xmin, xmax, ymin, ymax in rects:
        inside |= (pts[..., 0] > xmin) & (pts[..., 0] < xmax) & (pts[..., 1] > ymin) & (pts[..., 1] < ymax)
    brute = inside.any(1)
    assert (hit == brute).mean() > 0.995 and hit.sum() > 50


def test_demonstrator_is_collision_free_and_reaches_goal():
    rng = np.random.default_rng(1)
    for start in exp._random_feasible(6, rng):
        x, u = exp.demonstrate(start, rng)
        assert np.linalg.norm(x[-1] + exp.SCENE.dt * u[-1] - np.asarray(exp.SCENE.goal)) < 0.06
        assert not exp.segments_hit_rects(x[:-1], x[1:], exp.SCENE.rects).any()
        np.testing.assert_allclose(x[1:], x[:-1] + exp.SCENE.dt * u[:-1])  # the demonstrated dynamics


def test_rollout_flags_goal_and_collision():
    class Straight:
        """Moves right at speed 1: from (8.5, 7.9) it hits nothing and ends in the goal disc."""

        def sample(self, x, generator=None):
            return torch.tensor([0.0, 1.0], dtype=x.dtype).expand_as(x)

    starts = torch.tensor([[8.5, 7.0], [6.8, 2.0]], dtype=torch.float64)
    r = exp.rollout(Straight(), starts, 80, torch.Generator().manual_seed(0))
    assert r["success"].tolist() == [True, False]
    assert r["collided"].tolist() == [False, True]


def test_quick_run(tmp_path):
    m = exp.main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "reaching_2d.json").read_text())
    assert (tmp_path / "reaching_2d.png").stat().st_size > 10_000
    act = data["active"]
    n = data["iterations"] + 1
    for key in ("entropy_q", "entropy_px", "success_bgmm", "success_poe", "unstable_poe"):
        assert len(act[key]) == n and all(v is not None and np.isfinite(v) for v in act[key])
    assert all(0.0 <= v <= 1.0 for v in act["success_bgmm"] + act["success_poe"])
    assert len(act["query"]) == data["iterations"]
    # queries are feasible states (closest feasible state when the component mean is not)
    assert exp.SCENE.feasible(np.asarray(act["query"])).all()
    assert len(data["random"]["entropy_q_mean"]) >= 2
    assert set(m["claims"]) >= {"final_success_bgmm", "final_success_poe", "entropy_q_drop_first_iters"}
    lo, hi = data["uncertainty_map_ranges"]["epistemic"]
    assert np.isfinite(lo) and hi > lo
