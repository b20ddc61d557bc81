"""The iql node: learns pi_neutral off-policy (IQL, or DQN for neutral_source dqn) from the store.

Online (default): on the learner's `iql_request`, once the run's MCAP store holds every episode
the request counts, it samples the store (store.transitions.TransitionIndex), runs one IQL
update, saves its state for that version and publishes the actor on `weights/pi_neutral`. It
starts from its newest saved version (version 0 in a new run) and goes back to an older one
for a resumed learner. In the maze pi_neutral is precomputed and the node idles.

Offline (`-p offline:=true -p bag:=<dir>`): trains pi_neutral from a bag for `offline_updates`
updates, writes it as a safetensors checkpoint and exits; use it with
`-p neutral_source:=checkpoint -p neutral_checkpoint:=<file>`.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import gymnasium
import numpy as np
import torch
from rclpy.node import Node

from mixcvar_ros.core.runs.checkpoint import save_checkpoint, to_bytes
from mixcvar_ros.core.algorithms.dqn import DQNStats
from mixcvar_ros.core.algorithms.iql import IQLStats, TransitionBatch
from mixcvar_ros.core.runs.runstate import (generator_state, load_state, read_json,
                                            restore_generator, save_state, state_dir)
from mixcvar_ros.core.runs.build import loss_text, make_neutral_learner
from mixcvar_ros.nodes.exits import EXIT_FAILED, Stop
from mixcvar_ros.nodes.params import NodeParam, declare_experiment, declare_node_params
from mixcvar_ros.nodes.peers import PeerWatch, add_status_service, declare_peer_timeout
from mixcvar_ros.nodes.records import RecordIO
from mixcvar_ros.store.reindex import reindex_hint
from mixcvar_ros.store.transitions import TransitionIndex
from msg_schemas.records import CollectRequest, IQLRequest, ShutdownNotice
from sim_bridge.envs import env_spaces

PARAMETERS = (
    NodeParam('offline', False, 'train from `bag` once, write `checkpoint` and exit'),
    NodeParam('bag', '', 'bag directory to train from (default: run_dir/bag)'),
    NodeParam('offline_updates', 10, 'IQL updates of an offline run', low=1, high=10**6),
    NodeParam('checkpoint', '', 'where an offline run writes pi_neutral (default: '
              '<bag>/../pi_neutral_offline.safetensors)'),
    NodeParam('tensorboard', False, 'write each update\'s losses as TensorBoard events to '
              'run_dir/tb/iql'),
)
# Seconds a request may wait for the store to hold its episodes; then IQL trains on what is
# there (an episode cut by a restart can leave the count short forever).
STORE_WAIT_S = 5.0
# Newest saved versions kept besides those a learner checkpoint refers to.
KEEP_VERSIONS = 3

SHARED = ('env', 'noise_mode', 'seed', 'gamma', 'algorithm', 'neutral_source',
          'neutral_checkpoint', 'neutral_temperature', 'dqn_target', 'hidden_sizes', 'activation',
          'iql_every', 'iql_lr', 'iql_expectile', 'iql_beta', 'iql_batch_size',
          'iql_transitions', 'device', 'run_dir')


class IQLNode(Node):
    """Trains pi_neutral from the store on request (or once, offline) and publishes it."""

    def __init__(self, **kwargs):
        super().__init__('iql', **kwargs)
        self.config = cfg = declare_experiment(self, SHARED)
        cfg.torch_device()              # device:=cuda without CUDA: refused (exit 2), idle too
        own = declare_node_params(self, PARAMETERS)
        self.offline, bag = own['offline'], own['bag']
        self.offline_updates, checkpoint = own['offline_updates'], own['checkpoint']
        self.tensorboard = None           # opened at the first update (nothing written before)
        self._tensorboard_wanted = own['tensorboard'] and bool(cfg.run_dir)
        self.finished = False
        self.io = RecordIO(self)
        self.active = self.offline or cfg.learns_neutral
        self.learner_name = 'DQN' if cfg.neutral_source == 'dqn' else 'IQL'
        if not self.active:
            self.get_logger().info(f'pi_neutral comes from {cfg.neutral_source!r} for '
                                   f'{cfg.algorithm}: idle')
            add_status_service(self, lambda: {'idle': f'pi_neutral comes from '
                                              f'{cfg.neutral_source!r} for {cfg.algorithm}'})
            return
        if not bag and not cfg.run_dir:
            raise ValueError('iql needs `bag` or `run_dir` (the store is run_dir/bag)')
        self.bag_path = Path(bag) if bag else Path(cfg.run_dir) / 'bag'
        obs_space, self.action_space = env_spaces(cfg.env_id, cfg.env_kwargs())
        self.spaces = (obs_space, self.action_space)
        # Seeded here, not by whoever built a network before us in this process: the actor's
        # initial weights (pi_neutral version 0) must not depend on how nodes are hosted.
        torch.manual_seed(cfg.seed)
        self.iql = make_neutral_learner(cfg, obs_space, self.action_space)
        self.obs_dim = int(np.prod(obs_space.shape) or 1)
        self.act_dim = int(np.prod(self.action_space.shape) or 1)
        self.index: TransitionIndex | None = None
        self.problems_logged = 0
        self.rng = np.random.default_rng(cfg.seed)
        self.version = 0
        if self.offline:       # the bag is read now (a bad one: cannot start); trained in
            self.refresh_index()        # start(), where a signal can stop it
            self.checkpoint_path = (Path(checkpoint) if checkpoint else
                                    self.bag_path.parent / 'pi_neutral_offline.safetensors')
            return
        self.requests: list[IQLRequest] = []
        self.served = (-1, 0)         # (epoch, neutral_version) of the last request served
        self.epoch = -1               # the newest learner epoch seen in a collect
        self.waiting_since: float | None = None
        self.stop: Stop | None = None
        self.versions_dir = state_dir(cfg.run_dir) / 'iql' if cfg.run_dir else None
        saved = self.saved_versions()
        if saved:
            self.restore(saved[-1])
            self.get_logger().info(f'restarted: pi_neutral version {self.version} from '
                                   f'{self.version_path(self.version)}')
        self.io.publisher('weights/pi_neutral')
        self.io.subscribe('iql_request', self.on_request)
        self.io.subscribe('collect', self.on_collect)
        self.io.subscribe('shutdown', self.on_shutdown)
        self.create_timer(0.25, self.serve)
        self.peers = PeerWatch(self, {'learner': lambda: 'IQL requests',
                                      'rollout': lambda: 'the store\'s episodes'},
                               declare_peer_timeout(self))
        add_status_service(self, lambda: {
            'version': self.version, 'epoch': self.epoch,
            'pending_requests': [r.neutral_version for r in self.requests],
            'stored_transitions': len(self.index) if self.index is not None else None,
            'missing_peers': self.peers.missing})
        self.publish_actor()

    # --- saved versions ---------------------------------------------------------------------

    def version_path(self, version: int) -> Path:
        """Return where the state after IQL update `version` is kept."""
        return self.versions_dir / f'v{version:06d}.safetensors'

    def saved_versions(self) -> list[int]:
        """Return the versions with a saved state, oldest first."""
        if self.versions_dir is None or not self.versions_dir.is_dir():
            return []
        return sorted(int(p.stem[1:]) for p in self.versions_dir.glob('v*.safetensors')
                      if p.stem[1:].isdigit())

    def save_version(self) -> None:
        """Save the whole state after this update; drop versions nobody can go back to."""
        save_state(self.version_path(self.version), 'iql',
                   {'iql': self.iql.state(), 'rng': generator_state(self.rng),
                    'version': self.version, 'served': list(self.served)})
        needed = {int(read_json(manifest, {}).get('neutral_version', -1))
                  for manifest in state_dir(self.config.run_dir).glob('u*/learner.json')}
        for version in self.saved_versions()[:-KEEP_VERSIONS]:
            if version not in needed:
                self.version_path(version).unlink(missing_ok=True)

    def restore(self, version: int) -> bool:
        """Go back to the state after IQL update `version` (0: the untrained start)."""
        if version == 0:
            torch.manual_seed(self.config.seed)
            self.iql = make_neutral_learner(self.config, *self.spaces)
            self.rng = np.random.default_rng(self.config.seed)
        else:
            path = self.version_path(version)
            if not path.exists():
                return False
            state = load_state(path, 'iql')
            self.iql.load_state(state['iql'])
            restore_generator(self.rng, state['rng'])
            self.served = tuple(state['served'])
        self.version = version
        return True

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
        if self.offline and len(self.index.problems) > self.problems_logged:
            hint = reindex_hint(self.bag_path, self.index.problems)
            if hint:
                self.get_logger().warning(hint)
        self.problems_logged = len(self.index.problems)
        return len(self.index)

    def sample(self, k: int) -> TransitionBatch:
        """Draw k stored transitions uniformly; actions as the env executed them (clipped)."""
        arrays = self.index.sample(k, self.rng)
        if isinstance(self.action_space, gymnasium.spaces.Box):
            arrays['actions'] = np.clip(arrays['actions'], self.action_space.low,
                                        self.action_space.high)
        return TransitionBatch.from_arrays(arrays, self.iql.discrete)

    def train_once(self, should_stop=None) -> IQLStats | DQNStats | None:
        """Run one IQL update on the store; None if it holds too few transitions.

        should_stop() is asked after each gradient step (an offline run told to stop); the
        stats' steps say how many were taken.
        """
        stored = self.refresh_index()
        if stored < self.config.iql_batch_size:
            self.get_logger().warning(f'{self.bag_path}: only {stored} transitions; '
                                      f'IQL update {self.version + 1} skipped')
            return None
        stats = self.iql.train(self.sample, should_stop=should_stop)
        if self._tensorboard_wanted and self.tensorboard is None:
            from mixcvar_ros.core.runs.metrics import TensorBoardWriter
            self.tensorboard = TensorBoardWriter(Path(self.config.run_dir) / 'tb' / 'iql')
        if self.tensorboard is not None:
            self.tensorboard.scalars('iql', dataclasses.asdict(stats), self.version + 1)
        self.get_logger().info(
            f'{self.learner_name} update {self.version + 1} on {stored} stored transitions: '
            f'{loss_text(stats)}')
        return stats

    # --- online -----------------------------------------------------------------------------

    def publish_actor(self) -> None:
        """Publish the actor as pi_neutral with the current version."""
        self.io.publish('weights/pi_neutral', to_bytes(self.iql.actor, 'pi_neutral',
                                                       self.version))

    def on_collect(self, request: CollectRequest) -> None:
        """Go back to the pi_neutral version a resumed learner holds, if it is another.

        Only the first request of a learner epoch after the first (a resumed learner) does
        this, and only if no request of that epoch was served here already.
        """
        if request.epoch <= self.epoch:
            return
        self.epoch = request.epoch
        self.requests = [r for r in self.requests if r.epoch >= request.epoch]
        wanted = request.neutral_version
        if (request.request_id != 1 or request.epoch == 0 or self.served[0] >= request.epoch
                or wanted < 0 or wanted == self.version):
            return
        if self.restore(wanted):
            self.get_logger().info(f'the learner (epoch {request.epoch}) holds pi_neutral '
                                   f'version {wanted}: went back to it')
            self.publish_actor()
        else:
            self.get_logger().warning(f'the learner holds pi_neutral version {wanted}, which '
                                      f'has no saved state here (this node has {self.version})')

    def on_request(self, request: IQLRequest) -> None:
        """Queue an IQL update; it runs once the store holds all the episodes it counts."""
        if (request.epoch, request.neutral_version) <= self.served:
            return                    # transient-local redelivery of a request already served
        if request.epoch < self.epoch:
            return                    # from a learner that a resumed one has replaced
        if any(r[:4] == request[:4] for r in self.requests):
            return
        self.requests.append(request)
        self.serve()

    def serve(self) -> None:
        """Run the queued IQL updates whose episodes have all been stored."""
        while self.requests:
            request = self.requests[0]
            self.refresh_index()
            # A resumed run's store holds the stopped run's later steps until the new epoch's
            # collect request is indexed; counting them would train on the wrong transitions.
            if self.index.episodes_ended < request.episodes or self.index.epoch < request.epoch:
                now = time.monotonic()
                self.waiting_since = self.waiting_since or now
                if now - self.waiting_since < STORE_WAIT_S:
                    return
                self.get_logger().warning(
                    f'the store holds {self.index.episodes_ended} complete episodes, the '
                    f'request counts {request.episodes}; training on what is there')
            self.requests.pop(0)
            self.waiting_since = None
            held = request.neutral_version - 1        # what the learner holds now
            if held != self.version and not (held < self.version and self.restore(held)):
                self.get_logger().warning(f'request for version {request.neutral_version} '
                                          f'while holding {self.version}')
            self.train_once()
            self.version = request.neutral_version
            self.served = (request.epoch, request.neutral_version)
            if self.versions_dir is not None:
                try:
                    self.save_version()
                except OSError as exc:
                    self.get_logger().error(f'cannot save IQL\'s state: {exc}; iql stops')
                    self.stop = Stop(f'write error: {exc}', EXIT_FAILED)
                    return
            self.publish_actor()

    def on_shutdown(self, notice: ShutdownNotice) -> None:
        """Stop: the learner ended the experiment."""
        self.stop = Stop(f'the learner ended the experiment ({notice.reason})', 0)

    def destroy_node(self) -> None:
        """Close the TensorBoard events (if any), then the node."""
        if getattr(self, 'tensorboard', None) is not None:
            self.tensorboard.close()
        super().destroy_node()

    # --- offline ----------------------------------------------------------------------------

    def start(self) -> None:
        """Offline: train from the bag now (the process's signal handlers are in place)."""
        if self.offline:
            self.train_offline(self.checkpoint_path)

    def train_offline(self, checkpoint: Path) -> None:
        """Train offline_updates IQL updates from the bag and write pi_neutral.

        SIGINT / SIGTERM stop it after the gradient step under way: the checkpoint then holds
        the updates completed (its version) and the steps of the one it stopped in.
        """
        from mixcvar_ros.nodes.launch import signalled
        stored = self.refresh_index()
        self.get_logger().info(f'offline IQL on {self.bag_path}: {stored} transitions, '
                               f'{self.offline_updates} updates')
        for _ in range(self.offline_updates):
            if signalled():
                break
            stats = self.train_once(should_stop=signalled)
            # A signal after the update's last step leaves it whole: it counts.
            if stats is not None and stats.steps == self.iql.config.steps_per_update:
                self.version += 1
        if signalled():
            self.get_logger().info(f'stopped by signal after {self.version} of '
                                   f'{self.offline_updates} updates')
        save_checkpoint(checkpoint, self.iql.actor, 'pi_neutral', self.version)
        self.get_logger().info(f'wrote {checkpoint} (pi_neutral version {self.version})')
        self.finished = True


def main(args: list[str] | None = None) -> int:
    """Run the iql node alone (offline mode ends by itself)."""
    from mixcvar_ros.nodes.launch import run_node
    return run_node(IQLNode, args, 'iql', __doc__)


if __name__ == '__main__':
    sys.exit(main())
