"""Index the transitions of a bag across all its files and sample them uniformly from disk.

A transition is one slot's step at a seq whose ``state``, ``action`` and ``reward`` are all
stored: (obs, action, reward, next_obs, terminal = terminated) plus slot, seq, episode and
policy version. ``TransitionIndex`` keeps only where each one is (chunk and byte offset), so
observations stay on disk; ``sample`` reads each needed chunk once; ``refresh`` indexes what was
added since, including a file still being written. Messages are checked with msg_schemas.codec
and what is refused is recorded in ``problems``. Layout and costs: docs/store.md.
"""

from __future__ import annotations

import mmap
import os
import re
import struct
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple

import numpy as np
import yaml

from msg_schemas import codec
from msg_schemas.codec import SchemaError
from msg_schemas.records import make_seq

from .errors import StoreClosedError, StoreError, StoreWarning
from .reader import (
    MESSAGE_HEADER,
    OP_CHANNEL,
    OP_MESSAGE,
    OP_SCHEMA,
    ROS_SCHEMA_ENCODINGS,
    CorruptRecordError,
    UnitRef,
    header_end,
    iter_records,
    parse_channel,
    parse_schema,
    read_header,
    read_summary,
    read_unit,
    walk_units,
)

ROLES = ('state', 'action', 'reward')
STATE, ACTION, REWARD = 0, 1, 2
# The collect requests, read for their epochs: a resumed run's first one supersedes the steps
# the run had made after the checkpoint it continues from (see _Supersede).
COLLECT, COLLECT_TOPIC = 3, 'collect'
TABLE_TYPE = 'std_msgs/msg/Float64MultiArray'
REQUEST_TYPE = 'std_msgs/msg/Int64MultiArray'
# Columns of the per-slot rows (msg_schemas/README.md; the codec checks every label):
#   state:  active, episode, step, version, obs[obs_dim]
#   action: version, actions[act_dim]
#   reward: stepped, terminated, truncated, reward, next_obs[obs_dim], info.* (4)
STATE_EPISODE, STATE_OBS = 1, 4
ACTION_VERSION, ACTION_VALUES = 0, 1
REWARD_TERMINATED, REWARD_REWARD, REWARD_NEXT_OBS = 1, 3, 4
# Steps still missing a part are kept this long (by seq), as the rollout's EpisodeAssembler does.
MAX_PENDING = 1000
_DECODERS: tuple[Callable[[Any], Any], ...] = (
    codec.decode_state, codec.decode_action, codec.decode_reward)
_CHUNK_KINDS = ('chunk', 'plain')
_SPLIT_INDEX = re.compile(r'_(\d+)\.mcap$')
_U32 = struct.Struct('<I')
_DIM = struct.Struct('<II')
_MAX_POSITION = 2 ** 32 - 1
_NOT_INDEXED, _NO_CHANNEL = -1, -2


class TransitionIndexError(StoreError):
    """The transition index cannot be built or used; the message names the bag and why."""


class BagNotFoundError(TransitionIndexError):
    """The bag path does not exist, or is a directory that holds no bag."""


class NoTransitionTopicsError(TransitionIndexError):
    """The bag has no readable state, action and reward topics to build transitions from."""


class EmptyIndexError(TransitionIndexError):
    """``sample`` was called on an index that holds no transitions (yet)."""


class _BadMessage(Exception):
    """Internal: a message that cannot be indexed (the text says why)."""


class _Dim(NamedTuple):
    label: str
    size: int
    stride: int


class _Layout(NamedTuple):
    dim: list[_Dim]
    data_offset: int


class Float64Table(NamedTuple):
    """A Float64MultiArray read straight from CDR: what ``msg_schemas.codec`` decodes."""

    layout: Any
    data: np.ndarray


def parse_float64_multiarray(buf: bytes, start: int, end: int) -> tuple[Float64Table, int]:
    """Parse the CDR of a std_msgs/Float64MultiArray at ``buf[start:end]`` without rclpy.

    Returns the message (``layout.dim``, ``layout.data_offset``, ``data`` as a float64 view of
    ``buf``, no copy) and the offset in ``buf`` where ``data`` starts. Little-endian plain CDR
    (what rclpy serializes and rosbag2 stores) only; anything else raises ``ValueError``.
    """
    try:
        return _parse_cdr(buf, start, end)
    except _BadMessage as err:
        raise ValueError(str(err)) from None


