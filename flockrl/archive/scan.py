"""An MCAP file's records, read through damage: every chunk whose CRC checks, wherever the damage is.

With a readable summary (the footer's CRC over it checks), its chunk index says where every chunk
lies: each chunk is read on its own, so damage costs exactly the chunks it touches. Without one
(a file cut short by a killed run, a damaged summary) the data section is read front to back,
and at damage the scan resynchronises on the next chunk or attachment whose CRC checks, so again
only the damaged chunks are lost. Nothing is guessed: a record is used only when it parses to
exactly its length and, for chunks and attachments, its CRC checks; no length is trusted beyond
the end of the file. What was lost is noted in the :class:`ScanReport` as byte ranges and why.

A file with neither its summary nor its first chunk (which holds the channel definitions) is
read through the channel map flockrl's metadata record keeps (before the first chunk, with a
checksum of its own): every later intact chunk is read. An archive an older flockrl wrote has no
such map: its later chunks' messages cannot be told apart, and the report says so.
"""

from __future__ import annotations

import json
import struct
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    ChunkIndex,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)

from flockrl.archive import schemas
from flockrl.archive.records import (
    FOOTER,
    MAGIC,
    SUMMARY_MISSING,
    WINDOW,
    CorruptArchive,
    Damage,
    Damaged,
    File,
    parse_record,
    record_at,
    resync,
)


@dataclass
class ScanReport:
    """What a read of one file found, besides its messages."""

    path: Path
    size: int
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    topics: Counter = field(default_factory=Counter)
    schemas: dict[str, Schema | None] = field(default_factory=dict)  # topic -> schema
    encodings: dict[str, str] = field(default_factory=dict)  # topic -> message encoding
    statistics: Statistics | None = None
    message_counts: dict[str, int] = field(default_factory=dict)  # per topic, as the summary counts them
    summary_problem: str | None = None  # why the summary was not used (None: it was)
    damage: list[Damage] = field(default_factory=list)
    orphans: int = 0  # messages whose channel was defined in damaged bytes: unreadable
    recovered_channels: int = 0  # channels defined in damaged bytes, known from flockrl's channel map
    data_end: int | None = None  # offset of the DataEnd record, where it was found
    data_section_crc: int = 0  # what the DataEnd record says (0: not computed by the writer)
    start_ns: int | None = None
    end_ns: int | None = None

    @property
    def complete(self) -> bool:
        return self.summary_problem is None and not self.damage

    @property
    def state(self) -> str:
        if self.complete:
            return "complete"
        parts = [] if self.summary_problem is None else [f"{self.summary_problem}; read front to back"]
        if self.damage:
            shown = "; ".join(map(str, self.damage[:3])) + ("; ..." if len(self.damage) > 3 else "")
            parts.append(f"damaged regions: {len(self.damage)} ({shown})")
        if self.orphans:
            parts.append(f"{self.orphans} messages of channels defined in the damaged bytes cannot be read")
        if self.recovered_channels:
            parts.append(f"{self.recovered_channels} channels defined in the damaged bytes known from its metadata")
        return ", ".join(parts)


def _note_message(report: ScanReport, topic: str, message: Message) -> None:
    report.topics[topic] += 1
    report.start_ns = message.log_time if report.start_ns is None else min(report.start_ns, message.log_time)
    report.end_ns = message.log_time if report.end_ns is None else max(report.end_ns, message.log_time)


def _metadata(report: ScanReport, record: Metadata, start: int, end: int) -> None:
    """A metadata record, used once its checksum checks (flockrl's: MCAP gives metadata records none)."""
    entries = dict(record.metadata)
    crc = entries.get(schemas.METADATA_CRC)
    if crc is not None and crc != schemas.metadata_crc(entries):
        report.damage.append(Damage(start, end, f"its {record.name} metadata record (its checksum does not check)"))
        return
    report.metadata[record.name] = entries


