"""Reading archives back: episodes as TensorDicts, into a replay buffer, summaries, validation.

Files are read front to back, record by record, never trusting a length field beyond the end of
the file, with every chunk's CRC checked before any of its messages is used. A file cut short (a
killed run) or damaged is therefore read up to the first bad byte: the episodes completed before
it (those with their episode record) are returned, with an :class:`ArchiveDamageWarning` saying
what was lost, or with ``strict=True`` a :class:`CorruptArchive` error. Nothing is guessed.

An episode comes back as a TensorDict ``[T]`` laid out like a TorchRL collector's batch:
``("agents", "position" | "velocity" | "action" | <label> | "history" | <extra state>)``,
``"step_count"``, ``"episode"``, ``"beta"``, ``"expert_acted"`` and, under ``"next"``,
``("agents", "reward")``, ``"done"``, ``"terminated"``, ``"truncated"`` and ``"dt"``. The
observation is the history's slot 0.
"""

from __future__ import annotations

import json
import struct
import warnings
from collections import Counter
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import zstandard
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Chunk, DataEnd, Message, Metadata, Schema, Statistics
from mcap.stream_reader import StreamReader, breakup_chunk
from tensordict import TensorDict

from flockrl.archive import schemas
from flockrl.errors import BadInput

#: No chunk this writer makes comes near this; a larger claimed size is corruption, not data.
MAX_CHUNK_BYTES = 2**30
#: What a damaged record or message can raise while it is parsed.
_DAMAGE = (McapError, ValueError, struct.error, zstandard.ZstdError, DecodeError, EOFError, KeyError)


SUMMARY_MISSING = "the file ends without its summary"


class CorruptArchive(BadInput):
    """An archive that cannot be read (in ``strict`` mode: one that cannot be read to its end)."""


class ArchiveDamageWarning(UserWarning):
    """An archive read up to damage or a cut: what came before it is returned, the rest is lost."""


class _Damage(Exception):
    def __init__(self, offset: int, what: str):
        super().__init__(f"{what} (at byte {offset})")
        self.offset = offset


class _BoundedFile:
    """A file whose reads may not run past its end: a corrupt length fails here, as damage,
    instead of as a huge allocation."""

    def __init__(self, file, size: int):
        self.file, self.size, self.position = file, size, 0

    def read(self, n: int) -> bytes:
        left = self.size - self.position
        if n > left:
            raise _Damage(
                self.position, f"a record needs {n} bytes but only {left} are left" if left else SUMMARY_MISSING
            )
        data = self.file.read(n)
        self.position += len(data)
        return data


@dataclass
class ScanReport:
    """What a front-to-back read of one file found, besides its messages."""

    path: Path
    size: int
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    topics: Counter = field(default_factory=Counter)
    schemas: dict[str, Schema] = field(default_factory=dict)  # topic -> schema
    encodings: dict[str, str] = field(default_factory=dict)  # topic -> message encoding
    statistics: Statistics | None = None
    data_end: bool = False  # the data section was read to its end
    complete: bool = False  # ... and the summary and footer too
    damage: str | None = None
    start_ns: int | None = None
    end_ns: int | None = None
    partial_steps: int = 0  # training steps of episodes with no episode record (cut off)

    @property
    def state(self) -> str:
        if self.complete:
            return "complete"
        if self.data_end:
            return f"all data read, summary unreadable: {self.damage}"
        return f"read up to damage or a cut: {self.damage}"


def _check_chunk(chunk: Chunk) -> None:
    if chunk.compression not in ("zstd", "lz4", ""):
        raise McapError(f"chunk with unknown compression {chunk.compression!r}")
    if chunk.uncompressed_size > MAX_CHUNK_BYTES:
        raise McapError(f"chunk claims {chunk.uncompressed_size} uncompressed bytes")
    if chunk.compression == "zstd" and zstandard.frame_content_size(chunk.data) != chunk.uncompressed_size:
        raise McapError("chunk's zstd frame does not hold the size its header claims")


def _describe(err: BaseException) -> str:
    if isinstance(err, _Damage):
        return str(err)
    return f"{type(err).__name__}: {err}"


