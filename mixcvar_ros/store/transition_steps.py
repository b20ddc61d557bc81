"""Walk a bag's files unit by unit and pair their state, action and reward into steps.

A ``StepIndexer`` decodes each new unit of a file once (msg_schemas' decoders on the CDR
parsed without rclpy), keeps each message's chunk and value offset until its step has all
three parts (by seq), and adds complete steps to a ``TransitionTable``. A collect request of
a new epoch supersedes the steps a resumed run makes again. What cannot be indexed is
reported, once per file and key, through ``problem``. Used by ``transitions.TransitionIndex``.
"""

from __future__ import annotations

import mmap
import os
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO, NamedTuple

import numpy as np

from msg_schemas.cdr import (CdrError, ParsedMultiArray, parse_float64_multiarray,
                             parse_int64_multiarray)
from msg_schemas.errors import SchemaError
from msg_schemas.records import make_seq
from msg_schemas.requests import decode_collect
from msg_schemas.tables import decode_action, decode_reward, decode_state

from .mcap_format import (
    MESSAGE_ENCODING,
    MESSAGE_HEADER,
    OP_CHANNEL,
    OP_MESSAGE,
    OP_SCHEMA,
    PROFILE,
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
from .transition_table import MAX_POSITION, TransitionTable

ROLES = ('state', 'action', 'reward')
STATE, ACTION, REWARD = 0, 1, 2
# The collect requests, read for their epochs: a resumed run's first one supersedes the steps
# the run had made after the checkpoint it continues from (see _Supersede).
COLLECT, COLLECT_TOPIC = 3, 'collect'
TABLE_TYPE = 'std_msgs/msg/Float64MultiArray'
REQUEST_TYPE = 'std_msgs/msg/Int64MultiArray'
# Steps still missing a part are kept this long (by seq), as the rollout's EpisodeAssembler does.
MAX_PENDING = 1000
_DECODERS: tuple[Callable[[Any], Any], ...] = (decode_state, decode_action, decode_reward)
_NOT_INDEXED, _NO_CHANNEL = -1, -2


class _BadMessage(Exception):
    """Internal: a message that cannot be indexed (the text says why)."""


@dataclass
class IndexedFile:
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


class StepIndexer:
    """Index the new units of a bag's files into steps of a ``TransitionTable``.

    Holds what the files share: the namespace (given, or that of the first state/action/
    reward topic), the widths and row geometry (given, or the first message's), the steps
    still missing a part and the supersede rules of the epochs seen. ``problem(file, key,
    text, messages_kept)`` receives what cannot be indexed.
    """

    def __init__(self, bag: Path, table: TransitionTable,
                 problem: Callable[[str, str, str, int], None], *, namespace: str | None,
                 obs_dim: int | None, act_dim: int | None) -> None:
        """Start with no steps; the bag path names namespace problems."""
        self.bag = bag
        self.table = table
        self._problem = problem
        self.namespace = namespace
        self.obs_dim = obs_dim
        self.act_dim = act_dim
        self.geometry: list[tuple[int, int] | None] = [None, None, None]
        self.topics: set[str] = set()
        self.roles_seen: set[int] = set()
        self.epoch = 0
        self.discarded_steps = 0      # incomplete steps pushed out of the pending table
        self.superseded_steps = 0     # steps a resumed run re-did (kept on disk, not indexed)
        self._pending: dict[int, list[_Part | None]] = {}
        self._rules: list[_Supersede] = []

    def forget_chunks(self, chunk_gone: np.ndarray) -> None:
        """Drop the incomplete steps with a part in the chunks marked gone."""
        for seq in [s for s, parts in self._pending.items()
                    if any(p is not None and chunk_gone[p.chunk] for p in parts)]:
            del self._pending[seq]

    def walk(self, indexed: IndexedFile, expected_open: bool) -> None:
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

    def _walk_buffer(self, indexed: IndexedFile, buf: Any, expected_open: bool) -> None:
        if indexed.pos == 0:
            try:
                profile = read_header(buf)
            except CorruptRecordError as err:
                self._problem(str(indexed.path), 'header', str(err), 0)
                indexed.done = True
                return
            if profile is None:
                return
            if profile != PROFILE:
                self._problem(str(indexed.path), 'profile',
                              f"profile is {profile!r}, not {PROFILE!r}", 0)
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

    def _recover(self, indexed: IndexedFile, buf: Any, walk: Any, skipped: _Skipped) -> None:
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

    def _learn_channel(self, indexed: IndexedFile, channel: Any) -> None:
        indexed.channels.setdefault(channel.id, channel)
        indexed.roles.pop(channel.id, None)
        if channel.schema_id in indexed.schemas:
            self._role(indexed, channel.id)

    def _role(self, indexed: IndexedFile, channel_id: int) -> int:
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
        self.topics.add(channel.topic)
        schema = indexed.schemas.get(channel.schema_id)
        where = str(indexed.path)
        if base == COLLECT_TOPIC:
            if (schema is not None and schema.name == REQUEST_TYPE
                    and channel.message_encoding == MESSAGE_ENCODING
                    and (self.namespace is None or namespace == self.namespace)):
                role = COLLECT
        elif base not in ROLES:
            pass
        elif schema is None:
            self._problem(where, f'schema {channel.topic}', f'topic {channel.topic!r} has no '
                          f'schema (id {channel.schema_id}); its messages are skipped',
                          indexed.messages)
        elif (schema.encoding not in ROS_SCHEMA_ENCODINGS
              or channel.message_encoding != MESSAGE_ENCODING):
            self._problem(where, f'encoding {channel.topic}', f'topic {channel.topic!r}: '
                          f'schema encoding {schema.encoding!r}, message encoding '
                          f"{channel.message_encoding!r} (not 'ros2msg' and 'cdr'); its "
                          'messages are skipped', indexed.messages)
        elif schema.name != TABLE_TYPE:
            self._problem(where, f'type {channel.topic}', f'topic {channel.topic!r} has type '
                          f'{schema.name}, not {TABLE_TYPE}; its messages are skipped',
                          indexed.messages)
        elif self.namespace is not None and namespace != self.namespace:
            self._problem(str(self.bag), f'namespace {channel.topic}', f'topic '
                          f'{channel.topic!r} is not indexed: the index holds namespace '
                          f'{self.namespace or "/"!r} (pass namespace= to choose)', 0)
        else:
            self.namespace = namespace
            role = ROLES.index(base)
            self.roles_seen.add(role)
        indexed.roles[channel_id] = role
        return role

    def _index_unit(self, indexed: IndexedFile, buf: Any, unit: UnitRef,
                    skipped: _Skipped) -> None:
        """Decode one new unit: learn its schemas/channels, add its messages to steps."""
        where = 'chunk' if unit.kind == 'chunk' else 'records'
        try:
            data = read_unit(buf, unit.kind, unit.offset, unit.length)
        except CorruptRecordError as err:
            self._problem(str(indexed.path), f'unit {unit.offset}', f'corrupt {where} at byte '
                          f'{unit.offset} ({err}); its messages are skipped', indexed.messages)
            return
        chunk = self.table.add_chunk(indexed.id, unit.kind, unit.offset, unit.length)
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

    def _add_message(self, indexed: IndexedFile, role: int, data: Any, start: int, end: int,
                     chunk: int, skipped: _Skipped) -> None:
        topic = ROLES[role]
        try:
            msg, position = parse_float64_multiarray(data, start, end)
            record = _DECODERS[role](msg)
            self._check_widths(role, record, msg)
        except (CdrError, _BadMessage) as err:
            skipped.add(f'{topic}: {err}')
            return
        except SchemaError as err:
            skipped.add(str(err))
            return
        if position > MAX_POSITION:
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
        self.table.add_step(seq, (state.chunk, action.chunk, reward.chunk),
                            (state.position, action.position, reward.position),
                            reward.stepped, reward.ends, state.version)

    def _add_collect(self, data: Any, start: int, end: int, skipped: _Skipped) -> None:
        """Read a collect request; a new epoch's first one supersedes the steps it re-does."""
        try:
            msg, _ = parse_int64_multiarray(data, start, end)
            request = decode_collect(msg)
        except CdrError as err:
            skipped.add(f'collect: {err}')
            return
        except SchemaError as err:
            skipped.add(str(err))
            return
        if request.epoch <= self.epoch:
            return
        self.epoch = request.epoch
        rule = _Supersede(make_seq(request.epoch, 0, 0), request.version)
        self._rules.append(rule)
        self.superseded_steps += self.table.supersede(rule.below_seq, rule.from_version)
        for seq in [s for s in self._pending if s < rule.below_seq]:
            del self._pending[seq]

    def _check_widths(self, role: int, record: Any, msg: ParsedMultiArray) -> None:
        """Check the vector widths and row geometry against the first message's."""
        if role == ACTION:
            width = record.actions.shape[1]
            if self.act_dim is None:
                self.act_dim = width
            elif width != self.act_dim:
                raise _BadMessage(f'action: act_dim {width}, the index has {self.act_dim}')
        else:
            width = (record.obs if role == STATE else record.next_obs).shape[1]
            if self.obs_dim is None:
                self.obs_dim = width
            elif width != self.obs_dim:
                raise _BadMessage(f'{ROLES[role]}: obs_dim {width}, the index has '
                                  f'{self.obs_dim}')
        geometry = (int(msg.layout.data_offset), int(msg.layout.dim[1].size))
        known = self.geometry[role]
        if known is None:
            self.geometry[role] = geometry
        elif known != geometry:
            raise _BadMessage(f'{ROLES[role]}: (header, row width) {geometry}, the index '
                              f'has {known}')
