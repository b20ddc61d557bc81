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
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Iterator, NamedTuple

import yaml

from .errors import StoreClosedError, StoreError, StoreWarning
from .mcap_format import (
    BAG_INFO_KEY,
    MESSAGE_ENCODING,
    MESSAGE_HEADER,
    METADATA_FILE,
    OP_CHANNEL,
    OP_MESSAGE,
    OP_SCHEMA,
    PROFILE,
    QOS_KEY,
    ROS_SCHEMA_ENCODINGS,
    Channel,
    CorruptRecordError,
    Schema,
    header_end,
    iter_records,
    parse_channel,
    parse_schema,
    read_header,
    read_summary,
    read_unit,
    split_key,
    walk_units,
)


class BagMessage(NamedTuple):
    """One stored message: topic, ``pkg/msg/Type``, CDR bytes, log time (ns)."""

    topic: str
    type_name: str
    data: bytes
    log_time_ns: int


@dataclass
class FileUnit:
    """A chunk, or a run of top-level records, of one file, with what its messages hold."""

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


class McapFile:
    """One .mcap file: located units, schemas, channels, and what was wrong with it."""

    def __init__(self, path: Path, listed: bool = True) -> None:
        """Open, walk and check the file; what is wrong goes to ``report.problems``."""
        self.path = path
        self.report = FileReport(path=str(path), listed=listed)
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.units: list[FileUnit] = []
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
        if not len(self.buf):
            self._fail('not an MCAP file (empty file)')
            return
        try:
            profile = read_header(self.buf)
        except CorruptRecordError as err:
            self._fail(str(err))
            return
        if profile is None:
            self._fail('not an MCAP file (no complete header record after the magic)')
            return
        self.report.opened = True
        self.report.profile = profile
        if profile != PROFILE:
            self._problems.append(f"profile is {profile!r}, not {PROFILE!r}")
        self._scan(header_end(self.buf))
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

    def _scan(self, pos: int) -> None:
        """Locate the data section's units (and, past damage, chunks the summary indexes)."""
        walk = walk_units(self.buf, pos)
        self.units.extend(FileUnit(u.kind, u.offset, u.length) for u in walk.units)
        complete_chunks = sum(1 for u in walk.units if u.kind == 'chunk')
        summary = read_summary(self.buf)
        if summary is not None:
            for schema in summary.schemas.values():
                self.schemas.setdefault(schema.id, schema)
            for channel in summary.channels.values():
                self.channels.setdefault(channel.id, channel)
            if walk.outcome != 'end':
                known = {u.offset for u in self.units}
                self.units.extend(FileUnit('chunk', c.offset, c.length) for c in summary.chunks
                                  if c.offset >= walk.stop and c.offset not in known)
        self.report.complete = walk.outcome == 'end' and summary is not None
        size, pos = len(self.buf), walk.stop
        extra = sum(1 for u in self.units if u.kind == 'chunk') - complete_chunks
        if walk.outcome == 'more':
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
        elif walk.outcome != 'end':
            how = (f'{extra} later chunks found through the summary index' if extra
                   else 'no summary index to find later chunks')
            self._problems.append(f'{walk.outcome}: kept the {complete_chunks} chunks before '
                                  f'it, {how}')
        elif summary is None:
            self._problems.append('no valid summary/footer after the data section (file cut '
                                  'off while closing); all messages kept')

    # -- decoding --------------------------------------------------------------------------

    def _validate_units(self) -> None:
        """Decode every unit once: learn schemas/channels, count messages, mark bad chunks."""
        self.units.sort(key=lambda u: u.offset)
        for order, unit in enumerate(self.units):
            unit.order = order
            try:
                data = read_unit(self.buf, unit.kind, unit.offset, unit.length)
                counts: dict[int, int] = {}
                first = True
                last = 0
                schemas: list[Schema] = []
                channels: list[Channel] = []
                for opcode, body, end in iter_records(data):
                    if opcode == OP_MESSAGE:
                        if end - body < MESSAGE_HEADER.size:
                            raise CorruptRecordError('a message record is too short')
                        channel_id, _, log_time, _ = MESSAGE_HEADER.unpack_from(data, body)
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
                        schemas.append(parse_schema(bytes(data[body:end])))
                    elif opcode == OP_CHANNEL:
                        channels.append(parse_channel(bytes(data[body:end])))
            except CorruptRecordError as err:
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
            elif channel.message_encoding != MESSAGE_ENCODING:
                self._problems.append(
                    f'topic {channel.topic!r}: message encoding {channel.message_encoding!r} '
                    f"is not 'cdr'; its {count} messages are skipped")
            else:
                self.usable[channel_id] = (channel.topic, schema.name)

    # -- reading ---------------------------------------------------------------------------

    def _unit_messages(self, unit: FileUnit, topics: frozenset[str] | None,
                       ) -> list[tuple[int, int, int, BagMessage]]:
        """Messages of one good unit as (log time, unit order, index, message)."""
        out: list[tuple[int, int, int, BagMessage]] = []
        try:
            data = read_unit(self.buf, unit.kind, unit.offset, unit.length)
            usable = self.usable
            for index, (opcode, body, end) in enumerate(iter_records(data)):
                if opcode != OP_MESSAGE:
                    continue
                channel_id, _, log_time, _ = MESSAGE_HEADER.unpack_from(data, body)
                found = usable.get(channel_id)
                if found is None or (topics is not None and found[0] not in topics):
                    continue
                out.append((log_time, unit.order, index,
                            BagMessage(found[0], found[1],
                                       bytes(data[body + MESSAGE_HEADER.size:end]), log_time)))
        except CorruptRecordError:  # changed on disk since it was validated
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
        """Release the file."""
        if isinstance(self.buf, mmap.mmap):
            self.buf.close()
        self.buf = None
        if self._file is not None:
            self._file.close()
            self._file = None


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
        self._files: list[McapFile] = []
        self._closed = False
        self._warn = warn
        self._include_unlisted = include_unlisted
        if self.path.is_dir():
            self._open_directory()
        elif self.path.is_file():
            self._files.append(McapFile(self.path))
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

    def _collect(self, mcap_file: McapFile) -> None:
        self.problems.extend(mcap_file.report.problems)

    def _open_directory(self) -> None:
        meta_path = self.path / METADATA_FILE
        present = sorted(self.path.glob('*.mcap'), key=split_key)
        listed: list[Path] | None = None
        unreadable = False
        if meta_path.exists():
            try:
                loaded = yaml.safe_load(meta_path.read_text(encoding='utf-8'))
                info = loaded[BAG_INFO_KEY]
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
                self._files.append(McapFile(file, listed=False))
            for mcap_file in self._files:
                self._collect(mcap_file)
            if not unreadable:
                self._note(meta_path, f'missing: reading the {len(present)} .mcap files '
                           'present in split order', self.message_count)
            return
        seen = {p.resolve() for p in listed}
        for file in listed:
            if file.is_file():
                self._files.append(McapFile(file))
            else:
                self._note(file, 'listed in metadata.yaml but missing', 0)
        for file in present:
            if file.resolve() not in seen and self._include_unlisted:
                self._files.append(McapFile(file, listed=False))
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
                        qos = mcap_file.channels[channel_id].metadata.get(QOS_KEY, '')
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
