"""The policy node: one forward pass of the mixture policy per `state`, for its active slots.

It holds the current pi_adj/w weights (`weights/policy`, from the learner) and pi_neutral
(`weights/pi_neutral`, from iql), swaps new ones in between steps, and tags every action with
the version that produced it. A state whose episodes need a version it does not hold yet waits
until those weights arrive (a bridge with several lanes can have more than one waiting; they
are served in the order they came). With `-p checkpoint:=<policy.safetensors>` it runs alone
as a deployable controller.

Its random draws for a state come from a generator seeded with (seed, the state's seq without
its epoch): actions are a function of the seed, the weights and the state, so a restarted or
resumed policy node acts exactly as the one it replaces.
"""

from __future__ import annotations

import math
import sys
from collections import deque

import numpy as np
import torch
from rclpy.node import Node

from mixcvar_ros.core.runs.checkpoint import blob_info, load_checkpoint, load_into
from mixcvar_ros.core.errors import CheckpointError
from mixcvar_ros.core.models.export import OnnxPolicy
from mixcvar_ros.core.models.actor import OffPolicyActor
from mixcvar_ros.core.runs.build import build_policy, install_fixed_neutral
from mixcvar_ros.nodes.exits import Stop
from mixcvar_ros.nodes.params import NodeParam, declare_experiment, declare_node_params
from mixcvar_ros.nodes.peers import PeerWatch, add_status_service, declare_peer_timeout
from mixcvar_ros.nodes.records import RecordIO
from msg_schemas.records import ActionBatch, RewardBatch, ShutdownNotice, StateBatch, seq_stream
from sim_bridge.envs import env_spaces
from sim_bridge.hooks import ENV_HOOKS


def draw_seed(seed: int, stream: int) -> int:
    """Return the generator seed of one state: a 64-bit mix of (seed, stream) (splitmix64)."""
    z = (seed * 0x9E3779B97F4A7C15 + stream + 1) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    return (z ^ (z >> 31)) & 0x7FFFFFFFFFFFFFFF


SHARED = ('env', 'noise_mode', 'seed', 'algorithm', 'hidden_sizes', 'activation',
          'init_log_std',
          'neutral_source', 'neutral_temperature', 'neutral_checkpoint', 'gamma',
          # what the off-policy learners' acting modules are built from (core.runs.offpolicy)
          'alpha', 'weights_every_steps', 'sac_lr', 'drl_mkv_lr', 'drl_lim_lr', 'drl_actor_lr',
          'n_quantiles', 'replay_batch_size', 'target_tau', 'target_every', 'eps_start',
          'eps_end', 'eps_steps', 'k0_mode', 'actor_gradient')
PARAMETERS = (
    NodeParam('checkpoint', '', 'policy.safetensors, or an exported policy.onnx (run by '
              'onnxruntime), to deploy without a learner (empty: learn)'),
    NodeParam('deterministic', False, 'act by the policy\'s mode (the mixture\'s most probable '
              'action, or its heavier Gaussian\'s mean) instead of sampling'),
)


def load_learner_weights(policy: torch.nn.Module, blob: bytes, mix: bool):
    """Load a `weights/policy` blob: pi_adj and w for MIX (pi_neutral is not in it), else all."""
    if mix:
        return load_into(policy, blob, 'pi_adj_w', skip=('neutral.', 'neutral_probs'))
    return load_into(policy, blob, 'policy')


