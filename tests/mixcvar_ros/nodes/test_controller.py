"""The controller node: lifecycle order, the watchdog's faults and recovery, diagnostics."""

from __future__ import annotations

import array
import math
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from mixcvar_ros.core.models.export import ExportedPolicy, export_onnx
from mixcvar_ros.core.models.policies import GaussianMixturePolicy
from mixcvar_ros.deploy.policy import Layout, OnnxPolicy
from mixcvar_ros.nodes.controller import ControllerNode

HZ, MAX_AGE = 50.0, 0.1
LAYOUT = Layout(('slider.position', 'hinge.position', 'slider.velocity', 'hinge.velocity'),
                ('slide',), (-3.0,), (3.0,))
FIELDS = ('["joints:slider.position", "joints:hinge.position", "joints:slider.velocity", '
          '"joints:hinge.velocity"]')


@pytest.fixture(scope='module')
def pendulum_onnx(tmp_path_factory):
    """Return a MIX policy of the pendulum's layout (random weights), exported."""
    torch.manual_seed(3)
    policy = GaussianMixturePolicy(4, 1, (16,), [-3.0], [3.0])
    with torch.no_grad():
        for p in policy.parameters():
            p.normal_(0.0, 0.5)
        policy.adjustable.weight_head.bias.fill_(4.0)   # w near 1: pi_adj acts, not pi_neutral
    path = tmp_path_factory.mktemp('onnx') / 'pendulum.onnx'
    return export_onnx(ExportedPolicy(policy), path, {'version': 4, 'run': 'test'}, LAYOUT)


class Robot(rclpy.node.Node):
    """A stand-in robot: JointState at 50 Hz in a chosen mode; records commands, diagnostics."""

    def __init__(self, context):
        super().__init__('robot', context=context)
        self.pub = self.create_publisher(JointState, 'joint_states', qos_profile_sensor_data)
        self.create_subscription(Float64MultiArray, 'commands', self.on_command, 10)
        self.create_subscription(DiagnosticArray, '/diagnostics', self.on_diagnostics, 10)
        self.mode = 'good'
        self.commands: list[tuple[float, np.ndarray]] = []
        self.statuses: list[tuple[float, str]] = []
        self.sent: list[tuple[float, str]] = []
        self.create_timer(1.0 / 50.0, self.publish)

    def publish(self):
        if self.mode == 'stop':
            return
        names, position, velocity = ['slider', 'hinge'], [0.01, 0.02], [0.1, -0.1]
        if self.mode == 'nan':
            velocity = [0.1, math.nan]
        elif self.mode == 'short':
            position = [0.01]
        elif self.mode == 'unknown':
            names = ['slider', 'hinge_typo']
        msg = JointState(name=names)
        msg.position = array.array('d', position)
        msg.velocity = array.array('d', velocity)
        self.pub.publish(msg)
        self.sent.append((time.monotonic(), self.mode))

    def on_command(self, msg):
        self.commands.append((time.monotonic(), np.frombuffer(msg.data, dtype=np.float64)))

    def on_diagnostics(self, msg):
        for status in msg.status:
            if status.name.startswith('controller'):
                self.statuses.append((time.monotonic(), status.message))


class Harness:
    """The controller and the stand-in robot on one executor."""

    def __init__(self, policy, *extra):
        self.context = rclpy.Context()
        rclpy.init(args=['test', '--ros-args', '-p', f'policy:={policy}',
                         '-p', f'control_hz:={HZ}', '-p', f'max_obs_age_s:={MAX_AGE}',
                         '-p', 'observation.sources:=[joints]',
                         '-p', 'observation.joints.topic:=joint_states',
                         '-p', 'observation.joints.type:=sensor_msgs/JointState',
                         '-p', f'observation.fields:={FIELDS}', '-p', 'diagnostics_hz:=20.0',
                         *extra], context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.controller = ControllerNode(context=self.context)
        self.robot = Robot(self.context)
        for node in (self.controller, self.robot):
            self.executor.add_node(node)

    def spin_until(self, predicate, timeout=10.0):
        deadline = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < deadline, 'timed out'
            self.executor.spin_once(timeout_sec=0.01)

    def spin_for(self, seconds):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.01)

    def call(self, service, request):
        client = self.robot.create_client(service, f'/controller/{service.__name__.lower()}'
                                          .replace('changestate', 'change_state')
                                          .replace('getstate', 'get_state'))
        assert client.wait_for_service(timeout_sec=5.0)
        future = client.call_async(request)
        self.spin_until(future.done)
        self.robot.destroy_client(client)
        return future.result()

    def change(self, label=None, transition_id=0):
        return self.call(ChangeState, ChangeState.Request(transition=Transition(
            id=transition_id, label=label or ''))).success

    def state(self):
        return self.call(GetState, GetState.Request()).current_state.label

    def close(self):
        for node in (self.robot, self.controller):
            self.executor.remove_node(node)
            node.destroy_node()
        rclpy.shutdown(context=self.context)


