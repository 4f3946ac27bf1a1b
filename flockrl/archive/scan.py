"""An MCAP file's records, read through damage: every chunk whose CRC checks, wherever the damage is.

With a readable summary (the footer's CRC over it checks), its chunk index says where every chunk
lies: each chunk is read on its own, so damage costs exactly the chunks it touches. Without one
(a file cut short by a killed run, a damaged summary) the data section is read front to back,
and at damage the scan resynchronises on the next chunk or attachment whose CRC checks, so again
only the damaged chunks are lost. Nothing is guessed: a record is used only when it parses to
exactly its length and, for chunks and attachments, its CRC checks; no length is trusted beyond
the end of the file. What was lost is noted in the :class:`ScanReport` as byte ranges and why.

A file with neither its summary nor its first chunk (which holds the channel definitions) has
nothing decodable left: the messages of later chunks cannot be told apart.
"""

from __future__ import annotations

import re
import struct
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from flockrl.errors import BadInput

MAGIC = b"\x89MCAP0\r\n"
#: No chunk this writer makes comes near this; a larger claimed size is corruption, not data.
MAX_CHUNK_BYTES = 2**30
SUMMARY_MISSING = "the file ends without its summary"
_FOOTER = struct.Struct("<BQQQI")  # opcode, length (20), summary start, summary offset start, CRC
_RECORDS = {
    Opcode.HEADER: Header,
    Opcode.FOOTER: Footer,
    Opcode.SCHEMA: Schema,
    Opcode.CHANNEL: Channel,
    Opcode.MESSAGE: Message,
    Opcode.CHUNK: Chunk,
    Opcode.MESSAGE_INDEX: MessageIndex,
    Opcode.CHUNK_INDEX: ChunkIndex,
    Opcode.ATTACHMENT: Attachment,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex,
    Opcode.STATISTICS: Statistics,
    Opcode.METADATA: Metadata,
    Opcode.METADATA_INDEX: MetadataIndex,
    Opcode.SUMMARY_OFFSET: SummaryOffset,
    Opcode.DATA_END: DataEnd,
}
#: What a damaged record can raise while it is parsed.
_PARSE_ERRORS = (McapError, ValueError, struct.error, zstandard.ZstdError, RuntimeError, KeyError, OverflowError)
_SYNC = re.compile(b"[\x06\x09]")  # the opcodes of the records a scan resynchronises on
_WINDOW = 1 << 20
_HEAD = 256  # bytes enough to check a chunk's or an attachment's lengths before reading it


class CorruptArchive(BadInput):
    """An archive that cannot be read (in ``strict`` mode: one with any damage)."""


class Damaged(Exception):
    """A record that cannot be used: ``what`` says why."""

    def __init__(self, what: str):
        super().__init__(what)
        self.what = what


@dataclass
class Damage:
    """Bytes ``[start, end)`` of a file that could not be used, and why."""

    start: int
    end: int
    what: str

    def __str__(self) -> str:
        return f"bytes {self.start}..{self.end}: {self.what}"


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
        return ", ".join(parts)


class _File:
    """Reads at offsets, never past the end (a corrupt length fails here, as damage, not as a huge read)."""

    def __init__(self, file, size: int):
        self.file, self.size = file, size

    def read_at(self, offset: int, n: int) -> bytes:
        if offset < 0 or n < 0 or offset + n > self.size:
            raise Damaged(f"a record needs {n} bytes at byte {offset}, the file has {self.size - offset}")
        self.file.seek(offset)
        return self.file.read(n)


def _parse(opcode: int, body: bytes):
    """The record ``opcode`` from its ``body``, which it must fill exactly (unknown opcodes: None)."""
    kind = _RECORDS.get(opcode)
    if kind is None:
        return None
    stream = ReadDataStream(BytesIO(body))
    try:
        record = kind.read(stream, len(body)) if kind is Message else kind.read(stream)
    except _PARSE_ERRORS as err:
        raise Damaged(f"a {kind.__name__} record does not parse ({type(err).__name__}: {err})") from None
    if stream.count != len(body):
        raise Damaged(f"a {kind.__name__} record does not fill its length ({stream.count} of {len(body)} bytes)")
    if kind is Attachment and body[-4:] != b"\0\0\0\0" and zlib.crc32(body[:-4]) != int.from_bytes(body[-4:], "little"):
        raise Damaged("an attachment's CRC does not check")
    return record


