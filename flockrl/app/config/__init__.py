"""The config of each app (:data:`APP_CONFIGS`: :class:`TrainAppConfig`, :class:`EvalAppConfig`,
:class:`ExportAppConfig`, :class:`FlyAppConfig`, each :class:`AppConfig`'s sections and its own):
types and meanings here, values in YAML; and the one validator of the settings that must agree
with each other.

Every option's value lives in exactly one place: the YAML files under ``conf/`` (what every app
composes in ``conf/config.yaml``, each app's own sections in its primary config, ``train.yaml``
and so on, and one file per group option), read through these dataclasses, so a wrong key or
type fails at start with Hydra's message. An app composes only its own sections, and says in
``READS`` what it reads of them where that is not all (flockrl.app.config.command_line refuses the
rest). The comment after each field is its
description; each dataclass (the groups' are in :mod:`flockrl.app.config.schemas`) checks its own fields
when it is made (``__post_init__``), against the allowed values of :mod:`flockrl.options`.
:meth:`AppConfig.validate` holds every rule that compares settings and computes, once, the
sizes that follow from them (:class:`Derived`).

Two kinds of config are the library's API as much as the app's, with Python defaults of their
own: :class:`~flockrl.sim.comms.CommsConfig` (the ideal channel; the ``comms`` options say what
each one changes) and the scenarios' configs, which come from the scenario plugins. Each option
file under ``conf/`` names the schema class it fills (``- /CommsConfig@_here_``):
:data:`SCHEMAS` are stored by class, so a new option file needs no change here.

This module does not import torch: the apps read their config before anything heavy loads.
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from typing import Any, ClassVar

from omegaconf import MISSING, DictConfig, OmegaConf

from flockrl import rules
from flockrl.app.config.algorithm_schemas import DAggerAlgorithmConfig, IPPOConfig, MAPPOConfig
from flockrl.app.config.flight_schemas import ExportConfig, FlyConfig, ViewerConfig
from flockrl.app.config.schemas import (
    DAggerConfig,
    EnvConfig,
    EvalConfig,
    ExpertConfig,
    GNNConfig,
    LoggerConfig,
    MLflowConfig,
    OfflineConfig,
    RecordConfig,
    TrainerConfig,
    WandbConfig,
)
from flockrl.errors import BadInput, check, integer, require
from flockrl.learn.algorithms import available_algorithms
from flockrl.sim.comms import CommsConfig

#: Options whose value a preset derives from others (option -> the options it follows): where the
#: command line sets one of these and not the option, the option has the app's default (the
#: snapshot steps: the test episode's first and last step; the test's scenario changes: none).
FOLLOWS = {
    "eval.snapshot_steps": ("scenario", "scenario.max_steps", "eval.steps", "eval.scenario.max_steps"),
    "eval.scenario": ("scenario",),
}


def unknown_keys(cfg: DictConfig, schema=None, prefix: str = "") -> list[str]:
    """The keys of ``cfg`` that its dataclass schemas do not have (``+foo=1``, ``+trainer.foo=1``).

    Hydra lets ``+key=value`` add keys to any node, and the typed config silently drops them:
    every one is a typo or an option of another app, never a setting.
    """
    schema = schema or OmegaConf.get_type(cfg)
    if not dataclasses.is_dataclass(schema):
        return []
    fields = {f.name for f in dataclasses.fields(schema)}
    found = []
    for key in cfg.keys():
        path = f"{prefix}{key}"
        if key not in fields:
            found.append(path)
            continue
        node = cfg._get_node(key)
        if isinstance(node, DictConfig) and not node._is_missing() and not node._is_none():
            found += unknown_keys(node, OmegaConf.get_type(node), f"{path}.")
    return found


# ---------------------------------------------------------------------------------- app configs
@dataclass
class AppConfig:
    """What every app composes (conf/config.yaml); each app's config adds its own sections
    (:data:`APP_CONFIGS`), and says in ``READS`` which of its options it reads where it reads
    only some (every option it composes where it is None)."""

    #: The options the app reads (a section, an option, or ``option=value`` for one value of
    #: it); None: every option it composes. :func:`flockrl.app.config.command_line.refuse_unread`
    #: refuses the others.
    READS: ClassVar[tuple[str, ...] | None] = None

    scenario: Any = MISSING  # what is simulated: a scenario plugin's config
    policy: Any = MISSING  # train: the learner; eval: the controller under test
    expert: ExpertConfig = MISSING  # the expert DAgger imitates (acts with probability beta, labels every step)
    comms: CommsConfig = MISSING  # the radio between neighbours
    record: RecordConfig = MISSING
    logger: Any = MISSING  # experiment tracking: none, csv, tensorboard, wandb or mlflow
    viewer: ViewerConfig = MISSING  # watching the run live: none or foxglove
    env: EnvConfig = MISSING
    eval: EvalConfig = MISSING
    seed: int = MISSING
    device: str = MISSING  # cpu, cuda, cuda:1, ...
    threads: int | None = MISSING  # torch threads; null: flockrl's thread policy

    def __post_init__(self):
        cores = os.cpu_count() or 1
        checks = [
            (rules.SEED, "seed", self.seed),
            (bool(self.device), "device", self.device, "a torch device: cpu, cuda, cuda:1, ..."),
            (
                self.threads is None or integer(self.threads, 1, cores),
                "threads",
                self.threads,
                f"an integer in [1, {cores}] (this machine's cores), or null for the default",
            ),
        ]
        check("", checks)

    # ------------------------------------------------------------------ the settings together
    def validate(self, app: str | None = None) -> Derived:
        """Every rule that compares settings (each one alone was checked when it was read), and
        the sizes that follow from them, computed once; ``app``: "train", "evaluate", "export" or "fly"."""
        if isinstance(self.scenario, dict):  # a scenario plugin that failed to import: loading it gives its error
            from flockrl.sim.plugins import load_plugin

            load_plugin(self.scenario["name"])
        test = self._test_scenario()
        self.comms.fits(self.scenario.n_agents, self.scenario.max_steps)
        self.comms.fits(test.n_agents, test.max_steps, "the test's scenario" if test != self.scenario else "scenario")
        said = [w for w in (self.comms.silence(self.scenario.n_agents), self.comms.silence(test.n_agents)) if w]
        steps = self.eval.snapshot_steps
        if steps is not None:
            length = f"the test episodes are {test.max_steps} steps long (scenario.max_steps, eval.steps)"
            rules.steps_within(test.max_steps, length)("eval.snapshot_steps", steps)
        return Derived(test_scenario=test, warnings=tuple(dict.fromkeys(said)))

    def _test_scenario(self):
        """The scenario as tested: ``eval.scenario``'s changes and ``eval.steps`` as its episode length."""
        from omegaconf.errors import OmegaConfBaseException

        changes = dict(self.eval.scenario)
        fields = {f.name for f in dataclasses.fields(self.scenario)} - {"name"}
        unknown = sorted(set(changes) - fields)
        if unknown:
            key = unknown[0]
            raise BadInput(
                f"eval.scenario.{key}={changes[key]!r} is not allowed: the scenario has no parameter {key}; its "
                f"parameters are {sorted(fields)}"
            )
        if self.eval.steps is not None:
            if "max_steps" in changes:
                raise BadInput("eval.steps and eval.scenario.max_steps both set the test episodes' length: give one")
            changes["max_steps"] = self.eval.steps
        config = OmegaConf.structured(self.scenario)
        for key, value in changes.items():
            try:
                config = OmegaConf.merge(config, {key: value})
            except OmegaConfBaseException as err:
                reason = str(err).splitlines()[0]
                raise BadInput(f"eval.scenario.{key}={value!r} is not allowed: {reason}") from None
        try:
            return OmegaConf.to_object(config)
        except BadInput as err:  # the scenario's own checks name scenario.<key>: here it is eval's
            message = str(err)
            raise BadInput("eval." + message if message.startswith("scenario.") else message) from None


