"""The schemas of the config groups: one dataclass per group option (``policy=gnn`` is a
:class:`GNNConfig`, ``collector=dagger`` a :class:`DAggerConfig`, ...), and of the primary
config's sections (``trainer``, ``eval``, ``env``). Types and meanings here, values in YAML; each
checks its own fields when it is made, against :mod:`flockrl.options`. Torch-free.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from omegaconf import MISSING

from flockrl.errors import check, integer, number, require
from flockrl.options import (
    ACTIVATIONS,
    COLLECTOR_BACKENDS,
    EXPERTS,
    INPUT_NORMS,
    LOSSES,
    LR_SCHEDULES,
    NEIGHBOUR_BACKENDS,
    RECORD_TOPICS,
    SHIFTS,
)

#: The largest seed: seeds are offset per collector worker and hashed for the radio, in 64 bits.
MAX_SEED = 2**62
#: Beyond this (action units) the Huber loss is the MSE / 2.
MAX_HUBER_DELTA = 1e6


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
                (self.activation in ACTIVATIONS, "activation", self.activation, f"one of {ACTIVATIONS}"),
                (self.input_norm in INPUT_NORMS, "input_norm", self.input_norm, f"one of {INPUT_NORMS}"),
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
        check(
            "collector",
            [
                (integer(self.num_envs, 1), "num_envs", self.num_envs, "an integer >= 1 (flocks per round)"),
                (number(self.beta_start, 0.0, 1.0), "beta_start", self.beta_start, "a probability in [0, 1]"),
                (number(self.beta_decay, 0.0, 1.0, above=True), "beta_decay", self.beta_decay, "0 < decay <= 1"),
                (number(self.beta_min, 0.0, 1.0), "beta_min", self.beta_min, "a probability in [0, 1]"),
                (self.backend in COLLECTOR_BACKENDS, "backend", self.backend, f"one of {COLLECTOR_BACKENDS}"),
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
        require(
            self.neighbours in NEIGHBOUR_BACKENDS, "env.neighbours", self.neighbours, f"one of {NEIGHBOUR_BACKENDS}"
        )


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
                (
                    len(set(baselines)) == len(baselines) and all(b in EXPERTS for b in baselines),
                    "baselines",
                    baselines,
                    f"a list without repeats of experts from {EXPERTS}",
                ),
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
        check(
            "record",
            [
                (integer(self.every, 1), "every", self.every, "an integer >= 1 (1 records every episode)"),
                (self.topics in RECORD_TOPICS, "topics", self.topics, f"one of {RECORD_TOPICS}"),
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
