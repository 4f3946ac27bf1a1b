"""Checkpoints: a trained policy (architecture, what it observes, weights), the resolved config
and the training state a resume needs, as one unit; committing, loading and checking them. The
policy it holds, and a checkpoint chosen by its architecture: :mod:`flockrl.app.rundir.trained`.

A run directory's checkpoint is ``checkpoint.pt`` and the replay files it names:

* ``checkpoint.pt``, a ``torch.save``'d dict: ``flockrl_checkpoint`` (the format), ``policy``
  (``arch``: K, shift, hidden, activation, input_norm; ``state_dict``), ``config`` (the run's resolved
  config), ``episode``, and the training state: ``learner`` (Adam, the batches' random stream),
  ``collector`` (the beta schedule, every random stream, the pending initial flocks),
  ``torch_rng`` (torch's global stream), ``elapsed_s``, ``metrics`` (the length and SHA-256 of
  ``metrics.jsonl`` at the checkpoint) and ``replay`` (the files below, each with its SHA-256);
* ``replay/<episode>.pt``: the steps one round added to the replay buffer (the learner's input and
  the label), written as the round is added. The buffer is the last ``trainer.buffer_capacity``
  steps of these files, rebuilt exactly as it was (same order, same slots) on resume.

:func:`save` commits a checkpoint by renaming a complete, synced ``checkpoint.pt`` over the old
one once every replay file it names is on disk; the old one stays as ``checkpoint.prev.pt``
with its replay files, and replay files neither needs are removed afterwards. A kill at any
instant thus leaves the previous checkpoint or the new one, each with all its files: never a
mixture. A checkpoint is small (a step is written once, by its round): one follows every round.

Every file is read back only once its checksums check (:func:`verified`: the zip records'
CRC-32s torch writes, and the SHA-256 the checkpoint recorded for each replay file); a damaged
one is named (:class:`Damaged`) with what is intact and how to go on (:func:`intact`).
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from flockrl import files
from flockrl.app.rundir import CHECKPOINT, PREVIOUS_CHECKPOINT, REPLAY
from flockrl.errors import BadInput
from flockrl.keys import GROUP, PRIVILEGED, upgraded

#: The format this flockrl writes: 5, with checksums (each replay file's SHA-256, metrics.jsonl's
#: length and SHA-256) and what an agent may not observe under "privileged". Formats 3 and 4 are
#: read unverified beyond their zip CRC-32s, their agents' keys moved (``keys.legacy``).
FORMAT = 5
#: Formats whose policy this flockrl reads (format 2 checkpoints evaluate, but do not resume).
READABLE = (2, 3, 4, FORMAT)


class Damaged(BadInput):
    """A file a run reads back whose checksum does not check (or that does not read at all)."""

    def __init__(self, path: Path, what: str):
        super().__init__(f"{path} is damaged ({what})")
        self.path, self.what = Path(path), what


def serialized(data) -> bytes:
    """``torch.save`` into memory (a failed write then says why; torch's own message does not)."""
    buffer = io.BytesIO()
    torch.save(data, buffer)
    return buffer.getvalue()


def verified(path: Path, sha256: str | None = None) -> bytes:
    """The bytes of a ``torch.save`` file once its checksums check: every zip record's CRC-32
    and, where given, the SHA-256 it was written with; :class:`Damaged` where they do not."""
    blob = Path(path).read_bytes()
    why = files.zip_damage(blob)
    if why is not None:
        raise Damaged(path, why)
    if sha256 is not None and files.digest(blob) != sha256:
        raise Damaged(path, "its SHA-256 is not the one its checkpoint recorded")
    return blob


def read(path: Path, sha256: str | None = None, blob: bytes | None = None):
    """A ``torch.save`` file (or its ``blob``, verified already), read once its checksums check."""
    blob = verified(path, sha256) if blob is None else blob
    try:
        return torch.load(io.BytesIO(blob), map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - sound bytes that are no torch file: foreign, not damaged
        raise Damaged(path, f"it is not a file torch.save wrote: {type(err).__name__}") from None


def _plain(steps: TensorDictBase) -> dict:
    """Steps as plain tensors and the batch size of each nested TensorDict (what weights_only loads)."""
    keys = [k if isinstance(k, tuple) else (k,) for k in steps.keys(True)]
    sizes = {"/".join(k): list(steps.get(k).batch_size) for k in keys if isinstance(steps.get(k), TensorDictBase)}
    return {"steps": steps.cpu().to_dict(), "batch_sizes": sizes}


def _steps(data: dict, count: int) -> TensorDict:
    """Steps as :func:`_plain` wrote them (an older flockrl's label under ``"agents"``: moved to
    where it lives now, ``"privileged"``)."""
    steps = TensorDict.from_dict(upgraded(data["steps"]), batch_size=[count])
    sizes = dict(data["batch_sizes"])
    if PRIVILEGED in steps.keys() and PRIVILEGED not in sizes and GROUP in sizes:  # the group it came from
        sizes[PRIVILEGED] = sizes[GROUP]
    for key, size in sorted(sizes.items(), key=lambda item: item[0].count("/")):
        steps.get(tuple(key.split("/"))).batch_size = torch.Size(size)
    return steps


def replay_files(state: dict) -> list[tuple[str, int, int, str | None]]:
    """A checkpoint's replay files as ``(name, first, steps, sha256)`` (None: an older flockrl
    recorded no SHA-256; the file's CRC-32s are still checked)."""
    return [(f[0], f[1], f[2], f[3] if len(f) > 3 else None) for f in state["files"]]


class ReplayLog:
    """The replay buffer's steps on disk, one file per round, in the order they were added.

    ``total`` counts every step ever added; ``files`` lists ``(name, first, steps, sha256)`` of
    the rounds still needed (their ``first`` is the step count before them); ``committed`` names
    the files the last committed checkpoint needs, ``previous`` those of the one before it (kept
    with it, see :data:`PREVIOUS_CHECKPOINT`).
    """

    def __init__(self, run_dir: Path, capacity: int):
        self.run_dir, self.capacity = Path(run_dir), capacity
        self.total, self.files, self.committed, self.previous = 0, [], set(), set()

    def _remove_unneeded(self) -> None:
        """Delete the files neither the buffer nor the last two checkpoints need (and a killed run's leftovers)."""
        folder = self.run_dir / REPLAY
        keep = self.committed | self.previous | {Path(f[0]).name for f in self.files}
        for path in folder.iterdir() if folder.is_dir() else ():
            if path.name not in keep:
                path.unlink(missing_ok=True)

    def commit(self) -> None:
        """A checkpoint naming ``files`` is on disk: what only older checkpoints needed may go."""
        self.previous, self.committed = self.committed, {Path(f[0]).name for f in self.files}
        self._remove_unneeded()

    def append(self, episode: int, steps: TensorDictBase, last: str) -> None:
        """Write the steps of the round that ended at ``episode`` (flat: ``[n]``)."""
        (self.run_dir / REPLAY).mkdir(exist_ok=True)
        name = f"{REPLAY}/{episode:09d}.pt"
        blob = serialized(_plain(steps))
        files.write_atomically(self.run_dir / name, blob, last)
        self.files.append((name, self.total, steps.batch_size[0], files.digest(blob)))
        self.total += steps.batch_size[0]
        # The rounds entirely older than the buffer's window are no longer needed.
        window = self.total - self.capacity
        dropped = False
        while len(self.files) > 1 and self.files[1][1] <= window:
            self.files.pop(0)
            dropped = True
        if dropped:
            self._remove_unneeded()

    def state_dict(self) -> dict:
        return {"total": self.total, "files": [list(f) for f in self.files]}

    def load(self, state: dict, source: Path, add) -> None:
        """Rebuild the buffer from the files ``state`` names in ``source`` (a run directory),
        each read once its checksums check: ``add(steps)`` extends it. The files are copied here
        if ``source`` is another run's."""
        self.total, self.files = state["total"], replay_files(state)
        self.committed = {Path(f[0]).name for f in self.files}
        folder = self.run_dir / REPLAY  # what the checkpoint before this one may need
        self.previous = {p.name for p in folder.iterdir()} if folder.is_dir() else set()
        source = Path(source)
        rounds = []
        for name, _, count, sha256 in self.files:
            path = source / name
            try:
                blob = verified(path, sha256)
            except OSError as err:
                raise BadInput(
                    f"checkpoint {source / CHECKPOINT} needs its replay file {path}, which cannot be read "
                    f"({files.why(err)}): the checkpoint is incomplete; copy the whole run directory"
                ) from None
            rounds.append(_steps(read(path, blob=blob), count))
            if source.resolve() != self.run_dir.resolve():  # the same bytes: the same SHA-256
                (self.run_dir / REPLAY).mkdir(exist_ok=True)
                files.write_atomically(self.run_dir / name, blob, "no checkpoint of this run was written yet")
        if not rounds:
            return
        # The buffer is circular: the uninterrupted run's step g sits in slot g % capacity. The first
        # kept round starts at step first; filling first % capacity slots ahead of it puts every
        # later step in its slot, and the kept rounds then overwrite the filler.
        fill = self.files[0][1] % self.capacity
        if fill:
            add(torch.cat(rounds)[:fill])
        for steps in rounds:
            add(steps)


def save(run_dir: Path, data: dict, replay: ReplayLog, last: str) -> None:
    """Commit ``data`` (a training state: see :class:`flockrl.app.rundir.resume.TrainingState`) as the
    checkpoint of ``run_dir``, with the replay files ``replay`` names (see the module docstring);
    the checkpoint it replaces stays as :data:`PREVIOUS_CHECKPOINT`, with its replay files."""
    path = run_dir / CHECKPOINT
    blob = serialized({"flockrl_checkpoint": FORMAT, **data, "replay": replay.state_dict()})
    if path.is_file():  # the checkpoint it replaces becomes the previous one (a hard link, else a copy)
        previous = path.with_name(PREVIOUS_CHECKPOINT)
        link = path.with_name(PREVIOUS_CHECKPOINT + ".tmp")
        link.unlink(missing_ok=True)  # a killed commit's leftover
        try:
            os.link(path, link)
            files.replace(link, previous)
        except OSError:
            link.unlink(missing_ok=True)
            files.write_atomically(previous, path.read_bytes(), last)
    files.write_atomically(path, blob, last)
    files.sync_directory(run_dir)
    replay.commit()


def path_of(path: str | Path) -> Path:
    """A checkpoint given as its file or as its run directory."""
    path = Path(path)
    return path / CHECKPOINT if path.is_dir() and (path / CHECKPOINT).is_file() else path


def load(path: str | Path, option: str = "checkpoint") -> dict:
    """The checkpoint at ``path`` (its file or its run directory), read once its checksums
    check; ``option`` names it in errors, which say what else is intact."""
    given, path = path, path_of(path)
    if not path.is_file():
        raise BadInput(
            f"{option}={str(given)!r} does not exist: give a run directory of flockrl-train, or its {CHECKPOINT}"
        )
    try:
        data = read(path)
    except Damaged as err:
        raise BadInput(f"{option}={str(given)!r}: {err}; {intact(path, option)}") from None
    except OSError as err:
        raise BadInput(f"{option}={str(given)!r}: {path} cannot be read ({files.why(err)})") from None
    if not isinstance(data, dict) or data.get("flockrl_checkpoint") not in READABLE or "policy" not in data:
        raise BadInput(
            f"{option}={str(given)!r}: {path} is not a flockrl checkpoint of format {FORMAT} (an older flockrl "
            f"wrote it, or it is not a checkpoint): give a {CHECKPOINT} this flockrl-train wrote"
        )
    return data


def damage(path: Path, data: dict) -> Damaged | None:
    """What is damaged among the replay files checkpoint ``data`` (read from ``path``) needs,
    or None: every one of them checks."""
    for name, _, _, sha256 in replay_files(data["replay"]) if "replay" in data else ():
        try:
            verified(path.parent / name, sha256)
        except Damaged as err:
            return err
        except OSError as err:
            return Damaged(path.parent / name, f"it cannot be read: {files.why(err)}")
    return None


def intact(path: Path, option: str) -> str:
    """What to do when the checkpoint ``path`` (or a replay file it needs) is damaged: continue
    from the previous checkpoint where it and its replay files check, else start again."""
    previous = path.with_name(PREVIOUS_CHECKPOINT)
    try:
        data = read(previous) if previous.is_file() and path.name == CHECKPOINT else None
    except (Damaged, OSError):
        data = None
    if data is not None and damage(previous, data) is None:
        episode = data.get("episode")
        if option == "checkpoint":
            return (
                f"the previous checkpoint, {previous} at episode {episode}, is intact: evaluate it with "
                f"checkpoint={previous}"
            )
        return (
            f"the previous checkpoint, {previous} at episode {episode}, is intact with its replay files: move it over "
            f"{path.name} (mv {previous} {path}) and run the same command again to redo the rounds after episode "
            f"{episode}, or give a new hydra.run.dir to start again"
        )
    return "no other checkpoint of this run is intact: give a new hydra.run.dir to start again"


def last_checkpoint(out: Path) -> str:
    """What a failure or a stop of the run in ``out`` leaves: its last committed checkpoint, said truthfully."""
    path = out / CHECKPOINT
    if not path.is_file():
        return "no checkpoint of this run was written yet"
    try:
        episode = torch.load(path, map_location="cpu", weights_only=True)["episode"]
    except Exception:  # noqa: BLE001 - what it says then is only that the file is there
        return f"the last checkpoint is {path}"
    return f"the last complete checkpoint, {path} at episode {episode}, is intact"
