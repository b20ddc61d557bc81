"""Read a bag directory (or one .mcap file) back, keeping every message that is readable.

``BagReader`` opens a rosbag2 bag through its ``metadata.yaml`` (without one it warns and reads
the ``*.mcap`` files present) or one ``.mcap`` file, and yields ``BagMessage(topic, type_name,
data, log_time_ns)`` in log-time order, ``data`` being the stored CDR bytes. Every file is
walked record by record and every chunk CRC-checked at open; problems become ``StoreWarning``
records in ``reader.problems`` and the readable rest is kept. ``StoreError`` only when nothing
is readable. What is recovered from what damage: docs/store.md.
"""

from __future__ import annotations

import heapq
import mmap
import os
import re
import struct
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, NamedTuple

import yaml

from .errors import StoreClosedError, StoreError, StoreWarning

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
ROS_SCHEMA_ENCODINGS = ('ros2msg', 'ros2idl')
_FOOTER_SIZE = 9 + 8 + 8 + 4
_U16 = struct.Struct('<H')
_U32 = struct.Struct('<I')
_U64 = struct.Struct('<Q')
_MESSAGE_HEAD = struct.Struct('<HIQQ')
_CHUNK_HEAD = struct.Struct('<QQQI')
_SPLIT_INDEX = re.compile(r'_(\d+)\.mcap$')


class BagMessage(NamedTuple):
    """One stored message: topic, ``pkg/msg/Type``, CDR bytes, log time (ns)."""

    topic: str
    type_name: str
    data: bytes
    log_time_ns: int


class CorruptRecordError(ValueError):
    """A record or chunk of an MCAP file cannot be decoded; the text says why."""


_Corrupt = CorruptRecordError


@dataclass
class _Schema:
    id: int
    name: str
    encoding: str
    data: bytes = b''


@dataclass
class _Channel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


@dataclass
class _Unit:
    """A chunk, or a run of top-level records, of one file."""

    kind: str  # 'chunk' or 'plain'
    offset: int
    length: int
    order: int = 0
    messages: int = 0
    start_ns: int = 0
    end_ns: int = 0
    ordered: bool = True
    bad: str = ''
    counts: dict[int, int] = field(default_factory=dict)


@dataclass
class TopicSummary:
    """A topic as the reader found it: type, kept message count, offered QoS YAML."""

    name: str
    type_name: str
    message_count: int
    offered_qos_profiles: str


@dataclass
class FileReport:
    """What the reader made of one file of the bag."""

    path: str
    opened: bool = False
    complete: bool = False
    listed: bool = True
    profile: str = ''
    chunks: int = 0
    bad_chunks: int = 0
    messages_kept: int = 0
    problems: list[StoreWarning] = field(default_factory=list)


def _string(buf: Any, pos: int) -> tuple[str, int]:
    (size,) = _U32.unpack_from(buf, pos)
    pos += 4
    if pos + size > len(buf):
        raise _Corrupt('string runs past its record')
    return bytes(buf[pos:pos + size]).decode('utf-8'), pos + size


def _parse_schema(body: bytes) -> _Schema:
    try:
        (schema_id,) = _U16.unpack_from(body, 0)
        name, pos = _string(body, 2)
        encoding, pos = _string(body, pos)
        (size,) = _U32.unpack_from(body, pos)
        return _Schema(schema_id, name, encoding, bytes(body[pos + 4:pos + 4 + size]))
    except (struct.error, UnicodeDecodeError) as err:
        raise _Corrupt(f'bad schema record ({err})') from None


def _parse_channel(body: bytes) -> _Channel:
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
        return _Channel(channel_id, schema_id, topic, encoding, metadata)
    except (struct.error, UnicodeDecodeError) as err:
        raise _Corrupt(f'bad channel record ({err})') from None


