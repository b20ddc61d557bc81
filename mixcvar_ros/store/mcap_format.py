"""The bytes of a bag on disk as the store reads them: MCAP records, units, summary, names.

An MCAP file is the magic, a header record, the data section (schema, channel and message
records, or chunks of them) and, once closed, a summary section and a footer. A *unit* is a
chunk record or a run of top-level records; the reader and the transition index walk the
data section unit by unit (``walk_units``), decode a unit's records (``read_unit``,
``iter_records``) and use the summary (``read_summary``) to find what damage hides. Also
here: the split file names of a bag and the names of metadata.yaml and the channel keys.
"""

from __future__ import annotations

import re
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator, NamedTuple

try:
    import zstandard
except ImportError:  # pragma: no cover - installed with mcap's extras here
    zstandard = None  # type: ignore[assignment]
try:
    import lz4.frame as lz4_frame
except ImportError:  # pragma: no cover
    lz4_frame = None  # type: ignore[assignment]

MAGIC = b'\x89MCAP0\r\n'
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL = 0x01, 0x02, 0x03, 0x04
OP_MESSAGE, OP_CHUNK = 0x05, 0x06
OP_CHUNK_INDEX, OP_DATA_END = 0x08, 0x0F
# The header profile, schema and message encodings of a ROS 2 bag.
PROFILE, SCHEMA_ENCODING, MESSAGE_ENCODING = 'ros2', 'ros2msg', 'cdr'
ROS_SCHEMA_ENCODINGS = ('ros2msg', 'ros2idl')
# Channel metadata keys rosbag2 writes and reads.
QOS_KEY, TYPE_HASH_KEY = 'offered_qos_profiles', 'topic_type_hash'
# A bag directory: metadata.yaml (its top-level key) and <bag>_<index>.mcap split files.
METADATA_FILE, BAG_INFO_KEY = 'metadata.yaml', 'rosbag2_bagfile_information'
_SPLIT_INDEX = re.compile(r'_(\d+)\.mcap$')
FOOTER_SIZE = 9 + 8 + 8 + 4
MESSAGE_HEADER = struct.Struct('<HIQQ')  # channel id u16, sequence u32, log, publish time u64
_U16 = struct.Struct('<H')
_U32 = struct.Struct('<I')
_U64 = struct.Struct('<Q')
_CHUNK_HEAD = struct.Struct('<QQQI')


class CorruptRecordError(ValueError):
    """A record or chunk of an MCAP file cannot be decoded; the text says why."""


@dataclass
class Schema:
    """A schema record: id, type name, encoding, the definition."""

    id: int
    name: str
    encoding: str
    data: bytes = b''


@dataclass
class Channel:
    """A channel record: id, schema id, topic, message encoding, metadata."""

    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


class UnitRef(NamedTuple):
    """A readable unit of an .mcap file: a chunk record, or a run of top-level records."""

    kind: str    # 'chunk' or 'plain'
    offset: int  # byte offset of its first record in the file
    length: int  # its bytes in the file, records included


class FileWalk(NamedTuple):
    """What walking an .mcap data section from some offset found (see ``walk_units``)."""

    units: list[UnitRef]
    stop: int      # where the walk stopped: the offset to resume from
    outcome: str   # 'end', 'more', or what is damaged (see walk_units)


class FileSummary(NamedTuple):
    """Schemas, channels and chunk locations from the summary section of a complete file."""

    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    chunks: list[UnitRef]


def split_key(path: Path) -> tuple[int, str]:
    """Return the sort key of a split file name (<bag>_<index>.mcap; others first)."""
    match = _SPLIT_INDEX.search(path.name)
    return (int(match.group(1)) if match else -1, path.name)