def _record_at(file: _File, offset: int, header: bytes | None = None):
    """The record at ``offset``: ``(opcode, record, end)``; a chunk comes back as its records."""
    header = header if header is not None else file.read_at(offset, 9)
    opcode, length = struct.unpack("<BQ", header)
    if opcode not in _RECORDS:
        raise Damaged(f"no record starts here (opcode {opcode:#04x})")
    body = file.read_at(offset + 9, length)
    record = _parse(opcode, body)
    if opcode == Opcode.CHUNK:
        record = chunk_records(record)
    return opcode, record, offset + 9 + length


def chunk_records(chunk: Chunk) -> list:
    """A chunk's schemas, channels and messages, after its CRC checks (a chunk without one: once it parses)."""
    if chunk.uncompressed_size > MAX_CHUNK_BYTES:
        raise Damaged(f"a chunk claims {chunk.uncompressed_size} uncompressed bytes")
    try:
        if chunk.compression == "zstd":
            if zstandard.frame_content_size(chunk.data) != chunk.uncompressed_size:
                raise Damaged("a chunk's zstd frame does not hold the size its header claims")
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            data = _lz4().decompress(chunk.data)
        elif chunk.compression == "":
            data = chunk.data
        else:
            raise Damaged(f"a chunk with unknown compression {chunk.compression[:20]!r}")
    except _PARSE_ERRORS as err:
        raise Damaged(f"a chunk does not decompress ({type(err).__name__}: {err})") from None
    if len(data) != chunk.uncompressed_size:
        raise Damaged(f"a chunk holds {len(data)} bytes, its header claims {chunk.uncompressed_size}")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise Damaged("a chunk's CRC does not check")
    records, offset = [], 0
    while offset < len(data):
        if offset + 9 > len(data):
            raise Damaged("a chunk ends inside a record")
        opcode, length = struct.unpack_from("<BQ", data, offset)
        if offset + 9 + length > len(data):
            raise Damaged("a record runs past the end of its chunk")
        if opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
            records.append(_parse(opcode, data[offset + 9 : offset + 9 + length]))
        offset += 9 + length
    return records


def _lz4():
    try:
        import lz4.frame  # flockrl writes zstd; lz4 only for files other writers made
    except ImportError:
        raise Damaged("an lz4 chunk, and the lz4 package is not installed (pip install lz4)") from None
    return lz4.frame


def _verified_at(file: _File, offset: int, block: bytes, at: int):
    """The chunk or attachment at ``offset`` (``block[at]``) if it is whole and its CRC checks, else None."""
    head = block[at : at + _HEAD]
    if len(head) < _HEAD:
        head = file.read_at(offset, min(_HEAD, file.size - offset))
    try:
        opcode, length = struct.unpack_from("<BQ", head)
        if offset + 9 + length > file.size:
            return None
        if opcode == Opcode.CHUNK:
            (crc, name) = struct.unpack_from("<II", head, 33)
            if crc == 0 or name > 8:
                return None
            (records,) = struct.unpack_from("<Q", head, 41 + name)
            if length != 8 + 8 + 8 + 4 + 4 + name + 8 + records:
                return None
        else:
            (name,) = struct.unpack_from("<I", head, 25)
            (media,) = struct.unpack_from("<I", head, 29 + name)  # past the head: struct.error, no record
            (data,) = struct.unpack_from("<Q", head, 33 + name + media)
            if length != 8 + 8 + 4 + name + 4 + media + 8 + data + 4:
                return None
            if file.read_at(offset + 9 + length - 4, 4) == b"\0\0\0\0":
                return None  # no CRC: nothing to check it against
        return _record_at(file, offset, head[:9])
    except (Damaged, struct.error):
        return None


def _resync(file: _File, start: int):
    """The first chunk or attachment at or after ``start`` whose CRC checks: ``(offset, (opcode, record, end))``."""
    for base in range(start, file.size, _WINDOW):
        block = file.read_at(base, min(_WINDOW + _HEAD, file.size - base))
        for match in _SYNC.finditer(block, 0, _WINDOW):
            found = _verified_at(file, base + match.start(), block, match.start())
            if found is not None:
                return base + match.start(), found
    return None, None


def _note_message(report: ScanReport, topic: str, message: Message) -> None:
    report.topics[topic] += 1
    report.start_ns = message.log_time if report.start_ns is None else min(report.start_ns, message.log_time)
    report.end_ns = message.log_time if report.end_ns is None else max(report.end_ns, message.log_time)