class _McapFile:
    """One .mcap file: located units, schemas, channels, and what was wrong with it."""

    def __init__(self, path: Path, listed: bool = True) -> None:
        self.path = path
        self.report = FileReport(path=str(path), listed=listed)
        self.schemas: dict[int, _Schema] = {}
        self.channels: dict[int, _Channel] = {}
        self.units: list[_Unit] = []
        self.usable: dict[int, tuple[str, str]] = {}  # channel id -> (topic, type)
        self._problems: list[str] = []
        self._file: Any = None
        self.buf: Any = b''
        self._probe()

    # -- opening ---------------------------------------------------------------------------

    def _probe(self) -> None:
        try:
            self._file = open(self.path, 'rb')
            size = os.fstat(self._file.fileno()).st_size
            self.buf = (mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
                        if size else b'')
        except OSError as err:
            self._fail(f'cannot read: {err}')
            return
        if len(self.buf) < len(MAGIC) or self.buf[:len(MAGIC)] != MAGIC:
            what = 'empty file' if not len(self.buf) else 'no MCAP magic at the start'
            self._fail(f'not an MCAP file ({what})')
            return
        head = self._record_at(len(MAGIC))
        if head is None or head[0] != OP_HEADER:
            self._fail('not an MCAP file (no complete header record after the magic)')
            return
        try:
            profile, _ = _string(self.buf[head[1]:head[2]], 0)
        except (struct.error, UnicodeDecodeError, _Corrupt):
            self._fail('not an MCAP file (unreadable header record)')
            return
        self.report.opened = True
        self.report.profile = profile
        if profile != 'ros2':
            self._problems.append(f"profile is {profile!r}, not 'ros2'")
        self._scan(head[2])
        self._validate_units()
        self._check_channels()
        self.report.chunks = sum(1 for u in self.units if u.kind == 'chunk')
        self.report.bad_chunks = sum(1 for u in self.units if u.kind == 'chunk' and u.bad)
        self.report.messages_kept = sum(
            n for u in self.units if not u.bad for c, n in u.counts.items() if c in self.usable)
        for problem in self._problems:
            self.report.problems.append(
                StoreWarning(str(self.path), problem, self.report.messages_kept))

    def _fail(self, problem: str) -> None:
        self.report.problems.append(StoreWarning(str(self.path), problem, 0))
        self.close()

    def _record_at(self, pos: int) -> tuple[int, int, int] | None:
        """(opcode, body start, body end) of the record at pos, or None if it is cut off."""
        if pos + 9 > len(self.buf):
            return None
        opcode = self.buf[pos]
        (length,) = _U64.unpack_from(self.buf, pos + 1)
        if pos + 9 + length > len(self.buf):
            return None
        return opcode, pos + 9, pos + 9 + length

    def _scan(self, pos: int) -> None:
        """Walk the data section record by record; find chunks and top-level records."""
        buf = self.buf
        size = len(buf)
        plain_start = -1
        plain_useful = False
        outcome = ''
        while True:
            if pos + 9 > size:
                outcome = 'truncated'
                break
            opcode = buf[pos]
            (length,) = _U64.unpack_from(buf, pos + 1)
            end = pos + 9 + length
            if opcode == 0 or (OP_DATA_END < opcode < 0x80):
                outcome = f'damaged record framing at byte {pos} (opcode {opcode:#x})'
                break
            if end > size:
                outcome = 'truncated'
                break
            if opcode == OP_CHUNK:
                if plain_useful:
                    self.units.append(_Unit('plain', plain_start, pos - plain_start))
                plain_start, plain_useful = -1, False
                self.units.append(_Unit('chunk', pos, end - pos))
            elif opcode in (OP_DATA_END, OP_FOOTER):
                if plain_useful:
                    self.units.append(_Unit('plain', plain_start, pos - plain_start))
                plain_start, plain_useful = -1, False
                outcome = 'complete'
                break
            else:
                if plain_start < 0:
                    plain_start = pos
                if opcode in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
                    plain_useful = True
            pos = end
        if outcome != 'complete' and plain_useful:
            self.units.append(_Unit('plain', plain_start, pos - plain_start))
        complete_chunks = sum(1 for u in self.units if u.kind == 'chunk')
        footer_ok = self._read_summary(after=pos if outcome != 'complete' else -1)
        self.report.complete = outcome == 'complete' and footer_ok
        if outcome == 'truncated':
            extra = sum(1 for u in self.units if u.kind == 'chunk') - complete_chunks
            if extra:
                self._problems.append(
                    f'a record is cut off at byte {pos} of {size}; read {complete_chunks} '
                    f'chunks up to it and {extra} more found through the summary index')
            elif pos >= size:
                self._problems.append(
                    f'truncated: the file ends at byte {size} after {complete_chunks} complete '
                    'chunks, with no summary or footer (its writer did not finish it)')
            else:
                self._problems.append(
                    f'truncated: the record at byte {pos} is cut off by the end of the file '
                    f'({size} bytes, no footer); kept the {complete_chunks} complete chunks '
                    'before it')
        elif outcome != 'complete':
            extra = sum(1 for u in self.units if u.kind == 'chunk') - complete_chunks
            how = (f'{extra} later chunks found through the summary index' if extra
                   else 'no summary index to find later chunks')
            self._problems.append(f'{outcome}: kept the {complete_chunks} chunks before it, '
                                  f'{how}')
        elif not footer_ok:
            self._problems.append('no valid summary/footer after the data section (file cut '
                                  'off while closing); all messages kept')

    def _read_summary(self, after: int) -> bool:
        """Read the footer and summary; add summary schemas/channels and chunks past ``after``."""
        buf = self.buf
        size = len(buf)
        if size < len(MAGIC) * 2 + _FOOTER_SIZE or buf[size - len(MAGIC):] != MAGIC:
            return False
        pos = size - len(MAGIC) - _FOOTER_SIZE
        record = self._record_at(pos)
        if record is None or record[0] != OP_FOOTER or record[2] != size - len(MAGIC):
            return False
        (summary_start,) = _U64.unpack_from(buf, record[1])
        if summary_start == 0:
            return True
        if not len(MAGIC) < summary_start <= pos:
            return False
        known = {u.offset for u in self.units}
        cursor = summary_start
        try:
            while cursor < pos:
                rec = self._record_at(cursor)
                if rec is None or rec[2] > pos:
                    return False
                opcode, body, end = rec
                if opcode == OP_SCHEMA:
                    schema = _parse_schema(bytes(buf[body:end]))
                    self.schemas.setdefault(schema.id, schema)
                elif opcode == OP_CHANNEL:
                    channel = _parse_channel(bytes(buf[body:end]))
                    self.channels.setdefault(channel.id, channel)
                elif opcode == OP_CHUNK_INDEX and after >= 0:
                    chunk_start, chunk_length = struct.unpack_from('<QQ', buf, body + 16)
                    if (chunk_start >= after and chunk_start not in known
                            and chunk_start + chunk_length <= size):
                        self.units.append(_Unit('chunk', chunk_start, chunk_length))
                cursor = end
        except (_Corrupt, struct.error):
            return False
        return True

    # -- decoding --------------------------------------------------------------------------

    def _unit_records(self, unit: _Unit) -> Any:
        """Return the record bytes of a unit (decompressed and CRC-checked for a chunk)."""
        return read_unit(self.buf, unit.kind, unit.offset, unit.length)

    def _iter_records(self, data: Any) -> Iterator[tuple[int, int, int]]:
        """(opcode, body start, body end) of each record in a unit's bytes."""
        return iter_records(data)

    def _validate_units(self) -> None:
        """Decode every unit once: learn schemas/channels, count messages, mark bad chunks."""
        self.units.sort(key=lambda u: u.offset)
        for order, unit in enumerate(self.units):
            unit.order = order
            try:
                data = self._unit_records(unit)
                counts: dict[int, int] = {}
                first = True
                last = 0
                schemas: list[_Schema] = []
                channels: list[_Channel] = []
                for opcode, body, end in self._iter_records(data):
                    if opcode == OP_MESSAGE:
                        if end - body < _MESSAGE_HEAD.size:
                            raise _Corrupt('a message record is too short')
                        channel_id, _, log_time, _ = _MESSAGE_HEAD.unpack_from(data, body)
                        counts[channel_id] = counts.get(channel_id, 0) + 1
                        if first:
                            unit.start_ns = unit.end_ns = log_time
                            first = False
                        else:
                            if log_time < last:
                                unit.ordered = False
                            unit.start_ns = min(unit.start_ns, log_time)
                            unit.end_ns = max(unit.end_ns, log_time)
                        last = log_time
                    elif opcode == OP_SCHEMA:
                        schemas.append(_parse_schema(bytes(data[body:end])))
                    elif opcode == OP_CHANNEL:
                        channels.append(_parse_channel(bytes(data[body:end])))
            except _Corrupt as err:
                unit.bad = str(err)
                where = 'chunk' if unit.kind == 'chunk' else 'records'
                self._problems.append(f'corrupt {where} at byte {unit.offset} ({unit.bad}); '
                                      'its messages are skipped')
                continue
            for schema in schemas:
                self.schemas.setdefault(schema.id, schema)
            for channel in channels:
                self.channels.setdefault(channel.id, channel)
            unit.counts = counts
            unit.messages = sum(counts.values())

    def _check_channels(self) -> None:
        """Decide which channels hold ROS 2 CDR data; say why the others are skipped."""
        totals: dict[int, int] = {}
        for unit in self.units:
            if not unit.bad:
                for channel_id, count in unit.counts.items():
                    totals[channel_id] = totals.get(channel_id, 0) + count
        for channel_id, count in sorted(totals.items()):
            channel = self.channels.get(channel_id)
            if channel is None:
                self._problems.append(f'{count} messages on channel id {channel_id}, which has '
                                      'no channel record (lost with a corrupt chunk?); skipped')
                continue
            schema = self.schemas.get(channel.schema_id)
            if schema is None:
                self._problems.append(
                    f'topic {channel.topic!r} has no schema (id {channel.schema_id}); '
                    f'its {count} messages are skipped')
            elif schema.encoding not in ROS_SCHEMA_ENCODINGS:
                self._problems.append(
                    f'topic {channel.topic!r}: unknown schema encoding {schema.encoding!r} '
                    f"(not 'ros2msg'); its {count} messages are skipped")
            elif channel.message_encoding != 'cdr':
                self._problems.append(
                    f'topic {channel.topic!r}: message encoding {channel.message_encoding!r} '
                    f"is not 'cdr'; its {count} messages are skipped")
            else:
                self.usable[channel_id] = (channel.topic, schema.name)

    # -- reading ---------------------------------------------------------------------------

    def _unit_messages(self, unit: _Unit, topics: frozenset[str] | None,
                       ) -> list[tuple[int, int, int, BagMessage]]:
        """Messages of one good unit as (log time, unit order, index, message)."""
        out: list[tuple[int, int, int, BagMessage]] = []
        try:
            data = self._unit_records(unit)
            usable = self.usable
            for index, (opcode, body, end) in enumerate(self._iter_records(data)):
                if opcode != OP_MESSAGE:
                    continue
                channel_id, _, log_time, _ = _MESSAGE_HEAD.unpack_from(data, body)
                found = usable.get(channel_id)
                if found is None or (topics is not None and found[0] not in topics):
                    continue
                out.append((log_time, unit.order, index,
                            BagMessage(found[0], found[1],
                                       bytes(data[body + _MESSAGE_HEAD.size:end]), log_time)))
        except _Corrupt:  # changed on disk since it was validated
            return []
        return out

    def messages(self, topics: frozenset[str] | None = None) -> Iterator[BagMessage]:
        """Yield this file's kept messages in log-time order (file order among equal times)."""
        units = [u for u in self.units if not u.bad and any(c in self.usable for c in u.counts)]
        if self.buf is None or not units:
            return
        in_order = all(u.ordered for u in units) and all(
            a.end_ns <= b.start_ns for a, b in zip(units, units[1:]))
        if in_order:
            for unit in units:
                for item in self._unit_messages(unit, topics):
                    yield item[3]
            return
        pending = sorted(units, key=lambda u: (u.start_ns, u.order))
        heap: list[tuple[int, int, int, BagMessage]] = []
        next_unit = 0
        while heap or next_unit < len(pending):
            while next_unit < len(pending) and (not heap
                                                or pending[next_unit].start_ns <= heap[0][0]):
                for item in self._unit_messages(pending[next_unit], topics):
                    heapq.heappush(heap, item)
                next_unit += 1
            if heap:
                yield heapq.heappop(heap)[3]

    def close(self) -> None:
        if isinstance(self.buf, mmap.mmap):
            self.buf.close()
        self.buf = None
        if self._file is not None:
            self._file.close()
            self._file = None


