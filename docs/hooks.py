"""MkDocs hooks of the documentation site (``mkdocs.yml`` → ``hooks``).

* ``anticipatory`` has no folder of its own: ``pyproject.toml``'s ``package-dir`` maps the card's folders
  ``lfd/``, ``control/``, ``experiments/`` onto ``anticipatory.lfd`` / ``.control`` / ``.experiments``. For
  griffe (mkdocstrings' static loader) the hook lays out that namespace as a tree of links in a temporary
  folder and gives it to the python handler as its search path.
* The API pages (``api/lfd.md``, ...) are generated: one section per module found in the folder, so a new
  module is documented without editing the docs.
* Page macros, expanded before Markdown: ``{{ include("docs/results/pouring_claims.md") }}`` inserts a
  committed file (path from the repository root), ``{{ table("NAME") }}`` a results table generated from
  ``docs/results/*.json`` by ``docs/tables.py``, ``{{ value("FILE.json", "dotted.key", "{:.2f}") }}`` one number.
"""

from __future__ import annotations

import ast
import atexit
import importlib.util
import os
import re
import shutil
import sys
import tempfile
from pathlib import Path

from mkdocs.plugins import event_priority
from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
#: installed name -> folder of the repository (the ``package-dir`` of pyproject.toml)
PACKAGES = {"lfd": "lfd", "control": "control", "experiments": "experiments"}

_MACRO = re.compile(r"\{\{\s*(include|table|value|ratio)\((.*?)\)\s*\}\}", re.S)


def _load_tables():
    spec = importlib.util.spec_from_file_location("_docs_tables", DOCS / "tables.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def namespace_tree() -> str:
    """A temporary folder holding ``anticipatory/{lfd,control,experiments}`` as links to the repository's folders."""
    tmp = tempfile.mkdtemp(prefix="anticipatory-docs-")
    atexit.register(shutil.rmtree, tmp, True)
    pkg = Path(tmp) / "anticipatory"
    pkg.mkdir()
    for name, folder in PACKAGES.items():
        target = ROOT / folder
        try:
            os.symlink(target, pkg / name, target_is_directory=True)
        except OSError:  # no symlinks (e.g. Windows without the privilege): copy the sources
            shutil.copytree(target, pkg / name, ignore=shutil.ignore_patterns("__pycache__"))
    return tmp


def modules(name: str) -> list[str]:
    """Dotted names of every module of ``anticipatory.NAME``, package first, in folder order."""
    base = ROOT / PACKAGES[name]
    out = []
    for path in sorted(base.rglob("*.py")):
        if "__pycache__" in path.parts:
            continue
        rel = path.relative_to(base).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        elif parts[-1].startswith("_"):
            continue
        out.append(".".join(["anticipatory", name, *parts]))
    return sorted(out)  # a package sorts before its modules


def api_page(name: str) -> str:
    lines = [f"# anticipatory.{name}", "",
             f"Generated from the docstrings of the folder `{PACKAGES[name]}/` (installed as `anticipatory.{name}`).",
             ""]
    for mod in modules(name):
        lines += [f"::: {mod}", "    options:", "      members_order: source", ""]
    return "\n".join(lines)


@event_priority(100)  # before mkdocstrings, which instantiates its handlers in its own on_config
def on_config(config, **kwargs):
    handlers = config.plugins["mkdocstrings"].config.handlers
    python = handlers.setdefault("python", {})
    python["paths"] = [namespace_tree()]
    return config


def on_files(files, config, **kwargs):
    for name in PACKAGES:
        files.append(File.generated(config, f"api/{name}.md", content=api_page(name)))
    return files


_LINK = re.compile(r"\[([^\]]+)\]\(([^)\s]+)\)")


def _relink(text: str, path: Path) -> str:
    """Links of an included file, relative to its own folder, made valid on a top-level docs page: a target
    inside ``docs/`` relative to ``docs/``, anything else in the repository named as a path in code."""
    if path.parent == DOCS:
        return text

    def repl(m: re.Match) -> str:
        label, target = m.groups()
        if re.match(r"[a-z]+:|#|/", target):
            return m.group()
        resolved = (path.parent / target.split("#")[0]).resolve()
        if DOCS in resolved.parents:
            return f"[{label}]({resolved.relative_to(DOCS).as_posix()})"
        return f"{label} (`{resolved.relative_to(ROOT).as_posix()}`)" if ROOT in resolved.parents else label

    return _LINK.sub(repl, text)


def expand(markdown: str) -> str:
    """Expand the page macros (``include``, ``table``) of one page's Markdown."""
    tables = None

    def repl(match: re.Match) -> str:
        nonlocal tables
        kind, raw = match.groups()
        args = ast.literal_eval(f"({raw},)")
        if kind == "include":
            path = (ROOT / args[0]).resolve()
            if ROOT not in path.parents:
                raise ValueError(f"include({args[0]!r}): outside the repository")
            return _relink(path.read_text(), path)
        tables = tables or _load_tables()
        return tables.render(*args) if kind == "table" else getattr(tables, kind)(*args)

    return _MACRO.sub(repl, markdown)


def on_page_markdown(markdown, page, config, files, **kwargs):
    return expand(markdown)
