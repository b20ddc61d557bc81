"""robot_sim on standard messages, and the closed loop: learner's policy, ONNX, controller."""

from __future__ import annotations

import array
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from nav_msgs.msg import Odometry
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from mixcvar_ros.deploy.maps import ObservationMap
from mixcvar_ros.nodes.robot_sim import RobotSimNode

REPO = Path(__file__).resolve().parents[3]
CHECKPOINT = Path(__file__).parent / 'data' / 'inverted_pendulum_mix.safetensors'
EVALUATION_SEED = 1_000_003      # evaluate's default seed


def deploy_map(name: str) -> ObservationMap:
    """Return the observation map of config/deploy/<name>.yaml."""
    params = yaml.safe_load((REPO / 'config' / 'deploy' / f'{name}.yaml').read_text())
    obs = params['controller']['ros__parameters']['observation']
    sources = {s: (obs[s]['topic'], obs[s]['type']) for s in obs['sources']}
    return ObservationMap.from_params(sources, obs['fields'], obs.get('scale', []),
                                      obs.get('offset', []))


class Listener(rclpy.node.Node):
    """Keeps robot_sim's latest JointState and Odometry; sends commands."""

    def __init__(self, context):
        super().__init__('listener', context=context)
        self.latest = {}
        self.create_subscription(JointState, 'joint_states',
                                 lambda m: self.latest.__setitem__('joints', m),
                                 qos_profile_sensor_data)
        self.create_subscription(Odometry, 'odom', lambda m: self.latest.__setitem__('odom', m),
                                 qos_profile_sensor_data)
        self.pub = self.create_publisher(Float64MultiArray, 'commands', 10)

    def send(self, values):
        self.pub.publish(Float64MultiArray(data=array.array('d', values)))


def spin_until(executor, predicate, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, 'timed out'
        executor.spin_once(timeout_sec=0.01)


@pytest.mark.parametrize('name, env', [('inverted_pendulum', 'mixcvar/RiskyInvertedPendulum-v0'),
                                       ('half_cheetah', 'mixcvar/RiskyHalfCheetah-v0')])
def test_the_deploy_configs_read_the_envs_observation_from_robot_sim(name, env):
    context = rclpy.Context()
    rclpy.init(args=['test', '--ros-args', '-p', f'env:={env}', '-p', 'real_time_factor:=5.0'],
               context=context)
    executor = SingleThreadedExecutor(context=context)
    sim, listener = RobotSimNode(context=context), Listener(context)
    for node in (sim, listener):
        executor.add_node(node)
    obs_map = deploy_map(name)
    try:
        spin_until(executor, lambda: len(listener.latest) == len(obs_map.sources))
        assert sim.steps == 0           # start_on_command: the first state, held
        rng = np.random.default_rng(0)
        for _ in range(20):
            steps = sim.steps
            listener.send(rng.uniform(-1, 1, sim.act_width))
            spin_until(executor, lambda: sim.steps > steps)
            spin_until(executor, lambda: all(listener.latest[n].header.stamp == sim.last_stamp
                                             for n in obs_map.sources))
            values = {n: obs_map.readers[n].read(listener.latest[n]) for n in obs_map.sources}
            assert all(fault is None for _, fault in values.values()), values
            obs = obs_map.assemble({n: v for n, (v, _) in values.items()})
            np.testing.assert_allclose(obs, sim.obs, atol=1e-9)
        assert listener.latest['joints'].name == sim.joint_names
        if name == 'half_cheetah':
            odom = listener.latest['odom']
            assert odom.child_frame_id == 'torso' and odom.header.frame_id == 'odom'
            # A planar body: its local angular y is the world's, rooty's velocity.
            assert math.isclose(odom.twist.twist.angular.y, sim.data.qvel[2], abs_tol=1e-9)
        else:
            assert 'odom' not in listener.latest and sim.odom_pub is None
        steps = sim.steps
        listener.send([0.0] * (sim.act_width + 1))
        listener.send([math.nan] * sim.act_width)
        spin_until(executor, lambda: sim.dropped == 2)
        assert sim.commands == 20
    finally:
        for node in (listener, sim):
            executor.remove_node(node)
            node.destroy_node()
        rclpy.shutdown(context=context)


def test_closed_loop_the_learners_policy_balances_as_evaluate_says(tmp_path):
    """Export, then controller at 50 Hz against robot_sim in real time: a whole episode."""
    onnx = tmp_path / 'pendulum.onnx'
    settings = ['--experiment', 'inverted_pendulum', '--algorithm', 'mix']
    exported = subprocess.run([sys.executable, '-m', 'mixcvar_ros', 'export', '--checkpoint',
                               str(CHECKPOINT), '--out', str(onnx), '--check', '200',
                               *settings], cwd=REPO, capture_output=True, text=True,
                              timeout=300)
    assert exported.returncode == 0, exported.stderr
    from mixcvar_ros.experiments.evaluate import main as evaluate
    report = tmp_path / 'evaluation.json'
    assert evaluate(['--checkpoint', str(CHECKPOINT), *settings, '--deterministic',
                     '--episodes', '10', '--json', str(report)]) == 0
    expected = json.loads(report.read_text())['mean_return']

    from mixcvar_ros.nodes.controller import ControllerNode
    context = rclpy.Context()
    rclpy.init(args=['test', '--ros-args', '--params-file',
                     str(REPO / 'config' / 'deploy' / 'inverted_pendulum.yaml'),
                     '-p', f'policy:={onnx}', '-p', 'autostart:=true'], context=context)
    executor = SingleThreadedExecutor(context=context)
    controller = ControllerNode(context=context)
    assert controller.lifecycle_state == 'active', controller.error
    sim = RobotSimNode(context=context, parameter_overrides=[
        Parameter('episodes', value=1), Parameter('seed', value=EVALUATION_SEED)])
    for node in (controller, sim):
        executor.add_node(node)
    try:
        started = time.monotonic()
        spin_until(executor, lambda: sim.finished, timeout=60.0)
        elapsed = time.monotonic() - started
        status = {kv.key: kv.value for kv in controller.status().values}
    finally:
        for node in (sim, controller):
            executor.remove_node(node)
            node.destroy_node()
        rclpy.shutdown(context=context)
    assert sim.episode_steps == 300 and len(sim.returns) == 1      # balanced to the horizon
    assert abs(sim.returns[0] - expected) <= 0.05 * abs(expected), (sim.returns, expected)
    assert elapsed >= 300 * sim.dt * 0.99          # in real time, not faster
    assert status['watchdog'] == 'ok' and int(status['callback_errors']) == 0
    print(f'closed loop: return {sim.returns[0]:.2f} (evaluate, 10 deterministic episodes: '
          f'{expected:.2f}) in {elapsed:.1f} s; loop {status["loop_rate_hz"]} Hz, inference '
          f'p50/p99 {status["inference_p50_ms"]}/{status["inference_p99_ms"]} ms')
