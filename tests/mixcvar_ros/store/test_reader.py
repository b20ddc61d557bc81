"""BagReader: log-time order, truncated and corrupt files, garbage, missing metadata."""

from __future__ import annotations

import shutil
import struct
import warnings
from pathlib import Path

import pytest

from mixcvar_ros.store import BagReader, BagWriter, StoreError, StoreWarning, qos_profile_yaml
from mixcvar_ros.store.msgdefs import full_definition

F64 = 'std_msgs/msg/Float64MultiArray'
U8 = 'std_msgs/msg/UInt8MultiArray'


def f64_cdr(values) -> bytes:
    """CDR of a Float64MultiArray with an empty layout (same bytes rclpy gives, but padding)."""
    values = list(values)
    return (b'\x00\x01\x00\x00' + struct.pack('<III', 0, 0, len(values)) + b'\x00' * 4
            + struct.pack(f'<{len(values)}d', *values))


def u8_cdr(payload: bytes) -> bytes:
    """CDR of a UInt8MultiArray with an empty layout."""
    return b'\x00\x01\x00\x00' + struct.pack('<III', 0, 0, len(payload)) + payload


def write_bag(path: Path, n: int = 300, **options) -> Path:
    """States at 10*i, weights at 10*i+5 every 25 steps; files of 150 messages by default."""
    options.setdefault('max_file_messages', 150)
    options.setdefault('chunk_size', 2000)
    with BagWriter(path, **options) as bag:
        bag.add_topic('/state', F64, qos_profile_yaml())
        bag.add_topic('/weights', U8, qos_profile_yaml(depth=1, durability='transient_local'))
        for i in range(n):
            bag.write('/state', f64_cdr([i] * 34), 10 * i)
            if i % 25 == 0:
                bag.write('/weights', u8_cdr(bytes([i % 256]) * 40), 10 * i + 5)
    return path


def read_quietly(path: Path) -> tuple[BagReader, list]:
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        reader = BagReader(path)
    with reader:
        return reader, list(reader)


def chunk_table(path: Path) -> list[tuple[int, int, int]]:
    """(start, end offset, message count) of each chunk of an intact file, found with mcap."""
    from mcap.reader import make_reader
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk
    table = []
    with open(path, 'rb') as stream:
        reader = make_reader(stream)
        for index in reader.get_summary().chunk_indexes:
            stream.seek(index.chunk_start_offset + 9)
            from mcap.data_stream import ReadDataStream
            chunk = Chunk.read(ReadDataStream(stream))
            count = sum(isinstance(r, Message) for r in breakup_chunk(chunk))
            table.append((index.chunk_start_offset,
                          index.chunk_start_offset + index.chunk_length, count))
    return table


def test_reads_a_bag_directory_in_log_time_order(tmp_path):
    bag = write_bag(tmp_path / 'bag')
    with BagReader(bag) as reader:
        messages = list(reader)
        assert reader.problems == []
        assert reader.message_count == len(messages) == 312
        topics = reader.topics
        assert {t.name: (t.type_name, t.message_count) for t in topics.values()} == {
            '/state': (F64, 300), '/weights': (U8, 12)}
        assert 'transient_local' in topics['/weights'].offered_qos_profiles
        assert all(f.complete and f.listed for f in reader.files)
        weights = list(reader.messages(topics=['/weights']))
    times = [m.log_time_ns for m in messages]
    assert times == sorted(times)
    assert messages[0] == ('/state', F64, f64_cdr([0] * 34), 0)
    assert messages[1] == ('/weights', U8, u8_cdr(b'\x00' * 40), 5)
    assert [m.log_time_ns for m in weights] == [250 * k + 5 for k in range(12)]


