"""A run directory: what it holds, and whether a run starts, continues or is refused there.

Besides Hydra's ``.hydra/`` and log, a run writes ``run.json`` (the app and the config in
effect), ``metrics.jsonl``, ``results.json``, ``plots/``, its archive (``archive.mcap``, then
``archive_001.mcap``, ... for each continuation) and, for flockrl-train, its checkpoint
(``checkpoint.pt`` and ``replay/``, see :mod:`flockrl.app.checkpoint`).

Into a directory that holds a run, flockrl-train continues it (the same command again, a
requeued Slurm job): from its checkpoint, with the keys of :data:`MAY_CHANGE` applied and said,
and refused if any other key differs. flockrl-eval finds its evaluation done, or redoes an
interrupted one. Anything else is refused: a run never overwrites what another wrote.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import signal
import socket
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from flockrl.app import checkpoint
from flockrl.errors import BadInput

MANIFEST = "run.json"
METRICS = "metrics.jsonl"
RESULTS = "results.json"
LOCK = ".flockrl.lock"
#: What a run writes (besides its archive): any of them marks a directory as holding a run.
OUTPUTS = (MANIFEST, METRICS, RESULTS, "plots", checkpoint.NAME, checkpoint.REPLAY)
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
)
#: What an evaluation's results do not depend on: a finished one with other values of these is done.
EVAL_IGNORES = ("trainer", "collector", "archive", "record", "logger", "env", "device", "threads")


STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT)


class Stop(BaseException):
    """A stop signal that could not wait for the end of a round (not an Exception: nothing catches it by accident)."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class StopSignals:
    """SIGTERM and SIGINT: while ``deferred``, the first one is noted (``received``) for the loop
    to stop at the end of its round; otherwise, or the second time, :class:`Stop` is raised."""

    def __init__(self):
        self.deferred, self.received, self._previous = False, None, {}

    def _handle(self, signum, frame):
        if self.deferred and self.received is None:
            self.received = signum
            print(
                f"flockrl: {signal.Signals(signum).name}: stopping after the round in flight (again: at once)",
                file=sys.stderr,
                flush=True,
            )
            return
        raise Stop(signum)

    def __enter__(self) -> StopSignals:
        try:
            self._previous = {s: signal.signal(s, self._handle) for s in STOP_SIGNALS}
        except ValueError:  # not the main thread (some launchers): the default handling stays
            self._previous = {}
        return self

    def __exit__(self, *exc) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)


def flatten(config: dict, prefix: str = "") -> dict[str, Any]:
    """``{"trainer": {"lr": 1e-3}}`` as ``{"trainer.lr": 1e-3}`` (lists stay values)."""
    flat = {}
    for key, value in config.items():
        if isinstance(value, dict) and value:
            flat |= flatten(value, f"{prefix}{key}.")
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def _under(key: str, prefixes) -> bool:
    return any(key == p or key.startswith(p + ".") for p in prefixes)


#: Options added since runs were first written, with the value that means what the runs did
#: before: a run written without one continues when it has that value.
ADDED_OPTIONS = {
    "trainer.loss": "mse",
    "trainer.huber_delta": 1.0,
    "trainer.clip_prediction": False,
    "trainer.lr_schedule": "constant",
    "trainer.lr_final": 0.0,
    "eval.validation_episodes": 0,
    "eval.validation_seed": 777,
}


def differences(old: dict, new: dict) -> dict[str, tuple[Any, Any]]:
    """The keys whose values differ between two resolved configs: ``key -> (old, new)``."""
    a, b = flatten(old), flatten(new)
    a = {k: v for k, v in ADDED_OPTIONS.items() if k in b} | a  # an older run: the behaviour it had
    missing = object()
    return {k: (a.get(k, missing), b.get(k, missing)) for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)}


def _listing(diffs: dict) -> str:
    def show(value):
        return "(none)" if not isinstance(value, (str, int, float, list, bool, type(None))) else repr(value)

    return ", ".join(f"{k}: {show(old)} -> {show(new)}" for k, (old, new) in diffs.items())


