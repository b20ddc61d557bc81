"""Encode, decode and validate every record as a std_msgs message (see README.md for layouts).

Each `encode_X(record)` validates the record and returns a new std_msgs message; each
`decode_X(msg)` validates everything about the message and returns the record, or raises a
`SchemaError` subclass whose text names the topic, the field and what is wrong. The same
checks run on both sides, so an encoder never emits what a decoder would refuse.

Decoders accept rclpy messages and also the duck-typed messages other readers produce
(rosbags, mcap_ros2: `data` as numpy array, list or bytes), so recorded bags decode the same
way. Decoded records own their arrays (nothing aliases the message buffer).
"""

from __future__ import annotations

import array
import json
import math
import operator
import re
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load as _st_load
from safetensors.numpy import save as _st_save
from std_msgs.msg import (Float64MultiArray, Int64MultiArray, MultiArrayDimension, String,
                          UInt8MultiArray)

from msg_schemas.records import (BASE_INFO_FIELDS, CONTEXT_FIELDS, CONTEXT_PROBS, CONTEXT_SCALE,
                                 INFO_FIELDS, ActionBatch, CollectRequest, EpisodeRecord,
                                 IQLRequest, MetricsRecord, RewardBatch, ShutdownNotice,
                                 StateBatch)

# Integers carried in float64 must be exactly representable.
MAX_EXACT_INT = 2 ** 53
# Label of the single dim of every UInt8MultiArray (weights, episodes).
SAFETENSORS_LABEL = 'safetensors'
# safetensors metadata 'schema' of an EpisodeRecord blob.
EPISODE_SCHEMA = 'mixcvar_ros/EpisodeRecord/1'
EPISODE_TENSORS = ('observations', 'actions', 'rewards', 'final_observation')
EPISODE_SCALARS = ('slot', 'episode', 'version', 'neutral_version')
# A safetensors header longer than this is garbage, not a header (safetensors' own limit).
MAX_HEADER_BYTES = 100_000_000


# ----------------------------------------------------------------------------- errors

class SchemaError(ValueError):
    """A record or message does not follow its schema; the text names topic, field, problem."""

    def __init__(self, topic: str, field: str, detail: str) -> None:
        """Keep the parts and format them as 'topic: field: detail'."""
        super().__init__(f'{topic}: {field}: {detail}')
        self.topic = topic
        self.field = field
        self.detail = detail

    def __reduce__(self):
        """Pickle through the three parts (the default would pass the formatted text)."""
        return type(self), (self.topic, self.field, self.detail)


class MessageTypeError(SchemaError):
    """The message is not of the topic's std_msgs type (or not a message at all)."""


class LayoutError(SchemaError):
    """MultiArrayLayout is wrong: dim count, labels, strides or data_offset."""


class SizeMismatchError(SchemaError):
    """Sizes disagree: data length vs layout, or array shapes within a record."""


class DTypeError(SchemaError):
    """An array or value has the wrong element type."""


class NonFiniteError(SchemaError):
    """NaN or inf where the schema requires finite values."""


class NotIntegralError(SchemaError):
    """An integer field carried as float64 is not a whole number."""


class ValueRangeError(SchemaError):
    """A value is outside its domain (negative seq, flag not 0/1, episodes < 1, ...)."""


class PayloadError(SchemaError):
    """Bytes that are not a valid safetensors payload of the expected kind (garbage bytes)."""


# ----------------------------------------------------------------------------- helpers

def _int_scalar(value: Any, topic: str, field: str, low: int, high: int = MAX_EXACT_INT) -> int:
    """Return value as int if it is an integer in [low, high]; else the specific SchemaError."""
    if isinstance(value, (float, np.floating)):
        raise DTypeError(topic, field, f'must be an integer, got float {value!r}')
    try:
        number = operator.index(value)
    except TypeError:
        raise DTypeError(topic, field, f'must be an integer, got {type(value).__name__}') from None
    if not low <= number <= high:
        raise ValueRangeError(topic, field, f'{number} is outside [{low}, {high}]')
    return number


def _header_ints(values: list[float], names: Sequence[str], lows: Sequence[int],
                 topic: str) -> list[int]:
    """Check float64-carried per-message integers; return them as ints."""
    out = []
    for value, name, low in zip(values, names, lows):
        if not math.isfinite(value):
            raise NonFiniteError(topic, name, f'is {value!r}')
        if not value.is_integer():
            raise NotIntegralError(topic, name, f'{value!r} is not a whole number')
        if not low <= value <= MAX_EXACT_INT:
            raise ValueRangeError(topic, name, f'{int(value)} is outside [{low}, {MAX_EXACT_INT}]')
        out.append(int(value))
    return out


def _check_finite(values: np.ndarray, name: str, topic: str) -> None:
    """Raise NonFiniteError naming the index of the first NaN/inf."""
    if not np.isfinite(values).all():
        index = np.argwhere(~np.isfinite(values))[0]
        raise NonFiniteError(topic, name, f'{float(values[tuple(index)])!r} at index '
                                          f'{tuple(int(i) for i in index)}')


def _float_array(value: Any, topic: str, field: str, ndim: int) -> np.ndarray:
    """Return value as a float64 array of ndim dimensions (DTypeError / SizeMismatchError)."""
    try:
        out = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DTypeError(topic, field, f'is not a float array: {exc}') from None
    if out.ndim != ndim:
        raise SizeMismatchError(topic, field, f'must have {ndim} dimension(s), got shape '
                                              f'{out.shape}')
    return out


def _slot_array(value: Any, batch: int, topic: str, field: str) -> np.ndarray:
    """Return a (B,) per-slot array as float64 (values are checked later, as on decode)."""
    out = np.asarray(value)
    if out.dtype.kind not in 'biuf':
        raise DTypeError(topic, field, f'must be numeric or bool, got dtype {out.dtype}')
    if out.shape != (batch,):
        raise SizeMismatchError(topic, field, f'must have shape ({batch},), got {out.shape}')
    return out


_TYPECODES = {np.dtype(np.float64): ('d',), np.dtype(np.int64): ('q', 'l'),
              np.dtype(np.uint8): ('B',)}