def _split_key(path: Path) -> tuple[int, str]:
    match = _SPLIT_INDEX.search(path.name)
    return (int(match.group(1)) if match else -1, path.name)


class BagReader:
    """Read a rosbag2 bag directory or a single .mcap file, keeping whatever is readable.

    Iterating yields ``BagMessage(topic, type_name, data, log_time_ns)`` in log-time order
    across all files. ``problems`` lists a ``StoreWarning`` per problem found (each also
    issued with ``warnings.warn`` unless ``warn=False``); ``files`` reports per file.
    ``include_unlisted=False`` reads only the files metadata.yaml lists: the closed files of
    a bag that is still being written, without the open one.
    """

    def __init__(self, path: str | os.PathLike[str], *, warn: bool = True,
                 include_unlisted: bool = True) -> None:
        """Open the bag and check every file; raise StoreError only if nothing is readable."""
        self.path = Path(path)
        self.metadata: dict[str, Any] | None = None
        self.problems: list[StoreWarning] = []
        self._files: list[_McapFile] = []
        self._closed = False
        self._warn = warn
        self._include_unlisted = include_unlisted
        if self.path.is_dir():
            self._open_directory()
        elif self.path.is_file():
            self._files.append(_McapFile(self.path))
            self._collect(self._files[0])
        else:
            raise StoreError(str(self.path), 'no such bag directory or .mcap file')
        if self.problems and not any(f.report.opened for f in self._files):
            self.close()
            details = '; '.join(f'{Path(w.file).name}: {w.problem}' for w in self.problems)
            raise StoreError(str(self.path), f'nothing readable ({details})')
        if self._warn:
            for problem in self.problems:
                warnings.warn(problem, stacklevel=2)

    def _note(self, file: Path, problem: str, kept: int | None) -> None:
        self.problems.append(StoreWarning(str(file), problem, kept))

    def _collect(self, mcap_file: _McapFile) -> None:
        self.problems.extend(mcap_file.report.problems)

    def _open_directory(self) -> None:
        meta_path = self.path / 'metadata.yaml'
        present = sorted(self.path.glob('*.mcap'), key=_split_key)
        listed: list[Path] | None = None
        unreadable = False
        if meta_path.exists():
            try:
                loaded = yaml.safe_load(meta_path.read_text(encoding='utf-8'))
                info = loaded['rosbag2_bagfile_information']
                listed = [self.path / str(name) for name in info['relative_file_paths']]
                self.metadata = info
            except (OSError, ValueError, yaml.YAMLError, KeyError, TypeError) as err:
                # ValueError: bytes that are not UTF-8 (a garbage file) are no metadata either
                unreadable = True
                self._note(meta_path, f'unreadable metadata.yaml ({type(err).__name__}: '
                           f'{err}); reading the .mcap files present in split order', None)
        if listed is None:
            if not present:
                raise StoreError(str(self.path), 'not a bag: no metadata.yaml and no .mcap '
                                 'files')
            for file in present:
                self._files.append(_McapFile(file, listed=False))
            for mcap_file in self._files:
                self._collect(mcap_file)
            if not unreadable:
                self._note(meta_path, f'missing: reading the {len(present)} .mcap files '
                           'present in split order', self.message_count)
            return
        seen = {p.resolve() for p in listed}
        for file in listed:
            if file.is_file():
                self._files.append(_McapFile(file))
            else:
                self._note(file, 'listed in metadata.yaml but missing', 0)
        for file in present:
            if file.resolve() not in seen and self._include_unlisted:
                self._files.append(_McapFile(file, listed=False))
        for mcap_file in self._files:
            if not mcap_file.report.listed:
                mcap_file.report.problems.append(StoreWarning(
                    str(mcap_file.path), 'not listed in metadata.yaml (its writer did not '
                    'close it); read anyway', mcap_file.report.messages_kept))
            self._collect(mcap_file)

    # -- results ---------------------------------------------------------------------------

    @property
    def files(self) -> list[FileReport]:
        """Report per file: opened, complete, chunks, bad chunks, messages kept, problems."""
        return [f.report for f in self._files]

    @property
    def message_count(self) -> int:
        """Messages the reader delivers (all files, kept ones only)."""
        return sum(f.report.messages_kept for f in self._files)

    @property
    def topics(self) -> dict[str, TopicSummary]:
        """Topics with their type and the number of kept messages."""
        found: dict[str, TopicSummary] = {}
        for mcap_file in self._files:
            for unit in mcap_file.units:
                if unit.bad:
                    continue
                for channel_id, count in unit.counts.items():
                    usable = mcap_file.usable.get(channel_id)
                    if usable is None:
                        continue
                    topic = found.get(usable[0])
                    if topic is None:
                        qos = mcap_file.channels[channel_id].metadata.get(
                            'offered_qos_profiles', '')
                        topic = found[usable[0]] = TopicSummary(usable[0], usable[1], 0, qos)
                    topic.message_count += count
        return found

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """Yield the kept messages in log-time order across files, optionally of some topics."""
        if self._closed:
            raise StoreClosedError(str(self.path), 'the reader is closed')
        wanted = None if topics is None else frozenset(topics)
        streams = [f.messages(wanted) for f in self._files if f.report.opened]
        if len(streams) == 1:
            yield from streams[0]
        else:
            yield from heapq.merge(*streams, key=lambda m: m.log_time_ns)

    def __iter__(self) -> Iterator[BagMessage]:
        """Iterate over all kept messages in log-time order."""
        return self.messages()

    def close(self) -> None:
        """Release the files."""
        for mcap_file in self._files:
            mcap_file.close()
        self._closed = True

    def __enter__(self) -> BagReader:
        """Use as a context manager."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Close the reader."""
        self.close()


