"""The controller: a trained policy on a robot, through standard ROS interfaces only.

A managed lifecycle node (rclpy.lifecycle). configure loads the policy (an exported .onnx, run by
onnxruntime without torch, or a run's policy.safetensors through torch) and checks the params
file's observation and action maps against it; activate starts the loop at control_hz;
deactivate sends the safe command and stops it; cleanup frees everything. Each tick builds the
observation from the latest messages, acts (deterministic or sampled), clips the action to the
box and publishes the command; while a source is missing, stale or unusable the watchdog sends
the safe action (zero | hold | neutral) instead. Status on /diagnostics. docs/deploy.md.
"""

from __future__ import annotations

import array
import difflib
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, Twist, TwistStamped
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.exceptions import (NameValidationException, ParameterException,
                              ParameterUninitializedException)
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn
from rclpy.lifecycle.node import LifecycleNodeMixin
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from mixcvar_ros.core.errors import CheckpointError, CoreInputError
from mixcvar_ros.deploy.maps import (ARRAY, COMMAND_TYPES, JOINT_STATE, ODOMETRY, POSE,
                                     TWIST_STAMPED, ActionMap, MapError, ObservationMap)
from mixcvar_ros.deploy.policy import DeployedPolicy, OnnxPolicy
from mixcvar_ros.deploy.watchdog import SAFE_ACTIONS, RateMeter, Watchdog, Window
from mixcvar_ros.nodes.standalone import NUMBERS, Param, spin_until_signal, standalone_main

MESSAGE_CLASSES = {JOINT_STATE: JointState, ODOMETRY: Odometry, POSE: PoseStamped,
                   TWIST_STAMPED: TwistStamped, ARRAY: Float64MultiArray}
COMMAND_QOS = QoSProfile(depth=10)       # reliable: what a forward_command_controller takes


PARAMETERS = (
    Param('policy', '', 'the exported policy .onnx (onnxruntime, no torch), or a run '
          'directory / policy.safetensors (torch)'),
    Param('control_hz', 50.0, 'rate of the control loop', 0.1, 1000.0),
    Param('deterministic', True, "act by the policy's deterministic action (the mixture's "
          "heavier Gaussian's mean); false: sample by the exported graph's rule"),
    Param('seed', 0, 'seed of the noise of sampled actions', 0, 2 ** 31 - 1),
    Param('max_obs_age_s', 0.1, 'an observation older than this (since it arrived) gives the '
          'safe action', 0.001, 3600.0),
    Param('safe_action', 'zero', 'what the watchdog sends: hold is the last command, neutral '
          "pi_neutral's mean at the last good observation", choices=SAFE_ACTIONS),
    Param('observation.sources', [], 'names of the observation sources; each has '
          'observation.<name>.topic and observation.<name>.type'),
    Param('observation.fields', [], "the policy's observation in its order, as "
          '<source>:<field> (docs/deploy.md lists the fields of each type)'),
    Param('observation.scale', NUMBERS, 'per field: value = scale * raw + offset (default 1)'),
    Param('observation.offset', NUMBERS, 'per field (default 0)'),
    Param('command.topic', 'commands', 'topic of the commands'),
    Param('command.type', ARRAY, 'message type of the commands', choices=COMMAND_TYPES),
    Param('command.order', [], "the policy's action names (or indices) in the command's "
          'order (default: every action, in order)'),
    Param('command.scale', NUMBERS, 'per command entry: scale * clipped action + offset'),
    Param('command.offset', NUMBERS, 'per command entry (default 0)'),
    Param('command.fields', [], 'geometry_msgs/Twist: the field of each command entry '
          '(linear.x, angular.z, ...)'),
    Param('diagnostics_hz', 1.0, 'rate of the status on /diagnostics', 0.01, 100.0),
    Param('stats_window_s', 10.0, 'the loop rate and latency percentiles cover this many '
          'seconds', 0.1, 3600.0),
    Param('hardware_id', '', 'hardware_id of the diagnostic status'),
    Param('autostart', False, 'configure and activate at start (no lifecycle manager)'),
    Param('reward_topic', '', "DRL-lim: std_msgs/Float64 rewards that move k' = (k - r) / "
          'gamma after k0 (empty: k stays k0)'),
    Param('experiment', '', 'torch path: the experiment of a bare policy.safetensors'),
    Param('algorithm', '', 'torch path: the algorithm of a bare policy.safetensors'),
    Param('threads', 1, 'onnxruntime threads', 1, 64),
)
SOURCE_PARAMS = (('topic', 'topic of the source'),
                 ('type', 'message type: ' + ', '.join(MESSAGE_CLASSES)))


