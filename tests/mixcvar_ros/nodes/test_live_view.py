"""The Foxglove live view: a WebSocket client receives the graph's topics, decoded, per field."""

from __future__ import annotations

import base64
import json
import os
import re
import signal
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

from websockets.sync.client import connect

from mixcvar_ros.core.runs.metrics import read_metrics
from mixcvar_ros.nodes.live_view import Throttle, live_layout

REPO = Path(__file__).resolve().parents[3]
SUBPROTOCOL = 'foxglove.sdk.v1'
OPEN_CELLS = {c for c in range(36) if c not in {7, 8, 9, 10, 13, 14, 15, 16, 19, 20, 21, 22,
                                                25, 26, 27, 28}}     # the maze without walls


def start_view(*args: str) -> tuple[subprocess.Popen, str]:
    """Start `python -m mixcvar_ros foxglove` on a free port; return it and its URL."""
    proc = subprocess.Popen([sys.executable, '-m', 'mixcvar_ros', 'foxglove', '--ros-args',
                             '-p', 'port:=0', *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=dict(os.environ))
    deadline = time.monotonic() + 60
    lines = []
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        lines.append(line)
        found = re.search(r'on (ws://127\.0\.0\.1:\d+)', line)
        if found:
            return proc, found.group(1)
        if not line and proc.poll() is not None:
            break
    proc.kill()
    raise AssertionError(f'the live view did not start: {"".join(lines)}')


class Client:
    """A Foxglove WebSocket client in a thread: subscribes to every channel, keeps messages."""

    def __init__(self, url: str) -> None:
        self._connection = connect(url, subprotocols=[SUBPROTOCOL], open_timeout=10)
        self.ws = self._connection.__enter__()
        assert self.ws.subprotocol == SUBPROTOCOL
        self.channels: dict[int, dict] = {}
        self.messages: list[tuple[str, int, bytes]] = []     # (topic, log time, payload)
        self.closed = threading.Event()
        while True:             # serverInfo, then the channels advertised at start
            op = json.loads(self.ws.recv(timeout=10))
            if op['op'] == 'advertise':
                self.channels.update({c['id']: c for c in op['channels']})
                break
        self.topics = {c['topic']: c for c in self.channels.values()}
        self.ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
            {'id': cid, 'channelId': cid} for cid in self.channels]}))
        self.thread = threading.Thread(target=self._receive, daemon=True)
        self.thread.start()

    def _receive(self) -> None:
        try:
            for frame in self.ws:
                if isinstance(frame, bytes) and frame[0] == 0x01:     # message data
                    sub, log_time = struct.unpack_from('<IQ', frame, 1)
                    self.messages.append((self.channels[sub]['topic'], log_time, frame[13:]))
        except Exception:       # the server went away: what came is kept
            pass
        self.closed.set()

    def json(self, topic: str) -> list[dict]:
        """Return the JSON messages received on a channel."""
        return [json.loads(p) for t, _, p in list(self.messages) if t == topic]


def decode_scene(channel: dict, payload: bytes):
    """Decode a foxglove.SceneUpdate with the protobuf schema the server advertised."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    files = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel['schema']))
    pool = descriptor_pool.DescriptorPool()
    for proto in files.file:
        pool.Add(proto)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(channel['schemaName']))
    return cls.FromString(payload)


def outside_readers(graph, node: str, topic: str) -> int:
    """Return how many readers outside this process a hosted node's topic has."""
    publisher = graph.node(node).io._publishers[topic]
    bus = graph.node(node).io.bus
    return publisher.get_subscription_count() - bus.dds_readers[publisher.topic_name]


def test_foxglove_client_receives_decoded_channels(graph, tmp_path):
    view, url = start_view('-p', 'slots:=3', '-p', 'publish_hz:=10.0')
    try:
        client = Client(url)
        expected = {'/metrics', '/episodes', '/maze/scene'} | {
            f'/slot{k}/{field}' for k in range(3)
            for field in ('observation', 'action', 'reward', 'w', 'position')}
        assert set(client.topics) == expected
        assert client.topics['/metrics']['encoding'] == 'json'
        assert 'cvar_return' in json.loads(client.topics['/metrics']['schema'])['properties']
        assert client.topics['/maze/scene']['schemaName'] == 'foxglove.SceneUpdate'
        g = graph('-p', 'max_updates:=40', '-p', 'batch_size:=20', '-p', 'num_envs:=8',
                  '-p', f'run_dir:={tmp_path}')
        g.spin_until(lambda: outside_readers(g, 'sim_bridge', 'state') >= 1, 30)
        started = time.monotonic()
        run_dir = g.run()
        g.spin_until(lambda: len(client.json('/metrics')) >= 40 or time.monotonic() - started > 20,
                     30)
        seconds = time.monotonic() - started
    finally:
        view.send_signal(signal.SIGINT)
        _, err = view.communicate(timeout=30)
    assert view.returncode == 0, err
    client.closed.wait(10)
    rows = read_metrics(run_dir / 'metrics.csv')
    # Every metrics row, column by column, as the learner wrote it.
    metrics = client.json('/metrics')
    assert [m['update'] for m in metrics] == [r['update'] for r in rows]
    assert all(m['source'] == 'maze/mix/seed0' for m in metrics)
    assert [m['cvar_return'] for m in metrics] == [r['cvar_return'] for r in rows]
    # Finished episodes (of every slot): maze returns are -1 per step, +10 at the goal, noise.
    episodes = client.json('/episodes')
    assert 40 * 20 // 2 <= len(episodes) <= 40 * 20
    assert all(1 <= e['length'] <= 100 and 0 <= e['slot'] < 8 for e in episodes)
    # Per slot, throttled to publish_hz: observations, positions on the grid, w(s), rewards.
    for k in range(3):
        observations = client.json(f'/slot{k}/observation')
        assert 0 < len(observations) <= 10 * seconds + 2
        positions = client.json(f'/slot{k}/position')
        assert positions and all(p['cell'] == (5 - p['y']) * 6 + p['x'] for p in positions)
        assert {p['cell'] for p in positions} <= OPEN_CELLS
        assert all(0.0 <= m['w'] <= 1.0 for m in client.json(f'/slot{k}/w'))
        rewards = client.json(f'/slot{k}/reward')
        assert rewards and all(isinstance(r['reward'], float) for r in rewards)
        actions = client.json(f'/slot{k}/action')
        assert actions and all(a['values'][0] in (0.0, 1.0, 2.0, 3.0) for a in actions)
    # The 3D scene: the maze's 16 walls, red, start and goal, and one sphere per shown slot.
    scenes = [p for t, _, p in client.messages if t == '/maze/scene']
    scene = decode_scene(client.topics['/maze/scene'], scenes[-1])
    entities = {e.id: e for e in scene.entities}
    assert len(entities['maze'].cubes) == 16 + 1 + 2
    assert len(entities['agents'].spheres) == 3


