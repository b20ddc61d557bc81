"""The policy node: states that wait for their weights, and the order they are served in."""

import time

import numpy as np
import rclpy
import torch
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from mixcvar_ros.core.runs.checkpoint import to_bytes
from mixcvar_ros.nodes.policy import PolicyNode
from msg_schemas.codec import decode_action
from msg_schemas.qos import qos_for
from msg_schemas.records import StateBatch


def state(seq, slots, version=1, batch=4):
    """Return a maze StateBatch whose `slots` are active and need `version`."""
    active = np.zeros(batch, dtype=bool)
    active[list(slots)] = True
    return StateBatch(seq=seq, active=active, episode=np.zeros(batch, dtype=np.int64),
                      step=np.zeros(batch, dtype=np.int64),
                      version=np.where(active, version, -1), neutral_version=-1,
                      obs=np.zeros((batch, 1)))


def test_states_waiting_for_weights_are_served_in_order_once_they_arrive():
    context = rclpy.Context()
    rclpy.init(args=['test', '--ros-args', '-p', 'algorithm:=cvar_pg'], context=context)
    policy = PolicyNode(context=context)
    listener = Node('listener', context=context)
    acted = []
    listener.create_subscription(Float64MultiArray, 'action',
                                 lambda msg: acted.append(decode_action(msg)),
                                 qos_for('action'))
    executor = SingleThreadedExecutor(context=context)
    for node in (policy, listener):
        executor.add_node(node)
    try:
        # Two lanes' states need version 1, which the policy does not hold yet; the first
        # is re-sent while it waits and keeps its place.
        for pending in (state(0, [0, 1]), state(1, [2, 3]), state(0, [0, 1])):
            policy.on_state(pending)
        assert [s.seq for s in policy.pending] == [0, 1]
        # A newer state for slots 2 and 3 means the bridge gave seq 1 up.
        policy.on_state(state(2, [2, 3]))
        assert [s.seq for s in policy.pending] == [0, 2]
        policy.on_policy_weights(to_bytes(policy.policy, 'policy', version=1))
        assert not policy.pending and policy.actions_sent == 2
        deadline = time.monotonic() + 10
        while len(acted) < 2 and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        assert [a.seq for a in acted] == [0, 2]
        assert [a.version.tolist() for a in acted] == [[1, 1, -1, -1], [-1, -1, 1, 1]]
        # With the weights in, a state is served at once.
        policy.on_state(state(3, [0]))
        assert policy.actions_sent == 3 and not policy.pending
    finally:
        for node in (listener, policy):
            executor.remove_node(node)
            node.destroy_node()
        rclpy.shutdown(context=context)


def test_weights_older_than_those_held_are_dropped_unless_a_resumed_learner_sent_them():
    context = rclpy.Context()
    rclpy.init(args=['test', '--ros-args', '-p', 'algorithm:=cvar_pg'], context=context)
    policy = PolicyNode(context=context)
    try:
        weight = next(policy.policy.parameters())
        with_first_weights = weight.detach().clone()
        policy.on_policy_weights(to_bytes(policy.policy, 'policy', version=5))
        with torch.no_grad():
            weight.add_(1.0)        # what a late blob would bring
        stale = to_bytes(policy.policy, 'policy', version=3)
        with torch.no_grad():
            weight.copy_(with_first_weights)
        policy.on_policy_weights(stale)
        assert policy.version == 5 and policy.io.dropped.total == 1
        assert torch.equal(weight, with_first_weights)
        # A resumed learner (epoch 1) restarts at a lower version: taken.
        policy.on_policy_weights(to_bytes(policy.policy, 'policy', version=2, epoch=1))
        assert (policy.version, policy.weights_epoch, policy.io.dropped.total) == (2, 1, 1)
        policy.on_policy_weights(to_bytes(policy.policy, 'policy', version=9, epoch=0))
        assert (policy.version, policy.weights_epoch, policy.io.dropped.total) == (2, 1, 2)
    finally:
        policy.destroy_node()
        rclpy.shutdown(context=context)
