"""BagWriter: rosbag2 layout, readable by rosbags and mcap_ros2, splits, disk cap, kill -9, speed.

Run as a script for the throughput table of docs/store.md:
``.venv/bin/python tests/mixcvar_ros/store/test_writer.py [messages]``.
"""

from __future__ import annotations

import array
import os
import signal
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

REPO = Path(__file__).resolve().parents[3]
if str(REPO) not in sys.path:  # when run as a script
    sys.path.insert(0, str(REPO))

from mixcvar_ros.store.errors import (  # noqa: E402
    BagExistsError,
    DefinitionNotFoundError,
    StoreClosedError,
    StoreConfigError,
    UnknownTopicError,
)
from mixcvar_ros.store.msgdefs import SEPARATOR, full_definition, msg_dependencies  # noqa: E402
from mixcvar_ros.store.writer import BagWriter  # noqa: E402
from msg_schemas.qos_yaml import qos_profile_yaml  # noqa: E402

F64 = 'std_msgs/msg/Float64MultiArray'
U8 = 'std_msgs/msg/UInt8MultiArray'


def f64_cdr(values: Any) -> bytes:
    """CDR of a Float64MultiArray with an empty layout, built without rclpy."""
    values = list(values)
    return (b'\x00\x01\x00\x00' + struct.pack('<III', 0, 0, len(values)) + b'\x00' * 4
            + struct.pack(f'<{len(values)}d', *values))


def rclpy_f64(values: Any) -> bytes:
    """CDR of a Float64MultiArray serialized by rclpy."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray
    msg = Float64MultiArray()
    msg.data = array.array('d', list(values))
    return serialize_message(msg)


def rclpy_u8(payload: bytes, label: str = 'bytes') -> bytes:
    """CDR of a UInt8MultiArray (one labelled dimension) serialized by rclpy."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import MultiArrayDimension, UInt8MultiArray
    msg = UInt8MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(payload), stride=len(payload))]
    msg.data = payload
    return serialize_message(msg)


def write_sample_bag(path: Path, *, n: int = 120, compression: str = 'zstd',
                     max_file_messages: int = 50, chunk_size: int = 2048) -> list[tuple]:
    """Write Float64MultiArray states and UInt8MultiArray weights; return what was written."""
    written = []
    with BagWriter(path, compression=compression, max_file_messages=max_file_messages,
                   chunk_size=chunk_size) as bag:
        bag.add_topic('/exp/state', F64, qos_profile_yaml(depth=10))
        bag.add_topic('/exp/weights', U8,
                      qos_profile_yaml(depth=1, durability='transient_local'))
        for i in range(n):
            values = [i + k / 64 for k in range(34)]
            bag.write('/exp/state', rclpy_f64(values), 1_000_000 + 10 * i)
            written.append(('/exp/state', F64, values, 1_000_000 + 10 * i))
            if i % 10 == 0:
                payload = bytes((i + k) % 256 for k in range(37))
                bag.write('/exp/weights', rclpy_u8(payload), 1_000_000 + 10 * i + 5,
                          publish_time_ns=7)
                written.append(('/exp/weights', U8, payload, 1_000_000 + 10 * i + 5))
    return written


def test_manual_cdr_matches_rclpy():
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray
    ours, theirs = f64_cdr([1.5, -2.0, 3.25]), rclpy_f64([1.5, -2.0, 3.25])
    assert ours[:16] + ours[20:] == theirs[:16] + theirs[20:]  # bytes 16-19: alignment padding
    assert list(deserialize_message(ours, Float64MultiArray).data) == [1.5, -2.0, 3.25]
    assert len(rclpy_f64([0.0] * 34)) == 292


