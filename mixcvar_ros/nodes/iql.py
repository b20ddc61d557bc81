"""The iql node: learns the risk-neutral pi_neutral off-policy from every transition stored.

Online (default): when the learner's `iql_request` comes (every C policy updates) and the
node has seen on `episodes` every episode the request counts, it brings its index of the run's
MCAP store (run_dir/bag, written by the rollout node) up to date, samples the update's
transitions from it (mixcvar_ros.store.transitions.TransitionIndex: the data stay on disk), runs
one IQL update (core.iql.IQL.train) and publishes the actor on `weights/pi_neutral` with the
requested version. At start it publishes version 0, the untrained actor, so the learner and the
policy begin from the same weights. In the maze pi_neutral is precomputed and the node idles.

Offline (`-p offline:=true -p bag:=<dir>`): trains pi_neutral from any bag of ours for
`offline_updates` IQL updates, writes it as a safetensors checkpoint (`checkpoint`, default
<bag>/../pi_neutral_offline.safetensors) and exits. The learner and the policy take it as a fixed
pre-trained pi_neutral with `-p neutral_source:=checkpoint -p neutral_checkpoint:=<file>`.
"""

from __future__ import annotations

import sys
from pathlib import Path

import gymnasium
import numpy as np
import torch
from rcl_interfaces.msg import IntegerRange, ParameterDescriptor
from rclpy.node import Node

from mixcvar_ros.core.checkpoint import save_checkpoint, to_bytes
from mixcvar_ros.core.iql import TransitionBatch
from mixcvar_ros.core.trainer import make_iql
from mixcvar_ros.nodes.common import RecordIO
from mixcvar_ros.nodes.params import declare_experiment
from mixcvar_ros.nodes.policy import env_spaces
from mixcvar_ros.store.transitions import TransitionIndex
from msg_schemas.records import EpisodeRecord, IQLRequest

SHARED = ('env', 'noise_mode', 'seed', 'gamma', 'algorithm', 'neutral_source',
          'neutral_checkpoint', 'hidden_sizes', 'iql_every', 'iql_lr', 'iql_expectile',
          'iql_beta', 'iql_batch_size', 'iql_transitions', 'run_dir')