def scan(path: Path, report: ScanReport) -> Iterator[tuple[str, Message]]:
    """Every readable message of one file as ``(topic, message)``, in file order.

    Stops at the first damage and notes it in ``report``; only a file that is not an MCAP
    archive at all raises (:class:`CorruptArchive`).
    """
    with open(path, "rb") as file:
        stream = _BoundedFile(file, report.size)
        reader = StreamReader(stream, emit_chunks=True, validate_crcs=True, record_size_limit=report.size)
        channels: dict[int, Channel] = {}
        chunk_schemas: dict[int, Schema] = {}
        try:
            for record in reader.records:
                if report.data_end:  # the summary only repeats what the data section said, and counts it
                    if isinstance(record, Statistics):
                        report.statistics = record
                    continue
                if isinstance(record, Chunk):
                    _check_chunk(record)
                    inner = breakup_chunk(record, validate_crc=True)
                else:
                    inner = [record]
                for r in inner:
                    if isinstance(r, Schema):
                        chunk_schemas[r.id] = r
                    elif isinstance(r, Channel):
                        channels[r.id] = r
                        report.encodings[r.topic] = r.message_encoding
                        report.schemas[r.topic] = chunk_schemas.get(r.schema_id)
                    elif isinstance(r, Message):
                        topic = channels[r.channel_id].topic
                        report.topics[topic] += 1
                        report.start_ns = r.log_time if report.start_ns is None else min(report.start_ns, r.log_time)
                        report.end_ns = r.log_time if report.end_ns is None else max(report.end_ns, r.log_time)
                        yield topic, r
                    elif isinstance(r, Metadata):
                        report.metadata[r.name] = dict(r.metadata)
                    elif isinstance(r, Attachment):
                        report.attachments[r.name] = r.data
                    elif isinstance(r, DataEnd):
                        report.data_end = True
            report.complete = True  # the reader stops only after the footer and the closing magic
        except _DAMAGE + (_Damage,) as err:
            if stream.position <= 8 and not channels:
                raise CorruptArchive(f"{path} is not an MCAP archive ({_describe(err)})") from None
            report.damage = _describe(err)


# --------------------------------------------------------------------------- episodes
@dataclass
class Filters:
    """Which episodes to read: any of episode numbers, scenarios, sources, a log-time range (ns)."""

    episodes: Iterable[int] | None = None
    scenario: str | Iterable[str] | None = None
    source: str | Iterable[str] | None = None
    time_range: tuple[int, int] | None = None  # [start, end) on the first step's log time

    def __post_init__(self):
        self.episodes = None if self.episodes is None else set(self.episodes)
        self.scenario = _names(self.scenario)
        self.source = _names(self.source)
        if self.time_range is not None and not (len(self.time_range) == 2 and self.time_range[0] <= self.time_range[1]):
            raise BadInput(
                f"time_range={self.time_range!r} is not allowed: expected (start_ns, end_ns) with start <= end"
            )

    def keep(self, record: dict) -> bool:
        return (
            (self.episodes is None or record["episode"] in self.episodes)
            and (self.scenario is None or record["scenario"] in self.scenario)
            and (self.source is None or record["source"] in self.source)
            and (self.time_range is None or self.time_range[0] <= record["start_ns"] < self.time_range[1])
        )


def _names(value) -> set[str] | None:
    return None if value is None else {value} if isinstance(value, str) else set(value)


def archive_files(path: str | Path) -> list[Path]:
    """``path`` itself, or every ``*.mcap`` under the folder ``path``."""
    path = Path(path)
    if path.is_dir():
        files = sorted(path.rglob("*.mcap"))
        if not files:
            raise BadInput(f"archive={str(path)!r} is a folder with no .mcap file in it")
        return files
    if not path.is_file():
        raise BadInput(f"archive={str(path)!r} does not exist: give an .mcap file or a folder of them")
    return [path]


def _floats(messages, name: str, shape: tuple[int, ...]) -> torch.Tensor:
    data = np.frombuffer(b"".join(getattr(m, name) for m in messages), dtype="<f4")
    return torch.from_numpy(data.reshape(len(messages), *shape).copy())


def _extra(messages, name: str, dtype: str, n_agents: int) -> torch.Tensor:
    tensors = [next((t for t in m.extra if t.name == name), None) for m in messages]
    if None in tensors:
        raise ValueError(f"a step lacks the extra agent state {name!r} its episode record lists")
    shape = tuple(np.frombuffer(tensors[0].shape, "<i4").tolist())
    if dtype == "float32":
        return _floats(tensors, "float32", (n_agents, *shape))
    data = np.frombuffer(b"".join(t.int32 for t in tensors), "<i4").reshape(len(messages), n_agents, *shape)
    return torch.from_numpy(data.astype(np.bool_ if dtype == "bool" else np.int32))


def _flags(messages, name: str) -> torch.Tensor:
    return torch.tensor([getattr(m, name) for m in messages]).reshape(-1, 1)


