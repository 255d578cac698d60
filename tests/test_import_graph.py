"""The structure drawn from the imports (issue 25): no import circle inside ``control`` or ``lfd``,
``control`` imports neither ``lfd`` nor ``experiments``, ``lfd`` does not import ``experiments``.

Edges are the module-level ``import``/``from ... import`` statements (parsed with ``ast``, nothing is
imported), resolved to modules: ``from anticipatory.control.sls import esls`` is an edge to the
face ``control/sls/__init__.py``, ``from anticipatory.control.sls.core import x`` one to
``control/sls/core.py``. The implicit import of a parent package that Python performs for a
submodule is not an edge (every eager package face would otherwise form a circle with its own
submodules). Imports inside functions (deferred, "lazy") are edges too: a deferred import back
into a module that imports the first one is a circle all the same (the ``robots.panda`` <->
``robots.urdf`` circle of issue 25 was one), it only breaks at call time instead of import time.

Run ``python tests/test_import_graph.py`` to print the circles.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"control": ROOT / "control", "lfd": ROOT / "lfd", "experiments": ROOT / "experiments"}


def _modules() -> dict[str, Path]:
    mods = {}
    for top, folder in PACKAGES.items():
        for path in folder.rglob("*.py"):
            rel = path.relative_to(folder).with_suffix("")
            parts = [p for p in rel.parts if p != "__init__"]
            mods[".".join(["anticipatory", top, *parts])] = path
    return mods


def _is_package(name: str, mods: dict[str, Path]) -> bool:
    return mods[name].name == "__init__.py"


def _resolve(mod: str, node: ast.ImportFrom | ast.Import, mods: dict[str, Path]) -> set[str]:
    out = set()
    if isinstance(node, ast.Import):
        for a in node.names:
            if a.name in mods:
                out.add(a.name)
        return out
    if node.level:
        base = mod.split(".")
        if not _is_package(mod, mods):
            base = base[:-1]
        base = base[: len(base) - (node.level - 1)]
        target = ".".join(base + ([node.module] if node.module else []))
    else:
        target = node.module or ""
    for a in node.names:
        sub = f"{target}.{a.name}"
        if sub in mods:  # from package import submodule
            out.add(sub)
        elif target in mods:
            out.add(target)
    return out


def _edges(level: str) -> dict[str, set[str]]:
    mods = _modules()
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for mod, path in mods.items():
        tree = ast.parse(path.read_text(), str(path))
        if level == "module":
            nodes = [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))]
            nodes += [n for s in tree.body if isinstance(s, (ast.If, ast.Try))
                      for n in ast.walk(s) if isinstance(n, (ast.Import, ast.ImportFrom))]  # fmt: skip
        else:
            nodes = [n for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
                     for n in ast.walk(f) if isinstance(n, (ast.Import, ast.ImportFrom))]  # fmt: skip
        for n in nodes:
            graph[mod] |= _resolve(mod, n, mods) - {mod}
    return graph


def function_level_edges() -> dict[str, set[str]]:
    """Deferred (function-level) imports between the project's modules."""
    return {k: v for k, v in _edges("function").items() if v}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan)."""
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in graph:
        if v not in index:
            visit(v)
    return out


def all_edges() -> dict[str, set[str]]:
    """Module-level and deferred imports together."""
    m, f = _edges("module"), _edges("function")
    return {k: m[k] | f[k] for k in m}


def test_no_import_circle_in_control_or_lfd():
    graph = all_edges()
    sub = {k: {v for v in vs if v.startswith(("anticipatory.control", "anticipatory.lfd"))}
           for k, vs in graph.items() if k.startswith(("anticipatory.control", "anticipatory.lfd"))}  # fmt: skip
    assert cycles(sub) == []


def test_dependency_direction():
    for level in ("module", "function"):
        for mod, deps in _edges(level).items():
            if mod.startswith("anticipatory.control"):
                bad = {d for d in deps if d.startswith(("anticipatory.lfd", "anticipatory.experiments"))}
                assert not bad, f"{mod} imports {bad} ({level} level)"
            if mod.startswith("anticipatory.lfd"):
                bad = {d for d in deps if d.startswith("anticipatory.experiments")}
                assert not bad, f"{mod} imports {bad} ({level} level)"


def test_the_checker_finds_a_circle():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


if __name__ == "__main__":  # python tests/test_import_graph.py: print the circles of every package
    print("module-level circles:", cycles(_edges("module")) or "none")
    g = all_edges()
    print("circles with deferred imports:", cycles(g) or "none")
    print("modules:", len(g), "edges:", sum(map(len, g.values())))