class _Channels:
    """Channel id -> topic, and what the report says about each topic's schema and encoding.

    A channel whose definition was in damaged bytes (the first chunk, without a summary) is known
    from the channel map flockrl's metadata record keeps, where the file has one."""

    def __init__(self, report: ScanReport):
        self.report = report
        self.schemas: dict[int, Schema] = {}
        self.topics: dict[int, str] = {}

    def _mapped(self, channel: int) -> str | None:
        known = self.report.metadata.get("flockrl", {}).get(schemas.METADATA_CHANNELS)
        topic = json.loads(known).get(str(channel)) if known else None
        if topic is not None:
            self.topics[channel] = topic
            self.report.recovered_channels += 1
        return topic

    def add(self, record) -> None:
        if isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Channel):
            self.topics[record.id] = record.topic
            self.report.encodings[record.topic] = record.message_encoding
            self.report.schemas[record.topic] = self.schemas.get(record.schema_id)

    def messages(self, records) -> Iterator[tuple[str, Message]]:
        for record in records:
            if isinstance(record, Message):
                topic = self.topics.get(record.channel_id) or self._mapped(record.channel_id)
                if topic is None:
                    self.report.orphans += 1  # its channel was defined in damaged bytes
                    continue
                _note_message(self.report, topic, record)
                yield topic, record
            else:
                self.add(record)


def _summary(file: File, report: ScanReport) -> list | None:
    """The summary's records, or None (and why in ``report.summary_problem``) where it cannot be used."""
    footer_at = file.size - len(MAGIC) - FOOTER.size
    if footer_at < len(MAGIC) or file.read_at(file.size - len(MAGIC), len(MAGIC)) != MAGIC:
        report.summary_problem = SUMMARY_MISSING
        return None
    opcode, length, start, offsets, crc = FOOTER.unpack(file.read_at(footer_at, FOOTER.size))
    if opcode != Opcode.FOOTER or length != 20 or not len(MAGIC) <= start <= footer_at:
        report.summary_problem = "its footer is damaged"
        return None
    if start == 0:
        report.summary_problem = "the file has no summary"
        return None
    data = file.read_at(start, footer_at - start)
    if crc and zlib.crc32(file.read_at(footer_at, FOOTER.size - 4), zlib.crc32(data)) != crc:
        report.summary_problem = "its summary is damaged (its CRC does not check)"
        return None
    records, offset = [], 0
    try:
        while offset < len(data):
            opcode, length = struct.unpack_from("<BQ", data, offset)
            if offset + 9 + length > len(data):
                raise Damaged("a summary record runs past the footer")
            records.append(parse_record(opcode, data[offset + 9 : offset + 9 + length]))
            offset += 9 + length
    except (Damaged, struct.error) as err:
        report.summary_problem = f"its summary does not parse ({err})"
        return None
    if start >= 13 and file.read_at(start - 13, 1)[0] == Opcode.DATA_END:
        report.data_end = start - 13
    return records


def _header(file: File, report: ScanReport) -> int | None:
    """Checks the magic and the header record: the offset after them, or None where the header is damaged."""
    if file.read_at(0, len(MAGIC)) != MAGIC:
        report.damage.append(Damage(0, len(MAGIC), "the file's magic is damaged"))
    try:
        opcode, record, end = record_at(file, len(MAGIC))
        if opcode != Opcode.HEADER:
            raise Damaged("the file does not start with a header record")
        return end
    except Damaged as err:
        report.damage.append(Damage(len(MAGIC), len(MAGIC) + 9, f"its header: {err.what}"))
        return None


