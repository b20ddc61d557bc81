"""The per-slot tables `state`, `action` and `reward` (Float64MultiArray), one spec per layout.

Each `TableSpec` lists a row's columns once; the checked encoders (`encode_X`, `encode_X_cdr`),
the trusted CDR encoders (`trusted_X_cdr`, no checks), the decoders and the store's column
numbers (`TableSpec.column`) all read it. Layouts: msg_schemas/README.md.
"""

from __future__ import annotations

import array
import math
import operator
import re
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from std_msgs.msg import Float64MultiArray

from msg_schemas.cdr import float64_cdr_prefix
from msg_schemas.checks import (MAX_EXACT_INT, dimension, float_array, header_ints, int_scalar,
                                layout_dims, msg_data, slot_array)
from msg_schemas.errors import (LayoutError, NonFiniteError, NotIntegralError, SizeMismatchError,
                                ValueRangeError)
from msg_schemas.records import (BASE_INFO_FIELDS, INFO_FIELDS, ActionBatch, RewardBatch,
                                 StateBatch)

_FIELD_RE = re.compile(r'([A-Za-z_][A-Za-z0-9_.]*)(?:\[([1-9][0-9]*)\])?')
# Column kinds: their [low, high] and whether they must be whole numbers. 'maybe' columns
# (info) may hold NaN but not inf. Integer kinds come first in a table, 'maybe' last.
_KINDS = {'flag': (0.0, 1.0, True), 'index': (-1.0, MAX_EXACT_INT, True),
          'count': (0.0, MAX_EXACT_INT, True), 'real': (-math.inf, math.inf, False),
          'maybe': (-math.inf, math.inf, False)}


# Where record_of takes a record field from: a header value, the int64 conversion of the
# integer columns (as is, or == 1 for a flag), the flags' == 1.0, a copy of rows, a default.
_HEADER, _INT, _INT_FLAG, _ONES, _COPY, _DEFAULT = range(6)


class Column(NamedTuple):
    """One field of a table row: a scalar column or a vector of columns."""

    name: str                   # its name in the dim[1] label
    kind: str                   # a key of _KINDS
    vector: bool                # 'name[k]': k columns
    field: str = ''             # the record field it is part of, if not `name` (info.*: 'info')


class Table(NamedTuple):
    """Geometry of one parsed dim[1] label, with the bounds used to check the rows."""

    slices: tuple[slice, ...]   # per column, its columns
    spans: tuple[int | slice, ...]  # per record field (TableSpec.fields), its column(s)
    keys: tuple[tuple[slice, int | slice], ...]  # per record field, rows[key] is its values
    width: int                  # W, columns per row
    int_stop: int               # columns [0, int_stop) hold integers / flags
    real_stop: int              # columns [real_stop, W) may hold NaN (not inf)
    lows: np.ndarray            # (int_stop,) lower bounds of the integer columns
    highs: np.ndarray           # (int_stop,) upper bounds
    recipe: tuple[tuple[int, Any], ...]  # per record field: where record_of takes it from
    ints: bool                  # record_of converts the integer columns to int64 (flags too)


