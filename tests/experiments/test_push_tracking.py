"""experiments.push_tracking --quick and the PyBullet pushing scene."""

import json
import math

import numpy as np
import pytest

from experiments import push_tracking
from experiments.scenes.pushing import PushingScene, PushingSceneConfig


@pytest.mark.slow  # PyBullet episodes of the 640-step plan (passes, ~36 s for both on the loaded machine)
def test_scene_state_roundtrip_and_push():
    with PushingScene() as scene:
        x0 = np.array([0.05, -0.02, 0.3, -0.09, 0.01, 0.0, 0.0])
        scene.reset(x0)
        np.testing.assert_allclose(scene.state(), x0, atol=2e-3)
        # push the left face straight along the slider's x axis for 1 s at 5 cm/s
        scene.reset(np.array([0.0, 0.0, 0.0, -0.0655, 0.0, 0.05, 0.0]))
        for _ in range(10):
            scene.step(np.zeros(2), 0.1)
        x = scene.state()
    assert 0.02 < x[0] < 0.05 and abs(x[1]) < 0.005 and abs(x[2]) < 0.05
    with pytest.raises(ValueError, match="mu_pusher"):
        PushingSceneConfig(mu_pusher=-1.0)


@pytest.mark.slow  # PyBullet episodes of the 640-step plan (passes, ~36 s for both on the loaded machine)
def test_quick_run(tmp_path):
    res = push_tracking.main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "push_tracking.json").exists() and (tmp_path / "push_tracking.png").exists()
    data = json.loads((tmp_path / "push_tracking.json").read_text())
    assert len(data["sweep"]) == 2 and data["sweep"][0]["x_M"] == 0.0
    T = data["config"]["horizon"]
    for r in res["runs"].values():
        assert len(r["path"]) == T + 1 and all(math.isfinite(v) for v in r["error"])
    assert res["runs"]["mu0.3_open_loop"]["inside_fraction"] == 1.0  # r = inf: always feedforward
    assert res["runs"]["mu0.3_feedback"]["inside_fraction"] == 0.0  # r = 0: always feedback
