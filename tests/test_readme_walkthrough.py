"""The README walk-through "Your own demonstrations, task and robot" runs as written (issue 14)."""

import re
import sys
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def _section(title: str) -> str:
    text = README.read_text()
    return text.split(f"## {title}\n", 1)[1].split("\n## ", 1)[0]


def test_walkthrough_own_demonstrations_task_and_robot(tmp_path, monkeypatch, capsys):
    blocks = re.findall(r"```python\n(.*?)```", _section("Your own demonstrations, task and robot"), flags=re.S)
    assert len(blocks) == 1
    monkeypatch.chdir(tmp_path)
    try:
        exec(compile(blocks[0], "README-walkthrough", "exec"), {})
    finally:
        sys.modules.pop("my_task", None)
    out = capsys.readouterr().out
    assert "added demonstration 3" in out and (tmp_path / "s2" / "state.npz").exists()


def test_main_job_command_is_near_the_top_and_documented():
    text = README.read_text()
    setup = _section("Set-up")
    assert "\n    lfd-active demo results/demo\n" in setup
    assert "learning_curve.png" in setup and "uncertainty.png" in setup
    sec = _section("Security")
    for word in ("allow_pickle=False", "weights_only=True", "anticipatory.tasks", "--trust"):
        assert word in sec
    assert text.index("lfd-active demo") < text.index("## Quickstart")
