"""ball_in_box (Table 6.2) in --quick mode and its scripted demonstrator."""

import json
import math

import numpy as np

from anticipatory.experiments.impedance import ball_in_box as exp


def test_scripted_demonstrations():
    rng = np.random.default_rng(0)
    x0 = np.array([0.3, 0.0, 0.48])
    demos, ctx, labels = exp.scripted_demonstrations(x0, rng, n_mode1=5, n_mode2=3, n_samples=200)
    assert len(demos) == 8 and ctx.shape == (8, 3) and labels.tolist() == [0] * 5 + [1] * 3
    assert len({d.shape[0] for d in demos}) > 1  # variable lengths (aligned later by interpolation)
    for d, s in zip(demos, ctx):
        np.testing.assert_allclose(d[0], x0, atol=1e-12)
        np.testing.assert_allclose(d[-1], s + [0, 0, exp.BOX_WALL_H + exp.RELEASE_HEIGHT], atol=1e-12)
    # mode 2 passes above the wall, mode 1 stays on the table side
    top = exp.WALL_CENTER[2] + exp.WALL_HALF[2]
    assert all(d[:, 2].max() > top for d in demos[5:])
    assert all(d[:, 1].max() < exp.WALL_CENTER[1] - exp.WALL_HALF[1] for d in demos[:5])


def test_quick_run(tmp_path):
    m = exp.main(["--quick", "--out", str(tmp_path)])
    data = json.loads((tmp_path / "ball_in_box.json").read_text())
    assert (tmp_path / "ball_in_box.png").stat().st_size > 0
    assert set(data["table_6_2"]) == {
        "original_context_1",
        "proposed_context_1",
        "original_context_2",
        "proposed_context_2",
    }
    for row in data["table_6_2"].values():
        assert math.isfinite(row["tracking_error"]) and row["tracking_error"] > 0
        assert isinstance(row["success"], bool)
    mv = data["moving_box"]
    assert math.isfinite(mv["stiffness_ratio_end"]) and mv["stiffness_ratio_max"] <= 1.0 + 1e-9
    # the qualitative result of Table 6.2: proposed succeeds, original fails, much lower error
    assert m["claims"]["proposed_succeeds_static"]
    assert m["claims"]["original_fails_static"]
    assert min(m["ratio_original_over_proposed"].values()) > 10
