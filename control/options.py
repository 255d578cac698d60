"""String options as enums: one ``parse`` that accepts a member or its value and otherwise raises
a ``ValueError`` naming the argument and listing the valid values (DESIGN.md conventions)."""

from __future__ import annotations

from enum import Enum
from typing import Any, TypeVar

__all__ = ["Option"]

_O = TypeVar("_O", bound="Option")


class Option(str, Enum):
    """Base of every string option. Subclasses may set ``__option__`` to the argument's name used in
    error messages (default: the lower-cased class name)."""

    @classmethod
    def parse(cls: type[_O], value: Any, name: str | None = None) -> _O:
        """``value`` (a member, or its string value, case-insensitive) → the member."""
        if isinstance(value, cls):
            return value
        for candidate in (value, str(value).lower()):
            try:
                return cls(candidate)
            except ValueError:
                continue
        arg = name or getattr(cls, "__option__", cls.__name__.lower())
        valid = ", ".join(repr(v.value) for v in cls)
        raise ValueError(f"{arg} must be one of {valid}, got {value!r}") from None
