"""The command line's own checks: options the app, or the algorithm chosen, does not read (they
would be silently ignored), keys no schema has, a group's ``name`` (the option chosen names it),
booleans OmegaConf would read loosely; each group's ``name`` from the option Hydra chose; and
whether Hydra only reads the config for the arguments given. Torch-free.

What an app reads is its config's sections (:data:`~flockrl.app.config.APP_CONFIGS`), narrowed by
its ``READS``; what an algorithm reads outside ``algorithm.*`` is its schema's ``READS``
(:mod:`flockrl.app.config.algorithm_schemas`). :func:`refuse_unread` is the one rule over both.
"""

from __future__ import annotations

import dataclasses
import functools
from importlib.resources import files

import yaml
from hydra._internal.utils import get_args_parser
from hydra.core.override_parser.overrides_parser import OverridesParser
from omegaconf import DictConfig, OmegaConf

from flockrl.app.config import APP_CONFIGS, FOLLOWS, SCHEMAS, unknown_keys
from flockrl.app.config.comparison import flatten
from flockrl.errors import BadInput

#: What each app runs (its module in flockrl.app, and its primary config in conf/).
APPS = {
    "train": ("train_app", "train"),
    "evaluate": ("eval_app", "eval"),
    "export": ("export_app", "export"),
    "fly": ("fly_app", "fly"),
}
APP_NAMES = {"train": "flockrl-train", "evaluate": "flockrl-eval", "export": "flockrl-export", "fly": "flockrl-fly"}
#: The groups whose option names itself (``name``, filled from the option chosen: :func:`name_groups`).
NAMED_GROUPS = ("scenario", "policy", "algorithm", "expert", "comms", "collector", "record", "logger", "viewer")
#: Command-line keys every app takes: Hydra's own, and the presets.
EVERY_APP = ("hydra", "experiment")


def typed(overrides: list[str]) -> list[tuple[str, str | None]]:
    """The ``(key, value)`` of each override as typed (``+``/``~`` dropped; a sweep gives one pair per
    value; a deletion's value is None: any), in Hydra's own grammar; [] where Hydra cannot parse them
    (it says why itself)."""
    try:
        parsed = OverridesParser.create().parse_overrides(overrides)
    except Exception:  # noqa: BLE001 - Hydra's own message follows, when it composes
        return []
    pairs = []
    for override in parsed:
        key = override.key_or_group
        if override.is_delete() or override.value() is None:
            pairs.append((key, None))
        elif override.is_sweep_override():
            pairs += [(key, value) for value in override.sweep_string_iterator()]
        else:
            pairs.append((key, override.get_value_element_as_str()))
    return pairs


def reads(entries: tuple[str, ...], key: str, value: str | None) -> bool:
    """Whether ``entries`` (a ``READS``: sections, options, ``option=value``) read ``key`` set to
    ``value`` (None: at some value)."""
    for entry in entries:
        name, restricted, only = entry.partition("=")
        if (key == name or key.startswith(name + ".")) and (not restricted or value is None or value == only):
            return True
    return False


def app_reads(task: str) -> tuple[str, ...]:
    """What the app ``task`` reads: its config's ``READS``, or every section it composes."""
    schema = APP_CONFIGS[task]
    return schema.READS or tuple(f.name for f in dataclasses.fields(schema))


@functools.cache
def algorithm_schemas() -> dict[str, type]:
    """Each ``algorithm=`` option (conf/algorithm/*.yaml) and its schema class (the ``/Class@_here_``
    of its defaults)."""
    by_name = {schema.__name__: schema for schema in SCHEMAS}
    found = {}
    for path in sorted(files("flockrl_conf").joinpath("algorithm").iterdir(), key=lambda p: p.name):
        if path.name.endswith(".yaml"):
            defaults = _conf("algorithm", path.name.removesuffix(".yaml")).get("defaults", [])
            schema = next((d[1:].split("@")[0] for d in defaults if isinstance(d, str) and d.startswith("/")), None)
            if schema in by_name:
                found[path.name.removesuffix(".yaml")] = by_name[schema]
    return found


def algorithm_reads(schema: type) -> tuple[str, ...] | None:
    """What outside ``algorithm.*`` an algorithm's schema reads (its ``READS``); None: all of it."""
    return getattr(schema, "READS", None)


