"""Reading archives back: episodes as TensorDicts, into a replay buffer, with filters.

The messages come from :func:`flockrl.archive.scan.scan`, which reads every intact chunk of a
file wherever it is damaged. An episode is returned when all of its steps and its episode record
were read intact (bit for bit what was collected); the damaged ones are named, with why, in an
:class:`ArchiveDamageWarning` or, with ``strict=True``, a :class:`CorruptArchive` error. A folder
is read file by file: a file that cannot be read is reported and the others are read.

An episode comes back as a TensorDict ``[T]`` laid out like a TorchRL collector's batch:
``("agents", "action" | "history")``, ``("privileged", "position" | "velocity" | <label> |
<extra state>)``, ``"step_count"``, ``"episode"``, ``"beta"``, ``"expert_acted"`` and, under
``"next"``, ``("agents", "reward")``, ``"done"``, ``"terminated"``, ``"truncated"`` and ``"dt"``.
The observation is the history's slot 0. Archives an older flockrl wrote read the same way.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import torch
from google.protobuf.message import DecodeError
from tensordict import TensorDict

from flockrl import rules
from flockrl.archive import schemas
from flockrl.archive.episodes import Step, episode_tensordict, fields_for, missing_steps
from flockrl.archive.records import SUMMARY_MISSING, CorruptArchive
from flockrl.archive.scan import ScanReport, scan
from flockrl.errors import BadInput, check, integer
from flockrl.files import find

__all__ = ["ArchiveDamageWarning", "CorruptArchive", "iter_episodes", "load_into_buffer", "read_archive"]


class ArchiveDamageWarning(UserWarning):
    """A damaged or cut archive: its intact episodes are returned, the damaged ones named."""


@dataclass
class EpisodeReport:
    """What reading one file's episodes found, besides the episodes."""

    scan: ScanReport
    damaged: dict[int, str] = field(default_factory=dict)  # episode number -> why it is not returned
    lost_unnumbered: int = 0  # episodes the summary counts that were lost whole after the last one seen
    partial_steps: int = 0  # training steps of episodes that never ended (no damage: the recording stopped)
    problems: Counter = field(default_factory=Counter)  # messages that passed their CRC but cannot be used

    @property
    def sound(self) -> bool:
        return self.scan.complete and not self.damaged and not self.lost_unnumbered and not self.problems

    def describe(self) -> str:
        parts = [self.scan.state] if not self.scan.complete else []
        if self.damaged:
            listed = [f"{n} ({why})" for n, why in sorted(self.damaged.items())]
            more = f", and {len(listed) - 8} more" if len(listed) > 8 else ""
            parts.append(f"damaged episodes: {len(listed)}: " + ", ".join(listed[:8]) + more)
        if self.lost_unnumbered:
            parts.append(f"{self.lost_unnumbered} more episodes lost whole after the last one read")
        parts += [what + (f" ({n} messages)" if n > 1 else "") for what, n in self.problems.items()]
        lost = self.damaged or self.lost_unnumbered
        return f"{self.scan.path}: " + "; ".join(parts) + ("; every other episode was read" if lost else "")


# ---------------------------------------------------------------------------- filters
@dataclass
class Filters:
    """Which episodes to read: any of episode numbers, scenarios, sources, a log-time range (ns)."""

    episodes: Iterable[int] | None = None
    scenario: str | Iterable[str] | None = None
    source: str | Iterable[str] | None = None
    time_range: tuple[int, int] | None = None  # [start, end) on the first step's log time

    def __post_init__(self):
        names = rules.Rule(lambda v: isinstance(v, str) or rules.KEYS.ok(v), "a name or a list of names")
        numbers = rules.Rule(lambda v: all(integer(n, 0) for n in v) and not isinstance(v, str), "episode numbers")
        span = rules.Rule(lambda v: len(v) == 2 and all(integer(t, 0) for t in v) and v[0] <= v[1], "(start, end) ns")
        check(
            "",
            [
                (numbers.or_none("all"), "episodes", self.episodes),
                (names.or_none("all"), "scenario", self.scenario),
                (names.or_none("all"), "source", self.source),
                (span.or_none("all"), "time_range", self.time_range),
            ],
        )
        self.episodes = None if self.episodes is None else set(self.episodes)
        self.scenario = _names(self.scenario)
        self.source = _names(self.source)

    def keep_number(self, number: int) -> bool:
        return self.episodes is None or number in self.episodes

    def keep(self, record: dict) -> bool:
        return (
            self.keep_number(record["episode"])
            and (self.scenario is None or record["scenario"] in self.scenario)
            and (self.source is None or record["source"] in self.source)
            and (
                self.time_range is None
                or self.time_range[0] <= schemas.time_ns(record["start_time"]) < self.time_range[1]
            )
        )


