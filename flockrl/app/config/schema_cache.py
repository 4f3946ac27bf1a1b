"""The scenario plugins' config schemas, cached so that reading the apps' config (``--help``,
tab completion, ``--cfg``) imports no plugin, and so no torch.

The cache is one JSON file per Python environment (``$FLOCKRL_CACHE_DIR``, else
``$XDG_CACHE_HOME/flockrl`` or ``~/.cache/flockrl``). Per entry point it holds the ``Config``
dataclass's fields (name, type, default, description) and what they were read from: the entry
point's value, its distribution's name and version, where its top-level package is found, and
the size and mtime of every loaded source file of the packages that define the plugin and each
class its ``Config`` inherits from. An entry is used only while all of these match; else the
plugin is imported and its entry written anew. A plugin that fails to import is never cached:
it is tried, and reported by name, every time. A ``Config`` with a field type the cache cannot
write (an Enum, a nested dataclass) is imported every time too.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.util
import json
import os
import sys
import types
import typing
from collections.abc import Callable
from importlib.metadata import EntryPoint
from pathlib import Path
from typing import Any

from flockrl.app.config.fielddocs import class_doc, field_docs
from flockrl.sim.plugins import scenario_entry_points

CACHE_FORMAT = 1
_TYPES = {"int": int, "float": float, "str": str, "bool": bool, "bytes": bytes, "Path": Path, "Any": Any}


def scenario_configs(load: Callable[[str], type], cached: bool) -> tuple[dict[str, type], dict[str, str]]:
    """Every installed scenario's ``Config`` dataclass by name, and the plugins that failed to
    import (name -> error).

    ``load(name)`` imports a plugin's scenario class. With ``cached``, a plugin whose cache entry
    is fresh is not imported: its ``Config`` is a stand-in dataclass with the same fields, types,
    defaults and descriptions (for reading the config, not for running). Stale or missing
    entries are written anew either way.
    """
    path = cache_path()
    entries = _read(path)
    configs, broken, fresh = {}, {}, {}
    for name, ep in sorted(scenario_entry_points().items()):
        entry = entries.get(name)
        if entry is not None and _is_fresh(entry, ep):
            fresh[name] = entry
            if cached:
                configs[name] = _stand_in(entry)
                continue
        try:
            configs[name] = load(name).Config
        except Exception as err:  # noqa: BLE001 - one bad plugin must not take the others down
            broken[name] = str(err)
            fresh.pop(name, None)  # never cached: a plugin that cannot be imported is tried each time
            continue
        if name not in fresh:
            fresh[name] = _describe(ep, configs[name])
    fresh = {name: entry for name, entry in fresh.items() if entry is not None}
    if fresh != entries:
        _write(path, fresh)
    return configs, broken


def cache_root() -> Path:
    """flockrl's cache directory: ``$FLOCKRL_CACHE_DIR``, else ``$XDG_CACHE_HOME/flockrl`` or ``~/.cache/flockrl``."""
    root = os.environ.get("FLOCKRL_CACHE_DIR")
    if root is None:
        root = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "flockrl"
    return Path(root)


def cache_path() -> Path:
    """This environment's cache file (environments differ in their plugins)."""
    env = hashlib.sha256(sys.prefix.encode()).hexdigest()[:16]
    return cache_root() / f"scenario-schemas-{env}.json"


# ---------------------------------------------------------------------------------- the entries
def _describe(ep: EntryPoint, config: type) -> dict | None:
    """The cache entry of ``ep``, whose scenario's Config is ``config`` (None: not cacheable)."""
    try:
        hints = typing.get_type_hints(config)
        docs = field_docs(config)
        fields = [
            {"name": f.name, "type": _encode(hints[f.name]), "default": _default(f), "doc": docs[f.name]}
            for f in dataclasses.fields(config)
        ]
        json.dumps(fields)
    except Exception:  # noqa: BLE001 - a type or default the cache cannot hold: imported each time
        return None
    packages = {_top(ep.module)} | {_top(c.__module__) for c in config.__mro__ if c is not object}
    return {
        "entry_point": ep.value,
        "distribution": _distribution(ep),
        "origin": _origin(ep.module),
        "files": {
            file: _stamp(file)
            for module, file in sorted((m, getattr(mod, "__file__", None)) for m, mod in list(sys.modules.items()))
            if file and _top(module) in packages
        },
        "class": config.__name__,
        "doc": class_doc(config),
        "fields": fields,
    }