def refuse_unread(task: str, overrides: list[tuple[str, str | None]], algorithm: str | None = None) -> None:
    """Refuse (BadInput, naming who reads it) each option set that the app ``task`` does not read,
    or that the chosen ``algorithm`` (its option's name) does not read where some algorithm's
    ``READS`` speaks of it; and a group's ``name``, which the option chosen gives."""
    schemas = algorithm_schemas()
    for key, value in overrides:
        setting = key if value is None else f"{key}={value}"
        section = key.split(".", 1)[0]
        if section in EVERY_APP or key.startswith("hydra/"):
            continue
        if section in NAMED_GROUPS and key == f"{section}.name":
            raise BadInput(
                f"{setting} is not allowed: {key} is the name of the {section} option chosen (choose one with "
                f"{section}={value or 'OPTION'})"
            )
        if value is not None and "." not in key and _reads_part_of(task, key):
            _refuse_unread_choice(task, key, value, algorithm)
            continue
        if not reads(app_reads(task), key, value):
            others = [APP_NAMES[t] for t in APPS if t != task and reads(app_reads(t), key, value)]
            if not others:
                raise BadInput(
                    f"{setting} is not allowed: there is no option {key} ({APP_NAMES[task]} --help lists them)"
                )
            parts = [e for e in app_reads(task) if e.startswith(key + ".")]
            read = f"reads {' and '.join(parts)} only" if parts else f"does not read {key}"
            raise BadInput(
                f"{setting} is not allowed: {APP_NAMES[task]} {read}; {_readers(others)} "
                f"({APP_NAMES[task]} --help lists what it reads)"
            )
        chosen = schemas.get(algorithm)
        if chosen is None or algorithm_reads(chosen) is None:
            continue
        told = [e for s in schemas.values() for e in algorithm_reads(s) or ()]
        if _speaks_of(told, key) and not reads(algorithm_reads(chosen), key, value):
            others = [
                f"algorithm={n}"
                for n, s in schemas.items()
                if n != algorithm and (algorithm_reads(s) is None or reads(algorithm_reads(s), key, value))
            ]
            values = [e.partition("=")[2] for e in algorithm_reads(chosen) if e.partition("=")[0] == key]
            leaf = key.rsplit(".", 1)[-1]
            own = (
                f"its own is algorithm.{leaf}"
                if key != f"algorithm.{leaf}" and leaf in {f.name for f in dataclasses.fields(chosen)}
                else f"its own options are algorithm.*: flockrl-train algorithm={algorithm} --help"
            )
            raise BadInput(
                f"{setting} is not allowed: algorithm={algorithm} "
                + (f"reads {key}={' or '.join(values)} only" if values else "does not read it")
                + (f"; {_readers(others)}" if others else "")
                + f" ({own})"
            )


def _reads_part_of(task: str, group: str) -> bool:
    """Whether the app ``task`` reads some options of ``group``, not all."""
    return not reads(app_reads(task), group, None) and any(e.startswith(group + ".") for e in app_reads(task))


def _refuse_unread_choice(task: str, group: str, option: str, algorithm: str | None) -> None:
    """A group option chosen for an app that reads part of the group (flockrl-fly: ``record.enabled``)
    is refused for what it sets that the app does not read and the app's default option sets otherwise
    (``record=off`` sets record.enabled only; ``record=sweep`` sets record.every, which a flight ignores)."""
    default = _default_option(group)
    chosen, before = group_settings(group, option), group_settings(group, default) if default else {}
    changed = [(f"{group}.{k}", v) for k, v in chosen.items() if before.get(k) != v]
    try:
        refuse_unread(task, changed, algorithm)
    except BadInput as err:
        setting, _, reason = str(err).partition(" is not allowed: ")
        raise BadInput(f"{group}={option} is not allowed: it sets {setting}, and {reason}") from None


def _default_option(group: str) -> str | None:
    """The option of ``group`` that conf/config.yaml's defaults choose (None: none)."""
    defaults = _conf("config").get("defaults", [])
    return next((str(d[group]) for d in defaults if isinstance(d, dict) and group in d), None)


def group_settings(group: str, option: str) -> dict[str, str]:
    """What ``conf/<group>/<option>.yaml`` sets, with the options of its group it builds on
    (``record=off`` builds on ``all``), as flat keys and command-line values; {} for no such file
    (Hydra says so itself)."""
    data = _conf(group, option)
    found = {}
    for entry in data.pop("defaults", []):
        if isinstance(entry, str) and entry != "_self_" and not entry.startswith("/"):
            found |= group_settings(group, entry)
    return found | {key: _text(value) for key, value in flatten(data).items()}


def refuse_unread_settings(task: str, overrides: list[str], algorithm: str | None = None) -> None:
    """:func:`refuse_unread` over what a command line sets: its ``overrides``, and what each preset
    it chooses (``experiment=NAME``) sets, said as that preset's."""
    pairs = typed(overrides)
    refuse_unread(task, pairs, algorithm)
    for key, value in pairs:
        if key == "experiment" and value not in (None, "null"):
            try:
                refuse_unread(task, preset_settings(value), algorithm)
            except BadInput as err:
                raise BadInput(f"experiment={value}: {err}") from None


def preset_settings(name: str) -> list[tuple[str, str | None]]:
    """What the preset ``conf/experiment/<name>.yaml`` sets, with the presets it builds on, as
    ``(key, value)`` pairs (a group it overrides: ``(group, option)``; Hydra's own keys left out);
    [] for no such preset (Hydra says so itself)."""
    data = _conf("experiment", name)
    pairs = []
    for entry in data.pop("defaults", []):
        if isinstance(entry, str) and entry != "_self_":
            pairs += preset_settings(entry)
        elif isinstance(entry, dict):
            pairs += [(group.removeprefix("override ").strip("/"), _text(option)) for group, option in entry.items()]
    data.pop("hydra", None)
    return pairs + [(key, _text(value)) for key, value in flatten(data).items()]


