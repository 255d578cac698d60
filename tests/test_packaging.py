"""The distribution installs one top-level package, ``anticipatory`` (issue 25, item 3).

``import control`` is python-control's name, ``experiments`` and ``lfd`` are taken on the package index too:
the card's folders are installed as ``anticipatory.lfd`` / ``.control`` / ``.experiments`` (``package-dir`` in
``pyproject.toml``). These tests build the real wheel and read what it would install, check the explicit
``packages`` list against the folders, and (slow) import python-control and ours side by side.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
import textwrap
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: installed name -> folder (pyproject.toml's package-dir)
FOLDERS = {"anticipatory.lfd": "lfd", "anticipatory.control": "control", "anticipatory.experiments": "experiments"}


def _pyproject() -> dict:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        tomllib = pytest.importorskip("tomli")
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _build_wheel(out: Path) -> Path:
    """``pip wheel . --no-deps -w OUT``: the wheel a user would get from this checkout."""
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", str(ROOT), "--no-deps", "-q", "-w", str(out)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (wheel,) = out.glob("anticipatory-*.whl")
    return wheel


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    return _build_wheel(tmp_path_factory.mktemp("wheel"))


def test_setuptools_packages_are_the_folders_with_init():
    cfg = _pyproject()["tool"]["setuptools"]
    assert cfg["package-dir"] == FOLDERS
    found = set()
    for name, folder in FOLDERS.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            if "__pycache__" in rel.parts:
                continue
            found.add(".".join([name, *rel.parts]))
    # every folder with an __init__.py is shipped, and nothing else is listed
    assert sorted(cfg["packages"]) == sorted(found)
    # a sub-folder holding modules but no __init__.py would be left out of the wheel silently
    for folder in FOLDERS.values():
        for sub in (ROOT / folder).rglob("*.py"):
            assert (sub.parent / "__init__.py").exists(), f"{sub.relative_to(ROOT)}: its folder has no __init__.py"


def test_wheel_installs_only_the_anticipatory_namespace(wheel):
    with zipfile.ZipFile(wheel) as zf:
        names = zf.namelist()
    top = {n.split("/", 1)[0] for n in names}
    top = {t for t in top if not t.endswith((".dist-info", ".data"))}
    assert top == {"anticipatory"}, top
    # `anticipatory` itself is an implicit namespace package: no __init__.py of its own
    assert "anticipatory/__init__.py" not in names
    for sub in ("lfd", "control", "experiments"):
        assert f"anticipatory/{sub}/__init__.py" in names
    # every module of the folders is in the wheel (none dropped by the packages list)
    for name, folder in FOLDERS.items():
        for path in (ROOT / folder).rglob("*.py"):
            if "__pycache__" in path.parts:
                continue
            rel = path.relative_to(ROOT / folder).as_posix()
            assert f"{name.replace('.', '/')}/{rel}" in names, rel
    # console scripts and the task entry points name the namespace
    (ep,) = [n for n in names if n.endswith(".dist-info/entry_points.txt")]
    with zipfile.ZipFile(wheel) as zf:
        entry_points = zf.read(ep).decode()
    targets = [line.split("=", 1)[1].strip() for line in entry_points.splitlines() if "=" in line]
    assert targets and all(t.startswith("anticipatory.") for t in targets), targets


@pytest.mark.slow
def test_python_control_and_anticipatory_control_import_side_by_side(tmp_path):
    """A virtual environment with python-control (``pip install control``) and this wheel: both import."""
    wheel = _build_wheel(tmp_path / "wheel")
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True, timeout=300)
    bindir = "Scripts" if os.name == "nt" else "bin"
    py = venv / bindir / ("python.exe" if os.name == "nt" else "python")
    # The dependencies (torch, numpy, ...) come from the environment running the tests, which may itself be a
    # virtual environment (CI's): its site-packages is added after the new environment's own.
    venv_site = subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                               capture_output=True, text=True, check=True).stdout.strip()
    parent_site = sysconfig.get_path("purelib")
    Path(venv_site, "_parent_env.pth").write_text(f"import site; site.addsitedir({parent_site!r})\n")
    proc = subprocess.run([str(py), "-m", "pip", "install", "-q", "--no-deps", str(wheel)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    proc = subprocess.run([str(py), "-m", "pip", "install", "-q", "control"], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    script = textwrap.dedent(f"""
        import json
        from pathlib import Path
        import control                       # python-control
        import anticipatory.control as ours  # this project's controllers
        from anticipatory.control import riccati_lqt
        from importlib.metadata import distribution
        import numpy as np
        sys_tf = control.tf([1.0], [1.0, 2.0, 1.0])
        print(json.dumps({{
            "control_file": control.__file__,
            "control_dist": distribution("control").metadata["Name"],
            "dc_gain": float(control.dcgain(sys_tf)),
            "has_tf": hasattr(control, "TransferFunction"),
            "ours_file": ours.__file__,
            "ours_has_lqt": callable(riccati_lqt),
            "ours_not_python_control": not hasattr(ours, "TransferFunction"),
            "venv_site": {venv_site!r},
        }}))
    """)
    proc = subprocess.run([str(py), "-c", script], capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    import json

    out = json.loads(proc.stdout.strip().splitlines()[-1])
    venv_site = Path(out["venv_site"]).resolve()
    assert Path(out["control_file"]).resolve().is_relative_to(venv_site / "control"), out
    assert out["control_dist"].lower() == "control" and out["has_tf"] and out["dc_gain"] == pytest.approx(1.0)
    # ours: the wheel's copy, in the same process, not shadowed by and not shadowing python-control
    assert Path(out["ours_file"]).resolve() == venv_site / "anticipatory" / "control" / "__init__.py", out
    assert out["ours_has_lqt"] and out["ours_not_python_control"]
