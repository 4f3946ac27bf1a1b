"""The archive file being written: its channels, metadata, the config attachment, the timeline.

:class:`~flockrl.archive.recorder.Recorder` (``Recorder(writer, scenario, ...)``) is the TorchRL
way in: a collector ``postproc`` that writes every step it sees (see that module); the Foxglove
messages are encoded in :mod:`flockrl.archive.foxglove`.

Streaming and crash safety: messages go into zstd chunks of at most ``chunk_size`` bytes; when an
episode's last step is written, so is its episode record (``/flockrl/episodes``), and the chunk
is closed and flushed to the OS. A run killed at any moment thus leaves a file whose readable
prefix holds every episode that has its record. :meth:`ArchiveWriter.close` writes the indexes
and summary that make the file complete (a ``with`` block does it on errors too).

The timeline: each episode gets its own window of log time, ``episode_steps + 1`` nominal
steps long, in the order episodes start, beginning at the wall-clock time the archive was opened;
step ``t`` of an episode is logged ``t`` nominal steps into its window. Foxglove thus plays the
episodes one after another at simulated speed, even those collected side by side.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import datetime, timezone
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, IndexType, Writer
from mcap_protobuf.schema import register_schema as register_protobuf_schema

from flockrl.archive import schemas
from flockrl.archive.foxglove import FOXGLOVE_MESSAGES
from flockrl.errors import BadInput

TOPIC_SETS = {"all": schemas.TRAINING_TOPICS + schemas.VIEW_TOPICS, "training": schemas.TRAINING_TOPICS}
#: Chunks close at this size (and at every episode's end): bounds what the writer holds in memory.
CHUNK_SIZE = 4 * 2**20
VIEW_HZ = 50.0


def code_commit() -> str | None:
    """The git commit of flockrl's own checkout (``-dirty`` with local changes), where it is one."""
    try:
        git = ["git", "-C", str(Path(__file__).parent), "describe", "--always", "--dirty"]
        out = subprocess.run(git, capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.TimeoutExpired):
        return None
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else None


def code_version() -> str:
    try:
        return version("flockrl")
    except PackageNotFoundError:
        return "unknown"


@dataclass
class Episode:
    """An episode in progress on one env of the batch."""

    number: int
    recorded: bool  # False: thinned out by ``every``
    origin_ns: int = 0  # log time of its first step
    first_step: int = 0
    steps: int = 0
    cost: float = 0.0


