"""The errors bad input gets: a message that names the bad value and says what is allowed; and
the tests of values every check uses (the config's, the library's, the scenario plugins').

The command-line apps print these as one line and exit with status 2; anything else is a bug and
keeps its traceback.
"""

from __future__ import annotations

import math
from typing import Any


class BadInput(ValueError):
    """A parameter, file or state that cannot be used."""


class PluginError(BadInput, ImportError):
    """A scenario plugin that cannot be loaded."""


def require(ok: bool, name: str, value: Any, allowed: str) -> None:
    """Raise the error every bad parameter gets: its name, its value and what is allowed."""
    if not ok:
        raise BadInput(f"{name}={value!r} is not allowed: expected {allowed}")


def integer(value, low: int, high: int | None = None) -> bool:
    """Whether ``value`` is an int (not a bool) in ``[low, high]``."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= low and (high is None or value <= high)


def number(value, low: float, high: float = math.inf, *, above: bool = False) -> bool:
    """Whether ``value`` is a finite number in ``[low, high]`` (``(low, high]`` with ``above``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return False
    return (value > low if above else value >= low) and value <= high


def check(prefix: str, checks) -> None:
    """``require`` each ``(ok, name, value, allowed)``, the name under ``prefix`` (``trainer.lr``)."""
    for ok, name, value, allowed in checks:
        require(ok, f"{prefix}.{name}" if prefix else name, value, allowed)