def _msg_data(msg: Any, dtype: np.dtype, topic: str) -> np.ndarray:
    """Return msg.data as a 1-D array of dtype without copying where possible."""
    try:
        data = msg.data
    except AttributeError:
        raise MessageTypeError(topic, 'data', f'{type(msg).__name__} has no data field') from None
    if isinstance(data, array.array):
        if data.typecode not in _TYPECODES[dtype] or data.itemsize != dtype.itemsize:
            raise DTypeError(topic, 'data', f"array typecode {data.typecode!r}, expected "
                                            f"{_TYPECODES[dtype][0]!r}")
        return np.frombuffer(data, dtype)
    if isinstance(data, (bytes, bytearray, memoryview)):
        if dtype != np.uint8:
            raise DTypeError(topic, 'data', f'bytes where {dtype} values were expected')
        return np.frombuffer(data, np.uint8)
    out = np.asarray(data)
    if out.size == 0:
        return out.astype(dtype).ravel()
    if out.ndim != 1:
        raise SizeMismatchError(topic, 'data', f'must be 1-D, got shape {out.shape}')
    if out.dtype != dtype:
        safe = (np.can_cast(out.dtype, dtype, 'safe') or (dtype == np.float64
                                                          and out.dtype.kind in 'iu'))
        if out.dtype.kind == 'b' or not safe:
            raise DTypeError(topic, 'data', f'dtype {out.dtype}, expected {dtype}')
        out = out.astype(dtype)
    return out


_MESSAGE_CLASSES = (Float64MultiArray, Int64MultiArray, UInt8MultiArray)


def _dims(msg: Any, expected: type, topic: str) -> tuple[list[Any], int]:
    """Return (layout.dim, layout.data_offset); MessageTypeError for another message type."""
    if isinstance(msg, _MESSAGE_CLASSES) and not isinstance(msg, expected):
        raise MessageTypeError(topic, 'message', f'is {type(msg).__name__}, expected '
                                                 f'std_msgs/{expected.__name__}')
    try:
        return list(msg.layout.dim), int(msg.layout.data_offset)
    except (AttributeError, TypeError):
        raise MessageTypeError(topic, 'layout', f'{type(msg).__name__} has no '
                                                f'MultiArrayLayout') from None


def _dim(label: str, size: int, stride: int) -> MultiArrayDimension:
    """Build one MultiArrayDimension."""
    return MultiArrayDimension(label=label, size=size, stride=stride)


# ------------------------------------------------------------ Float64MultiArray tables

_FIELD_RE = re.compile(r'([A-Za-z_][A-Za-z0-9_.]*)(?:\[([1-9][0-9]*)\])?')
# Column kinds: their [low, high] and whether they must be whole numbers. 'maybe' columns
# (info) may hold NaN but not inf. Integer kinds come first in a table, 'maybe' last.
_KINDS = {'flag': (0.0, 1.0, True), 'index': (-1.0, MAX_EXACT_INT, True),
          'count': (0.0, MAX_EXACT_INT, True), 'real': (-math.inf, math.inf, False),
          'maybe': (-math.inf, math.inf, False)}


class _Column(NamedTuple):
    """One field of a table row: a scalar column or a vector of columns."""

    name: str
    kind: str
    vector: bool


class _Table(NamedTuple):
    """Geometry of one parsed dim[1] label, with the bounds used to check the rows."""

    slices: tuple[slice, ...]   # per field, its columns
    width: int                  # W, columns per row
    int_stop: int               # columns [0, int_stop) hold integers / flags
    real_stop: int              # columns [real_stop, W) may hold NaN (not inf)
    lows: np.ndarray            # (int_stop,) lower bounds of the integer columns
    highs: np.ndarray           # (int_stop,) upper bounds


class _TableSpec:
    """Layout of a per-slot Float64MultiArray record.

    dim[0]: label 'slot', size B, stride B*W. dim[1]: label '<header>|<fields>', size W,
    stride W. data_offset = number of header values; data = header, then B rows of W
    columns (row-major). Fields are 'name' (one column) or 'name[k]' (k columns).
    """

    def __init__(self, topic: str, header: tuple[str, ...], columns: tuple[_Column, ...]) -> None:
        """Record the topic, the header names and the row's fields."""
        kinds = [_KINDS[c.kind][2] for c in columns]
        assert kinds == sorted(kinds, reverse=True), 'integer columns must come first'
        assert [c.kind == 'maybe' for c in columns] == sorted(c.kind == 'maybe' for c in columns)
        self.topic = topic
        self.header = header
        self.columns = columns
        self._labels: dict[tuple[int, ...], str] = {}
        self._tables: dict[str, _Table] = {}
        self._cdr_prefixes: dict[tuple[str, int], bytes] = {}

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

    def table(self, label: str) -> _Table:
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
            start += width
            low, high, integral = _KINDS[column.kind]
            if integral:
                int_stop = start
                lows += [low] * width
                highs += [high] * width
            if column.kind != 'maybe':
                real_stop = start
        table = _Table(tuple(slices), start, int_stop, real_stop,
                       np.array(lows, dtype=np.float64), np.array(highs, dtype=np.float64))
        if len(self._tables) >= 256:
            self._tables.clear()
        self._tables[label] = table
        return table

    def pack(self, header: Sequence[int], batch: int, widths: tuple[int, ...]
             ) -> tuple[np.ndarray, np.ndarray, _Table, str]:
        """Return (flat buffer, (B, W) view of its rows, table, dim[1] label)."""
        label = self.label(widths)
        table = self.table(label)
        offset = len(self.header)
        buf = np.empty(offset + batch * table.width)
        buf[:offset] = header
        return buf, buf[offset:].reshape(batch, table.width), table, label

    def message(self, buf: np.ndarray, rows: np.ndarray, label: str) -> Float64MultiArray:
        """Return the Float64MultiArray of a filled buffer."""
        batch, width = rows.shape
        msg = Float64MultiArray()
        msg.layout.dim = [_dim('slot', batch, batch * width), _dim(label, width, width)]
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
            prefix = _float64_cdr_prefix((('slot', batch, batch * width),
                                          (label, width, width)), len(self.header), buf.size)
            if len(self._cdr_prefixes) >= 256:
                self._cdr_prefixes.clear()
            self._cdr_prefixes[key] = prefix
        return prefix + buf.tobytes()

    def unpack(self, msg: Any) -> tuple[list[float], np.ndarray, _Table]:
        """Check a message's layout and sizes; return (header values, (B, W) rows, table)."""
        topic = self.topic
        dims, offset = _dims(msg, Float64MultiArray, topic)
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
        data = _msg_data(msg, np.dtype(np.float64), topic)
        if data.size != offset + batch * width:
            raise SizeMismatchError(topic, 'data', f'{data.size} values, the layout needs '
                                                   f'{offset} + {batch} x {width} = '
                                                   f'{offset + batch * width}')
        return data[:offset].tolist(), data[offset:].reshape(batch, width), table

    def check(self, head: list[float], lows: Sequence[int], rows: np.ndarray,
              table: _Table) -> list[int]:
        """Check the header and every row against the column kinds; return the header ints."""
        ints = _header_ints(head, self.header, lows, self.topic)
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

    def _diagnose(self, rows: np.ndarray, table: _Table) -> None:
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