def test_full_definition_is_rosbag2s_concatenation():
    text = full_definition(F64)
    share = Path(sys.prefix) / 'share' / 'std_msgs' / 'msg'
    own = (share / 'Float64MultiArray.msg').read_text()
    layout = (share / 'MultiArrayLayout.msg').read_text()
    dim = (share / 'MultiArrayDimension.msg').read_text()
    assert text == (own + '\n' + '=' * 80 + '\nMSG: std_msgs/MultiArrayLayout\n' + layout
                    + '\n' + '=' * 80 + '\nMSG: std_msgs/MultiArrayDimension\n' + dim)
    assert SEPARATOR == '=' * 80 + '\n'
    # each dependency once, depth-first, in sorted order within one file
    imu = full_definition('sensor_msgs/msg/Imu')
    names = [line[5:] for line in imu.splitlines() if line.startswith('MSG: ')]
    assert names == ['geometry_msgs/Quaternion', 'geometry_msgs/Vector3', 'std_msgs/Header',
                     'builtin_interfaces/Time']
    assert msg_dependencies('Foo[] a\nuint8 B=1\nstring<=3 c\n# Bar x\npkg/Baz z\n', 'p') == [
        'p/Foo', 'pkg/Baz']


def test_missing_definition_is_a_clear_error(tmp_path):
    with BagWriter(tmp_path / 'bag') as bag:
        with pytest.raises(DefinitionNotFoundError, match='no_such_pkg/msg/Thing'):
            bag.add_topic('/x', 'no_such_pkg/msg/Thing', '')
    share = tmp_path / 'prefix' / 'share' / 'mine' / 'msg'
    share.mkdir(parents=True)
    (share / 'Outer.msg').write_text('Inner inner\nfloat64 x\n')
    with pytest.raises(DefinitionNotFoundError, match='dependency mine/Inner'):
        full_definition('mine/msg/Outer', prefixes=[tmp_path / 'prefix'])
    (share / 'Inner.msg').write_text('int32 y\n')
    assert 'MSG: mine/Inner\nint32 y\n' in full_definition('mine/Outer', [tmp_path / 'prefix'])


def test_rosbags_reads_every_message(tmp_path):
    from rosbags.highlevel import AnyReader
    written = write_sample_bag(tmp_path / 'bag')
    seen = []
    with AnyReader([tmp_path / 'bag']) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == {
            '/exp/state': F64, '/exp/weights': U8}
        for connection, timestamp, raw in reader.messages():
            msg = reader.deserialize(raw, connection.msgtype)
            data = list(msg.data) if connection.msgtype == F64 else bytes(msg.data)
            seen.append((connection.topic, connection.msgtype, data, timestamp))
        qos = {c.topic: c.ext.offered_qos_profiles[0] for c in reader.connections}
    assert seen == written
    assert qos['/exp/weights'].depth == 1
    assert qos['/exp/weights'].durability.name == 'TRANSIENT_LOCAL'


@pytest.mark.parametrize('compression', ['zstd', 'lz4', 'none'])
def test_mcap_ros2_decodes_every_message(tmp_path, compression):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    written = write_sample_bag(tmp_path / 'bag', compression=compression)
    files = sorted((tmp_path / 'bag').glob('*.mcap'), key=lambda p: int(p.stem.split('_')[-1]))
    assert [p.name for p in files] == [f'bag_{i}.mcap' for i in range(len(files))]
    assert len(files) == 3
    seen = []
    for file in files:
        with open(file, 'rb') as stream:
            reader = make_reader(stream, decoder_factories=[DecoderFactory()])
            assert reader.get_header().profile == 'ros2'
            summary = reader.get_summary()
            for schema in summary.schemas.values():
                assert schema.encoding == 'ros2msg'
                assert schema.data.decode() == full_definition(schema.name)
            for channel in summary.channels.values():
                assert channel.message_encoding == 'cdr'
                profiles = yaml.safe_load(channel.metadata['offered_qos_profiles'])
                assert profiles[0]['reliability'] == 'reliable'
            expected = {'': None, 'zstd': 'zstd', 'lz4': 'lz4'}
            assert {c.compression or None for c in summary.chunk_indexes} == {
                expected[compression if compression != 'none' else '']}
            for schema, channel, message, decoded in reader.iter_decoded_messages():
                data = (list(decoded.data) if schema.name == F64 else bytes(decoded.data))
                seen.append((channel.topic, schema.name, data, message.log_time))
                if schema.name == U8:
                    assert decoded.layout.dim[0].label == 'bytes'
                    assert message.publish_time == 7
    assert sorted(seen, key=lambda s: s[3]) == written


