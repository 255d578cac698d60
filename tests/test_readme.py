"""The README's quickstart runs as written, and its set-up commands are the ones .ci/run executes."""

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"


def test_readme_quickstart_runs():
    text = README.read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "README has no python quickstart block"
    exec(compile(blocks[0], "README-quickstart", "exec"), {})


def test_readme_has_two_setup_commands():
    text = README.read_text()
    assert '    pip install -e ".[dev]"' in text
    assert "\n    pytest\n" in text
    ci = (ROOT / ".ci" / "run").read_text()
    assert '\npip install -e ".[dev]"\n' in ci and "\npytest\n" in ci  # CI runs the README's commands as written


def test_readme_is_short_and_maps_the_docs():
    text = README.read_text()
    assert len(text.splitlines()) < 200
    for page in re.findall(r"\]\((docs/[\w./-]+\.md)\)", text):
        assert (ROOT / page).exists(), page
    for section in ("## Set-up", "## Quickstart", "## Documentation"):
        assert section in text


def test_package_exports_resolve():
    import anticipatory.control as control
    import anticipatory.lfd as lfd

    for pkg in (lfd, control):
        assert set(pkg.__all__) == set(pkg._EXPORTS)
        for name in pkg.__all__:
            assert getattr(pkg, name) is not None
