"""The simulation bridge node: steps B environments in lockstep with the policy's actions.

`collect` asks for N episodes of a policy version; the bridge starts slots until N have
started, publishes `state` (seq k), waits for `action` seq k, steps the active slots and
publishes `reward` seq k. Options: `lanes` (several states in flight), `shards` (slots stepped
in worker processes), `autostart` (a deployable simulator). Nothing waits on wall-clock time,
so a run is a function of its seeds; checkpoints and resumes go through the run directory.
Protocol, restarts and resumes: docs/environments.md ("The bridge node"), docs/reliability.md.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from typing import NamedTuple

import numpy as np
from builtin_interfaces.msg import Time
from rcl_interfaces.msg import SetParametersResult
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from std_srvs.srv import SetBool, Trigger

from mixcvar_ros.core.data.assembler import info_rows
from mixcvar_ros.core.data.collect import env_action
from mixcvar_ros.core.errors import CheckpointError
from mixcvar_ros.core.runs.runstate import (load_state, node_state_path, read_json, save_state,
                                            state_dir, write_json)
from mixcvar_ros.nodes.exits import EXIT_FAILED, Stop
from mixcvar_ros.nodes.params import NodeParam, declare_experiment, declare_node_params
from mixcvar_ros.nodes.peers import PeerWatch, add_status_service, declare_peer_timeout
from mixcvar_ros.nodes.records import RecordIO
from msg_schemas.records import (BASE_INFO_FIELDS, INFO_FIELDS, MAX_INCARNATION, ActionBatch,
                                 CollectRequest, RewardBatch, ShutdownNotice, StateBatch,
                                 make_seq, row_contexts)
from sim_bridge.envs import DRIVING_ID
from sim_bridge.vector import IN_PROCESS_BACKENDS, VectorEnv

SHARED = ('env', 'noise_mode', 'seed', 'num_envs', 'batch_size', 'run_dir', 'algorithm',
          'learning_starts', 'weights_every_steps', 'max_env_steps')
PARAMETERS = (
    NodeParam('action_timeout', 10.0, 'seconds to wait for a step\'s actions before saying so '
              'and re-sending the state', read_only=False, low=0.01, high=3600.0),
    NodeParam('autostart', False, 'run episodes continuously (version -1) without collect '
              'requests'),
    NodeParam('require_recorder', True, 'hold the first state until a `reward` subscriber (the '
              'rollout node) is there, so no step goes unrecorded (default: not autostart)'),
    NodeParam('lanes', 1, 'states in flight at once, each for its own group of the active '
              'slots: the bridge steps one group while the policy acts on another (1 = '
              'lockstep; 2 keeps two processes busy)', low=1, high=64),
    NodeParam('shards', 1, 'step the slots in this many processes at once (this one and '
              'shards - 1 workers, each its share): env-bound domains use more cores; the '
              'results do not change', low=1, high=64),
    NodeParam('backend', 'batched', 'how the slots step: batched (one object steps all of them, '
              'numpy over the batch, where the domain has one: the MuJoCo envs and the Driving '
              'Game) | loop (one gymnasium env per slot); the results are the same'),
)
# The bridge's own file in the resume state: its highest incarnation and the last epoch whose
# first request it served (a bridge restarted in that epoch must not go back again).
BRIDGE_FILE = 'sim_bridge.json'
# Seconds between checks for late actions: often while a state waits for its subscribers (the
# start), then at most TIMEOUT_CHECK_S; each check costs the hosting process an executor turn.
DEFERRED_CHECK_S = 0.05
TIMEOUT_CHECK_S = 0.5


class InFlight(NamedTuple):
    """A state published and not yet stepped."""

    state: StateBatch
    sent_at: float                # time.monotonic() of its latest publication


class SimBridgeNode(Node):
    """Steps a sim_bridge.vector.VectorEnv on `action` messages, publishes state and reward."""

    def __init__(self, **kwargs):
        super().__init__('sim_bridge', **kwargs)
        self.config = declare_experiment(self, SHARED)
        autostart = declare_node_params(self, PARAMETERS[1:2])['autostart']
        own = declare_node_params(self, PARAMETERS[:1] + PARAMETERS[2:],
                                  defaults={'require_recorder': not autostart})
        self.action_timeout, self.autostart = own['action_timeout'], autostart
        self.require_recorder, self.lanes = own['require_recorder'], own['lanes']
        self.shards, self.backend = own['shards'], own['backend']
        if self.backend not in IN_PROCESS_BACKENDS:
            raise ValueError(f'backend must be one of {IN_PROCESS_BACKENDS}, got '
                             f'{self.backend!r}')
        self.add_on_set_parameters_callback(self._on_set_parameters)
        cfg = self.config
        # Off-policy learners: one request runs episodes continuously, each state requiring
        # the weights of the env steps stepped so far (core.runs.offpolicy).
        self.streaming = cfg.off_policy and not self.autostart
        if self.streaming and self.lanes > 1:
            raise ValueError(f'lanes:={self.lanes}: {cfg.algorithm} acts on every state with the '
                             f'weights of all the steps before it; use lanes:=1')
        self.env = self.vector_env(stream=0)
        self.obs_dim = int(np.prod(self.env.single_observation_space.shape) or 1)
        self.action_space = self.env.single_action_space
        self.act_dim = int(np.prod(self.action_space.shape) or 1)
        b = self.env.num_envs
        self.version = np.full(b, -1, dtype=np.int64)
        self.neutral_version = -1
        self.in_flight: dict[int, InFlight] = {}   # states awaiting actions, by seq
        self.epoch = -1               # the learner epoch served (-1: no request yet)
        self.incarnation = 0
        self.counter = 0              # states published in this incarnation
        self.abandoned = 0            # episodes given up for a newer request
        self.applied = 0              # states stepped (the clock advances by dt per lanes)
        self.to_start = 0             # episodes of the current request not yet started
        self.contexts: list[dict] | None = None     # the request's per-episode reset contexts
        self.started = 0              # episodes of the current request started so far
        # The Driving Game reports its leader counts and context in the reward's info too.
        self.info_fields = INFO_FIELDS if cfg.env_id == DRIVING_ID else BASE_INFO_FIELDS
        self.request_id = 0
        self.request_version = -1
        self.deferred = False         # a state waits for its subscribers to appear
        self.peers_seen = False
        self.paused = False
        self.held: deque[ActionBatch] = deque()   # actions received while paused
        self.steps = 0
        self.stream_from = (0, 0)     # (learner's env steps, self.steps) at the request
        self.timeouts = 0             # times the actions for a state were overdue
        self.io = RecordIO(self)
        for name in ('state', 'reward'):
            self.io.publisher(name)
        # /clock readers, counted on match events (not asked every step)
        self.clock_readers = 0
        self.clock_pub = self.create_publisher(
            Clock, '/clock', 10, event_callbacks=PublisherEventCallbacks(
                matched=lambda info: setattr(self, 'clock_readers', info.current_count)))
        self.io.subscribe('action', self.on_action)
        self.io.subscribe('collect', self.on_collect)
        self.io.subscribe('shutdown', self.on_shutdown)
        self.stop: Stop | None = None
        peers = {'policy': lambda: f'actions for state seqs {sorted(self.in_flight)}'}
        if not self.autostart:
            peers['learner'] = lambda: 'collect requests'
        if self.require_recorder:
            peers['rollout'] = lambda: 'a recorder of every step'
        self.peers = PeerWatch(self, peers, declare_peer_timeout(self), self.on_peer_back)
        add_status_service(self, lambda: {
            'epoch': self.epoch, 'request': self.request_id, 'version': self.request_version,
            'next_seq': self.next_seq, 'in_flight': sorted(self.in_flight),
            'active_slots': int(np.count_nonzero(self.env.active)), 'steps': self.steps,
            'abandoned_episodes': self.abandoned, 'missing_peers': self.peers.missing})
        if not cfg.run_dir and not self.autostart:
            self.get_logger().warning(
                'no run_dir: this bridge saves no state, so a resumed learner cannot send it '
                'back to a checkpoint and a restart of it reuses seqs; give it the learner\'s '
                'run_dir')
        self.create_service(Trigger, '~/reset', self.on_reset)
        self.create_service(SetBool, '~/pause', self.on_pause)
        self.create_service(Trigger, '~/step', self.on_step)
        self.check_timer = self.create_timer(DEFERRED_CHECK_S, self.check_timeout)
        if self.autostart:
            self.epoch = 0
            self.to_start = sys.maxsize
            self.start_slots()
            self.publish_states()

    def vector_env(self, stream: int) -> VectorEnv:
        """Return the slots' VectorEnv of a seed stream (0: the run's; k: a restart's)."""
        cfg = self.config
        return VectorEnv(cfg.env_id, cfg.slots, cfg.seed, cfg.env_kwargs(), stream=stream,
                         shards=self.shards, backend=self.backend)

    @property
    def next_seq(self) -> int:
        """Return the seq the next state gets (records.make_seq)."""
        return make_seq(max(self.epoch, 0), self.incarnation, self.counter)

    def _on_set_parameters(self, parameters):
        """Apply a new action_timeout at once (its range is checked by the descriptor)."""
        for param in parameters:
            if param.name == 'action_timeout':
                self.action_timeout = float(param.value)
                if self.peers_seen:
                    self.check_timer.timer_period_ns = self.check_period_ns()
        return SetParametersResult(successful=True)

    # --- requests ---------------------------------------------------------------------------

    def on_collect(self, request: CollectRequest) -> None:
        """Start the episodes of a new collect request (first going back, for a resume)."""
        if request.epoch < self.epoch or (request.epoch == self.epoch
                                          and request.request_id <= self.request_id):
            return                    # a redelivery, or a request of a learner gone before
        if request.epoch > self.epoch:
            self.begin_epoch(request)
        self.abandon()
        if request.checkpoint:
            try:
                self.save_state(request.version)
            except OSError as exc:
                self.get_logger().error(f'cannot save the bridge\'s state: {exc}; it stops')
                self.stop = Stop(f'write error: {exc}', EXIT_FAILED)
                return
        self.request_id = request.request_id
        self.to_start = sys.maxsize if self.streaming else request.episodes
        self.contexts = (row_contexts(request.contexts)
                         if request.contexts is not None and not self.streaming else None)
        self.started = 0
        # Streaming: the request's version is the env steps the learner has consumed.
        self.stream_from = (request.version, self.steps)
        self.request_version = request.version
        self.neutral_version = request.neutral_version
        self.start_slots()
        if not self.deferred:
            self.publish_states()

    # --- restarts and resumes ------------------------------------------------------------

    def begin_epoch(self, request: CollectRequest) -> None:
        """Enter a learner epoch: go back to its checkpoint (a resume), or start afresh."""
        first_of_epoch = request.request_id == 1 and request.epoch > 0
        record = read_json(state_dir(self.config.run_dir) / BRIDGE_FILE, {}) \
            if self.config.run_dir else {}
        restored = False
        if first_of_epoch and record.get('served_epoch', -1) < request.epoch:
            restored = self.restore_state(request.version)
        if not restored and self.epoch < 0 and record:
            # Started again without a state to go back to: new seqs, new env streams.
            self.incarnation = int(record.get('max_incarnation', 0)) + 1
            if self.incarnation > MAX_INCARNATION:
                raise CheckpointError(f'sim_bridge: more than {MAX_INCARNATION} restarts')
            self.env.close()
            self.env = self.vector_env(stream=self.incarnation)
            self.counter = 0
            self.get_logger().info(f'started again without a state to resume from: '
                                   f'incarnation {self.incarnation} (new seqs and env seeds)')
        self.epoch = request.epoch
        self.request_id = 0
        if self.config.run_dir:
            try:
                write_json(state_dir(self.config.run_dir) / BRIDGE_FILE, {
                    'max_incarnation': max(self.incarnation,
                                           int(record.get('max_incarnation', 0))),
                    'served_epoch': request.epoch})
            except OSError as exc:
                self.get_logger().error(f'cannot write {BRIDGE_FILE}: {exc}')

    def abandon(self) -> None:
        """Give up the episodes still running and the states in flight (a newer request)."""
        running = int(np.count_nonzero(self.env.active))
        if running:
            self.abandoned += running
            self.get_logger().info(f'a new request: {running} unfinished episodes abandoned')
        self.env.active[:] = False
        self.in_flight.clear()
        self.held.clear()
        self.to_start = 0

    def snapshot(self) -> dict:
        """Return the bridge's state between requests (every slot idle)."""
        return {'env': self.env.snapshot(), 'incarnation': self.incarnation,
                'counter': self.counter, 'applied': self.applied, 'steps': self.steps}

    def save_state(self, update: int) -> None:
        """Write the state the learner's checkpoint at this update goes back to."""
        if self.config.run_dir:
            save_state(node_state_path(self.config.run_dir, update, 'sim_bridge'),
                       'sim_bridge', self.snapshot())

    def restore_state(self, update: int) -> bool:
        """Go back to the state saved for a checkpoint update; False if there is none."""
        path = node_state_path(self.config.run_dir, update, 'sim_bridge')
        if not self.config.run_dir or not path.exists():
            self.get_logger().warning(f'no saved state for update {update} ({path}): the '
                                      f'resumed run is not an exact continuation')
            return False
        state = load_state(path, 'sim_bridge')
        if state['env']['stream'] != self.env.stream:
            self.env.close()
            self.env = self.vector_env(stream=state['env']['stream'])
        self.env.restore(state['env'])
        self.incarnation, self.counter = state['incarnation'], state['counter']
        self.applied, self.steps = state['applied'], state['steps']
        self.get_logger().info(f'went back to the state of update {update}')
        return True

    def on_peer_back(self, name: str) -> None:
        """Send the states in flight again at once to a policy node that came back."""
        if name == 'policy':
            for seq, waiting in list(self.in_flight.items()):
                self.io.publish('state', waiting.state)
                self.in_flight[seq] = InFlight(waiting.state, time.monotonic())

    def on_shutdown(self, notice: ShutdownNotice) -> None:
        """Stop: the learner ended the experiment."""
        if notice.epoch >= self.epoch:
            self.stop = Stop(f'the learner ended the experiment ({notice.reason})', 0)

    def start_slots(self) -> None:
        """Reset idle slots while the current request has episodes left to start."""
        if self.to_start <= 0:
            return                    # called after every step: the common case is cheap
        idle = [int(i) for i in np.flatnonzero(~self.env.active)]
        chosen = idle[:min(len(idle), self.to_start)]
        if chosen:
            options = (None if self.contexts is None
                       else self.contexts[self.started:self.started + len(chosen)])
            self.env.reset(chosen, options)
            self.started += len(chosen)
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
            if self.peers_seen:
                self.check_timer.timer_period_ns = self.check_period_ns()
        return self.peers_seen

    def check_period_ns(self) -> int:
        """Return the period of the late-action check: a quarter of action_timeout, capped."""
        return int(1e9 * min(TIMEOUT_CHECK_S, max(DEFERRED_CHECK_S, self.action_timeout / 4)))

    @property
    def seq(self) -> int:
        """Return the oldest seq awaiting actions (-1: none)."""
        return min(self.in_flight, default=-1)

    def publish_states(self) -> None:
        """Publish the active slots that are in no state in flight, in up to the free lanes.

        With one lane this is the next lockstep state. With more, the free slots (those just
        stepped and those just started) are split into contiguous groups, one per free lane,
        so the policy can act on one while the bridge steps another.
        """
        env = self.env
        free = env.active.copy()
        for waiting in self.in_flight.values():
            free &= ~waiting.state.active
        lanes = self.lanes - len(self.in_flight)
        if lanes < 1 or not free.any():
            return
        if self.streaming:
            cfg = self.config
            base, at = self.stream_from
            consumed = base + self.steps - at     # the learner's env steps once it has these
            if cfg.env_step_budget and consumed >= cfg.env_step_budget:
                return                # the learner's budget is stepped: nothing more
            self.version[:] = (-1 if consumed < cfg.learning_starts
                               else consumed // cfg.weights_every_steps)
        if not self.peers_ready():
            self.deferred = True      # check_timeout publishes it once the peers are there
            return
        self.deferred = False
        slots = np.flatnonzero(free)
        obs = env.observations.reshape(env.num_envs, -1).astype(np.float64, copy=False)
        groups = [slots] if lanes == 1 else np.array_split(slots, min(lanes, len(slots)))
        for group in groups:
            active = np.zeros(env.num_envs, dtype=bool)
            active[group] = True
            state = StateBatch(
                seq=self.next_seq, active=active, episode=env.episode_index.copy(),
                step=env.episode_steps.copy(), version=np.where(active, self.version, -1),
                neutral_version=self.neutral_version, obs=obs)
            self.counter += 1
            self.in_flight[state.seq] = InFlight(state, time.monotonic())
            self.io.publish('state', state)

    # --- stepping ---------------------------------------------------------------------------

    def on_action(self, action: ActionBatch) -> None:
        """Step the envs with the actions for a state in flight."""
        waiting = self.in_flight.get(action.seq)
        if waiting is None or any(held.seq == action.seq for held in self.held):
            self.io.dropped.drop('action', f'stale or unexpected seq: {action.seq} '
                                           f'(waiting for {sorted(self.in_flight) or "none"})')
            return
        b = self.env.num_envs
        if action.actions.shape != (b, self.act_dim):
            self.io.dropped.drop('action', f'shape {action.actions.shape}, expected '
                                           f'{(b, self.act_dim)}')
            return
        required = waiting.state.version
        active = waiting.state.active
        if np.any(active & (required >= 0) & (action.version != required)):
            self.io.dropped.drop('action', f'seq {action.seq}: actions from policy version '
                                           f'{action.version[active]} but episodes need '
                                           f'{required[active]}')
            return
        if self.paused:
            self.held.append(action)
            return
        self.apply(action)

    def apply(self, action: ActionBatch) -> None:
        """Step the state's slots with their actions; publish reward, then the next state(s)."""
        actions = action.actions.reshape((self.env.num_envs,) + self.action_space.shape)
        if self._discrete:
            actions = np.rint(actions).astype(np.int64)
        try:
            step = self.env.step(env_action(self.action_space, actions),
                                 self.in_flight[action.seq].state.active)
        except ValueError as exc:     # action outside the space: drop, keep the state pending
            self.io.dropped.drop('action', str(exc))
            return
        del self.in_flight[action.seq]
        self.applied += 1
        self.steps += int(np.count_nonzero(step.stepped))
        info = np.full((self.env.num_envs, len(self.info_fields)), np.nan)
        stepped = np.flatnonzero(step.stepped)            # idle slots report nothing
        info[stepped] = info_rows(self.info_fields, [step.infos[i] for i in stepped.tolist()])
        self.io.publish('reward', RewardBatch(
            seq=action.seq, stepped=step.stepped, reward=step.reward,
            terminated=step.terminated, truncated=step.truncated,
            next_obs=step.obs.reshape(self.env.num_envs, -1).astype(np.float64, copy=False),
            info=info))
        if self.clock_readers:          # nobody on use_sim_time: skip it
            self.clock_pub.publish(Clock(clock=self.sim_time()))
        self.start_slots()
        self.publish_states()

    @property
    def _discrete(self) -> bool:
        return not self.action_space.shape

    def sim_time(self) -> Time:
        """Return the simulated time: rounds stepped so far times the env's dt (1 s if none).

        A round is one state per lane (one lockstep state with a single lane).
        """
        nanos = int(self.applied * (self.env.dt or 1.0) * 1e9) // self.lanes
        return Time(sec=nanos // 10**9, nanosec=nanos % 10**9)

    def check_timeout(self) -> None:
        """Publish deferred states; say so in the log, and re-send, when actions are late."""
        if self.deferred:
            self.publish_states()
            return
        if self.paused:
            return
        now = time.monotonic()
        for seq, waiting in list(self.in_flight.items()):
            waited = now - waiting.sent_at
            if waited > self.action_timeout:
                self.get_logger().warning(
                    f'no actions for state seq {seq} after {waited:.1f} s (is a policy node '
                    f'running in this namespace?); re-sending the state')
                self.io.publish('state', waiting.state)
                self.in_flight[seq] = InFlight(waiting.state, time.monotonic())
                self.timeouts += 1

    # --- services ---------------------------------------------------------------------------

    def on_reset(self, request, response):
        """Abandon every episode and the current request; publish nothing until asked."""
        self.abandon()                # idle slots are reset when a request starts them
        response.success, response.message = True, 'all slots idle; waiting for collect'
        return response

    def on_pause(self, request, response):
        """Pause (True) or resume (False) stepping."""
        self.paused = bool(request.data)
        while not self.paused and self.held:
            self.apply(self.held.popleft())
        response.success, response.message = True, 'paused' if self.paused else 'running'
        return response

    def on_step(self, request, response):
        """While paused, apply the oldest actions received for a state in flight (one step)."""
        if not self.paused or not self.held:
            response.success = False
            response.message = 'not paused' if not self.paused else 'no actions received yet'
            return response
        self.apply(self.held.popleft())
        response.success, response.message = True, f'stepped; next seq {self.seq}'
        return response

    def destroy_node(self) -> None:
        """Close the environments, then the node."""
        self.env.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Run the bridge alone (its peers run in other processes of the same namespace)."""
    from mixcvar_ros.nodes.launch import run_node
    return run_node(SimBridgeNode, args, 'sim_bridge', __doc__)


if __name__ == '__main__':
    sys.exit(main())
