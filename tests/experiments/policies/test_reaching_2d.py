"""reaching_2d: the scripted demonstrator and geometry against brute force; --quick run sanity."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from anticipatory.experiments.policies import reaching_2d as exp
from anticipatory.experiments.policies import reaching_scene as scene


def test_segment_rect_intersection_vs_dense_sampling():
    rng = np.random.default_rng(0)
    p0 = rng.uniform(0, 10, (400, 2))
    p1 = rng.uniform(0, 10, (400, 2))
    rects = scene.SCENE.rects
    hit = scene.segments_hit_rects(p0, p1, rects)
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
        x, u = scene.demonstrate(start, rng)
        assert np.linalg.norm(x[-1] + scene.SCENE.dt * u[-1] - np.asarray(scene.SCENE.goal)) < 0.06
        assert not scene.segments_hit_rects(x[:-1], x[1:], scene.SCENE.rects).any()
        np.testing.assert_allclose(x[1:], x[:-1] + scene.SCENE.dt * u[:-1])  # the demonstrated dynamics


def test_rollout_flags_goal_and_collision():
    class Straight:
        """Moves right at speed 1: from (8.5, 7.9) it hits nothing and ends in the goal disc."""

        def sample(self, x, generator=None):
            return torch.tensor([0.0, 1.0], dtype=x.dtype).expand_as(x)

    starts = torch.tensor([[8.5, 7.0], [6.8, 2.0]], dtype=torch.float64)
    r = exp.rollout(Straight(), starts, 80, torch.Generator().manual_seed(0))
    assert r["success"].tolist() == [True, False]
    assert r["collided"].tolist() == [False, True]


def test_feasibility_density_matches_the_feasible_set():
    """≈ 0 on states with clearance, far lower in obstacles and outside the region (Scene.feasible)."""
    rng = np.random.default_rng(2)
    x = torch.from_numpy(rng.uniform(-1, 11, (3000, 2)))
    f = scene.feasibility_log_density(x).numpy()
    feas = scene.SCENE.feasible(x.numpy())
    deep = scene.SCENE.feasible(x.numpy(), inflate=scene.SCENE.margin + 0.6)  # ≥ 0.6 of clearance
    deep &= np.all((x.numpy() > 0.6) & (x.numpy() < 9.4), axis=1)
    assert f[deep].min() > -0.1
    assert f[~feas].max() < -6.0
    # the signed distance against brute-force sampling of the inflated rectangles' boundaries
    sd = scene.rect_signed_distance(x[:200], scene.SCENE.rects, 0.4).numpy()
    for r, (xmin, xmax, ymin, ymax) in enumerate(scene.SCENE.rects):
        t = np.linspace(0, 1, 400)
        lo, hi = np.array([xmin - 0.4, ymin - 0.4]), np.array([xmax + 0.4, ymax + 0.4])
        horiz = [np.stack([lo[0] + t * (hi[0] - lo[0]), np.full_like(t, y)], 1) for y in (lo[1], hi[1])]
        vert = [np.stack([np.full_like(t, xx), lo[1] + t * (hi[1] - lo[1])], 1) for xx in (lo[0], hi[0])]
        edge = np.concatenate(horiz + vert)
        d = np.linalg.norm(x[:200].numpy()[:, None] - edge[None], axis=-1).min(1)
        inside = np.all((x[:200].numpy() > lo) & (x[:200].numpy() < hi), axis=1)
        np.testing.assert_allclose(sd[:, r], np.where(inside, -d, d), atol=0.03)


@pytest.mark.slow  # about 1 min on a loaded 2-core machine (two runs: fresh and resumed)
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
    assert scene.SCENE.feasible(np.asarray(act["query"])).all()
    assert len(data["random"]["entropy_q_mean"]) >= 2
    assert set(m["figure_seed"]) >= {"final_success_bgmm", "final_success_poe", "entropy_q_drop_first_iters"}
    # every claim is a paired test over the seeds with its Holm-adjusted p
    assert set(m["claims"]) >= {"bgmm_final_over_initial", "poe_active_over_random_final", "poe_less_unstable",
                                "entropy_q_falls_first_iters", "entropy_px_falls"}
    for c in data["claims"].values():
        assert c["n"] == len(data["seeds"]) and 0 < c["p"] <= c["p_holm"] <= 1
        assert c["holds"] == (c["p_holm"] < data["alpha"])
    assert (tmp_path / "reaching_2d_claims.md").read_text().count("\n| ") == len(data["claims"]) + 1
    assert data["target"] == "feasible" and len(act["entropy_target"]) == n
    # the random baseline adds as many demonstrations and is evaluated at the same checkpoints
    cps = data["checkpoints"]
    assert cps[0] == 0 and cps[-1] == data["iterations"]
    for key in ("success_bgmm", "success_poe"):
        runs = data["random"][key]
        assert len(runs) == data["random_reps"] and all(len(r) == len(cps) for r in runs)
        assert runs[0][0] == act[key][0]  # same initial model, same evaluation
    assert all(len(q) == data["iterations"] for q in data["random"]["query"])
    assert set(data["summary"]) >= {"bgmm_active_final", "bgmm_random_final", "poe_active_final", "poe_random_final"}
    # the epistemic entropy is lowest at the demonstrated states (Section 7.3.1)
    prof = act["epistemic_profile"][0]
    assert prof["at_demonstrated_states"] < prof["dist_0.5_1.5"] < prof["dist_1.5_inf"]
    lo, hi = data["uncertainty_map_ranges"]["epistemic"]
    assert np.isfinite(lo) and hi > lo
    # resumable: a re-run finds the seed's result file and runs nothing; another configuration is refused
    assert (tmp_path / "reaching_2d_runs" / "seed_000.json").exists() and m["seeds_run_now"] == [0]
    m2 = exp.main(["--quick", "--out", str(tmp_path)])
    assert m2["seeds_run_now"] == [] and m2["runs"] == json.loads(json.dumps(m["runs"]))
    with pytest.raises(ValueError, match="another configuration"):
        exp.main(["--quick", "--out", str(tmp_path), "--q-steps", "3"])
