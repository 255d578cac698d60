"""anticipatory.experiments.alspg.panda_mpc --quick: files written, logs present and sane."""

import json

import numpy as np

from anticipatory.experiments.alspg import panda_mpc as panda_mpc


def test_quick_run(tmp_path):
    panda_mpc.main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / "panda_mpc.json").exists() and (tmp_path / "panda_mpc.png").exists()
    data = json.loads((tmp_path / "panda_mpc.json").read_text())
    log, s = data["log"], data["summary"]
    n = len(log["t"])
    assert n == 20 and all(len(log[k]) == n for k in ("objective", "constraint_sq", "tracking_error"))
    assert np.all(np.asarray(log["constraint_sq"]) >= 0)
    err = np.asarray(log["tracking_error"])
    assert err[8] < 0.5 * err[0]  # the MPC moves the hand towards the target before the push
    assert s["constraint_sq_max_before_push"] < 1e-4  # the box holds before the push
    assert s["constraint_sq_max_during_push"] > s["constraint_sq_max_before_push"]  # the push is felt
    assert s["mean_solve_time_s"] > 0


def test_target_leaves_box():
    ys = [abs(float(panda_mpc.target_position(t)[1])) for t in np.linspace(0, 10, 50)]
    assert max(ys) > panda_mpc.BOX_HALF[1]