def test_metadata_yaml_matches_the_files(tmp_path):
    from mcap.reader import make_reader
    written = write_sample_bag(tmp_path / 'bag')
    info = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())
    info = info['rosbag2_bagfile_information']
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    assert info['compression_format'] == '' and info['compression_mode'] == ''
    assert info['ros_distro'] == 'jazzy'
    assert info['relative_file_paths'] == [f['path'] for f in info['files']]
    assert sorted(info['relative_file_paths']) == sorted(
        p.name for p in (tmp_path / 'bag').glob('*.mcap'))
    assert info['message_count'] == len(written)
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in info['topics_with_message_count']}
    assert counts == {'/exp/state': 120, '/exp/weights': 12}
    for topic in info['topics_with_message_count']:
        meta = topic['topic_metadata']
        assert meta['serialization_format'] == 'cdr'
        assert meta['type_description_hash'].startswith('RIHS01_')
        assert isinstance(meta['offered_qos_profiles'], list)  # a sequence in version 9
    for entry in info['files']:
        with open(tmp_path / 'bag' / entry['path'], 'rb') as stream:
            times = [m.log_time for _, _, m in make_reader(stream).iter_messages()]
        assert entry['message_count'] == len(times) == 50 or entry is info['files'][-1]
        assert entry['starting_time']['nanoseconds_since_epoch'] == min(times)
        assert entry['duration']['nanoseconds'] == max(times) - min(times)
    assert info['starting_time']['nanoseconds_since_epoch'] == written[0][3]
    assert info['duration']['nanoseconds'] == written[-1][3] - written[0][3]
    assert not list((tmp_path / 'bag').glob('.*tmp'))


def test_metadata_rewritten_as_each_file_closes(tmp_path):
    seen = []

    def check(info):
        meta = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())
        seen.append((info.path, meta['rosbag2_bagfile_information']['relative_file_paths']))

    with BagWriter(tmp_path / 'bag', max_file_messages=10, on_file_closed=check) as bag:
        bag.add_topic('/s', F64, qos_profile_yaml())
        for i in range(35):
            bag.write('/s', f64_cdr([i]), i)
    assert seen == [('bag_0.mcap', ['bag_0.mcap']),
                    ('bag_1.mcap', ['bag_0.mcap', 'bag_1.mcap']),
                    ('bag_2.mcap', ['bag_0.mcap', 'bag_1.mcap', 'bag_2.mcap']),
                    ('bag_3.mcap', ['bag_0.mcap', 'bag_1.mcap', 'bag_2.mcap', 'bag_3.mcap'])]


def test_split_by_size_and_on_demand(tmp_path):
    from mixcvar_ros.store.reader import BagReader
    with BagWriter(tmp_path / 'bag', compression='none', chunk_size=1024,
                   max_file_bytes=8192) as bag:
        bag.add_topic('/s', F64, qos_profile_yaml())
        for i in range(200):
            bag.write('/s', f64_cdr([i] * 34), i)
        bag.split()
        bag.split()  # nothing open: no empty file
        bag.write('/s', f64_cdr([200] * 34), 200)
    sizes = [f.size_bytes for f in bag.files]
    assert len(sizes) >= 5
    # split once a chunk takes a file past the limit: over it by at most a chunk + summary
    assert all(8192 <= s < 8192 + 8192 for s in sizes[:-2])
    assert bag.files[-1].message_count == 1
    with BagReader(tmp_path / 'bag') as reader:
        assert [m.log_time_ns for m in reader] == list(range(201))
        assert reader.problems == []