@dataclass(frozen=True)
class Derived:
    """What follows from a config's settings together (:meth:`AppConfig.validate`)."""

    test_scenario: Any  # the scenario's config as tested
    warnings: tuple[str, ...] = ()  # settings a user may mean whose experiment shows less than asked: said once
    episodes_per_round: int = 0  # flockrl-train: flocks per training round, over every collector worker (1 offline)
    rounds: int = 0  # flockrl-train: training rounds (DAgger)
    total_updates: int = 0  # flockrl-train: the learner's updates over the run


@dataclass
class TrainAppConfig(AppConfig):
    """flockrl-train's config (conf/train.yaml): what every app composes, and how the policy learns."""

    algorithm: Any = MISSING  # how the policy learns: dagger (imitation), mappo or ippo (PPO)
    collector: Any = MISSING  # where training data comes from
    trainer: TrainerConfig = MISSING
    archive: str | None = MISSING  # collector=offline: the archive (an .mcap file or a folder) to train from

    def __post_init__(self):
        super().__post_init__()
        require(self.archive is None or bool(self.archive), "archive", self.archive, "a path, or null")

    def validate(self, app: str | None = "train") -> Derived:
        name = getattr(self.policy, "name", "gnn")
        if name != "gnn":
            raise BadInput(
                f"policy={name} has nothing to train: use policy=gnn, or flockrl-eval policy={name} to evaluate it"
            )
        derived = super().validate(app)
        c, t = self.collector, self.trainer
        algorithms = available_algorithms()
        require(self.algorithm.name in algorithms, "algorithm.name", self.algorithm.name, f"one of {algorithms}")
        if self.algorithm.name != "dagger":
            if isinstance(c, OfflineConfig) or c.backend != "direct":
                what = "collector=offline" if isinstance(c, OfflineConfig) else f"collector.backend={c.backend}"
                raise BadInput(
                    f"algorithm={self.algorithm.name} learns on its own flocks in this process: {what} is DAgger's; "
                    "use collector=dagger with collector.backend=direct (collector.num_envs flocks per round)"
                )
        if isinstance(c, OfflineConfig):
            if self.archive is None:
                raise BadInput(
                    "collector=offline needs archive=PATH: an archive.mcap (or a folder of them) a run recorded"
                )
            per_round = 1
        else:
            if self.archive is not None:
                raise BadInput(f"archive={self.archive!r} is read by collector=offline only, not collector=dagger")
            remote = c.backend != "direct"
            per_round = c.num_envs * (c.num_workers if remote else 1)
            if t.episodes % per_round:
                raise BadInput(
                    f"trainer.episodes={t.episodes} is not allowed: expected a multiple of the episodes per round, "
                    f"{per_round} (collector.num_envs={c.num_envs}"
                    + (f" x collector.num_workers={c.num_workers})" if remote else ")")
                )
        return dataclasses.replace(
            derived,
            episodes_per_round=per_round,
            rounds=t.episodes // per_round,
            total_updates=t.episodes * t.updates_per_episode,
        )


