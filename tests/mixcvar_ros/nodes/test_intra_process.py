"""In-process delivery of the step topics and episodes in a hosted graph."""

import csv
from collections import Counter
from pathlib import Path

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, UInt8MultiArray

from mixcvar_ros.nodes import records
from mixcvar_ros.nodes.bus import local_bus
from mixcvar_ros.nodes.policy import load_learner_weights
from msg_schemas.codec import decode_episode, decode_weights
from msg_schemas.qos import TOPIC_TYPES, qos_for

PENDULUM_IQL = ['-p', 'experiment:=inverted_pendulum', '-p', 'batch_size:=6', '-p',
                'num_envs:=3', '-p', 'iql_every:=1', '-p', 'iql_batch_size:=32', '-p',
                'iql_transitions:=256', '-p', 'hidden_sizes:=[32, 32]', '-p', 'max_updates:=3',
                '-p', 'seed:=4']


def rows_without_wall_time(run_dir):
    with (Path(run_dir) / 'metrics.csv').open() as fh:
        return [{k: v for k, v in r.items() if k != 'wall_time_s'} for r in csv.DictReader(fh)]


class Observer(Node):
    """A reader outside RecordIO (as `ros2 topic echo` would be) on state and episodes."""

    def __init__(self, context):
        super().__init__('observer', context=context)
        self.states, self.episodes = [], []
        self.create_subscription(Float64MultiArray, 'state', self.states.append,
                                 qos_for('state'), raw=True)
        self.create_subscription(UInt8MultiArray, 'episodes',
                                 lambda m: self.episodes.append(decode_episode(m)),
                                 qos_for('episodes'))


def test_in_process_delivery_changes_nothing_but_the_transport(graph, tmp_path):
    runs = {}
    for mode in ('true', 'false'):
        g = graph(*PENDULUM_IQL, '-p', f'intra_process:={mode}', '-p',
                  f'run_dir:={tmp_path / mode}')
        bus = local_bus(g.context)
        assert (bus is not None) == (mode == 'true')
        runs[mode] = rows_without_wall_time(g.run())
        if bus is not None:
            assert bus.topics == set(TOPIC_TYPES) - {'shutdown'}
            assert g.learner.io.bus is bus       # the learner is one of the local readers
            assert not bus.echoes                # nobody outside: nothing went out on DDS
            # every state went to the policy and the rollout, every episode to learner + iql
            steps = int(runs[mode][-1]['env_steps'])
            assert bus.delivered >= 2 * steps // 3 + 2 * 18
            for _ in range(20):                # what was queued when the learner finished
                g.executor.spin_once(timeout_sec=0.01)
            assert not bus.pending
        assert sum(n.io.dropped.total for n in (g.learner, *g.hosted)) == 0
        g.close()
    assert runs['true'] == runs['false']
    assert len(runs['true']) == 3


def test_readers_outside_still_get_everything_and_nodes_no_duplicates(graph, tmp_path):
    plain = graph(*PENDULUM_IQL, '-p', f'run_dir:={tmp_path / "plain"}')
    expected = rows_without_wall_time(plain.run())
    plain.close()

    g = graph(*PENDULUM_IQL, '-p', f'run_dir:={tmp_path / "observed"}')
    observer = Observer(g.context)
    g.executor.add_node(observer)
    try:
        # The bridge holds the first state until the rollout is there; wait for the observer
        # to be matched as well, so that it sees the run from its first step.
        g.spin_until(lambda: g.node('sim_bridge').io._publishers['state']
                     .get_subscription_count() >= 3)
        rows = rows_without_wall_time(g.run())
        # DDS copies (the observer's, and the local readers' echoes to recognise) may still
        # be queued behind the in-process deliveries.
        bus = local_bus(g.context)
        g.spin_until(lambda: len(observer.episodes) >= 18 and not bus.echoes, timeout=30)
        for _ in range(50):
            g.executor.spin_once(timeout_sec=0.01)
    finally:
        g.executor.remove_node(observer)
        observer.destroy_node()
    assert rows == expected                          # no message reached a node twice
    assert sum(n.io.dropped.total for n in (g.learner, *g.hosted)) == 0
    assert len(observer.episodes) == 18              # 3 updates x N = 6
    assert len(observer.states) > 18
    assert not local_bus(g.context).echoes           # every DDS copy was recognised


def test_debug_mode_checks_every_in_process_record_against_its_bytes(graph, tmp_path,
                                                                     monkeypatch):
    """MIXCVAR_CHECK_RECORDS: each record readers get equals what its CDR decodes to."""
    checked = Counter()
    real = records.check_record

    def counting(name, payload):
        checked[name] += 1
        real(name, payload)
    monkeypatch.setattr(records, 'CHECK_RECORDS', True)
    monkeypatch.setattr(records, 'check_record', counting)
    g = graph(*PENDULUM_IQL, '-p', f'run_dir:={tmp_path / "checked"}')
    rows = rows_without_wall_time(g.run())
    g.close()
    assert set(checked) == set(TOPIC_TYPES) - {'shutdown'}
    steps = int(rows[-1]['env_steps'])
    assert checked['episodes'] == 18 and checked['state'] == checked['reward'] >= steps // 3
    monkeypatch.setattr(records, 'CHECK_RECORDS', False)
    plain = graph(*PENDULUM_IQL, '-p', f'run_dir:={tmp_path / "plain"}')
    assert rows_without_wall_time(plain.run()) == rows


def test_a_reader_outside_that_comes_late_gets_the_latest_weights(graph, tmp_path):
    """Latched topics: the first reader outside gets the history (here the last weights)."""
    g = graph(*PENDULUM_IQL, '-p', f'run_dir:={tmp_path / "late"}')
    g.run()
    late = Node('late_reader', context=g.context)
    got = []
    late.create_subscription(UInt8MultiArray, 'weights/policy',
                             lambda m: got.append(decode_weights(m)), qos_for('weights/policy'))
    g.executor.add_node(late)
    try:
        g.spin_until(lambda: got, timeout=30)
    finally:
        g.executor.remove_node(late)
        late.destroy_node()
    policy = g.node('policy')
    assert load_learner_weights(policy.policy, got[-1], mix=True).version == 3
