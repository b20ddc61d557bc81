"""The sim_bridge node's services and timeout, and the policy node deployed from a checkpoint."""

import time

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import SetBool, Trigger

from mixcvar_ros.core.experiment import load_experiment
from mixcvar_ros.core.runs.local import LocalTrainer
from sim_bridge.hooks import ENV_HOOKS
from mixcvar_ros.nodes.policy import PolicyNode
from mixcvar_ros.nodes.sim_bridge import SimBridgeNode


@pytest.fixture
def context():
    """Return a fresh rclpy context, shut down at teardown."""
    ctx = rclpy.Context()
    yield ctx
    if ctx.ok():
        rclpy.shutdown(context=ctx)


def start(context, args, *classes):
    """Init the context with args and create the nodes on one executor."""
    rclpy.init(args=['test', '--ros-args', *args], context=context)
    nodes = [cls(context=context) for cls in classes]
    executor = SingleThreadedExecutor(context=context)
    for node in nodes:
        executor.add_node(node)
    return executor, nodes


def spin_until(executor, predicate, timeout=30.0):
    """Spin until predicate() holds, or fail."""
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, 'timed out'
        executor.spin_once(timeout_sec=0.02)


def call(executor, client_node, srv_type, name, request):
    """Call a service and return its response."""
    client = client_node.create_client(srv_type, name)
    spin_until(executor, client.service_is_ready)
    future = client.call_async(request)
    spin_until(executor, future.done)
    return future.result()


@pytest.fixture(scope='module')
def maze_checkpoint(tmp_path_factory):
    """Return a policy.safetensors trained for one update on the maze (no ROS)."""
    run_dir = tmp_path_factory.mktemp('maze-run')
    trainer = LocalTrainer(load_experiment('maze', {'max_updates': 1, 'run_dir': str(run_dir)}),
                           ENV_HOOKS)
    trainer.step()
    trainer.save_checkpoints()
    trainer.metrics.close()
    trainer.env.close()
    return run_dir / 'checkpoints' / 'policy.safetensors'


def test_deployed_policy_drives_an_autostart_bridge_and_services_work(context, maze_checkpoint):
    executor, (bridge, policy) = start(
        context, ['-p', 'autostart:=true', '-p', 'num_envs:=4',
                  '-p', f'checkpoint:={maze_checkpoint}'], SimBridgeNode, PolicyNode)
    client = Node('client', context=context)
    executor.add_node(client)
    try:
        assert policy.deployed and policy.version == 1
        spin_until(executor, lambda: bridge.steps >= 200)          # it runs episodes forever
        assert bridge.env.episode_index.max() >= 1
        assert call(executor, client, SetBool, '/sim_bridge/pause', SetBool.Request(data=True))\
            .success
        for _ in range(100):
            executor.spin_once(timeout_sec=0.01)
        paused_at, paused_seq = bridge.steps, bridge.seq
        for _ in range(100):
            executor.spin_once(timeout_sec=0.01)
        assert bridge.steps == paused_at                            # paused: no stepping
        stepped = call(executor, client, Trigger, '/sim_bridge/step', Trigger.Request())
        assert stepped.success
        # Exactly one step of all four slots (autostart keeps every slot in an episode).
        assert bridge.steps - paused_at == 4 and bridge.seq == paused_seq + 1
        call(executor, client, SetBool, '/sim_bridge/pause', SetBool.Request(data=False))
        resumed = bridge.steps
        spin_until(executor, lambda: bridge.steps > resumed + 20)
        reset = call(executor, client, Trigger, '/sim_bridge/reset', Trigger.Request())
        assert reset.success and not bridge.env.active.any() and bridge.seq == -1
        idle_steps = bridge.steps
        for _ in range(50):
            executor.spin_once(timeout_sec=0.01)
        assert bridge.steps == idle_steps
    finally:
        for node in (client, policy, bridge):
            executor.remove_node(node)
            node.destroy_node()


def test_missing_actions_are_reported_and_the_state_resent(context):
    executor, (bridge,) = start(context, ['-p', 'autostart:=true', '-p', 'num_envs:=2',
                                          '-p', 'action_timeout:=0.2'], SimBridgeNode)
    listener = Node('listener', context=context)
    listener.create_subscription(Float64MultiArray, 'state', lambda msg: None, 10)
    executor.add_node(listener)
    try:
        spin_until(executor, lambda: bridge.timeouts >= 2, timeout=20)
        assert bridge.steps == 0 and bridge.seq == 0
    finally:
        for node in (listener, bridge):
            executor.remove_node(node)
            node.destroy_node()


def test_the_late_action_check_slows_once_the_states_have_readers(context):
    # Each check costs the hosting process an executor turn: 20 a second while a state waits
    # for its readers, then a quarter of action_timeout (at most 2 a second).
    executor, (bridge,) = start(context, ['-p', 'autostart:=true', '-p', 'num_envs:=2'],
                                SimBridgeNode)
    assert bridge.check_timer.timer_period_ns == 50_000_000
    listener = Node('listener', context=context)
    listener.create_subscription(Float64MultiArray, 'state', lambda msg: None, 10)
    executor.add_node(listener)
    try:
        spin_until(executor, lambda: bridge.seq >= 0)             # a state went out
        assert bridge.check_timer.timer_period_ns == 500_000_000  # action_timeout 10 s
        bridge.set_parameters([Parameter('action_timeout', value=0.4)])
        assert bridge.check_timer.timer_period_ns == 100_000_000
        started = time.monotonic()
        spin_until(executor, lambda: bridge.timeouts >= 1, timeout=20)
        assert time.monotonic() - started < 2.0
    finally:
        for node in (listener, bridge):
            executor.remove_node(node)
            node.destroy_node()


def test_two_lanes_step_half_the_slots_each_and_pause_holds_both(context, maze_checkpoint):
    executor, (bridge, policy) = start(
        context, ['-p', 'autostart:=true', '-p', 'num_envs:=4', '-p', 'lanes:=2',
                  '-p', f'checkpoint:={maze_checkpoint}'], SimBridgeNode, PolicyNode)
    client = Node('client', context=context)
    executor.add_node(client)
    try:
        spin_until(executor, lambda: bridge.steps >= 200)
        # Two states in flight, for disjoint groups of the slots.
        masks = [w.state.active for w in bridge.in_flight.values()]
        assert len(masks) == 2 and not np.any(masks[0] & masks[1])
        assert call(executor, client, SetBool, '/sim_bridge/pause', SetBool.Request(data=True))\
            .success
        spin_until(executor, lambda: len(bridge.held) == 2)         # both lanes' actions
        paused_at = bridge.steps
        stepped = call(executor, client, Trigger, '/sim_bridge/step', Trigger.Request())
        assert stepped.success and bridge.steps - paused_at == 2    # one group: half the slots
        call(executor, client, SetBool, '/sim_bridge/pause', SetBool.Request(data=False))
        resumed = bridge.steps
        spin_until(executor, lambda: bridge.steps > resumed + 20)
        assert bridge.io.dropped.total == 0
        reset = call(executor, client, Trigger, '/sim_bridge/reset', Trigger.Request())
        assert reset.success and not bridge.in_flight and bridge.seq == -1
    finally:
        for node in (client, policy, bridge):
            executor.remove_node(node)
            node.destroy_node()
