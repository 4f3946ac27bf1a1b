"""The config schemas of flockrl-train and flockrl-eval: types and meanings here, values in YAML.

Every option's value lives in exactly one place: the YAML files under ``conf/`` (the primary
``conf/config.yaml`` and one file per group option), read through these dataclasses, so a wrong
key or type fails at start with Hydra's message. The comment after each field is its
description. Two kinds of config are plain Python objects with their own defaults, because they
are the library's API as much as the app's: :class:`CommsConfig` (the ideal channel by default;
the ``comms`` group's options say what each one changes) and the scenarios' configs, which come
from the scenario plugins themselves (every entry point of ``flockrl.scenarios`` stores its
``Config`` dataclass as ``scenario/<name>``).

This module does not import torch: the apps read their config before anything heavy loads.
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys
from dataclasses import dataclass
from typing import Any

from omegaconf import MISSING, DictConfig, OmegaConf  # not Hydra: the envs import this module

from flockrl.errors import BadInput, require
from flockrl.keys import SHIFTS
from flockrl.options import LOSSES, LR_SCHEDULES

#: The largest seed: seeds are offset per collector worker and hashed for the radio, in 64 bits.
MAX_SEED = 2**62


# ---------------------------------------------------------------------------- validation helpers
#: The learner's losses (flockrl.learn.imitation.ImitationLoss).
MAX_HUBER_DELTA = 1e6


def integer(value, low: int, high: int | None = None) -> bool:
    """Whether ``value`` is an int (not a bool) in ``[low, high]``."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= low and (high is None or value <= high)


