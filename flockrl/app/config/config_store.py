"""What Hydra's ConfigStore holds for the apps: every schema, by its class name (each app's
config with its dict options open to new keys), and every installed scenario plugin's
``Config`` as ``scenario/<name>``; and the resolvers the ``--help`` template calls.

A scenario plugin that fails to import is reported on stderr and stored as a bare node, so that
the other scenarios keep working and choosing the broken one fails with its error. Torch-free:
for a command that only reads the config (``--help``, ``--cfg``, tab completion), the scenarios'
configs come from the plugin schema cache and no plugin is imported.
"""

from __future__ import annotations

import dataclasses
import sys
import typing

from hydra.core.config_store import ConfigStore
from omegaconf import DictConfig, OmegaConf

from flockrl.app.config import APP_CONFIGS, SCHEMAS, help, schema_cache
from flockrl.app.config.algorithm_schemas import AlgorithmConfig
from flockrl.errors import BadInput
from flockrl.learn.algorithms import plugin_algorithms
from flockrl.sim.plugins import load_plugin, scenario_entry_points


def register_configs(cached: bool = False, quiet: bool = False) -> dict[str, str]:
    """Store the schemas and the installed scenarios' configs (``cached``: from the schema cache,
    importing no plugin); returns the plugins that failed to import (name -> error), each said on
    stderr unless ``quiet`` (a job says them once it knows its scenario: see flockrl.app.cli)."""
    for name, resolver in help.RESOLVERS.items():
        OmegaConf.register_new_resolver(name, resolver, replace=True)
    cs = ConfigStore.instance()
    for schema in SCHEMAS:  # at the root, not a group: kept out of --help's groups
        cs.store(name=schema.__name__, node=schema)
    for schema in APP_CONFIGS.values():
        cs.store(name=schema.__name__, node=_with_open_dicts(schema))
    configs, broken = schema_cache.scenario_configs(_scenario_class, cached)
    for name, err in broken.items():
        if not quiet:
            print(f"flockrl: {err}", file=sys.stderr)
        cs.store(group="scenario", name=name, node={"name": name})
    for name, config in configs.items():
        if not (dataclasses.is_dataclass(config) and "name" in {f.name for f in dataclasses.fields(config)}):
            ep = scenario_entry_points()[name]
            raise BadInput(f"scenario plugin {name!r} ({ep.value}): its Config must be a ScenarioConfig dataclass")
        # The entry point's name is the scenario's one name: the config node carries it.
        cs.store(group="scenario", name=name, node=dataclasses.replace(config(), name=name))
    if not cached:  # an algorithm plugin's module imports torch: its options are there for a run, not --help
        for name in plugin_algorithms():
            cs.store(group="algorithm", name=name, node=_algorithm_config(name))
    return broken


def _algorithm_config(name: str):
    """An algorithm plugin's ``Config`` (an AlgorithmConfig dataclass), named by its entry point."""
    from flockrl.learn.algorithms import algorithm_class

    cls = algorithm_class(name)
    config = getattr(cls, "Config", None)
    if not (isinstance(config, type) and issubclass(config, AlgorithmConfig) and dataclasses.is_dataclass(config)):
        raise BadInput(
            f"algorithm plugin {name!r} ({plugin_algorithms()[name].value}): its Config must be a dataclass "
            "deriving from flockrl.app.config.algorithm_schemas.AlgorithmConfig"
        )
    return dataclasses.replace(config(), name=name)


def _with_open_dicts(schema: type) -> DictConfig:
    """An app's config schema whose dict options (``fly.kill_at``, ``eval.scenario``) take new keys
    on the command line: Hydra merges ``fly.kill_at={3:40}`` into the option, and a closed dict
    would refuse the key 3."""
    node = OmegaConf.structured(schema)
    for name, section in typing.get_type_hints(schema).items():
        if not dataclasses.is_dataclass(section) or name.isupper():
            continue
        dicts = [key for key, kind in typing.get_type_hints(section).items() if typing.get_origin(kind) is dict]
        if dicts:
            part = OmegaConf.structured(section)
            for key in dicts:
                part[key] = {}
                OmegaConf.set_struct(part[key], False)
            node[name] = part
    return node


def _scenario_class(name: str) -> type:
    load_plugin(name)  # the plugin alone first: one that cannot be imported costs no torch
    from flockrl.sim.scenario import load_scenario_class

    return load_scenario_class(name)


def say_broken(broken: dict[str, str], chosen: str | None = None) -> None:
    """Each plugin that failed to import, in one line on stderr, but the ``chosen`` one: a run of
    that scenario ends with its error instead."""
    for name, err in broken.items():
        if name != chosen:
            print(f"flockrl: {err}", file=sys.stderr)


def refuse_broken(broken: dict[str, str], argv: list[str]) -> None:
    """A command line that chooses a plugin that failed to import ends here, with its error in one
    line and exit status 2 (Hydra could not compose that scenario's options: its own message would
    hide the cause)."""
    chosen = [arg.split("=", 1)[1] for arg in argv if arg.startswith("scenario=")]
    if chosen and chosen[-1] in broken:
        say_broken(broken, chosen[-1])
        print(f"flockrl: error: {broken[chosen[-1]]}", file=sys.stderr)
        sys.exit(2)
