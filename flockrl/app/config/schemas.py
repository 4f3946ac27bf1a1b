"""The schemas of the config groups: one dataclass per group option (``policy=gnn`` is a
:class:`GNNConfig`, ``collector=dagger`` a :class:`DAggerConfig`, ...), and of the primary
config's sections (``trainer``, ``eval``, ``env``). Types and meanings here, values in YAML; each
checks its own fields when it is made, against :mod:`flockrl.options`. Torch-free.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from omegaconf import MISSING, ListConfig

from flockrl import rules
from flockrl.errors import check, require
from flockrl.options import EXPERTS


def _plain(value):
    """A list option as a plain list (as the messages show it); anything else as it is."""
    return list(value) if isinstance(value, (list, tuple, ListConfig)) else value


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
        check(
            "policy",
            [
                (rules.K, "K", self.K),
                (rules.HIDDEN, "hidden", _plain(self.hidden)),
                (rules.SHIFT, "shift", self.shift),
                (rules.ACTIVATION, "activation", self.activation),
                (rules.INPUT_NORM, "input_norm", self.input_norm),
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
                (rules.counted("flocks per round"), "num_envs", self.num_envs),
                (rules.PROBABILITY, "beta_start", self.beta_start),
                (rules.BETA_DECAY, "beta_decay", self.beta_decay),
                (rules.floor_at_most(self.beta_start, "collector.beta_start"), "beta_min", self.beta_min),
                (rules.BACKEND, "backend", self.backend),
                (rules.COUNT, "num_workers", self.num_workers),
            ],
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
                (rules.counted("passes over the archive"), "epochs", self.epochs),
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
    compile: bool = MISSING  # torch.compile the dense env step where the compile plan says it pays; false: never
    pair_kernel: str = MISSING  # the dense pair pass as a C++ kernel: auto (where it builds), on (or an error), off

    def __post_init__(self):
        check(
            "env",
            [
                (rules.NEIGHBOURS, "neighbours", self.neighbours),
                (rules.FLAG, "compile", self.compile),
                (rules.PAIR_KERNEL, "pair_kernel", self.pair_kernel),
            ],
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
                (rules.COUNT, "episodes", self.episodes),
                (rules.LR, "lr", self.lr),
                (rules.COUNT, "updates_per_episode", self.updates_per_episode),
                (rules.counted("steps"), "buffer_capacity", self.buffer_capacity),
                (rules.counted("episodes"), "eval_every", self.eval_every),
                (rules.COUNT, "eval_episodes", self.eval_episodes),
                (rules.COUNT, "checkpoint_every", self.checkpoint_every),
                (self.resume is None or bool(self.resume), "resume", self.resume, "a run directory, or null"),
                (rules.LOSS, "loss", self.loss),
                (rules.HUBER_DELTA, "huber_delta", self.huber_delta),
                (rules.FLAG, "clip_prediction", self.clip_prediction),
                (rules.LR_SCHEDULE, "lr_schedule", self.lr_schedule),
                (rules.final_lr(self.lr, "trainer.lr"), "lr_final", self.lr_final),  # trainer.lr is checked before
                (
                    self.lr_schedule != "constant" or self.lr_final == 0.0,
                    "lr_final",
                    self.lr_final,
                    "0 with trainer.lr_schedule=constant (it is where trainer.lr_schedule=cosine ends)",
                ),
            ],
        )
        rules.at_most(self.buffer_capacity, "trainer.buffer_capacity")("trainer.batch_size", self.batch_size)


@dataclass
class EvalConfig:
    """The evaluation at the end: the controller and the baselines on the same test flocks."""

    episodes: int = MISSING  # test episodes (the same flocks for every controller)
    steps: int | None = MISSING  # steps per test episode; null: the scenario's episode length
    seed: int = MISSING  # the test flocks' seed
    baselines: list[str] = MISSING  # experts evaluated beside the policy
    snapshot_steps: list[int] | None = MISSING  # steps drawn in plots/snapshots.png; null: the first and the last
    plots: bool = MISSING  # write plots/
    scenario: dict[str, Any] = MISSING  # scenario parameters changed for the test only: +eval.scenario.v_init=1
    validation_episodes: int = MISSING  # validation flocks the learned controller is also evaluated on (0: none)
    validation_seed: int = MISSING  # their seed: other flocks than the test's, for choosing settings

    def __post_init__(self):
        baselines, snapshots = _plain(self.baselines), _plain(self.snapshot_steps)
        check(
            "eval",
            [
                (rules.COUNT, "episodes", self.episodes),
                (rules.COUNT.or_none("the scenario's episode length"), "steps", self.steps),
                (rules.SEED, "seed", self.seed),
                (
                    len(set(baselines)) == len(baselines) and all(b in EXPERTS for b in baselines),
                    "baselines",
                    baselines,
                    f"a list without repeats of experts from {EXPERTS}",
                ),
                (rules.STEP_LIST.or_none("the first and the last step"), "snapshot_steps", snapshots),
                (rules.FLAG, "plots", self.plots),
                (rules.NATURAL, "validation_episodes", self.validation_episodes),
                (rules.SEED, "validation_seed", self.validation_seed),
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
                (rules.counted("1 records every episode"), "every", self.every),
                (rules.RECORD_TOPIC, "topics", self.topics),
                (rules.VIEW_HZ, "view_hz", self.view_hz),
                (rules.MCAP_PATH.or_none("<run dir>/archive.mcap"), "path", self.path),
                (rules.FLAG, "enabled", self.enabled),
            ],
        )


@dataclass
class LoggerConfig:
    """Experiment tracking through TorchRL's loggers (flockrl.app.results.loggers); csv and tensorboard write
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
