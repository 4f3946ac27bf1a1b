"""The Hydra config schemas: one dataclass per config group option, registered in ConfigStore.

Each YAML file under ``conf/<group>/`` extends its schema (``defaults: [/<group>_<name>_schema@_here_]``),
so a wrong key or type fails at start with Hydra's message. Scenario configs come from the
scenario plugins themselves: every entry point of ``flockrl.scenarios`` stores its ``Config``
dataclass as ``scenario/<name>``.
"""

from __future__ import annotations

import dataclasses
import sys
from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

from flockrl.comms import CommsConfig
from flockrl.errors import BadInput
from flockrl.scenario import load_scenario_class, scenario_entry_points


@dataclass
class GNNPolicyConfig:
    name: str = "gnn"
    K: int = 3  # slots of the aggregation sequence (K - 1 neighbour exchanges)
    hidden: list[int] = field(default_factory=lambda: [32, 32])
    activation: str = "tanh"
    shift: str = "mean"  # the graph shift operator: "mean" or "sum"


@dataclass
class ExpertPolicyConfig:
    name: str = "global_expert"  # "global_expert" or "local_expert"


@dataclass
class ExpertConfig:
    """Which expert DAgger imitates: it acts with probability beta and gives every label."""

    name: str = "global"  # "global" (clairvoyant, the paper's) or "local"


@dataclass
class DAggerConfig:
    name: str = "dagger"
    num_envs: int = 1  # B flocks per DAgger round (1 = the original protocol)
    beta_start: float = 1.0
    beta_decay: float = 0.993  # beta <- max(beta * decay, beta_min) per episode
    beta_min: float = 0.5
    backend: str = "direct"  # "direct" (this process), "process" or "ray": TorchRL's collectors
    num_workers: int = 2  # collector workers for backend process or ray, each with num_envs flocks


@dataclass
class OfflineConfig:
    """Training from an archive alone (``collector=offline archive=PATH``), nothing simulated.

    The archived episodes are replayed in recorded order through the trainer's FIFO buffer,
    each followed by ``trainer.updates_per_episode`` updates, as DAgger would have done with
    them; ``trainer.episodes`` does not apply.
    """

    name: str = "offline"
    epochs: int = 1  # passes over the archive
    sources: list[str] | None = field(default_factory=lambda: ["dagger"])  # which collections; None: all


@dataclass
class RecordConfig:
    """The MCAP archive flockrl-train and flockrl-eval write as they collect (see flockrl.archive)."""

    enabled: bool = True
    every: int = 1  # record every n-th episode
    topics: str = "all"  # "all" (training data and the Foxglove view) or "training" (training data only)
    view_hz: float = 50.0  # the Foxglove view's agents and lines at most this often in simulated time; 0: every step
    path: str | None = None  # None: <run dir>/archive.mcap


@dataclass
class TrainerConfig:
    episodes: int = 400  # training episodes (a multiple of collector.num_envs)
    lr: float = 5e-5
    updates_per_episode: int = 200
    batch_size: int = 20  # env steps per update, all agents
    buffer_capacity: int = 10_000  # env steps kept (FIFO)
    eval_every: int = 50  # episodes between the quick evaluations shown on the progress bar
    eval_episodes: int = 4  # test episodes of a quick evaluation
    checkpoint_every: int = 100  # episodes between checkpoints (and at the end)
    resume: str | None = None  # a checkpoint.pt to continue from


@dataclass
class EvalConfig:
    episodes: int = 20
    steps: int | None = None  # None: the scenario's episode length
    seed: int = 1234  # the test flocks (the same for every controller)
    baselines: list[str] = field(default_factory=lambda: ["local_expert", "global_expert"])  # run beside the policy
    snapshot_steps: list[int] = field(default_factory=lambda: [0, 300])
    plots: bool = True
    scenario: dict[str, Any] = field(default_factory=dict)  # changed for the test only: +eval.scenario.v_init=1


@dataclass
class AppConfig:
    """The primary config of flockrl-train and flockrl-eval (conf/config.yaml)."""

    scenario: Any = MISSING
    policy: Any = MISSING  # train: the learner; eval: the controller under test
    expert: Any = MISSING
    comms: CommsConfig = MISSING
    collector: Any = MISSING
    trainer: TrainerConfig = MISSING
    eval: EvalConfig = MISSING
    record: RecordConfig = field(default_factory=RecordConfig)
    checkpoint: str | None = None  # flockrl-eval: the trained policy to evaluate
    archive: str | None = None  # collector=offline: the archive (an .mcap file or a folder) to train from
    seed: int = 0
    device: str = "cpu"
    threads: int | None = None  # torch.set_num_threads; None leaves torch's default
    compile: bool = True  # torch.compile the dense env step (one-off ~20 s per shape)
    backend: str = "auto"  # neighbour back-end: auto, dense or cell_list


SCHEMAS = {
    "policy": {"gnn": GNNPolicyConfig, "global_expert": ExpertPolicyConfig, "local_expert": ExpertPolicyConfig},
    "expert": {"global": ExpertConfig, "local": ExpertConfig},
    "collector": {"dagger": DAggerConfig, "offline": OfflineConfig},
    "trainer": {"default": TrainerConfig},
    "eval": {"default": EvalConfig},
    "comms": {name: CommsConfig for name in ("ideal", "lossy", "bursty", "delayed", "failures", "crash")},
}


def register_configs() -> dict[str, str]:
    """Store every schema and every installed scenario's config; returns the broken plugins.

    A scenario plugin that fails to import is reported on stderr and stored as a bare node, so
    that the other scenarios keep working and selecting the broken one fails with its error.
    """
    cs = ConfigStore.instance()
    cs.store(name="app_schema", node=AppConfig)
    for group, options in SCHEMAS.items():
        for name, schema in options.items():
            cs.store(name=f"{group}_{name}_schema", node=schema)  # not a group: kept out of --help
    broken = {}
    for name, ep in sorted(scenario_entry_points().items()):
        try:
            config = load_scenario_class(name).Config
        except Exception as err:  # noqa: BLE001 - one bad plugin must not take the others down
            broken[name] = str(err)
            print(f"flockrl: {err}", file=sys.stderr)
            cs.store(group="scenario", name=name, node={"name": name})
            continue
        defaults = {f.name: f.default for f in dataclasses.fields(config) if f.default is not dataclasses.MISSING}
        if defaults.get("name") != name:
            raise BadInput(f"scenario plugin {name!r} ({ep.value}): its Config.name must be {name!r}")
        cs.store(group="scenario", name=name, node=config)
    return broken