def _float64_cdr_prefix(dims: Sequence[tuple[str, int, int]], data_offset: int,
                        values: int) -> bytes:
    """Return the CDR of a Float64MultiArray up to its first value (plain CDR, little-endian).

    Encapsulation 00 01 00 00; then, aligned relative to the byte after it: the dim sequence
    (u32 count; per dim a string as u32 length with the NUL, the bytes, NUL; u32 size, u32
    stride), u32 data_offset, u32 value count, and padding to 8 before the float64 values.
    """
    out = bytearray(b'\x00\x01\x00\x00')

    def align(n: int) -> None:
        out.extend(b'\x00' * ((-(len(out) - 4)) % n))

    out += len(dims).to_bytes(4, 'little')
    for label, size, stride in dims:
        text = label.encode('utf-8') + b'\x00'
        align(4)
        out += len(text).to_bytes(4, 'little') + text
        align(4)
        out += size.to_bytes(4, 'little') + stride.to_bytes(4, 'little')
    align(4)
    out += data_offset.to_bytes(4, 'little') + values.to_bytes(4, 'little')
    if values:
        align(8)
    return bytes(out)


def _batch_of(value: Any, topic: str, field: str, what: str) -> tuple[np.ndarray, int, int]:
    """Return a (B, k) float64 record array and its B and k (both >= 1)."""
    out = _float_array(value, topic, field, 2)
    batch, width = out.shape
    if batch < 1 or width < 1:
        raise SizeMismatchError(topic, field, f'shape {out.shape}, expected (B >= 1, '
                                              f'{what} >= 1)')
    return out, batch, width


_STATE = _TableSpec('state', ('seq', 'neutral_version'), (
    _Column('active', 'flag', False), _Column('episode', 'index', False),
    _Column('step', 'count', False), _Column('version', 'index', False),
    _Column('obs', 'real', True)))
_ACTION = _TableSpec('action', ('seq', 'neutral_version'), (
    _Column('version', 'index', False), _Column('actions', 'real', True)))
# The same with DRL-lim's tracking variable k as a last column (the label ends in ',k').
_ACTION_K = _TableSpec('action', ('seq', 'neutral_version'), (
    _Column('version', 'index', False), _Column('actions', 'real', True),
    _Column('k', 'real', False)))
_REWARD_STEP = (_Column('stepped', 'flag', False), _Column('terminated', 'flag', False),
                _Column('truncated', 'flag', False), _Column('reward', 'real', False),
                _Column('next_obs', 'real', True))
# Two layouts: the base info columns (every env but the Driving Game), or all INFO_FIELDS.
_REWARD = _TableSpec('reward', ('seq',), _REWARD_STEP + tuple(
    _Column(f'info.{name}', 'maybe', False) for name in BASE_INFO_FIELDS))
_REWARD_FULL = _TableSpec('reward', ('seq',), _REWARD_STEP + tuple(
    _Column(f'info.{name}', 'maybe', False) for name in INFO_FIELDS))
_REWARD_SPECS = {len(BASE_INFO_FIELDS): _REWARD, len(INFO_FIELDS): _REWARD_FULL}
_STATE_SCALARS = ('active', 'episode', 'step', 'version')
_REWARD_SCALARS = ('stepped', 'terminated', 'truncated', 'reward')


def _fill_state(record: StateBatch) -> tuple[np.ndarray, np.ndarray, str]:
    """Validate a StateBatch; return its (buffer, rows, label)."""
    topic = 'state'
    seq = _int_scalar(record.seq, topic, 'seq', 0)
    neutral = _int_scalar(record.neutral_version, topic, 'neutral_version', -1)
    obs, batch, obs_dim = _batch_of(record.obs, topic, 'obs', 'obs_dim')
    columns = [_slot_array(getattr(record, name), batch, topic, name) for name in _STATE_SCALARS]
    buf, rows, table, label = _STATE.pack((seq, neutral), batch, (obs_dim,))
    for col, values in enumerate(columns):
        rows[:, col] = values
    rows[:, 4:] = obs
    _STATE.check([float(seq), float(neutral)], (0, -1), rows, table)
    return buf, rows, label


def encode_state(record: StateBatch) -> Float64MultiArray:
    """Encode a StateBatch as the 'state' Float64MultiArray."""
    return _STATE.message(*_fill_state(record))


def encode_state_cdr(record: StateBatch) -> bytes:
    """Encode a StateBatch as the serialized CDR of its 'state' message (no rclpy)."""
    return _STATE.cdr(*_fill_state(record))


def _state_record(seq: int, neutral: int, rows: np.ndarray, table: _Table) -> StateBatch:
    """Return the StateBatch of checked rows (owning its arrays)."""
    ints = rows[:, :table.int_stop].T.astype(np.int64, order='C')
    return StateBatch(seq=seq, active=ints[0] == 1, episode=ints[1], step=ints[2],
                      version=ints[3], neutral_version=neutral,
                      obs=rows[:, table.slices[4]].copy())


def decode_state(msg: Any) -> StateBatch:
    """Decode and validate a 'state' Float64MultiArray."""
    head, rows, table = _STATE.unpack(msg)
    seq, neutral = _STATE.check(head, (0, -1), rows, table)
    return _state_record(seq, neutral, rows, table)


def _fill_action(record: ActionBatch) -> tuple[_TableSpec, np.ndarray, np.ndarray, str]:
    """Validate an ActionBatch; return its (spec, buffer, rows, label)."""
    topic = 'action'
    seq = _int_scalar(record.seq, topic, 'seq', 0)
    neutral = _int_scalar(record.neutral_version, topic, 'neutral_version', -1)
    actions, batch, act_dim = _batch_of(record.actions, topic, 'actions', 'act_dim')
    version = _slot_array(record.version, batch, topic, 'version')
    spec = _ACTION if record.k is None else _ACTION_K
    buf, rows, table, label = spec.pack((seq, neutral), batch, (act_dim,))
    rows[:, 0] = version
    rows[:, 1:1 + act_dim] = actions
    if record.k is not None:
        rows[:, -1] = _slot_array(record.k, batch, topic, 'k')
    spec.check([float(seq), float(neutral)], (0, -1), rows, table)
    return spec, buf, rows, label


