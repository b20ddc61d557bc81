"""Encoded records survive CDR (what rosbag2 stores), bag readers, and a real DDS hop."""

from __future__ import annotations

import time

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import get_typestore, Stores

from msg_schemas import codec
from msg_schemas.qos import qos_for, TOPIC_TYPES, type_name
from msg_schemas.records import (ActionBatch, CollectRequest, EpisodeRecord, INFO_FIELDS,
                                 IQLRequest, MetricsRecord, RewardBatch, ShutdownNotice,
                                 StateBatch)


def samples() -> dict[str, tuple]:
    """Return one record per topic (weights as raw safetensors bytes)."""
    rng = np.random.default_rng(3)
    batch, obs_dim = 4, 5
    info = rng.normal(size=(batch, len(INFO_FIELDS)))
    info[0, 1] = np.nan
    from safetensors.numpy import save
    return {
        'state': StateBatch(1, np.array([1, 0, 1, 1], bool), np.arange(batch), np.arange(batch),
                            np.full(batch, 2), -1, rng.normal(size=(batch, obs_dim))),
        'action': ActionBatch(1, np.array([2, -1, 2, 2]), 0, rng.normal(size=(batch, 2))),
        'reward': RewardBatch(1, np.ones(batch, bool), rng.normal(size=batch),
                              np.zeros(batch, bool), np.ones(batch, bool),
                              rng.normal(size=(batch, obs_dim)), info),
        'collect': CollectRequest(5, 2, 1, 8, epoch=2, checkpoint=1),
        'iql_request': IQLRequest(10, 160, 3, epoch=2),
        'episodes': EpisodeRecord(2, 7, 2, 1, rng.normal(size=(9, obs_dim)),
                                  rng.normal(size=(9, 2)), rng.normal(size=9),
                                  rng.normal(size=obs_dim), False, {'final_x': 1.0}, epoch=1),
        'weights/policy': save({'w': rng.normal(size=(3, 3))}, metadata={'format': 'x'}),
        'weights/pi_neutral': save({'b': np.zeros(2, np.float32)}),
        'shutdown': ShutdownNotice('budget reached', 12, 1),
        'metrics': MetricsRecord('maze/mix/seed0', {'update': 3, 'cvar_return': -1.25,
                                                    'w_mean': float('nan')}),
    }


def same(got, want) -> bool:
    """Compare records (NaN-aware) or bytes."""
    if isinstance(want, bytes):
        return got == want
    for a, b in zip(got, want):
        if isinstance(b, np.ndarray):
            np.testing.assert_array_equal(a, b)
        elif isinstance(b, dict):
            assert list(a) == list(b)
            np.testing.assert_array_equal([a[k] for k in a], [b[k] for k in b])
        elif a != b:
            return False
    return True


@pytest.mark.parametrize('topic', sorted(TOPIC_TYPES))
def test_cdr_round_trip_and_bag_reader_decode(topic):
    want = samples()[topic]
    msg = codec.ENCODERS[topic](want)
    raw = serialize_message(msg)
    assert same(codec.DECODERS[topic](deserialize_message(raw, TOPIC_TYPES[topic])), want)
    # rosbags (no ROS) hands back numpy arrays and its own dataclasses: same decoder.
    other = get_typestore(Stores.ROS2_JAZZY).deserialize_cdr(raw, type_name(topic))
    assert same(codec.DECODERS[topic](other), want)


def test_dds_hop_and_late_joiner_gets_latched_weights():
    context = rclpy.Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    node = rclpy.create_node('msg_schemas_transport_test', context=context)
    executor.add_node(node)
    try:
        data = samples()
        weights_pub = node.create_publisher(TOPIC_TYPES['weights/policy'], 'weights/policy',
                                            qos_for('weights/policy'))
        weights_pub.publish(codec.encode_weights(data['weights/policy']))
        got: dict[str, object] = {}
        for topic in ('state', 'episodes', 'weights/policy'):
            node.create_subscription(
                TOPIC_TYPES[topic], topic,
                lambda msg, topic=topic: got.setdefault(topic, codec.DECODERS[topic](msg)),
                qos_for(topic))
        pubs = {topic: node.create_publisher(TOPIC_TYPES[topic], topic, qos_for(topic))
                for topic in ('state', 'episodes')}
        deadline = time.monotonic() + 10.0
        while len(got) < 3 and time.monotonic() < deadline:
            for topic, pub in pubs.items():
                if topic not in got:
                    pub.publish(codec.ENCODERS[topic](data[topic]))
            executor.spin_once(timeout_sec=0.05)
        assert sorted(got) == ['episodes', 'state', 'weights/policy']
        for topic, value in got.items():
            assert same(value, data[topic]), topic
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)
