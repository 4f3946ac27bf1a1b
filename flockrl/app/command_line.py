"""The command line's own checks: keys no schema has, options of another app (they would be
silently ignored), a group's ``name`` other than the option chosen, booleans OmegaConf would read
loosely; and whether Hydra only reads the config for the arguments given. Torch-free.
"""

from __future__ import annotations

from hydra._internal.utils import get_args_parser
from omegaconf import DictConfig, OmegaConf

from flockrl.app.config import unknown_keys
from flockrl.errors import BadInput

#: What each app runs (its module in flockrl.app, and its primary config in conf/).
APPS = {
    "train": ("train_app", "train"),
    "evaluate": ("eval_app", "eval"),
    "export": ("export_app", "export"),
    "fly": ("fly_app", "fly"),
}
#: The groups whose option names itself (``name``): it must be the option chosen.
NAMED_GROUPS = ("scenario", "policy", "algorithm", "expert", "comms", "collector", "record", "logger", "viewer")
#: Options only the other apps read: set for this one, they would be silently ignored.
OTHER_APP = {
    "train": ("checkpoint", "export", "fly"),
    "evaluate": ("trainer", "collector", "algorithm", "archive", "export", "fly"),
    "export": ("trainer", "collector", "algorithm", "archive", "fly"),
    "fly": ("trainer", "collector", "algorithm", "archive", "export"),
}
APP_NAMES = {"train": "flockrl-train", "evaluate": "flockrl-eval", "export": "flockrl-export", "fly": "flockrl-fly"}


def check_command_line(cfg: DictConfig, task: str, overrides: list[str], choices: dict) -> None:
    """Refuse keys no schema has, options of the other app and a group's ``name`` other than its option's."""
    unknown = unknown_keys(cfg)
    if unknown:
        key = unknown[0]
        raise BadInput(
            f"{key}={OmegaConf.select(cfg, key)!r} is not allowed: there is no option {key} (flockrl-train --help "
            "lists them)"
        )
    for override in overrides:
        key, _, value = override.partition("=")
        node = OmegaConf.select(cfg, key, default=None, throw_on_missing=False)
        if isinstance(node, bool) and value.lower() not in ("true", "false"):  # OmegaConf reads 2 as true
            raise BadInput(f"{override} is not allowed: expected {key}=true or {key}=false")
        group = key.split(".", 1)[0].split("@", 1)[0]
        if group in OTHER_APP[task] and value != "null":
            others = ", ".join(APP_NAMES[t] for t in APP_NAMES if t != task and group not in OTHER_APP[t])
            raise BadInput(
                f"{override} is not allowed: {key} is an option of {others}, which {APP_NAMES[task]} ignores"
            )
    for group in NAMED_GROUPS:
        name, chosen = OmegaConf.select(cfg, f"{group}.name"), choices.get(group)
        if chosen is not None and name != chosen:
            raise BadInput(
                f"{group}.name={name!r} is not allowed: expected the name of the chosen {group} option, {chosen!r} "
                f"(choose another with {group}=NAME)"
            )


def reads_config_only(argv: list[str]) -> bool:
    """Whether Hydra only reads the config for these arguments (--help, --hydra-help, --cfg,
    --info, --shell-completion), as Hydra's own argument parser reads them."""

    def refuse(message: str):
        raise ValueError(message)

    parser = get_args_parser()
    parser.error = refuse  # bad arguments: Hydra says so itself, after a full registration
    try:
        args, _ = parser.parse_known_args(argv)
    except ValueError:
        return False
    return bool(args.help or args.hydra_help or args.cfg or args.info or args.shell_completion)
