"""The simulation bridge node: steps B environments in lockstep with the policy's actions.

Protocol (one experiment = one namespace):
- `collect` (CollectRequest) asks for N episodes of a policy version: the bridge starts
  min(N, B) slots, restarts finished slots until N have started, then lets them idle.
- `state` (StateBatch, seq k) carries every slot's observation and the version its episode
  must be acted on with; the bridge then waits for `action` seq k, steps every active slot,
  publishes `reward` seq k, and the next `state` (k + 1) while any slot is active.
- `/clock` advances by the env's dt per step, so nodes can run with use_sim_time (published
  only while it has a subscriber: the topic is volatile, so nobody misses anything).
Nothing waits on wall-clock time: a run is a deterministic function of its seeds. If no action
comes within action_timeout seconds the bridge says so in the log and re-sends the state.
With autostart, slots restart forever (version -1): a deployable simulator for the policy node.
"""

from __future__ import annotations

import sys
import time

import numpy as np
from builtin_interfaces.msg import Time
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_srvs.srv import SetBool, Trigger

from mixcvar_ros.core.assembler import info_to_row
from mixcvar_ros.core.collect import env_action
from mixcvar_ros.nodes.common import RecordIO
from mixcvar_ros.nodes.params import declare_experiment
from msg_schemas.records import INFO_FIELDS, ActionBatch, CollectRequest, RewardBatch, StateBatch
from sim_bridge.vector import VectorEnv

SHARED = ('env', 'noise_mode', 'seed', 'num_envs', 'batch_size')


