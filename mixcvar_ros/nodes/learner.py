"""The learner node: collects N single-version episodes, applies CVaR-PG, publishes weights.

One update of Algorithm 1 over the graph: `collect` (N episodes of version v) -> `episodes` of
version v (older ones are counted as wasted) -> update (pi_adj, w) -> `weights/policy` v + 1 ->
every C updates `iql_request` and wait for `weights/pi_neutral`. It writes metrics.csv (and the
`metrics` topic), checkpoints and plots. Off-policy learners (sac, drl_mkv, drl_lim) read the
step topics and learn from each step as it completes (core.runs.offpolicy).

`nodes` lists the nodes this process hosts (default: all); with `nodes:=[]` each runs as its own
process in the same namespace. A run_dir holding a run is refused unless `resume:=true`
(docs/reliability.md). At the end it publishes `shutdown`, which stops the other processes.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

from rclpy.node import Node
from rclpy.parameter import Parameter

from mixcvar_ros.core.data.assembler import EpisodeAssembler
from mixcvar_ros.core.runs.checkpoint import read_info
from mixcvar_ros.core.data.episodes import Episode
from mixcvar_ros.core.errors import CheckpointError, CoreInputError
from mixcvar_ros.core.experiment import LIVE_PARAMETERS
from mixcvar_ros.core.runs.graph import graph_run
from mixcvar_ros.core.runs.runstate import read_json, state_dir, update_dir, write_json
from mixcvar_ros.nodes.bus import enable_local_delivery
from mixcvar_ros.nodes.cli import HOSTABLE, HOSTED_BY_DEFAULT
from mixcvar_ros.nodes.exits import EXIT_FAILED, Stop
from mixcvar_ros.nodes.params import (NodeParam, declare_experiment, declare_node_params,
                                      validate_parameters)
from mixcvar_ros.nodes.peers import PeerWatch, add_status_service, declare_peer_timeout
from mixcvar_ros.nodes.records import RecordIO
from msg_schemas.records import (INFO_FIELDS, MAX_EPOCH, ActionBatch, CollectRequest,
                                 EpisodeRecord, IQLRequest, MetricsRecord, RewardBatch,
                                 ShutdownNotice, StateBatch, context_rows)
from sim_bridge.envs import env_spaces
from sim_bridge.hooks import ENV_HOOKS

PARAMETERS = (
    NodeParam('nodes', list(HOSTED_BY_DEFAULT), 'nodes hosted in this process (sim_bridge, '
              'policy, rollout, iql, live_view); [] = each runs as its own process'),
    NodeParam('live_view', False, 'also host the Foxglove live view (its port, slots and '
              'publish_hz as for `python -m mixcvar_ros foxglove`): it then reads the steps '
              'in-process, without sending them on DDS'),
    NodeParam('intra_process', True, 'deliver the graph\'s topics (all but shutdown) in-process, '
              'without the DDS hop, between the nodes hosted here (each topic also goes out '
              'on DDS for its readers in other processes)'),
    NodeParam('resume', False, 'continue the run in run_dir from its newest complete '
              'checkpoint (a run_dir holding a run is refused without it)'),
    NodeParam('tensorboard', False, 'also write TensorBoard event files to run_dir/tb: every '
              'metrics column, w(s) histograms for MIX (and iql\'s losses, with iql hosted or '
              'given it too)'),
)


def record_to_episode(record: EpisodeRecord) -> Episode:
    """Return the core Episode of an episodes-topic record."""
    return Episode(observations=record.observations, actions=record.actions,
                   rewards=record.rewards, final_observation=record.final_observation,
                   terminated=record.terminated, policy_version=record.version,
                   info=dict(record.info))


def node_class(name: str) -> type:
    """Return the Node class of a hostable node name."""
    if name == 'sim_bridge':
        from mixcvar_ros.nodes.sim_bridge import SimBridgeNode
        return SimBridgeNode
    if name == 'policy':
        from mixcvar_ros.nodes.policy import PolicyNode
        return PolicyNode
    if name == 'rollout':
        from mixcvar_ros.nodes.rollout import RolloutNode
        return RolloutNode
    if name == 'live_view':
        from mixcvar_ros.nodes.live_view import LiveViewNode
        return LiveViewNode
    from mixcvar_ros.nodes.iql import IQLNode
    return IQLNode


# Seconds between progress lines at least (the last update's is always logged); metrics.csv
# has every update. A short-episode domain updates several times a second, and each line
# costs a formatted log record and a /rosout message on the step loop's thread.
PROGRESS_EVERY_S = 1.0


class LearnerNode(Node):
    """Drives the run: collect requests, CVaR-PG updates, weights, metrics."""

    def __init__(self, **kwargs):
        super().__init__('learner', **kwargs)
        self.config = declare_experiment(self, live=True)
        own = declare_node_params(self, PARAMETERS)
        self.hosted = list(own['nodes'])
        self.hosted_nodes: list[Node] = []        # made by host_nodes()
        if own['live_view'] and 'live_view' not in self.hosted:
            self.hosted.append('live_view')
        unknown = sorted(set(self.hosted) - set(HOSTABLE))
        if unknown:
            raise ValueError(f'nodes: unknown {unknown}; choose from {list(HOSTABLE)}')
        self.intra_process, resume = own['intra_process'], own['resume']
        topics, shared = (local_topics(self.hosted, self.config.off_policy)
                          if self.intra_process else ((), ()))
        obs_space, act_space = env_spaces(self.config.env_id, self.config.env_kwargs())
        self.run = graph_run(self.config, obs_space, act_space, log=self.get_logger().info,
                             resume=resume, tensorboard=own['tensorboard'], hooks=ENV_HOOKS)
        # Pairs the step topics by seq (a run that learns from them): each complete step is a
        # vector step's transitions, each completed trace an episode for the metrics rows.
        self.assembler = EpisodeAssembler(INFO_FIELDS)
        if topics:      # before any RecordIO of this process exists, this node's included
            enable_local_delivery(self.context, topics, shared)
        self._pending: dict[str, object] = {}
        self._progress_logged = -PROGRESS_EVERY_S     # monotonic time of the last line
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.batch = []
        self.received = 0             # this run's episodes seen on the topic (the store's)
        self.request_id = 0
        self.awaiting_neutral: int | None = None
        self.stale = 0                # episodes of an earlier epoch (a run resumed since)
        self.stop: Stop | None = None
        saved = self.run.resume_state
        epoch_file = state_dir(self.run_dir) / 'epoch.json'
        if saved is None:
            self.epoch = 0
        else:
            self.epoch = max(int(read_json(epoch_file, {}).get('epoch', 0)),
                             int(saved.get('epoch', 0))) + 1
            self.received = int(saved.get('received', 0))
            if self.epoch > MAX_EPOCH:
                raise CheckpointError(f'{self.run_dir}: resumed more than {MAX_EPOCH} times')
        write_json(epoch_file, {'epoch': self.epoch})
        self.run.state_extra = {'epoch': self.epoch}
        self.run.epoch = self.epoch
        self.io = RecordIO(self)
        for name in ('weights/policy', 'collect', 'iql_request', 'shutdown', 'metrics'):
            self.io.publisher(name)
        self.source = f'{self.config.experiment}/{self.config.algorithm}/seed{self.config.seed}'
        handlers = {'episodes': self.on_episode, 'weights/pi_neutral': self.on_neutral}
        for topic in self.run.INPUTS:
            self.io.subscribe(topic, handlers.get(topic) or (
                lambda record, kind=topic: self.on_step(kind, record)))
        peers = self.run.peer_waits()
        if self.run.learns_neutral:
            peers['iql'] = lambda: (f'pi_neutral version {self.awaiting_neutral}'
                                    if self.awaiting_neutral is not None else 'nothing now')
        self.peers = PeerWatch(self, peers, declare_peer_timeout(self), self.on_peer_back)
        add_status_service(self, lambda: {
            'update': self.run.updates, 'max_updates': self.config.max_updates,
            'episodes': self.run.episodes, 'env_steps': self.run.env_steps,
            'epoch': self.epoch, 'batch': f'{len(self.batch)}/{self.config.batch_size}',
            'awaiting_pi_neutral': self.awaiting_neutral, 'missing_peers': self.peers.missing,
            'run_dir': str(self.run_dir)})
        cfg = self.config
        self.get_logger().info(f'{cfg.experiment}: {cfg.algorithm} on {cfg.env_id}, '
                               f'B={cfg.slots}, alpha={cfg.alpha}, {self.run.budget_text()} -> '
                               f'{self.run.run_dir}')

    @property
    def run_dir(self):
        """Return the run directory."""
        return self.run.run_dir

    @property
    def finished(self) -> bool:
        """Return True once the budget of updates is spent."""
        return self.run.done

    def start(self) -> None:
        """Publish the initial weights and the first collect request (or wait for pi_neutral)."""
        import threading

        from mixcvar_ros.core.runs.plots import preload
        threading.Thread(target=preload, name='preload-plots', daemon=True).start()
        self.io.publish('weights/policy', self.run.policy_blob())
        if self.run.resumed_from is not None:
            self.get_logger().info(self.run.resume_text(self.epoch))
            self.request()
        elif self.run.learns_neutral:
            self.awaiting_neutral = 0
        else:
            self.request()

    def request(self, episodes: int | None = None) -> None:
        """Ask for N episodes (or the rest of a batch) of the current policy version.

        At a checkpoint boundary the learner first saves its state and flags the request,
        so that the bridge saves its own before serving it. An off-policy run asks once, for
        episodes on until its env-step budget.
        """
        checkpoint = episodes is None and self.run.request_checkpoint
        if checkpoint:
            self.save_state()
        self.request_id += 1
        fields = self.run.collect_request(episodes, self.batch)
        contexts = fields.pop('contexts')
        self.io.publish('collect', CollectRequest(
            request_id=self.request_id, epoch=self.epoch, checkpoint=int(checkpoint),
            contexts=context_rows(contexts) if contexts is not None else None, **fields))

    def save_state(self) -> None:
        """Save the learner's state for a checkpoint at the current update, then its manifest."""
        try:
            self.run.save_run_state({'received': self.received, 'epoch': self.epoch})
            write_json(update_dir(self.run_dir, self.run.updates) / 'learner.json', {
                'update': self.run.updates, 'epoch': self.epoch,
                'neutral_version': self.run.neutral_version, 'received': self.received})
        except OSError as exc:
            self.fail(exc)

    def fail(self, exc: OSError) -> None:
        """Stop the run after a write error in the run directory (a full disk, say)."""
        self.get_logger().error(f'cannot write in {self.run_dir}: {exc}; stopping the run')
        self.stop = Stop(f'write error: {exc}', EXIT_FAILED)

    def on_peer_back(self, name: str) -> None:
        """Ask again for the rest of the batch: a restarted rollout missed its running episodes.

        (A restarted bridge serves the latest request again by itself.)
        """
        if name == 'rollout' and not self.finished and self.awaiting_neutral is None:
            rest = self.config.batch_size - len(self.batch)
            self.get_logger().info(f'{name} is back: asking again for the {rest} episodes of '
                                   f'version {self.run.updates} still missing')
            self.request(episodes=rest)

    def host_nodes(self) -> list[Node]:
        """Create the nodes this process hosts (parameter `nodes`), on the learner's run_dir."""
        self.hosted_nodes = host(self.hosted, self.run_dir, context=self.context)
        return self.hosted_nodes

    def wind_down(self, spin_until: Callable[[Callable[[], bool]], None]) -> None:
        """Spin on (2 s at most) until a hosted rollout has stored the last metrics row."""
        rollout = next((n for n in self.hosted_nodes if isinstance(n, node_class('rollout'))),
                       None)
        if rollout is not None and rollout.record and self.finished and rollout.stop is None:
            deadline = time.monotonic() + 2.0
            spin_until(lambda: rollout.metrics_update >= self.run.updates
                       or time.monotonic() > deadline)

    def announce_end(self, reason: str) -> None:
        """Publish the shutdown notice and give it a moment to reach the other processes."""
        self.io.publish('shutdown', ShutdownNotice(reason, self.run.updates, self.epoch))
        self.io.wait_for_acks('shutdown', 2.0)

    def conclude(self, ended: Stop | None, signalled: bool) -> int:
        """Announce the end, write the final checkpoint and plots, print the run directory.

        Returns the exit code: the Stop's (0 without one), EXIT_FAILED if those writes fail.
        """
        reason = (ended.reason if ended is not None else
                  'stopped by signal' if signalled else 'budget reached')
        code = ended.code if ended is not None else 0
        log = self.get_logger()
        if signalled:       # at once: the resume state is the last checkpoint's, on disk
            log.info(f'{reason} after {self.run.updates} updates; writing the final weights, '
                     f'then the plots (a second signal skips them)')
        self.announce_end(reason)
        try:
            run_dir = self.run.finish()
        except OSError as exc:
            log.error(f'could not write the final checkpoint and plots: {exc}')
            run_dir, code = self.run_dir, code or EXIT_FAILED
        if not signalled:
            log.info(f'{reason} after {self.run.updates} updates')
        sys.stdout.write(f'run directory: {Path(run_dir).resolve()}\n')
        return code

    def _on_set_parameters(self, parameters):
        result = validate_parameters(parameters)
        live = sorted(p.name for p in parameters if p.name in LIVE_PARAMETERS)
        refusal = self.run.live_refusal(live) if result.successful else None
        if refusal is not None:
            result.successful = False
            result.reason = refusal
        if result.successful:
            for param in parameters:
                if param.name in LIVE_PARAMETERS:
                    self._pending[param.name] = param.value
        return result

    def on_neutral(self, blob: bytes) -> None:
        """Install IQL's pi_neutral; collect again once the awaited version is in.

        Only an awaited version is taken: an iql node that restarts announces the version it
        holds, which is the learner's or older.
        """
        if not self.run.learns_neutral:
            self.io.dropped.drop('weights/pi_neutral', 'pi_neutral is not trained by IQL here')
            return
        if self.awaiting_neutral is None:
            return
        try:
            if read_info(blob)[0].version < self.awaiting_neutral:
                return
            version = self.run.load_neutral(blob)
        except CheckpointError as exc:
            self.io.dropped.drop('weights/pi_neutral', str(exc))
            return
        if self.awaiting_neutral is not None and version >= self.awaiting_neutral:
            self.awaiting_neutral = None
            self.run.iql_updates = version
            if not self.finished:
                self.request()

    def on_step(self, kind: str, record: StateBatch | ActionBatch | RewardBatch) -> None:
        """Pair the step topics; give the run each vector step's transitions as it completes.

        Episodes that end at a step are counted before its transitions, so a metrics row
        written at that step reports them.
        """
        if self.finished:
            return
        episodes = self.assembler.add(kind, record)
        if episodes:
            self.run.add_episodes([done.data for done in episodes])
        if self.assembler.completed is None:
            return
        state, action, reward = self.assembler.completed
        stepped = reward.stepped
        if not stepped.any():
            return
        if action.k is None and self.run.tracks_k:
            self.io.dropped.drop('action', f'seq {action.seq}: no k column, which '
                                           f'{self.config.algorithm} needs')
            return
        try:
            changed = self.run.add_steps(
                state.obs[stepped], action.actions[stepped], reward.reward[stepped],
                reward.next_obs[stepped], reward.terminated[stepped],
                None if action.k is None else action.k[stepped], action.version[stepped])
        except CoreInputError as exc:     # e.g. an action outside the space, from elsewhere
            self.io.dropped.drop('action', f'seq {action.seq}: {exc}')
            return
        except OSError as exc:
            self.fail(exc)
            return
        for row in self.run.take_rows():
            self.publish_row(row)
        if changed and not self.finished and self.run.env_steps >= self.config.learning_starts:
            self.io.publish('weights/policy', self.run.policy_blob())

    def publish_row(self, row: dict) -> None:
        """Publish a metrics row on `metrics` (the store keeps it); log progress now and then."""
        self.io.publish('metrics', MetricsRecord(self.source, {
            k: v for k, v in row.items() if isinstance(v, (int, float)) and not isinstance(
                v, bool) and not (isinstance(v, float) and math.isinf(v))}))
        now = time.monotonic()
        if self.finished or now - self._progress_logged >= PROGRESS_EVERY_S:
            self.get_logger().info(self.run.progress_line())
            self._progress_logged = now

    def on_episode(self, record: EpisodeRecord) -> None:
        """Keep episodes of the current version; update once N are in."""
        if record.epoch != self.epoch:
            self.stale += 1             # made before this run resumed: not this run's
            return
        self.received += 1
        current = record.version == self.run.updates and (
            not self.run.learns_neutral or record.neutral_version == self.run.neutral_version)
        if not current or self.finished or len(self.batch) >= self.config.batch_size:
            self.run.wasted += 1
            return
        self.batch.append(record_to_episode(record))
        if len(self.batch) == self.config.batch_size:
            self.update()

    def update(self) -> None:
        """Apply live parameter changes, one CVaR-PG update, and publish the new weights."""
        for name, value in self._pending.items():
            self.run.apply_live(name, list(value) if isinstance(value, (list, tuple)) else value)
            self.get_logger().info(f'parameter {name} := {value} applies from update '
                                   f'{self.run.updates + 1}')
        self._pending.clear()
        batch, self.batch = self.batch, []
        try:
            self.run.update(batch)
        except OSError as exc:
            self.fail(exc)
            return
        for row in self.run.take_rows():
            self.publish_row(row)
        self.io.publish('weights/policy', self.run.policy_blob())
        if self.finished:
            return
        if self.run.iql_due:
            self.awaiting_neutral = self.run.neutral_version + 1
            self.io.publish('iql_request', IQLRequest(
                update=self.run.updates, episodes=self.received,
                neutral_version=self.awaiting_neutral, epoch=self.epoch))
        else:
            self.request()


