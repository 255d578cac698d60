"""anticipatory.experiments.pushing.ddp --quick (Table 6.1 on 5 targets) and the pushing demonstrations."""

import json
import math

import numpy as np
import pytest
import torch

from anticipatory.control.dynamics import pusher_slider_step
from anticipatory.control.pushing import PUSHING_PARAMS, PushPlan, contact_events
from anticipatory.experiments.pushing import ddp as push_ddp
from anticipatory.experiments.pushing import evaluation as evaluation
from anticipatory.experiments.pushing.demonstrator import (
    DEMO_TARGETS,
    Push,
    _np_step,
    script_rollout,
)
from anticipatory.experiments.pushing.demos import DEMO_PATH, load_demos


def test_numpy_step_matches_the_torch_model():
    """The demonstrator's fast NumPy step is the library's Eq. (A.3) step, in every mode/face."""
    rng = np.random.default_rng(0)
    r = PUSHING_PARAMS.r_s + PUSHING_PARAMS.r_p
    for _ in range(300):
        face = rng.integers(4)
        a = face * math.pi / 2
        R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        q_f = R @ np.array([-r + rng.uniform(-0.002, 0.01), rng.uniform(-0.07, 0.07)])
        v = rng.normal(0, 0.05, 2)
        x = np.concatenate([rng.normal(0, 0.1, 2), rng.uniform(-3, 3, 1), q_f, v])
        u = rng.normal(0, 0.3, 2)
        ref = pusher_slider_step(torch.from_numpy(x), torch.from_numpy(u), 0.1, PUSHING_PARAMS).numpy()
        np.testing.assert_allclose(_np_step(x, u, 0.1, PUSHING_PARAMS), ref, rtol=1e-12, atol=1e-15)


def test_committed_demonstrations():
    demos = load_demos(DEMO_PATH)
    assert len(demos) == 3 and len({d.horizon for d in demos}) == 1
    with np.load(DEMO_PATH) as f:
        faces, n_sw = f["faces"], f["n_switches"]
    for d, (*tgt, ns), fc, k in zip(demos, DEMO_TARGETS, faces, n_sw):
        ev = contact_events(d.x, PUSHING_PARAMS)
        assert len(ev) == ns + 1 == k + 1  # N_s face switches
        assert [f for _, f in ev] == [int(f) for f in fc if f >= 0]
        e = d.final_pose.numpy() - np.array(tgt)
        assert abs(e[0]) < 0.06 and abs(e[1]) < 0.06 and abs(math.remainder(e[2], 2 * math.pi)) < 0.5
        assert float(d.x[-1, 5:].abs().max()) == 0.0  # ends at rest


def test_stored_scripts_reproduce_the_demonstrations():
    """The committed file is what the demonstrator's scripts produce (the stored fit parameters)."""
    with np.load(DEMO_PATH) as f:
        x, u, faces, script = f["x"], f["u"], f["faces"], f["script"]
    for i in range(x.shape[0]):
        fc = [int(v) for v in faces[i] if v >= 0]
        pushes = [Push(fc[j], *script[i, 3 * j : 3 * j + 3]) for j in range(len(fc))]
        xs, us = script_rollout(pushes, horizon=u.shape[1], fast=True)
        np.testing.assert_allclose(xs.numpy(), x[i], atol=1e-12)
        np.testing.assert_allclose(us.numpy(), u[i], atol=1e-12)


def test_load_demos_rejects_bad_files(tmp_path):
    p = tmp_path / "bad.npz"
    np.savez(p, x=np.zeros((2, 5, 7)), dt=0.1)
    with pytest.raises(ValueError, match="missing key 'u'"):
        load_demos(p)
    np.savez(p, x=np.zeros((2, 5, 6)), u=np.zeros((2, 4, 2)), dt=0.1)
    with pytest.raises(ValueError, match="key 'x'"):
        load_demos(p)


@pytest.mark.slow  # 8 s on the shared machine (numba compilation included); passes
def test_quick_table_6_1_on_5_targets(tmp_path):
    res = push_ddp.main(["--quick", "--targets", "5", "--out", str(tmp_path)])
    assert (tmp_path / "push_ddp.json").exists() and (tmp_path / "push_ddp.png").exists()
    data = json.loads((tmp_path / "push_ddp.json").read_text())
    assert set(data["results"]) == {"ds", "dc", "ws", "ddp"}
    for m, r in res["results"].items():
        assert 0.0 <= r["success"] <= 1.0 and len(r["errors"]) == 5
        assert r["n_success"] == sum(r["succeeded"])
        e = np.abs(np.array(r["errors"]))
        recount = (e[:, 0] < 0.01) & (e[:, 1] < 0.01) & (e[:, 2] < math.radians(5))
        assert list(recount) == r["succeeded"]
        h = np.array(r["cost_history"])
        assert np.isfinite(h).all() and (h[:, -1] <= h[:, 0] * (1 + 1e-12)).all() if m != "ws" else True
    assert data["config"]["n_targets"] == 5


def test_targets_in_task_space():
    t = evaluation.sample_targets(200, seed=1)
    assert t.shape == (200, 3)
    assert float(t[:, :2].abs().max()) <= 0.25 and float(t[:, 2].abs().max()) <= math.pi
    with pytest.raises(ValueError, match="n must"):
        evaluation.sample_targets(0)