def encode_action(record: ActionBatch) -> Float64MultiArray:
    """Encode an ActionBatch as the 'action' Float64MultiArray."""
    spec, *filled = _fill_action(record)
    return spec.message(*filled)


def encode_action_cdr(record: ActionBatch) -> bytes:
    """Encode an ActionBatch as the serialized CDR of its 'action' message (no rclpy)."""
    spec, *filled = _fill_action(record)
    return spec.cdr(*filled)


def _action_record(seq: int, neutral: int, rows: np.ndarray, table: _Table) -> ActionBatch:
    """Return the ActionBatch of checked rows (owning its arrays)."""
    with_k = len(table.slices) == 3
    return ActionBatch(seq=seq, version=rows[:, 0].astype(np.int64),
                       neutral_version=neutral, actions=rows[:, table.slices[1]].copy(),
                       k=rows[:, table.slices[2].start].copy() if with_k else None)


def _action_spec(msg: Any) -> _TableSpec:
    """Return the action spec a message's dim[1] label names (with k or without)."""
    dims = getattr(getattr(msg, 'layout', None), 'dim', None)
    label = getattr(dims[1], 'label', '') if dims is not None and len(dims) == 2 else ''
    return _ACTION_K if isinstance(label, str) and label.endswith(',k') else _ACTION


def decode_action(msg: Any) -> ActionBatch:
    """Decode and validate an 'action' Float64MultiArray."""
    spec = _action_spec(msg)
    head, rows, table = spec.unpack(msg)
    seq, neutral = spec.check(head, (0, -1), rows, table)
    return _action_record(seq, neutral, rows, table)


def _check_idle_rewards(rows: np.ndarray) -> None:
    """Rewards of slots that did not step must be 0."""
    idle_with_reward = (rows[:, 0] == 0.0) & (rows[:, 3] != 0.0)
    if np.count_nonzero(idle_with_reward):
        slot = int(np.flatnonzero(idle_with_reward)[0])
        value = float(rows[slot, 3])
        raise ValueRangeError('reward', 'reward', f'{value!r} at slot {slot}, which did not step '
                                                  f'(must be 0)')


def _fill_reward(record: RewardBatch) -> tuple[np.ndarray, np.ndarray, str]:
    """Validate a RewardBatch; return its (buffer, rows, label)."""
    topic = 'reward'
    seq = _int_scalar(record.seq, topic, 'seq', 0)
    next_obs, batch, obs_dim = _batch_of(record.next_obs, topic, 'next_obs', 'obs_dim')
    info = _float_array(record.info, topic, 'info', 2)
    spec = _REWARD_SPECS.get(info.shape[1]) if info.shape[0] == batch else None
    if spec is None:
        raise SizeMismatchError(topic, 'info', f'shape {info.shape}, expected ({batch}, '
                                               f'{len(BASE_INFO_FIELDS)}) or ({batch}, '
                                               f'{len(INFO_FIELDS)}) (B, the base or all '
                                               f'INFO_FIELDS)')
    columns = [_slot_array(getattr(record, name), batch, topic, name) for name in _REWARD_SCALARS]
    buf, rows, table, label = spec.pack((seq,), batch, (obs_dim,))
    for col, values in enumerate(columns):
        rows[:, col] = values
    rows[:, 4:4 + obs_dim] = next_obs
    rows[:, 4 + obs_dim:] = info
    spec.check([float(seq)], (0,), rows, table)
    _check_idle_rewards(rows)
    return spec, buf, rows, label


def encode_reward(record: RewardBatch) -> Float64MultiArray:
    """Encode a RewardBatch as the 'reward' Float64MultiArray."""
    spec, *filled = _fill_reward(record)
    return spec.message(*filled)


def encode_reward_cdr(record: RewardBatch) -> bytes:
    """Encode a RewardBatch as the serialized CDR of its 'reward' message (no rclpy)."""
    spec, *filled = _fill_reward(record)
    return spec.cdr(*filled)


def _reward_spec(msg: Any) -> _TableSpec:
    """Return the reward layout a message's dim[1] label names (base or all info columns)."""
    dims = getattr(getattr(msg, 'layout', None), 'dim', None)
    label = getattr(dims[1], 'label', '') if dims is not None and len(dims) == 2 else ''
    full = isinstance(label, str) and label.endswith(f',info.{INFO_FIELDS[-1]}')
    return _REWARD_FULL if full else _REWARD


def decode_reward(msg: Any) -> RewardBatch:
    """Decode and validate a 'reward' Float64MultiArray (either layout)."""
    spec = _reward_spec(msg)
    head, rows, table = spec.unpack(msg)
    (seq,) = spec.check(head, (0,), rows, table)
    _check_idle_rewards(rows)
    return _reward_record(seq, rows, table)


def _reward_record(seq: int, rows: np.ndarray, table: _Table) -> RewardBatch:
    """Return the RewardBatch of checked rows (owning its arrays)."""
    flags = rows[:, :3].T == 1.0
    return RewardBatch(seq=seq, stepped=flags[0], reward=rows[:, 3].copy(),
                       terminated=flags[1], truncated=flags[2],
                       next_obs=rows[:, table.slices[4]].copy(),
                       info=rows[:, table.real_stop:].copy())


def trusted_state_cdr(record: StateBatch) -> bytes:
    """Return the CDR of a StateBatch made by our own code (no checks)."""
    batch, obs_dim = record.obs.shape
    buf, rows, _, label = _STATE.pack((record.seq, record.neutral_version), batch, (obs_dim,))
    rows[:, 0] = record.active
    rows[:, 1] = record.episode
    rows[:, 2] = record.step
    rows[:, 3] = record.version
    rows[:, 4:] = record.obs
    return _STATE.cdr(buf, rows, label)


def trusted_action_cdr(record: ActionBatch) -> bytes:
    """Return the CDR of an ActionBatch made by our own code (no checks)."""
    batch, act_dim = record.actions.shape
    spec = _ACTION if record.k is None else _ACTION_K
    buf, rows, _, label = spec.pack((record.seq, record.neutral_version), batch, (act_dim,))
    rows[:, 0] = record.version
    rows[:, 1:1 + act_dim] = record.actions
    if record.k is not None:
        rows[:, -1] = record.k
    return spec.cdr(buf, rows, label)


