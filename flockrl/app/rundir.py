"""A run directory: what a run writes there and whether a directory holds one; its manifest
(``run.json``: the app and the config in effect) and lock; and the
files a continued run carries on (``metrics.jsonl`` cut back to its checkpoint, the archive's
next segment).

Besides Hydra's ``.hydra/`` and log, a run writes ``run.json``, ``metrics.jsonl``,
``results.json``, ``plots/``, its archive (``archive.mcap``, then ``archive_001.mcap``, ... for
each continuation) and, for flockrl-train, its checkpoint (``checkpoint.pt`` and ``replay/``,
see :mod:`flockrl.app.checkpoint`). A run never overwrites what another wrote: how flockrl-train
continues in a directory is :mod:`flockrl.app.resume`'s, how flockrl-eval redoes or finds its
evaluation :mod:`flockrl.app.eval_app`'s.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import socket
from collections.abc import Iterator
from pathlib import Path

from flockrl import files
from flockrl.app import checkpoint
from flockrl.errors import BadInput
from flockrl.options import LOGGERS

MANIFEST = "run.json"
METRICS = "metrics.jsonl"
RESULTS = "results.json"
FLIGHT = "flight.json"
LOCK = ".flockrl.lock"
#: What a run writes (besides its archive): any of them marks a directory as holding a run.
OUTPUTS = (
    MANIFEST,
    METRICS,
    RESULTS,
    "plots",
    checkpoint.NAME,
    checkpoint.REPLAY,
    FLIGHT,
    "export.json",
    "model",
    "robots",
)
#: What else a run may leave in its directory: the previous checkpoint, the lock, the trackers' folders.
LEFT = (checkpoint.PREVIOUS, LOCK, *LOGGERS)


def outputs(directory: Path) -> list[str]:
    """The run outputs ``directory`` holds (its archive files included)."""
    found = [name for name in OUTPUTS if (directory / name).exists()]
    return found + sorted(p.name for p in directory.glob("*.mcap"))


def _hydras() -> set[str]:
    """What Hydra wrote into this job's directory before the job began: its config folder, the job's log."""
    try:
        from hydra.core.hydra_config import HydraConfig

        hydra = HydraConfig.get()
    except (ImportError, ValueError):  # not under Hydra
        return {".hydra"}
    return {hydra.output_subdir or ".hydra", f"{hydra.job.name}.log"}


def foreign(directory: Path, hydras: set[str] | None = None) -> list[str]:
    """What ``directory`` holds that no flockrl run nor Hydra (``hydras``: what it writes for the
    job; by default this job's) wrote there."""
    ours = set(OUTPUTS) | set(LEFT) | (_hydras() if hydras is None else hydras)
    ours |= {f"{name}.tmp" for name in ours}  # a killed write's leftovers
    held = sorted(p.name for p in directory.iterdir()) if directory.is_dir() else []
    return [name for name in held if name not in ours and not name.endswith((".mcap", ".mcap.tmp"))]


def _damaged(path: Path, what: str) -> BadInput:
    return BadInput(
        f"{path} is damaged ({what}): the run's checkpoint holds its config; give a new hydra.run.dir, with "
        f"trainer.resume={path.parent} to continue the run there from its checkpoint, or without to start again"
    )


def read_manifest(directory: Path) -> dict | None:
    """``run.json``, once its SHA-256 checks (one an older flockrl wrote has none: read unverified)."""
    path = directory / MANIFEST
    if not path.is_file():
        return None
    try:
        manifest, _ = files.unseal(path.read_text())
    except (ValueError, UnicodeDecodeError) as err:
        raise _damaged(path, str(err)) from None
    if "app" not in manifest or "config" not in manifest:
        raise BadInput(f"{path} is not a flockrl run manifest: give another hydra.run.dir")
    return manifest


def write_manifest(directory: Path, app: str, config: dict, results: str | None = None) -> None:
    """``run.json``: the app, the config in effect and the SHA-256 of ``results.json`` once written."""
    content = {"app": app, "config": config} | ({"results": results} if results is not None else {})
    try:
        files.write_atomically(directory / MANIFEST, files.seal(content).encode())
    except OSError as error:
        raise BadInput(f"cannot write {directory / MANIFEST} ({files.why(error)}): free some space") from None


def write_results(directory: Path, text: str, intact: str, name: str = RESULTS) -> None:
    """The app's result file ``name`` (results.json; flockrl-export's export.json, flockrl-fly's
    flight.json) whole or not at all, and its SHA-256 in ``run.json`` (dropped while it is
    written, so that no instant holds a stale one); ``intact`` says what a failure leaves."""
    manifest = read_manifest(directory)
    if manifest is not None and "results" in manifest:
        write_manifest(directory, manifest["app"], manifest["config"])
    try:
        files.write_atomically(directory / name, text.encode())
    except OSError as error:
        raise BadInput(f"cannot write {directory / name} ({files.why(error)}): free some space; {intact}") from None
    if manifest is not None:
        write_manifest(directory, manifest["app"], manifest["config"], files.digest(text.encode()))


def seal_results(directory: Path, name: str, intact: str) -> None:
    """The result file ``name`` another module wrote (flight.json), rewritten through the write
    path with its SHA-256 in ``run.json``, as :func:`write_results` writes one."""
    write_results(directory, (directory / name).read_text(), intact, name)


def read_results(directory: Path, name: str = RESULTS) -> dict:
    """The result file ``name``, once its SHA-256 is the one ``run.json`` records (where it records one)."""
    path = directory / name
    data = path.read_bytes()
    manifest = read_manifest(directory)
    recorded = None if manifest is None else manifest.get("results")
    if recorded is not None and files.digest(data) != recorded:
        raise BadInput(
            f"{path} is damaged (its SHA-256 is not the one {MANIFEST} records): what it was made from is "
            f"intact; remove {path} and run the same command again to redo it"
        )
    try:
        return json.loads(data)
    except ValueError as err:
        raise BadInput(f"{path} is damaged ({err}): remove it and run the same command again") from None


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


APP_NAMES = {"train": "flockrl-train", "eval": "flockrl-eval", "export": "flockrl-export", "fly": "flockrl-fly"}
VERBS = {"train": "train", "eval": "evaluate", "export": "export", "fly": "fly"}


def look(directory: Path, app: str) -> tuple[dict | None, list[str]]:
    """What ``directory`` holds for ``app`` ("train", "eval", "export", "fly"): its manifest (None:
    no run yet) and the run outputs there; another app's run, or files without a manifest (run
    outputs or anything else but what Hydra wrote for this job), are refused."""
    manifest, found = read_manifest(directory), outputs(directory)
    if manifest is None:
        refuse_unclaimed(directory, app)
    if manifest is not None and manifest["app"] != app:
        raise BadInput(
            f"hydra.run.dir={str(directory)!r} holds a flockrl-{manifest['app']} run: {VERBS[app]} into another "
            "hydra.run.dir"
        )
    return manifest, found


def refuse_unclaimed(directory: Path, app: str, hydras: set[str] | None = None) -> None:
    """A directory without a manifest that holds anything (run outputs, or any file but what Hydra
    writes for the job) is not written into: it is refused with what it holds."""
    found = outputs(directory)
    held = found + [name for name in foreign(directory, hydras) if name not in found]
    if held and not (directory / MANIFEST).is_file():
        listed = ", ".join(held[:6]) + (f" and {len(held) - 6} more" if len(held) > 6 else "")
        raise BadInput(
            f"hydra.run.dir={str(directory)!r} holds {listed} but no {MANIFEST} (another program's or an older "
            f"flockrl's files): {APP_NAMES[app]} does not write into them; give another hydra.run.dir"
        )


def metrics_state(directory: Path) -> dict:
    """What a checkpoint records of ``metrics.jsonl``: its length and SHA-256."""
    path = directory / METRICS
    data = path.read_bytes() if path.is_file() else b""
    return {"bytes": len(data), "sha256": files.digest(data)}


def check_metrics(directory: Path, state: dict, episode: int) -> None:
    """``metrics.jsonl`` holds, up to its checkpoint's length, what the checkpoint recorded."""
    path = directory / METRICS
    data = path.read_bytes()[: state["bytes"]] if path.is_file() else b""
    if len(data) != state["bytes"] or files.digest(data) != state["sha256"]:
        what = "cut short" if len(data) < state["bytes"] else "its SHA-256 is not the one the checkpoint recorded"
        raise BadInput(
            f"{path} is damaged ({what}): its checkpoint (episode {episode}) and replay files are intact; give a "
            f"new hydra.run.dir with trainer.resume={directory} to continue the run there (its metrics.jsonl then "
            "starts after that episode)"
        )


def continue_metrics(directory: Path, episode: int, length: int | None = None) -> None:
    """``metrics.jsonl`` as it stood at ``episode``: the rows of the rounds after it (which the
    continued run redoes, to the bit) are dropped, and so is a row cut off by a kill. ``length``:
    the bytes the checkpoint recorded (checked already); without it, the rows are read."""
    path = directory / METRICS
    if not path.is_file():
        return
    data = path.read_bytes()
    if length is not None:
        kept = data[:length]
    else:
        kept = b""
        for line in data.splitlines(keepends=True):
            try:
                row = json.loads(line)
            except ValueError:
                continue
            if line.endswith(b"\n") and row.get("episode", 0) <= episode:
                kept += line
    if kept != data:
        try:
            files.write_atomically(path, kept)
        except OSError as error:
            raise BadInput(f"cannot write {path} ({files.why(error)}): free some space") from None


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