# Who publishes and who reads each topic that can be delivered in-process (all but shutdown,
# sent once at the end, which every process must get).
LOCAL_PUBLISHER = {'state': 'sim_bridge', 'action': 'policy', 'reward': 'sim_bridge',
                   'episodes': 'rollout', 'collect': 'learner', 'weights/policy': 'learner',
                   'iql_request': 'learner', 'metrics': 'learner', 'weights/pi_neutral': 'iql'}
LOCAL_READERS = {'state': {'policy', 'rollout', 'live_view'},
                 'action': {'sim_bridge', 'rollout', 'live_view'},
                 'reward': {'rollout', 'live_view'}, 'episodes': {'learner', 'live_view'},
                 'collect': {'sim_bridge', 'rollout', 'iql'},
                 'weights/policy': {'policy', 'live_view'}, 'iql_request': {'iql', 'rollout'},
                 'metrics': {'rollout', 'live_view'}, 'weights/pi_neutral': {'policy', 'learner'}}
# An off-policy learner reads the step topics itself; DRL-lim's policy reads the rewards (k).
OFF_POLICY_READERS = {'state': {'learner'}, 'action': {'learner'}, 'reward': {'learner', 'policy'}}
# Readers that never make a topic shared: a live view elsewhere gets the steps published
# while it is matched, which is all it shows.
VIEWERS = {'live_view'}


