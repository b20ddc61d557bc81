"""mcap_format: the header, the units of a data section, the summary, split file names."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from mcap.reader import make_reader

from mixcvar_ros.store import BagWriter, qos_profile_yaml
from mixcvar_ros.store.mcap_format import (MAGIC, OP_MESSAGE, ROS_SCHEMA_ENCODINGS,
                                           SCHEMA_ENCODING, CorruptRecordError, header_end,
                                           iter_records, read_header, read_summary, read_unit,
                                           split_key, walk_units)

F64 = 'std_msgs/msg/Float64MultiArray'


def one_file(path: Path, n: int = 200, chunk_size: int = 2000) -> bytes:
    """Return the bytes of a one-file bag of n 34-double state messages."""
    with BagWriter(path, chunk_size=chunk_size) as bag:
        bag.add_topic('/state', F64, qos_profile_yaml())
        for i in range(n):
            bag.write('/state', b'\x00\x01\x00\x00' + struct.pack('<III', 0, 0, 34)
                      + bytes(4) + struct.pack('<34d', *([float(i)] * 34)), 10 * i)
    return (path / f'{path.name}_0.mcap').read_bytes()


def test_the_units_are_the_chunks_mcap_indexes(tmp_path):
    data = one_file(tmp_path / 'bag')
    assert read_header(data) == 'ros2'
    walk = walk_units(data, header_end(data))
    assert walk.outcome == 'end' and all(u.kind == 'chunk' for u in walk.units)
    with open(tmp_path / 'bag' / 'bag_0.mcap', 'rb') as stream:
        indexed = [(c.chunk_start_offset, c.chunk_length)
                   for c in make_reader(stream).get_summary().chunk_indexes]
    assert [(u.offset, u.length) for u in walk.units] == indexed
    summary = read_summary(data)
    assert [(u.offset, u.length) for u in summary.chunks] == indexed
    assert [c.topic for c in summary.channels.values()] == ['/state']
    assert [s.name for s in summary.schemas.values()] == [F64]
    assert [s.encoding for s in summary.schemas.values()] == [SCHEMA_ENCODING]
    assert SCHEMA_ENCODING in ROS_SCHEMA_ENCODINGS          # what we write, we read
    messages = sum(1 for u in walk.units
                   for opcode, _, _ in iter_records(read_unit(data, u.kind, u.offset, u.length))
                   if opcode == OP_MESSAGE)
    assert messages == 200


def test_a_file_cut_short_walks_to_its_last_complete_unit(tmp_path):
    data = one_file(tmp_path / 'bag')
    complete = walk_units(data, header_end(data)).units
    cut = complete[3].offset + complete[3].length // 2
    walk = walk_units(data[:cut], header_end(data))
    assert walk.outcome == 'more' and walk.units == complete[:3]
    assert walk.stop == complete[3].offset
    assert read_summary(data[:cut]) is None
    damaged = bytearray(data)
    damaged[complete[2].offset] = 0x00
    walk = walk_units(bytes(damaged), header_end(data))
    assert walk.units == complete[:2] and walk.stop == complete[2].offset
    assert walk.outcome.startswith('damaged record framing at byte')
    damaged = bytearray(data)
    damaged[complete[1].offset + 60] ^= 0xFF              # inside the compressed records
    with pytest.raises(CorruptRecordError):
        read_unit(bytes(damaged), 'chunk', complete[1].offset, complete[1].length)


def test_the_header_of_a_partial_or_foreign_file():
    assert read_header(MAGIC[:3]) is None
    assert read_header(MAGIC) is None
    with pytest.raises(CorruptRecordError, match='not an MCAP file'):
        read_header(b'PK\x03\x04 not mcap')
    with pytest.raises(CorruptRecordError, match='no header record'):
        read_header(MAGIC + b'\x05' + bytes(8))


def test_split_files_sort_by_their_index():
    names = ['bag_10.mcap', 'bag_2.mcap', 'other.mcap', 'bag_0.mcap']
    assert [p.name for p in sorted(map(Path, names), key=split_key)] == [
        'other.mcap', 'bag_0.mcap', 'bag_2.mcap', 'bag_10.mcap']
