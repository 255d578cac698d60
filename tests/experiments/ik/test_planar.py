"""anticipatory.experiments.ik.planar --quick: the reactive ALSPG controller keeps the end effector in each set."""

import json

import pytest
import torch

from anticipatory.experiments.ik import planar as exp


def test_quick_run(tmp_path):
    exp.main(["--quick", "--out", str(tmp_path)])
    assert (tmp_path / f"{exp.NAME}.json").exists() and (tmp_path / f"{exp.NAME}.png").exists()
    data = json.loads((tmp_path / f"{exp.NAME}.json").read_text())
    assert set(data["summary"]) == set(exp.TASKS)
    for task in exp.TASKS:
        s = data["summary"][task]
        assert s["final_violation"] <= 1e-2  # end effector within 1 cm of the moving set (arm reach 5 m)
        assert s["n_f_per_step"] >= 1 and s["time_ms_per_step"]["mean"] > 0


def test_target_set_bad_task():
    with pytest.raises(ValueError, match="point"):
        exp.target_set("circle", torch.zeros(2, dtype=torch.float64))
