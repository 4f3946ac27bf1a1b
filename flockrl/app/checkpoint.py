"""Checkpoints: a trained policy (architecture, what it observes, weights), the resolved config
and the training state a resume needs, as one unit; loading, checking and choosing them.

A run directory's checkpoint is ``checkpoint.pt`` and the replay files it names:

* ``checkpoint.pt``, a ``torch.save``'d dict: ``flockrl_checkpoint`` (the format), ``policy``
  (``arch``: K, shift, hidden, activation, input_norm; ``state_dict``), ``config`` (the run's resolved
  config), ``episode``, and the training state: ``learner`` (Adam, the batches' random stream),
  ``collector`` (the beta schedule, every random stream, the pending initial flocks),
  ``torch_rng`` (torch's global stream), ``elapsed_s`` and ``replay`` (the files below);
* ``replay/<episode>.pt``: the steps one round added to the replay buffer (the learner's input and
  the label), written as the round is added. The buffer is the last ``trainer.buffer_capacity``
  steps of these files, rebuilt exactly as it was (same order, same slots) on resume.

:func:`save` commits a checkpoint by renaming a complete, synced ``checkpoint.pt`` over the old
one once every replay file it names is on disk; replay files no checkpoint needs any more are
removed afterwards. A kill at any instant thus leaves the previous checkpoint or the new one,
each with all its files: never a mixture. A checkpoint is small (the buffer's steps are written
once, by the round that added them), so one is written after every round by default.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase

from flockrl.errors import BadInput
from flockrl.keys import GROUP, PRIVILEGED, upgraded
from flockrl.learn.policy import AggregationGNN

FORMAT = 5
#: Formats whose policy this flockrl reads (format 2 checkpoints evaluate, but do not resume).
READABLE = (2, 3, 4, 5)
#: The architecture keys a checkpoint fixes, as the policy config names them, with the value an
#: architecture that does not mention one has.
ARCH_KEYS = {"K": None, "shift": None, "hidden": None, "activation": None, "input_norm": "none"}
NAME = "checkpoint.pt"
REPLAY = "replay"


def write_atomically(data, path: Path, last: str) -> None:
    """``torch.save`` into ``path`` through a synced temporary file, renamed into place.

    ``last`` says what a failure leaves intact (the previous checkpoint, or that there is none).
    """
    buffer = io.BytesIO()
    torch.save(data, buffer)  # in memory first: a failed write then says why (torch's own message does not)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as file:
            file.write(buffer.getbuffer())
            file.flush()
            os.fsync(file.fileno())
        tmp.replace(path)
    except OSError as error:
        tmp.unlink(missing_ok=True)
        raise BadInput(f"cannot write {path} ({error.strerror or error}): free some space; {last}") from None


def _sync_directory(path: Path) -> None:
    """The renames in ``path`` on disk (where the platform allows a directory to be synced)."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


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


class ReplayLog:
    """The replay buffer's steps on disk, one file per round, in the order they were added.

    ``total`` counts every step ever added; ``files`` lists ``(name, first, steps)`` of the
    rounds still needed (their ``first`` is the step count before them); ``committed`` names the
    files the last committed checkpoint needs.
    """

    def __init__(self, run_dir: Path, capacity: int):
        self.run_dir, self.capacity = Path(run_dir), capacity
        self.total, self.files, self.committed = 0, [], set()

    def _remove_unneeded(self) -> None:
        """Delete the files neither the buffer nor the last checkpoint needs (and a killed run's leftovers)."""
        folder = self.run_dir / REPLAY
        keep = self.committed | {Path(name).name for name, _, _ in self.files}
        for path in folder.iterdir() if folder.is_dir() else ():
            if path.name not in keep:
                path.unlink(missing_ok=True)

    def commit(self) -> None:
        """A checkpoint naming ``files`` is on disk: what only older checkpoints needed may go."""
        self.committed = {Path(name).name for name, _, _ in self.files}
        self._remove_unneeded()

    def append(self, episode: int, steps: TensorDictBase, last: str) -> None:
        """Write the steps of the round that ended at ``episode`` (flat: ``[n]``)."""
        (self.run_dir / REPLAY).mkdir(exist_ok=True)
        name = f"{REPLAY}/{episode:09d}.pt"
        write_atomically(_plain(steps), self.run_dir / name, last)
        self.files.append((name, self.total, steps.batch_size[0]))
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
        """Rebuild the buffer from the files ``state`` names in ``source`` (a run directory):
        ``add(steps)`` extends it. The files are copied here if ``source`` is another run's."""
        self.total, self.files = state["total"], [tuple(f) for f in state["files"]]
        self.committed = {Path(name).name for name, _, _ in self.files}
        source = Path(source)
        rounds = []
        for name, _, count in self.files:
            path = source / name
            try:
                steps = _steps(torch.load(path, map_location="cpu", weights_only=True), count)
            except Exception as err:  # noqa: BLE001 - missing, truncated or foreign: the same clear message
                raise BadInput(
                    f"checkpoint {source / NAME} needs its replay file {path}, which cannot be read "
                    f"({type(err).__name__}): the checkpoint is incomplete; copy the whole run directory"
                ) from None
            rounds.append(steps)
            if source.resolve() != self.run_dir.resolve():
                (self.run_dir / REPLAY).mkdir(exist_ok=True)
                write_atomically(_plain(steps), self.run_dir / name, "no checkpoint of this run was written yet")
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
    """Commit ``data`` (a training state: see :class:`flockrl.app.resume.TrainingState`) as the
    checkpoint of ``run_dir``, with the replay files ``replay`` names (see the module docstring)."""
    write_atomically({"flockrl_checkpoint": FORMAT, **data, "replay": replay.state_dict()}, run_dir / NAME, last)
    _sync_directory(run_dir)
    replay.commit()


