"""The console scripts ``flockrl-train``, ``flockrl-eval``, ``flockrl-export`` and ``flockrl-fly``:
Hydra reads the config, the command line is checked, a :class:`~flockrl.app.factory.Run` is
made from it, and the app runs.

    flockrl-train                                # the paper's method at its defaults
    flockrl-train experiment=reference           # the original code's protocol
    flockrl-train -m policy.K=1,2,3,4            # one run per K under outputs/multirun/
    flockrl-eval checkpoint=outputs/runs/.../checkpoint.pt scenario=leaders scenario.v_init=2
    flockrl-eval policy=local_expert scenario.radius=2
    flockrl-export checkpoint=outputs/runs/... export.format=c  # the per-agent controller, ONNX or C
    flockrl-fly checkpoint=outputs/runs/... fly.robots=10       # one process per robot over zenoh

Bad input ends an app with a one-line ``flockrl: error: ...`` (or Hydra's message, for a wrong
type or key) and exit status 2; so does an option the app or its algorithm does not read, naming
who reads it (flockrl.app.config.command_line.refuse_unread), or one no app has (``+foo=1``). The heavy
modules (torch, TorchRL) are imported only once the config has been read: a command that only
reads the config (--help, --cfg, --info, tab completion) imports none of them, taking the scenario
plugins' config schemas from their cache (flockrl.app.config.schema_cache).
"""

from __future__ import annotations

import contextlib
import importlib
import importlib.util
import os
import sys
from collections.abc import Iterator
from pathlib import Path

import hydra
from hydra.core.config_store import ConfigStore
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig, OmegaConf

from flockrl.app import rundir
from flockrl.app.config import config_store
from flockrl.app.config.command_line import (
    APPS,
    check_command_line,
    command_line_overrides,
    follow_overrides,
    name_groups,
    reads_config_only,
    refuse_unread_settings,
    typed,
)
from flockrl.errors import BadInput

# Hydra 1.3 deep-copies its config repository, and with it the ConfigStore singleton and every
# node stored there, for each config group it lists (about 85 copies for one --help). The deep
# copy of a singleton is the singleton itself (what Hydra's upstream fix amounts to).
ConfigStore.__deepcopy__ = lambda self, memo: self


def make_run(cfg: DictConfig, task: str):
    """The Run of this job, from its config and its command line."""
    from flockrl.app import eval_app
    from flockrl.app.factory import Run
    from flockrl.app.results import loggers

    hydra_cfg = HydraConfig.get()
    choices = dict(hydra_cfg.runtime.choices)
    check_command_line(cfg, task, list(hydra_cfg.overrides.task), choices)
    cfg = name_groups(follow_overrides(cfg, typed(hydra_cfg.overrides.task), hydra_cfg.job.config_name), choices)
    overrides = [o.lstrip("+~") for o in hydra_cfg.overrides.task]
    loggers.check(cfg.logger)  # a tracker that cannot be had fails before the run's modules load
    asked = frozenset(o.split("=", 1)[0].split(".", 1)[1] for o in overrides if o.startswith("policy."))
    jobs = OmegaConf.select(hydra_cfg, "launcher.n_jobs", default=None)
    if jobs is not None and jobs < 1:  # joblib's -1: as many jobs as cores
        jobs = os.cpu_count()
    checkpoint = None
    if task != "train" and cfg.checkpoint is not None and cfg.policy.name == "gnn":
        cfg, checkpoint = eval_app.configure(cfg, hydra_cfg.job.config_name, overrides, asked)
    out = Path(hydra_cfg.runtime.output_dir)
    return Run(OmegaConf.to_object(cfg), out, asked, jobs, checkpoint, app=task, hydras=rundir.hydra_files(hydra_cfg))


@contextlib.contextmanager
def said_as_errors() -> Iterator[None]:
    """Bad input, an interrupt or a lack of memory end the app with one line and an exit status."""
    try:
        yield
    except BadInput as err:
        print(f"flockrl: error: {err}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("flockrl: interrupted", file=sys.stderr)
        sys.exit(130)
    except MemoryError:
        smaller = "scenario.n_agents, collector.num_envs, trainer.buffer_capacity, eval.episodes"
        print(f"flockrl: error: out of memory: make the run smaller ({smaller})", file=sys.stderr)
        sys.exit(2)


def show_own_plugins() -> None:
    """Hydra 1.3 finds launchers by listing the folders of the ``hydra_plugins`` namespace; an
    editable install (PEP 660) serves flockrl's launcher through an import hook, which cannot be
    listed: its folder is named to the namespace (a no-op for an installed wheel)."""
    import hydra_plugins

    spec = importlib.util.find_spec("hydra_plugins.flockrl_stacked_launcher")
    folder = None if spec is None or spec.origin is None else str(Path(spec.origin).parent.parent)
    if folder is not None and folder not in list(hydra_plugins.__path__):
        hydra_plugins.__path__.append(folder)


def _app(task: str) -> None:
    started = []
    show_own_plugins()

    def main(cfg: DictConfig):
        started.append(task)
        config_store.say_broken(broken, OmegaConf.select(cfg, "scenario.name"))  # the chosen one's is the run's error
        with said_as_errors():
            run = make_run(cfg, task)
            return importlib.import_module(f"flockrl.app.{APPS[task][0]}").main(run)

    main.__name__, config_only = task, reads_config_only(sys.argv[1:])
    broken = config_store.register_configs(cached=config_only, quiet=not config_only)
    if not config_only:
        config_store.refuse_broken(broken, sys.argv[1:])
    try:  # before Hydra composes: it would refuse another app's section with its own message
        refuse_unread_settings(task, command_line_overrides(sys.argv[1:]))
    except BadInput as err:
        print(f"flockrl: error: {err}", file=sys.stderr)
        sys.exit(2)
    try:
        hydra.main(config_path="pkg://flockrl_conf", config_name=APPS[task][1], version_base="1.3")(main)()
    except SystemExit as stop:
        # Hydra reports a config it cannot compose (a wrong type or key, a bad override) and exits
        # with 1 before any job starts: that is bad input too.
        if stop.code == 1 and not started:
            config_store.say_broken({} if config_only else broken)  # the cause, where a plugin failed to import
            raise SystemExit(2) from None
        raise
    except BrokenPipeError:  # `flockrl-train --help | head`: the reader has gone, nothing is wrong
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        sys.exit(1)


def flockrl_train() -> None:
    """Console script ``flockrl-train``: DAgger (or offline) training, then the final test."""
    _app("train")


def flockrl_eval() -> None:
    """Console script ``flockrl-eval``: a checkpoint or an expert against the baselines."""
    _app("evaluate")


def flockrl_export() -> None:
    """Console script ``flockrl-export``: a checkpoint's per-agent controller as ONNX or C."""
    _app("export")


def flockrl_fly() -> None:
    """Console script ``flockrl-fly``: a checkpoint's controller flown by robot processes."""
    _app("fly")