def _fake_run(path, methods, solver=None, n=8):
    res = {m: {"success": sum(ok) / n, "succeeded": list(ok), "cost_history": [[10.0, 5.0, 1.0]] * n,
               "time_per_target_s": 1.0, "iterations": 2} for m, ok in methods.items()}  # fmt: skip
    targets = [[0.01 * i, 0.0, 0.1] for i in range(n)]
    cfg = {"targets": targets, "n_targets": n, "horizon": 640, "dt": 0.05,
           "solver": solver or dict(push_ddp.SOLVER), "methods": list(methods), "corner_margin": 0.0}  # fmt: skip
    path.write_text(json.dumps({"config": cfg, "results": res, "wall_s": 3.0}))
    return path


ALL, NONE, HALF = [True] * 8, [False] * 8, [True] * 4 + [False] * 4


def test_merge_joins_runs_of_the_same_targets_and_settings(tmp_path):
    a = _fake_run(tmp_path / "a.json", {"ds": [True] * 6 + [False] * 2, "ddp": NONE})
    b = _fake_run(tmp_path / "b.json", {"dc": [True] * 7 + [False], "ws": ALL})
    out = push_ddp.main(["--merge", str(a), str(b), "--out", str(tmp_path / "m")])
    data = json.loads((tmp_path / "m" / "push_ddp.json").read_text())
    assert data["config"]["methods"] == ["ds", "dc", "ws", "ddp"] == out["config"]["methods"]
    assert data["ordering"]["holds"] is True and data["wall_s"] == 6.0
    assert data["ordering"]["paired_tests"]["ds_over_ddp"] == {"n10": 6, "n01": 0, "p": 1 / 64}
    assert data["merged_from"] == [f"{p.parent.name}/{p.name}" for p in (a, b)]  # never an absolute path
    assert (tmp_path / "m" / "push_ddp.png").exists()
    c = _fake_run(tmp_path / "c.json", {"ds": HALF}, solver={**push_ddp.SOLVER, "max_iter": 30})
    with pytest.raises(ValueError, match="solver settings differ"):
        push_ddp.merge([a, c], tmp_path / "m2")
    d = _fake_run(tmp_path / "d.json", {"dc": ALL, "ws": [True] * 7 + [False]})
    assert push_ddp.merge([a, d], tmp_path / "m3")["ordering"]["ws_ge_dc"] is False
    # DS ahead of DDP on the rates but not significantly (2 discordant targets): "≫" fails
    e = _fake_run(tmp_path / "e.json", {"ds": [True] * 2 + [False] * 6, "ddp": NONE})
    m = push_ddp.merge([e, b], tmp_path / "m4")["ordering"]
    assert m["dc_ge_ds"] and not m["ds_gg_ddp"] and not m["holds"]


def test_paired_success_test_matches_scipy_binomtest():
    from scipy.stats import binomtest

    g = np.random.default_rng(0)
    for _ in range(20):
        a, b = g.random(60) < g.random(), g.random(60) < g.random()
        r = evaluation.paired_success_test(a.tolist(), b.tolist())
        n10, n01 = int((a & ~b).sum()), int((b & ~a).sum())
        assert (r["n10"], r["n01"]) == (n10, n01)
        want = binomtest(n10, n10 + n01, 0.5, alternative="greater").pvalue if n10 + n01 else 1.0
        assert r["p"] == pytest.approx(want, rel=1e-12)
    with pytest.raises(ValueError, match="one length"):
        evaluation.paired_success_test([True], [True, False])


def test_every_method_gets_the_same_solver_settings(monkeypatch, tmp_path):
    """The plain-DDP baseline is solved with the same iLQR settings and budget as DS-DDP."""
    calls = []

    def fake_plan(targets, prob, method, **kw):
        calls.append((method, {k: v for k, v in kw.items() if k != "dc_plan"}))
        B, T = targets.shape[0], prob.T
        f = torch.float64
        return PushPlan(method=method, x=torch.zeros(B, T + 1, 7, dtype=f), u=torch.zeros(B, T, 2, dtype=f),
                        K=torch.zeros(B, T, 2, 7, dtype=f), k=torch.zeros(B, T, 2, dtype=f), targets=targets,
                        demo_index=torch.zeros(B, dtype=torch.long), cost=torch.ones(B, dtype=f),
                        converged=torch.zeros(B, dtype=torch.bool), iterations=1, time_s=0.0,
                        cost_history=[torch.ones(B, dtype=f)] * 2)  # fmt: skip

    monkeypatch.setattr(push_ddp, "plan_push", fake_plan)
    push_ddp.main(["--targets", "2", "--out", str(tmp_path)])
    assert [m for m, _ in calls] == ["ds", "dc", "ws", "ddp"]
    expected = dict(push_ddp.SOLVER)
    for _, kw in calls:
        assert kw == expected
    calls.clear()  # an ablation's settings also reach every method
    ablation = ["--armijo", "1e-4", "--max-iter", "3", "--methods", "ds,ddp"]
    push_ddp.main(["--targets", "2", "--out", str(tmp_path), *ablation])
    assert [m for m, _ in calls] == ["ds", "ddp"]
    for _, kw in calls:
        assert kw == {**expected, "armijo": 1e-4, "max_iter": 3}