def path_of(path: str | Path) -> Path:
    """A checkpoint given as its file or as its run directory."""
    path = Path(path)
    return path / NAME if path.is_dir() and (path / NAME).is_file() else path


def load(path: str | Path, option: str = "checkpoint") -> dict:
    """The checkpoint at ``path`` (its file or its run directory); ``option`` names it in errors."""
    given, path = path, path_of(path)
    if not path.is_file():
        raise BadInput(f"{option}={str(given)!r} does not exist: give a run directory of flockrl-train, or its {NAME}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unreadable file gets the same clear message
        raise BadInput(
            f"{option}={str(given)!r}: {path} is not a readable flockrl checkpoint ({type(err).__name__}: the file "
            f"is truncated, corrupt or not a checkpoint): give the {NAME} a flockrl-train run wrote"
        ) from None
    if not isinstance(data, dict) or data.get("flockrl_checkpoint") not in READABLE or "policy" not in data:
        raise BadInput(
            f"{option}={str(given)!r}: {path} is not a flockrl checkpoint of format {FORMAT} (an older flockrl "
            f"wrote it, or it is not a checkpoint): give a {NAME} this flockrl-train wrote"
        )
    return data


def policy_from(data: dict, path) -> AggregationGNN:
    """The trained policy of a loaded checkpoint."""
    policy = AggregationGNN(**data["policy"]["arch"])
    try:
        policy.load_state_dict(data["policy"]["state_dict"])
    except RuntimeError as err:
        raise BadInput(
            f"checkpoint={str(path)!r}: its weights do not fit its architecture {data['policy']['arch']}: {err}"
        ) from None
    return policy


def policy_and_scenario(path: str | Path, scenario: str | None = None, **params):
    """The trained policy of the checkpoint at ``path`` and the scenario it was trained on (or
    ``scenario``, by name, with its own defaults), ``params`` changed (``n_agents=10``)."""
    from flockrl.sim.scenario import make_scenario

    data = load(path)
    trained = dict((data.get("config") or {}).get("scenario") or {})
    name = scenario or trained.get("name")
    if name is None:
        raise BadInput(f"checkpoint={str(path)!r} records no scenario: give the scenario to fly it in")
    base = {k: v for k, v in trained.items() if k != "name"} if name == trained.get("name") else {}
    return policy_from(data, path), make_scenario(name, **(base | params))


def _asked(policy_cfg, key: str):
    value = getattr(policy_cfg, key)
    return list(value) if key == "hidden" else value


def check_architecture(arch: dict, policy_cfg, path, asked: set[str]) -> None:
    """A checkpoint fixes K, shift, hidden, activation and input_norm: refuse a config that asks for others."""
    for key, default in ARCH_KEYS.items():
        want, held = _asked(policy_cfg, key), arch.get(key, default)
        if key in asked and want != held:
            raise BadInput(
                f"checkpoint={str(path)!r} was trained with policy.{key}={held!r} but "
                f"policy.{key}={want!r} was asked: drop the policy.{key} override or use a "
                f"checkpoint trained with policy.{key}={want!r}"
            )


def resolve(path: str, policy_cfg, asked: set[str]) -> Path:
    """``checkpoint`` is a file, a run directory, or a directory of runs: then the one trained
    with the asked policy keys (``policy.K=3``, say) is used, and any other choice is an error
    that lists them."""
    path = Path(path)
    if not path.is_dir():
        return path
    found = sorted(path.rglob(NAME))
    archs = {f: load(f)["policy"]["arch"] for f in found}

    def matches(arch: dict) -> bool:
        return all(_asked(policy_cfg, k) == arch.get(k, ARCH_KEYS[k]) for k in asked & set(ARCH_KEYS))

    chosen = [f for f, arch in archs.items() if matches(arch)]
    if len(chosen) != 1:
        listing = "; ".join(f"{f.parent.relative_to(path)}: {archs[f]}" for f in found) or "none"
        want = ", ".join(f"policy.{k}={_asked(policy_cfg, k)}" for k in sorted(asked)) or "no policy key"
        raise BadInput(
            f"checkpoint={str(path)!r} is a directory with {len(chosen)} checkpoints matching {want} "
            f"(it holds: {listing}): ask the policy keys that pick one run, or give a {NAME}"
        )
    return chosen[0]