def test_messages_written_out_of_order_come_out_sorted(tmp_path):
    with BagWriter(tmp_path / 'bag', chunk_size=1000) as bag:
        bag.add_topic('/a', F64, '')
        bag.add_topic('/b', F64, '')
        for i in range(100):  # /a's chunks, then /b's chunks interleaved in time
            bag.write('/a', f64_cdr([i]), 10 * i)
        for i in range(100):
            bag.write('/b', f64_cdr([i]), 10 * i + 5)
        bag.write('/a', f64_cdr([-1]), 3)  # earlier than most, last in the file
    for path in (tmp_path / 'bag', tmp_path / 'bag' / 'bag_0.mcap'):
        with BagReader(path) as reader:
            times = [m.log_time_ns for m in reader]
        assert times == sorted([10 * i for i in range(100)] + [10 * i + 5 for i in range(100)]
                               + [3])


def test_truncated_at_30_offsets_never_raises_and_keeps_complete_chunks(tmp_path):
    source = write_bag(tmp_path / 'bag', n=280)  # 292 messages: files of 150 and 142
    assert sorted(p.name for p in source.glob('*.mcap')) == ['bag_0.mcap', 'bag_1.mcap']
    last = source / 'bag_1.mcap'
    intact = last.read_bytes()
    chunks = chunk_table(last)
    assert len(chunks) >= 10
    first_file = 150
    cuts = {int(len(intact) * k / 29) for k in range(30)}
    cuts = sorted(cuts | {chunks[3][1], chunks[3][1] + 1})
    for cut in cuts:
        bag = tmp_path / f'cut{cut}'
        shutil.copytree(source, bag)
        (bag / 'bag_1.mcap').write_bytes(intact[:cut])
        reader, messages = read_quietly(bag)  # never raises: bag_0 is intact
        complete_before_cut = sum(count for _, end, count in chunks if end <= cut)
        kept = len(messages) - first_file
        assert kept >= complete_before_cut, cut
        assert reader.message_count == len(messages)
        states = [m.log_time_ns for m in messages if m.topic == '/state']
        assert states == [10 * i for i in range(len(states))]  # a prefix, no gaps
        report = reader.files[1]
        if cut < len(intact):
            assert report.problems, cut
            assert all(p.messages_kept == kept for p in report.problems)
        else:
            assert report.complete and not report.problems
        # the file alone: an error only when not even the MCAP header survived
        alone = tmp_path / f'alone{cut}.mcap'
        alone.write_bytes(intact[:cut])
        if cut < chunks[0][0]:  # the header ends where the first chunk starts
            with pytest.raises(StoreError, match='not an MCAP file'):
                BagReader(alone)
        else:
            _, messages = read_quietly(alone)
            assert len(messages) >= complete_before_cut


def test_a_corrupt_chunk_is_skipped_and_reported(tmp_path):
    bag = write_bag(tmp_path / 'bag', max_file_messages=0)
    path = bag / 'bag_0.mcap'
    chunks = chunk_table(path)
    data = bytearray(path.read_bytes())
    start = chunks[2][1] - 400  # inside chunk 3's compressed records
    data[start:start + 16] = bytes(16)
    path.write_bytes(bytes(data))
    with pytest.warns(StoreWarning, match='corrupt chunk'):
        reader = BagReader(bag)
    with reader:
        messages = list(reader)
        assert len(messages) == 312 - chunks[2][2] == reader.message_count
        (problem,) = reader.problems
        assert problem.file == str(path) and problem.messages_kept == len(messages)
        assert reader.files[0].bad_chunks == 1


def test_damaged_framing_recovers_later_chunks_through_the_summary(tmp_path):
    bag = write_bag(tmp_path / 'bag', max_file_messages=0)
    path = bag / 'bag_0.mcap'
    chunks = chunk_table(path)
    data = bytearray(path.read_bytes())
    third_chunk_start = chunks[2][0]
    data[third_chunk_start:third_chunk_start + 9] = b'\x00' + b'\xff' * 8  # opcode + length
    path.write_bytes(bytes(data))
    reader, messages = read_quietly(bag)
    problems = ' '.join(p.problem for p in reader.problems)
    assert 'damaged record framing' in problems and 'summary index' in problems
    assert len(messages) == 312 - chunks[2][2]