def _parse_cdr(buf: bytes, start: int, end: int, dtype: str = '<f8') -> tuple[Float64Table, int]:
    if end - start < 16:
        raise _BadMessage(f'CDR message of {end - start} bytes is too short')
    if buf[start] != 0 or buf[start + 1] != 1:
        raise _BadMessage(f'CDR encapsulation {bytes(buf[start:start + 2]).hex()} is not '
                          'plain little-endian CDR (0001)')
    base = start + 4
    pos = base

    def u32() -> int:
        nonlocal pos
        if pos + 4 > end:
            raise _BadMessage('CDR message is cut off')
        (value,) = _U32.unpack_from(buf, pos)
        pos += 4
        return value

    count = u32()
    if count > 64:
        raise _BadMessage(f'layout has {count} dims')
    dims = []
    for _ in range(count):
        size = u32()
        if size == 0 or pos + size > end or buf[pos + size - 1] != 0:
            raise _BadMessage('bad string in the layout')
        try:
            label = bytes(buf[pos:pos + size - 1]).decode('utf-8')
        except UnicodeDecodeError:
            raise _BadMessage('layout label is not UTF-8') from None
        pos += size + (-(pos + size - base)) % 4
        if pos + 8 > end:
            raise _BadMessage('CDR message is cut off')
        dim_size, stride = _DIM.unpack_from(buf, pos)
        pos += 8
        dims.append(_Dim(label, dim_size, stride))
    data_offset = u32()
    values = u32()
    if values:
        pos += (-(pos - base)) % 8
    if pos + 8 * values > end:
        raise _BadMessage(f'data of {values} values runs past the message')
    data = np.frombuffer(buf, dtype=dtype, count=values, offset=pos)
    return Float64Table(_Layout(dims, data_offset), data), pos


def _split_key(path: Path) -> tuple[int, str]:
    match = _SPLIT_INDEX.search(path.name)
    return (int(match.group(1)) if match else -1, path.name)


def _grow(old: np.ndarray, parts: list[Any], dtype: Any, shape: tuple[int, ...] = ()
          ) -> np.ndarray:
    if len(parts) == 0:
        return old
    new = np.asarray(parts, dtype=dtype).reshape((-1,) + shape)
    return np.concatenate([old, new]) if len(old) else new


@dataclass
class _IndexedFile:
    """One .mcap file of the bag and how far it has been indexed."""

    path: Path
    id: int
    handle: BinaryIO
    inode: tuple[int, int]
    listed: bool = False
    pos: int = 0              # next byte to walk from; 0 = header not read yet
    done: bool = False        # data section fully walked (or unusable)
    messages: int = 0         # state/action/reward messages indexed from it
    schemas: dict[int, Any] = field(default_factory=dict)
    channels: dict[int, Any] = field(default_factory=dict)
    roles: dict[int, int] = field(default_factory=dict)


class _Part(NamedTuple):
    """Where one message of a step is: chunk id, offset of its values, slots (B)."""

    chunk: int
    position: int
    batch: int
    stepped: np.ndarray | None   # reward only: the slots that stepped
    ends: int = 0                # reward only: episodes that ended at this step
    version: int = -1            # state only: the policy version its active slots need


class _Supersede(NamedTuple):
    """A resumed run's rule: its earlier epochs' steps of versions >= from_version are void.

    A learner resumed from its checkpoint at update u publishes, in a new epoch E, a collect
    request of version u; the bridge then numbers its steps from E * 2**40 on (msg_schemas
    records.make_seq). Steps with a lower seq and a version >= u were made after that
    checkpoint by the run that stopped; the resumed run makes them again. They stay in the
    bag (nothing recorded is deleted), but an index leaves them out.
    """

    below_seq: int
    from_version: int


class _Skipped:
    """Messages or steps of one file walk that could not be indexed, summarized in one problem."""

    def __init__(self) -> None:
        self.count = 0
        self.reasons: list[str] = []
        self.units: list[int] = []
        self.unit = 0

    def add(self, reason: str) -> None:
        self.count += 1
        if not self.units or self.units[-1] != self.unit:
            self.units.append(self.unit)
        if len(self.reasons) < 3 and reason not in self.reasons:
            self.reasons.append(reason)

    def summary(self) -> str:
        where = ', '.join(str(u) for u in self.units[:5]) + (', ...' if len(self.units) > 5
                                                             else '')
        return (f'{self.count} messages or steps not indexed, in the units at bytes {where} '
                '(' + '; '.join(self.reasons) + ')')