def _conf(*parts: str) -> dict:
    """The YAML file ``conf/<parts>.yaml`` (``_conf("record", "off")``), read; {} where there is none."""
    path = files("flockrl_conf").joinpath(*parts[:-1], f"{parts[-1]}.yaml")
    return (yaml.safe_load(path.read_text()) or {}) if path.is_file() else {}


def _text(value) -> str:
    """A YAML value as the command line writes it (null, true, [0, 300])."""
    return yaml.safe_dump(value, default_flow_style=True).strip().removesuffix("...").strip()


def is_read(task: str, key: str, value: str | None = None, algorithm: str | None = None) -> bool:
    """Whether :func:`refuse_unread` lets the app ``task`` (training by ``algorithm``) set ``key`` to
    ``value`` (None: to some value)."""
    try:
        refuse_unread(task, [(key, value)], algorithm)
    except BadInput:
        return False
    return True


def _speaks_of(entries: list[str], key: str) -> bool:
    """Whether some entry names ``key`` or a section it is in."""
    return any(n == key or key.startswith(n + ".") for n in (entry.partition("=")[0] for entry in entries))


def _readers(names: list[str]) -> str:
    return f"{', '.join(names)} {'does' if len(names) == 1 else 'do'}"


def follow_overrides(cfg: DictConfig, overrides: list[tuple[str, str | None]], config_name: str) -> DictConfig:
    """``cfg`` with each option that follows others (:data:`~flockrl.app.config.FOLLOWS`) back at the
    app's default where the command line sets an option it follows and not the option itself: a
    preset's ``eval.snapshot_steps: [0, 300]`` is for its own 1000-step episodes, not for
    ``eval.steps=100``."""
    typed_keys = {key for key, _ in overrides}
    defaults = None
    for option, leaders in FOLLOWS.items():
        if any(k == option or k.startswith(option + ".") for k in typed_keys) or not typed_keys & set(leaders):
            continue
        defaults = defaults if defaults is not None else compose_app(config_name)
        default = OmegaConf.select(defaults, option)
        if OmegaConf.select(cfg, option) != default:
            OmegaConf.update(cfg, option, default, merge=False)
    return cfg


def name_groups(cfg: DictConfig, choices: dict) -> DictConfig:
    """``cfg`` with each named group's ``name`` the option Hydra chose (``choices``: its runtime
    choices), as every run records it."""
    for group in NAMED_GROUPS:
        if choices.get(group) is not None and group in cfg:
            cfg[group].name = choices[group]
    return cfg


def compose_app(config_name: str, overrides: list[str] = ()) -> DictConfig:
    """An app's config composed by Hydra's compose API (in an initialized Hydra), its groups named
    as a run names them (:func:`name_groups`)."""
    from hydra import compose
    from omegaconf import open_dict

    cfg = compose(config_name=config_name, overrides=list(overrides), return_hydra_config=True)
    choices = dict(cfg.hydra.runtime.choices)
    with open_dict(cfg):
        del cfg["hydra"]
    return name_groups(cfg, choices)


def check_command_line(cfg: DictConfig, task: str, overrides: list[str], choices: dict) -> None:
    """Refuse what the app or its algorithm does not read, set on the command line or by its
    presets (:func:`refuse_unread_settings`), keys no schema has and a boolean written loosely."""
    refuse_unread_settings(task, overrides, choices.get("algorithm"))
    unknown = unknown_keys(cfg)
    if unknown:
        key = unknown[0]
        raise BadInput(
            f"{key}={OmegaConf.select(cfg, key)!r} is not allowed: there is no option {key} ({APP_NAMES[task]} "
            "--help lists them)"
        )
    for override in overrides:
        key, _, value = override.lstrip("+~").partition("=")
        node = OmegaConf.select(cfg, key, default=None, throw_on_missing=False)
        if isinstance(node, bool) and value.lower() not in ("true", "false"):  # OmegaConf reads 2 as true
            raise BadInput(f"{override} is not allowed: expected {key}=true or {key}=false")


def reads_config_only(argv: list[str]) -> bool:
    """Whether Hydra only reads the config for these arguments (--help, --hydra-help, --cfg,
    --info, --shell-completion), as Hydra's own argument parser reads them."""
    args = _arguments(argv)
    return args is not None and bool(args.help or args.hydra_help or args.cfg or args.info or args.shell_completion)


def command_line_overrides(argv: list[str]) -> list[str]:
    """The overrides of a command line (``argv`` without the program), as Hydra's parser reads them
    (none for tab completion: its words, ``query=bash``, are no overrides)."""
    args = _arguments(argv)
    return [] if args is None or args.shell_completion else list(args.overrides)


def _arguments(argv: list[str]):
    """``argv`` as Hydra's own argument parser reads it; None for arguments it refuses (Hydra says so
    itself, after a full registration)."""

    def refuse(message: str):
        raise ValueError(message)

    parser = get_args_parser()
    parser.error = refuse
    try:
        return parser.parse_known_args(argv)[0]
    except ValueError:
        return None