class TableSpec:
    """Layout of a per-slot Float64MultiArray record.

    dim[0]: label 'slot', size B, stride B*W. dim[1]: label '<header>|<fields>', size W,
    stride W. data_offset = number of header values; data = header, then B rows of W
    columns (row-major). Fields are 'name' (one column) or 'name[k]' (k columns). The header
    names and the columns' fields are those of `record`; one column is a vector.
    """

    def __init__(self, topic: str, record: type, header: tuple[str, ...],
                 header_lows: tuple[int, ...], columns: tuple[Column, ...]) -> None:
        """Record the topic, the record type, the header names and bounds, the row's fields."""
        kinds = [_KINDS[c.kind][2] for c in columns]
        assert kinds == sorted(kinds, reverse=True), 'integer columns must come first'
        assert [c.kind == 'maybe' for c in columns] == sorted(c.kind == 'maybe' for c in columns)
        assert sum(c.vector for c in columns) == 1, 'a table has one vector field'
        self.topic = topic
        self.record = record
        self.header = header
        self.header_lows = header_lows
        self.columns = columns
        self.fields = tuple(dict.fromkeys(c.field or c.name for c in columns))
        self.vector = next(c.name for c in columns if c.vector)
        self._vector_at = self.fields.index(self.vector)
        # The one-column fields a record holds as (B,) arrays, checked by fill_checked.
        self._scalars = tuple((c.name, self.fields.index(c.name)) for c in columns
                              if not c.vector and not c.field)
        assert all(c.field == 'info' for c in columns if c.field) and (
            not any(c.field for c in columns) or self.fields[-1] == 'info'), \
            'the one group field, info, comes last (fill_checked writes it at keys[-1])'
        self._kinds = tuple(next(c.kind for c in columns if (c.field or c.name) == f)
                            for f in self.fields)
        self._header_checks = tuple(zip(header, header_lows))
        self._field_of = operator.attrgetter(*self.fields)
        self._header_of = (operator.attrgetter(*header) if len(header) > 1 else
                           lambda record, name=header[0]: (getattr(record, name),))
        self._labels: dict[tuple[int, ...], str] = {}
        self._packed: dict[tuple[int, ...], tuple[str, Table]] = {}
        self._tables: dict[str, Table] = {}
        self._cdr_prefixes: dict[tuple[str, int], bytes] = {}

    def column(self, field: str) -> int:
        """Return the first column of a record field that follows no vector (any widths)."""
        start = 0
        for column in self.columns:
            if (column.field or column.name) == field:
                return start
            if column.vector:
                break
            start += 1
        raise KeyError(f'{self.topic}: field {field!r} is not before the vector '
                       f'{self.vector!r} (its column depends on the widths)')

    def label(self, widths: tuple[int, ...]) -> str:
        """Return the dim[1] label for the given vector widths (cached)."""
        label = self._labels.get(widths)
        if label is None:
            it = iter(widths)
            fields = [f'{c.name}[{next(it)}]' if c.vector else c.name for c in self.columns]
            label = ','.join(self.header) + '|' + ','.join(fields)
            self._labels[widths] = label
        return label

    def label_pattern(self) -> str:
        """Return the label with 'k' for the vector widths (for error messages)."""
        fields = [f'{c.name}[k]' if c.vector else c.name for c in self.columns]
        return ','.join(self.header) + '|' + ','.join(fields)

    def table(self, label: str) -> Table:
        """Parse a dim[1] label against this spec (cached); LayoutError if it differs."""
        table = self._tables.get(label)
        if table is not None:
            return table
        topic, pattern = self.topic, self.label_pattern()
        head, bar, fields = label.partition('|')
        if not bar:
            raise LayoutError(topic, 'dim[1].label', f'{label!r} has no "|" between header and '
                                                     f'fields; expected {pattern!r}')
        if tuple(head.split(',')) != self.header:
            raise LayoutError(topic, 'dim[1].label', f'header {head!r}, expected '
                                                     f'{",".join(self.header)!r}')
        parts = fields.split(',')
        if len(parts) != len(self.columns):
            raise LayoutError(topic, 'dim[1].label', f'{len(parts)} fields {fields!r}, expected '
                                                     f'{pattern!r}')
        slices, lows, highs = [], [], []
        spans: dict[str, list[int]] = {}
        start = int_stop = real_stop = 0
        for part, column in zip(parts, self.columns):
            match = _FIELD_RE.fullmatch(part)
            if (match is None or match.group(1) != column.name
                    or (match.group(2) is not None) != column.vector):
                want = column.name + '[k]' if column.vector else column.name
                raise LayoutError(topic, 'dim[1].label', f'field {part!r}, expected {want!r} '
                                                         f'(label {pattern!r})')
            width = int(match.group(2)) if column.vector else 1
            slices.append(slice(start, start + width))
            spans.setdefault(column.field or column.name, [start, 0])[1] = start + width
            start += width
            low, high, integral = _KINDS[column.kind]
            if integral:
                int_stop = start
                lows += [low] * width
                highs += [high] * width
            if column.kind != 'maybe':
                real_stop = start
        # A scalar field is one column (rows[:, i] is (B,)); a vector or group is a block.
        scalar = {c.name for c in self.columns if not c.vector and not c.field}
        where = tuple(spans[f][0] if f in scalar else slice(*spans[f]) for f in self.fields)
        table = Table(tuple(slices), where, tuple((slice(None), w) for w in where), start,
                      int_stop, real_stop,
                      np.array(lows, dtype=np.float64), np.array(highs, dtype=np.float64),
                      *self._recipe(where))
        if len(self._tables) >= 256:
            self._tables.clear()
        self._tables[label] = table
        return table

    def _recipe(self, where: tuple[int | slice, ...]) -> tuple[tuple[tuple[int, Any], ...], bool]:
        """Return how record_of builds the record, field by field, and if it converts ints."""
        ints = any(kind in ('index', 'count') for kind in self._kinds)
        spans = dict(zip(self.fields, zip(self._kinds, where)))
        recipe = []
        for name in self.record._fields:
            if name in self.header:
                recipe.append((_HEADER, self.header.index(name)))
            elif name not in spans:
                recipe.append((_DEFAULT, self.record._field_defaults[name]))
            elif spans[name][0] == 'flag':
                recipe.append((_INT_FLAG if ints else _ONES, spans[name][1]))
            elif spans[name][0] in ('index', 'count'):
                recipe.append((_INT, spans[name][1]))
            else:
                recipe.append((_COPY, (slice(None), spans[name][1])))
        return tuple(recipe), ints

    def pack(self, header: Sequence[int], batch: int, widths: tuple[int, ...]
             ) -> tuple[np.ndarray, np.ndarray, Table, str]:
        """Return (flat buffer, (B, W) view of its rows, table, dim[1] label)."""
        packed = self._packed.get(widths)
        if packed is None:   # one lookup per message, not one for the label and one for the table
            label = self.label(widths)
            packed = self._packed[widths] = (label, self.table(label))
        label, table = packed
        offset = len(self.header)
        buf = np.empty(offset + batch * table.width)
        buf[:offset] = header
        return buf, buf[offset:].reshape(batch, table.width), table, label

    def checked_header(self, record: Any) -> list[int]:
        """Return a record's header values, each checked to be an integer in its range."""
        topic = self.topic
        out = []
        for name, low in self._header_checks:
            out.append(int_scalar(getattr(record, name), topic, name, low))
        return out

    def fill_checked(self, record: Any, header: list[int], vector: np.ndarray,
                     info: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, str]:
        """Validate a record's per-slot fields, fill and check the rows: (buffer, rows, label).

        `header` holds the checked header ints; `vector` the checked (B, k) vector field and
        `info` the reward's checked info block (B and k come from them).
        """
        batch, width = vector.shape
        topic = self.topic
        buf, rows, table, label = self.pack(header, batch, (width,))
        keys = table.keys
        for name, at in self._scalars:
            rows[keys[at]] = slot_array(getattr(record, name), batch, topic, name)
        rows[keys[self._vector_at]] = vector
        if info is not None:
            rows[keys[-1]] = info
        self.check(list(map(float, header)), rows, table)
        return buf, rows, label

    def trusted_cdr(self, record: Any) -> bytes:
        """Return the CDR of a record made by our own code (no checks)."""
        values = self._field_of(record)
        batch, width = values[self._vector_at].shape
        buf, rows, table, label = self.pack(self._header_of(record), batch, (width,))
        for key, value in zip(table.keys, values):
            rows[key] = value
        return self.cdr(buf, rows, label)

    def message(self, buf: np.ndarray, rows: np.ndarray, label: str) -> Float64MultiArray:
        """Return the Float64MultiArray of a filled buffer."""
        batch, width = rows.shape
        msg = Float64MultiArray()
        msg.layout.dim = [dimension('slot', batch, batch * width), dimension(label, width, width)]
        msg.layout.data_offset = len(self.header)
        msg.data = array.array('d', buf.tobytes())
        return msg

    def cdr(self, buf: np.ndarray, rows: np.ndarray, label: str) -> bytes:
        """Return the serialized CDR of the message() of a filled buffer, without rclpy.

        The same bytes as rclpy.serialization.serialize_message(message()), except that the
        alignment padding is zero here (Fast CDR leaves it uninitialised). The layout part is
        built once per label and B; then only the values are copied.
        """
        batch, width = rows.shape
        key = (label, batch)
        prefix = self._cdr_prefixes.get(key)
        if prefix is None:
            prefix = float64_cdr_prefix((('slot', batch, batch * width),
                                         (label, width, width)), len(self.header), buf.size)
            if len(self._cdr_prefixes) >= 256:
                self._cdr_prefixes.clear()
            self._cdr_prefixes[key] = prefix
        return prefix + buf.tobytes()

    def unpack(self, msg: Any) -> tuple[list[float], np.ndarray, Table]:
        """Check a message's layout and sizes; return (header values, (B, W) rows, table)."""
        topic = self.topic
        dims, offset = layout_dims(msg, Float64MultiArray, topic)
        if len(dims) != 2:
            raise LayoutError(topic, 'layout.dim', f'has {len(dims)} dims, expected 2 '
                                                   f'(slot, {self.label_pattern()})')
        slot_dim, field_dim = dims
        if slot_dim.label != 'slot':
            raise LayoutError(topic, 'dim[0].label', f'{slot_dim.label!r}, expected \'slot\'')
        table = self.table(field_dim.label)
        batch, width = int(slot_dim.size), int(field_dim.size)
        if width != table.width:
            raise SizeMismatchError(topic, 'dim[1].size', f'{width}, but the label '
                                                          f'{field_dim.label!r} has '
                                                          f'{table.width} columns')
        if batch < 1:
            raise SizeMismatchError(topic, 'dim[0].size', f'{batch} slots, expected >= 1')
        if int(slot_dim.stride) != batch * width or int(field_dim.stride) != width:
            raise LayoutError(topic, 'dim[].stride', f'({slot_dim.stride}, {field_dim.stride}), '
                                                     f'expected ({batch * width}, {width})')
        if offset != len(self.header):
            raise LayoutError(topic, 'layout.data_offset', f'{offset}, expected '
                                                           f'{len(self.header)} (the header '
                                                           f'{",".join(self.header)})')
        data = msg_data(msg, np.dtype(np.float64), topic)
        if data.size != offset + batch * width:
            raise SizeMismatchError(topic, 'data', f'{data.size} values, the layout needs '
                                                   f'{offset} + {batch} x {width} = '
                                                   f'{offset + batch * width}')
        return data[:offset].tolist(), data[offset:].reshape(batch, width), table

    def check(self, head: list[float], rows: np.ndarray, table: Table) -> list[int]:
        """Check the header and every row against the column kinds; return the header ints."""
        ints = header_ints(head, self.header, self.header_lows, self.topic)
        # Fast path: few numpy calls (their fixed cost dominates at these sizes); the slow
        # path names the first bad field. count_nonzero is much cheaper than .all().
        checked = rows[:, :table.real_stop]
        ok = np.count_nonzero(np.isfinite(checked)) == checked.size
        if ok and table.int_stop:
            whole = rows[:, :table.int_stop]
            good = (whole >= table.lows) & (whole <= table.highs) & (np.trunc(whole) == whole)
            ok = np.count_nonzero(good) == whole.size
        if ok and table.real_stop < table.width:
            ok = np.count_nonzero(np.isinf(rows[:, table.real_stop:])) == 0
        if not ok:
            self._diagnose(rows, table)
        return ints

    def record_of(self, header: list[int], rows: np.ndarray, table: Table) -> Any:
        """Return the record of checked rows (owning its arrays)."""
        # The integer columns come first: one numpy call converts them all (or tests the flags).
        block = rows[:, :table.int_stop].T
        ints = block.astype(np.int64, order='C') if table.ints else None
        ones = None if table.ints or not table.int_stop else block == 1.0
        args = []
        for source, at in table.recipe:
            if source == _HEADER:
                args.append(header[at])
            elif source == _INT:
                args.append(ints[at])
            elif source == _INT_FLAG:
                args.append(ints[at] == 1)
            elif source == _ONES:
                args.append(ones[at])
            elif source == _COPY:
                args.append(rows[at].copy())
            else:
                args.append(at)
        return self.record._make(args)

    def _diagnose(self, rows: np.ndarray, table: Table) -> None:
        """Raise the specific SchemaError for the first bad field (slow path)."""
        topic = self.topic
        for column, where in zip(self.columns, table.slices):
            values = rows[:, where]
            low, high, integral = _KINDS[column.kind]
            bad = np.isinf(values) if column.kind == 'maybe' else ~np.isfinite(values)
            if bad.any():
                slot, col = (int(i) for i in np.argwhere(bad)[0])
                at = f'at slot {slot}' + (f', column {col}' if column.vector else '')
                allowed = ' (only NaN = not reported is allowed)' if column.kind == 'maybe' else ''
                value = float(values[slot, col])
                raise NonFiniteError(topic, column.name, f'{value!r} {at}{allowed}')
            if column.kind == 'flag':
                bad = (values != 0.0) & (values != 1.0)
                error, what = ValueRangeError, 'is not 0 or 1'
            elif integral:
                bad = np.trunc(values) != values
                error, what = NotIntegralError, 'is not a whole number'
                if not bad.any():
                    bad = (values < low) | (values > high)
                    error, what = ValueRangeError, f'is outside [{int(low)}, {int(high)}]'
            if integral and bad.any():
                slot = int(np.flatnonzero(bad[:, 0])[0])
                value = float(values[slot, 0])
                raise error(topic, column.name, f'{value!r} at slot {slot} {what}')
        raise AssertionError('rows failed the check but no field is bad')  # pragma: no cover


