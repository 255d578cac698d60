"""Terminal helpers of the console scripts (lfd-active, lfd-train): output that never fails after a commit."""

from __future__ import annotations

import contextlib
import io
import os
import sys

__all__ = ["quiet_stdout", "safe_streams"]


def safe_streams() -> None:
    """Never fail on printing a path: characters the terminal's encoding lacks (PYTHONIOENCODING=ascii
    and a folder named DIR_ünïcødé) are written as backslash escapes instead of raising after a commit."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(AttributeError, ValueError, io.UnsupportedOperation):
            stream.reconfigure(errors="backslashreplace")


def quiet_stdout() -> None:
    """The reader of stdout went away (``| head -3``): drop the rest of the output silently."""
    with contextlib.suppress(OSError, ValueError, AttributeError):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
