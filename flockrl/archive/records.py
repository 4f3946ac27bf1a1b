"""MCAP records read one by one, with nothing trusted: a record is used only when it parses to
exactly its length and, for chunks and attachments, its CRC checks, and no length is trusted
beyond the end of the file. :mod:`flockrl.archive.scan` builds the damage-proof read on these.
"""

from __future__ import annotations

import re
import struct
import zlib
from dataclasses import dataclass
from io import BytesIO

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
FOOTER = struct.Struct("<BQQQI")  # opcode, length (20), summary start, summary offset start, CRC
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
WINDOW = 1 << 20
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


class File:
    """Reads at offsets, never past the end (a corrupt length fails here, as damage, not as a huge read)."""

    def __init__(self, file, size: int):
        self.file, self.size = file, size

    def read_at(self, offset: int, n: int) -> bytes:
        if offset < 0 or n < 0 or offset + n > self.size:
            raise Damaged(f"a record needs {n} bytes at byte {offset}, the file has {self.size - offset}")
        self.file.seek(offset)
        return self.file.read(n)


def parse_record(opcode: int, body: bytes):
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


def record_at(file: File, offset: int, header: bytes | None = None):
    """The record at ``offset``: ``(opcode, record, end)``; a chunk comes back as its records."""
    header = header if header is not None else file.read_at(offset, 9)
    opcode, length = struct.unpack("<BQ", header)
    if opcode not in _RECORDS:
        raise Damaged(f"no record starts here (opcode {opcode:#04x})")
    body = file.read_at(offset + 9, length)
    record = parse_record(opcode, body)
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
            data = lz4().decompress(chunk.data)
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
            records.append(parse_record(opcode, data[offset + 9 : offset + 9 + length]))
        offset += 9 + length
    return records


def lz4():
    try:
        import lz4.frame  # flockrl writes zstd; lz4 only for files other writers made
    except ImportError:
        raise Damaged("an lz4 chunk, and the lz4 package is not installed (pip install lz4)") from None
    return lz4.frame


def verified_at(file: File, offset: int, block: bytes, at: int):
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
        return record_at(file, offset, head[:9])
    except (Damaged, struct.error):
        return None


def resync(file: File, start: int):
    """The first chunk or attachment at or after ``start`` whose CRC checks: ``(offset, (opcode, record, end))``."""
    for base in range(start, file.size, WINDOW):
        block = file.read_at(base, min(WINDOW + _HEAD, file.size - base))
        for match in _SYNC.finditer(block, 0, WINDOW):
            found = verified_at(file, base + match.start(), block, match.start())
            if found is not None:
                return base + match.start(), found
    return None, None
