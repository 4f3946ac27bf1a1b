"""Each app's ``--help``: the config groups and every option the app (and the algorithm chosen)
reads, by :func:`flockrl.app.config.command_line.is_read`, grouped by config group, with its current
value (the command line's overrides applied) and its description; a group's ``name`` is no
option (the option chosen is its name).

A field's description is its ``metadata["doc"]`` where it has one, else the comment after it
in the source of the nearest class (in the method resolution order) that declares it with a
comment: ``radius: float = 1.0  # R: communication and sensing radius (m)``. A group's
description is its option's dataclass docstring. The groups and the options are the resolvers
``${flockrl.groups:}`` and ``${flockrl.options:}`` of the help template
(``conf/hydra/help/flockrl.yaml``), so Hydra's own help machinery (``hydra.help.*`` overrides)
keeps working.

Torch-free: --help reads only the config.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from omegaconf import DictConfig, OmegaConf

from flockrl.app.config.command_line import APP_NAMES, is_read
from flockrl.app.config.fielddocs import class_doc, field_docs

KEY_WIDTH = 34  # the value column: descriptions start here, or after a longer key=value


def options(*, _root_: DictConfig) -> str:
    """The resolver ``${flockrl.options:}``: the options the app (and its algorithm) reads, as help text."""
    choices = {k: v for k, v in _root_.hydra.runtime.choices.items() if not k.startswith("hydra/")}
    task = next(t for t, name in APP_NAMES.items() if name == _root_.hydra.job.name)
    algorithm = choices.get("algorithm")
    about = field_docs(OmegaConf.get_type(_root_))
    written = OmegaConf.to_container(_root_, resolve=False)  # values as written: ???, ${...}
    sections, loose = [], []
    for key, value in written.items():
        schema = OmegaConf.get_type(_root_, key)
        if key == "hydra":
            continue
        if not dataclasses.is_dataclass(schema):
            if is_read(task, key, algorithm=algorithm):
                loose.append(_line(key, _flow(value), about.get(key, "")))
            continue
        title = f"{key}={choices[key]}" if key in choices else key
        doc = class_doc(schema).removeprefix(f"{title}:").strip() or about.get(key, "")
        docs = field_docs(schema)
        lines = [
            _line(f"{key}.{field}", _flow(v), docs.get(field, ""))
            for field, v in value.items()
            if field != "name" and is_read(task, f"{key}.{field}", algorithm=algorithm)
        ]
        if lines or (key in choices and is_read(task, key, algorithm=algorithm)):  # expert: a choice alone
            sections.append("\n".join([f"{title}: {doc}" if doc else title, *lines]))
    sections.append("\n".join(["top level:", *loose]))
    # Hydra's help template is a string.Template: a '$' of ours must not start a placeholder.
    return "\n\n".join(sections).replace("$", "$$")


def groups(*, _root_: DictConfig) -> str:
    """The resolver ``${flockrl.groups:}``: the config groups the app (and its algorithm) reads, and
    the options of each (Hydra's ``$APP_CONFIG_GROUPS`` lists every group of every app)."""
    from hydra.core.global_hydra import GlobalHydra

    choices = {k: v for k, v in _root_.hydra.runtime.choices.items() if not k.startswith("hydra/")}
    task = next(t for t, name in APP_NAMES.items() if name == _root_.hydra.job.name)
    loader = GlobalHydra.instance().config_loader()
    return "\n".join(
        f"{group}: {', '.join(loader.get_group_options(group))}"
        for group in sorted(choices)
        if is_read(task, group, algorithm=choices.get("algorithm"))
    )


def _line(key: str, value: str, doc: str) -> str:
    setting = f"  {key}={value}"
    return f"{setting:<{KEY_WIDTH}}  {doc}" if doc else setting


def _flow(value: Any) -> str:
    """A value as it is written on the command line: null, true, [32, 32], {v_init: 1}."""
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {_flow(v)}" for k, v in value.items()) + "}"
    if isinstance(value, list):
        return "[" + ", ".join(_flow(v) for v in value) + "]"
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    return str(value)


#: The help template's resolvers (conf/hydra/help/flockrl.yaml), registered by flockrl.app.config.config_store.
RESOLVERS = {"flockrl.groups": groups, "flockrl.options": options}