def number(value, low: float, high: float = math.inf, *, above: bool = False) -> bool:
    """Whether ``value`` is a finite number in ``[low, high]`` (``(low, high]`` with ``above``)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        return False
    return (value > low if above else value >= low) and value <= high


def check(prefix: str, checks) -> None:
    """``require`` each ``(ok, name, value, allowed)``, the name under ``prefix`` (``trainer.lr``)."""
    for ok, name, value, allowed in checks:
        require(ok, f"{prefix}.{name}", value, allowed)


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


# ------------------------------------------------------------------------------ library configs
@dataclass
class CommsConfig:
    """The radio between neighbours (see flockrl.sim.comms); the defaults are the ideal channel."""

    name: str = "ideal"
    loss: float = 0.0  # probability that a packet is lost
    burst_length: int = 1  # steps lost together (1: independent per link and step)
    delay: int = 0  # steps packets travel
    failed_agents: int = 0  # agents per flock that fail
    failure: str = "silent"  # "silent": stop transmitting; "crash": also stop obeying
    fail_step: int = 0  # the step they fail at

    def __post_init__(self):
        check(
            "comms",
            [
                (number(self.loss, 0.0, 1.0), "loss", self.loss, "a probability in [0, 1]"),
                (integer(self.burst_length, 1), "burst_length", self.burst_length, "an integer >= 1 (steps)"),
                (integer(self.delay, 0), "delay", self.delay, "an integer >= 0 (steps)"),
                (integer(self.failed_agents, 0), "failed_agents", self.failed_agents, "an integer >= 0"),
                (self.failure in ("silent", "crash"), "failure", self.failure, "one of ('silent', 'crash')"),
                (integer(self.fail_step, 0), "fail_step", self.fail_step, "an integer >= 0"),
            ],
        )

    @property
    def faulty(self) -> bool:
        """Whether anything differs from the ideal channel."""
        return self.loss > 0 or self.delay > 0 or self.failed_agents > 0


# ---------------------------------------------------------------------------------- app configs
@dataclass
class GNNConfig:
    """policy=gnn: the delayed aggregation GNN."""

    name: str = MISSING
    K: int = MISSING  # slots of the aggregation sequence (K - 1 neighbour exchanges)
    hidden: list[int] = MISSING  # widths of the MLP's hidden layers
    activation: str = MISSING  # tanh, relu, elu, gelu or silu
    shift: str = MISSING  # the graph shift operator: mean (neighbour average) or sum
    input_norm: str = MISSING  # what is done to z_i before the MLP: none, running (standardized), symlog

    def __post_init__(self):
        widths = list(self.hidden)
        check(
            "policy",
            [
                (integer(self.K, 1, 64), "K", self.K, "an integer in [1, 64] (slots of the aggregation sequence)"),
                (all(integer(h, 1, 65536) for h in widths), "hidden", widths, "a list of layer widths in [1, 65536]"),
                (self.shift in SHIFTS, "shift", self.shift, f"one of {SHIFTS}"),
            ],
        )


@dataclass
class ExpertConfig:
    """An expert by name: global_expert (clairvoyant, centralized) or local_expert (neighbours only)."""

    name: str = MISSING


@dataclass
class DAggerConfig:
    """collector=dagger: rounds of B whole episodes under the expert/learner mixture."""

    name: str = MISSING
    num_envs: int = MISSING  # B flocks per DAgger round (1 = the original protocol)
    beta_start: float = MISSING
    beta_decay: float = MISSING  # beta <- max(beta * decay, beta_min) per episode
    beta_min: float = MISSING
    backend: str = MISSING  # direct (this process), process or ray: TorchRL's collectors
    num_workers: int = MISSING  # collector workers for backend process or ray, each with num_envs flocks

    def __post_init__(self):
        backends = ("direct", "process", "ray")
        check(
            "collector",
            [
                (integer(self.num_envs, 1), "num_envs", self.num_envs, "an integer >= 1 (flocks per round)"),
                (number(self.beta_start, 0.0, 1.0), "beta_start", self.beta_start, "a probability in [0, 1]"),
                (number(self.beta_decay, 0.0, 1.0, above=True), "beta_decay", self.beta_decay, "0 < decay <= 1"),
                (number(self.beta_min, 0.0, 1.0), "beta_min", self.beta_min, "a probability in [0, 1]"),
                (self.backend in backends, "backend", self.backend, f"one of {backends}"),
                (integer(self.num_workers, 1), "num_workers", self.num_workers, "an integer >= 1"),
            ],
        )
        # beta = max(beta_start * decay^n, beta_min): a floor above the start makes the start meaningless
        require(
            self.beta_min <= self.beta_start,
            "collector.beta_min",
            self.beta_min,
            f"a floor <= collector.beta_start={self.beta_start}",
        )


@dataclass
class OfflineConfig:
    """collector=offline: training from an archive alone (archive=PATH), nothing simulated.

    The archived episodes are replayed in recorded order through the trainer's FIFO buffer,
    each followed by trainer.updates_per_episode updates, as DAgger would have done with them.
    """

    name: str = MISSING
    epochs: int = MISSING  # passes over the archive
    sources: list[str] | None = MISSING  # which collections (dagger, eval/...); null: all

    def __post_init__(self):
        sources = None if self.sources is None else list(self.sources)
        check(
            "collector",
            [
                (integer(self.epochs, 1), "epochs", self.epochs, "an integer >= 1 (passes over the archive)"),
                (
                    sources is None or (len(sources) > 0 and all(isinstance(x, str) and x for x in sources)),
                    "sources",
                    sources,
                    "a non-empty list of collection names (dagger, eval/gnn, ...), or null for all",
                ),
            ],
        )


@dataclass
class EnvConfig:
    """How FlockingEnv computes, not what it simulates (that is the scenario)."""

    neighbours: str = MISSING  # neighbour back-end: auto (dense up to 256 agents, then a cell list), dense, cell_list
    compile: bool = MISSING  # torch.compile the dense env step (a one-off ~20 s per shape)

    def __post_init__(self):
        choices = ("auto", "dense", "cell_list")
        require(self.neighbours in choices, "env.neighbours", self.neighbours, f"one of {choices}")


@dataclass
class TrainerConfig:
    """The learner: Adam on a FIFO replay buffer, quick evaluations and checkpoints."""

    episodes: int = MISSING  # training episodes (a multiple of the episodes per DAgger round)
    lr: float = MISSING  # Adam's learning rate
    updates_per_episode: int = MISSING  # Adam updates after each episode
    batch_size: int = MISSING  # env steps per update, all agents
    buffer_capacity: int = MISSING  # env steps kept in the FIFO replay buffer
    eval_every: int = MISSING  # episodes between the quick evaluations shown on the progress bar
    eval_episodes: int = MISSING  # test episodes of a quick evaluation
    checkpoint_every: int = MISSING  # episodes between checkpoints (and at the end, and when stopped)
    resume: str | None = MISSING  # a run directory (or its checkpoint.pt) to continue from
    loss: str = MISSING  # mse (the paper's) or huber, of the learner's action against the expert's
    huber_delta: float = MISSING  # loss=huber: where the quadratic turns linear (action units)
    clip_prediction: bool = MISSING  # the loss sees the action the env executes: clipped at u_max
    lr_schedule: str = MISSING  # constant (the paper's) or cosine: from lr to lr_final over the run's updates
    lr_final: float = MISSING  # lr_schedule=cosine: the learning rate of the last update

    def __post_init__(self):
        check(
            "trainer",
            [
                (integer(self.episodes, 1), "episodes", self.episodes, "an integer >= 1"),
                (number(self.lr, 0.0, 1.0, above=True), "lr", self.lr, "Adam's step size, a number in (0, 1]"),
                (
                    integer(self.updates_per_episode, 1),
                    "updates_per_episode",
                    self.updates_per_episode,
                    "an integer >= 1",
                ),
                (integer(self.buffer_capacity, 1), "buffer_capacity", self.buffer_capacity, "an integer >= 1 (steps)"),
                (integer(self.eval_every, 1), "eval_every", self.eval_every, "an integer >= 1 (episodes)"),
                (integer(self.eval_episodes, 1), "eval_episodes", self.eval_episodes, "an integer >= 1"),
                (integer(self.checkpoint_every, 1), "checkpoint_every", self.checkpoint_every, "an integer >= 1"),
                (self.resume is None or bool(self.resume), "resume", self.resume, "a run directory, or null"),
                (self.loss in LOSSES, "loss", self.loss, f"one of {', '.join(LOSSES)}"),
                (
                    number(self.huber_delta, 0.0, MAX_HUBER_DELTA, above=True),
                    "huber_delta",
                    self.huber_delta,
                    f"a number in (0, {MAX_HUBER_DELTA:g}] (action units; beyond, huber is MSE / 2)",
                ),
                (isinstance(self.clip_prediction, bool), "clip_prediction", self.clip_prediction, "true or false"),
                (self.lr_schedule in LR_SCHEDULES, "lr_schedule", self.lr_schedule, f"one of {LR_SCHEDULES}"),
                (
                    number(self.lr_final, 0.0, self.lr),  # trainer.lr is checked before
                    "lr_final",
                    self.lr_final,
                    f"a number in [0, trainer.lr={self.lr}]",
                ),
                (
                    self.lr_schedule != "constant" or self.lr_final == 0.0,
                    "lr_final",
                    self.lr_final,
                    "0 with trainer.lr_schedule=constant (it is where trainer.lr_schedule=cosine ends)",
                ),
            ],
        )
        require(
            integer(self.batch_size, 1, self.buffer_capacity),
            "trainer.batch_size",
            self.batch_size,
            f"an integer in [1, trainer.buffer_capacity={self.buffer_capacity}] (steps per update)",
        )


@dataclass
class EvalConfig:
    """The evaluation at the end: the controller and the baselines on the same test flocks."""

    episodes: int = MISSING  # test episodes (the same flocks for every controller)
    steps: int | None = MISSING  # steps per test episode; null: the scenario's episode length
    seed: int = MISSING  # the test flocks' seed
    baselines: list[str] = MISSING  # experts evaluated beside the policy
    snapshot_steps: list[int] = MISSING  # steps drawn in plots/snapshots.png
    plots: bool = MISSING  # write plots/
    scenario: dict[str, Any] = MISSING  # scenario parameters changed for the test only: +eval.scenario.v_init=1
    validation_episodes: int = MISSING  # validation flocks the learned controller is also evaluated on (0: none)
    validation_seed: int = MISSING  # their seed: other flocks than the test's, for choosing settings

    def __post_init__(self):
        baselines, snapshots = list(self.baselines), list(self.snapshot_steps)
        check(
            "eval",
            [
                (integer(self.episodes, 1), "episodes", self.episodes, "an integer >= 1"),
                (
                    self.steps is None or integer(self.steps, 1),
                    "steps",
                    self.steps,
                    "an integer >= 1, or null for the scenario's episode length",
                ),
                (integer(self.seed, 0, MAX_SEED), "seed", self.seed, f"an integer in [0, {MAX_SEED}]"),
                (len(set(baselines)) == len(baselines), "baselines", baselines, "a list without repeats"),
                (all(integer(n, 0) for n in snapshots), "snapshot_steps", snapshots, "a list of steps >= 0"),
                (
                    integer(self.validation_episodes, 0),
                    "validation_episodes",
                    self.validation_episodes,
                    "an integer >= 0",
                ),
                (
                    integer(self.validation_seed, 0, MAX_SEED),
                    "validation_seed",
                    self.validation_seed,
                    f"an integer in [0, {MAX_SEED}]",
                ),
            ],
        )
        if self.validation_episodes:  # flocks shared with the test would validate on the test
            require(
                self.validation_seed != self.seed,
                "eval.validation_seed",
                self.validation_seed,
                f"another seed than the test flocks' eval.seed={self.seed}",
            )


@dataclass
class RecordConfig:
    """The MCAP archive flockrl-train and flockrl-eval write as they collect (see flockrl.archive)."""

    name: str = MISSING
    enabled: bool = MISSING  # record at all
    every: int = MISSING  # record every n-th episode
    topics: str = MISSING  # all (training data and the Foxglove view) or training (training data only)
    view_hz: float = MISSING  # the Foxglove view at most this often in simulated time; 0: every step
    path: str | None = MISSING  # null: <run dir>/archive.mcap

    def __post_init__(self):
        topics = ("all", "training")
        check(
            "record",
            [
                (integer(self.every, 1), "every", self.every, "an integer >= 1 (1 records every episode)"),
                (self.topics in topics, "topics", self.topics, f"one of {topics}"),
                (number(self.view_hz, 0.0), "view_hz", self.view_hz, "a rate >= 0 (0: every step)"),
                (self.path is None or str(self.path).endswith(".mcap"), "path", self.path, "a file.mcap, or null"),
            ],
        )


@dataclass
class LoggerConfig:
    """Experiment tracking through TorchRL's loggers (flockrl.app.loggers); csv and tensorboard write
    into the run directory (csv/, tensorboard/)."""

    name: str = MISSING  # none, csv, tensorboard, wandb or mlflow


@dataclass
class WandbConfig(LoggerConfig):
    """logger=wandb: a Weights & Biases run (pip install 'flockrl[wandb]')."""

    experiment: str | None = MISSING  # the run's name; null: the run directory's last two parts
    project: str = MISSING  # the W&B project
    entity: str | None = MISSING  # the W&B team or user; null: your default entity
    group: str | None = MISSING  # a group of runs, e.g. one sweep's
    tags: list[str] = MISSING
    offline: bool = MISSING  # keep the run on disk (<run dir>/wandb) for a later `wandb sync`


@dataclass
class MLflowConfig(LoggerConfig):
    """logger=mlflow: an MLflow run (pip install 'flockrl[mlflow]')."""

    experiment: str | None = MISSING  # the run's name; null: the run directory's last two parts
    project: str = MISSING  # the MLflow experiment the runs are grouped in
    tracking_uri: str | None = MISSING  # null: MLflow's default ($MLFLOW_TRACKING_URI, else its local store)


@dataclass
class AppConfig:
    """The primary config of flockrl-train and flockrl-eval (conf/config.yaml)."""

    scenario: Any = MISSING  # what is simulated: a scenario plugin's config
    policy: Any = MISSING  # train: the learner; eval: the controller under test
    expert: ExpertConfig = MISSING  # the expert DAgger imitates (acts with probability beta, labels every step)
    comms: CommsConfig = MISSING  # the radio between neighbours
    collector: Any = MISSING  # where training data comes from
    record: RecordConfig = MISSING
    logger: Any = MISSING  # experiment tracking: none, csv, tensorboard, wandb or mlflow
    env: EnvConfig = MISSING
    trainer: TrainerConfig = MISSING
    eval: EvalConfig = MISSING
    checkpoint: str | None = MISSING  # flockrl-eval: a checkpoint.pt, or a folder of runs (the asked policy.K picks)
    archive: str | None = MISSING  # collector=offline: the archive (an .mcap file or a folder) to train from
    seed: int = MISSING
    device: str = MISSING  # cpu, cuda, cuda:1, ...
    threads: int | None = MISSING  # torch threads; null: flockrl's thread policy

    def __post_init__(self):
        cores = os.cpu_count() or 1
        checks = [
            (integer(self.seed, 0, MAX_SEED), "seed", self.seed, f"an integer in [0, {MAX_SEED}]"),
            (bool(self.device), "device", self.device, "a torch device: cpu, cuda, cuda:1, ..."),
            (
                self.threads is None or integer(self.threads, 1, cores),
                "threads",
                self.threads,
                f"an integer in [1, {cores}] (this machine's cores), or null for the default",
            ),
            (self.checkpoint is None or bool(self.checkpoint), "checkpoint", self.checkpoint, "a path, or null"),
            (self.archive is None or bool(self.archive), "archive", self.archive, "a path, or null"),
        ]
        for ok, name, value, allowed in checks:
            require(ok, name, value, allowed)
        for group in ("policy", "collector", "record", "comms"):
            node, options = getattr(self, group), SCHEMAS[group]
            name = getattr(node, "name", None)
            require(
                name in options and type(node) is options[name],
                f"{group}.name",
                name,
                f"the name of the chosen {group} option, one of {sorted(options)} (choose another with {group}=NAME)",
            )


SCHEMAS = {
    "policy": {"gnn": GNNConfig, "global_expert": ExpertConfig, "local_expert": ExpertConfig},
    "expert": {"global_expert": ExpertConfig, "local_expert": ExpertConfig},
    "collector": {"dagger": DAggerConfig, "offline": OfflineConfig},
    "record": {name: RecordConfig for name in ("all", "sweep", "off")},
    "comms": {name: CommsConfig for name in ("ideal", "lossy", "bursty", "delayed", "failures", "crash")},
    "logger": {name: LoggerConfig for name in ("none", "csv", "tensorboard")}
    | {"wandb": WandbConfig, "mlflow": MLflowConfig},
}


def register_configs(cached: bool = False) -> dict[str, str]:
    """Store every schema and every installed scenario's config; returns the broken plugins.

    With ``cached``, for a command that only reads the config (--help, --cfg, tab completion),
    the scenarios' configs come from the plugin schema cache (see flockrl.app.plugins) and no
    plugin is imported. A scenario plugin that fails to import is reported on stderr and stored
    as a bare node, so that the other scenarios keep working and selecting the broken one fails
    with its error.
    """
    from hydra.core.config_store import ConfigStore

    from flockrl.app import help, plugins

    OmegaConf.register_new_resolver(help.RESOLVER, help.options, replace=True)
    cs = ConfigStore.instance()
    cs.store(name="app_schema", node=AppConfig)
    for group, options in SCHEMAS.items():
        for name, schema in options.items():
            cs.store(name=f"{group}_{name}_schema", node=schema)  # not a group: kept out of --help
    configs, broken = plugins.scenario_configs(_load_scenario_class, cached)
    for name, err in broken.items():
        print(f"flockrl: {err}", file=sys.stderr)
        cs.store(group="scenario", name=name, node={"name": name})
    for name, config in configs.items():
        if not (dataclasses.is_dataclass(config) and "name" in {f.name for f in dataclasses.fields(config)}):
            ep = plugins.scenario_entry_points()[name]
            raise BadInput(f"scenario plugin {name!r} ({ep.value}): its Config must be a ScenarioConfig dataclass")
        # The entry point's name is the scenario's one name: the config node carries it.
        cs.store(group="scenario", name=name, node=dataclasses.replace(config(), name=name))
    return broken


def _load_scenario_class(name: str) -> type:
    from flockrl.app import plugins

    plugins.load_plugin(name)  # the plugin alone first: one that cannot be imported costs no torch
    from flockrl.sim.scenario import load_scenario_class

    return load_scenario_class(name)
