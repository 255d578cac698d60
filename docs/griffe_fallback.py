"""A griffe extension of the docs build (``mkdocs.yml`` → mkdocstrings → ``extensions``).

* A docstring that the configured style cannot parse is shown as plain Markdown instead of aborting the build.
* Bracketed citations followed by a bracketed word (``[116] [is]``, the thesis's quotes) are not Markdown
  reference links: the second bracket is escaped so that autorefs does not look for a target ``is``.
"""

from __future__ import annotations

import re

import griffe

_CITATION_PAIR = re.compile(r"\](\s+)\[")


class PlainWhenUnparsable(griffe.Extension):
    def on_package(self, *, pkg: griffe.Module, **kwargs) -> None:
        stack = [pkg]
        while stack:
            obj = stack.pop()
            for member in obj.members.values():
                if member.is_alias:
                    continue
                doc = member.docstring
                if doc is not None:
                    doc.value = _CITATION_PAIR.sub(r"]\1\\[", doc.value)
                if doc is not None and doc.parser is not None:
                    try:
                        doc.parse()
                    except Exception:  # the docstring's grammar, not the build, is at fault
                        doc.parser = None
                if member.is_module or member.is_class:
                    stack.append(member)