def local_topics(hosted: list[str], off_policy: bool = False
                 ) -> tuple[tuple[str, ...], tuple[str, ...]]:
    """Return (topics delivered in-process, those of them shared with other processes).

    A topic is delivered in-process when its publisher and at least one of its readers are
    in this process (the learner and the hosted nodes); it is shared when some reader is
    not: then every publication also goes out on DDS, for that reader.
    """
    here = set(hosted) | {'learner'}
    readers = {t: LOCAL_READERS[t] | (OFF_POLICY_READERS.get(t, set()) if off_policy else set())
               for t in LOCAL_READERS}
    topics = tuple(t for t, publisher in LOCAL_PUBLISHER.items()
                   if publisher in here and readers[t] & here)
    return topics, tuple(t for t in topics if readers[t] - here - VIEWERS)


def host(names: list[str], run_dir: str, **kwargs) -> list[Node]:
    """Create the hosted nodes, all writing to the learner's run directory."""
    overrides = [Parameter('run_dir', value=str(run_dir))]
    return [node_class(name)(parameter_overrides=overrides, **kwargs) for name in names]


def main(args: list[str] | None = None) -> int:
    """Run the learner (and the nodes it hosts) until max_updates or SIGINT / SIGTERM."""
    from mixcvar_ros.nodes.launch import run_node
    return run_node(LearnerNode, args, 'learner', __doc__)


if __name__ == '__main__':
    sys.exit(main())