def _indexed(file: File, summary: list, report: ScanReport) -> Iterator[tuple[str, Message]]:
    """Every chunk the summary's chunk index lists, each read on its own."""
    channels = _Channels(report)
    for record in summary:
        channels.add(record)
        if isinstance(record, Statistics):
            report.statistics = record
    if report.statistics is not None:
        counts = report.statistics.channel_message_counts.items()
        report.message_counts = {channels.topics[c]: n for c, n in counts if c in channels.topics}
    _header(file, report)
    for index in (r for r in summary if isinstance(r, (MetadataIndex, AttachmentIndex))):
        try:
            opcode, record, end = record_at(file, index.offset)
            if end != index.offset + index.length or not isinstance(record, (Metadata, Attachment)):
                raise Damaged("the record the summary points to is not there")
        except Damaged as err:
            report.damage.append(Damage(index.offset, index.offset + index.length, f"{index.name}: {err.what}"))
            continue
        if isinstance(record, Metadata):
            _metadata(report, record, index.offset, end)
        else:
            report.attachments[record.name] = record.data
    chunks = sorted((r for r in summary if isinstance(r, ChunkIndex)), key=lambda c: c.chunk_start_offset)
    for index in chunks:
        start, end = index.chunk_start_offset, index.chunk_start_offset + index.chunk_length
        try:
            opcode, records, at = record_at(file, start)
            if opcode != Opcode.CHUNK or at != end:
                raise Damaged("the chunk the summary points to is not there")
        except Damaged as err:
            report.damage.append(Damage(start, end, err.what))
            continue
        yield from channels.messages(records)


def _forward(file: File, report: ScanReport) -> Iterator[tuple[str, Message]]:
    """The data section front to back, resynchronising after damage."""
    channels = _Channels(report)
    offset = _header(file, report)
    if offset is None:
        offset, found = resync(file, len(MAGIC))
        if offset is not None:
            report.damage[-1].end = offset
    else:
        found = None
    while offset is not None and offset < file.size:
        try:
            opcode, record, end = found or record_at(file, offset)
        except Damaged as err:
            resumed, found = resync(file, offset + 1)
            cut = resumed is None and report.summary_problem == SUMMARY_MISSING
            report.damage.append(Damage(offset, resumed or file.size, f"cut short: {err.what}" if cut else err.what))
            offset = resumed
            continue
        found = None
        if opcode == Opcode.CHUNK:
            yield from channels.messages(record)
        elif opcode in (Opcode.SCHEMA, Opcode.CHANNEL):
            channels.add(record)
        elif opcode == Opcode.MESSAGE:
            yield from channels.messages([record])
        elif opcode == Opcode.METADATA:
            _metadata(report, record, offset, end)
        elif opcode == Opcode.ATTACHMENT:
            report.attachments[record.name] = record.data
        elif opcode in (Opcode.DATA_END, Opcode.FOOTER):
            if opcode == Opcode.DATA_END:
                report.data_end, report.data_section_crc = offset, record.data_section_crc
            return  # what follows is the summary, which could not be used
        offset = end


def scan(path: Path, report: ScanReport) -> Iterator[tuple[str, Message]]:
    """Every message of the intact chunks of one file as ``(topic, message)``, in file order.

    Damage is noted in ``report``; only a file that is no MCAP file at all (neither its start
    nor its end is MCAP's magic) raises :class:`CorruptArchive`.
    """
    with open(path, "rb") as handle:
        file = File(handle, report.size)
        head = file.read_at(0, min(len(MAGIC), file.size))
        tail = file.read_at(file.size - len(head), len(head))
        if MAGIC not in (head, tail):
            raise CorruptArchive(f"{path} is not an MCAP archive (it neither starts nor ends with MCAP's magic)")
        summary = _summary(file, report)
        if summary is not None:
            if report.data_end is not None:
                (report.data_section_crc,) = struct.unpack("<I", file.read_at(report.data_end + 9, 4))
            yield from _indexed(file, summary, report)
        else:
            yield from _forward(file, report)


def data_section_crc_checks(path: Path, report: ScanReport) -> bool | None:
    """Whether the data section's CRC (DataEnd's) checks; None where the writer did not compute one."""
    if report.data_end is None or not report.data_section_crc:
        return None
    crc = 0
    with open(path, "rb") as file:
        left = report.data_end
        while left:
            block = file.read(min(left, WINDOW))
            crc, left = zlib.crc32(block, crc), left - len(block)
    return crc == report.data_section_crc