class SimBridgeNode(Node):
    """Steps a sim_bridge.vector.VectorEnv on `action` messages, publishes state and reward."""

    def __init__(self, **kwargs):
        super().__init__('sim_bridge', **kwargs)
        self.config = declare_experiment(self, SHARED)
        self.action_timeout = self.declare_parameter(
            'action_timeout', 10.0, ParameterDescriptor(
                description='seconds to wait for a step\'s actions before saying so and '
                            're-sending the state',
                floating_point_range=[FloatingPointRange(from_value=0.01, to_value=3600.0,
                                                         step=0.0)])).value
        self.autostart = self.declare_parameter(
            'autostart', False, ParameterDescriptor(
                description='run episodes continuously (version -1) without collect requests',
                read_only=True)).value
        self.require_recorder = self.declare_parameter(
            'require_recorder', not self.autostart, ParameterDescriptor(
                description='hold the first state until a `reward` subscriber (the rollout '
                            'node) is there, so no step goes unrecorded', read_only=True)).value
        self.add_on_set_parameters_callback(self._on_set_parameters)
        cfg = self.config
        self.env = VectorEnv(cfg.env_id, cfg.slots, cfg.seed, cfg.env_kwargs())
        self.obs_dim = int(np.prod(self.env.single_observation_space.shape) or 1)
        self.action_space = self.env.single_action_space
        self.act_dim = int(np.prod(self.action_space.shape) or 1)
        b = self.env.num_envs
        self.version = np.full(b, -1, dtype=np.int64)
        self.neutral_version = -1
        self.seq = -1                 # seq of the state awaiting actions (-1: none)
        self.next_seq = 0
        self.to_start = 0             # episodes of the current request not yet started
        self.request_id = 0
        self.request_version = -1
        self.deferred = False         # a state waits for its subscribers to appear
        self.peers_seen = False
        self.paused = False
        self.held_action: ActionBatch | None = None
        self.sent_at = 0.0
        self.steps = 0
        self.timeouts = 0             # times the actions for a state were overdue
        self.io = RecordIO(self)
        for name in ('state', 'reward'):
            self.io.publisher(name)
        self.clock_pub = self.create_publisher(Clock, '/clock', 10)
        self.io.subscribe('action', self.on_action)
        self.io.subscribe('collect', self.on_collect)
        self.create_service(Trigger, '~/reset', self.on_reset)
        self.create_service(SetBool, '~/pause', self.on_pause)
        self.create_service(Trigger, '~/step', self.on_step)
        self.create_timer(0.05, self.check_timeout)
        if self.autostart:
            self.to_start = sys.maxsize
            self.start_slots()
            self.publish_state()

    def _on_set_parameters(self, parameters):
        """Apply a new action_timeout at once (its range is checked by the descriptor)."""
        for param in parameters:
            if param.name == 'action_timeout':
                self.action_timeout = float(param.value)
        return SetParametersResult(successful=True)

    # --- requests ---------------------------------------------------------------------------

    def on_collect(self, request: CollectRequest) -> None:
        """Start the episodes of a new collect request."""
        if request.request_id <= self.request_id:
            return                    # transient-local redelivery of a request already served
        self.request_id = request.request_id
        self.to_start = request.episodes
        self.request_version = request.version
        self.neutral_version = request.neutral_version
        self.start_slots()
        if self.seq < 0 and not self.deferred:
            self.publish_state()

    def start_slots(self) -> None:
        """Reset idle slots while the current request has episodes left to start."""
        idle = [int(i) for i in np.flatnonzero(~self.env.active)]
        chosen = idle[:min(len(idle), self.to_start)]
        if chosen:
            self.env.reset(chosen)
            self.version[chosen] = -1 if self.autostart else self.request_version
            self.to_start -= len(chosen)

    def peers_ready(self) -> bool:
        """Return True once the state (and, if required, reward) topics have had subscribers.

        Checked until the first success only: a graph query per step would sit on the hot
        path, and later joiners get the streams' transient-local history anyway.
        """
        if not self.peers_seen:
            self.peers_seen = self.count_subscribers(self.resolve_topic_name('state')) > 0 and (
                not self.require_recorder
                or self.count_subscribers(self.resolve_topic_name('reward')) > 0)
        return self.peers_seen

    def publish_state(self) -> None:
        """Publish the next state if any slot is inside an episode."""
        if not self.env.active.any():
            self.seq = -1
            return
        if not self.peers_ready():
            self.deferred = True      # check_timeout publishes it once the peers are there
            return
        self.deferred = False
        self.seq = self.next_seq
        self.next_seq += 1
        env = self.env
        self.last_state = StateBatch(
            seq=self.seq, active=env.active.copy(), episode=env.episode_index.copy(),
            step=env.episode_steps.copy(), version=np.where(env.active, self.version, -1),
            neutral_version=self.neutral_version,
            obs=env.observations.reshape(env.num_envs, -1).astype(np.float64))
        self.io.publish('state', self.last_state)
        self.sent_at = time.monotonic()

    # --- stepping ---------------------------------------------------------------------------

    def on_action(self, action: ActionBatch) -> None:
        """Step the envs with the actions for the pending state."""
        if action.seq != self.seq or self.seq < 0:
            self.io.dropped.drop('action', f'stale or unexpected seq {action.seq} '
                                           f'(waiting for {self.seq})')
            return
        b = self.env.num_envs
        if action.actions.shape != (b, self.act_dim):
            self.io.dropped.drop('action', f'shape {action.actions.shape}, expected '
                                           f'{(b, self.act_dim)}')
            return
        required = self.last_state.version
        active = self.last_state.active
        if np.any(active & (required >= 0) & (action.version != required)):
            self.io.dropped.drop('action', f'seq {action.seq}: actions from policy version '
                                           f'{action.version[active]} but episodes need '
                                           f'{required[active]}')
            return
        if self.paused:
            self.held_action = action
            return
        self.apply(action)

    def apply(self, action: ActionBatch) -> None:
        """Step every active slot with its action and publish reward, then the next state."""
        actions = action.actions.reshape((self.env.num_envs,) + self.action_space.shape)
        if self._discrete:
            actions = np.rint(actions).astype(np.int64)
        try:
            step = self.env.step(env_action(self.action_space, actions))
        except ValueError as exc:     # action outside the space: drop, keep the state pending
            self.io.dropped.drop('action', str(exc))
            return
        self.steps += int(np.count_nonzero(step.stepped))
        info = np.stack([info_to_row(INFO_FIELDS, i) for i in step.infos])
        self.io.publish('reward', RewardBatch(
            seq=self.seq, stepped=step.stepped, reward=step.reward,
            terminated=step.terminated, truncated=step.truncated,
            next_obs=step.obs.reshape(self.env.num_envs, -1).astype(np.float64), info=info))
        if self.clock_pub.get_subscription_count():     # nobody on use_sim_time: skip it
            self.clock_pub.publish(Clock(clock=self.sim_time()))
        self.start_slots()
        self.publish_state()

    @property
    def _discrete(self) -> bool:
        return not self.action_space.shape

    def sim_time(self) -> Time:
        """Return the simulated time: steps so far times the env's dt (1 s if it has none)."""
        nanos = int(self.next_seq * (self.env.dt or 1.0) * 1e9)
        return Time(sec=nanos // 10**9, nanosec=nanos % 10**9)

    def check_timeout(self) -> None:
        """Publish a deferred state; say so in the log, and re-send, when actions are late."""
        if self.deferred:
            self.publish_state()
            return
        if self.seq < 0 or self.paused:
            return
        waited = time.monotonic() - self.sent_at
        if waited > self.action_timeout:
            self.get_logger().warning(
                f'no actions for state seq {self.seq} after {waited:.1f} s (is a policy node '
                f'running in this namespace?); re-sending the state')
            self.io.publish('state', self.last_state)
            self.sent_at = time.monotonic()
            self.timeouts += 1

    # --- services ---------------------------------------------------------------------------

    def on_reset(self, request, response):
        """Abandon every episode and the current request; publish nothing until asked."""
        self.env.active[:] = False    # idle slots are reset when a request starts them
        self.to_start = 0
        self.seq = -1
        response.success, response.message = True, 'all slots idle; waiting for collect'
        return response

    def on_pause(self, request, response):
        """Pause (True) or resume (False) stepping."""
        self.paused = bool(request.data)
        if not self.paused and self.held_action is not None:
            held, self.held_action = self.held_action, None
            self.apply(held)
        response.success, response.message = True, 'paused' if self.paused else 'running'
        return response

    def on_step(self, request, response):
        """While paused, apply the actions received for the pending state (one step)."""
        if not self.paused or self.held_action is None:
            response.success = False
            response.message = 'not paused' if not self.paused else 'no actions received yet'
            return response
        held, self.held_action = self.held_action, None
        self.apply(held)
        response.success, response.message = True, f'stepped; next seq {self.seq}'
        return response

    def destroy_node(self) -> None:
        """Close the environments, then the node."""
        self.env.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Run the bridge alone (its peers run in other processes of the same namespace)."""
    from mixcvar_ros.nodes.launch import run_single
    return run_single(SimBridgeNode, args, 'sim_bridge', __doc__)


if __name__ == '__main__':
    sys.exit(main())