def _filters(filters: dict) -> Filters:
    """The filters a reading function was given by name, each checked."""
    known = [f.name for f in dataclasses.fields(Filters)]
    unknown = sorted(set(filters) - set(known))
    if unknown:
        raise BadInput(
            f"{unknown[0]}={filters[unknown[0]]!r} is not allowed: there is no such filter; filters are {known}"
        )
    return Filters(**filters)


def _reading(path, strict, keys) -> None:
    check(
        "",
        [
            (rules.PATH, "path", path),
            (rules.FLAG, "strict", strict),
            (
                rules.Rule(
                    lambda v: not isinstance(v, (str, tuple)) and all(map(rules.KEY.ok, v)), "a list of keys"
                ).or_none("every key"),
                "keys",
                keys,
            ),
        ],
    )


def _names(value) -> set[str] | None:
    return None if value is None else {value} if isinstance(value, str) else set(value)


def archive_files(path: str | Path, option: str = "path") -> list[Path]:
    """``path`` itself, or every ``*.mcap`` under the folder ``path`` (``option`` names it in errors)."""
    rules.PATH(option, path)
    path = Path(path)
    if path.is_dir():
        files = find(path, "*.mcap")  # symbolic links followed: a folder of linked runs is a folder of runs
        if not files:
            raise BadInput(f"{option}={str(path)!r} is a folder with no .mcap file in it")
        return files
    if not path.is_file():
        raise BadInput(f"{option}={str(path)!r} does not exist: give an .mcap file or a folder of them")
    return [path]


# --------------------------------------------------------------------------- decoding
def file_episodes(path: Path, filters: Filters, report: EpisodeReport, each_message=None, fields=None):
    """The intact episodes of one file that ``filters`` keep, as ``(record, episode)``.

    ``each_message(topic, message)`` sees every message on the way (validation decodes them);
    ``fields`` limits what is decoded (see :func:`episode_tensordict`); steps of episodes the
    number filter leaves out are dropped as they are read. What was lost goes into ``report``.
    """
    pending: dict[int, list] = {}  # episode -> its steps so far
    seen: set[int] = set()  # numbers of episodes with anything read
    recorded: set[int] = set()  # ... with their episode record read
    returned: set[int] = set()
    for topic, message in scan(path, report.scan):
        if each_message is not None:
            each_message(topic, message)
        if topic == schemas.TRAINING_TOPIC:
            try:
                step = schemas.WireTrainingStep.FromString(message.data)
            except DecodeError as err:
                report.problems[f"a training step passed its CRC but does not decode ({err})"] += 1
                continue
            seen.add(step.episode)
            if filters.keep_number(step.episode):
                pending.setdefault(step.episode, []).append(Step.of(step, fields))
        elif topic == schemas.EPISODES_TOPIC:
            try:
                record = json.loads(message.data)
            except ValueError as err:
                report.problems[f"an episode record passed its CRC but does not decode ({err})"] += 1
                continue
            lacks = sorted(set(schemas.EPISODE_SCHEMA["properties"]) - set(record))
            if lacks:
                report.problems[f"episode records lack {lacks} (written by another flockrl version?)"] += 1
                continue
            number = record["episode"]
            seen.add(number)
            recorded.add(number)
            steps = pending.pop(number, [])
            if not filters.keep(record):
                continue
            why = missing_steps(record, steps)
            if why is None:
                try:
                    episode = episode_tensordict(record, steps, fields)
                except (ValueError, RuntimeError, KeyError) as err:
                    why = f"its steps do not decode ({err})"
            if why is not None:
                report.damaged[number] = why
                continue
            yield record, episode
            returned.add(number)
            if filters.episodes is not None and filters.episodes <= returned:
                return  # every episode asked for is read: the rest of the file is not needed
    _account_for_the_lost(report, filters, pending, seen, recorded)


def _account_for_the_lost(report: EpisodeReport, filters: Filters, pending: dict, seen: set, recorded: set) -> None:
    """Name the episodes of which only part, or nothing, was read."""
    scan_report = report.scan
    cut_only = all(d.end == scan_report.size for d in scan_report.damage) and (
        scan_report.summary_problem == SUMMARY_MISSING
    )
    damaged = bool(scan_report.damage) and not cut_only
    for number, steps in pending.items():
        if damaged:
            report.damaged[number] = (
                "its episode record was not read (in the damaged bytes, or the recording ended first)"
            )
        else:
            report.partial_steps += len(steps)  # the recording stopped before it ended
    every = scan_report.metadata.get("flockrl", {}).get("record_every", "")
    if not damaged or not seen or not every.isdigit() or int(every) < 1:
        return  # without the stride of the numbers, a gap is not known to be a loss
    whole = [n for n in range(0, max(seen) + 1, int(every)) if n not in seen]
    for number in whole:
        if filters.keep_number(number):
            report.damaged[number] = "lost whole in the damaged bytes"
    expected = scan_report.message_counts.get(schemas.EPISODES_TOPIC)
    if expected is not None:
        report.lost_unnumbered = max(0, expected - len(recorded) - len(whole) - len(seen - recorded))