def trusted_reward_cdr(record: RewardBatch) -> bytes:
    """Return the CDR of a RewardBatch made by our own code (no checks)."""
    batch, obs_dim = record.next_obs.shape
    spec = _REWARD_SPECS[record.info.shape[1]]
    buf, rows, _, label = spec.pack((record.seq,), batch, (obs_dim,))
    rows[:, 0] = record.stepped
    rows[:, 1] = record.terminated
    rows[:, 2] = record.truncated
    rows[:, 3] = record.reward
    rows[:, 4:4 + obs_dim] = record.next_obs
    rows[:, 4 + obs_dim:] = record.info
    return spec.cdr(buf, rows, label)


# ------------------------------------------------------------ Int64MultiArray requests

class _RequestSpec(NamedTuple):
    """Layout of a fixed-field Int64MultiArray: one dim labelled with the field names.

    Fields after the first `required` ones came in later versions: a message of an older
    layout (its label lists only the first fields) decodes with their defaults.
    """

    topic: str
    record: type
    lows: tuple[int, ...]
    highs: tuple[int, ...]
    required: int

    @property
    def names(self) -> tuple[str, ...]:
        """Return the integer fields, in order (later fields of the record travel elsewhere)."""
        return self.record._fields[:len(self.lows)]

    @property
    def label(self) -> str:
        """Return the dim[0] label: the integer field names, comma-separated."""
        return ','.join(self.names)

    def fields_of(self, label: str) -> int:
        """Return how many fields a label names (a layout of this version or an older one)."""
        names = self.names
        for count in range(len(names), self.required - 1, -1):
            if label == ','.join(names[:count]):
                return count
        return 0


_MAX = 2 ** 63 - 1
_COLLECT = _RequestSpec('collect', CollectRequest, (0, -1, -1, 1, 0, 0),
                        (_MAX, _MAX, _MAX, _MAX, _MAX, 1), 4)
_IQL = _RequestSpec('iql_request', IQLRequest, (0, 0, 0, 0), (_MAX,) * 4, 3)


def _encode_request(spec: _RequestSpec, record: NamedTuple) -> Int64MultiArray:
    """Validate and encode a request record."""
    values = [_int_scalar(value, spec.topic, name, low, high) for value, name, low, high
              in zip(record, spec.names, spec.lows, spec.highs)]
    msg = Int64MultiArray()
    msg.layout.dim = [_dim(spec.label, len(values), len(values))]
    msg.layout.data_offset = 0
    msg.data = array.array('q', values)
    return msg


def _decode_request(spec: _RequestSpec, msg: Any) -> Any:
    """Check and decode a request message (of this layout or an older one)."""
    topic = spec.topic
    dims, offset = _dims(msg, Int64MultiArray, topic)
    if len(dims) != 1:
        raise LayoutError(topic, 'layout.dim', f'has {len(dims)} dims, expected 1 '
                                               f'({spec.label!r})')
    count = spec.fields_of(dims[0].label)
    if not count:
        raise LayoutError(topic, 'dim[0].label', f'{dims[0].label!r}, expected {spec.label!r}')
    if int(dims[0].size) != count or int(dims[0].stride) != count:
        raise SizeMismatchError(topic, 'dim[0].size', f'size {dims[0].size} stride '
                                                      f'{dims[0].stride}, expected {count}')
    if offset != 0:
        raise LayoutError(topic, 'layout.data_offset', f'{offset}, expected 0')
    data = _msg_data(msg, np.dtype(np.int64), topic)
    if data.size != count:
        raise SizeMismatchError(topic, 'data', f'{data.size} values, expected {count}')
    values = [_int_scalar(value, topic, name, low, high) for value, name, low, high
              in zip(data.tolist(), spec.names, spec.lows, spec.highs)]
    return spec.record(*values)


_CONTEXT_LABEL = 'context|' + ','.join(CONTEXT_FIELDS)


def _check_contexts(contexts: Any, episodes: int) -> np.ndarray:
    """Return the (episodes, 6) int64 contexts, or the SchemaError naming the bad one."""
    topic, width = 'collect', len(CONTEXT_FIELDS)
    array_ = np.asarray(contexts)
    if array_.dtype.kind not in 'iu':
        raise DTypeError(topic, 'contexts', f'must be integers, got dtype {array_.dtype}')
    if array_.shape != (episodes, width):
        raise SizeMismatchError(topic, 'contexts', f'shape {array_.shape}, expected '
                                                   f'({episodes}, {width}): one row of '
                                                   f'{",".join(CONTEXT_FIELDS)} per episode')
    rows = array_.astype(np.int64)
    negative = np.argwhere(rows < 0)
    if negative.size:
        i, j = negative[0]
        raise ValueRangeError(topic, f'contexts[{i}].{CONTEXT_FIELDS[j]}',
                              f'{int(rows[i, j])} is negative')
    tag, length = rows[:, CONTEXT_PROBS], rows[:, CONTEXT_PROBS + 1]
    bad = np.flatnonzero(tag >= 2 ** 31)
    if bad.size:
        raise ValueRangeError(topic, f'contexts[{int(bad[0])}].tag',
                              f'{int(tag[bad[0]])} is outside [0, 2**31)')
    bad = np.flatnonzero((length % 100 != 0) | (length > 3_600_000))
    if bad.size:
        raise ValueRangeError(topic, f'contexts[{int(bad[0])}].episode_len_ms',
                              f'{int(length[bad[0]])} is not a multiple of 100 ms (the sim step) '
                              f'in [0, 3600000]')
    sums = rows[:, :CONTEXT_PROBS].sum(axis=1)
    wrong = np.flatnonzero(sums != CONTEXT_SCALE)
    if wrong.size:
        i = int(wrong[0])
        raise ValueRangeError(topic, f'contexts[{i}]', f'leader probabilities sum to '
                                                       f'{int(sums[i])} parts per 1e9, not '
                                                       f'{CONTEXT_SCALE} (1.0)')
    return rows


def encode_collect(record: CollectRequest) -> Int64MultiArray:
    """Encode a CollectRequest as the 'collect' Int64MultiArray (with its contexts, if any)."""
    msg = _encode_request(_COLLECT, record)
    if record.contexts is not None:
        rows = _check_contexts(record.contexts, record.episodes)
        msg.layout.dim = list(msg.layout.dim) + [
            _dim(_CONTEXT_LABEL, rows.shape[0], rows.shape[1])]
        msg.data = array.array('q', msg.data.tobytes() + rows.tobytes())
    return msg


