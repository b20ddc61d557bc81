"""reindex: a bag left by a SIGKILL becomes a normal bag for rosbags and mcap's readers."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml
from mcap.reader import make_reader
from rosbags.highlevel import AnyReader

from mixcvar_ros.store import BagReader, BagWriter, StoreError, qos_profile_yaml
from mixcvar_ros.store.reindex import reindex
from mixcvar_ros.store.transitions import TransitionIndex

REPO = Path(__file__).resolve().parents[3]
WRITER = textwrap.dedent('''
    import array, sys, time
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray
    from mixcvar_ros.store import BagWriter, qos_profile_yaml
    writer = BagWriter(sys.argv[1], chunk_size=4096, max_file_messages=int(sys.argv[2]))
    writer.add_topic('/x/state', 'std_msgs/msg/Float64MultiArray', qos_profile_yaml(depth=10))
    for i in range(int(sys.argv[3])):
        msg = Float64MultiArray()
        msg.data = array.array('d', [float(i)] * 8)
        writer.write('/x/state', serialize_message(msg), 1000 + i)
    print('written', flush=True)
    time.sleep(60)
''')


def killed_bag(tmp_path: Path, per_file: int = 3000, total: int = 5000) -> Path:
    """Write messages 0..total-1 in a subprocess and SIGKILL it with a file still open."""
    bag = tmp_path / 'bag'
    process = subprocess.Popen([sys.executable, '-c', WRITER, str(bag), str(per_file),
                                str(total)], cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert process.stdout.readline().strip() == 'written'
    process.send_signal(signal.SIGKILL)
    process.wait()
    return bag


def values_read_by_rosbags(bag: Path) -> list[float]:
    """Return the first value of every message, as the rosbags library reads them."""
    with AnyReader([bag]) as reader:
        return [reader.deserialize(raw, conn.msgtype).data[0]
                for conn, _, raw in reader.messages()]


def test_a_crashed_bag_reads_everywhere_after_reindex(tmp_path):
    bag = killed_bag(tmp_path)
    closed, crashed = bag / 'bag_0.mcap', bag / 'bag_1.mcap'
    with pytest.raises(Exception):                  # no footer: mcap's seeking reader fails
        with crashed.open('rb') as fh:
            list(make_reader(fh).iter_messages())
    listed = yaml.safe_load((bag / 'metadata.yaml').read_text())
    assert listed['rosbag2_bagfile_information']['relative_file_paths'] == ['bag_0.mcap']
    kept_inode = closed.stat().st_ino
    readable = BagReader(bag, warn=False).message_count     # what our reader recovers

    report = reindex(bag)
    assert [(f.path.name, f.rewritten) for f in report.files] == [
        ('bag_0.mcap', False), ('bag_1.mcap', True)]
    assert closed.stat().st_ino == kept_inode                # the complete file is untouched
    assert report.messages == readable and 4000 < readable <= 5000
    values = values_read_by_rosbags(bag)
    assert values == [float(i) for i in range(readable)]    # a gap-free prefix, in order
    with crashed.open('rb') as fh:
        seeking = [m.log_time for _, _, m in make_reader(fh).iter_messages()]
    assert seeking == list(range(1000 + 3000, 1000 + readable))
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['relative_file_paths'] == ['bag_0.mcap', 'bag_1.mcap']
    assert meta['message_count'] == readable
    assert BagReader(bag, warn=False).problems == []
    assert reindex(bag).files[1].rewritten is False           # a second run changes nothing


def test_reindex_command_line(tmp_path):
    bag = killed_bag(tmp_path, per_file=100000, total=3000)
    run = subprocess.run([sys.executable, '-m', 'mixcvar_ros', 'reindex', str(bag)], cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert 'bag_0.mcap: repaired' in run.stdout and 'metadata.yaml: written, 1 files' in run.stdout
    assert len(values_read_by_rosbags(bag)) > 2000
    missing = subprocess.run([sys.executable, '-m', 'mixcvar_ros', 'reindex',
                              str(tmp_path / 'nothing')], cwd=REPO, capture_output=True,
                             text=True, timeout=60)
    assert missing.returncode == 2 and 'not a bag directory' in missing.stderr


def test_garbage_metadata_falls_back_to_the_mcap_files(tmp_path):
    bag = killed_bag(tmp_path)
    reindex(bag)
    (bag / 'metadata.yaml').write_bytes(os.urandom(400) + b'\xff\xfe')
    with BagReader(bag, warn=False) as reader:
        assert reader.message_count > 4000
        assert any('unreadable metadata.yaml' in p.problem for p in reader.problems)
    with pytest.raises(StoreError):
        TransitionIndex(bag, warn=False)       # no state/action/reward topics: named, not a crash
    reindex(bag)                               # and reindex writes a good one again
    assert yaml.safe_load((bag / 'metadata.yaml').read_text())


def test_a_bag_continued_in_new_files_keeps_the_old_ones(tmp_path):
    bag = killed_bag(tmp_path)
    repaired = []
    writer = BagWriter(bag, append=True, custom_data={'resumed': 'yes'},
                       on_repair=repaired.append)
    assert [r.path.name for r in repaired] == ['bag_1.mcap']
    assert writer.next_file_name == 'bag_2.mcap'
    writer.add_topic('/x/state', 'std_msgs/msg/Float64MultiArray', qos_profile_yaml(depth=10))
    import array
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray
    writer.write('/x/state', serialize_message(Float64MultiArray(
        data=array.array('d', [-1.0] * 8))), 10 ** 9)
    writer.close()
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['relative_file_paths'] == ['bag_0.mcap', 'bag_1.mcap', 'bag_2.mcap']
    assert meta['custom_data'] == {'resumed': 'yes'}
    assert len(values_read_by_rosbags(bag)) == meta['message_count']
    with pytest.raises(StoreError, match='already holds a bag'):
        BagWriter(bag)


def test_reindex_on_a_full_disk_refuses_cleanly_and_keeps_a_backup(small_disk, fill_disk):
    bag = killed_bag(small_disk, per_file=100000, total=3000)      # one crashed file
    crashed = bag / 'bag_0.mcap'
    original = crashed.read_bytes()
    (bag / '.store_reserve').unlink(missing_ok=True)     # a full disk has none left either
    fill_disk(small_disk)
    command = [sys.executable, '-m', 'mixcvar_ros', 'reindex', str(bag)]
    full = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert full.returncode == 1 and 'Traceback' not in full.stderr
    assert full.stderr.startswith(f'reindex: {bag}: ') and 'No space left on device' in \
        full.stderr and 'nothing was changed' in full.stderr
    assert sorted(p.name for p in bag.iterdir()) == ['bag_0.mcap', 'metadata.yaml']
    assert crashed.read_bytes() == original
    (small_disk / 'filler').unlink()
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert 'bag_0.mcap: repaired' in done.stdout and 'kept as bag_0.mcap.orig' in done.stdout
    assert (bag / 'bag_0.mcap.orig').read_bytes() == original
    assert len(values_read_by_rosbags(bag)) > 2000
    (bag / 'bag_0.mcap').write_bytes(original)                  # crashed again
    plain = subprocess.run([*command, '--no-backup'], cwd=REPO, capture_output=True, text=True,
                           timeout=60)
    assert plain.returncode == 0 and '.orig' not in plain.stdout
    assert (bag / 'bag_0.mcap.orig').read_bytes() == original   # the first backup, untouched
