"""``flockrl-train --help`` and ``flockrl-eval --help``: every option, grouped by config group,
with its current value (the command line's overrides applied) and its description.

A field's description is its ``metadata["doc"]`` where it has one, else the comment after it
in the source of the nearest class (in the method resolution order) that declares it with a
comment: ``radius: float = 1.0  # R: communication and sensing radius (m)``. A group's
description is its option's dataclass docstring. The options list is the resolver
``${flockrl.options:}`` of the help template (``conf/hydra/help/flockrl.yaml``), so Hydra's
own help machinery ($APP_CONFIG_GROUPS, ``hydra.help.*`` overrides) keeps working.

Torch-free: --help reads only the config.
"""

from __future__ import annotations

import dataclasses
from typing import Any

from omegaconf import DictConfig, OmegaConf

from flockrl.app.config import AppConfig
from flockrl.app.fielddocs import class_doc, field_docs

RESOLVER = "flockrl.options"
KEY_WIDTH = 34  # the value column: descriptions start here, or after a longer key=value


def options(*, _root_: DictConfig) -> str:
    """The resolver ``${flockrl.options:}``: the app config's options as help text."""
    choices = {k: v for k, v in _root_.hydra.runtime.choices.items() if not k.startswith("hydra/")}
    about = field_docs(AppConfig)
    written = OmegaConf.to_container(_root_, resolve=False)  # values as written: ???, ${...}
    sections, loose = [], []
    for key, value in written.items():
        schema = OmegaConf.get_type(_root_, key)
        if key == "hydra":
            continue
        if not dataclasses.is_dataclass(schema):
            loose.append(_line(key, _flow(value), about.get(key, "")))
            continue
        title = f"{key}={choices[key]}" if key in choices else key
        doc = class_doc(schema).removeprefix(f"{title}:").strip() or about.get(key, "")
        docs = field_docs(schema)
        lines = [f"{title}: {doc}" if doc else title]
        lines += [_line(f"{key}.{field}", _flow(v), docs.get(field, "")) for field, v in value.items()]
        sections.append("\n".join(lines))
    sections.append("\n".join(["top level:", *loose]))
    # Hydra's help template is a string.Template: a '$' of ours must not start a placeholder.
    return "\n\n".join(sections).replace("$", "$$")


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