def test_disk_cap_drops_oldest_files(tmp_path):
    from rosbags.highlevel import AnyReader
    dropped = []
    with BagWriter(tmp_path / 'bag', max_file_messages=100, chunk_size=4096,
                   max_total_bytes=1, on_drop=dropped.append) as probe:
        probe.add_topic('/s', F64, qos_profile_yaml())
        for i in range(100):
            probe.write('/s', f64_cdr([i] * 34), i)
    one_file = probe.files[0].size_bytes
    cap = int(3.5 * one_file)
    with BagWriter(tmp_path / 'capped', max_file_messages=100, chunk_size=4096,
                   max_total_bytes=cap, on_drop=dropped.append) as bag:
        bag.add_topic('/s', F64, qos_profile_yaml())
        for i in range(1000):
            bag.write('/s', f64_cdr([i] * 34), i)
    names = sorted(p.name for p in (tmp_path / 'capped').glob('*.mcap'))
    assert names == ['capped_7.mcap', 'capped_8.mcap', 'capped_9.mcap']
    assert [d.path for d in bag.dropped_files] == [f'capped_{i}.mcap' for i in range(7)]
    assert dropped[-7:] == bag.dropped_files
    assert all(d.total_bytes_after <= cap for d in bag.dropped_files[-1:])
    assert bag.total_bytes <= cap
    info = yaml.safe_load((tmp_path / 'capped' / 'metadata.yaml').read_text())
    info = info['rosbag2_bagfile_information']
    assert info['relative_file_paths'] == names and info['message_count'] == 300
    assert info['topics_with_message_count'][0]['message_count'] == 300
    with AnyReader([tmp_path / 'capped']) as reader:
        assert [t for _, t, _ in reader.messages()] == list(range(700, 1000))


def test_config_and_use_errors(tmp_path):
    with pytest.raises(StoreConfigError, match='compression'):
        BagWriter(tmp_path / 'a', compression='gzip')
    with pytest.raises(StoreConfigError, match='max_total_bytes needs'):
        BagWriter(tmp_path / 'a', max_total_bytes=10)
    with pytest.raises(StoreConfigError, match='chunk_size'):
        BagWriter(tmp_path / 'a', chunk_size=-1)
    bag = BagWriter(tmp_path / 'bag')
    with pytest.raises(StoreConfigError, match='YAML list'):
        bag.add_topic('/s', F64, 'just a string')
    bag.add_topic('/s', F64, '')
    bag.add_topic('/s', 'std_msgs/Float64MultiArray', '')  # same type: fine
    with pytest.raises(StoreConfigError, match='was added as'):
        bag.add_topic('/s', U8, '')
    with pytest.raises(UnknownTopicError, match="'/other'"):
        bag.write('/other', b'', 0)
    bag.close()
    bag.close()
    with pytest.raises(StoreClosedError):
        bag.write('/s', f64_cdr([1]), 0)
    with pytest.raises(BagExistsError):
        BagWriter(tmp_path / 'bag')
    # a bag without messages still has one (empty) file, as rosbag2 writes
    assert [p.name for p in (tmp_path / 'bag').glob('*.mcap')] == ['bag_0.mcap']


def test_writer_does_not_import_rclpy(tmp_path):
    code = (
        'import sys\n'
        'class Block:\n'
        '    def find_spec(self, name, path=None, target=None):\n'
        "        if name.split('.')[0] in ('rclpy', 'std_msgs', 'rosidl_runtime_py'):\n"
        "            raise ImportError('blocked ' + name)\n"
        'sys.meta_path.insert(0, Block())\n'
        'from mixcvar_ros.store import BagWriter, BagReader\n'
        f"w = BagWriter({str(tmp_path / 'bag')!r})\n"
        f"w.add_topic('/s', {F64!r}, '')\n"
        "w.write('/s', b'\\x00\\x01\\x00\\x00' + bytes(12), 1)\n"
        'w.close()\n'
        f"print(len(list(BagReader({str(tmp_path / 'bag')!r}))))\n")
    run = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         cwd=REPO, timeout=60)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == '1'


CRASH_WRITER = """
import struct, sys, time
from mixcvar_ros.store import BagWriter
def cdr(i):
    return b'\\x00\\x01\\x00\\x00' + struct.pack('<III', 0, 0, 34) + bytes(4) + struct.pack(
        '<34d', *([float(i)] * 34))
def closed(info):
    print('closed', info.path, info.message_count, flush=True)
bag = BagWriter(sys.argv[1], max_file_messages=400, chunk_size=3000, on_file_closed=closed)
bag.add_topic('/state', 'std_msgs/msg/Float64MultiArray', '')
pause_at = int(sys.argv[2])
i = 0
while True:
    bag.write('/state', cdr(i), 1_000 + i)
    i += 1
    if i == pause_at:
        print('paused', flush=True)
        time.sleep(60)
"""


