"""The requests `collect` and `iql_request` (Int64MultiArray): one labelled dim of fields.

A `collect` may carry a second dim of per-episode reset contexts. Layouts: msg_schemas/README.md.
"""

from __future__ import annotations

import array
from typing import Any, NamedTuple

import numpy as np
from std_msgs.msg import Int64MultiArray

from msg_schemas.checks import MAX_INT64, dimension, int_scalar, layout_dims, msg_data
from msg_schemas.errors import DTypeError, LayoutError, SizeMismatchError, ValueRangeError
from msg_schemas.records import (CONTEXT_FIELDS, CONTEXT_PROBS, CONTEXT_SCALE, CollectRequest,
                                 IQLRequest)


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


_COLLECT = _RequestSpec('collect', CollectRequest, (0, -1, -1, 1, 0, 0),
                        (MAX_INT64,) * 5 + (1,), 4)
_IQL = _RequestSpec('iql_request', IQLRequest, (0, 0, 0, 0), (MAX_INT64,) * 4, 3)


def _encode_request(spec: _RequestSpec, record: NamedTuple) -> Int64MultiArray:
    """Validate and encode a request record."""
    values = [int_scalar(value, spec.topic, name, low, high) for value, name, low, high
              in zip(record, spec.names, spec.lows, spec.highs)]
    msg = Int64MultiArray()
    msg.layout.dim = [dimension(spec.label, len(values), len(values))]
    msg.layout.data_offset = 0
    msg.data = array.array('q', values)
    return msg


def _decode_request(spec: _RequestSpec, msg: Any) -> Any:
    """Check and decode a request message (of this layout or an older one)."""
    topic = spec.topic
    dims, offset = layout_dims(msg, Int64MultiArray, topic)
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
    data = msg_data(msg, np.dtype(np.int64), topic)
    if data.size != count:
        raise SizeMismatchError(topic, 'data', f'{data.size} values, expected {count}')
    values = [int_scalar(value, topic, name, low, high) for value, name, low, high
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
            dimension(_CONTEXT_LABEL, rows.shape[0], rows.shape[1])]
        msg.data = array.array('q', msg.data.tobytes() + rows.tobytes())
    return msg


def decode_collect(msg: Any) -> CollectRequest:
    """Decode and validate a 'collect' Int64MultiArray (with or without per-episode contexts)."""
    dims, _ = layout_dims(msg, Int64MultiArray, 'collect')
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
    data = msg_data(msg, np.dtype(np.int64), 'collect')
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
