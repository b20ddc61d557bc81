"""The iql node: learns the risk-neutral pi_neutral off-policy from every episode so far.

It keeps every transition of the `episodes` stream; when the learner's `iql_request` comes
(every C policy updates) and it has seen all the episodes the request counts, it runs one IQL
update (core.iql.IQL.train) and publishes the actor as `weights/pi_neutral` with the requested
version. At start it publishes version 0 (the untrained actor), so the learner and the policy
begin from the same weights. In the maze pi_neutral is precomputed and this node stays idle.
"""

from __future__ import annotations

import sys

import numpy as np
from rclpy.node import Node

from mixcvar_ros.core.buffer import TransitionBuffer
from mixcvar_ros.core.checkpoint import to_bytes
from mixcvar_ros.core.episodes import Episode
from mixcvar_ros.core.trainer import make_iql
from mixcvar_ros.nodes.common import RecordIO
from mixcvar_ros.nodes.params import declare_experiment
from mixcvar_ros.nodes.policy import env_spaces
from msg_schemas.records import EpisodeRecord, IQLRequest

SHARED = ('env', 'noise_mode', 'seed', 'gamma', 'algorithm', 'neutral_source', 'hidden_sizes',
          'iql_every', 'iql_lr', 'iql_expectile', 'iql_beta', 'iql_batch_size',
          'iql_transitions')


def record_to_episode(record: EpisodeRecord) -> Episode:
    """Return the core Episode of an episodes-topic record."""
    return Episode(observations=record.observations, actions=record.actions,
                   rewards=record.rewards, final_observation=record.final_observation,
                   terminated=record.terminated, policy_version=record.version,
                   info=dict(record.info))


class IQLNode(Node):
    """Trains pi_neutral on request and publishes it."""

    def __init__(self, **kwargs):
        super().__init__('iql', **kwargs)
        self.config = cfg = declare_experiment(self, SHARED)
        self.active = cfg.algorithm == 'mix' and cfg.neutral_source == 'iql'
        self.io = RecordIO(self)
        if not self.active:
            self.get_logger().info(f'pi_neutral comes from {cfg.neutral_source!r} for '
                                   f'{cfg.algorithm}: idle')
            return
        obs_space, act_space = env_spaces(cfg.env_id, cfg.env_kwargs())
        self.iql = make_iql(cfg, obs_space, act_space)
        self.buffer = TransitionBuffer(self.iql.discrete, cfg.seed)
        self.episodes_seen = 0
        self.requests: list[IQLRequest] = []
        self.version = 0
        self.io.publisher('weights/pi_neutral')
        self.io.subscribe('episodes', self.on_episode)
        self.io.subscribe('iql_request', self.on_request)
        self.publish_actor()

    def publish_actor(self) -> None:
        """Publish the actor as pi_neutral with the current version."""
        self.io.publish('weights/pi_neutral', to_bytes(self.iql.actor, 'pi_neutral',
                                                       self.version))

    def on_episode(self, record: EpisodeRecord) -> None:
        """Store every transition of an episode (any policy version: IQL is off-policy)."""
        actions = record.actions
        if self.iql.discrete:
            actions = np.rint(actions[:, 0]).astype(np.int64)
        self.buffer.add_episode(record_to_episode(record._replace(actions=actions)))
        self.episodes_seen += 1
        self.serve()

    def on_request(self, request: IQLRequest) -> None:
        """Queue an IQL update; it runs once all the episodes it counts are in."""
        if request.neutral_version <= self.version:
            return                    # transient-local redelivery of a request already served
        self.requests.append(request)
        self.serve()

    def serve(self) -> None:
        """Run the queued IQL updates whose episodes have all arrived."""
        while self.requests and self.episodes_seen >= self.requests[0].episodes:
            request = self.requests.pop(0)
            if len(self.buffer) < self.config.iql_batch_size:
                self.get_logger().warning(f'only {len(self.buffer)} transitions; IQL update '
                                          f'{request.neutral_version} skipped')
            else:
                stats = self.iql.train(self.buffer.sample)
                self.get_logger().info(
                    f'IQL update {request.neutral_version} after policy update '
                    f'{request.update}: {stats.steps} steps on {len(self.buffer)} transitions, '
                    f'q_loss {stats.q_loss:.3f}, v_loss {stats.v_loss:.4f}')
            self.version = request.neutral_version
            self.publish_actor()


def main(args: list[str] | None = None) -> int:
    """Run the iql node alone."""
    from mixcvar_ros.nodes.launch import run_single
    return run_single(IQLNode, args, 'iql', __doc__)


if __name__ == '__main__':
    sys.exit(main())
