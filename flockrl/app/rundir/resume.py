"""How a training run continues: from the checkpoint of its directory (the same command again,
a requeued Slurm job) or of another run (``trainer.resume``), with what may change applied and
said, and what may not refused; and the training state a checkpoint carries, saved and restored
as one (:class:`TrainingState`).

The state is the policy's weights, the learner's (Adam's moments and steps, the batches' random
stream), the collector's (the beta schedule's position, every random stream, the carrier of the
next batch, on every collector backend), torch's global random stream, the elapsed time and the
replay buffer's files: a resumed run is the uninterrupted run, bit for bit at a fixed thread
count.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import torch

from flockrl import files
from flockrl.app import rundir
from flockrl.app.config.comparison import differences, listing
from flockrl.app.rundir import checkpoint, trained
from flockrl.errors import BadInput
from flockrl.keys import upgraded

#: Config keys (and groups of keys) a continued training run may change: from the resumed
#: episode on, they take their new values. Every other key must be the run's.
MAY_CHANGE = (
    "trainer.episodes",
    "trainer.lr",
    "trainer.lr_schedule",
    "trainer.lr_final",
    "trainer.updates_per_episode",
    "trainer.batch_size",
    "trainer.eval_every",
    "trainer.eval_episodes",
    "trainer.checkpoint_every",
    "trainer.resume",
    "collector.beta_start",
    "collector.beta_decay",
    "collector.beta_min",
    "eval",
    "record",
    "logger",
    "env",
    "device",
    "threads",
    "checkpoint",
    # What the other apps read (flockrl-export, flockrl-fly) and the live view: never the training.
    "export",
    "fly",
    "viewer",
)


def _under(key: str, prefixes) -> bool:
    return any(key == p or key.startswith(p + ".") for p in prefixes)


class Continuation:
    """How a training run starts in its directory: afresh, or from a checkpoint.

    ``data`` is the checkpoint to continue from (None: from scratch), ``source`` its run
    directory; ``here``: the directory held this run already (its archive gets a new segment);
    ``done``: the run is complete (trained and evaluated), nothing is left to do.
    """

    def __init__(self, data: dict | None = None, source: Path | None = None, here: bool = False, done: bool = False):
        self.data, self.source, self.here, self.done = data, source, here, done
        #: The length of metrics.jsonl the directory's own checkpoint recorded (checked), if it recorded one.
        self.metrics_bytes: int | None = None

    @property
    def episode(self) -> int:
        return 0 if self.data is None else self.data["episode"]


def start_training(directory: Path, config: dict, hydras: set[str] | None = None) -> Continuation:
    """Decide how flockrl-train starts in ``directory`` with ``config`` (the resolved config);
    refuse what it cannot do there (``hydras``: what Hydra wrote there for the job, by default this
    job's). Writes the manifest of the run it starts or continues."""
    manifest, found = rundir.look(directory, "train", hydras)
    resume = config["trainer"]["resume"]
    own = directory / rundir.CHECKPOINT
    branch = resume is not None and checkpoint.path_of(resume).parent.resolve() != directory.resolve()
    if branch and manifest is not None and manifest["config"]["trainer"]["resume"] != resume:
        raise BadInput(
            f"trainer.resume={resume!r} continues another run, but hydra.run.dir={str(directory)!r} holds a run "
            f"already ({', '.join(found)}): give a new hydra.run.dir to branch off {resume}"
        )
    # Its own checkpoint first; else a new branch off another run (or this one stopped before its first).
    given, option = (directory, "hydra.run.dir") if own.is_file() else (resume, "trainer.resume")
    path = checkpoint.path_of(given) if given is not None else None
    if not own.is_file() and not branch:  # from scratch, or again after a stop before the first checkpoint
        if manifest is not None:
            _check_continuation(directory / rundir.MANIFEST, {"config": manifest["config"], "episode": 0}, config)
        rundir.write_manifest(directory, "train", config, _compile_plan(manifest, None))
        return Continuation(here=manifest is not None)
    data = checkpoint.load(given, option)
    changes = _check_continuation(path, data, config)
    if path == own and _trained(data, config) and (directory / rundir.RESULTS).is_file():
        return Continuation(data, directory, here=True, done=True)
    data = _resumable(given, data, option)
    if path == own and "metrics" in data:  # what the rows up to the checkpoint were
        rundir.check_metrics(directory, data["metrics"], data["episode"])
    _say(path, data, config, changes)
    rundir.write_manifest(directory, "train", config, _compile_plan(manifest, path.parent))
    start = Continuation(data, path.parent, here=path == own or manifest is not None)
    start.metrics_bytes = data["metrics"]["bytes"] if path == own and "metrics" in data else None
    return start


def _compile_plan(manifest: dict | None, source: Path | None) -> dict | None:
    """The compile decisions the run took already: its own manifest's, else (a branch's first start)
    those of the run in ``source`` it continues (its steps were flown by them)."""
    own = None if manifest is None else manifest.get(rundir.COMPILE_PLAN)
    if own is not None or source is None:
        return own
    try:
        return rundir.compile_plan_of(source)
    except BadInput:  # its manifest is damaged: the checkpoint alone continues, the plan is made anew
        return None


def _check_continuation(path: Path, data: dict, config: dict) -> dict:
    """Refuse a continuation whose config changes what cannot change; return what it changes."""
    diffs = differences(data["config"], config)
    if "algorithm.name" in diffs:  # every option of the one differs from the other's: no list of them
        was, asked = diffs["algorithm.name"]
        raise BadInput(
            f"{path} holds a run trained by algorithm={was}: it cannot continue as algorithm={asked}; continue it "
            f"with algorithm={was}, or give a new hydra.run.dir to start an algorithm={asked} run"
        )
    fixed = {k: v for k, v in diffs.items() if not _under(k, MAY_CHANGE)}
    if fixed:
        raise BadInput(
            f"{path} holds a run with another config: {listing(fixed)} cannot change when a run continues; "
            f"set them back, or give a new hydra.run.dir for a new run"
        )
    episodes = config["trainer"]["episodes"]
    if config["collector"]["name"] != "offline" and episodes < data["episode"]:
        raise BadInput(
            f"trainer.episodes={episodes} is not allowed: expected >= {data['episode']}, the episodes {path} has "
            f"done already"
        )
    return {k: v for k, v in diffs.items() if k != "trainer.resume"}


def _trained(data: dict, config: dict) -> bool:
    """Whether the checkpoint ends the training (an offline run's ends where its archive does:
    its results are written only then)."""
    return config["collector"]["name"] == "offline" or data["episode"] == config["trainer"]["episodes"]


def _say(path: Path, data: dict, config: dict, changes: dict) -> None:
    applied = f", applying {listing(changes)}" if changes else ""
    total = "" if config["collector"]["name"] == "offline" else f" of {config['trainer']['episodes']}"
    print(f"flockrl: continuing {path} from episode {data['episode']}{total}{applied}")


def load_training(path: str | Path, option: str = "trainer.resume") -> tuple[Path, dict]:
    """A checkpoint a run can continue from: its file and its content; ``option`` names it in errors."""
    return checkpoint.path_of(path), _resumable(path, checkpoint.load(path, option), option)


def _resumable(given, data: dict, option: str) -> dict:
    """A loaded checkpoint, checked to hold what an exact resume needs (an older format's converted);
    ``given`` is where ``option`` said it is."""
    path = checkpoint.path_of(given)
    if data["flockrl_checkpoint"] not in RESUMABLE or "replay" not in data:
        raise BadInput(
            f"{option}={str(given)!r}: {path} is a checkpoint of an older flockrl (format "
            f"{data['flockrl_checkpoint']}), which lacks what an exact resume needs: evaluate it with flockrl-eval"
        )
    if data.get("collector") is None:
        backend = data["config"]["collector"].get("backend")
        raise BadInput(
            f"{option}={str(given)!r} holds a run of collector.backend={backend}, whose workers' state the flockrl "
            f"that wrote it did not save: it cannot continue exactly; start it again"
        )
    damaged = checkpoint.damage(path, data)
    if damaged is not None:
        raise BadInput(
            f"{option}={str(given)!r}: the replay file {damaged.path}, which its checkpoint {path} (episode "
            f"{data['episode']}) needs, is damaged ({damaged.what}); {checkpoint.intact(path, option)}"
        )
    if data["flockrl_checkpoint"] == 3 and "source" not in data["collector"]:
        data["collector"] = _collector_state_of_format_3(data["collector"])
    if data["flockrl_checkpoint"] < 5 and "source" in data["collector"]:  # before the privileged group
        source = data["collector"]["source"]
        for local in source.get("workers", [source]):
            local["rollout"]["carrier"] = upgraded(local["rollout"]["carrier"])
    return data


#: Checkpoint formats a run continues from (format 3: its collector's state is converted; format 4:
#: its agents' keys are moved under "privileged", its replay files carry no SHA-256, their CRC-32s
#: are checked).
RESUMABLE = (3, 4, checkpoint.FORMAT)


def _collector_state_of_format_3(state: dict) -> dict:
    """A DAggerCollector state as format 3 saved it (TorchRL's carrier and trajectory pool beside
    the mixture's state), in today's layout: the same carrier, counter and streams."""
    rollout = {
        "carrier": state["carrier"],
        "next_trajectory": int(state["traj_pool"]["traj_id"]),
        "env_streams": state["env_streams"],
        "env": state["env"],
    }
    return {
        "episodes": state["episodes"],
        "trajectories": state["trajectories"],
        "source": {"mixture": state["mixture"], "rollout": rollout},
    }


class TrainingState:
    """A training run's state, as its checkpoints hold it: the ``algorithm`` (its controller, its own
    state and its collector's) and the ``replay`` log of the run in ``out`` with the resolved
    ``config``, its clock (the elapsed time survives a resume) and torch's global random stream."""

    def __init__(self, out: Path, config: dict, algorithm, replay: checkpoint.ReplayLog):
        self.out, self.config, self.algorithm, self.replay = out, config, algorithm, replay
        self.clock = time.perf_counter()

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.clock

    def restore(self, start: Continuation) -> None:
        """Continue from ``start``'s checkpoint: weights, optimizer (at the config's learning rate
        and schedule, which may change), collector, torch's random stream, the buffer and the clock."""
        data, source = start.data, start.source
        kind, now = data["config"]["collector"]["name"], self.config["collector"]["name"]
        if kind != now:
            raise BadInput(f"the checkpoint {source} continues a collector={kind} run, not collector={now}")
        self.algorithm.load_state_dict(data["learner"], trained.policy_from(data, source).state_dict())
        self.algorithm.collector.load_state_dict(data["collector"])
        self.replay.load(data["replay"], source, self.algorithm.replay)
        torch.set_rng_state(data["torch_rng"])
        self.clock = time.perf_counter() - data["elapsed_s"]

    def save(self) -> None:
        """Commit the checkpoint of the run at the collector's episode (see flockrl.app.rundir.checkpoint)."""
        policy = self.algorithm.controller()
        data = {
            "policy": {"arch": policy.config(), "state_dict": policy.state_dict()},
            "config": self.config,
            "episode": self.algorithm.collector.episodes,
            "learner": self.algorithm.state_dict(),
            "collector": self.algorithm.collector.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "elapsed_s": self.elapsed,
            "metrics": rundir.metrics_state(self.out),
        }
        checkpoint.save(self.out, data, self.replay, checkpoint.last_checkpoint(self.out))


def write_row(out, metrics, row: dict) -> None:
    """One round's line of ``metrics.jsonl``, on the OS's side before the round's checkpoint."""
    try:
        files.write(metrics, (json.dumps(row, allow_nan=False) + "\n").encode())
        metrics.flush()
    except OSError as error:
        intact = f"{checkpoint.last_checkpoint(out)}; run the same command again to continue"
        raise files.cannot_write(out / rundir.METRICS, error, intact) from None