# -- chunk-level access ------------------------------------------------------------------------
# Used by ``transitions.TransitionIndex``, which indexes a bag incrementally (also the file still
# being written) and reads single chunks back by offset, so it needs the file's units and their
# offsets rather than a stream of messages.

MESSAGE_HEADER = _MESSAGE_HEAD  # channel id u16, sequence u32, log time u64, publish time u64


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

    schemas: dict[int, _Schema]
    channels: dict[int, _Channel]
    chunks: list[UnitRef]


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


def parse_schema(body: bytes) -> _Schema:
    """Parse a schema record's body: (id, name, encoding). Raises ``CorruptRecordError``."""
    return _parse_schema(body)


def parse_channel(body: bytes) -> _Channel:
    """Parse a channel record's body (id, schema id, topic, encoding, metadata)."""
    return _parse_channel(body)


def read_summary(buf: Any) -> FileSummary | None:
    """Return the summary section of a complete file; None without a valid footer/summary."""
    size = len(buf)
    if size < len(MAGIC) * 2 + _FOOTER_SIZE or bytes(buf[size - len(MAGIC):]) != MAGIC:
        return None
    pos = size - len(MAGIC) - _FOOTER_SIZE
    if buf[pos] != OP_FOOTER or _U64.unpack_from(buf, pos + 1)[0] != _FOOTER_SIZE - 9:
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
                schema = _parse_schema(bytes(buf[body:end]))
                found.schemas.setdefault(schema.id, schema)
            elif opcode == OP_CHANNEL:
                channel = _parse_channel(bytes(buf[body:end]))
                found.channels.setdefault(channel.id, channel)
            elif opcode == OP_CHUNK_INDEX:
                chunk_start, chunk_length = struct.unpack_from('<QQ', buf, body + 16)
                if chunk_start + chunk_length <= size:
                    found.chunks.append(UnitRef('chunk', chunk_start, chunk_length))
            cursor = end
    except (CorruptRecordError, struct.error):
        return None
    return found
