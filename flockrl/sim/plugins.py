"""The plugin registries: the entry points of a group (``flockrl.scenarios``: each a
:class:`~flockrl.sim.scenario.Scenario` subclass; ``flockrl.algorithms``: each a
:class:`~flockrl.learn.algorithm.Algorithm` subclass, see :mod:`flockrl.learn.algorithms`),
loaded by name with a clear error when it cannot be had. Torch-free: a plugin's own module may
import torch, this module does not.
"""

from __future__ import annotations

from importlib.metadata import EntryPoint, entry_points
from typing import Any

from flockrl.errors import BadInput, PluginError

ENTRY_POINT_GROUP = "flockrl.scenarios"


def plugin_entry_points(group: str) -> dict[str, EntryPoint]:
    """The installed entry points of ``group``, by name."""
    return {ep.name: ep for ep in entry_points(group=group)}


def load_entry_point(kind: str, group: str, name: str, known: dict[str, EntryPoint] | None = None) -> Any:
    """The object the entry point ``name`` of ``group`` names, imported, with a clear error when it
    cannot be had; ``kind`` names the plugin in errors ("scenario"), ``known`` the names it may take
    (default: the group's entry points)."""
    eps = plugin_entry_points(group) if known is None else known
    if name not in eps:
        raise BadInput(f"unknown {kind} name {name!r}; available {kind}s: {', '.join(sorted(eps)) or 'none'}")
    ep = eps[name]
    try:
        return ep.load()
    except Exception as err:  # a broken plugin must not look like a flockrl bug
        raise PluginError(
            f"{kind} plugin {name!r} (entry point '{ep.value}' in group {group!r}) "
            f"failed to import: {type(err).__name__}: {err}"
        ) from err


def scenario_entry_points() -> dict[str, EntryPoint]:
    return plugin_entry_points(ENTRY_POINT_GROUP)


def available_scenarios() -> list[str]:
    """Names of every installed scenario plugin (whether or not it imports)."""
    return sorted(scenario_entry_points())


def load_plugin(name: str) -> Any:
    """The scenario plugin ``name``'s object, imported, with a clear error when it cannot be had."""
    return load_entry_point("scenario", ENTRY_POINT_GROUP, name)