def outputs(directory: Path) -> list[str]:
    """The run outputs ``directory`` holds (its archive files included)."""
    found = [name for name in OUTPUTS if (directory / name).exists()]
    return found + sorted(p.name for p in directory.glob("*.mcap"))


def read_manifest(directory: Path) -> dict | None:
    path = directory / MANIFEST
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text())
        if not isinstance(manifest, dict) or "app" not in manifest or "config" not in manifest:
            raise ValueError("not a run manifest")
    except ValueError as err:
        raise BadInput(f"{path} is not a flockrl run manifest ({err}): give another hydra.run.dir") from None
    return manifest


def write_manifest(directory: Path, app: str, config: dict) -> None:
    tmp = directory / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps({"app": app, "config": config}, indent=1))
    tmp.replace(directory / MANIFEST)


@contextlib.contextmanager
def lock(directory: Path) -> Iterator[None]:
    """One run at a time in ``directory``: a second one (the same command started twice, a job
    requeued while the first still runs) is refused instead of interleaving its writes."""
    directory.mkdir(parents=True, exist_ok=True)
    with open(directory / LOCK, "a+") as file:
        try:
            fcntl.flock(file, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            file.seek(0)
            holder = file.read().strip() or "another process"
            raise BadInput(
                f"hydra.run.dir={str(directory)!r} is in use by another flockrl run ({holder}): wait for it to "
                "end, or give another hydra.run.dir"
            ) from None
        except OSError:  # a file system without locks: go on unguarded
            pass
        file.seek(0)
        file.truncate()
        file.write(f"pid {os.getpid()} on {socket.gethostname()}\n")
        file.flush()
        yield


def _refuse_foreign(directory: Path, found: list[str], app: str) -> None:
    raise BadInput(
        f"hydra.run.dir={str(directory)!r} holds {', '.join(found)} but no {MANIFEST} (another program's or an "
        f"older flockrl's run): {app} does not overwrite them; give another hydra.run.dir"
    )


class Continuation:
    """How a training run starts in its directory: afresh, or from a checkpoint.

    ``data`` is the checkpoint to continue from (None: from scratch), ``source`` its run
    directory; ``here``: the directory held this run already (its archive gets a new segment);
    ``done``: the run is complete (trained and evaluated), nothing is left to do.
    """

    def __init__(self, data: dict | None = None, source: Path | None = None, here: bool = False, done: bool = False):
        self.data, self.source, self.here, self.done = data, source, here, done

    @property
    def episode(self) -> int:
        return 0 if self.data is None else self.data["episode"]


def start_training(directory: Path, config: dict) -> Continuation:
    """Decide how flockrl-train starts in ``directory`` with ``config`` (the resolved config);
    refuse what it cannot do there. Writes the manifest of the run it starts or continues."""
    manifest, found = read_manifest(directory), outputs(directory)
    resume = config["trainer"]["resume"]
    branch = resume is not None and checkpoint.path_of(resume).parent.resolve() != directory.resolve()
    if manifest is None and found:
        _refuse_foreign(directory, found, "flockrl-train")
    if manifest is not None and manifest["app"] != "train":
        raise BadInput(
            f"hydra.run.dir={str(directory)!r} holds a flockrl-{manifest['app']} run: train into another hydra.run.dir"
        )
    if branch and manifest is not None and manifest["config"]["trainer"]["resume"] != resume:
        raise BadInput(
            f"trainer.resume={resume!r} continues another run, but hydra.run.dir={str(directory)!r} holds a run "
            f"already ({', '.join(found)}): give a new hydra.run.dir to branch off {resume}"
        )
    own = directory / checkpoint.NAME
    if own.is_file():
        data = checkpoint.load(directory, "hydra.run.dir")
        changes = _check_continuation(own, data, config)
        if _trained(data, config) and (directory / RESULTS).is_file():
            return Continuation(data, directory, here=True, done=True)
        own, data = checkpoint.load_training(directory, "hydra.run.dir")
        _say(own, data, config, changes)
        write_manifest(directory, "train", config)
        return Continuation(data, directory, here=True)
    if branch:  # a new branch off another run (or one stopped before its first checkpoint)
        path, data = checkpoint.load_training(checkpoint.path_of(resume))
        _say(path, data, config, _check_continuation(path, data, config))
        write_manifest(directory, "train", config)
        return Continuation(data, path.parent, here=manifest is not None)
    if manifest is not None:  # stopped before its first checkpoint: it starts again
        _check_continuation(directory / MANIFEST, {"config": manifest["config"], "episode": 0}, config)
    write_manifest(directory, "train", config)
    return Continuation(here=manifest is not None)


def _check_continuation(path: Path, data: dict, config: dict) -> dict:
    """Refuse a continuation whose config changes what cannot change; return what it changes."""
    diffs = differences(data["config"], config)
    fixed = {k: v for k, v in diffs.items() if not _under(k, MAY_CHANGE)}
    if fixed:
        raise BadInput(
            f"{path} holds a run with another config: {_listing(fixed)} cannot change when a run continues; "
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
    applied = f", applying {_listing(changes)}" if changes else ""
    total = "" if config["collector"]["name"] == "offline" else f" of {config['trainer']['episodes']}"
    print(f"flockrl: continuing {path} from episode {data['episode']}{total}{applied}")


def start_evaluation(directory: Path, config: dict) -> bool:
    """Decide how flockrl-eval starts in ``directory``: True if its evaluation is done already."""
    manifest, found = read_manifest(directory), outputs(directory)
    if manifest is None:
        if found:
            _refuse_foreign(directory, found, "flockrl-eval")
        write_manifest(directory, "eval", config)
        return False
    if manifest["app"] != "eval":
        raise BadInput(
            f"hydra.run.dir={str(directory)!r} holds a flockrl-{manifest['app']} run: evaluate into another "
            "hydra.run.dir"
        )
    diffs = {k: v for k, v in differences(manifest["config"], config).items() if not _under(k, EVAL_IGNORES)}
    if diffs:
        raise BadInput(
            f"hydra.run.dir={str(directory)!r} holds an evaluation with another config ({_listing(diffs)}): give "
            "another hydra.run.dir"
        )
    return (directory / RESULTS).is_file()


def continue_metrics(directory: Path, episode: int) -> None:
    """``metrics.jsonl`` as it stood at ``episode``: the rows of the rounds after it (which the
    continued run redoes, to the bit) are dropped, and so is a row cut off by a kill."""
    path = directory / METRICS
    if not path.is_file():
        return
    lines = path.read_text().splitlines(keepends=True)
    kept = []
    for line in lines:
        try:
            row = json.loads(line)
        except ValueError:
            continue
        if line.endswith("\n") and row.get("episode", 0) <= episode:
            kept.append(line)
    if len(kept) != len(lines):
        tmp = path.with_name(METRICS + ".tmp")
        tmp.write_text("".join(kept))
        tmp.replace(path)


def archive_segment(base: Path, continuing: bool) -> tuple[Path, dict[str, int]]:
    """The file a run records into, and per source the last episode earlier segments hold.

    ``base`` is the run's archive (``archive.mcap``). A continuing run writes the next segment
    beside it (``archive_001.mcap``, ...) and leaves out the episodes an earlier segment holds
    complete (a killed run's round in flight, redone to the bit).
    """
    from flockrl.archive.check import file_info

    segments = [base] + sorted(base.parent.glob(f"{base.stem}_[0-9][0-9][0-9].mcap"))
    existing = [f for f in segments if f.is_file()]
    if not existing:
        return base, {}
    if not continuing:
        raise BadInput(
            f"record.path={str(base)!r} exists already (another run's archive): a run does not overwrite it; "
            "give another record.path"
        )
    held: dict[str, int] = {}
    for info in map(file_info, existing):
        for source, number in info.last_episode.items():
            held[source] = max(number, held.get(source, -1))
    index = 1 + max(0 if f == base else int(f.stem.rsplit("_", 1)[1]) for f in existing)
    return base.with_name(f"{base.stem}_{index:03d}.mcap"), held