@pytest.fixture
def harness():
    made = []

    def make(policy, *extra):
        made.append(Harness(policy, *extra))
        return made[-1]
    yield make
    for h in made:
        h.close()


def test_lifecycle_transitions_in_order_and_out_of_order(harness, pendulum_onnx):
    h = harness(pendulum_onnx)
    assert h.state() == 'unconfigured'
    assert not h.change('activate')                 # activate before configure: refused
    assert not h.change(transition_id=Transition.TRANSITION_ACTIVATE)   # by id too
    assert not h.change('deactivate') and h.state() == 'unconfigured'
    assert h.change('configure') and h.state() == 'inactive'
    assert h.controller.policy is not None and not h.robot.commands    # no loop yet
    assert not h.change('configure')                # configure twice: refused
    assert h.change('activate') and h.state() == 'active'
    h.spin_until(lambda: len(h.robot.commands) >= 5)
    assert not h.change('cleanup')                  # cleanup while active: refused
    assert h.change('deactivate') and h.state() == 'inactive'
    h.spin_for(0.1)
    held = len(h.robot.commands)
    h.spin_for(0.3)
    assert len(h.robot.commands) == held            # the loop stopped...
    assert h.robot.commands[-1][1].tolist() == [0.0]   # ...after the safe command
    assert h.change('cleanup') and h.state() == 'unconfigured'
    assert h.controller.policy is None and h.controller.command_pub is None
    assert h.change('configure') and h.change('activate')   # the cycle again
    assert h.change('shutdown') and h.state() == 'finalized'
    refused = dict((kv.key, kv.value) for kv in h.controller.status().values)[
        'refused_transitions']
    assert 'activate in unconfigured' in refused and 'cleanup in active' in refused


def test_configure_refuses_a_map_that_does_not_fit_the_policy(harness, pendulum_onnx):
    three = '["joints:slider.position", "joints:hinge.position", "joints:slider.velocity"]'
    h = harness(pendulum_onnx, '-p', f'observation.fields:={three}')
    assert not h.change('configure') and h.state() == 'unconfigured'
    assert 'the observation map gives 3 values, the policy takes 4' in h.controller.error
    assert '3: hinge.velocity <- (none)' in h.controller.error
    h.spin_until(lambda: any('configure failed' in m for _, m in h.robot.statuses))
    h2 = harness('/no/such/file.onnx')
    assert not h2.change('configure') and 'not an ONNX model' in h2.controller.error
    h4 = harness(pendulum_onnx, '-p', 'control_hzz:=5.0', '-p', 'observation.imu.topic:=imu')
    assert not h4.change('configure')
    assert 'unknown parameters: control_hzz (did you mean control_hz?); observation.imu.topic' \
        in h4.controller.error
    h3 = harness(pendulum_onnx, '-p', 'command.order:=[cart]')
    assert not h3.change('configure')
    assert "command.order names 'cart'; the policy's actions are slide" in h3.controller.error


def first_after(items, since, predicate):
    """Return the time of the first item after `since` that satisfies predicate, else None."""
    return next((t for t, v in items if t > since and predicate(v)), None)