def _string(buf: Any, pos: int) -> tuple[str, int]:
    (size,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + size > len(buf):
        raise CorruptRecordError('string runs past its record')
    return bytes(buf[pos:pos + size]).decode('utf-8'), pos + size


def parse_schema(body: bytes) -> Schema:
    """Parse a schema record's body: (id, name, encoding). Raises ``CorruptRecordError``."""
    try:
        (schema_id,) = _U16.unpack_from(body, 0)
        name, pos = _string(body, 2)
        encoding, pos = _string(body, pos)
        (size,) = _U32.unpack_from(body, pos)
        return Schema(schema_id, name, encoding, bytes(body[pos + 4:pos + 4 + size]))
    except (struct.error, UnicodeDecodeError) as err:
        raise CorruptRecordError(f'bad schema record ({err})') from None


def parse_channel(body: bytes) -> Channel:
    """Parse a channel record's body (id, schema id, topic, encoding, metadata)."""
    try:
        channel_id, schema_id = struct.unpack_from('<HH', body, 0)
        topic, pos = _string(body, 4)
        encoding, pos = _string(body, pos)
        (size,) = _U32.unpack_from(body, pos)
        pos += 4
        end = pos + size
        metadata: dict[str, str] = {}
        while pos < end:
            key, pos = _string(body, pos)
            value, pos = _string(body, pos)
            metadata[key] = value
        return Channel(channel_id, schema_id, topic, encoding, metadata)
    except (struct.error, UnicodeDecodeError) as err:
        raise CorruptRecordError(f'bad channel record ({err})') from None


def read_header(buf: Any) -> str | None:
    """Return the profile of the MCAP header at the start of buf; None while it is incomplete.

    Raises ``CorruptRecordError`` if buf does not start like an MCAP file.
    """
    size = len(buf)
    if size < len(MAGIC):
        if bytes(buf[:size]) != MAGIC[:size]:
            raise CorruptRecordError('not an MCAP file (no MCAP magic at the start)')
        return None
    if bytes(buf[:len(MAGIC)]) != MAGIC:
        raise CorruptRecordError('not an MCAP file (no MCAP magic at the start)')
    pos = len(MAGIC)
    if pos + 9 > size:
        return None
    opcode = buf[pos]
    (length,) = _U64.unpack_from(buf, pos + 1)
    if opcode != OP_HEADER:
        raise CorruptRecordError('not an MCAP file (no header record after the magic)')
    if pos + 9 + length > size:
        return None
    try:
        profile, _ = _string(bytes(buf[pos + 9:pos + 9 + length]), 0)
    except (struct.error, UnicodeDecodeError) as err:
        raise CorruptRecordError(f'not an MCAP file (unreadable header record: {err})') from None
    return profile


def header_end(buf: Any) -> int:
    """Return the offset just past the magic and header record (call after read_header)."""
    (length,) = _U64.unpack_from(buf, len(MAGIC) + 1)
    return len(MAGIC) + 9 + length


def walk_units(buf: Any, start: int) -> FileWalk:
    """Walk the top-level records of an .mcap buffer from ``start`` and locate its units.

    Each complete chunk record is a 'chunk' unit; a run of top-level schema, channel or message
    records between chunks is a 'plain' unit. Nothing is decompressed. ``outcome`` is 'end'
    when the data section ended (data end or footer record), 'more' when the buffer ends at
    ``stop`` or a record there is cut off by its end (a file still being written, or a
    truncated one: walk again from ``stop`` once it has grown), or a description of damaged
    record framing at ``stop``.
    """
    size = len(buf)
    units: list[UnitRef] = []
    plain_start = -1
    pos = start
    outcome = 'more'
    while True:
        if pos + 9 > size:
            break
        opcode = buf[pos]
        (length,) = _U64.unpack_from(buf, pos + 1)
        if opcode == 0 or (OP_DATA_END < opcode < 0x80):
            outcome = f'damaged record framing at byte {pos} (opcode {opcode:#x})'
            break
        end = pos + 9 + length
        if end > size:
            break
        if opcode in (OP_CHUNK, OP_DATA_END, OP_FOOTER):
            if plain_start >= 0:
                units.append(UnitRef('plain', plain_start, pos - plain_start))
                plain_start = -1
            if opcode != OP_CHUNK:
                outcome = 'end'
                break
            units.append(UnitRef('chunk', pos, end - pos))
        elif opcode in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE) and plain_start < 0:
            plain_start = pos
        pos = end
    if plain_start >= 0:
        units.append(UnitRef('plain', plain_start, pos - plain_start))
    return FileWalk(units, pos, outcome)