def decode_collect(msg: Any) -> CollectRequest:
    """Decode and validate a 'collect' Int64MultiArray (with or without per-episode contexts)."""
    dims, _ = _dims(msg, Int64MultiArray, 'collect')
    if len(dims) != 2:
        return _decode_request(_COLLECT, msg)
    context_dim = dims[1]
    if context_dim.label != _CONTEXT_LABEL:
        raise LayoutError('collect', 'dim[1].label', f'{context_dim.label!r}, expected '
                                                     f'{_CONTEXT_LABEL!r}')
    rows, width = int(context_dim.size), int(context_dim.stride)
    if width != len(CONTEXT_FIELDS):
        raise SizeMismatchError('collect', 'dim[1].stride', f'{width}, expected '
                                                            f'{len(CONTEXT_FIELDS)}')
    data = _msg_data(msg, np.dtype(np.int64), 'collect')
    head = int(dims[0].size)
    if data.size != head + rows * width:
        raise SizeMismatchError('collect', 'data', f'{data.size} values, the layout needs '
                                                   f'{head} + {rows} x {width}')
    header = Int64MultiArray()
    header.layout.dim = [dims[0]]
    header.data = array.array('q', data[:head].tobytes())
    record = _decode_request(_COLLECT, header)
    contexts = _check_contexts(data[head:].reshape(rows, width), record.episodes)
    return record._replace(contexts=contexts.copy())


def encode_iql_request(record: IQLRequest) -> Int64MultiArray:
    """Encode an IQLRequest as the 'iql_request' Int64MultiArray."""
    return _encode_request(_IQL, record)


def decode_iql_request(msg: Any) -> IQLRequest:
    """Decode and validate an 'iql_request' Int64MultiArray."""
    return _decode_request(_IQL, msg)


# ------------------------------------------------------------ metrics (DiagnosticArray)

METRICS_STATUS = 'mixcvar_ros/metrics'


def encode_metrics(record: MetricsRecord) -> Any:
    """Encode a metrics row as a DiagnosticArray of one status whose values are the columns.

    DiagnosticStatus name 'mixcvar_ros/metrics', hardware_id the run (record.source),
    message 'update <n>', one KeyValue per column with the number as text (repr: exact;
    'nan' where the run has no value), which PlotJuggler and rqt plot by key.
    """
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    topic = 'metrics'
    if not isinstance(record.source, str):
        raise DTypeError(topic, 'source', f'must be a str, got {type(record.source).__name__}')
    values = []
    for key, value in record.values.items():
        numeric = isinstance(value, (int, float, np.integer, np.floating))
        if isinstance(value, bool) or not numeric:
            raise DTypeError(topic, f'values.{key}', f'must be a number, got {value!r}')
        if math.isinf(float(value)):
            raise NonFiniteError(topic, f'values.{key}', f'{value!r} (NaN is allowed, not inf)')
        values.append(KeyValue(key=str(key), value=repr(float(value)) if isinstance(
            value, (float, np.floating)) else str(int(value))))
    update = record.values.get('update', '')
    status = DiagnosticStatus(level=DiagnosticStatus.OK, name=METRICS_STATUS,
                              message=f'update {update}', hardware_id=record.source,
                              values=values)
    return DiagnosticArray(status=[status])


def decode_metrics(msg: Any) -> MetricsRecord:
    """Decode and validate a 'metrics' DiagnosticArray."""
    topic = 'metrics'
    statuses = getattr(msg, 'status', None)
    if statuses is None:
        raise MessageTypeError(topic, 'message', f'expected diagnostic_msgs/msg/DiagnosticArray, '
                                                 f'got {type(msg).__name__}')
    ours = [s for s in statuses if getattr(s, 'name', '') == METRICS_STATUS]
    if len(ours) != 1:
        raise LayoutError(topic, 'status', f'{len(ours)} statuses named {METRICS_STATUS!r}, '
                                           f'expected 1')
    values = {}
    for pair in ours[0].values:
        try:
            number = float(pair.value)
        except ValueError:
            raise DTypeError(topic, f'values.{pair.key}', f'{pair.value!r} is not a '
                                                          f'number') from None
        if math.isinf(number):
            raise NonFiniteError(topic, f'values.{pair.key}', f'{pair.value!r}')
        values[pair.key] = number
    return MetricsRecord(ours[0].hardware_id, values)


# ------------------------------------------------------------ the shutdown notice (String)

def encode_shutdown(record: ShutdownNotice) -> String:
    """Encode a ShutdownNotice as a std_msgs/String holding a JSON object."""
    topic = 'shutdown'
    if not isinstance(record.reason, str) or not record.reason:
        raise DTypeError(topic, 'reason', f'must be a non-empty str, got {record.reason!r}')
    update = _int_scalar(record.update, topic, 'update', 0, 2 ** 63 - 1)
    epoch = _int_scalar(record.epoch, topic, 'epoch', 0, 2 ** 63 - 1)
    return String(data=json.dumps({'reason': record.reason, 'update': update, 'epoch': epoch}))


def decode_shutdown(msg: Any) -> ShutdownNotice:
    """Decode and validate a 'shutdown' String."""
    topic = 'shutdown'
    data = getattr(msg, 'data', None)
    if not isinstance(data, str):
        raise MessageTypeError(topic, 'message', f'expected std_msgs/msg/String, got '
                                                 f'{type(msg).__name__}')
    try:
        fields = json.loads(data)
    except (TypeError, ValueError) as exc:
        raise PayloadError(topic, 'data', f'is not JSON: {exc}') from None
    if not isinstance(fields, dict) or sorted(fields) != ['epoch', 'reason', 'update']:
        raise LayoutError(topic, 'data', f'{data!r}, expected a JSON object with reason, '
                                         f'update and epoch')
    if not isinstance(fields['reason'], str) or not fields['reason']:
        raise DTypeError(topic, 'reason', f'must be a non-empty string, got {fields["reason"]!r}')
    return ShutdownNotice(fields['reason'],
                          _int_scalar(fields['update'], topic, 'update', 0, 2 ** 63 - 1),
                          _int_scalar(fields['epoch'], topic, 'epoch', 0, 2 ** 63 - 1))


# ------------------------------------------------------------ safetensors payloads