class IQLNode(Node):
    """Trains pi_neutral from the store on request (or once, offline) and publishes it."""

    def __init__(self, **kwargs):
        super().__init__('iql', **kwargs)
        self.config = cfg = declare_experiment(self, SHARED)
        self.offline = self.declare_parameter('offline', False, ParameterDescriptor(
            description='train from `bag` once, write `checkpoint` and exit',
            read_only=True)).value
        bag = self.declare_parameter('bag', '', ParameterDescriptor(
            description='bag directory to train from (default: run_dir/bag)',
            read_only=True)).value
        self.offline_updates = self.declare_parameter('offline_updates', 10, ParameterDescriptor(
            description='IQL updates of an offline run', read_only=True,
            integer_range=[IntegerRange(from_value=1, to_value=10**6, step=1)])).value
        checkpoint = self.declare_parameter('checkpoint', '', ParameterDescriptor(
            description='where an offline run writes pi_neutral (default: '
                        '<bag>/../pi_neutral_offline.safetensors)', read_only=True)).value
        self.finished = False
        self.io = RecordIO(self)
        self.active = self.offline or (cfg.algorithm == 'mix' and cfg.neutral_source == 'iql')
        if not self.active:
            self.get_logger().info(f'pi_neutral comes from {cfg.neutral_source!r} for '
                                   f'{cfg.algorithm}: idle')
            return
        if not bag and not cfg.run_dir:
            raise ValueError('iql needs `bag` or `run_dir` (the store is run_dir/bag)')
        self.bag_path = Path(bag) if bag else Path(cfg.run_dir) / 'bag'
        obs_space, self.action_space = env_spaces(cfg.env_id, cfg.env_kwargs())
        # Seeded here, not by whoever built a network before us in this process: the actor's
        # initial weights (pi_neutral version 0) must not depend on how nodes are hosted.
        torch.manual_seed(cfg.seed)
        self.iql = make_iql(cfg, obs_space, self.action_space)
        self.obs_dim = int(np.prod(obs_space.shape) or 1)
        self.act_dim = int(np.prod(self.action_space.shape) or 1)
        self.index: TransitionIndex | None = None
        self.problems_logged = 0
        self.rng = np.random.default_rng(cfg.seed)
        self.version = 0
        if self.offline:
            self.train_offline(Path(checkpoint) if checkpoint else
                               self.bag_path.parent / 'pi_neutral_offline.safetensors')
            return
        self.episodes_seen = 0
        self.requests: list[IQLRequest] = []
        self.io.publisher('weights/pi_neutral')
        self.io.subscribe('episodes', self.on_episode)
        self.io.subscribe('iql_request', self.on_request)
        self.publish_actor()

    # --- sampling from the store ------------------------------------------------------------

    def refresh_index(self) -> int:
        """Bring the store index up to date; return the transitions it holds."""
        if self.index is None:
            # Online the bag is still being written: its open file and unwritten
            # metadata.yaml are expected, not problems (live=True); problems are logged here.
            self.index = TransitionIndex(self.bag_path, obs_dim=self.obs_dim,
                                         act_dim=self.act_dim, live=not self.offline,
                                         warn=False)
        self.index.refresh()
        for problem in self.index.problems[self.problems_logged:]:
            self.get_logger().warning(f'store: {problem}')
        self.problems_logged = len(self.index.problems)
        return len(self.index)

    def sample(self, k: int) -> TransitionBatch:
        """Draw k stored transitions uniformly; actions as the env executed them (clipped)."""
        arrays = self.index.sample(k, self.rng)
        if isinstance(self.action_space, gymnasium.spaces.Box):
            arrays['actions'] = np.clip(arrays['actions'], self.action_space.low,
                                        self.action_space.high)
        return TransitionBatch.from_arrays(arrays, self.iql.discrete)

    def train_once(self) -> bool:
        """Run one IQL update on the store; False if it holds too few transitions."""
        stored = self.refresh_index()
        if stored < self.config.iql_batch_size:
            self.get_logger().warning(f'{self.bag_path}: only {stored} transitions; '
                                      f'IQL update {self.version + 1} skipped')
            return False
        stats = self.iql.train(self.sample)
        self.get_logger().info(
            f'IQL update {self.version + 1}: {stats.steps} steps on {stored} stored '
            f'transitions, q_loss {stats.q_loss:.3f}, v_loss {stats.v_loss:.4f}')
        return True

    # --- online -----------------------------------------------------------------------------

    def publish_actor(self) -> None:
        """Publish the actor as pi_neutral with the current version."""
        self.io.publish('weights/pi_neutral', to_bytes(self.iql.actor, 'pi_neutral',
                                                       self.version))

    def on_episode(self, record: EpisodeRecord) -> None:
        """Count the episode: once the rollout has published it, its steps are in the store."""
        self.episodes_seen += 1
        self.serve()

    def on_request(self, request: IQLRequest) -> None:
        """Queue an IQL update; it runs once all the episodes it counts are in."""
        if request.neutral_version <= self.version:
            return                    # transient-local redelivery of a request already served
        self.requests.append(request)
        self.serve()

    def serve(self) -> None:
        """Run the queued IQL updates whose episodes have all been stored."""
        while self.requests and self.episodes_seen >= self.requests[0].episodes:
            request = self.requests.pop(0)
            self.train_once()
            self.version = request.neutral_version
            self.publish_actor()

    # --- offline ----------------------------------------------------------------------------

    def train_offline(self, checkpoint: Path) -> None:
        """Train offline_updates IQL updates from the bag and write pi_neutral."""
        stored = self.refresh_index()
        self.get_logger().info(f'offline IQL on {self.bag_path}: {stored} transitions, '
                               f'{self.offline_updates} updates')
        for _ in range(self.offline_updates):
            if self.train_once():
                self.version += 1
        save_checkpoint(checkpoint, self.iql.actor, 'pi_neutral', self.version)
        self.get_logger().info(f'wrote {checkpoint} (pi_neutral version {self.version})')
        self.checkpoint_path = checkpoint
        self.finished = True


def main(args: list[str] | None = None) -> int:
    """Run the iql node alone (offline mode ends by itself)."""
    from mixcvar_ros.nodes.launch import run_single
    return run_single(IQLNode, args, 'iql', __doc__)


if __name__ == '__main__':
    sys.exit(main())