def test_the_learner_hosts_the_view_and_it_reads_the_steps_in_process(graph, tmp_path):
    g = graph('-p', 'max_updates:=20', '-p', 'batch_size:=20', '-p', 'num_envs:=8',
              '-p', 'live_view:=true', '-p', 'port:=0', '-p', f'run_dir:={tmp_path}')
    view = g.node('live_view')
    client = Client(view.url)
    try:
        g.run()
        g.spin_until(lambda: len(client.json('/metrics')) == 20, 30)
    finally:
        client.ws.close()
    # In-process: nothing went out on DDS for the view, and it saw the steps and episodes.
    assert outside_readers(g, 'sim_bridge', 'state') == 0
    assert view.io.bus is not None and view.io.bus.dds_readers
    assert view.logged['/slot0/observation'] > 0 and view.logged['/slot0/w'] > 0
    assert view.logged['/episodes'] == 20 * 20
    assert [m['update'] for m in client.json('/metrics')] == list(range(1, 21))


def test_malformed_metrics_are_dropped_and_the_view_keeps_serving(tmp_path):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    from msg_schemas.codec import encode_metrics
    from msg_schemas.qos import qos_for
    from msg_schemas.records import MetricsRecord

    view, url = start_view()
    context = rclpy.Context()
    rclpy.init(context=context)
    node = rclpy.create_node('live_view_test_publisher', context=context)
    try:
        client = Client(url)
        publisher = node.create_publisher(DiagnosticArray, 'metrics', qos_for('metrics'))
        bad = DiagnosticArray(status=[DiagnosticStatus(name='mixcvar_ros/metrics', values=[
            KeyValue(key='update', value='three')])])
        deadline = time.monotonic() + 30
        while not client.json('/metrics') and time.monotonic() < deadline:
            publisher.publish(bad)
            publisher.publish(encode_metrics(MetricsRecord('x/mix/seed0', {'update': 7})))
            time.sleep(0.2)
        assert client.json('/metrics')[0] == {'source': 'x/mix/seed0', 'update': 7.0}
    finally:
        node.destroy_node()
        rclpy.shutdown(context=context)
        view.send_signal(signal.SIGINT)
        _, err = view.communicate(timeout=30)
    assert view.returncode == 0, err
    assert "dropped message #1 on 'metrics'" in err and "'three' is not a number" in err


def test_a_taken_port_is_refused_with_a_reason():
    view, url = start_view()
    try:
        port = url.rsplit(':', 1)[1]
        second = subprocess.run([sys.executable, '-m', 'mixcvar_ros', 'foxglove', '--ros-args',
                                 '-p', f'port:={port}'], cwd=REPO, capture_output=True,
                                text=True, timeout=60)
        assert second.returncode == 2
        assert f'cannot serve on 127.0.0.1:{port}' in second.stderr
        assert 'Address already in use' in second.stderr
    finally:
        view.send_signal(signal.SIGINT)
        view.communicate(timeout=30)


def test_throttle_lets_through_at_most_rate_a_second():
    now = [0.0]
    gate = Throttle(10.0, clock=lambda: now[0])
    passed = 0
    for _ in range(1000):                 # 1,000 messages over one second
        passed += gate()
        now[0] += 0.001
    assert passed == 10


def test_the_layout_in_the_repo_is_the_generated_one_and_uses_served_channels():
    committed = json.loads((REPO / 'config' / 'foxglove_layout.json').read_text())
    assert committed == json.loads(live_layout().to_json())
    text = json.dumps(committed)
    paths = set(re.findall(r'"(/[a-z0-9_/]+)[.\"]', text))
    served = {'/metrics', '/episodes', '/maze/scene'} | {
        f'/slot0/{f}' for f in ('observation', 'action', 'reward', 'w', 'position')}
    assert paths and paths <= served
