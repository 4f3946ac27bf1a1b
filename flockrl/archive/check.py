"""What an archive holds (``archive_info``) and whether it is sound (``validate_archive``).

Both read every file the way the reader does (every intact chunk, whatever the damage), so they
work on files cut short by a killed run or damaged too, and say what can be recovered from them.
A folder is checked file by file: a file that cannot be read at all is reported as such, and the
others are checked.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap_protobuf.decoder import DecoderFactory

from flockrl.archive.reader import EpisodeReport, Filters, archive_files, file_episodes
from flockrl.archive.records import CorruptArchive
from flockrl.archive.scan import ScanReport, data_section_crc_checks


@dataclass
class FileInfo:
    path: Path
    size: int
    state: str
    readable: bool = True  # False: not an archive, or no access (``state`` says which)
    episodes: int = 0  # intact episodes (all their steps and their record read)
    steps: int = 0  # env steps of the intact episodes
    agent_steps: int = 0
    partial_steps: int = 0  # steps of episodes that never ended
    last_episode: dict[str, int] = field(default_factory=dict)  # per source, the highest intact episode's number
    damaged: dict[int, str] = field(default_factory=dict)  # episode number -> why it cannot be read
    sources: Counter = field(default_factory=Counter)  # intact episodes per source
    scenarios: Counter = field(default_factory=Counter)  # intact episodes per scenario
    topics: Counter = field(default_factory=Counter)  # messages read, per topic
    start_ns: int | None = None
    end_ns: int | None = None
    metadata: dict[str, str] = field(default_factory=dict)


def _unreadable(err: Exception) -> str:
    return f"cannot be read: {err.strerror if isinstance(err, OSError) else err}"


def file_info(path: Path) -> FileInfo:
    info = FileInfo(path, 0, "")
    try:
        report = EpisodeReport(ScanReport(path, path.stat().st_size))
        info.size = report.scan.size
        for record, _ in file_episodes(path, Filters(), report, fields=set()):  # counts: no tensor decoded
            info.episodes += 1
            info.last_episode[record["source"]] = max(record["episode"], info.last_episode.get(record["source"], -1))
            info.steps += record["steps"]
            info.agent_steps += record["steps"] * record["n_agents"]
            info.sources[record["source"]] += 1
            info.scenarios[record["scenario"]] += 1
    except (CorruptArchive, OSError) as err:
        info.state, info.readable = _unreadable(err), False
        return info
    info.state = report.scan.state
    info.topics, info.damaged, info.partial_steps = report.scan.topics, report.damaged, report.partial_steps
    info.start_ns, info.end_ns = report.scan.start_ns, report.scan.end_ns
    info.metadata = report.scan.metadata.get("flockrl", {})
    return info


def archive_info(path: str | Path) -> list[FileInfo]:
    """One :class:`FileInfo` per file of the archive (a file or a folder of them)."""
    return [file_info(file) for file in archive_files(path)]


@dataclass
class Validation:
    path: Path
    episodes: int = 0  # intact episodes, read back whole
    problems: list[str] = field(default_factory=list)


class _GenericDecoder:
    """Decodes every message from the schemas embedded in the file alone, as any reader would."""

    def __init__(self, report: ScanReport):
        self.report = report
        self.protobuf = DecoderFactory()
        self.failures: Counter = Counter()  # per topic
        self.first_error: dict[str, str] = {}

    def __call__(self, topic: str, message) -> None:
        encoding, schema = self.report.encodings[topic], self.report.schemas.get(topic)
        try:
            if encoding == MessageEncoding.JSON and schema is not None and schema.encoding == SchemaEncoding.JSONSchema:
                json.loads(message.data)
            else:
                decoder = self.protobuf.decoder_for(encoding, schema)
                if decoder is None:
                    raise ValueError(f"no protobuf or JSON schema for encoding {encoding!r}")
                decoder(message.data)
        except Exception as err:  # noqa: BLE001 - any failure to decode is the finding
            self.first_error.setdefault(topic, f"{type(err).__name__}: {err}")
            self.failures[topic] += 1

    def problems(self) -> list[str]:
        return [
            f"{topic}: {n} messages do not decode with the embedded schema (first: {self.first_error[topic]})"
            for topic, n in self.failures.items()
        ]


def validate_file(path: Path) -> Validation:
    result = Validation(path)
    try:
        report = EpisodeReport(ScanReport(path, path.stat().st_size))
        decode = _GenericDecoder(report.scan)
        for _ in file_episodes(path, Filters(), report, each_message=decode):
            result.episodes += 1
        crc = data_section_crc_checks(path, report.scan)
    except (CorruptArchive, OSError) as err:
        result.problems.append(_unreadable(err))
        return result
    scan = report.scan
    result.problems += decode.problems()
    if not report.sound:
        result.problems.append(f"{report.describe()}: {result.episodes} intact episodes can be recovered")
    elif scan.statistics is not None and scan.statistics.message_count != sum(scan.topics.values()):
        counted, held = scan.statistics.message_count, sum(scan.topics.values())
        result.problems.append(f"the summary counts {counted} messages, the file holds {held}")
    if crc is False and scan.complete:
        result.problems.append("the data section's CRC does not check: bytes outside the chunks are damaged")
    if report.partial_steps:
        result.problems.append(f"{report.partial_steps} training steps belong to episodes that never ended")
    if "flockrl" not in scan.metadata:
        result.problems.append("no 'flockrl' metadata record: not written by flockrl")
    return result


def validate_archive(path: str | Path) -> list[Validation]:
    """One :class:`Validation` per file; a sound file has no problems."""
    return [validate_file(file) for file in archive_files(path)]