class ArchiveWriter:
    """One MCAP archive being written.

    Args:
        path: the ``.mcap`` file (its folder is created).
        metadata: written at the start as the ``flockrl`` metadata record (values become strings);
            the code's version, the creation time and ``record_every`` are added.
        config_yaml: the resolved config, attached as ``config.yaml``.
        topics: ``"all"`` (training data and the Foxglove view) or ``"training"`` (training data
            and episode records only).
        every: record every ``every``-th episode only (episodes are numbered whether recorded or not).
        view_hz: the agents and the scene are shown at most this often in simulated time (every
            step where dt is longer; 0: every step): a screen shows no more, and at dt = 10 ms it
            halves what the view costs. The metrics are written every step.
        first_episode: the first episode's number (a continued run numbers on from its checkpoint).
        held: per source, the highest episode number an earlier segment of the run holds
            complete: those episodes are not written again (a killed run's round in flight, redone).
    """

    def __init__(
        self,
        path: str | Path,
        *,
        metadata: Mapping[str, object] | None = None,
        config_yaml: str | None = None,
        topics: str = "all",
        every: int = 1,
        view_hz: float = VIEW_HZ,
        chunk_size: int = CHUNK_SIZE,
        first_episode: int = 0,
        held: Mapping[str, int] | None = None,
    ):
        if topics not in TOPIC_SETS:
            raise BadInput(f"record.topics={topics!r} is not allowed: expected one of {sorted(TOPIC_SETS)}")
        if not isinstance(every, int) or every < 1:
            raise BadInput(f"record.every={every!r} is not allowed: expected an integer >= 1 (1 records every episode)")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if view_hz < 0:
            raise BadInput(f"record.view_hz={view_hz!r} is not allowed: expected a rate >= 0 (0: every step)")
        self.every, self.view_hz = every, view_hz
        self.views = topics == "all"
        self._file = open(self.path, "wb")
        # No attachment index without an attachment: pymcap-cli doctor flags an empty group's offset.
        indexes = IndexType.ALL if config_yaml is not None else IndexType.ALL & ~IndexType.ATTACHMENT
        self._mcap = Writer(
            self._file,
            chunk_size=chunk_size,
            compression=CompressionType.ZSTD,
            index_types=indexes,
            enable_data_crcs=True,
        )
        self._mcap.start(library=f"flockrl {code_version()}")
        self.start_ns = time.time_ns()
        self._cursor_ns = self.start_ns
        self._episodes, self.held = first_episode, dict(held or {})
        self._channels = self._register(TOPIC_SETS[topics])
        created = datetime.fromtimestamp(self.start_ns / 1e9, timezone.utc).isoformat(timespec="seconds")
        commit = code_commit()
        header = {
            "code_version": code_version() + (f"+{commit}" if commit else ""),
            "created": created,
            "record_every": str(every),  # episode numbers step by this: the reader tells lost ones from gaps
            **{k: str(v) for k, v in (metadata or {}).items()},
        }
        self._mcap.add_metadata("flockrl", header)
        if config_yaml is not None:
            self._mcap.add_attachment(
                self.start_ns, self.start_ns, "config.yaml", "application/yaml", config_yaml.encode()
            )
        self._file.flush()
        self.closed = False
        self.failure: str | None = None  # why recording stopped early (a full disk), if it did

    def _register(self, topics) -> dict[str, int]:
        json_schemas = {schemas.EPISODES_TOPIC: schemas.EPISODE_SCHEMA, schemas.METRICS_TOPIC: schemas.METRICS_SCHEMA}
        channels = {}
        for topic in topics:
            if topic in json_schemas:
                schema = json_schemas[topic]
                sid = self._mcap.register_schema(
                    schema["title"], SchemaEncoding.JSONSchema, schemas.json_schema(schema)
                )
                encoding = MessageEncoding.JSON
            elif topic == schemas.TRAINING_TOPIC:
                sid = self._mcap.register_schema(
                    schemas.TRAINING_SCHEMA_NAME, SchemaEncoding.Protobuf, schemas.training_schema()
                )
                encoding = MessageEncoding.Protobuf
            else:
                sid = register_protobuf_schema(self._mcap, FOXGLOVE_MESSAGES[topic])
                encoding = MessageEncoding.Protobuf
            channels[topic] = self._mcap.register_channel(topic, encoding, sid)
        return channels

    def add_json_topics(self, topics, schema: dict) -> None:
        """Topics of JSON messages under the JSON ``schema`` (a dict with a ``title``), beyond the
        archive's own: what a collection adds of its own (a flight's per-robot timing, say)."""
        sid = self._mcap.register_schema(schema["title"], SchemaEncoding.JSONSchema, schemas.json_schema(schema))
        for topic in topics:
            if topic in self._channels:
                raise BadInput(f"topic {topic!r} is in the archive already")
            self._channels[topic] = self._mcap.register_channel(topic, MessageEncoding.JSON, sid)

    # ----------------------------------------------------------- used by the recorders
    def new_episode(self, steps: int, tick_ns: int, source: str) -> Episode:
        """The next episode's number and its window on the timeline (``steps + 1`` ticks)."""
        number = self._episodes
        self._episodes += 1
        recorded = number % self.every == 0 and number > self.held.get(source, -1)
        episode = Episode(number, recorded=recorded, origin_ns=self._cursor_ns)
        if episode.recorded:
            self._cursor_ns += (steps + 1) * tick_ns
        return episode

    def write(self, topic: str, log_time: int, data: bytes, sequence: int = 0) -> None:
        self._mcap.add_message(self._channels[topic], log_time, data, log_time, sequence)

    def end_episode(self, log_time: int, record: dict) -> None:
        """The episode record, then the chunk to disk: the episode is now recoverable."""
        self.write(schemas.EPISODES_TOPIC, log_time, json.dumps(record).encode())
        self._mcap.flush()

    def stop(self, error: OSError) -> None:
        """The disk is full (or the file cannot grow): stop recording and let the run go on.

        What was flushed, every episode before the one being written, stays recoverable
        (``flockrl-archive info`` reads the prefix); losing the training to the archive would be worse.
        """
        self.failure = f"{error.strerror or error} at episode {self._episodes - 1}"
        self.closed = True
        print(
            f"flockrl: warning: archive {self.path}: {self.failure}; recording stopped, the run goes on",
            file=sys.stderr,
        )
        try:
            self._file.close()
        except OSError:
            pass  # the buffered tail is lost either way; the flushed episodes are on disk

    # ------------------------------------------------------------------------- closing
    def close(self) -> None:
        """Write the indexes and summary; the file is then a complete MCAP file."""
        if not self.closed:
            try:
                self._mcap.finish()
                self._file.close()
            except OSError as error:
                self.stop(error)
            self.closed = True

    def __enter__(self) -> ArchiveWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
