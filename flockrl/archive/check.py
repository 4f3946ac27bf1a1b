"""What an archive holds (``archive_info``) and whether it is sound (``validate_archive``).

Both read every file front to back, so they work on files cut short by a killed run too, and
say what can be recovered from them.
"""

from __future__ import annotations

import json
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap_protobuf.decoder import DecoderFactory

from flockrl.archive import schemas
from flockrl.archive.reader import Filters, ScanReport, archive_files, file_episodes, scan


@dataclass
class FileInfo:
    path: Path
    size: int
    state: str
    episodes: int = 0
    steps: int = 0  # env steps of the complete episodes
    agent_steps: int = 0
    partial_steps: int = 0  # steps of episodes cut off before their end
    last_episode: dict[str, int] = field(default_factory=dict)  # per source, the highest complete episode's number
    sources: Counter = field(default_factory=Counter)  # episodes per source
    scenarios: Counter = field(default_factory=Counter)  # episodes per scenario
    topics: Counter = field(default_factory=Counter)  # messages per topic
    start_ns: int | None = None
    end_ns: int | None = None
    metadata: dict[str, str] = field(default_factory=dict)


def file_info(path: Path) -> FileInfo:
    report = ScanReport(path, path.stat().st_size)
    info = FileInfo(path, report.size, "")
    for topic, message in scan(path, report):
        if topic == schemas.EPISODES_TOPIC:
            record = json.loads(message.data)
            info.episodes += 1
            info.last_episode[record["source"]] = max(record["episode"], info.last_episode.get(record["source"], -1))
            info.steps += record["steps"]
            info.agent_steps += record["steps"] * record["n_agents"]
            info.sources[record["source"]] += 1
            info.scenarios[record["scenario"]] += 1
    info.state, info.topics = report.state, report.topics
    info.partial_steps = report.topics[schemas.TRAINING_TOPIC] - info.steps
    info.start_ns, info.end_ns = report.start_ns, report.end_ns
    info.metadata = report.metadata.get("flockrl", {})
    return info


def archive_info(path: str | Path) -> list[FileInfo]:
    """One :class:`FileInfo` per file of the archive (a file or a folder of them)."""
    return [file_info(file) for file in archive_files(path)]


@dataclass
class Validation:
    path: Path
    episodes: int = 0  # complete episodes that read back whole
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
    report = ScanReport(path, path.stat().st_size)
    result = Validation(path)
    decode = _GenericDecoder(report)
    for _ in file_episodes(path, Filters(), report, each_message=decode):
        result.episodes += 1
    result.problems += decode.problems()
    if not report.complete:
        result.problems.append(f"{report.state}; {result.episodes} complete episodes can be recovered")
    elif report.statistics is not None and report.statistics.message_count != sum(report.topics.values()):
        counted, held = report.statistics.message_count, sum(report.topics.values())
        result.problems.append(f"the summary counts {counted} messages, the file holds {held}")
    if report.partial_steps:
        result.problems.append(f"{report.partial_steps} training steps belong to episodes that never ended")
    if "flockrl" not in report.metadata:
        result.problems.append("no 'flockrl' metadata record: not written by flockrl")
    return result


def validate_archive(path: str | Path) -> list[Validation]:
    """One :class:`Validation` per file; a sound file has no problems."""
    return [validate_file(file) for file in archive_files(path)]
