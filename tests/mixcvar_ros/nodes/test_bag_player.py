"""The bag player: order, bytes, namespaces, timing, QoS, damaged bags, parameters, the CLI."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

from diagnostic_msgs.msg import DiagnosticArray
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, Int64MultiArray

from mixcvar_ros.nodes.bag_player import BagPlayerNode, recorded_namespace, replay_name
from mixcvar_ros.nodes.records import subscriber_qos
from mixcvar_ros.store import BagReader, BagWriter, qos_profile_yaml
from msg_schemas.qos import offered_qos, offered_qos_yaml, qos_for

REPO = Path(__file__).resolve().parents[3]
F64 = 'std_msgs/msg/Float64MultiArray'
I64 = 'std_msgs/msg/Int64MultiArray'
GRAPH_TOPICS = {'state': Float64MultiArray, 'action': Float64MultiArray,
                'reward': Float64MultiArray, 'collect': Int64MultiArray,
                'metrics': DiagnosticArray}


class Harness:
    """Nodes in one fresh rclpy context on one SingleThreadedExecutor, stepped by spin_once."""

    def __init__(self) -> None:
        self.context = rclpy.Context()
        rclpy.init(args=[], context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.nodes: list[Node] = []

    def add(self, node: Node) -> Node:
        """Put a node on the executor (destroyed at close)."""
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def replay(self, bag: Path, namespace: str = '/', **params) -> BagPlayerNode:
        """Create a bag player of a bag with parameter values."""
        overrides = [Parameter('bag', value=str(bag))]
        overrides += [Parameter(name, value=value) for name, value in params.items()]
        return self.add(BagPlayerNode(context=self.context, namespace=namespace,
                                      parameter_overrides=overrides))

    def recorder(self, namespace: str, topics: dict[str, tuple[type, QoSProfile]],
                 name: str = 'recorder') -> list[tuple[str, bytes, float]]:
        """Subscribe raw to topics; return the list (topic, CDR bytes, arrival time) fills."""
        node = self.add(Node(name, namespace=namespace, context=self.context))
        got: list[tuple[str, bytes, float]] = []
        for topic, (msg_type, qos) in topics.items():
            node.create_subscription(
                msg_type, topic,
                lambda data, t=topic: got.append((t, bytes(data), time.monotonic())),
                qos, raw=True)
        return got

    def spin_until(self, predicate, timeout: float = 20.0) -> None:
        """Spin until predicate() or fail after timeout seconds."""
        deadline = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < deadline, 'no progress before the timeout'
            self.executor.spin_once(timeout_sec=0.05)

    def spin_for(self, seconds: float) -> None:
        """Spin for a while (to see that nothing more arrives)."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)

    def close(self) -> None:
        """Destroy the nodes and shut the context down."""
        for node in reversed(self.nodes):
            self.executor.remove_node(node)
            node.destroy_node()
        rclpy.shutdown(context=self.context)


@pytest.fixture
def harness():
    """Return a Harness, closed at teardown."""
    made = Harness()
    yield made
    made.close()


def graph_recorder_topics() -> dict[str, tuple[type, QoSProfile]]:
    """Return the graph's recorded topics with the QoS the graph's own subscribers use."""
    return {name: (msg_type, subscriber_qos(name)) for name, msg_type in GRAPH_TOPICS.items()}


def state_cdr(i: int) -> bytes:
    """CDR of a Float64MultiArray holding i (its padding bytes differ from call to call)."""
    return serialize_message(Float64MultiArray(data=[float(i)] * 4))


def write_bag(path: Path, messages: list[tuple[str, int, bytes]], **options) -> Path:
    """Write (topic, log time in ms, CDR) into a bag; topics named /<ns>/<graph topic>."""
    with BagWriter(path, **options) as bag:
        for topic in dict.fromkeys(t for t, _, _ in messages):
            if topic.endswith('/clock'):
                bag.add_topic(topic, 'rosgraph_msgs/msg/Clock',
                              qos_profile_yaml(depth=10, reliability='best_effort'))
            else:
                name = topic.rsplit('/', 1)[1]
                bag.add_topic(topic, I64 if name == 'collect' else F64,
                              offered_qos_yaml(qos_for(name)))
        for topic, ms, data in messages:
            bag.write(topic, data, 1_000_000_000_000 + ms * 1_000_000)
    return path


# -- a bag the node graph recorded ------------------------------------------------------------