def _run_and_kill(bag_dir: Path, pause_at: int, closed_files: int) -> list[str]:
    """Start the writer, SIGKILL it once it printed enough; return the files it closed."""
    child = subprocess.Popen([sys.executable, '-c', CRASH_WRITER, str(bag_dir), str(pause_at)],
                             cwd=REPO, stdout=subprocess.PIPE, text=True)
    closed = []
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            line = child.stdout.readline()
            if line.startswith('closed'):
                closed.append(line.split()[1])
            if line.startswith('paused') or len(closed) >= closed_files or not line:
                break
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=10)
    finally:
        if child.poll() is None:
            os.kill(child.pid, signal.SIGKILL)
            child.wait()
        child.stdout.close()
    return closed


def _read_crashed(bag_dir: Path) -> tuple[Any, list[str], list[int]]:
    import warnings
    from mixcvar_ros.store.reader import BagReader
    info = yaml.safe_load((bag_dir / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    with warnings.catch_warnings():
        warnings.simplefilter('ignore')
        reader = BagReader(bag_dir)
    with reader:
        times = [m.log_time_ns for m in reader]
    return reader, info['relative_file_paths'], times


def test_kill_9_with_a_file_open_keeps_its_complete_chunks(tmp_path):
    from rosbags.highlevel import AnyReader
    bag_dir = tmp_path / 'bag'
    closed = _run_and_kill(bag_dir, pause_at=3 * 400 + 250, closed_files=99)
    assert closed == ['bag_0.mcap', 'bag_1.mcap', 'bag_2.mcap']
    reader, listed, times = _read_crashed(bag_dir)
    assert listed == closed
    reports = {Path(f.path).name: f for f in reader.files}
    for name in listed:  # closed files: complete, no problems, every message
        assert reports[name].complete and not reports[name].problems
        assert reports[name].messages_kept == 400
    open_file = reports['bag_3.mcap']
    assert not open_file.listed and not open_file.complete
    assert open_file.chunks >= 20 and open_file.messages_kept >= 250 - 12  # all but one chunk
    problems = [p.problem for p in open_file.problems]
    assert any(p.startswith('truncated') for p in problems)
    assert any('not listed' in p.problem and p.file.endswith('bag_3.mcap')
               for p in reader.problems)
    # nothing lost but the open file's unfinished chunk: a gap-free prefix of what was written
    assert times == list(range(1_000, 1_000 + 1200 + open_file.messages_kept))
    with AnyReader([bag_dir]) as third_party:  # the listed files are a valid rosbag2 bag
        assert sum(1 for _ in third_party.messages()) == 1200
    from mixcvar_ros.store.reader import BagReader
    with BagReader(bag_dir, include_unlisted=False) as closed_only:
        assert closed_only.problems == [] and closed_only.message_count == 1200


def test_kill_9_at_a_random_moment_leaves_a_readable_bag(tmp_path):
    for attempt in range(3):
        bag_dir = tmp_path / f'bag{attempt}'
        closed = _run_and_kill(bag_dir, pause_at=-1, closed_files=3 + attempt)
        assert len(closed) >= 3
        reader, listed, times = _read_crashed(bag_dir)
        assert closed[:3] == listed[:3]
        for report in reader.files:
            if report.listed:
                assert report.complete and report.messages_kept == 400
        assert times == list(range(1_000, 1_000 + len(times)))
        assert len(times) >= 400 * len(listed)


def bench(n: int = 100_000, compressions: tuple[str, ...] = ('none', 'lz4', 'zstd'),
          repeats: int = 3) -> list[dict[str, Any]]:
    """Messages/s of BagWriter vs a raw mcap Writer (and BagReader vs mcap's reader), same data.

    rclpy-serialized Float64MultiArray with 34 doubles (292 bytes); best of ``repeats``.
    """
    from mcap.reader import make_reader
    from mcap.writer import CompressionType, Writer
    from mixcvar_ros.store.reader import BagReader
    data = rclpy_f64([0.25 * k for k in range(34)])
    assert len(data) == 292
    kinds = {'none': CompressionType.NONE, 'lz4': CompressionType.LZ4,
             'zstd': CompressionType.ZSTD}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for compression in compressions:
            best: dict[str, float] = {}
            for rep in range(repeats):
                raw_path = Path(tmp, f'raw_{compression}_{rep}.mcap')
                start = time.perf_counter()
                with open(raw_path, 'wb') as stream:
                    writer = Writer(stream, compression=kinds[compression])
                    writer.start(profile='ros2')
                    schema = writer.register_schema(F64, 'ros2msg', full_definition(F64).encode())
                    channel = writer.register_channel('/state', 'cdr', schema,
                                                      {'offered_qos_profiles': ''})
                    for i in range(n):
                        writer.add_message(channel, i, data, i)
                    writer.finish()
                raw = n / (time.perf_counter() - start)
                start = time.perf_counter()
                with BagWriter(Path(tmp, f'bag_{compression}_{rep}'),
                               compression=compression) as bag:
                    bag.add_topic('/state', F64, qos_profile_yaml())
                    for i in range(n):
                        bag.write('/state', data, i)
                ours = n / (time.perf_counter() - start)
                start = time.perf_counter()
                with open(raw_path, 'rb') as stream:
                    count = sum(1 for _ in make_reader(stream).iter_messages())
                raw_read = count / (time.perf_counter() - start)
                start = time.perf_counter()
                with BagReader(Path(tmp, f'bag_{compression}_{rep}')) as reader:
                    count = sum(1 for _ in reader)
                ours_read = count / (time.perf_counter() - start)
                for key, value in (('raw_write', raw), ('write', ours), ('raw_read', raw_read),
                                   ('read', ours_read)):
                    best[key] = max(best.get(key, 0.0), value)
            rows.append({'compression': compression, **best})
    return rows


def test_write_throughput_close_to_raw_mcap():
    rows = bench(n=40_000, compressions=('zstd',), repeats=2)
    for row in rows:
        print(f"\n{row['compression']}: BagWriter {row['write']:,.0f} msg/s, raw mcap Writer "
              f"{row['raw_write']:,.0f} msg/s; BagReader {row['read']:,.0f} msg/s, raw mcap "
              f"reader {row['raw_read']:,.0f} msg/s")
        assert row['write'] >= 0.6 * row['raw_write']


if __name__ == '__main__':
    # nothing here starts DDS, but keep to the project's rule for any process touching ROS
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    os.environ.setdefault('ROS_DOMAIN_ID', '42')
    count = int(sys.argv[1]) if len(sys.argv) > 1 else 200_000
    print(f'{count} messages of 292 bytes (rclpy-serialized Float64MultiArray, 34 doubles), '
          'best of 3, msg/s')
    print('| compression | BagWriter | raw mcap Writer | ratio | BagReader | raw mcap reader |')
    print('|---|---|---|---|---|---|')
    for row in bench(count):
        print(f"| {row['compression']} | {row['write']:,.0f} | {row['raw_write']:,.0f} | "
              f"{row['write'] / row['raw_write']:.2f} | {row['read']:,.0f} | "
              f"{row['raw_read']:,.0f} |")


@pytest.mark.parametrize('filled_by', ['the bag', 'another file'])
def test_a_full_disk_still_ends_with_a_bag_every_reader_opens(small_disk, fill_disk, filled_by):
    """metadata.yaml from the start; the write that fills the disk goes into the reserve."""
    from rosbags.highlevel import AnyReader

    from mixcvar_ros.store.errors import StoreFullError
    bag = small_disk / 'bag'
    writer = BagWriter(bag, chunk_size=64 * 1024)
    writer.add_topic('/exp/state', F64, qos_profile_yaml(depth=10))
    assert (bag / 'metadata.yaml').is_file()
    with pytest.raises(StoreFullError, match='the disk is full'):
        for i in range(10**6):
            writer.write('/exp/state', f64_cdr([float(i)] * 100), 1_000 + i)
            if i == 200 and filled_by == 'another file':
                fill_disk(small_disk)           # as a run's checkpoints would
    kept = writer.message_count
    writer.close()
    assert sorted(p.name for p in bag.iterdir()) == ['bag_0.mcap', 'metadata.yaml']
    with AnyReader([bag]) as reader:
        values = [reader.deserialize(raw, c.msgtype).data[0] for c, _, raw in reader.messages()]
    assert values == [float(i) for i in range(kept)] and kept > 200
    listed = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert listed['message_count'] == kept and listed['relative_file_paths'] == ['bag_0.mcap']
