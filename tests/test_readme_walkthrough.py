"""The walk-through "Your own demonstrations, task and robot" (docs/walkthrough.md) runs as written (issue 14);
the README names the main job and the security page says what a session folder cannot do."""

import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"


def _section(text: str, title: str) -> str:
    return text.split(f"## {title}\n", 1)[1].split("\n## ", 1)[0]


def test_walkthrough_own_demonstrations_task_and_robot(tmp_path, monkeypatch, capsys):
    blocks = re.findall(r"^```python\n(.*?)^```", (DOCS / "walkthrough.md").read_text(), flags=re.S | re.M)
    assert len(blocks) == 1
    monkeypatch.chdir(tmp_path)
    try:
        exec(compile(blocks[0], "docs-walkthrough", "exec"), {})
    finally:
        sys.modules.pop("my_task", None)
    out = capsys.readouterr().out
    assert "added demonstration 3" in out and (tmp_path / "s2" / "state.npz").exists()


def test_main_job_command_is_near_the_top_and_documented():
    text = README.read_text()
    setup = _section(text, "Set-up")
    assert "\n    lfd-active demo results/demo\n" in setup
    assert "learning_curve.png" in setup and "uncertainty.png" in setup
    assert text.index("lfd-active demo") < text.index("## Quickstart")
    assert "docs/walkthrough.md" in text and "docs/security.md" in text
    sec = (DOCS / "security.md").read_text()
    for word in ("allow_pickle=False", "weights_only=True", "anticipatory.tasks", "--trust"):
        assert word in sec