def episode_tensordict(record: dict, messages: list) -> TensorDict:
    """One episode ``[T]`` from its record and its training-step messages (wire form)."""
    N, K, T = record["n_agents"], record["history_length"], len(messages)
    steps = [m.step for m in messages]
    expected = list(range(record["first_step"], record["first_step"] + record["steps"]))
    if steps != expected:
        raise ValueError(
            f"episode {record['episode']} has steps {steps[:3]}...{steps[-3:]}, its record says {expected[0]}.."
        )
    agents = {
        "position": _floats(messages, "position", (N, 2)),
        "velocity": _floats(messages, "velocity", (N, 2)),
        "action": _floats(messages, "action", (N, 2)),
        record["label"]: _floats(messages, "label", (N, 2)),
        "history": _floats(messages, "history", (N, K, 6)),
    }
    for name, dtype in record["extra"].items():
        agents[name] = _extra(messages, name, dtype, N)
    nxt = {
        "agents": TensorDict({"reward": _floats(messages, "reward", (N, 1))}, batch_size=[T, N]),
        "done": _flags(messages, "done"),
        "terminated": _flags(messages, "terminated"),
        "truncated": _flags(messages, "truncated"),
        "dt": torch.tensor([m.dt for m in messages], dtype=torch.float32).reshape(-1, 1),
    }
    return TensorDict(
        {
            "agents": TensorDict(agents, batch_size=[T, N]),
            "step_count": torch.tensor(steps, dtype=torch.int64).reshape(-1, 1),
            "episode": torch.full((T, 1), record["episode"], dtype=torch.int64),
            "beta": torch.tensor([m.beta for m in messages], dtype=torch.float32).reshape(-1, 1),
            "expert_acted": _flags(messages, "expert_acted"),
            "next": TensorDict(nxt, batch_size=[T]),
        },
        batch_size=[T],
    )


def file_episodes(
    path: Path, filters: Filters, report: ScanReport, each_message: Callable[[str, Message], None] | None = None
) -> Iterator[tuple[dict, TensorDict]]:
    """The complete episodes of one file that ``filters`` keep, as ``(record, episode)``.

    ``each_message(topic, message)`` sees every message on the way (validation decodes them).
    """
    pending: dict[int, list] = {}  # episode -> its steps so far
    try:
        for topic, message in scan(path, report):
            if each_message is not None:
                each_message(topic, message)
            if topic == schemas.TRAINING_TOPIC:
                step = schemas.WireTrainingStep.FromString(message.data)
                pending.setdefault(step.episode, []).append(step)
            elif topic == schemas.EPISODES_TOPIC:
                record = json.loads(message.data)
                steps = pending.pop(record["episode"], [])
                if filters.keep(record):
                    yield record, episode_tensordict(record, steps)
    except CorruptArchive:
        raise
    except _DAMAGE as err:  # a message that passed its chunk's CRC but does not decode
        report.damage = f"undecodable message: {_describe(err)}"
    report.partial_steps = sum(len(steps) for steps in pending.values())


def iter_episodes(path: str | Path, *, strict: bool = False, **filters) -> Iterator[TensorDict]:
    """Every complete episode of an archive (a file or a folder of them) that the filters keep.

    Filters: ``episodes`` (numbers), ``scenario``, ``source`` (names or lists of names),
    ``time_range`` (``(start_ns, end_ns)`` on the log time of an episode's first step). Streams:
    one episode (or, for collections of B side by side, B) in memory at a time.
    """
    keep = Filters(**filters)
    for file in archive_files(path):
        report = ScanReport(file, file.stat().st_size)
        yield from (episode for _, episode in file_episodes(file, keep, report))
        if report.damage is not None:
            message = f"{file}: {report.state}; the episodes before it were read, any after it are lost"
            if strict:
                raise CorruptArchive(message)
            warnings.warn(message, ArchiveDamageWarning, stacklevel=2)


def read_archive(path: str | Path, *, strict: bool = False, **filters) -> TensorDict:
    """The selected episodes stacked, ``[E, T]``; they must share N, K, T and keys (filter them so)."""
    episodes = list(iter_episodes(path, strict=strict, **filters))
    if not episodes:
        raise BadInput(f"archive={str(path)!r} holds no complete episode that matches {Filters(**filters)}")
    shapes = Counter(
        (tuple(e.batch_size), tuple(e["agents"].batch_size), tuple(sorted(map(str, e.keys(True))))) for e in episodes
    )
    if len(shapes) > 1:
        raise BadInput(
            f"archive={str(path)!r}: the selected episodes differ in length, N or keys ({len(shapes)} kinds): "
            f"select one kind with source=, scenario= or episodes=, or use iter_episodes"
        )
    return torch.stack(episodes)


def load_into_buffer(path: str | Path, buffer, *, keys=None, strict: bool = False, **filters) -> int:
    """Extend a TorchRL replay buffer with every step of the selected episodes; returns the steps.

    ``keys`` selects what is stored (e.g. the history and the label), as
    ``ImitationLearner.add`` does.
    """
    total = 0
    for episode in iter_episodes(path, strict=strict, **filters):
        buffer.extend(episode if keys is None else episode.select(*keys))
        total += episode.batch_size[0]
    return total