STATE_SPEC = TableSpec('state', StateBatch, ('seq', 'neutral_version'), (0, -1), (
    Column('active', 'flag', False), Column('episode', 'index', False),
    Column('step', 'count', False), Column('version', 'index', False),
    Column('obs', 'real', True)))
ACTION_SPEC = TableSpec('action', ActionBatch, ('seq', 'neutral_version'), (0, -1), (
    Column('version', 'index', False), Column('actions', 'real', True)))
# The same with DRL-lim's tracking variable k as a last column (the label ends in ',k').
ACTION_K_SPEC = TableSpec('action', ActionBatch, ('seq', 'neutral_version'), (0, -1), (
    Column('version', 'index', False), Column('actions', 'real', True),
    Column('k', 'real', False)))
_REWARD_STEP = (Column('stepped', 'flag', False), Column('terminated', 'flag', False),
                Column('truncated', 'flag', False), Column('reward', 'real', False),
                Column('next_obs', 'real', True))
# Two layouts: the base info columns (every env but the Driving Game), or all INFO_FIELDS.
REWARD_SPEC = TableSpec('reward', RewardBatch, ('seq',), (0,), _REWARD_STEP + tuple(
    Column(f'info.{name}', 'maybe', False, 'info') for name in BASE_INFO_FIELDS))
