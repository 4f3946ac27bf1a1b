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

from flockrl.app import checkpoint
from flockrl.errors import BadInput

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


APP_NAMES = {"train": "flockrl-train", "eval": "flockrl-eval", "export": "flockrl-export", "fly": "flockrl-fly"}
VERBS = {"train": "train", "eval": "evaluate", "export": "export", "fly": "fly"}


def look(directory: Path, app: str) -> tuple[dict | None, list[str]]:
    """What ``directory`` holds for ``app`` ("train", "eval", "export", "fly"): its manifest (None: no run yet)
    and the run outputs there; another app's run, or outputs without a manifest, are refused."""
    manifest, found = read_manifest(directory), outputs(directory)
    if manifest is None and found:
        raise BadInput(
            f"hydra.run.dir={str(directory)!r} holds {', '.join(found)} but no {MANIFEST} (another program's or "
            f"an older flockrl's run): {APP_NAMES[app]} does not overwrite them; give another hydra.run.dir"
        )
    if manifest is not None and manifest["app"] != app:
        raise BadInput(
            f"hydra.run.dir={str(directory)!r} holds a flockrl-{manifest['app']} run: {VERBS[app]} into another "
            "hydra.run.dir"
        )
    return manifest, found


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