def parse_safetensors_header(blob: bytes, topic: str = 'weights') -> dict:
    """Check that blob is a well-formed safetensors file; return its JSON header.

    Checks the 8-byte little-endian header length, that the header is a JSON object of
    tensor entries (dtype, shape, data_offsets) plus an optional string-valued
    '__metadata__', and that the data offsets tile the byte buffer exactly.
    """
    if len(blob) < 8:
        raise PayloadError(topic, 'data', f'{len(blob)} bytes is too short for a safetensors '
                                          f'header')
    size = int.from_bytes(blob[:8], 'little')
    if size < 2 or size > MAX_HEADER_BYTES or 8 + size > len(blob):
        raise PayloadError(topic, 'data', f'header length {size} does not fit in '
                                          f'{len(blob)} bytes (not safetensors)')
    try:
        header = json.loads(blob[8:8 + size])
    except (UnicodeDecodeError, ValueError) as exc:
        raise PayloadError(topic, 'data', f'safetensors header is not JSON: {exc}') from None
    if not isinstance(header, dict):
        raise PayloadError(topic, 'data', 'safetensors header is not a JSON object')
    meta = header.get('__metadata__', {})
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise PayloadError(topic, '__metadata__', 'must map strings to strings')
    buffer = len(blob) - 8 - size
    spans = []
    for name, entry in header.items():
        if name == '__metadata__':
            continue
        try:
            begin, end = entry['data_offsets']
            shape = entry['shape']
            ok = (isinstance(entry['dtype'], str) and isinstance(shape, list)
                  and all(isinstance(d, int) and d >= 0 for d in shape)
                  and isinstance(begin, int) and isinstance(end, int) and 0 <= begin <= end)
        except (KeyError, TypeError, ValueError):
            ok = False
        if not ok:
            raise PayloadError(topic, name, 'is not a safetensors tensor entry (dtype, shape, '
                                            'data_offsets)')
        spans.append((begin, end))
    spans.sort()
    covered = 0
    for begin, end in spans:
        if begin != covered:
            raise PayloadError(topic, 'data', f'tensor bytes do not tile the buffer (gap or '
                                              f'overlap at byte {begin})')
        covered = end
    if covered != buffer:
        raise PayloadError(topic, 'data', f'tensors cover {covered} bytes, the buffer has '
                                          f'{buffer} (truncated or padded)')
    return header


def _safetensors_msg(blob: bytes) -> UInt8MultiArray:
    """Wrap bytes in a UInt8MultiArray labelled 'safetensors'."""
    msg = UInt8MultiArray()
    msg.layout.dim = [_dim(SAFETENSORS_LABEL, len(blob), len(blob))]
    msg.layout.data_offset = 0
    msg.data = array.array('B', blob)
    return msg


def _safetensors_bytes(msg: Any, topic: str) -> bytes:
    """Check a UInt8MultiArray's layout; return its bytes (header not yet checked)."""
    dims, offset = _dims(msg, UInt8MultiArray, topic)
    if len(dims) != 1:
        raise LayoutError(topic, 'layout.dim', f'has {len(dims)} dims, expected 1 '
                                               f'({SAFETENSORS_LABEL!r})')
    if dims[0].label != SAFETENSORS_LABEL:
        raise LayoutError(topic, 'dim[0].label', f'{dims[0].label!r}, expected '
                                                 f'{SAFETENSORS_LABEL!r}')
    if offset != 0:
        raise LayoutError(topic, 'layout.data_offset', f'{offset}, expected 0')
    data = msg.data
    if isinstance(data, array.array) and data.typecode != 'B':
        raise DTypeError(topic, 'data', f"array typecode {data.typecode!r}, expected 'B'")
    if isinstance(data, np.ndarray) and data.dtype != np.uint8:
        raise DTypeError(topic, 'data', f'dtype {data.dtype}, expected uint8')
    try:
        blob = bytes(data)
    except (TypeError, ValueError) as exc:
        raise DTypeError(topic, 'data', f'is not bytes: {exc}') from None
    if int(dims[0].size) != len(blob) or int(dims[0].stride) != len(blob):
        raise SizeMismatchError(topic, 'dim[0].size', f'size {dims[0].size} stride '
                                                      f'{dims[0].stride}, data has {len(blob)}'
                                                      f' bytes')
    return blob


def encode_weights(blob: bytes) -> UInt8MultiArray:
    """Wrap a safetensors weights blob in a UInt8MultiArray (checked to parse as safetensors)."""
    if not isinstance(blob, (bytes, bytearray, memoryview)):
        raise DTypeError('weights', 'blob', f'must be bytes, got {type(blob).__name__}')
    blob = bytes(blob)
    parse_safetensors_header(blob, 'weights')
    return _safetensors_msg(blob)


def decode_weights(msg: Any) -> bytes:
    """Return the safetensors bytes of a weights message (label, size and header checked)."""
    blob = _safetensors_bytes(msg, 'weights')
    parse_safetensors_header(blob, 'weights')
    return blob


def _json_default(value: Any) -> Any:
    """Let numpy scalars and small arrays into the info JSON."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f'{type(value).__name__} is not JSON-serialisable')


def _check_episode(scalars: list[int], arrays: dict[str, np.ndarray]) -> None:
    """Check an episode's scalar ranges, array shapes and finiteness."""
    topic = 'episodes'
    for value, name, low in zip(scalars, EPISODE_SCALARS, (0, 0, -1, -1)):
        _int_scalar(value, topic, name, low, 2 ** 63 - 1)
    obs, act, rew, final = (arrays[name] for name in EPISODE_TENSORS)
    for name, value, ndim in zip(EPISODE_TENSORS, (obs, act, rew, final), (2, 2, 1, 1)):
        if value.ndim != ndim:
            raise SizeMismatchError(topic, name, f'must have {ndim} dimension(s), got shape '
                                                 f'{value.shape}')
    steps = obs.shape[0]
    if steps < 1:
        raise SizeMismatchError(topic, 'observations', f'T = {steps}, an episode needs >= 1 '
                                                       f'step')
    if obs.shape[1] < 1 or act.shape[1] < 1:
        raise SizeMismatchError(topic, 'observations/actions', f'shapes {obs.shape} and '
                                                               f'{act.shape}: obs_dim and '
                                                               f'act_dim must be >= 1')
    if act.shape[0] != steps:
        raise SizeMismatchError(topic, 'actions', f'shape {act.shape} does not match T = {steps} '
                                                  f'of observations {obs.shape}')
    if rew.shape != (steps,):
        raise SizeMismatchError(topic, 'rewards', f'shape {rew.shape}, expected ({steps},) = (T,)')
    if final.shape != (obs.shape[1],):
        raise SizeMismatchError(topic, 'final_observation', f'shape {final.shape}, expected '
                                                            f'({obs.shape[1]},) = (obs_dim,)')
    for name, value in zip(EPISODE_TENSORS, (obs, act, rew, final)):
        _check_finite(value, name, topic)