REWARD_FULL_SPEC = TableSpec('reward', RewardBatch, ('seq',), (0,), _REWARD_STEP + tuple(
    Column(f'info.{name}', 'maybe', False, 'info') for name in INFO_FIELDS))
REWARD_SPECS = {len(BASE_INFO_FIELDS): REWARD_SPEC, len(INFO_FIELDS): REWARD_FULL_SPEC}
# The end of the dim[1] label that tells the layouts of a topic apart.
_K_SUFFIX = ',' + ACTION_K_SPEC.columns[-1].name
_FULL_SUFFIX = ',' + REWARD_FULL_SPEC.columns[-1].name
_STEPPED, _REWARD = REWARD_SPEC.column('stepped'), REWARD_SPEC.column('reward')


def _batch_of(value: Any, topic: str, field: str, what: str) -> np.ndarray:
    """Return a (B, k) float64 record array whose B and k are both >= 1."""
    out = float_array(value, topic, field, 2)
    if out.shape[0] < 1 or out.shape[1] < 1:
        raise SizeMismatchError(topic, field, f'shape {out.shape}, expected (B >= 1, '
                                              f'{what} >= 1)')
    return out


def _dim1_label(msg: Any) -> str:
    """Return a message's dim[1] label if it has two dims, else '' (unpack says what is wrong)."""
    dims = getattr(getattr(msg, 'layout', None), 'dim', None)
    label = getattr(dims[1], 'label', '') if dims is not None and len(dims) == 2 else ''
    return label if isinstance(label, str) else ''