@pytest.mark.parametrize('mode, reason', [
    ('stop', 'joints: observation is'),
    ('nan', 'non-finite value of joints:hinge.velocity'),
    ('short', 'wrong-length JointState (position has 1 values for 2 names)'),
    ('unknown', "unknown joint 'hinge_typo' in the JointState (missing joints: hinge)"),
])
def test_watchdog_gives_the_safe_action_names_it_and_recovers(harness, pendulum_onnx, mode,
                                                              reason):
    h = harness(pendulum_onnx, '-p', 'autostart:=true')
    assert h.controller.lifecycle_state == 'active'
    acting = lambda v: v[0] != 0.0       # noqa: E731 (random weights: a non-zero action)
    h.spin_until(lambda: first_after(h.robot.commands, 0.0, acting) is not None)
    good = h.robot.commands[-1][1].copy()
    h.spin_for(0.2)
    last_good = max(t for t, m in h.robot.sent if m == 'good')
    h.robot.mode = mode
    h.spin_until(lambda: first_after(h.robot.commands, last_good, lambda v: v[0] == 0.0))
    safe_at = first_after(h.robot.commands, last_good, lambda v: v[0] == 0.0)
    # The fault's start: the first bad message, or (stop) the last good one. Within one
    # period (plus max_obs_age_s): counted in the controller's ticks, the policy's commands
    # after the start; a loaded machine may delay the ticks, never add to them.
    start = last_good if mode == 'stop' else min(t for t, m in h.robot.sent if m == mode)
    late = [v for t, v in h.robot.commands if start < t < safe_at and acting(v)]
    assert len(late) <= 1 + (round(MAX_AGE * HZ) if mode == 'stop' else 0), len(late)
    print(f'{mode}: safe command {1000 * (safe_at - start):.1f} ms after the fault')
    h.spin_until(lambda: first_after(h.robot.statuses, start, lambda m: reason in m), 2.0)
    assert any(reason in r for r in h.controller.reasons)
    h.robot.mode = 'good'
    back = time.monotonic()
    h.spin_until(lambda: first_after(h.robot.commands, back, acting) is not None, 2.0)
    np.testing.assert_allclose(h.robot.commands[-1][1], good, atol=1e-6)
    h.spin_until(lambda: first_after(h.robot.statuses, back,   # OK, or WARN of a loaded loop
                                     lambda m: 'safe action' not in m), 2.0)
    status = dict((kv.key, kv.value) for kv in h.controller.status().values)
    assert status['watchdog'] == 'ok' and int(status['safe_ticks']) > 0
    assert float(status['w_mean']) > 0.9 and status['dominant_component'] == 'pi_adj'
    assert h.controller.errors == 0


@pytest.mark.parametrize('safe', ['hold', 'neutral'])
def test_hold_and_neutral_safe_actions(harness, pendulum_onnx, safe):
    h = harness(pendulum_onnx, '-p', 'autostart:=true', '-p', f'safe_action:={safe}')
    h.spin_until(lambda: len(h.robot.commands) > 10 and h.robot.commands[-1][1][0] != 0.0)
    good = h.robot.commands[-1][1].copy()
    h.robot.mode = 'nan'
    fault = time.monotonic()
    h.spin_until(lambda: bool(h.controller.reasons))
    h.spin_for(0.1)
    after = [v for t, v in h.robot.commands if t > fault + 0.05]
    if safe == 'hold':
        expected = good
    else:       # pi_neutral's mean at the last good observation, clipped into the box
        obs = np.array([0.01, 0.02, 0.1, -0.1], dtype=np.float32)
        neutral = OnnxPolicy(pendulum_onnx).outputs(obs[None], names=['neutral_mean'])
        expected = np.clip(neutral['neutral_mean'][0], -3.0, 3.0)
        assert not np.allclose(expected, good)
    assert after and all(np.allclose(v, expected, atol=1e-6) for v in after)


def test_neutral_needs_a_mixture_and_sampling_needs_the_noise_inputs(harness, tmp_path):
    from mixcvar_ros.core.models.policies import GaussianMLPPolicy
    torch.manual_seed(0)
    plain = export_onnx(ExportedPolicy(GaussianMLPPolicy(4, 1, (8,), [-3.0], [3.0]),
                                       sampling=False), tmp_path / 'plain.onnx', {}, LAYOUT)
    h = harness(plain, '-p', 'safe_action:=neutral')
    assert not h.change('configure') and 'safe_action neutral needs a pi_neutral' in \
        h.controller.error
    h2 = harness(plain, '-p', 'deterministic:=false')
    assert not h2.change('configure') and 'exported without sampling' in h2.controller.error


