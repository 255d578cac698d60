"""The README's quickstart runs as written."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_quickstart_runs():
    text = README.read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "README has no python quickstart block"
    exec(compile(blocks[0], "README-quickstart", "exec"), {})


def test_readme_has_two_setup_commands():
    text = README.read_text()
    assert '    pip install -e ".[dev]"' in text
    assert "\n    pytest\n" in text


def test_package_exports_resolve():
    import anticipatory.control as control
    import anticipatory.lfd as lfd

    for pkg in (lfd, control):
        assert set(pkg.__all__) == set(pkg._EXPORTS)
        for name in pkg.__all__:
            assert getattr(pkg, name) is not None