def _fill_state(record: StateBatch) -> tuple[np.ndarray, np.ndarray, str]:
    """Validate a StateBatch; return its (buffer, rows, label)."""
    header = STATE_SPEC.checked_header(record)
    obs = _batch_of(record.obs, 'state', 'obs', 'obs_dim')
    return STATE_SPEC.fill_checked(record, header, obs)


def _fill_action(record: ActionBatch) -> tuple[TableSpec, np.ndarray, np.ndarray, str]:
    """Validate an ActionBatch; return its (spec, buffer, rows, label)."""
    spec = ACTION_SPEC if record.k is None else ACTION_K_SPEC
    header = spec.checked_header(record)
    actions = _batch_of(record.actions, 'action', 'actions', 'act_dim')
    buf, rows, label = spec.fill_checked(record, header, actions)
    return spec, buf, rows, label


def _check_idle_rewards(rows: np.ndarray) -> None:
    """Rewards of slots that did not step must be 0."""
    idle_with_reward = (rows[:, _STEPPED] == 0.0) & (rows[:, _REWARD] != 0.0)
    if np.count_nonzero(idle_with_reward):
        slot = int(np.flatnonzero(idle_with_reward)[0])
        value = float(rows[slot, _REWARD])
        raise ValueRangeError('reward', 'reward', f'{value!r} at slot {slot}, which did not step '
                                                  f'(must be 0)')