class PolicyNode(Node):
    """Serves actions for `state` with the current mixture weights."""

    def __init__(self, **kwargs):
        super().__init__('policy', **kwargs)
        self.config = declare_experiment(self, SHARED)
        own = declare_node_params(self, PARAMETERS)
        self.checkpoint, self.deterministic = own['checkpoint'], own['deterministic']
        cfg = self.config
        torch.manual_seed(cfg.seed)
        obs_space, self.action_space = env_spaces(cfg.env_id, cfg.env_kwargs())
        self.act_width = int(np.prod(self.action_space.shape) or 1)   # action columns
        self.mix = cfg.algorithm == 'mix'
        self.version = -1             # -1: no weights from the learner yet
        self.weights_epoch = -1       # the learner epoch of the weights held
        self.neutral_version = -1
        self.deployed = bool(self.checkpoint)
        self.onnx: OnnxPolicy | None = None
        self.actor: OffPolicyActor | None = None
        self.policy = None
        if cfg.off_policy:
            self.actor = OffPolicyActor(cfg, obs_space, self.action_space)
            if self.checkpoint.endswith('.onnx'):
                raise CheckpointError(f'{self.checkpoint}: this node runs an ONNX export of '
                                      f'the episodic policies only; deploy {cfg.algorithm}\'s '
                                      f'policy.safetensors here, or run the .onnx with '
                                      f'`python -m mixcvar_ros controller` (docs/deploy.md)')
            if self.deployed:
                self.version = self.actor.load_file(self.checkpoint).version
                self.get_logger().info(f'deploying {self.checkpoint} ({cfg.algorithm}, '
                                       f'version {self.version})')
        else:
            self.policy, _ = build_policy(cfg, obs_space, self.action_space)
            install_fixed_neutral(self.policy, cfg, ENV_HOOKS)
        if self.policy is not None and self.checkpoint.endswith('.onnx'):
            self.onnx = OnnxPolicy(self.checkpoint)
            expected = self.policy.architecture()
            if self.onnx.architecture != expected:
                raise CheckpointError(f'{self.checkpoint}: a policy of '
                                      f'{self.onnx.architecture}, this experiment needs '
                                      f'{expected}')
            self.version = self.onnx.version
            self.get_logger().info(f'deploying {self.checkpoint} with onnxruntime (version '
                                   f'{self.version})')
        elif self.policy is not None and self.deployed:
            info = load_checkpoint(self.checkpoint, self.policy, 'policy')
            self.version = info.version
            self.get_logger().info(f'deploying {self.checkpoint} (version {info.version})')
        # DRL-lim's tracking variable per slot: k, the seq it last acted on, and whether the
        # reward of that step (which moves k) is still to come.
        self.tracks_k = self.actor is not None and self.actor.tracks_k
        self.k = self.k_seq = self.k_wait = None
        self.generator = torch.Generator()      # reseeded per state (see the module doc)
        self.pending: deque[StateBatch] = deque()   # states waiting for their weights
        self.actions_sent = 0
        self.versions_acted: set[int] = set()   # policy versions that produced actions
        self.io = RecordIO(self)
        self.io.publisher('action')
        self.io.subscribe('state', self.on_state)
        self.io.subscribe('shutdown', self.on_shutdown)
        if self.tracks_k:
            self.io.subscribe('reward', self.on_reward)
        self.stop: Stop | None = None
        peers = {'sim_bridge': lambda: 'states'}
        if not self.deployed:
            self.io.subscribe('weights/policy', self.on_policy_weights)
            self.io.subscribe('weights/pi_neutral', self.on_neutral_weights)
            peers['learner'] = lambda: f'weights (holds version {self.version})'
        self.peers = PeerWatch(self, peers, declare_peer_timeout(self))
        add_status_service(self, lambda: {
            'version': self.version, 'neutral_version': self.neutral_version,
            'actions_sent': self.actions_sent, 'waiting_states': len(self.pending),
            'deployed': self.deployed, 'missing_peers': self.peers.missing})

    def on_policy_weights(self, blob: bytes) -> None:
        """Swap in the learner's weights (checked before anything changes).

        Weights older than those held, by (learner epoch, version), are dropped: a late copy
        cannot undo an update, while a resumed learner (a later epoch) restarts its versions.
        """
        try:
            held = (self.weights_epoch, self.version)
            offered = blob_info(blob)
            if (offered.epoch, offered.version) < held:
                self.io.dropped.drop('weights/policy', f'version {offered.version} of learner '
                                     f'epoch {offered.epoch} is older than the held version '
                                     f'{held[1]} of epoch {held[0]}')
                return
            info = (self.actor.load(blob) if self.actor is not None
                    else load_learner_weights(self.policy, blob, self.mix))
        except CheckpointError as exc:
            self.io.dropped.drop('weights/policy', str(exc))
            return
        self.version, self.weights_epoch = info.version, info.epoch
        self.serve_pending()

    def on_neutral_weights(self, blob: bytes) -> None:
        """Swap in IQL's pi_neutral."""
        if not self.mix or not isinstance(getattr(self.policy, 'neutral', None),
                                          torch.nn.Module):
            self.io.dropped.drop('weights/pi_neutral', 'this policy has no network pi_neutral')
            return
        try:
            info = load_into(self.policy.neutral, blob, 'pi_neutral')
        except CheckpointError as exc:
            self.io.dropped.drop('weights/pi_neutral', str(exc))
            return
        self.neutral_version = info.version
        self.serve_pending()

    def ready_for(self, state: StateBatch) -> bool:
        """Return True if the weights held are the ones the state's episodes require."""
        if self.tracks_k and self.k is not None and np.any(
                self.k_wait[state.active] & (self.k_seq[state.active] != state.seq)):
            return False              # the reward that moves k has not come yet
        if self.deployed:
            return True
        needed = state.version[state.active]
        if needed.size and needed.max() >= 0 and np.any(needed != self.version):
            return False
        return state.neutral_version < 0 or state.neutral_version == self.neutral_version

    def on_state(self, state: StateBatch) -> None:
        """Act on a state now, or hold it until the weights it requires arrive."""
        if state.obs.shape[1:] != (math.prod(self.policy_obs_shape()),):
            self.io.dropped.drop('state', f'obs width {state.obs.shape[1]} does not fit the '
                                          f'policy ({self.policy_obs_shape()})')
            return
        if not self.pending and self.ready_for(state):
            self.act(state)
            return
        if any(waiting.seq == state.seq for waiting in self.pending):
            return                    # a re-sent state keeps its place
        # A newer state for the same slots means the bridge gave the old one up.
        self.pending = deque(waiting for waiting in self.pending
                             if not np.any(waiting.active & state.active))
        self.pending.append(state)
        self.serve_pending()

    def serve_pending(self) -> None:
        """Act, in the order they came, on the held states whose weights are in."""
        if not self.pending:
            return
        waiting = self.pending
        self.pending = deque()
        for state in waiting:
            if self.ready_for(state):
                self.act(state)
            else:
                self.pending.append(state)

    def policy_obs_shape(self) -> tuple[int, ...]:
        """Return the observation shape the policy takes (1 for tabular state indices)."""
        if self.actor is not None:
            return (self.actor.obs_dim,)
        return (1,) if self.policy.tabular else (self.policy.arch['obs_dim'],)

    def act(self, state: StateBatch) -> None:
        """Sample actions for the state's active slots in one forward pass and publish them.

        Idle slots get 0 and no sample: a state of one lane, or near the end of a batch,
        has most of its slots idle.
        """
        if self.actor is not None:
            self.act_off_policy(state)
            return
        active = state.active
        rows = np.flatnonzero(active)
        obs = state.obs[rows]
        obs = obs[:, 0] if self.policy.tabular else obs.astype(np.float32)
        actions = np.zeros((len(active), self.act_width))
        if len(rows) and self.onnx is not None:
            rng = np.random.default_rng(draw_seed(self.config.seed, seq_stream(state.seq)))
            actions[rows] = self.onnx.act(obs, self.deterministic, rng).reshape(len(rows), -1)
        elif len(rows):
            self.generator.manual_seed(draw_seed(self.config.seed, seq_stream(state.seq)))
            with torch.inference_mode():
                sampled = self.policy.act(self.policy.obs_tensor(obs), self.deterministic,
                                          self.generator)
            actions[rows] = sampled.numpy().reshape(len(rows), -1)
        version = np.where(active, self.version, -1).astype(np.int64)
        self.io.publish('action', ActionBatch(seq=state.seq, version=version,
                                              neutral_version=self.neutral_version,
                                              actions=actions))
        self.actions_sent += 1
        self.versions_acted.add(self.version)

    def act_off_policy(self, state: StateBatch) -> None:
        """Act by the off-policy learner's rule; uniform actions before learning_starts.

        A state that requires no version (-1) comes before learning_starts: its actions are
        uniform and carry version -1, as no weights chose them.
        """
        active = state.active
        rows = np.flatnonzero(active)
        actions = np.zeros((len(active), self.act_width))
        uniform = not self.deployed and bool(rows.size) and int(state.version[rows].max()) < 0
        k = self.tracking_k(state, rows) if self.tracks_k else None
        if len(rows):
            self.generator.manual_seed(draw_seed(self.config.seed, seq_stream(state.seq)))
            actions[rows] = self.actor.act(state.obs[rows].astype(np.float32),
                                           None if k is None else k[rows],
                                           -1 if uniform else self.version,
                                           self.deterministic, self.generator)
        version = np.where(active, -1 if uniform else self.version, -1).astype(np.int64)
        self.io.publish('action', ActionBatch(
            seq=state.seq, version=version, neutral_version=-1, actions=actions,
            k=None if k is None else np.where(active, k, 0.0)))
        self.actions_sent += 1
        self.versions_acted.add(self.version)

    def tracking_k(self, state: StateBatch, rows: np.ndarray) -> np.ndarray:
        """Return k per slot for a state: k0 at an episode's first step, else as it moved."""
        if self.k is None or len(self.k) != len(state.active):
            b = len(state.active)
            self.k, self.k_wait = np.zeros(b), np.zeros(b, dtype=bool)
            self.k_seq = np.full(b, -1, dtype=np.int64)
        fresh = rows[self.k_seq[rows] != state.seq]      # not a state sent again
        start = fresh[state.step[fresh] == 0]
        if start.size:
            self.k[start] = self.actor.initial_k(state.obs[start].astype(np.float32))
        self.k_seq[fresh] = state.seq
        self.k_wait[fresh] = True
        return self.k.copy()

    def on_reward(self, reward: RewardBatch) -> None:
        """Move DRL-lim's k by the step's reward, k' = (k - r) / gamma; serve held states."""
        if self.k is None or len(self.k) != len(reward.stepped):
            return
        slots = reward.stepped & self.k_wait & (self.k_seq == reward.seq)
        self.k[slots] = self.actor.agent.next_k(self.k[slots], reward.reward[slots],
                                                self.config.gamma)
        self.k_wait[slots] = False
        self.serve_pending()

    def on_shutdown(self, notice: ShutdownNotice) -> None:
        """Stop: the learner ended the experiment (a deployed policy keeps serving)."""
        if not self.deployed:
            self.stop = Stop(f'the learner ended the experiment ({notice.reason})', 0)


def main(args: list[str] | None = None) -> int:
    """Run the policy node alone."""
    from mixcvar_ros.nodes.launch import run_node
    return run_node(PolicyNode, args, 'policy', __doc__)


if __name__ == '__main__':
    sys.exit(main())