def test_graph_bag_replays_into_another_namespace_in_order_byte_identical(
        graph, harness, tmp_path):
    g = graph('-p', 'max_updates:=2', '-p', 'batch_size:=6', '-p', 'num_envs:=3',
              '-p', f'run_dir:={tmp_path}')
    g.run()
    g.close()                                   # the rollout closes the store
    with BagReader(tmp_path / 'bag') as reader:
        recorded = [(m.topic.rsplit('/', 1)[1], m.data) for m in reader]
        assert not reader.problems
    assert {t for t, _ in recorded} == set(GRAPH_TOPICS) and len(recorded) > 100

    got = harness.recorder('/other', graph_recorder_topics())
    original = harness.recorder('/', graph_recorder_topics(), name='spy')
    replay = harness.replay(tmp_path / 'bag', '/other', rate=0.0)
    assert {t.name for t in replay.topics.values()} == {f'/other/{t}' for t in GRAPH_TOPICS}
    assert replay.topics['/collect'].qos.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert replay.topics['/state'].qos.depth == 100
    harness.spin_until(lambda: replay.finished and len(got) >= len(recorded))
    assert [(t, data) for t, data, _ in got] == recorded        # every one, in order, same bytes
    assert replay.published == len(recorded)
    assert replay.counts['/state'] == sum(1 for t, _ in recorded if t == 'state')
    harness.spin_for(0.2)
    assert len(got) == len(recorded) and original == []       # nothing leaked into '/'

    # collect kept its durability: a subscriber that comes late still gets the last request.
    late = harness.recorder('/other', {'collect': (Int64MultiArray, subscriber_qos('collect'))},
                            name='late')
    harness.spin_until(lambda: late)
    assert late[0][1] == [data for t, data in recorded if t == 'collect'][-1]


# -- timing -------------------------------------------------------------------------------------

@pytest.mark.parametrize('rate', [1.0, 2.0])
def test_rate_scales_the_recorded_timing(harness, tmp_path, rate):
    offsets = [0, 20, 40, 60, 80, 100, 400, 420, 440, 460, 480, 500]    # a 300 ms gap
    messages = [('/exp1/state', ms, state_cdr(i)) for i, ms in enumerate(offsets)]
    messages.insert(6, ('/exp1/collect', 250, serialize_message(Int64MultiArray(data=[7]))))
    bag = write_bag(tmp_path / 'bag', messages)
    got = harness.recorder('/exp1', {'state': (Float64MultiArray, subscriber_qos('state')),
                                     'collect': (Int64MultiArray, subscriber_qos('collect'))})
    replay = harness.replay(bag, '/exp1', rate=rate)
    harness.spin_until(lambda: replay.finished and len(got) == len(messages))
    assert [data for _, data, _ in got] == [data for _, _, data in messages]
    start = got[0][2]
    arrived = [(t - start) * 1e3 for _, _, t in got]
    expected = [ms / rate for _, ms, _ in messages]
    # Timer and executor jitter on a busy 2-core machine: a few ms typically; 30 ms allowed.
    errors = [a - e for a, e in zip(arrived, expected)]
    assert max(abs(e) for e in errors) < 30, errors
    gap = arrived[7] - arrived[5]                # the 300 ms gap around collect, scaled
    assert abs(gap - 300 / rate) < 30


def test_rate_zero_is_not_timed_and_rate_changes_live(harness, tmp_path):
    messages = [('/exp1/state', 100 * i, state_cdr(i)) for i in range(20)]      # 1.9 s
    bag = write_bag(tmp_path / 'bag', messages)
    got = harness.recorder('/', {'state': (Float64MultiArray, subscriber_qos('state'))})
    replay = harness.replay(bag, '/', rate=0.0)
    t0 = time.monotonic()
    harness.spin_until(lambda: replay.finished and len(got) == 20)
    assert time.monotonic() - t0 < 1.0

    slow = harness.replay(bag, '/', rate=0.5)                # would take 3.8 s
    harness.spin_until(lambda: slow.published >= 2)
    assert slow.set_parameters([Parameter('rate', value=0.0)])[0].successful
    t0 = time.monotonic()
    harness.spin_until(lambda: slow.finished)
    assert time.monotonic() - t0 < 1.0 and slow.published == 20


# -- names, topics, QoS --------------------------------------------------------------------------

def test_remap_namespace_topics_filter_and_absolute_names(harness, tmp_path):
    messages = [('/exp1/state', 0, state_cdr(0)),
                ('/clock', 1, serialize_message(Clock())),
                ('/exp1/collect', 2, serialize_message(Int64MultiArray(data=[1]))),
                ('/exp1/state', 3, state_cdr(1))]
    bag = write_bag(tmp_path / 'bag', messages)
    best_effort = QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT)
    got = harness.recorder('/b', {'state': (Float64MultiArray, subscriber_qos('state')),
                                  'collect': (Int64MultiArray, subscriber_qos('collect')),
                                  '/clock': (Clock, best_effort)})
    replay = harness.replay(bag, '/b', rate=0.0, remap_namespace='/exp1',
                            topics=['state', '/clock'])
    mapping = {recorded: t.name for recorded, t in replay.topics.items()}
    assert mapping == {'/exp1/state': '/b/state', '/clock': '/clock'}
    assert replay.topics['/clock'].qos.reliability == ReliabilityPolicy.BEST_EFFORT
    harness.spin_until(lambda: replay.finished and len(got) == 3)
    assert [t for t, _, _ in got] == ['state', '/clock', 'state']


