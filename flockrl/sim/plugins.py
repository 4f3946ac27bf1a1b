"""The scenario plugin registry: the entry points of ``flockrl.scenarios``, each a
:class:`~flockrl.sim.scenario.Scenario` subclass, loaded by name with a clear error when it
cannot be had. Torch-free: a plugin's own module may import torch, this module does not.
"""

from __future__ import annotations

from importlib.metadata import EntryPoint, entry_points
from typing import Any

from flockrl.errors import BadInput, PluginError

ENTRY_POINT_GROUP = "flockrl.scenarios"


def scenario_entry_points() -> dict[str, EntryPoint]:
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


def available_scenarios() -> list[str]:
    """Names of every installed scenario plugin (whether or not it imports)."""
    return sorted(scenario_entry_points())


def load_plugin(name: str) -> Any:
    """The object the entry point ``name`` names, imported, with a clear error when it cannot be had."""
    eps = scenario_entry_points()
    if name not in eps:
        raise BadInput(f"unknown scenario name {name!r}; available scenarios: {', '.join(sorted(eps)) or 'none'}")
    ep = eps[name]
    try:
        return ep.load()
    except Exception as err:  # a broken plugin must not look like a flockrl bug
        raise PluginError(
            f"scenario plugin {name!r} (entry point '{ep.value}' in group {ENTRY_POINT_GROUP!r}) "
            f"failed to import: {type(err).__name__}: {err}"
        ) from err