def read_unit(buf: Any, kind: str, offset: int, length: int) -> Any:
    """Return the records of one unit: a chunk decompressed and CRC-checked, or plain records.

    ``offset`` and ``length`` locate the unit in ``buf``. Raises ``CorruptRecordError``.
    """
    if kind == 'plain':
        return buf[offset:offset + length]
    pos = offset
    if pos + 9 > len(buf) or buf[pos] != OP_CHUNK:
        raise CorruptRecordError('no chunk record at its indexed offset')
    body = pos + 9
    end = offset + length
    try:
        _, _, uncompressed_size, crc = _CHUNK_HEAD.unpack_from(buf, body)
        compression, cursor = _string(buf, body + _CHUNK_HEAD.size)
        (records_size,) = _U64.unpack_from(buf, cursor)
    except (struct.error, UnicodeDecodeError) as err:
        raise CorruptRecordError(f'bad chunk header ({err})') from None
    cursor += 8
    if cursor + records_size > end:
        raise CorruptRecordError('chunk data runs past the chunk record')
    compressed = buf[cursor:cursor + records_size]
    try:
        if compression == '':
            data = compressed
        elif compression == 'zstd' and zstandard is not None:
            data = zstandard.ZstdDecompressor().decompress(
                compressed, max_output_size=uncompressed_size)
        elif compression == 'lz4' and lz4_frame is not None:
            data = lz4_frame.decompress(compressed)
        else:
            raise CorruptRecordError(f'unsupported chunk compression {compression!r}')
    except CorruptRecordError:
        raise
    except Exception as err:  # zstd/lz4 raise their own error types
        raise CorruptRecordError(f'cannot decompress {compression} data ({err})') from None
    if len(data) != uncompressed_size:
        raise CorruptRecordError(
            f'decompressed to {len(data)} bytes, header says {uncompressed_size}')
    if crc and zlib.crc32(data) != crc:
        raise CorruptRecordError('CRC mismatch')
    return data


def iter_records(data: Any) -> Iterator[tuple[int, int, int]]:
    """Yield (opcode, body start, body end) of each record in a unit's bytes.

    Raises ``CorruptRecordError`` when a record runs past the end.
    """
    pos = 0
    size = len(data)
    while pos < size:
        if pos + 9 > size:
            raise CorruptRecordError('a record header is cut off')
        opcode = data[pos]
        (length,) = _U64.unpack_from(data, pos + 1)
        end = pos + 9 + length
        if end > size:
            raise CorruptRecordError(f'a record (opcode {opcode:#x}) runs past the chunk')
        yield opcode, pos + 9, end
        pos = end


def read_summary(buf: Any) -> FileSummary | None:
    """Return the summary section of a complete file; None without a valid footer/summary."""
    size = len(buf)
    if size < len(MAGIC) * 2 + FOOTER_SIZE or bytes(buf[size - len(MAGIC):]) != MAGIC:
        return None
    pos = size - len(MAGIC) - FOOTER_SIZE
    if buf[pos] != OP_FOOTER or _U64.unpack_from(buf, pos + 1)[0] != FOOTER_SIZE - 9:
        return None
    (summary_start,) = _U64.unpack_from(buf, pos + 9)
    found = FileSummary({}, {}, [])
    if summary_start == 0:
        return found
    if not len(MAGIC) < summary_start <= pos:
        return None
    cursor = summary_start
    try:
        while cursor < pos:
            if cursor + 9 > pos:
                return None
            opcode = buf[cursor]
            (length,) = _U64.unpack_from(buf, cursor + 1)
            body, end = cursor + 9, cursor + 9 + length
            if end > pos:
                return None
            if opcode == OP_SCHEMA:
                schema = parse_schema(bytes(buf[body:end]))
                found.schemas.setdefault(schema.id, schema)
            elif opcode == OP_CHANNEL:
                channel = parse_channel(bytes(buf[body:end]))
                found.channels.setdefault(channel.id, channel)
            elif opcode == OP_CHUNK_INDEX:
                chunk_start, chunk_length = struct.unpack_from('<QQ', buf, body + 16)
                if chunk_start + chunk_length <= size:
                    found.chunks.append(UnitRef('chunk', chunk_start, chunk_length))
            cursor = end
    except (CorruptRecordError, struct.error):
        return None
    return found
