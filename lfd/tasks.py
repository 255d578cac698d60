"""Task resolution for ``lfd-active`` without executing code from data files.

A session folder names its task (``state.npz`` and its readable copy ``session.json``); a folder
received from someone else must never make the CLI import and call arbitrary code. A task name is
therefore resolved only from

* the installed entry-point group ``anticipatory.tasks`` (``name = "module:Class"`` in a package's
  ``pyproject.toml``; this distribution registers ``synthetic-tilt``, ``pouring`` and
  ``pouring-db``), by its name or by its exact ``module:Class`` value; or
* an import path ``module:Class`` that the user passed explicitly with ``--trust module:Class``
  (imported from the installed packages or the current folder).

Anything else raises :class:`UntrustedTask` *before* any import. Task arguments are JSON values
only. :func:`task_fingerprint` describes what a saved state depends on (trajectory shape, context
box, names, candidate set), so a state recorded under another task is refused on load.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import os
import sys
from collections.abc import Iterable, Mapping
from importlib.metadata import entry_points
from typing import Any

import numpy as np

__all__ = [
    "GROUP",
    "UntrustedTask",
    "TaskError",
    "installed_tasks",
    "resolve_task",
    "make_task",
    "task_fingerprint",
    "check_task_kwargs",
    "strip_display_kwargs",
    "DISPLAY_KWARGS",
]

GROUP = "anticipatory.tasks"


class UntrustedTask(ValueError):
    """A task name that is neither an installed entry point nor explicitly trusted."""


class TaskError(ValueError):
    """A task class could not be imported or constructed."""


def installed_tasks() -> dict[str, str]:
    """``{name: "module:attr"}`` of the ``anticipatory.tasks`` entry points installed."""
    return {ep.name: ep.value for ep in entry_points(group=GROUP)}


def _import(value: str, *, cwd: bool) -> Any:
    mod_name, _, attr = value.partition(":")
    added = False
    if cwd and os.getcwd() not in sys.path and "" not in sys.path:
        sys.path.insert(0, os.getcwd())
        added = True
    try:
        mod = importlib.import_module(mod_name)
    except Exception as exc:  # ImportError, SyntaxError, or anything the module raises
        raise TaskError(f"cannot import task module {mod_name!r}: {type(exc).__name__}: {exc}") from exc
    finally:
        if added:
            sys.path.remove(os.getcwd())
    obj = mod
    for part in attr.split("."):
        obj = getattr(obj, part, None)
        if obj is None:
            raise TaskError(f"module {mod_name!r} has no attribute {attr!r}")
    return obj


def _is_import_path(spec: str) -> bool:
    mod, sep, attr = spec.partition(":")
    ok = all(p.isidentifier() for p in mod.split(".")) and all(p.isidentifier() for p in attr.split("."))
    return bool(sep) and ok


def resolve_task(spec: str, trust: Iterable[str] = ()) -> tuple[str, Any]:
    """``(canonical name, class)`` for a task ``spec`` (see the module docstring).

    The canonical name is the entry-point name when there is one, else the trusted import path.
    Raises :class:`UntrustedTask` (nothing imported) or :class:`TaskError`.
    """
    if not isinstance(spec, str) or not spec:
        raise UntrustedTask(f"task must be a non-empty string, got {spec!r}")
    trust = {str(t) for t in trust}
    installed = installed_tasks()
    if spec in installed:
        return spec, _import(installed[spec], cwd=False)
    by_value = {v: k for k, v in installed.items()}
    if spec in by_value:
        return by_value[spec], _import(spec, cwd=False)
    names = ", ".join(sorted(installed)) or "none"
    if spec in trust:
        if not _is_import_path(spec):
            raise UntrustedTask(f"--trust expects MODULE:CLASS, got {spec!r}")
        return spec, _import(spec, cwd=True)
    if not _is_import_path(spec):  # a name, not MODULE:CLASS: a typo is likelier than code to trust
        import difflib

        close = difflib.get_close_matches(spec, sorted(installed), n=1, cutoff=0.6)
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise UntrustedTask(f"task {spec!r} is not an installed '{GROUP}' entry point; {hint}(installed: {names})")
    raise UntrustedTask(
        f"task {spec!r} is not an installed '{GROUP}' entry point (installed: {names}); "
        f"if you trust this code, pass --trust {spec}")


def check_task_kwargs(kwargs: Any) -> dict[str, Any]:
    """``kwargs`` must be a JSON object (string keys, JSON values); returns a copy."""
    if not isinstance(kwargs, Mapping) or not all(isinstance(k, str) and k.isidentifier() for k in kwargs):
        raise TaskError(f"task arguments must be a mapping of identifiers to JSON values, got {kwargs!r}")
    try:
        return json.loads(json.dumps(dict(kwargs), allow_nan=False))
    except (TypeError, ValueError) as exc:
        raise TaskError(f"task arguments must be JSON values: {exc}") from exc


#: constructor arguments that open a window or otherwise reach beyond the process; a session folder
#: never turns them on (a received state saying ``gui: true`` must not open an X display or hang).
DISPLAY_KWARGS = ("gui",)


def strip_display_kwargs(kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """``kwargs`` (validated by :func:`check_task_kwargs`) without :data:`DISPLAY_KWARGS`."""
    return {k: v for k, v in check_task_kwargs(kwargs).items() if k not in DISPLAY_KWARGS}


def make_task(spec: str, kwargs: Mapping[str, Any] | None = None, trust: Iterable[str] = ()) -> tuple[str, Any]:
    """Resolve ``spec`` (:func:`resolve_task`) and construct it with ``kwargs``: ``(name, task)``.

    Whatever the constructor raises becomes a :class:`TaskError` naming the task.
    """
    kwargs = check_task_kwargs(kwargs or {})
    name, cls = resolve_task(spec, trust)
    try:
        task = cls(**kwargs)
    except Exception as exc:
        raise TaskError(f"task {name}({', '.join(f'{k}={v!r}' for k, v in kwargs.items())}) failed: "
                        f"{type(exc).__name__}: {exc}") from exc
    return name, task


def task_fingerprint(task: Any) -> dict[str, Any]:
    """What a saved session depends on: the task class, ``trajectory_shape``, the context box,
    its names and a SHA-256 of the candidate set (JSON-serialisable, compared on load)."""
    space = task.context_space
    cand = space.candidates
    digest = None
    if cand is not None:
        digest = hashlib.sha256(np.ascontiguousarray(cand, dtype=np.float64).tobytes()).hexdigest()
    cls = type(task)
    return {
        "class": f"{cls.__module__}:{cls.__qualname__}",
        "trajectory_shape": [int(v) for v in task.trajectory_shape],
        "bounds": np.asarray(space.bounds, dtype=np.float64).tolist(),
        "names": [str(n) for n in space.names],
        "candidates": digest,
    }
