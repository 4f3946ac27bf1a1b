"""The console scripts ``flockrl-train`` and ``flockrl-eval``: Hydra reads the config, the command
line is checked, a :class:`~flockrl.app.factory.Run` is made from it, and the app runs.

    flockrl-train                                # the paper's method at its defaults
    flockrl-train experiment=reference           # the original code's protocol
    flockrl-train -m policy.K=1,2,3,4            # one run per K under outputs/multirun/
    flockrl-eval checkpoint=outputs/runs/.../checkpoint.pt scenario=leaders scenario.v_init=2
    flockrl-eval policy=local_expert scenario.radius=2

Bad input ends an app with a one-line ``flockrl: error: ...`` (or Hydra's message, for a wrong
type or key) and exit status 2; so does an option of the other app, or one no app has
(``+foo=1``). The heavy modules (torch, TorchRL) are imported only once the config has been
read: a command that only reads the config (--help, --cfg, --info, tab completion) imports none
of them, taking the scenario plugins' config schemas from their cache (flockrl.app.schema_cache).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import hydra
from hydra._internal.utils import get_args_parser
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from flockrl.app.config import unknown_keys
from flockrl.app.store import register_configs
from flockrl.errors import BadInput

# Hydra 1.3 deep-copies its config repository, and with it the ConfigStore singleton and every
# node stored there, for each config group it lists (about 85 copies for one --help). The deep
# copy of a singleton is the singleton itself (what Hydra's upstream fix amounts to).
ConfigStore.__deepcopy__ = lambda self, memo: self

#: Options only the other app reads: set for this one, they would be silently ignored.
OTHER_APP = {"train": ("checkpoint",), "evaluate": ("trainer", "collector", "archive", "algorithm")}
APP_NAMES = {"train": "flockrl-train", "evaluate": "flockrl-eval"}
#: The groups whose option names itself (``name``): it must be the option chosen.
NAMED_GROUPS = ("scenario", "policy", "algorithm", "expert", "comms", "collector", "record", "logger")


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
            other = APP_NAMES["train" if task == "evaluate" else "evaluate"]
            raise BadInput(f"{override} is not allowed: {key} is an option of {other}, which {APP_NAMES[task]} ignores")
    for group in NAMED_GROUPS:
        name, chosen = OmegaConf.select(cfg, f"{group}.name"), choices.get(group)
        if chosen is not None and name != chosen:
            raise BadInput(
                f"{group}.name={name!r} is not allowed: expected the name of the chosen {group} option, {chosen!r} "
                f"(choose another with {group}=NAME)"
            )


def make_run(cfg: DictConfig, task: str):
    """The Run of this job, from its config and its command line."""
    from flockrl.app import eval_app, loggers
    from flockrl.app.factory import Run

    hydra_cfg = HydraConfig.get()
    overrides = [o.lstrip("+~") for o in hydra_cfg.overrides.task]
    check_command_line(cfg, task, overrides, dict(hydra_cfg.runtime.choices))
    loggers.check(cfg.logger)  # a tracker that cannot be had fails before the run's modules load
    asked = frozenset(o.split("=", 1)[0].split(".", 1)[1] for o in overrides if o.startswith("policy."))
    jobs = OmegaConf.select(hydra_cfg, "launcher.n_jobs", default=None)
    if jobs is not None and jobs < 1:  # joblib's -1: as many jobs as cores
        jobs = os.cpu_count()
    checkpoint = None
    if task == "evaluate" and cfg.checkpoint is not None and cfg.policy.name == "gnn":
        cfg, checkpoint = eval_app.configure(cfg, hydra_cfg.job.config_name, overrides, asked)
    return Run(OmegaConf.to_object(cfg), Path(hydra_cfg.runtime.output_dir), asked, jobs, checkpoint)


def _app(task: str, config_name: str) -> None:
    started = []

    def main(cfg: DictConfig):
        started.append(task)
        try:
            run = make_run(cfg, task)
            if task == "train":
                from flockrl.app import train_app

                return train_app.main(run)
            from flockrl.app import eval_app

            return eval_app.main(run)
        except BadInput as err:
            print(f"flockrl: error: {err}", file=sys.stderr)
            sys.exit(2)
        except KeyboardInterrupt:
            print("flockrl: interrupted", file=sys.stderr)
            sys.exit(130)
        except MemoryError:
            print(
                "flockrl: error: out of memory: make the run smaller (scenario.n_agents, collector.num_envs, "
                "trainer.buffer_capacity, eval.episodes)",
                file=sys.stderr,
            )
            sys.exit(2)

    main.__name__ = task
    register_configs(cached=_reads_config_only(sys.argv[1:]))
    try:
        hydra.main(config_path="pkg://flockrl_conf", config_name=config_name, version_base="1.3")(main)()
    except SystemExit as stop:
        # Hydra reports a config it cannot compose (a wrong type or key, a bad override) and exits
        # with 1 before any job starts: that is bad input too.
        if stop.code == 1 and not started:
            raise SystemExit(2) from None
        raise
    except BrokenPipeError:  # `flockrl-train --help | head`: the reader has gone, nothing is wrong
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(1)


def _reads_config_only(argv: list[str]) -> bool:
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


def flockrl_train() -> None:
    """Console script ``flockrl-train``: DAgger (or offline) training, then the final test."""
    _app("train", "train")


def flockrl_eval() -> None:
    """Console script ``flockrl-eval``: a checkpoint or an expert against the baselines."""
    _app("evaluate", "eval")
