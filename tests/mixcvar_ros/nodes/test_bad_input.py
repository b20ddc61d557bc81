"""Malformed messages published into a running graph are dropped, counted, and survived."""

import array
import csv

import numpy as np
from rclpy.node import Node
from std_msgs.msg import (
    Float64MultiArray, Int64MultiArray, MultiArrayDimension, UInt8MultiArray,
)

from msg_schemas.codec import encode_state
from msg_schemas.qos import qos_for
from msg_schemas.records import StateBatch


def f64(values, labels=('slot', 'x')):
    """Return a Float64MultiArray with the given data and made-up labels."""
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=1, stride=1) for label in labels]
    msg.data = array.array('d', np.asarray(values, dtype=np.float64).tobytes())
    return msg


def u8(data):
    """Return a UInt8MultiArray holding raw bytes."""
    msg = UInt8MultiArray()
    msg.layout.dim = [MultiArrayDimension(label='safetensors', size=len(data), stride=1)]
    msg.data = array.array('B', data)
    return msg


class Attacker(Node):
    """Publishes garbage on every topic of the graph."""

    def __init__(self, context):
        super().__init__('attacker', context=context)
        self.pubs = {name: self.create_publisher(kind, name, qos_for(name)) for name, kind in (
            ('state', Float64MultiArray), ('action', Float64MultiArray),
            ('reward', Float64MultiArray), ('episodes', UInt8MultiArray),
            ('weights/policy', UInt8MultiArray), ('weights/pi_neutral', UInt8MultiArray),
            ('collect', Int64MultiArray))}
        self.sent = 0

    def fire(self):
        """Publish one malformed message per topic."""
        nan_state = encode_state(StateBatch(
            seq=0, active=np.ones(1, bool), episode=np.zeros(1, np.int64),
            step=np.zeros(1, np.int64), version=np.zeros(1, np.int64), neutral_version=-1,
            obs=np.zeros((1, 1))))
        nan_state.data[-1] = float('nan')
        self.pubs['state'].publish(nan_state)
        self.pubs['state'].publish(f64([1.0, 2.0, 3.0]))                 # wrong size/layout
        self.pubs['action'].publish(f64([np.inf]))
        self.pubs['reward'].publish(f64([]))
        self.pubs['episodes'].publish(u8(b'\x08\x00\x00\x00\x00\x00\x00\x00{garbage'))
        self.pubs['weights/policy'].publish(u8(b'not safetensors at all'))
        self.pubs['weights/pi_neutral'].publish(u8(bytes(range(200))))
        bad = Int64MultiArray()
        bad.data = array.array('q', [1, 2])
        self.pubs['collect'].publish(bad)
        self.sent += 1


def test_malformed_messages_are_dropped_counted_and_training_continues(graph, tmp_path):
    g = graph('-p', 'max_updates:=3', '-p', 'batch_size:=10', '-p', 'num_envs:=5',
              '-p', f'run_dir:={tmp_path}')
    attacker = Attacker(g.context)
    g.executor.add_node(attacker)
    try:
        g.spin_until(lambda: g.learner.run.updates >= 1)
        for _ in range(3):
            attacker.fire()
            for _ in range(50):
                g.executor.spin_once(timeout_sec=0.01)
        run_dir = g.run()
    finally:
        g.executor.remove_node(attacker)
        attacker.destroy_node()
    with (run_dir / 'metrics.csv').open() as fh:
        assert len(list(csv.DictReader(fh))) == 3
    policy, bridge, rollout = g.node('policy'), g.node('sim_bridge'), g.node('rollout')
    assert policy.io.dropped.on('state') >= 6            # NaN obs and wrong layout, 3 times each
    assert policy.io.dropped.on('weights/policy') >= 3
    assert bridge.io.dropped.on('action') >= 3
    assert bridge.io.dropped.on('collect') >= 3
    assert rollout.io.dropped.on('reward') >= 3
    assert g.learner.io.dropped.on('episodes') >= 3
    assert g.learner.io.dropped.on('weights/pi_neutral') >= 3