def test_garbage_files_and_empty_files(tmp_path):
    garbage = tmp_path / 'garbage.mcap'
    garbage.write_bytes(b'this is not an mcap file at all' * 10)
    with pytest.raises(StoreError, match='garbage.mcap.*not an MCAP file'):
        BagReader(garbage)
    empty = tmp_path / 'empty.mcap'
    empty.write_bytes(b'')
    with pytest.raises(StoreError, match='empty file'):
        BagReader(empty)
    bag = write_bag(tmp_path / 'bag')
    shutil.copy(garbage, bag / 'bag_7.mcap')
    with pytest.warns(StoreWarning) as caught:
        reader = BagReader(bag)
    problems = {(Path(w.message.file).name, w.message.problem.split(' (')[0])
                for w in caught}
    assert ('bag_7.mcap', 'not an MCAP file') in problems
    assert any('not listed' in p for _, p in problems)
    with reader:
        assert len(list(reader)) == 312
    (bag / 'metadata.yaml').write_text('{{{ not yaml')
    reader, messages = read_quietly(bag)
    assert len(messages) == 312
    assert any('unreadable metadata.yaml' in p.problem for p in reader.problems)


def test_wrong_profile_and_unknown_schema_encoding(tmp_path):
    from mcap.writer import Writer
    path = tmp_path / 'foreign.mcap'
    with open(path, 'wb') as stream:
        writer = Writer(stream)
        writer.start(profile='x-custom')
        ros = writer.register_schema(F64, 'ros2msg', full_definition(F64).encode())
        js = writer.register_schema('Thing', 'jsonschema', b'{"type": "object"}')
        ros_channel = writer.register_channel('/state', 'cdr', ros,
                                              {'offered_qos_profiles': ''})
        json_channel = writer.register_channel('/json', 'json', js)
        for i in range(20):
            writer.add_message(ros_channel, i, f64_cdr([i]), i)
            writer.add_message(json_channel, i, b'{"a": 1}', i)
        writer.finish()
    with pytest.warns(StoreWarning) as caught:
        reader = BagReader(path)
    text = ' | '.join(str(w.message) for w in caught)
    assert "profile is 'x-custom', not 'ros2'" in text
    assert "unknown schema encoding 'jsonschema'" in text
    with reader:
        assert [m.topic for m in reader] == ['/state'] * 20
        assert all(p.messages_kept == 20 for p in reader.problems)


def test_directory_without_metadata(tmp_path):
    bag = write_bag(tmp_path / 'bag', max_file_messages=50)
    (bag / 'metadata.yaml').unlink()
    with pytest.warns(StoreWarning, match='metadata.yaml: missing: reading the 7 .mcap files'):
        reader = BagReader(bag)
    with reader:
        times = [m.log_time_ns for m in reader]
        assert not any(f.listed for f in reader.files)
        assert reader.problems[-1].messages_kept == 312
    assert len(times) == 312 and times == sorted(times)


def test_listed_file_missing(tmp_path):
    bag = write_bag(tmp_path / 'bag')
    (bag / 'bag_0.mcap').unlink()
    reader, messages = read_quietly(bag)
    assert [p.problem for p in reader.problems] == ['listed in metadata.yaml but missing']
    assert len(messages) == 312 - 150


def test_nothing_readable_is_an_error(tmp_path):
    with pytest.raises(StoreError, match='no such bag'):
        BagReader(tmp_path / 'nope')
    (tmp_path / 'emptydir').mkdir()
    with pytest.raises(StoreError, match='no metadata.yaml and no .mcap files'):
        BagReader(tmp_path / 'emptydir')
    (tmp_path / 'junk').mkdir()
    (tmp_path / 'junk' / 'junk_0.mcap').write_bytes(b'\x89MCAP0\r\n' + b'\x07' * 3)
    with pytest.raises(StoreError, match='nothing readable.*junk_0.mcap'):
        BagReader(tmp_path / 'junk')
    empty_bag = tmp_path / 'empty_bag'
    BagWriter(empty_bag).close()
    with BagReader(empty_bag) as reader:  # a valid bag without messages is not an error
        assert list(reader) == [] and reader.problems == []
