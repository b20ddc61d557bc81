"""What the rollout node writes: a bag that third-party readers open, and crash safety."""

import csv
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from rosbags.highlevel import AnyReader
from std_srvs.srv import SetBool

from mixcvar_ros.store import BagReader

REPO = Path(__file__).resolve().parents[3]


def test_rollout_bag_opens_with_rosbags_and_mcap_ros2(graph, tmp_path):
    g = graph('-p', 'max_updates:=3', '-p', 'batch_size:=10', '-p', 'num_envs:=5',
              '-p', 'store_split_episodes:=10', '-p', f'run_dir:={tmp_path}')
    g.run()
    rollout = g.node('rollout')
    steps = rollout.assembler.steps
    g.close()                                         # closes the store and metadata.yaml
    bag = tmp_path / 'bag'
    files = sorted(bag.glob('*.mcap'))
    assert len(files) >= 3                            # split every 10 episodes
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert meta['storage_identifier'] == 'mcap' and meta['version'] == 9
    assert [f['path'] for f in meta['files']] == [f.name for f in files]

    # rosbags: the bag directory, every message deserialized with its type.
    counts, stepped, metrics_updates = {}, 0, []
    with AnyReader([bag]) as reader:
        for connection, _, raw in reader.messages():
            counts[connection.topic] = counts.get(connection.topic, 0) + 1
            msg = reader.deserialize(raw, connection.msgtype)
            assert connection.msgtype in ('std_msgs/msg/Float64MultiArray',
                                          'std_msgs/msg/Int64MultiArray',
                                          'diagnostic_msgs/msg/DiagnosticArray')
            if connection.topic == '/metrics':          # a row, its columns by name
                values = {kv.key: float(kv.value) for kv in msg.status[0].values}
                metrics_updates.append(values['update'])
            if connection.topic == '/reward':
                label = msg.layout.dim[1].label
                fields = label.split('|')[1].split(',')
                width = msg.layout.dim[1].size
                rows = np.asarray(msg.data)[msg.layout.data_offset:].reshape(-1, width)
                stepped += int(rows[:, fields.index('stepped')].sum())
    assert stepped == steps
    assert counts['/state'] == counts['/action'] == counts['/reward']
    assert counts['/collect'] == 3
    assert metrics_updates and metrics_updates == sorted(metrics_updates)   # the last may lag
    assert sum(counts.values()) == meta['message_count']

    # mcap + mcap_ros2: decode every message without rclpy.
    decoded = 0
    for path in files:
        with path.open('rb') as fh:
            reader = make_reader(fh, decoder_factories=[DecoderFactory()])
            assert reader.get_header().profile == 'ros2'
            for schema, channel, message, msg in reader.iter_decoded_messages():
                assert schema.encoding == 'ros2msg' and channel.message_encoding == 'cdr'
                assert 'offered_qos_profiles' in channel.metadata
                decoded += 1
    assert decoded == meta['message_count']


def test_kill_9_mid_run_keeps_closed_files_and_the_readable_part(tmp_path):
    env = dict(os.environ)
    proc = subprocess.Popen(
        [sys.executable, '-m', 'mixcvar_ros', 'learner', '--ros-args',
         '-p', 'max_updates:=100000', '-p', 'batch_size:=10', '-p', 'num_envs:=5',
         '-p', 'store_split_episodes:=20', '-p', f'run_dir:={tmp_path}'],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    bag = tmp_path / 'bag'
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and len(list(bag.glob('*.mcap'))) < 4:
            time.sleep(0.1)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    files = sorted(bag.glob('*.mcap'), key=lambda p: int(p.stem.rsplit('_', 1)[1]))
    assert len(files) >= 4
    listed = yaml.safe_load((bag / 'metadata.yaml').read_text())[
        'rosbag2_bagfile_information']['files']
    # Every file metadata.yaml lists is closed and complete: its summary reads back.
    for entry in listed:
        with (bag / entry['path']).open('rb') as fh:
            summary = make_reader(fh).get_summary()
        assert summary is not None and summary.statistics.message_count == entry['message_count']
    reader = BagReader(bag, warn=False)
    messages = list(reader)
    assert messages                                   # the readable part is kept
    assert len(messages) >= sum(e['message_count'] for e in listed)
    assert all(p.file.endswith(files[-1].name) for p in reader.problems)


def test_record_false_writes_nothing_and_trains_the_same(graph, tmp_path):
    runs = {}
    for record in ('true', 'false'):
        g = graph('-p', 'max_updates:=2', '-p', 'batch_size:=10', '-p', 'num_envs:=5',
                  '-p', 'algorithm:=cvar_pg', '-p', 'seed:=2', '-p', f'record:={record}',
                  '-p', f'run_dir:={tmp_path / record}')
        run_dir = g.run()
        assert g.node('rollout').episodes_published == 20
        g.close()
        with (run_dir / 'metrics.csv').open() as fh:
            runs[record] = [{k: v for k, v in row.items() if k != 'wall_time_s'}
                            for row in csv.DictReader(fh)]
    assert (tmp_path / 'true' / 'bag' / 'metadata.yaml').is_file()
    assert not (tmp_path / 'false' / 'bag').exists()
    assert runs['true'] == runs['false']


def test_record_false_is_refused_when_iql_needs_the_store(tmp_path):
    result = subprocess.run(
        [sys.executable, '-m', 'mixcvar_ros', 'learner', '--ros-args', '-p',
         'experiment:=inverted_pendulum', '-p', 'record:=false', '-p', f'run_dir:={tmp_path}',
         '-r', f'__ns:=/record_{os.getpid()}'],
        cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert 'record:=false' in result.stderr and 'neutral_source iql' in result.stderr


def test_an_iql_request_finds_its_batch_in_the_store_though_the_batch_did_not_flush(
        graph, tmp_path):
    # A collect request that reaches the rollout after some of its episodes ended (a learner
    # restarted in another process, discovered late) leaves batch_left above 0 when the batch
    # ends, so its last episode does not flush; the IQL request must find the batch anyway.
    g = graph('-p', 'experiment:=inverted_pendulum', '-p', 'hidden_sizes:=[32, 32]',
              '-p', 'batch_size:=6', '-p', 'iql_every:=1', '-p', 'max_updates:=2',
              '-p', 'iql_batch_size:=32', '-p', 'iql_transitions:=64',
              '-p', f'run_dir:={tmp_path}')
    bridge, rollout, iql = g.node('sim_bridge'), g.node('rollout'), g.node('iql')
    found = []                                        # what each IQL update found stored
    train_once = iql.train_once

    def spied_train_once():
        iql.refresh_index()
        found.append(iql.index.episodes_ended)
        return train_once()
    iql.train_once = spied_train_once
    bridge.on_pause(SetBool.Request(data=True), SetBool.Response())    # hold the first step
    g.spin_until(lambda: rollout.batch_left == 6 and bridge.held)
    rollout.batch_left = 10**6
    bridge.on_pause(SetBool.Request(data=False), SetBool.Response())
    g.run()
    assert found == [6]               # not the flushed part only, after a 5 s wait
