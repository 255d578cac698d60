"""The README's "Learning through controllers" example runs as written and meets its via-point."""

import contextlib
import io
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_learning_through_controllers_runs():
    text = README.read_text()
    blocks = re.findall(r"```python learning-through-controllers\n(.*?)```", text, flags=re.S)
    assert len(blocks) == 1
    ns: dict = {}
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(blocks[0], "README-learning", "exec"), ns)
    assert len(blocks[0].strip().splitlines()) <= 18
    first = ns["viapoint_loss"](ns["track_reference"](ns["TrainableProMP"](ns["ProMP"](2, 6).fit(ns["demos"]))(20),
                                                      "ilqr", dt=1 / 19), 0.5, ns["torch"].tensor([0.5, 0.5]))
    assert float(ns["loss"]) < float(first)  # training through iLQR moved the executed trajectory
    assert "via-point error" in out.getvalue()