# ------------------------------------------------------------------------ public API
def read_files(
    path: str | Path, *, strict: bool = False, keys=None, **filters
) -> Iterator[tuple[Path, dict, TensorDict]]:
    """Every intact episode of an archive that the filters keep: ``(file, record, episode)``.

    See :func:`iter_episodes`; this also gives each episode's record (source, K, radius, ...).
    """
    _reading(path, strict, keys)
    keep = _filters(filters)
    fields = fields_for(keys)
    for file in archive_files(path):
        try:
            report = EpisodeReport(ScanReport(file, file.stat().st_size))
            for record, episode in file_episodes(file, keep, report, fields=fields):
                yield file, record, _select(episode, keys, file)
        except (CorruptArchive, OSError) as err:
            message = f"{file}: cannot be read, skipped ({err.strerror if isinstance(err, OSError) else err})"
            if strict:
                raise CorruptArchive(message) from None
            warnings.warn(message, ArchiveDamageWarning, stacklevel=3)
            continue
        if not report.sound:
            if strict:
                raise CorruptArchive(report.describe())
            warnings.warn(report.describe(), ArchiveDamageWarning, stacklevel=3)


def _select(episode: TensorDict, keys, path: Path) -> TensorDict:
    if keys is None:
        return episode
    missing = [key for key in keys if key not in episode.keys(True)]
    if missing:
        held = sorted(map(str, episode.keys(True, True)))
        raise BadInput(f"archive {str(path)!r}: its episodes have no {missing}; they hold {held}")
    return episode.select(*keys)


def iter_episodes(path: str | Path, *, strict: bool = False, keys=None, **filters) -> Iterator[TensorDict]:
    """Every intact episode of an archive (a file or a folder of them) that the filters keep.

    Filters: ``episodes`` (numbers), ``scenario``, ``source`` (names or lists of names),
    ``time_range`` (``(start_ns, end_ns)`` on the log time of an episode's first step).
    ``keys``: only these keys (the others are not even decoded). Streams: what is held is one
    chunk and the episodes in progress (only the selected numbers' with ``episodes``).
    Damage is reported by an :class:`ArchiveDamageWarning` per file (``strict``: an error).
    """
    for _, _, episode in read_files(path, strict=strict, keys=keys, **filters):
        yield episode


def _kind(record: dict, episode: TensorDict) -> tuple:
    shapes = tuple(sorted((str(k), tuple(v.shape), str(v.dtype)) for k, v in episode.items(True, True)))
    return record["source"], record["scenario"], record["K"], record["n_agents"], episode.batch_size[0], shapes


def read_archive(path: str | Path, *, strict: bool = False, keys=None, **filters) -> TensorDict:
    """The selected episodes stacked, ``[E, T]``; they must be of one kind (N, K, T, keys): filter them so."""
    _reading(path, strict, keys)
    _filters(filters)
    read = [(record, episode) for _, record, episode in read_files(path, strict=strict, keys=keys, **filters)]
    if not read:
        raise BadInput(f"path={str(path)!r} holds no intact episode that matches {Filters(**filters)}")
    kinds = Counter(_kind(record, episode) for record, episode in read)
    if len(kinds) > 1:
        raise BadInput(f"path={str(path)!r}: {_kinds_message(kinds)}")
    return torch.stack([episode for _, episode in read])


def _kinds_message(kinds: Counter) -> str:
    """What the episodes are, and the filter that picks one kind."""
    listed = "; ".join(
        f"source={source!r} scenario={scenario!r} K={K} N={N} length {T} ({n} episodes)"
        for (source, scenario, K, N, T, _), n in kinds.most_common()
    )
    top = kinds.most_common(1)[0][0]
    hint = "episodes=[...]"
    for position, name in ((0, "source"), (1, "scenario")):
        if sum(kind[position] == top[position] for kind in kinds) == 1:
            hint = f"{name}={top[position]!r}"
            break
    return (
        f"the selected episodes are of {len(kinds)} kinds, which do not stack into one TensorDict: {listed}. "
        f"Select one kind, e.g. with {hint}, or read them one by one with iter_episodes"
    )


def load_into_buffer(path: str | Path, buffer, *, keys=None, strict: bool = False, **filters) -> int:
    """Extend a TorchRL replay buffer with every step of the selected episodes; returns the steps.

    ``keys`` selects what is stored (e.g. the history and the label), as ``ImitationLearner.add``
    does; the rest is not decoded.
    """
    replay = rules.Rule(lambda b: callable(getattr(b, "extend", None)) and hasattr(b, "sample"), "a replay buffer")
    replay("buffer", buffer)
    _reading(path, strict, keys)
    _filters(filters)
    total = 0
    for episode in iter_episodes(path, strict=strict, keys=keys, **filters):
        buffer.extend(episode)
        total += episode.batch_size[0]
    return total