def _is_fresh(entry: dict, ep: EntryPoint) -> bool:
    return (
        entry["entry_point"] == ep.value
        and entry["distribution"] == _distribution(ep)
        and entry["origin"] == _origin(ep.module)
        and all(_stamp(file) == stamp for file, stamp in entry["files"].items())
    )


def _stand_in(entry: dict) -> type:
    """A dataclass with the cached Config's fields, types, defaults and descriptions."""
    fields = []
    for f in entry["fields"]:
        default, meta = f["default"], {"doc": f["doc"]}
        if isinstance(default, (list, dict)):  # a fresh copy per instance, as a default_factory gives
            spec = dataclasses.field(default_factory=lambda d=default: json.loads(json.dumps(d)), metadata=meta)
        else:
            spec = dataclasses.field(default=default, metadata=meta)
        fields.append((f["name"], _decode(f["type"]), spec))
    cls = dataclasses.make_dataclass(entry["class"], fields)
    cls.__module__, cls.__doc__ = __name__, entry["doc"] or None
    return cls


def _distribution(ep: EntryPoint) -> str | None:
    dist = ep.dist
    return None if dist is None else f"{dist.name} {dist.version}"


def _origin(module: str) -> str | None:
    """Where the top-level package of ``module`` is found (found, not imported)."""
    try:
        spec = importlib.util.find_spec(_top(module))
    except (ImportError, ValueError):
        return None
    return None if spec is None else (spec.origin or str(list(spec.submodule_search_locations or [])))


def _top(module: str) -> str:
    return module.partition(".")[0]


def _stamp(file: str) -> list[int] | None:
    try:
        stat = os.stat(file)
    except OSError:
        return None
    return [stat.st_mtime_ns, stat.st_size]


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    raise ValueError(f"field {f.name} has no default")


def _encode(kind: Any) -> Any:
    """A field type as JSON: 'int', ['optional', 'float'], ['list', 'int'], ['dict', 'str', 'Any']."""
    for name, known in _TYPES.items():
        if kind is known:
            return name
    origin, args = typing.get_origin(kind), typing.get_args(kind)
    if origin in (typing.Union, types.UnionType) and len(args) == 2 and type(None) in args:
        return ["optional", _encode(next(a for a in args if a is not type(None)))]
    if kind is list or origin is list:
        return ["list", _encode(args[0]) if args else "Any"]
    if kind is dict or origin is dict:
        return ["dict", *(_encode(a) for a in args or (Any, Any))]
    raise TypeError(f"no cache form for {kind!r}")


def _decode(kind: Any) -> Any:
    if isinstance(kind, str):
        return _TYPES[kind]
    form, *args = kind
    if form == "optional":
        return typing.Optional[_decode(args[0])]
    if form == "list":
        return list[_decode(args[0])]
    return dict[_decode(args[0]), _decode(args[1])]


# ------------------------------------------------------------------------------------ the file
def _read(path: Path) -> dict:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return data.get("entries", {}) if data.get("format") == CACHE_FORMAT else {}


def _write(path: Path, entries: dict) -> None:
    """Replace the cache file whole (a reader never sees half of it); a cache that cannot be
    written is said once per call and costs only speed."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
        tmp.write_text(json.dumps({"format": CACHE_FORMAT, "entries": entries}, indent=1))
        os.replace(tmp, path)
    except OSError as err:
        print(f"flockrl: cannot write the scenario schema cache {path}: {err}", file=sys.stderr)