def test_sampled_actions_differ_per_tick_and_stay_in_the_box(harness, pendulum_onnx):
    h = harness(pendulum_onnx, '-p', 'autostart:=true', '-p', 'deterministic:=false')
    h.spin_until(lambda: sum(v[0] != 0.0 for _, v in h.robot.commands) > 20)
    values = np.array([v[0] for _, v in h.robot.commands if v[0] != 0.0])
    assert len(np.unique(values)) > 15 and np.all(np.abs(values) <= 3.0)


def test_twist_commands(harness, pendulum_onnx):
    from geometry_msgs.msg import Twist
    h = harness(pendulum_onnx, '-p', 'autostart:=true', '-p', 'command.type:=geometry_msgs/Twist',
                '-p', 'command.topic:=cmd_vel', '-p', 'command.fields:=[angular.z]',
                '-p', 'command.scale:=[-2.0]')
    twists = []
    h.robot.create_subscription(Twist, 'cmd_vel', twists.append, 10)
    h.spin_until(lambda: len(h.robot.sent) > 5 and any(t.angular.z != 0.0 for t in twists))
    obs = np.array([[0.01, 0.02, 0.1, -0.1]], dtype=np.float32)
    action = OnnxPolicy(pendulum_onnx).act(obs, deterministic=True)[0, 0]
    assert twists[-1].angular.z == pytest.approx(-2.0 * float(np.clip(action, -3, 3)), abs=1e-5)
    assert twists[-1].linear.x == 0.0


def test_drl_lim_starts_k_at_k0_and_moves_it_by_the_rewards(harness, tmp_path):
    from std_msgs.msg import Float64

    from mixcvar_ros.core.algorithms.drl import DRLAgent, DRLConfig
    torch.manual_seed(0)
    agent = DRLAgent(4, DRLConfig(variant='lim', hidden=(16,), n_quantiles=8, gamma=0.9),
                     act_dim=1, action_low=[-3.0], action_high=[3.0])
    path = export_onnx(ExportedPolicy(agent), tmp_path / 'lim.onnx', {'gamma': 0.9}, LAYOUT)
    h = harness(path, '-p', 'autostart:=true', '-p', 'reward_topic:=reward')
    h.spin_until(lambda: h.controller.k is not None)
    obs = np.array([[0.01, 0.02, 0.1, -0.1]], dtype=np.float32)
    k0 = float(OnnxPolicy(path).initial_k(obs)[0])
    assert h.controller.k == pytest.approx(k0, abs=1e-5)
    pub = h.robot.create_publisher(Float64, 'reward', 10)
    h.spin_for(0.2)
    pub.publish(Float64(data=1.5))
    h.spin_until(lambda: h.controller.k != pytest.approx(k0, abs=1e-9))
    assert h.controller.k == pytest.approx((k0 - 1.5) / 0.9, abs=1e-5)


def test_the_torch_path_acts_as_the_onnx_file(tmp_path):
    from mixcvar_ros.core.models.export import TorchPolicy
    from mixcvar_ros.experiments.export import load_exportable
    from mixcvar_ros.nodes.controller import load_policy
    checkpoint = Path(__file__).parent / 'data' / 'inverted_pendulum_mix.safetensors'
    found = load_exportable(checkpoint, 'inverted_pendulum', 'mix')
    onnx = OnnxPolicy(export_onnx(found.module, tmp_path / 'p.onnx', found.metadata,
                                  found.layout))
    twin = load_policy(str(checkpoint), experiment='inverted_pendulum', algorithm='mix')
    assert isinstance(twin, TorchPolicy) and twin.layout == onnx.layout
    assert twin.version == onnx.version == 600
    rng = np.random.default_rng(0)
    for obs in rng.normal(scale=0.05, size=(50, 4)):
        a, b = twin.decide(obs, True), onnx.decide(obs, True)
        np.testing.assert_allclose(a.action, b.action, atol=1e-5)
        assert a.w == pytest.approx(b.w, abs=1e-6)