@dataclass
class CheckpointAppConfig(AppConfig):
    """The config of an app that takes a trained policy (or, flockrl-eval, an expert): what every
    app composes, and the checkpoint."""

    checkpoint: str | None = MISSING  # a checkpoint.pt, or a folder of runs (the asked policy.K picks)

    def __post_init__(self):
        super().__post_init__()
        require(self.checkpoint is None or bool(self.checkpoint), "checkpoint", self.checkpoint, "a path, or null")

    def validate(self, app: str | None = None) -> Derived:
        derived = super().validate(app)
        name = getattr(self.policy, "name", "gnn")
        if self.checkpoint is not None and name != "gnn":  # an option the chosen policy ignores
            if app in ("export", "fly"):
                raise BadInput(
                    f"checkpoint={self.checkpoint!r} is read by policy=gnn only, and policy={name} is an expert: "
                    f"flockrl-{app} takes a trained GNN (policy=gnn checkpoint=PATH)"
                )
            raise BadInput(
                f"checkpoint={self.checkpoint!r} is read by policy=gnn only: policy={name} evaluates the expert alone, "
                "on the command line's protocol, not the checkpoint's. Drop checkpoint=, or give policy=gnn with "
                f"eval.baselines=[{name}] to compare the two on the checkpoint's protocol"
            )
        return derived


@dataclass
class EvalAppConfig(CheckpointAppConfig):
    """flockrl-eval's config (conf/eval.yaml): a checkpoint's GNN (or an expert) against the baselines."""


@dataclass
class ExportAppConfig(CheckpointAppConfig):
    """flockrl-export's config (conf/export.yaml): a checkpoint's GNN as a standalone controller."""

    # The controller's architecture, its test scenario (R, the command scale and u_max go into the
    # model) and the messages' floats: no test flocks or episode length, no radio, no archive,
    # tracker or viewer.
    READS = ("scenario", "policy", "comms.message_dtype", "eval.scenario", "checkpoint", "export")
    READS += ("seed", "device", "threads")

    export: ExportConfig = MISSING  # the controller as ONNX or C


@dataclass
class FlyAppConfig(CheckpointAppConfig):
    """flockrl-fly's config (conf/fly.yaml): a checkpoint's GNN flown by robot processes."""

    # The flight has no simulated radio (its messages go over zenoh), flies one flock of fly.steps
    # periods from eval.seed, and records flight.mcap unless record.enabled=false.
    READS = ("scenario", "policy", "comms.message_dtype", "eval.scenario", "eval.seed", "record.enabled", "viewer")
    READS += ("checkpoint", "fly", "seed", "device", "threads")

    fly: FlyConfig = MISSING  # the controller flown by robot processes


#: Each app's config, by the app's name in flockrl.app.config.command_line.APPS.
APP_CONFIGS = {"train": TrainAppConfig, "evaluate": EvalAppConfig, "export": ExportAppConfig, "fly": FlyAppConfig}


#: Every option file's schema, stored by class: ``- /<ClassName>@_here_`` in its defaults.
SCHEMAS = (
    GNNConfig,
    DAggerAlgorithmConfig,
    IPPOConfig,
    MAPPOConfig,
    ExpertConfig,
    CommsConfig,
    DAggerConfig,
    OfflineConfig,
    RecordConfig,
    LoggerConfig,
    WandbConfig,
    MLflowConfig,
    ViewerConfig,
)
