"""The serialized CDR of std_msgs MultiArrays, built and parsed with numpy alone (no rclpy).

Plain little-endian CDR, what rclpy serializes and rosbag2 stores: encapsulation 00 01 00 00;
then, aligned relative to the byte after it, the dim sequence (u32 count; per dim a string as
u32 length with the NUL, the bytes, NUL; u32 size, u32 stride), u32 data_offset, u32 value
count, padding to 8 before 8-byte values, and the values.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

_U32 = struct.Struct('<I')
_DIM = struct.Struct('<II')
ENCAPSULATION = b'\x00\x01\x00\x00'


class CdrError(ValueError):
    """Bytes that are not the plain little-endian CDR of a MultiArray; the text says why."""


class CdrDim(NamedTuple):
    """One MultiArrayDimension as parsed."""

    label: str
    size: int
    stride: int


class CdrLayout(NamedTuple):
    """A MultiArrayLayout as parsed."""

    dim: list[CdrDim]
    data_offset: int


class ParsedMultiArray(NamedTuple):
    """A MultiArray read straight from CDR: what ``msg_schemas.codec``'s decoders take."""

    layout: CdrLayout
    data: np.ndarray


def float64_cdr_prefix(dims: Sequence[tuple[str, int, int]], data_offset: int,
                       values: int) -> bytes:
    """Return the CDR of a Float64MultiArray up to its first value (padding zeroed)."""
    out = bytearray(ENCAPSULATION)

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


def parse_float64_multiarray(buf: Any, start: int, end: int) -> tuple[ParsedMultiArray, int]:
    """Parse the CDR of a std_msgs/Float64MultiArray at ``buf[start:end]``.

    Returns the message (``layout.dim``, ``layout.data_offset``, ``data`` as a float64 view of
    ``buf``, no copy) and the offset in ``buf`` where ``data`` starts. Anything but plain
    little-endian CDR of a whole message raises ``CdrError`` (a ``ValueError``).
    """
    return _parse(buf, start, end, '<f8')


def parse_int64_multiarray(buf: Any, start: int, end: int) -> tuple[ParsedMultiArray, int]:
    """Parse the CDR of a std_msgs/Int64MultiArray at ``buf[start:end]`` (as the float64 one)."""
    return _parse(buf, start, end, '<i8')


def _parse(buf: Any, start: int, end: int, dtype: str) -> tuple[ParsedMultiArray, int]:
    if end - start < 16:
        raise CdrError(f'CDR message of {end - start} bytes is too short')
    if buf[start] != 0 or buf[start + 1] != 1:
        raise CdrError(f'CDR encapsulation {bytes(buf[start:start + 2]).hex()} is not '
                       'plain little-endian CDR (0001)')
    base = start + 4
    pos = base

    def u32() -> int:
        nonlocal pos
        if pos + 4 > end:
            raise CdrError('CDR message is cut off')
        (value,) = _U32.unpack_from(buf, pos)
        pos += 4
        return value

    count = u32()
    if count > 64:
        raise CdrError(f'layout has {count} dims')
    dims = []
    for _ in range(count):
        size = u32()
        if size == 0 or pos + size > end or buf[pos + size - 1] != 0:
            raise CdrError('bad string in the layout')
        try:
            label = bytes(buf[pos:pos + size - 1]).decode('utf-8')
        except UnicodeDecodeError:
            raise CdrError('layout label is not UTF-8') from None
        pos += size + (-(pos + size - base)) % 4
        if pos + 8 > end:
            raise CdrError('CDR message is cut off')
        dim_size, stride = _DIM.unpack_from(buf, pos)
        pos += 8
        dims.append(CdrDim(label, dim_size, stride))
    data_offset = u32()
    values = u32()
    if values:
        pos += (-(pos - base)) % 8
    if pos + 8 * values > end:
        raise CdrError(f'data of {values} values runs past the message')
    data = np.frombuffer(buf, dtype=dtype, count=values, offset=pos)
    return ParsedMultiArray(CdrLayout(dims, data_offset), data), pos
