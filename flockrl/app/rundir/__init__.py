"""A run directory (``hydra.run.dir``): every file a flockrl run writes there, each named once
here; which app's run it holds (its manifest ``run.json``), its lock and its result file, sealed;
and what a continued run carries on (``metrics.jsonl`` cut back to its checkpoint, the archive's
next segment). Torch-free: the apps read it before anything heavy loads.

Besides Hydra's config folder and log (:func:`hydra_files`), a run writes

* :data:`MANIFEST` (``run.json``): the app, the config in effect, the SHA-256 of its result
  file and the compile plan's decisions (:data:`COMPILE_PLAN`), itself sealed with its own
  SHA-256 (:func:`write_manifest`, :func:`read_manifest`, :func:`write_compile_plan`);
* its result, once: :data:`RESULTS` (flockrl-train, flockrl-eval), :data:`EXPORT` (flockrl-export,
  beside its :data:`MODEL`) or :data:`FLIGHT` (flockrl-fly, beside its :data:`ROBOTS`' logs)
  (:func:`write_results`, :func:`read_results`), and :data:`PLOTS`;
* for flockrl-train, :data:`METRICS` (a line a round, :func:`continue_metrics`) and its
  checkpoint, :data:`CHECKPOINT` with its :data:`REPLAY` files and the one before it,
  :data:`PREVIOUS_CHECKPOINT` (:mod:`flockrl.app.rundir.checkpoint`; the policy it holds:
  :mod:`~flockrl.app.rundir.trained`; how a run continues from it:
  :mod:`~flockrl.app.rundir.resume`);
* its archive, :data:`ARCHIVE` (a flight's :data:`FLIGHT_ARCHIVE`), then ``archive_001.mcap``, ...
  for each continuation (:func:`archive_segment`).

A run never overwrites what another wrote: one at a time holds a directory (:func:`lock`), a
directory's manifest says whose run it holds (:func:`look`), and a directory without one that
holds anything but Hydra's files is refused (:func:`refuse_unclaimed`; before Hydra writes into
it: :mod:`flockrl.app.rundir.callback`). How flockrl-eval redoes or finds its evaluation is
:mod:`flockrl.app.eval_app`'s.

Examples:
    >>> from flockrl.app import rundir
    >>> rundir.MANIFEST, rundir.METRICS, rundir.CHECKPOINT
    ('run.json', 'metrics.jsonl', 'checkpoint.pt')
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
from flockrl.app.config.command_line import APP_NAMES
from flockrl.errors import BadInput
from flockrl.options import LOGGERS

MANIFEST = "run.json"
METRICS = "metrics.jsonl"
RESULTS = "results.json"
EXPORT = "export.json"
FLIGHT = "flight.json"
PLOTS = "plots"
MODEL = "model"
ROBOTS = "robots"
CHECKPOINT = "checkpoint.pt"
#: The checkpoint before the last, kept with its replay files: a damaged checkpoint.pt costs a round.
PREVIOUS_CHECKPOINT = "checkpoint.prev.pt"
REPLAY = "replay"
ARCHIVE = "archive.mcap"
FLIGHT_ARCHIVE = "flight.mcap"
LOCK = ".flockrl.lock"
#: The manifest's entry of the compile plan's decisions, by env (:mod:`flockrl.app.machine.compile_plan`).
COMPILE_PLAN = "compile_plan"
#: What a run writes (besides its archive): any of them marks a directory as holding a run.
OUTPUTS = (MANIFEST, METRICS, RESULTS, PLOTS, CHECKPOINT, REPLAY, FLIGHT, EXPORT, MODEL, ROBOTS)
#: What else a run may leave in its directory: the previous checkpoint, the lock, the trackers' folders.
LEFT = (PREVIOUS_CHECKPOINT, LOCK, *LOGGERS)


def hydra_files(hydra=None) -> set[str]:
    """What Hydra writes into a job's directory before the job begins: its config folder and the
    job's log; ``hydra``: the job's Hydra config (by default this job's; not under Hydra: the
    config folder)."""
    if hydra is None:
        try:
            from hydra.core.hydra_config import HydraConfig

            hydra = HydraConfig.get()
        except (ImportError, ValueError):  # not under Hydra
            return {".hydra"}
    return {hydra.output_subdir or ".hydra", f"{hydra.job.name}.log"}


def outputs(directory: Path) -> list[str]:
    """The run outputs ``directory`` holds (its archive files included)."""
    found = [name for name in OUTPUTS if (directory / name).exists()]
    return found + sorted(p.name for p in directory.glob("*.mcap"))


def foreign(directory: Path, hydras: set[str] | None = None) -> list[str]:
    """What ``directory`` holds that no flockrl run nor Hydra (``hydras``: what it writes for the
    job; by default this job's) wrote there."""
    ours = set(OUTPUTS) | set(LEFT) | (hydra_files() if hydras is None else hydras)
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


def _recorded(app: str) -> str:
    """How ``run.json`` names ``app`` (a key of :data:`~flockrl.app.config.command_line.APP_NAMES`:
    "train", "evaluate", "export", "fly"): its command less ``flockrl-``, "eval" for flockrl-eval."""
    return APP_NAMES[app].removeprefix("flockrl-")


def _seal_manifest(directory: Path, content: dict) -> None:
    files.write_atomically(directory / MANIFEST, files.seal(content).encode())


def write_manifest(directory: Path, app: str, config: dict, compile_plan: dict | None = None) -> None:
    """``run.json`` of a run of ``app`` ("train", "evaluate", "export", "fly") with the config in
    effect and the ``compile_plan`` decisions the run took already; :func:`write_results` adds the
    SHA-256 of its result file once written."""
    plan = {COMPILE_PLAN: compile_plan} if compile_plan else {}
    _seal_manifest(directory, {"app": _recorded(app), "config": config, **plan})


def compile_plan_of(directory: Path) -> dict:
    """The compile plan's decisions ``run.json`` keeps (none: no manifest, or none taken yet)."""
    manifest = read_manifest(directory)
    return {} if manifest is None else manifest.get(COMPILE_PLAN, {})


def write_compile_plan(directory: Path, decisions: dict) -> None:
    """The compile plan's ``decisions`` into ``run.json`` (where there is one: a run's, not a library's)."""
    manifest = read_manifest(directory)
    if manifest is not None:
        _seal_manifest(directory, manifest | {COMPILE_PLAN: decisions})


def write_results(directory: Path, text: str, intact: str, name: str = RESULTS) -> None:
    """The app's result file ``name`` (results.json; flockrl-export's export.json, flockrl-fly's
    flight.json) whole or not at all, and its SHA-256 in ``run.json`` (dropped while it is
    written, so that no instant holds a stale one); ``intact`` says what a failure leaves."""
    manifest = read_manifest(directory)
    if manifest is not None and "results" in manifest:
        _seal_manifest(directory, {k: v for k, v in manifest.items() if k != "results"})
    files.write_atomically(directory / name, text.encode(), intact)
    if manifest is not None:
        _seal_manifest(directory, manifest | {"results": files.digest(text.encode())})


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


def look(directory: Path, app: str, hydras: set[str] | None = None) -> tuple[dict | None, list[str]]:
    """What ``directory`` holds for ``app`` ("train", "evaluate", "export", "fly"): its manifest
    (None: no run yet) and the run outputs there; another app's run, or files without a manifest
    (run outputs or anything else but what Hydra wrote for the job: ``hydras``, by default this
    job's), are refused."""
    manifest, found = read_manifest(directory), outputs(directory)
    if manifest is None:
        refuse_unclaimed(directory, app, hydras)
    if manifest is not None and manifest["app"] != _recorded(app):
        raise BadInput(
            f"hydra.run.dir={str(directory)!r} holds a flockrl-{manifest['app']} run: {app} into another hydra.run.dir"
        )
    return manifest, found


def refuse_unclaimed(directory: Path, app: str, hydras: set[str] | None = None) -> None:
    """A directory without a manifest that holds anything (run outputs, or any file but what Hydra
    writes for the job: ``hydras``, by default this job's) is not written into: it is refused with
    what it holds."""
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
        files.write_atomically(path, kept)


def archive_segment(base: Path, continuing: bool) -> tuple[Path, dict[str, int]]:
    """The file a run records into, and per source the last episode earlier segments hold.

    ``base`` is the run's archive (:data:`ARCHIVE`). A continuing run writes the next segment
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
