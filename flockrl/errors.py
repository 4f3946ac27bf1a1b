"""The errors bad input gets: a message that names the bad value and says what is allowed; and
the tests of values every check uses (the config's, the library's, the scenario plugins').

The command-line apps print these as one line and exit with status 2; anything else is a bug and
keeps its traceback.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any


class BadInput(ValueError):
    """A parameter, file or state that cannot be used: its message names the value and what is allowed.

    The command-line apps print it as one line, ``flockrl: error: ...``, and exit with status 2.

    Examples:
        >>> from flockrl import BadInput, FlockingEnv
        >>> try:
        ...     FlockingEnv(num_envs=0)
        ... except BadInput as error:
        ...     print(error)
        num_envs=0 is not allowed: expected an integer >= 1
    """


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


class Rule:
    """A test of one value and the words that say what it allows. Each rule is written once
    (:mod:`flockrl.rules`, or beside the class it belongs to) and checked wherever the value is
    taken: by the config's dataclasses and by the library's constructors alike, so the command
    line and the Python API refuse the same values with the same words."""

    def __init__(self, test: Callable[[Any], bool], allowed: str):
        self.test, self.allowed = test, allowed

    def ok(self, value) -> bool:
        try:
            return bool(self.test(value))
        except (TypeError, ValueError, AttributeError, OverflowError):  # a value of another kind altogether
            return False

    def __call__(self, name: str, value):
        """``value``, once it passes (else the error every bad parameter gets, naming ``name``)."""
        require(self.ok(value), name, value, self.allowed)
        return value

    def or_none(self, meaning: str = "") -> Rule:
        """The rule, or None (``meaning``: what None stands for)."""
        return Rule(lambda v: v is None or self.ok(v), f"{self.allowed}, or None{f' ({meaning})' if meaning else ''}")


def check(prefix: str, checks) -> None:
    """Check each ``(rule, name, value)`` (or ``(ok, name, value, allowed)``), the name under
    ``prefix`` (``trainer.lr``)."""
    for item in checks:
        if isinstance(item[0], Rule):
            rule, name, value = item
            ok, allowed = rule.ok(value), rule.allowed
        else:
            ok, name, value, allowed = item
        require(ok, f"{prefix}.{name}" if prefix else name, value, allowed)