def load_policy(path: str, threads: int = 1, experiment: str = '',
                algorithm: str = '') -> DeployedPolicy:
    """Return the policy of a path: OnnxPolicy for .onnx; else the torch twin (imports torch)."""
    if not path:
        raise CheckpointError('policy is empty: give the exported .onnx (or a run directory)')
    if path.endswith('.onnx'):
        return OnnxPolicy(path, threads)
    from pathlib import Path

    from mixcvar_ros.core.models.export import TorchPolicy
    from mixcvar_ros.core.process import limit_torch_threads
    from mixcvar_ros.experiments.export import load_exportable

    limit_torch_threads()
    found = load_exportable(Path(path), experiment or None, algorithm or None)
    return TorchPolicy(found.module, found.layout, found.metadata)


class ControllerNode(LifecycleNode):
    """A policy at a fixed rate on standard topics, with a watchdog and diagnostics."""

    def __init__(self, **kwargs):
        super().__init__('controller', **kwargs)
        for param in PARAMETERS:
            self.declare_parameter(param.name, param.declared_default(), param.descriptor())
        self.diagnostics = self.create_publisher(DiagnosticArray, '/diagnostics', 10)
        self.diag_timer = None
        self.policy: DeployedPolicy | None = None
        self.error = ''                  # why the last configure failed
        self.refused: list[str] = []     # transitions refused (not available in that state)
        self.subscriptions_made: list = []
        self.command_pub = None
        self.timer = None
        self.state_label = 'unconfigured'
        self.errors = 0                  # callbacks that raised (caught; the node goes on)
        self.reset_counters()
        hz = self.get_parameter('diagnostics_hz').value
        self.diag_timer = self.create_timer(1.0 / hz, self.guarded(self.publish_diagnostics))
        if self.get_parameter('autostart').value:
            if self.request('configure'):
                self.request('activate')

    # --- lifecycle --------------------------------------------------------------------------

    def _LifecycleNodeMixin__on_change_state(self, req, resp):
        """Serve change_state, refusing a transition the current state does not have.

        rclpy 7.1.6 raises RCLError out of the service callback for such an id, which ends
        the executor's spin: a client's out-of-order request must not stop the controller.
        """
        label = req.transition.label or self.transition_label(req.transition.id)
        if label not in self.available_labels():
            self.refuse(label or f'transition id {req.transition.id}')
            resp.success = False
            return resp
        return LifecycleNodeMixin._LifecycleNodeMixin__on_change_state(self, req, resp)

    def available_labels(self) -> list[str]:
        """Return the labels of the transitions the current state has."""
        return [t[1] for t in self._state_machine.available_transitions]

    def transition_label(self, transition_id: int) -> str:
        """Return the label of a transition id available now ('' if none)."""
        return next((t[1] for t in self._state_machine.available_transitions
                     if t[0] == transition_id), '')

    def refuse(self, label: str) -> None:
        """Record a refused transition (reported in the diagnostics)."""
        state = self._state_machine.current_state[1]
        self.refused.append(f'{label} in {state}')
        self.get_logger().warning(f'refused {label!r}: not a transition of the {state} state '
                                  f'(available: {", ".join(self.available_labels())})')

    def request(self, label: str) -> bool:
        """Run a transition by label; False (refused or failed) instead of raising."""
        if label not in self.available_labels():
            self.refuse(label)
            return False
        trigger = getattr(self, f'trigger_{label}')
        return trigger() == TransitionCallbackReturn.SUCCESS

    @property
    def lifecycle_state(self) -> str:
        """Return the current state's label."""
        return self._state_machine.current_state[1]

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Load the policy, build and check the maps, subscribe; refuse with a reason."""
        try:
            self.configure()
        except (CoreInputError, CheckpointError, OSError, ValueError, TypeError,
                NameValidationException, ParameterException) as exc:
            self.error = str(exc)
            self.get_logger().error(f'cannot configure: {exc}')
            self.release()
            return TransitionCallbackReturn.FAILURE
        self.error = ''
        self.state_label = 'inactive'
        return TransitionCallbackReturn.SUCCESS

    def configure(self) -> None:
        """Do what on_configure does; raise on anything that cannot work."""
        value = self.value
        self.control_hz = value('control_hz')
        self.deterministic = value('deterministic')
        self.safe_mode = value('safe_action')
        if self.safe_mode not in SAFE_ACTIONS:
            raise MapError(f'safe_action is {self.safe_mode!r}; it must be one of '
                           f'{", ".join(SAFE_ACTIONS)}')
        names = value('observation.sources')
        sources = {}
        for name in names:
            for key, text in SOURCE_PARAMS:
                full = f'observation.{name}.{key}'
                if not self.has_parameter(full):
                    self.declare_parameter(full, '', ParameterDescriptor(description=text))
            sources[name] = (value(f'observation.{name}.topic'),
                             value(f'observation.{name}.type'))
        self.check_overrides()
        self.obs_map = ObservationMap.from_params(sources, value('observation.fields'),
                                                  value('observation.scale'),
                                                  value('observation.offset'))
        policy = load_policy(value('policy'), value('threads'), value('experiment'),
                             value('algorithm'))
        notes = self.obs_map.check(policy.layout)
        self.action_map = ActionMap(policy.layout, value('command.type'),
                                    value('command.order'), value('command.scale'),
                                    value('command.offset'), value('command.fields'))
        if self.safe_mode == 'neutral' and not policy.has_neutral:
            raise MapError(f'safe_action neutral needs a pi_neutral; this policy is a '
                           f'{policy.kind} (use zero or hold)')
        if not self.deterministic and not policy.sampling:
            raise MapError('deterministic is false but the policy was exported without '
                           'sampling: re-export without --no-sampling, or act deterministically')
        # One call of each kind now: onnxruntime's first run allocates, and must not be a tick's.
        warm = np.zeros(policy.layout.obs_size)
        policy.decide(warm, True, k=0.0 if policy.tracks_k else None)
        if policy.sampling:
            policy.decide(warm, False, np.random.default_rng(0),
                          k=0.0 if policy.tracks_k else None)
        self.policy = policy
        self.gamma = float(policy.metadata.get('gamma', 1.0))
        self.watchdog = Watchdog(list(sources), value('max_obs_age_s'))
        for name, (topic, kind) in sources.items():
            self.subscriptions_made.append(self.create_subscription(
                MESSAGE_CLASSES[kind], topic, self.guarded(self.on_message, name),
                qos_profile_sensor_data))
        if value('reward_topic') and policy.tracks_k:
            self.subscriptions_made.append(self.create_subscription(
                Float64, value('reward_topic'), self.guarded(self.on_reward), 10))
        self.command_type = value('command.type')
        self.command_pub = self.create_publisher(
            Float64MultiArray if self.command_type == ARRAY else Twist, value('command.topic'),
            COMMAND_QOS)
        for note in notes:
            self.get_logger().warning(note)
        meta = policy.metadata
        self.get_logger().info(
            f'configured: {value("policy")} ({policy.kind}, version {policy.version}, '
            f'{meta.get("algorithm", "?")} on {meta.get("experiment", "?")}, run '
            f'{meta.get("run", "?")}); {self.obs_map.size} observation values from '
            f'{", ".join(f"{n} ({t})" for n, (t, _) in sources.items())}; {self.action_map.size}'
            f' command values on {value("command.topic")} ({self.command_type}) at '
            f'{self.control_hz:g} Hz; safe action {self.safe_mode}')

    def check_overrides(self) -> None:
        """Refuse a -p or params-file name the controller does not have (rclpy ignores it)."""
        unknown = sorted(n for n in self._parameter_overrides if not self.has_parameter(n))
        if unknown:
            known = [p.name for p in PARAMETERS]
            hints = [f'{n} (did you mean {", ".join(close)}?)' if close else n for n, close in
                     ((n, difflib.get_close_matches(n, known, n=2)) for n in unknown)]
            raise MapError(f'unknown parameters: {"; ".join(hints)}')

    def value(self, name: str) -> Any:
        """Return a parameter's setting: arrays as lists, numbers of arrays as floats."""
        try:
            got = self.get_parameter(name).value
        except ParameterUninitializedException:     # an array declared empty, never set
            return []
        if isinstance(got, (list, tuple, array.array)):
            got = list(got)
            if any(p.name == name and p.default == NUMBERS for p in PARAMETERS):
                return [float(v) for v in got]
        if got is None:
            return []
        return got

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Start the loop at control_hz."""
        self.reset_counters()
        self.rng = np.random.default_rng(self.value('seed'))
        self.k: float | None = None
        self.timer = self.create_timer(1.0 / self.control_hz, self.guarded(self.tick))
        self.state_label = 'active'
        self.get_logger().info(f'active at {self.control_hz:g} Hz')
        return TransitionCallbackReturn.SUCCESS

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Stop the loop and send the safe command once (a forward controller holds it)."""
        self.stop_loop()
        self.state_label = 'inactive'
        return TransitionCallbackReturn.SUCCESS

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Free the policy, subscriptions and the command publisher."""
        self.release()
        self.state_label = 'unconfigured'
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Send the safe command if running, then free everything."""
        self.stop_loop()
        self.release()
        self.state_label = 'finalized'
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        """Free everything after an unexpected error in a transition (back to unconfigured)."""
        self.timer_off()
        self.release()
        self.state_label = 'unconfigured'
        return TransitionCallbackReturn.SUCCESS

    def stop_loop(self) -> None:
        """Cancel the loop's timer and publish the safe command once, if it was running."""
        if self.timer is None:
            return
        self.timer_off()
        self.publish(self.safe_command(['deactivated']))

    def timer_off(self) -> None:
        """Destroy the loop's timer."""
        if self.timer is not None:
            self.destroy_timer(self.timer)
            self.timer = None

    def release(self) -> None:
        """Destroy what configure made (safe to call twice)."""
        for sub in self.subscriptions_made:
            self.destroy_subscription(sub)
        self.subscriptions_made = []
        if self.command_pub is not None:
            self.destroy_publisher(self.command_pub)
            self.command_pub = None
        self.policy = None

    # --- the loop ---------------------------------------------------------------------------

    def reset_counters(self) -> None:
        """Start the statistics afresh (at activation)."""
        hz = float(self.get_parameter('control_hz').value)
        size = max(2, int(self.get_parameter('stats_window_s').value * hz))
        self.rate = RateMeter(size)
        self.inference, self.latency = Window(size), Window(size)
        self.reaction, self.obs_age, self.w = Window(size), Window(size), Window(size)
        self.ticks = self.safe_ticks = 0
        self.reasons: list[str] = []
        self.last_command: np.ndarray | None = None
        self.neutral_mean: np.ndarray | None = None
        self.last_reacted = -1.0

    def guarded(self, callback, *bound):
        """Return a callback that logs and counts what it raises instead of ending spin."""
        def run(*args):
            try:
                callback(*bound, *args)
            except Exception as exc:    # noqa: BLE001 (nothing received may stop the loop)
                self.errors += 1
                self.get_logger().error(f'{callback.__name__}: {type(exc).__name__}: {exc}',
                                        throttle_duration_sec=5.0)
                if callback == self.tick and self.command_pub is not None:
                    self.publish(self.safe_command([f'internal error: {exc}']))
        return run

    def on_message(self, name: str, msg: object) -> None:
        """Read a source's message into the watchdog (values, or the fault that stops them)."""
        values, fault = self.obs_map.readers[name].read(msg)
        self.watchdog.received(name, time.monotonic(), values, fault)

    def on_reward(self, msg: Float64) -> None:
        """Move DRL-lim's k by a reward: k' = (k - r) / gamma."""
        if self.k is not None and np.isfinite(msg.data):
            self.k = (self.k - float(msg.data)) / self.gamma

    def tick(self) -> None:
        """One control step: observation, action (or the safe action), command."""
        start = time.monotonic()
        self.rate.tick(start)
        self.ticks += 1
        reasons = self.watchdog.check(start)
        decision = None
        if not reasons:
            obs = self.obs_map.assemble(self.watchdog.values())
            if self.policy.tracks_k and self.k is None:
                self.k = float(self.policy.initial_k(obs)[0])
            before = time.monotonic()
            decision = self.policy.decide(obs, self.deterministic, self.rng, self.k)
            self.inference.add(time.monotonic() - before)
            if not np.all(np.isfinite(decision.action)):
                reasons = ['policy: non-finite action']
        if reasons:
            values = self.safe_command(reasons)
            self.safe_ticks += 1
        else:
            values = self.action_map.command(decision.action)
            if decision.neutral_mean is not None:
                self.neutral_mean = decision.neutral_mean
            if decision.w is not None:
                self.w.add(decision.w)
        self.note_reasons(reasons)
        self.publish(values)
        end = time.monotonic()
        self.latency.add(end - start)
        ages = [self.watchdog.age(n, start) for n in self.watchdog.sources]
        if all(np.isfinite(ages)):
            self.obs_age.add(max(ages))
        if not reasons:         # a new observation's first command: its reaction time
            newest = start - min(ages)
            if newest > self.last_reacted:
                self.reaction.add(end - newest)
                self.last_reacted = newest

    def safe_command(self, reasons: Sequence[str]) -> np.ndarray:
        """Return the command of the configured safe action."""
        if self.safe_mode == 'hold' and self.last_command is not None:
            return self.last_command
        if self.safe_mode == 'neutral' and self.neutral_mean is not None:
            return self.action_map.command(self.neutral_mean)
        return self.action_map.command(self.action_map.zero())

    def note_reasons(self, reasons: list[str]) -> None:
        """Log when the watchdog's verdict changes (entering, changing or leaving safe)."""
        if reasons == self.reasons:
            return
        if reasons:
            self.get_logger().warning(f'safe action ({self.safe_mode}): ' + '; '.join(reasons))
        else:
            self.get_logger().info('observation usable again: acting on the policy')
        self.reasons = list(reasons)

    def publish(self, values: np.ndarray) -> None:
        """Publish command values as the configured message type."""
        if self.command_pub is None:
            return
        values = np.asarray(values, dtype=np.float64)
        if self.command_type == ARRAY:
            msg = Float64MultiArray()
            msg.data = array.array('d', values.tobytes())
        else:
            msg = Twist()
            for field, v in zip(self.action_map.fields, values):
                part, axis = field.split('.')
                setattr(getattr(msg, part), axis, float(v))
        self.command_pub.publish(msg)
        self.last_command = values

    # --- diagnostics ------------------------------------------------------------------------

    def status(self) -> DiagnosticStatus:
        """Return the controller's diagnostic, as the /diagnostics convention has it."""
        state = self.lifecycle_state
        ms = 1000.0
        values: dict[str, Any] = {'lifecycle_state': state}
        if self.policy is not None:
            meta = self.policy.metadata
            values.update(policy=self.value('policy'), policy_kind=self.policy.kind,
                          policy_version=self.policy.version,
                          training_run=meta.get('run', ''),
                          algorithm=meta.get('algorithm', ''))
        rate = self.rate.rate()
        w = self.w.mean()
        values.update({
            'control_hz': self.get_parameter('control_hz').value, 'loop_rate_hz': rate,
            'inference_p50_ms': self.inference.percentile(50) * ms,
            'inference_p99_ms': self.inference.percentile(99) * ms,
            'tick_to_command_p50_ms': self.latency.percentile(50) * ms,
            'tick_to_command_p99_ms': self.latency.percentile(99) * ms,
            'observation_to_command_p50_ms': self.reaction.percentile(50) * ms,
            'observation_to_command_p99_ms': self.reaction.percentile(99) * ms,
            'observation_age_p50_ms': self.obs_age.percentile(50) * ms,
            'observation_age_p99_ms': self.obs_age.percentile(99) * ms,
            'watchdog': 'safe' if self.reasons else 'ok',
            'watchdog_reasons': '; '.join(self.reasons),
            'safe_action': self.get_parameter('safe_action').value,
            'ticks': self.ticks, 'safe_ticks': self.safe_ticks, 'w_mean': w,
            'dominant_component': ('pi_adj' if w >= 0.5 else 'pi_neutral') if np.isfinite(w)
            else 'none',
            'refused_transitions': '; '.join(self.refused[-5:]), 'callback_errors': self.errors,
        })
        if self.policy is not None:
            for name, source in self.watchdog.sources.items():
                values[f'{name}_messages'] = source.messages
                values[f'{name}_rejected'] = source.rejected
        if state == 'active' and self.reasons:
            level, message = DiagnosticStatus.ERROR, (
                f'safe action ({self.safe_mode}): ' + '; '.join(self.reasons))
        elif state == 'active' and len(self.rate.ticks) > 10 and \
                abs(rate - self.control_hz) > 0.01 * self.control_hz:
            level, message = DiagnosticStatus.WARN, (
                f'loop at {rate:.2f} Hz, control_hz {self.control_hz:g}')
        elif state == 'active':
            level, message = DiagnosticStatus.OK, 'acting on the policy'
        elif self.error:
            level, message = DiagnosticStatus.ERROR, f'{state}: configure failed: {self.error}'
        else:
            level, message = DiagnosticStatus.STALE, state
        return DiagnosticStatus(
            level=level, name=f'{self.get_name()}: controller', message=message,
            hardware_id=self.get_parameter('hardware_id').value,
            values=[KeyValue(key=k, value=f'{v:.4g}' if isinstance(v, float) else str(v))
                    for k, v in values.items()])

    def publish_diagnostics(self) -> None:
        """Publish the status on /diagnostics."""
        msg = DiagnosticArray(status=[self.status()])
        msg.header.stamp = self.get_clock().now().to_msg()
        self.diagnostics.publish(msg)


# --- processes ------------------------------------------------------------------------------

def run_controller(node: ControllerNode) -> int:
    """Spin until SIGINT / SIGTERM, then send the safe command once; 2 if it never activated."""
    if node.get_parameter('autostart').value and node.lifecycle_state != 'active':
        sys.stderr.write(f'controller: cannot start: {node.error or "activation failed"}\n')
        return 2
    spin_until_signal(node)
    if node.lifecycle_state == 'active':
        node.request('deactivate')
    return 0


def shut_down(node: ControllerNode) -> None:
    """Take the node through its lifecycle's shutdown before it is destroyed."""
    if node.lifecycle_state != 'finalized':
        node.trigger_shutdown()


def main(args: list[str] | None = None) -> int:
    """Run the controller until SIGINT / SIGTERM; 2 on invalid parameters."""
    return standalone_main('controller', __doc__, PARAMETERS, ControllerNode, run_controller,
                           args, before_destroy=shut_down)


if __name__ == '__main__':
    sys.exit(main())
