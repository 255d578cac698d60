"""experiments/common.py: the one atomic writer (lfd.io's) and the line save_results prints."""

from __future__ import annotations

import json
import math

import numpy as np
import torch

from anticipatory.experiments import common
from anticipatory.lfd import io


def test_atomic_write_json_is_the_lfd_io_writer(tmp_path):
    assert common.atomic_write_json is io.atomic_write_json
    obj = {"b": torch.tensor([1.0, math.inf]), "a": np.float64(0.5), "p": tmp_path}
    common.atomic_write_json(tmp_path / "x.json", obj)
    io.atomic_write_json(tmp_path / "y.json", obj)
    assert (tmp_path / "x.json").read_bytes() == (tmp_path / "y.json").read_bytes()
    assert json.loads((tmp_path / "x.json").read_text()) == {"a": 0.5, "b": [1.0, None], "p": str(tmp_path)}


def test_save_results_prints_one_line_naming_the_files(tmp_path, capsys):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure()
    paths = common.save_results(tmp_path / "out", "demo", {"x": 1.0}, fig)
    lines = capsys.readouterr().out.splitlines()
    assert lines == [f"demo: wrote {paths['json']} and {paths['png']}"]
    assert paths["json"].is_file() and paths["png"].is_file()
    assert json.loads(paths["json"].read_text()) == {"x": 1.0}
    common.save_results(tmp_path / "out", "quiet", {"x": 2.0}, quiet=True)
    assert capsys.readouterr().out == ""
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert names == ["demo.json", "demo.png", "quiet.json"]  # no temporary file left behind