def _episode_parts(record: EpisodeRecord) -> tuple[dict[str, np.ndarray], dict[str, str],
                                                   list[int], str]:
    """Validate an EpisodeRecord; return its tensors, metadata, scalars and info JSON."""
    topic = 'episodes'
    scalars = [_int_scalar(getattr(record, name), topic, name, low, 2 ** 63 - 1)
               for name, low in zip(EPISODE_SCALARS, (0, 0, -1, -1))]
    arrays = {name: np.ascontiguousarray(_float_array(getattr(record, name), topic, name,
                                                      2 if name in EPISODE_TENSORS[:2] else 1))
              for name in EPISODE_TENSORS}
    _check_episode(scalars, arrays)
    if not isinstance(record.terminated, (bool, np.bool_)):
        raise DTypeError(topic, 'terminated', f'must be bool, got '
                                              f'{type(record.terminated).__name__}')
    if not isinstance(record.info, dict):
        raise DTypeError(topic, 'info', f'must be a dict, got {type(record.info).__name__}')
    try:
        info = json.dumps(record.info, sort_keys=True, allow_nan=False, default=_json_default)
    except (TypeError, ValueError) as exc:
        raise PayloadError(topic, 'info', f'is not JSON-serialisable (no NaN/inf): '
                                          f'{exc}') from None
    epoch = _int_scalar(record.epoch, topic, 'epoch', 0, 2 ** 63 - 1)
    metadata = {'schema': EPISODE_SCHEMA, 'terminated': 'true' if record.terminated else 'false',
                'info': info, 'epoch': str(epoch)}
    metadata.update({name: str(value) for name, value in zip(EPISODE_SCALARS, scalars)})
    return arrays, metadata, scalars, info


def encode_episode(record: EpisodeRecord) -> UInt8MultiArray:
    """Encode an EpisodeRecord as safetensors bytes in the 'episodes' UInt8MultiArray."""
    arrays, metadata, _, _ = _episode_parts(record)
    return _safetensors_msg(_st_save(arrays, metadata=metadata))


_INT_TEXT = re.compile(r'-?[0-9]{1,19}')


def decode_episode(msg: Any) -> EpisodeRecord:
    """Decode and validate an 'episodes' UInt8MultiArray (safetensors, never pickle)."""
    topic = 'episodes'
    blob = _safetensors_bytes(msg, topic)
    header = parse_safetensors_header(blob, topic)
    meta = header.get('__metadata__', {})
    if meta.get('schema') != EPISODE_SCHEMA:
        raise PayloadError(topic, '__metadata__.schema', f'{meta.get("schema")!r}, expected '
                                                         f'{EPISODE_SCHEMA!r}')
    names = sorted(k for k in header if k != '__metadata__')
    if names != sorted(EPISODE_TENSORS):
        raise LayoutError(topic, 'tensors', f'{names}, expected {sorted(EPISODE_TENSORS)}')
    for name in EPISODE_TENSORS:
        if header[name]['dtype'] != 'F64':
            raise DTypeError(topic, name, f'dtype {header[name]["dtype"]}, expected F64')
    scalars = []
    for name in EPISODE_SCALARS:
        text = meta.get(name)
        if text is None or not _INT_TEXT.fullmatch(text):
            raise PayloadError(topic, f'__metadata__.{name}', f'{text!r} is not an integer')
        scalars.append(int(text))
    epoch = meta.get('epoch', '0')       # episodes recorded before epochs existed: 0
    if not _INT_TEXT.fullmatch(epoch) or int(epoch) < 0:
        raise PayloadError(topic, '__metadata__.epoch', f'{epoch!r} is not an integer >= 0')
    terminated = meta.get('terminated')
    if terminated not in ('true', 'false'):
        raise PayloadError(topic, '__metadata__.terminated', f'{terminated!r}, expected '
                                                             f'"true" or "false"')
    try:
        info = json.loads(meta.get('info', ''))
    except ValueError as exc:
        raise PayloadError(topic, '__metadata__.info', f'is not JSON: {exc}') from None
    if not isinstance(info, dict):
        raise PayloadError(topic, '__metadata__.info', 'is not a JSON object')
    try:
        arrays = _st_load(blob)
    except (SafetensorError, ValueError) as exc:
        raise PayloadError(topic, 'data', f'safetensors refused the bytes: {exc}') from None
    _check_episode(scalars, arrays)
    slot, episode, version, neutral = scalars
    return EpisodeRecord(slot=slot, episode=episode, version=version, neutral_version=neutral,
                         observations=arrays['observations'], actions=arrays['actions'],
                         rewards=arrays['rewards'],
                         final_observation=arrays['final_observation'],
                         terminated=terminated == 'true', info=info, epoch=int(epoch))


# ------------------------------------------------------------ by topic

ENCODERS: dict[str, Callable[[Any], Any]] = {
    'state': encode_state, 'action': encode_action, 'reward': encode_reward,
    'collect': encode_collect, 'episodes': encode_episode, 'iql_request': encode_iql_request,
    'weights/policy': encode_weights, 'weights/pi_neutral': encode_weights,
    'shutdown': encode_shutdown, 'metrics': encode_metrics,
}
# The per-step table topics, encoded straight to serialized CDR (what a publisher sends).
CDR_ENCODERS: dict[str, Callable[[Any], bytes]] = {
    'state': encode_state_cdr, 'action': encode_action_cdr, 'reward': encode_reward_cdr,
}
# The table topics' CDR bytes of a record our own node made, without the checks (they ran
# where it was made; common.RecordIO verifies them in debug mode).
TRUSTED_CDR_ENCODERS: dict[str, Callable[[Any], bytes]] = {
    'state': trusted_state_cdr, 'action': trusted_action_cdr, 'reward': trusted_reward_cdr,
}
DECODERS: dict[str, Callable[[Any], Any]] = {
    'state': decode_state, 'action': decode_action, 'reward': decode_reward,
    'collect': decode_collect, 'episodes': decode_episode, 'iql_request': decode_iql_request,
    'weights/policy': decode_weights, 'weights/pi_neutral': decode_weights,
    'shutdown': decode_shutdown, 'metrics': decode_metrics,
}


def field_label(topic: str, *widths: int) -> str:
    """Return the dim[1] label of a table topic for its vector widths (state: obs_dim)."""
    spec = {'state': _STATE, 'action': _ACTION, 'reward': _REWARD}[topic]
    return spec.label(tuple(widths))
