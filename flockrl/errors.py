"""The errors bad input gets: a message that names the bad value and says what is allowed.

The command-line apps print these as one line and exit with status 2; anything else is a bug and
keeps its traceback.
"""

from __future__ import annotations

from typing import Any


class BadInput(ValueError):
    """A parameter, file or state that cannot be used."""


class PluginError(BadInput, ImportError):
    """A scenario plugin that cannot be loaded."""


def require(ok: bool, name: str, value: Any, allowed: str) -> None:
    """Raise the error every bad parameter gets: its name, its value and what is allowed."""
    if not ok:
        raise BadInput(f"{name}={value!r} is not allowed: expected {allowed}")