class TransitionIndex:
    """An index of every transition in a bag, sampled uniformly with the data left on disk.

    ``bag_path``: a bag directory (split files, one still being written included) or one
    ``.mcap`` file. ``obs_dim`` / ``act_dim`` fix the widths (default: the first message's);
    ``namespace`` picks the experiment; ``live=True`` expects a bag still being written;
    ``warn`` also warns each problem. ``refresh`` adds what was written since (and drops
    files that disappeared). Not thread-safe. Details: docs/store.md, "Transition index".
    """

    def __init__(self, bag_path: str | os.PathLike[str], *, obs_dim: int | None = None,
                 act_dim: int | None = None, namespace: str | None = None,
                 live: bool = False, warn: bool = True) -> None:
        """Open the bag and index it; raise a TransitionIndexError naming the path if unusable."""
        self.path = Path(bag_path)
        self.problems: list[StoreWarning] = []
        self.dropped_files: list[str] = []
        self.discarded_steps = 0
        self._live = live
        self._warn = warn
        self._obs_dim = obs_dim
        self._act_dim = act_dim
        self._namespace = None if namespace is None else namespace.rstrip('/')
        self._geometry: list[tuple[int, int] | None] = [None, None, None]
        self._files: dict[str, _IndexedFile] = {}
        self._by_id: dict[int, _IndexedFile] = {}
        self._next_file_id = 0
        self._reported: set[tuple[str, str]] = set()
        self._topics: set[str] = set()
        self._roles_seen: set[int] = set()
        self._meta_key: tuple[int, int, int] | None = None
        self._meta_names: list[str] | None = None
        self._pending: dict[int, list[_Part | None]] = {}
        self._closed = False
        self._trans_step = np.empty(0, np.int32)
        self._trans_slot = np.empty(0, np.int32)
        self._step_seq = np.empty(0, np.int64)
        self._step_ends = np.empty(0, np.int32)
        self._step_version = np.empty(0, np.int64)
        self._epoch = 0
        self._rules: list[_Supersede] = []
        self.superseded_steps = 0     # steps a resumed run re-did (kept on disk, not indexed)
        self._step_chunk = np.empty((0, 3), np.int32)
        self._step_pos = np.empty((0, 3), np.uint32)
        self._chunk_file = np.empty(0, np.int32)
        self._chunk_kind = np.empty(0, np.uint8)
        self._chunk_offset = np.empty(0, np.int64)
        self._chunk_length = np.empty(0, np.int64)
        self._new: dict[str, list[Any]] = {}
        if self.path.is_dir():
            self._single = False
            if not self._live and not (self.path / 'metadata.yaml').exists() and not any(
                    self.path.glob('*.mcap')):
                raise BagNotFoundError(str(self.path), 'not a bag: no metadata.yaml and no '
                                       '.mcap files')
        elif self.path.is_file():
            self._single = True
        else:
            raise BagNotFoundError(str(self.path), 'no such bag directory or .mcap file')
        try:
            self.refresh()
        except BaseException:
            self.close()
            raise
        missing = [ROLES[r] for r in range(3) if r not in self._roles_seen]
        if missing and not self._live:
            self.close()
            found = ', '.join(sorted(self._topics)) or 'none'
            details = '; '.join(f'{Path(w.file).name}: {w.problem}' for w in self.problems)
            raise NoTransitionTopicsError(
                str(self.path), f'no readable {"/".join(missing)} topic (std_msgs/msg/'
                f'Float64MultiArray) to build transitions from; topics found: {found}'
                + (f' ({details})' if details else ''))

    # -- results ---------------------------------------------------------------------------

    def __len__(self) -> int:
        """Return the number of indexed transitions."""
        return len(self._trans_step)

    @property
    def epoch(self) -> int:
        """Return the newest learner epoch whose collect request is indexed."""
        return self._epoch

    @property
    def episodes_ended(self) -> int:
        """Return how many episode ends (terminated or truncated) the indexed steps hold."""
        return int(self._step_ends.sum())

    @property
    def steps(self) -> int:
        """Return how many complete steps are indexed: seqs with state, action and reward."""
        return len(self._step_seq)

    @property
    def obs_dim(self) -> int | None:
        """Return the observation width (given, or that of the first message; None before)."""
        return self._obs_dim

    @property
    def act_dim(self) -> int | None:
        """Return the action width (given, or that of the first message; None before)."""
        return self._act_dim

    @property
    def index_bytes(self) -> int:
        """Return the bytes of the index arrays (per transition, per step, per chunk).

        Not counted: the bounded table of steps still missing a part (at most MAX_PENDING)
        and the per-file bookkeeping.
        """
        arrays = (self._trans_step, self._trans_slot, self._step_seq, self._step_chunk,
                  self._step_pos, self._chunk_file, self._chunk_kind, self._chunk_offset,
                  self._chunk_length)
        return sum(a.nbytes for a in arrays)

    def sample(self, k: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Draw k transitions uniformly with replacement, reading them from the bag.

        Returns 'obs' (k, obs_dim), 'actions' (k, act_dim), 'rewards' (k,), 'next_obs'
        (k, obs_dim) as float32 and 'terminals' (k,) bool.
        """
        self._check_open()
        if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or k < 0:
            raise ValueError(f'sample: k must be an int >= 0, got {k!r}')
        if len(self) == 0:
            raise EmptyIndexError(str(self.path), 'sample: no transitions indexed (yet)')
        chosen = rng.integers(0, len(self), size=int(k))
        return self._read(chosen, full=False)

    def all(self) -> dict[str, np.ndarray]:
        """Return every indexed transition in store order.

        The keys of ``sample`` plus 'slot', 'seq', 'episode' and 'version' (int64).
        """
        self._check_open()
        return self._read(np.arange(len(self)), full=True)

    def close(self) -> None:
        """Release the files; the index can no longer be refreshed or sampled."""
        for indexed in self._files.values():
            indexed.handle.close()
        self._files.clear()
        self._by_id.clear()
        self._closed = True

    def __enter__(self) -> TransitionIndex:
        """Use as a context manager."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Close the index."""
        self.close()

    # -- refreshing ------------------------------------------------------------------------

    def refresh(self) -> int:
        """Index the complete data added since the last call; return how many transitions.

        Picks up new files, new complete chunks of files being written (a chunk is decoded
        once, when first found) and steps whose last part arrived; drops files that were
        deleted.
        """
        self._check_open()
        before = len(self)
        dropped = 0
        names, listed = self._discover()
        gone = [f for name, f in self._files.items()
                if name not in names or not self._same_file(f)]
        if gone:
            dropped = self._drop(gone)
        for name in names:
            if name not in self._files:
                self._open_file(name)
        newest = max(names, key=lambda n: _split_key(Path(n))) if names else None
        try:
            for name in names:
                indexed = self._files.get(name)
                if indexed is None:
                    continue
                indexed.listed = listed is not None and name in listed
                if listed is not None and not indexed.listed and not (
                        self._live and name == newest):
                    self._problem(str(indexed.path), 'unlisted', 'not listed in metadata.yaml '
                                  '(its writer did not close it); indexed anyway',
                                  indexed.messages)
                if not indexed.done:
                    self._walk(indexed, expected_open=(
                        self._live and name == newest and not indexed.listed))
        finally:
            self._commit()
        return len(self) - before + dropped

    def _discover(self) -> tuple[list[str], set[str] | None]:
        """Return the .mcap names to index, in store order, and those metadata.yaml lists."""
        if self._single:
            return [self.path.name], None
        present = sorted(self.path.glob('*.mcap'), key=_split_key)
        present_names = [p.name for p in present]
        meta = self._metadata()
        if meta is None:
            if present and not self._live:
                self._problem(str(self.path / 'metadata.yaml'), 'metadata', 'missing: indexing '
                              'the .mcap files present in split order', None)
            return present_names, None
        listed = set(meta)
        for name in meta:
            if name not in present_names and name not in self._files:
                self._problem(str(self.path / name), 'missing', 'listed in metadata.yaml but '
                              'missing', 0)
        known = [n for n in present_names if n in self._files]
        new_listed = [n for n in meta if n in present_names and n not in self._files]
        new_other = [n for n in present_names if n not in self._files and n not in listed]
        order = {n: i for i, n in enumerate(present_names)}
        return sorted(known, key=order.get) + new_listed + new_other, listed

    def _metadata(self) -> list[str] | None:
        """File names metadata.yaml lists (re-read only when it changed); None without one."""
        path = self.path / 'metadata.yaml'
        try:
            stat = path.stat()
        except FileNotFoundError:
            return None
        key = (stat.st_mtime_ns, stat.st_size, stat.st_ino)
        if key == self._meta_key:
            return self._meta_names
        self._meta_key = key
        try:
            loaded = yaml.safe_load(path.read_text(encoding='utf-8'))
            names = [str(n) for n in loaded['rosbag2_bagfile_information']
                     ['relative_file_paths']]
        except (OSError, ValueError, yaml.YAMLError, KeyError, TypeError) as err:
            self._problem(str(path), 'metadata', f'unreadable metadata.yaml '
                          f'({type(err).__name__}: {err}); indexing the .mcap files present '
                          'in split order', None)
            names = None
        self._meta_names = names
        return names

    def _open_file(self, name: str) -> None:
        path = self.path if self._single else self.path / name
        try:
            handle = open(path, 'rb', buffering=0)
            stat = os.fstat(handle.fileno())
        except OSError as err:
            self._problem(str(path), 'open', f'cannot read: {err}', 0)
            return
        indexed = _IndexedFile(path, self._next_file_id, handle, (stat.st_dev, stat.st_ino))
        self._files[name] = self._by_id[indexed.id] = indexed
        self._next_file_id += 1

    def _same_file(self, indexed: _IndexedFile) -> bool:
        try:
            stat = indexed.path.stat()
        except OSError:
            return False
        return (stat.st_dev, stat.st_ino) == indexed.inode

    def _walk(self, indexed: _IndexedFile, expected_open: bool) -> None:
        """Index the new complete units of one file."""
        size = os.fstat(indexed.handle.fileno()).st_size
        if size > indexed.pos:
            with mmap.mmap(indexed.handle.fileno(), 0, access=mmap.ACCESS_READ) as buf:
                self._walk_buffer(indexed, buf, expected_open)
        if indexed.done or expected_open:
            return
        if indexed.pos == 0:
            problem = ('not an MCAP file (empty)' if size == 0 else
                       'truncated inside its MCAP header')
        elif indexed.pos < size:
            problem = (f'truncated: the record at byte {indexed.pos} is cut off by the end of '
                       f'the file ({size} bytes, no footer); indexed the complete chunks '
                       'before it')
        else:
            problem = (f'truncated: the file ends at byte {size} after its last complete '
                       'chunk, with no summary or footer (its writer did not finish it)')
        self._problem(str(indexed.path), 'truncated', problem, indexed.messages)

    def _walk_buffer(self, indexed: _IndexedFile, buf: Any, expected_open: bool) -> None:
        if indexed.pos == 0:
            try:
                profile = read_header(buf)
            except CorruptRecordError as err:
                self._problem(str(indexed.path), 'header', str(err), 0)
                indexed.done = True
                return
            if profile is None:
                return
            if profile != 'ros2':
                self._problem(str(indexed.path), 'profile',
                              f"profile is {profile!r}, not 'ros2'", 0)
            summary = read_summary(buf)
            if summary is not None:   # a complete file: its channels even if a chunk is bad
                indexed.schemas.update(summary.schemas)
                for channel in summary.channels.values():
                    self._learn_channel(indexed, channel)
            indexed.pos = header_end(buf)
        walk = walk_units(buf, indexed.pos)
        skipped = _Skipped()
        try:
            for unit in walk.units:
                self._index_unit(indexed, buf, unit, skipped)
                indexed.pos = unit.offset + unit.length   # never index a unit twice
            indexed.pos = walk.stop
            if walk.outcome not in ('end', 'more'):
                self._recover(indexed, buf, walk, skipped)
        finally:
            if skipped.count:
                self._problem(str(indexed.path), f'skipped {skipped.units[0]}',
                              skipped.summary(), indexed.messages)
        if walk.outcome == 'end':
            indexed.done = True
            if not expected_open and read_summary(buf) is None:
                self._problem(str(indexed.path), 'summary', 'no valid summary/footer after '
                              'the data section (file cut off while closing); all messages '
                              'kept', indexed.messages)

    def _recover(self, indexed: _IndexedFile, buf: Any, walk: Any, skipped: _Skipped) -> None:
        """After damaged framing, index the later chunks the file's summary locates."""
        summary = read_summary(buf)
        later = [] if summary is None else [u for u in summary.chunks if u.offset > walk.stop]
        how = (f'indexed {len(later)} later chunks found through the summary index'
               if later else 'no summary index to find later chunks')
        indexed.done = True
        for unit in later:
            self._index_unit(indexed, buf, unit, skipped)
        self._problem(str(indexed.path), 'framing', f'{walk.outcome}: indexed the chunks '
                      f'before it, {how}', indexed.messages)

    def _learn_channel(self, indexed: _IndexedFile, channel: Any) -> None:
        indexed.channels.setdefault(channel.id, channel)
        indexed.roles.pop(channel.id, None)
        if channel.schema_id in indexed.schemas:
            self._role(indexed, channel.id)

    def _role(self, indexed: _IndexedFile, channel_id: int) -> int:
        """Return the role (STATE, ACTION, REWARD) of a channel, or why it is not indexed."""
        role = indexed.roles.get(channel_id)
        if role is not None:
            return role
        channel = indexed.channels.get(channel_id)
        if channel is None:
            indexed.roles[channel_id] = _NO_CHANNEL
            return _NO_CHANNEL
        namespace, _, base = channel.topic.rpartition('/')
        role = _NOT_INDEXED
        self._topics.add(channel.topic)
        schema = indexed.schemas.get(channel.schema_id)
        where = str(indexed.path)
        if base == COLLECT_TOPIC:
            if (schema is not None and schema.name == REQUEST_TYPE
                    and channel.message_encoding == 'cdr'
                    and (self._namespace is None or namespace == self._namespace)):
                role = COLLECT
        elif base not in ROLES:
            pass
        elif schema is None:
            self._problem(where, f'schema {channel.topic}', f'topic {channel.topic!r} has no '
                          f'schema (id {channel.schema_id}); its messages are skipped',
                          indexed.messages)
        elif schema.encoding not in ROS_SCHEMA_ENCODINGS or channel.message_encoding != 'cdr':
            self._problem(where, f'encoding {channel.topic}', f'topic {channel.topic!r}: '
                          f'schema encoding {schema.encoding!r}, message encoding '
                          f"{channel.message_encoding!r} (not 'ros2msg' and 'cdr'); its "
                          'messages are skipped', indexed.messages)
        elif schema.name != TABLE_TYPE:
            self._problem(where, f'type {channel.topic}', f'topic {channel.topic!r} has type '
                          f'{schema.name}, not {TABLE_TYPE}; its messages are skipped',
                          indexed.messages)
        elif self._namespace is not None and namespace != self._namespace:
            self._problem(str(self.path), f'namespace {channel.topic}', f'topic '
                          f'{channel.topic!r} is not indexed: the index holds namespace '
                          f'{self._namespace or "/"!r} (pass namespace= to choose)', 0)
        else:
            self._namespace = namespace
            role = ROLES.index(base)
            self._roles_seen.add(role)
        indexed.roles[channel_id] = role
        return role

    def _index_unit(self, indexed: _IndexedFile, buf: Any, unit: UnitRef,
                    skipped: _Skipped) -> None:
        """Decode one new unit: learn its schemas/channels, add its messages to steps."""
        where = 'chunk' if unit.kind == 'chunk' else 'records'
        try:
            data = read_unit(buf, unit.kind, unit.offset, unit.length)
        except CorruptRecordError as err:
            self._problem(str(indexed.path), f'unit {unit.offset}', f'corrupt {where} at byte '
                          f'{unit.offset} ({err}); its messages are skipped', indexed.messages)
            return
        chunk = len(self._chunk_file) + len(self._new.setdefault('chunks', []))
        self._new['chunks'].append((indexed.id, _CHUNK_KINDS.index(unit.kind), unit.offset,
                                    unit.length))
        skipped.unit = unit.offset
        try:
            for opcode, body, end in iter_records(data):
                if opcode == OP_MESSAGE:
                    if end - body < MESSAGE_HEADER.size:
                        raise CorruptRecordError('a message record is too short')
                    (channel_id,) = struct.unpack_from('<H', data, body)
                    role = indexed.roles.get(channel_id)
                    if role is None:
                        role = self._role(indexed, channel_id)
                    if role == COLLECT:
                        self._add_collect(data, body + MESSAGE_HEADER.size, end, skipped)
                    elif role >= 0:
                        self._add_message(indexed, role, data, body + MESSAGE_HEADER.size,
                                          end, chunk, skipped)
                    elif role == _NO_CHANNEL:
                        skipped.add(f'channel id {channel_id} has no channel record')
                elif opcode == OP_SCHEMA:
                    schema = parse_schema(bytes(data[body:end]))
                    indexed.schemas.setdefault(schema.id, schema)
                elif opcode == OP_CHANNEL:
                    self._learn_channel(indexed, parse_channel(bytes(data[body:end])))
        except CorruptRecordError as err:
            self._problem(str(indexed.path), f'unit {unit.offset}', f'bad records in the '
                          f'{where} at byte {unit.offset} ({err}); its later messages are '
                          'skipped', indexed.messages)

    def _add_message(self, indexed: _IndexedFile, role: int, data: Any, start: int, end: int,
                     chunk: int, skipped: _Skipped) -> None:
        topic = ROLES[role]
        try:
            msg, position = _parse_cdr(data, start, end)
            record = _DECODERS[role](msg)
            self._check_widths(role, record, msg)
        except _BadMessage as err:
            skipped.add(f'{topic}: {err}')
            return
        except SchemaError as err:
            skipped.add(str(err))
            return
        if position > _MAX_POSITION:
            skipped.add(f'{topic}: at byte {position} of a chunk (over 4 GiB)')
            return
        indexed.messages += 1
        seq = record.seq
        batch = int(msg.layout.dim[0].size)
        stepped, ends, version = None, 0, -1
        if role == REWARD:
            stepped = np.flatnonzero(record.stepped).astype(np.int32)
            ends = int(np.count_nonzero((record.terminated | record.truncated) & record.stepped))
        elif role == STATE:
            version = int(record.version[record.active].max(initial=-1))
        parts = self._pending.get(seq)
        if parts is None:
            parts = self._pending[seq] = [None, None, None]
        parts[role] = _Part(chunk, position, batch, stepped, ends, version)
        if len(self._pending) > MAX_PENDING:
            oldest = min(self._pending)
            del self._pending[oldest]
            self.discarded_steps += 1
            if oldest == seq:
                return
        if parts[0] is None or parts[1] is None or parts[2] is None:
            return
        del self._pending[seq]
        state, action, reward = parts
        if not state.batch == action.batch == reward.batch:
            skipped.add(f'seq {seq}: state, action and reward have {state.batch}, '
                        f'{action.batch} and {reward.batch} slots')
            return
        if any(seq < rule.below_seq and state.version >= rule.from_version
               for rule in self._rules):
            self.superseded_steps += 1
            return
        new = self._new
        new.setdefault('seq', []).append(seq)
        new.setdefault('chunk', []).append((state.chunk, action.chunk, reward.chunk))
        new.setdefault('pos', []).append((state.position, action.position, reward.position))
        new.setdefault('slots', []).append(reward.stepped)
        new.setdefault('ends', []).append(reward.ends)
        new.setdefault('version', []).append(state.version)

    def _add_collect(self, data: Any, start: int, end: int, skipped: _Skipped) -> None:
        """Read a collect request; a new epoch's first one supersedes the steps it re-does."""
        try:
            msg, _ = _parse_cdr(data, start, end, '<i8')
            request = codec.decode_collect(msg)
        except _BadMessage as err:
            skipped.add(f'collect: {err}')
            return
        except SchemaError as err:
            skipped.add(str(err))
            return
        if request.epoch <= self._epoch:
            return
        self._epoch = request.epoch
        rule = _Supersede(make_seq(request.epoch, 0, 0), request.version)
        self._rules.append(rule)
        self._commit()
        void = (self._step_seq < rule.below_seq) & (self._step_version >= rule.from_version)
        self.superseded_steps += int(np.count_nonzero(void))
        self._keep_steps(~void)
        for seq in [s for s in self._pending if s < rule.below_seq]:
            del self._pending[seq]

    def _check_widths(self, role: int, record: Any, msg: Float64Table) -> None:
        """Check the vector widths and row geometry against the first message's."""
        if role == ACTION:
            width = record.actions.shape[1]
            if self._act_dim is None:
                self._act_dim = width
            elif width != self._act_dim:
                raise _BadMessage(f'action: act_dim {width}, the index has {self._act_dim}')
        else:
            width = (record.obs if role == STATE else record.next_obs).shape[1]
            if self._obs_dim is None:
                self._obs_dim = width
            elif width != self._obs_dim:
                raise _BadMessage(f'{ROLES[role]}: obs_dim {width}, the index has '
                                  f'{self._obs_dim}')
        geometry = (int(msg.layout.data_offset), int(msg.layout.dim[1].size))
        known = self._geometry[role]
        if known is None:
            self._geometry[role] = geometry
        elif known != geometry:
            raise _BadMessage(f'{ROLES[role]}: (header, row width) {geometry}, the index '
                              f'has {known}')

    def _commit(self) -> None:
        """Append what this refresh found to the index arrays."""
        new, self._new = self._new, {}
        self._chunk_file = _grow(self._chunk_file, [c[0] for c in new.get('chunks', [])],
                                 np.int32)
        self._chunk_kind = _grow(self._chunk_kind, [c[1] for c in new.get('chunks', [])],
                                 np.uint8)
        self._chunk_offset = _grow(self._chunk_offset, [c[2] for c in new.get('chunks', [])],
                                   np.int64)
        self._chunk_length = _grow(self._chunk_length, [c[3] for c in new.get('chunks', [])],
                                   np.int64)
        if not new.get('seq'):
            return
        first = len(self._step_seq)
        slots = new['slots']
        counts = np.fromiter((len(s) for s in slots), np.int64, len(slots))
        steps = np.repeat(np.arange(first, first + len(slots), dtype=np.int32), counts)
        self._trans_step = _grow(self._trans_step, steps, np.int32)
        self._trans_slot = _grow(self._trans_slot, np.concatenate(slots), np.int32)
        self._step_seq = _grow(self._step_seq, new['seq'], np.int64)
        self._step_ends = _grow(self._step_ends, new['ends'], np.int32)
        self._step_version = _grow(self._step_version, new['version'], np.int64)
        self._step_chunk = _grow(self._step_chunk, new['chunk'], np.int32, (3,))
        self._step_pos = _grow(self._step_pos, new['pos'], np.uint32, (3,))

    def _drop(self, gone: list[_IndexedFile]) -> int:
        """Remove deleted files and every step with a part in them; return transitions lost."""
        ids = [f.id for f in gone]
        chunk_gone = np.isin(self._chunk_file, ids)
        before = len(self)
        self._keep_steps(~chunk_gone[self._step_chunk].any(axis=1))
        for seq in [s for s, parts in self._pending.items()
                    if any(p is not None and chunk_gone[p.chunk] for p in parts)]:
            del self._pending[seq]
        for indexed in gone:
            indexed.handle.close()
            del self._files[indexed.path.name]
            del self._by_id[indexed.id]
            self.dropped_files.append(str(indexed.path))
        return before - len(self)

    def _keep_steps(self, keep: np.ndarray) -> None:
        """Keep only the indexed steps where keep is True (and their transitions), in order."""
        if keep.all():
            return
        new_ids = (np.cumsum(keep) - 1).astype(np.int32)
        kept = keep[self._trans_step]
        self._trans_step = new_ids[self._trans_step[kept]]
        self._trans_slot = self._trans_slot[kept]
        self._step_seq = self._step_seq[keep]
        self._step_ends = self._step_ends[keep]
        self._step_version = self._step_version[keep]
        self._step_chunk = self._step_chunk[keep]
        self._step_pos = self._step_pos[keep]

    # -- reading ---------------------------------------------------------------------------

    def _read(self, chosen: np.ndarray, full: bool) -> dict[str, np.ndarray]:
        """Read the transitions at the given index positions from the bag."""
        obs_dim, act_dim = self._obs_dim or 0, self._act_dim or 0
        steps = self._trans_step[chosen]
        slots = self._trans_slot[chosen].astype(np.int64)
        spans = ((STATE_EPISODE if full else STATE_OBS, STATE_OBS + obs_dim),
                 (ACTION_VERSION if full else ACTION_VALUES, ACTION_VALUES + act_dim),
                 (REWARD_TERMINATED, REWARD_NEXT_OBS + obs_dim))
        state, action, reward = self._gather(steps, slots, spans)
        out = {
            'obs': state[:, -obs_dim:].astype(np.float32) if obs_dim else
            np.zeros((len(chosen), 0), np.float32),
            'actions': action[:, -act_dim:].astype(np.float32) if act_dim else
            np.zeros((len(chosen), 0), np.float32),
            'rewards': reward[:, REWARD_REWARD - REWARD_TERMINATED].astype(np.float32),
            'next_obs': reward[:, REWARD_NEXT_OBS - REWARD_TERMINATED:].astype(np.float32),
            'terminals': reward[:, 0] == 1.0,
        }
        if full:
            out['slot'] = slots
            out['seq'] = self._step_seq[steps]
            out['episode'] = state[:, 0].astype(np.int64)
            out['version'] = action[:, 0].astype(np.int64)
        return out

    def _gather(self, steps: np.ndarray, slots: np.ndarray,
                spans: tuple[tuple[int, int], ...]) -> list[np.ndarray]:
        """Rows[columns] of the three messages of each (step, slot), reading each chunk once."""
        count = len(steps)
        outs = [np.empty((count, stop - start)) for start, stop in spans]
        if count == 0:
            return outs
        chunks, positions, orders, sorted_chunks = [], [], [], []
        for role, (start, _) in enumerate(spans):
            header, width = self._geometry[role] or (0, 0)
            role_chunks = self._step_chunk[steps, role]
            positions.append(self._step_pos[steps, role].astype(np.int64)
                             + (header + slots * width + start) * 8)
            order = np.argsort(role_chunks, kind='stable')
            chunks.append(role_chunks)
            orders.append(order)
            sorted_chunks.append(role_chunks[order])
        needed = np.unique(np.concatenate(chunks))
        bounds = [(np.searchsorted(s, needed, 'left'), np.searchsorted(s, needed, 'right'))
                  for s in sorted_chunks]
        for j, chunk in enumerate(needed.tolist()):
            data = self._read_chunk(chunk)
            for role, (lefts, rights) in enumerate(bounds):
                low, high = lefts[j], rights[j]
                if low == high:
                    continue
                selected = orders[role][low:high]
                try:
                    outs[role][selected] = _take(data, positions[role][selected],
                                                 outs[role].shape[1])
                except (IndexError, ValueError) as err:
                    raise self._unreadable(chunk, f'rows out of range ({err})') from None
        return outs

    def _read_chunk(self, chunk: int) -> Any:
        """Read and decompress one indexed chunk from its file."""
        file_id = int(self._chunk_file[chunk])
        offset = int(self._chunk_offset[chunk])
        length = int(self._chunk_length[chunk])
        indexed = self._by_id.get(file_id)
        if indexed is None:
            raise self._unreadable(chunk, 'its file is no longer open')
        try:
            raw = os.pread(indexed.handle.fileno(), length, offset)
        except OSError as err:
            raise self._unreadable(chunk, f'cannot read: {err}') from None
        if len(raw) != length:
            raise self._unreadable(chunk, f'the file is shorter now ({len(raw)} of {length} '
                                   'bytes read)')
        try:
            return read_unit(raw, _CHUNK_KINDS[self._chunk_kind[chunk]], 0, length)
        except CorruptRecordError as err:
            raise self._unreadable(chunk, str(err)) from None

    def _unreadable(self, chunk: int, why: str) -> StoreError:
        file_id = int(self._chunk_file[chunk])
        indexed = self._by_id.get(file_id)
        where = str(indexed.path) if indexed is not None else str(self.path)
        return StoreError(where, f'the chunk at byte {int(self._chunk_offset[chunk])} was '
                          f'indexed but cannot be read back: {why}')

    # -- helpers ---------------------------------------------------------------------------

    def _problem(self, file: str, key: str, problem: str, kept: int | None) -> None:
        """Record a problem once per (file, key)."""
        if (file, key) in self._reported:
            return
        self._reported.add((file, key))
        found = StoreWarning(file, problem, kept)
        self.problems.append(found)
        if self._warn:
            warnings.warn(found, stacklevel=3)

    def _check_open(self) -> None:
        if self._closed:
            raise StoreClosedError(str(self.path), 'the transition index is closed')


def _take(data: Any, positions: np.ndarray, columns: int) -> np.ndarray:
    """Gather ``columns`` float64 values at each byte position of ``data`` (any alignment)."""
    offsets = np.arange(columns)
    residues = positions & 7
    distinct = np.unique(residues).tolist()
    if len(distinct) == 1:   # one view of the chunk's bytes holds them all
        view = np.frombuffer(data, dtype='<f8', count=(len(data) - distinct[0]) // 8,
                             offset=distinct[0])
        return view[((positions - distinct[0]) >> 3)[:, None] + offsets]
    out = np.empty((len(positions), columns))
    for residue in distinct:
        view = np.frombuffer(data, dtype='<f8', count=(len(data) - residue) // 8,
                             offset=residue)
        mask = residues == residue
        out[mask] = view[((positions[mask] - residue) >> 3)[:, None] + offsets]
    return out