class _Channels:
    """Channel id -> topic, and what the report says about each topic's schema and encoding."""

    def __init__(self, report: ScanReport):
        self.report = report
        self.schemas: dict[int, Schema] = {}
        self.topics: dict[int, str] = {}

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
                topic = self.topics.get(record.channel_id)
                if topic is None:
                    self.report.orphans += 1  # its channel was defined in damaged bytes
                    continue
                _note_message(self.report, topic, record)
                yield topic, record
            else:
                self.add(record)


def _summary(file: _File, report: ScanReport) -> list | None:
    """The summary's records, or None (and why in ``report.summary_problem``) where it cannot be used."""
    footer_at = file.size - len(MAGIC) - _FOOTER.size
    if footer_at < len(MAGIC) or file.read_at(file.size - len(MAGIC), len(MAGIC)) != MAGIC:
        report.summary_problem = SUMMARY_MISSING
        return None
    opcode, length, start, offsets, crc = _FOOTER.unpack(file.read_at(footer_at, _FOOTER.size))
    if opcode != Opcode.FOOTER or length != 20 or not len(MAGIC) <= start <= footer_at:
        report.summary_problem = "its footer is damaged"
        return None
    if start == 0:
        report.summary_problem = "the file has no summary"
        return None
    data = file.read_at(start, footer_at - start)
    if crc and zlib.crc32(file.read_at(footer_at, _FOOTER.size - 4), zlib.crc32(data)) != crc:
        report.summary_problem = "its summary is damaged (its CRC does not check)"
        return None
    records, offset = [], 0
    try:
        while offset < len(data):
            opcode, length = struct.unpack_from("<BQ", data, offset)
            if offset + 9 + length > len(data):
                raise Damaged("a summary record runs past the footer")
            records.append(_parse(opcode, data[offset + 9 : offset + 9 + length]))
            offset += 9 + length
    except (Damaged, struct.error) as err:
        report.summary_problem = f"its summary does not parse ({err})"
        return None
    if start >= 13 and file.read_at(start - 13, 1)[0] == Opcode.DATA_END:
        report.data_end = start - 13
    return records


def _header(file: _File, report: ScanReport) -> int | None:
    """Checks the magic and the header record: the offset after them, or None where the header is damaged."""
    if file.read_at(0, len(MAGIC)) != MAGIC:
        report.damage.append(Damage(0, len(MAGIC), "the file's magic is damaged"))
    try:
        opcode, record, end = _record_at(file, len(MAGIC))
        if opcode != Opcode.HEADER:
            raise Damaged("the file does not start with a header record")
        return end
    except Damaged as err:
        report.damage.append(Damage(len(MAGIC), len(MAGIC) + 9, f"its header: {err.what}"))
        return None


def _indexed(file: _File, summary: list, report: ScanReport) -> Iterator[tuple[str, Message]]:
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
            opcode, record, end = _record_at(file, index.offset)
            if end != index.offset + index.length or not isinstance(record, (Metadata, Attachment)):
                raise Damaged("the record the summary points to is not there")
        except Damaged as err:
            report.damage.append(Damage(index.offset, index.offset + index.length, f"{index.name}: {err.what}"))
            continue
        if isinstance(record, Metadata):
            report.metadata[record.name] = dict(record.metadata)
        else:
            report.attachments[record.name] = record.data
    chunks = sorted((r for r in summary if isinstance(r, ChunkIndex)), key=lambda c: c.chunk_start_offset)
    for index in chunks:
        start, end = index.chunk_start_offset, index.chunk_start_offset + index.chunk_length
        try:
            opcode, records, at = _record_at(file, start)
            if opcode != Opcode.CHUNK or at != end:
                raise Damaged("the chunk the summary points to is not there")
        except Damaged as err:
            report.damage.append(Damage(start, end, err.what))
            continue
        yield from channels.messages(records)


def _forward(file: _File, report: ScanReport) -> Iterator[tuple[str, Message]]:
    """The data section front to back, resynchronising after damage."""
    channels = _Channels(report)
    offset = _header(file, report)
    if offset is None:
        offset, found = _resync(file, len(MAGIC))
        if offset is not None:
            report.damage[-1].end = offset
    else:
        found = None
    while offset is not None and offset < file.size:
        try:
            opcode, record, end = found or _record_at(file, offset)
        except Damaged as err:
            resumed, found = _resync(file, offset + 1)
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
            report.metadata[record.name] = dict(record.metadata)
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
        file = _File(handle, report.size)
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
            block = file.read(min(left, _WINDOW))
            crc, left = zlib.crc32(block, crc), left - len(block)
    return crc == report.data_section_crc