def test_namespace_helpers():
    assert recorded_namespace(['/exp1/state', '/exp1/weights/policy', '/clock']) == '/exp1'
    assert recorded_namespace(['/a/exp1/state', '/a/exp2/state']) == '/a'
    assert recorded_namespace(['/state', '/reward']) == '/'
    assert recorded_namespace(['/chatter']) == '/'
    assert replay_name('/exp1/state', '/exp1') == 'state'
    assert replay_name('/exp10/state', '/exp1') == '/exp10/state'
    assert replay_name('/exp1/state', '/') == 'exp1/state'
    merged = offered_qos(offered_qos_yaml('collect') + '\n' + offered_qos_yaml('state'))
    assert merged.depth == 100 and merged.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert offered_qos(offered_qos_yaml('collect')).durability == \
        DurabilityPolicy.TRANSIENT_LOCAL
    assert offered_qos('') is None
    with pytest.raises(ValueError):
        offered_qos('- history: sometimes')


def test_loop_repeats_until_switched_off(harness, tmp_path):
    cdrs = [state_cdr(i) for i in range(5)]
    bag = write_bag(tmp_path / 'bag', [('/exp1/state', i, cdr) for i, cdr in enumerate(cdrs)])
    got = harness.recorder('/', {'state': (Float64MultiArray, subscriber_qos('state'))})
    replay = harness.replay(bag, '/', rate=0.0, loop=True)
    harness.spin_until(lambda: len(got) >= 12)
    assert not replay.finished
    assert replay.set_parameters([Parameter('loop', value=False)])[0].successful
    harness.spin_until(lambda: replay.finished)
    harness.spin_for(0.1)
    assert len(got) == replay.published and len(got) % 5 == 0
    assert [d for _, d, _ in got[:10]] == cdrs * 2


# -- damaged bags, bad parameters ----------------------------------------------------------------

def test_truncated_bag_replays_its_readable_part_and_lists_the_problem(harness, tmp_path):
    messages = [('/exp1/state', i, state_cdr(i)) for i in range(400)]
    bag = write_bag(tmp_path / 'bag', messages, chunk_size=2000, compression='none')
    (mcap,) = bag.glob('*.mcap')
    mcap.write_bytes(mcap.read_bytes()[:mcap.stat().st_size // 2])
    with pytest.warns(UserWarning):
        readable = [m.data for m in BagReader(bag)]
    assert 0 < len(readable) < 400
    got = harness.recorder('/', {'state': (Float64MultiArray, subscriber_qos('state'))})
    replay = harness.replay(bag, '/', rate=0.0)
    assert replay.problems and 'truncated' in str(replay.problems[0])
    harness.spin_until(lambda: replay.finished and len(got) == len(readable))
    assert [d for _, d, _ in got] == readable


def test_parameters_are_checked(harness, tmp_path):
    bag = write_bag(tmp_path / 'bag', [('/exp1/state', 0, state_cdr(0))])
    replay = harness.replay(bag, '/', wait_for_subscribers=5)
    assert not replay.set_parameters([Parameter('rate', value=-1.0)])[0].successful
    read_only = replay.set_parameters([Parameter('bag', value='/elsewhere')])[0]
    assert not read_only.successful and 'read-only' in read_only.reason
    assert replay.set_parameters([Parameter('rate', value=3.0)])[0].successful
    harness.spin_for(0.2)
    assert not replay.started                  # waiting for 5 subscribers
    with pytest.raises(ValueError, match=r"\['nope'\] are not in the bag"):
        harness.replay(bag, '/', topics=['nope'])
    with pytest.raises(ValueError, match='no replayed topic is under'):
        harness.replay(bag, '/', remap_namespace='/exp2')
    with pytest.raises(ValueError, match='no such bag'):
        harness.replay(tmp_path / 'missing', '/')


def run_cli(*args: str, timeout: float = 30.0) -> subprocess.CompletedProcess:
    """Run `python -m mixcvar_ros.nodes.bag_player --ros-args ...`."""
    return subprocess.run([sys.executable, '-m', 'mixcvar_ros.nodes.bag_player', '--ros-args',
                           *args], cwd=REPO, capture_output=True, text=True, timeout=timeout,
                          env=dict(os.environ))


def test_cli_missing_bag_exits_2_naming_it():
    done = run_cli('-p', 'bag:=/nonexistent')
    assert done.returncode == 2
    assert "cannot replay bag '/nonexistent'" in done.stderr and 'no such' in done.stderr
    done = run_cli()
    assert done.returncode == 2 and 'bag parameter is required' in done.stderr


def test_cli_replays_and_ends_by_itself(tmp_path):
    bag = write_bag(tmp_path / 'bag', [('/exp1/state', 10 * i, state_cdr(i)) for i in range(30)])
    done = run_cli('-r', '__ns:=/cli_replay', '-p', f'bag:={bag}', '-p', 'rate:=4.0',
                   '-p', 'wait_for_subscribers:=0')
    assert done.returncode == 0, done.stderr
    assert 'finished: replayed 30 messages' in done.stderr
    assert '/cli_replay/state 30' in done.stderr and 'no problems in the bag' in done.stderr
