"""The "Learning through controllers" tutorial (docs/learning-through-controllers.md) runs as written and meets
its via-point."""

import contextlib
import io
import re
from pathlib import Path

PAGE = Path(__file__).resolve().parents[1] / "docs" / "learning-through-controllers.md"


def test_learning_through_controllers_page_runs():
    blocks = re.findall(r"^```python\n(.*?)^```", PAGE.read_text(), flags=re.S | re.M)
    assert len(blocks) == 1
    ns: dict = {}
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        exec(compile(blocks[0], "docs-learning", "exec"), ns)
    assert len(blocks[0].strip().splitlines()) <= 18
    first = ns["viapoint_loss"](ns["track_reference"](ns["TrainableProMP"](ns["ProMP"](2, 6).fit(ns["demos"]))(20),
                                                      "ilqr", dt=1 / 19), 0.5, ns["torch"].tensor([0.5, 0.5]))
    assert float(ns["loss"]) < float(first)  # training through iLQR moved the executed trajectory
    assert "via-point error" in out.getvalue()
