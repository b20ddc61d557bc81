"""The Driving Game's methods through the graph: contexts per episode, SoR, CeSoR, the bag."""

import csv
from pathlib import Path

import numpy as np
import pytest
from rclpy.node import Node
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64MultiArray, Int64MultiArray

from mixcvar_ros.core.data.assembler import EpisodeAssembler
from mixcvar_ros.core.algorithms.cesor import LAB_LEADER_PROBS
from mixcvar_ros.experiments.runner import method_settings
from mixcvar_ros.store.reader import BagReader
from msg_schemas.codec import (decode_action, decode_collect, decode_reward, decode_state,
                               encode_collect)
from msg_schemas.qos import qos_for
from msg_schemas.records import CONTEXT_SCALE, INFO_FIELDS, CollectRequest, context_rows

SMALL = ('-p', 'experiment:=driving', '-p', 'batch_size:=20', '-p', 'max_updates:=3',
         '-p', 'iql_every:=2', '-p', 'iql_transitions:=512')


def rows(run_dir):
    """Return metrics.csv as dicts."""
    with (Path(run_dir) / 'metrics.csv').open() as fh:
        return list(csv.DictReader(fh))


def parameters(method):
    """Return the -p arguments of a method."""
    return [arg for name, value in method_settings(method).items()
            for arg in ('-p', f'{name}:={value}')]


@pytest.mark.parametrize('method', ['cvar_pg', 'cesor', 'mix', 'mix_sor', 'mix_cesor',
                                    'reinforce'])
def test_each_driving_method_updates_through_the_graph(graph, tmp_path, method):
    g = graph(*SMALL, *parameters(method), '-p', f'run_dir:={tmp_path}')
    table = rows(g.run(timeout=300))
    assert [int(r['update']) for r in table] == [1, 2, 3]
    assert [int(r['episodes']) for r in table] == [20, 40, 60]
    sor = method in ('cesor', 'mix_sor', 'mix_cesor')
    alphas = [float(r['risk_alpha']) for r in table]
    # SoR: alpha' = 1 - m / (0.8 * 3) * 0.95 at the update after m completed ones.
    expected = [1.0 - m / 2.4 * 0.95 for m in range(3)] if sor else [0.05] * 3
    assert alphas == pytest.approx(expected)
    names = ('nothing', 'accelerate', 'decelerate', 'hard_brake', 'turn')
    probs = np.array([[float(r[f'ce_p_{k}']) for k in names] for r in table])
    if method.endswith('cesor'):
        assert np.all(probs >= 0.02 - 1e-12) and probs.sum(axis=1) == pytest.approx(1.0)
        assert not np.allclose(probs[-1], LAB_LEADER_PROBS)      # the sampler moved p
    else:
        assert np.isnan(probs).all()
        assert [float(r['is_weight_mean']) for r in table] == [1.0] * 3
    if method.startswith('mix'):
        assert int(table[-1]['iql_updates']) == 1
    assert (Path(tmp_path) / 'checkpoints' / 'policy.safetensors').stat().st_size > 0


def test_each_episode_gets_its_context_and_the_bag_keeps_it(graph, tmp_path):
    g = graph(*SMALL, *parameters('cesor'), '-p', 'max_updates:=2', '-p', f'run_dir:={tmp_path}')
    run_dir = g.run(timeout=300)
    g.close()
    requests, rewards, replayed = [], [], []
    assembler = EpisodeAssembler(INFO_FIELDS)
    decoders = {'/state': decode_state, '/action': decode_action, '/reward': decode_reward}
    with BagReader(Path(run_dir) / 'bag') as bag:
        for message in bag:
            if message.topic == '/collect':
                requests.append(decode_collect(deserialize_message(message.data,
                                                                   Int64MultiArray)))
            elif message.topic in decoders:
                record = decoders[message.topic](deserialize_message(message.data,
                                                                     Float64MultiArray))
                replayed += assembler.add(message.topic[1:], record)
                if message.topic == '/reward':
                    rewards.append(record)
    # Episodes assembled again from the bag, as an offline replay does, keep their context.
    assert len(replayed) == 40
    assert sorted(e.data.info['context_tag'] for e in replayed) == [0.0] * 32 + [1.0] * 8
    assert all(sum(e.data.info[f'leader_{k}'] for k in ('nothing', 'accelerate', 'decelerate',
                                                        'hard_brake', 'turn')) == 20
               for e in replayed)
    # Each request: int(0.2 * 20) = 4 reference episodes from p0 (tag 1), 16 from p (tag 0).
    assert len(requests) == 2
    for request in requests:
        assert request.contexts.shape == (20, 7)
        assert request.contexts[:, 5].tolist() == [1] * 4 + [0] * 16
        assert (request.contexts[:4, :5] == np.rint(np.array(LAB_LEADER_PROBS)
                                                    * CONTEXT_SCALE)).all()
    assert not (requests[1].contexts[4, :5] == requests[0].contexts[4, :5]).all()
    # Every stepped slot's info reports the context it was reset with, and its leader counts.
    column = {name: INFO_FIELDS.index(name) for name in INFO_FIELDS}
    allowed = {tuple(row[:6]) for r in requests for row in r.contexts.tolist()}
    seen_tags = []
    for reward in rewards:
        assert reward.info.shape[1] == len(INFO_FIELDS)
        for i in np.flatnonzero(reward.stepped):
            info = reward.info[i]
            probs = [info[column[f'context_p_{k}']] for k in (
                'nothing', 'accelerate', 'decelerate', 'hard_brake', 'turn')]
            key = (*np.rint(np.array(probs) * CONTEXT_SCALE).astype(int).tolist(),
                   int(info[column['context_tag']]))
            assert key in allowed
            counts = [info[column[f'leader_{k}']] for k in (
                'nothing', 'accelerate', 'decelerate', 'hard_brake', 'turn')]
            assert sum(counts) == 20                     # ceil(30 / 1.5) leader decisions
            if reward.terminated[i] or reward.truncated[i]:
                seen_tags.append(key[-1])
    assert seen_tags.count(1) == 8 and seen_tags.count(0) == 32


class Sender(Node):
    """Publishes one collect message."""

    def __init__(self, context):
        super().__init__('context_sender', context=context)
        self.pub = self.create_publisher(Int64MultiArray, 'collect', qos_for('collect'))


def test_a_malformed_context_is_dropped_counted_and_the_run_goes_on(graph, tmp_path):
    g = graph(*SMALL, *parameters('cesor'), '-p', f'run_dir:={tmp_path}')
    sender = Sender(g.context)
    g.executor.add_node(sender)
    try:
        g.spin_until(lambda: g.learner.run.updates >= 1)
        good = encode_collect(CollectRequest(
            request_id=10 ** 6, version=1, neutral_version=-1, episodes=2, epoch=0,
            contexts=context_rows([{'leader_probs': LAB_LEADER_PROBS}] * 2)))
        # Row 0 is data[6:13]: a wrong sum, a negative one, a tag and a length out of range.
        for position, value in ((6, 400_000_000), (7, -1), (11, 2 ** 40), (12, 150)):
            bad = Int64MultiArray(layout=good.layout, data=good.data)
            bad.data[position] = value
            sender.pub.publish(bad)
            for _ in range(20):
                g.executor.spin_once(timeout_sec=0.01)
        run_dir = g.run(timeout=300)
    finally:
        g.executor.remove_node(sender)
        sender.destroy_node()
    assert g.node('sim_bridge').io.dropped.on('collect') == 4
    assert len(rows(run_dir)) == 3
