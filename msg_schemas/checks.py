"""The checks every encoder and decoder shares: integers, arrays, message data and layouts."""

from __future__ import annotations

import array
import math
import operator
from collections.abc import Sequence
from typing import Any

import numpy as np
from std_msgs.msg import Float64MultiArray, Int64MultiArray, MultiArrayDimension, UInt8MultiArray

from msg_schemas.errors import (DTypeError, MessageTypeError, NonFiniteError, NotIntegralError,
                                SizeMismatchError, ValueRangeError)

# Integers carried in float64 must be exactly representable.
MAX_EXACT_INT = 2 ** 53
# The largest int64: the upper bound of the integer fields of the Int64 and JSON records.
MAX_INT64 = 2 ** 63 - 1


def int_scalar(value: Any, topic: str, field: str, low: int, high: int = MAX_EXACT_INT) -> int:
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


def header_ints(values: list[float], names: Sequence[str], lows: Sequence[int],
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


def check_finite(values: np.ndarray, name: str, topic: str) -> None:
    """Raise NonFiniteError naming the index of the first NaN/inf."""
    if not np.isfinite(values).all():
        index = np.argwhere(~np.isfinite(values))[0]
        raise NonFiniteError(topic, name, f'{float(values[tuple(index)])!r} at index '
                                          f'{tuple(int(i) for i in index)}')


def float_array(value: Any, topic: str, field: str, ndim: int) -> np.ndarray:
    """Return value as a float64 array of ndim dimensions (DTypeError / SizeMismatchError)."""
    try:
        out = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DTypeError(topic, field, f'is not a float array: {exc}') from None
    if out.ndim != ndim:
        raise SizeMismatchError(topic, field, f'must have {ndim} dimension(s), got shape '
                                              f'{out.shape}')
    return out


def slot_array(value: Any, batch: int, topic: str, field: str) -> np.ndarray:
    """Return a (B,) per-slot array as float64 (values are checked later, as on decode)."""
    out = np.asarray(value)
    if out.dtype.kind not in 'biuf':
        raise DTypeError(topic, field, f'must be numeric or bool, got dtype {out.dtype}')
    if out.shape != (batch,):
        raise SizeMismatchError(topic, field, f'must have shape ({batch},), got {out.shape}')
    return out


_TYPECODES = {np.dtype(np.float64): ('d',), np.dtype(np.int64): ('q', 'l'),
              np.dtype(np.uint8): ('B',)}


def msg_data(msg: Any, dtype: np.dtype, topic: str) -> np.ndarray:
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


def layout_dims(msg: Any, expected: type, topic: str) -> tuple[list[Any], int]:
    """Return (layout.dim, layout.data_offset); MessageTypeError for another message type."""
    if isinstance(msg, _MESSAGE_CLASSES) and not isinstance(msg, expected):
        raise MessageTypeError(topic, 'message', f'is {type(msg).__name__}, expected '
                                                 f'std_msgs/{expected.__name__}')
    try:
        return list(msg.layout.dim), int(msg.layout.data_offset)
    except (AttributeError, TypeError):
        raise MessageTypeError(topic, 'layout', f'{type(msg).__name__} has no '
                                                f'MultiArrayLayout') from None


def dimension(label: str, size: int, stride: int) -> MultiArrayDimension:
    """Build one MultiArrayDimension."""
    return MultiArrayDimension(label=label, size=size, stride=stride)
