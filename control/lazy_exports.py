"""Lazy package faces (PEP 562): a package lists each public name once, with the submodule defining it.

``import anticipatory.control`` then stays cheap, and heavy back-ends (MuJoCo, PyBullet,
scikit-learn) load only when a name that needs them is first used. Used by the faces of
:mod:`anticipatory.control`, :mod:`anticipatory.lfd` and their sub-packages.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: Mapping[str, str], namespace: dict[str, Any]
                 ) -> tuple[list[str], Callable[[str], Any], Callable[[], list[str]]]:
    """``__all__``, ``__getattr__`` and ``__dir__`` of the package ``package`` from one table.

    ``exports`` maps each public name to the submodule that defines it, relative to ``package``
    (``{"ilqr": ".ilqr"}``); ``namespace`` is the package's ``globals()``, where a resolved name is
    cached so that ``__getattr__`` runs once per name.
    """
    names = list(exports)

    def __getattr__(name: str) -> Any:
        if name in exports:
            value = getattr(importlib.import_module(exports[name], package), name)
            namespace[name] = value
            return value
        raise AttributeError(f"module {package!r} has no attribute {name!r}")

    def __dir__() -> list[str]:
        return sorted(set(namespace) | set(names))

    return names, __getattr__, __dir__