def _fill_reward(record: RewardBatch) -> tuple[TableSpec, np.ndarray, np.ndarray, str]:
    """Validate a RewardBatch; return its (spec, buffer, rows, label)."""
    topic = 'reward'
    header = REWARD_SPEC.checked_header(record)
    next_obs = _batch_of(record.next_obs, topic, 'next_obs', 'obs_dim')
    batch = next_obs.shape[0]
    info = float_array(record.info, topic, 'info', 2)
    spec = REWARD_SPECS.get(info.shape[1]) if info.shape[0] == batch else None
    if spec is None:
        raise SizeMismatchError(topic, 'info', f'shape {info.shape}, expected ({batch}, '
                                               f'{len(BASE_INFO_FIELDS)}) or ({batch}, '
                                               f'{len(INFO_FIELDS)}) (B, the base or all '
                                               f'INFO_FIELDS)')
    buf, rows, label = spec.fill_checked(record, header, next_obs, info)
    _check_idle_rewards(rows)
    return spec, buf, rows, label


def encode_state(record: StateBatch) -> Float64MultiArray:
    """Encode a StateBatch as the 'state' Float64MultiArray."""
    return STATE_SPEC.message(*_fill_state(record))


def encode_state_cdr(record: StateBatch) -> bytes:
    """Encode a StateBatch as the serialized CDR of its 'state' message (no rclpy)."""
    return STATE_SPEC.cdr(*_fill_state(record))


def decode_state(msg: Any) -> StateBatch:
    """Decode and validate a 'state' Float64MultiArray."""
    head, rows, table = STATE_SPEC.unpack(msg)
    return STATE_SPEC.record_of(STATE_SPEC.check(head, rows, table), rows, table)


def encode_action(record: ActionBatch) -> Float64MultiArray:
    """Encode an ActionBatch as the 'action' Float64MultiArray."""
    spec, *filled = _fill_action(record)
    return spec.message(*filled)


def encode_action_cdr(record: ActionBatch) -> bytes:
    """Encode an ActionBatch as the serialized CDR of its 'action' message (no rclpy)."""
    spec, *filled = _fill_action(record)
    return spec.cdr(*filled)


def decode_action(msg: Any) -> ActionBatch:
    """Decode and validate an 'action' Float64MultiArray (with DRL-lim's k or without)."""
    spec = ACTION_K_SPEC if _dim1_label(msg).endswith(_K_SUFFIX) else ACTION_SPEC
    head, rows, table = spec.unpack(msg)
    return spec.record_of(spec.check(head, rows, table), rows, table)


def encode_reward(record: RewardBatch) -> Float64MultiArray:
    """Encode a RewardBatch as the 'reward' Float64MultiArray."""
    spec, *filled = _fill_reward(record)
    return spec.message(*filled)


def encode_reward_cdr(record: RewardBatch) -> bytes:
    """Encode a RewardBatch as the serialized CDR of its 'reward' message (no rclpy)."""
    spec, *filled = _fill_reward(record)
    return spec.cdr(*filled)


def decode_reward(msg: Any) -> RewardBatch:
    """Decode and validate a 'reward' Float64MultiArray (either layout)."""
    spec = REWARD_FULL_SPEC if _dim1_label(msg).endswith(_FULL_SUFFIX) else REWARD_SPEC
    head, rows, table = spec.unpack(msg)
    header = spec.check(head, rows, table)
    _check_idle_rewards(rows)
    return spec.record_of(header, rows, table)


def trusted_state_cdr(record: StateBatch) -> bytes:
    """Return the CDR of a StateBatch made by our own code (no checks)."""
    return STATE_SPEC.trusted_cdr(record)


def trusted_action_cdr(record: ActionBatch) -> bytes:
    """Return the CDR of an ActionBatch made by our own code (no checks)."""
    return (ACTION_SPEC if record.k is None else ACTION_K_SPEC).trusted_cdr(record)


def trusted_reward_cdr(record: RewardBatch) -> bytes:
    """Return the CDR of a RewardBatch made by our own code (no checks)."""
    return REWARD_SPECS[record.info.shape[1]].trusted_cdr(record)


def field_label(topic: str, *widths: int) -> str:
    """Return the dim[1] label of a table topic for its vector widths (state: obs_dim)."""
    spec = {'state': STATE_SPEC, 'action': ACTION_SPEC, 'reward': REWARD_SPEC}[topic]
    return spec.label(tuple(widths))
