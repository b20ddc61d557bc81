"""The rollout node: records the step streams to the MCAP store and assembles episodes.

It appends `state`, `action`, `reward` (and `collect`, `metrics`) to run_dir/bag exactly as
received, pairs the steps by seq into per-slot episodes and publishes each completed one on
`episodes`. An existing bag is continued in new files, the one a crash left incomplete
repaired first; episodes not seen from their first step are dropped and counted.
`record:=false` writes nothing (refused when IQL needs the store); a write error stops the
node with one line (docs/reliability.md).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile

from mixcvar_ros.core.data.assembler import EpisodeAssembler
from mixcvar_ros.nodes.exits import EXIT_FAILED, Stop
from mixcvar_ros.nodes.params import NodeParam, declare_experiment, declare_node_params
from mixcvar_ros.nodes.peers import PeerWatch, add_status_service, declare_peer_timeout
from mixcvar_ros.nodes.records import RecordIO
from mixcvar_ros.store.errors import StoreError
from mixcvar_ros.store.writer import BagWriter
from msg_schemas.records import INFO_FIELDS, EpisodeRecord, ShutdownNotice, seq_epoch
from msg_schemas.qos import offered_qos_yaml, qos_for, type_name

RECORDED = ('state', 'action', 'reward', 'collect', 'metrics')


def recorder_qos(name: str) -> QoSProfile:
    """Return the rollout's reader QoS of a recorded topic: the topic's, but keep-all.

    A keep-last reader drops the oldest samples it holds when its callbacks fall behind, even
    on a reliable topic (a replay at full speed from another process lost 7% of its steps and
    so a third of its episodes); a reliable keep-all reader acknowledges only what it holds,
    so the writer waits for it instead (DDS flow control).
    """
    profile = qos_for(name)
    return QoSProfile(history=HistoryPolicy.KEEP_ALL, reliability=profile.reliability,
                      durability=profile.durability)


COMPRESSIONS = ('zstd', 'lz4', 'none')
METRICS_WAIT_S = 2.0      # how long a shutdown notice waits for the learner's last metrics row
SHARED = ('run_dir', 'algorithm', 'neutral_source', 'neutral_checkpoint')
PARAMETERS = (
    NodeParam('store_compression', 'zstd', 'MCAP chunk compression: zstd | lz4 | none'),
    NodeParam('store_split_mb', 256, 'start a new .mcap file after this many MiB', low=1,
              high=1 << 20),
    NodeParam('store_split_episodes', 0, 'also start a new .mcap file after this many '
              'episodes; 0 = by size only', low=0, high=1 << 30),
    NodeParam('store_max_mb', 0, 'cap the store at this many MiB, dropping the oldest files; '
              '0 = none', low=0, high=1 << 30),
    NodeParam('record', True, 'write the step streams to run_dir/bag (false: assemble episodes '
              'only; not with IQL, which samples the store)'),
)


class RolloutNode(Node):
    """Appends the step streams to the store and publishes completed episodes."""

    def __init__(self, **kwargs):
        super().__init__('rollout', **kwargs)
        self.config = declare_experiment(self, SHARED)
        own = declare_node_params(self, PARAMETERS)
        compression, split_mb = own['store_compression'], own['store_split_mb']
        self.split_episodes, max_mb = own['store_split_episodes'], own['store_max_mb']
        if compression not in COMPRESSIONS:
            raise ValueError(f'store_compression must be one of {COMPRESSIONS}, '
                             f'got {compression!r}')
        self.record = own['record']
        cfg = self.config
        if not self.record and cfg.learns_neutral:
            raise ValueError(f'record:=false: MIX with neutral_source {cfg.neutral_source} '
                             'trains pi_neutral on the store, which would stay empty')
        if self.record and not cfg.run_dir:
            raise ValueError('run_dir must be set for the rollout node (the store goes to '
                             'run_dir/bag)')
        self.bag_dir = Path(cfg.run_dir) / 'bag' if cfg.run_dir else None
        self._writer_options = dict(compression=compression, max_file_bytes=split_mb << 20,
                                    max_total_bytes=max_mb << 20, on_drop=self._on_drop)
        self.writer: BagWriter | None = None    # opened at the first message to record
        self.stop: Stop | None = None
        # Log times from the ROS clock; without use_sim_time that is the system clock, read
        # here without building rclpy Time objects (once per message).
        self._now_ns = (time.time_ns if not self.get_parameter('use_sim_time').value
                        else lambda: self.get_clock().now().nanoseconds)
        self.io = RecordIO(self)
        self.io.publisher('episodes')
        self.assembler = EpisodeAssembler(INFO_FIELDS)
        self.episodes_published = 0
        # What recording costs, for the log at shutdown: seconds inside the writer since
        # the first recorded message (perf_counter pairs cost ~0.1 us a message).
        self.writer_seconds = 0.0
        self.first_recorded: float | None = None
        self.batch_left = 0           # episodes of the current collect request still to come
        self.metrics_update = 0       # the update of the last metrics row recorded
        self._ending: ShutdownNotice | None = None    # a notice waiting for the last row
        self._ending_timer = None
        self.get_logger().info(f'recording to {self.bag_dir}' if self.record
                               else 'not recording (record:=false)')
        self.topics = {name: self.resolve_topic_name(name) for name in RECORDED}
        for name, topic in self.topics.items():
            self.io.subscribe(name, self._recorder(name, topic), raw=True,
                              qos=recorder_qos(name))
        self.io.subscribe('shutdown', self.on_shutdown)
        if self.record and self.config.learns_neutral:
            self.io.subscribe('iql_request', self.on_iql_request)
        self.cut_logged = 0
        self.peers = PeerWatch(self, {'sim_bridge': lambda: 'states and rewards',
                                      'policy': lambda: 'actions',
                                      'learner': lambda: 'collect requests'},
                               declare_peer_timeout(self))
        add_status_service(self, lambda: {
            'episodes_published': self.episodes_published,
            'cut_episodes': self.assembler.cut_episodes, 'recording': self.record,
            'store_file': str(self.writer.current_file) if self.writer else None,
            'missing_peers': self.peers.missing})

    def open_store(self) -> BagWriter:
        """Open run_dir/bag for writing: a new bag, or the run's existing one continued."""
        existing = self.bag_dir.exists() and any(self.bag_dir.iterdir())
        writer = BagWriter(self.bag_dir, append=existing, on_repair=self._on_repair,
                           **self._writer_options)
        for name, topic in self.topics.items():
            writer.add_topic(topic, type_name(name), offered_qos_yaml(qos_for(name)))
        if existing:
            self.get_logger().info(f'continuing the store {self.bag_dir}: {len(writer.files)} '
                                   f'files kept, new ones from {writer.next_file_name}')
        return writer

    def _recorder(self, name: str, topic: str):
        def on_message(record, data: bytes) -> None:
            writer = self.writer
            if self.record and writer is None and self.stop is None:
                writer = self._in_writer(self.open_store)
                self.writer = writer
            if writer is not None:
                if self.first_recorded is None:
                    self.first_recorded = time.perf_counter()
                self._in_writer(writer.write, topic, data, self._now_ns())
            if name == 'collect':
                self.batch_left = record.episodes
                return
            if name == 'metrics':
                self.metrics_update = int(record.values.get('update', 0))
                if self._ending is not None and self.metrics_update >= self._ending.update:
                    self._end(self._ending)
                return
            for done in self.assembler.add(name, record):
                self.batch_left -= 1
                if self.batch_left == 0 and writer is not None:
                    # The batch's last episode: flush before publishing it, so whoever reads
                    # the store after seeing it (iql) finds every step in complete chunks.
                    self._in_writer(writer.flush)
                episode = done.data
                self.io.publish('episodes', EpisodeRecord(
                    slot=done.slot, episode=done.episode, version=episode.policy_version,
                    neutral_version=done.neutral_version,
                    observations=episode.observations.astype('float64', copy=False),
                    actions=episode.actions.astype('float64', copy=False).reshape(
                        episode.length, -1),
                    rewards=episode.rewards,
                    final_observation=episode.final_observation.astype('float64', copy=False),
                    terminated=episode.terminated, info=episode.info,
                    epoch=seq_epoch(done.first_seq)))
                self.episodes_published += 1
                if (self.split_episodes and writer is not None
                        and self.episodes_published % self.split_episodes == 0):
                    self._in_writer(writer.split)
            if self.assembler.cut_episodes > self.cut_logged:
                self.cut_logged = self.assembler.cut_episodes
                self.get_logger().warning(
                    f'{self.cut_logged} episodes dropped so far: not seen from their first '
                    f'step (a restart) or given up by the bridge; they never enter a batch')
        return on_message

    def _in_writer(self, call, *args):
        """Call a writer method, adding its time to writer_seconds; a write error stops."""
        started = time.perf_counter()
        try:
            return call(*args)
        except (OSError, StoreError) as exc:
            self._write_failed(exc)
        finally:
            self.writer_seconds += time.perf_counter() - started

    def _write_failed(self, exc: Exception) -> None:
        """Stop recording for good after a write error; close what can still be closed."""
        writer, self.writer, self.record = self.writer, None, False
        self.get_logger().error(f'cannot write the store {self.bag_dir}: {exc}; the rollout '
                                f'stops (the files closed before stay complete)')
        if writer is not None:
            try:
                writer.close()
            except (OSError, StoreError):
                pass            # the open file stays as a crash leaves it: reindex repairs it
        self.stop = Stop(f'store write error: {exc}', EXIT_FAILED)

    def on_iql_request(self, _request) -> None:
        """Flush: iql reads the store now, and every step of the batch asked about is written.

        The batch's last episode flushed already unless its collect request came after some of
        its episodes had ended (a restarted learner that this node discovered late).
        """
        if self.writer is not None:
            self._in_writer(self.writer.flush)

    def _on_repair(self, repaired) -> None:
        self.get_logger().warning(f'{repaired.path}: left incomplete by a crash; repaired '
                                  f'({repaired.info.message_count} messages kept)')

    def on_shutdown(self, notice: ShutdownNotice) -> None:
        """Stop once the learner's last metrics row is stored (destroy_node closes the store).

        The row and the notice travel on different topics, so the notice can come first: wait
        for the row up to METRICS_WAIT_S.
        """
        if not self.record or self.metrics_update >= notice.update:
            self._end(notice)
        elif self._ending is None:
            self._ending = notice
            self._ending_timer = self.create_timer(METRICS_WAIT_S, lambda: self._end(notice))

    def _end(self, notice: ShutdownNotice) -> None:
        self._ending = None
        if self._ending_timer is not None:
            self.destroy_timer(self._ending_timer)
            self._ending_timer = None
        if self.stop is None:
            self.stop = Stop(f'the learner ended the experiment ({notice.reason})', 0)

    def _on_drop(self, dropped) -> None:
        self.get_logger().warning(
            f'store over store_max_mb: dropped the oldest file {dropped.path} '
            f'({dropped.message_count} messages, {dropped.size_bytes} bytes)')

    def destroy_node(self) -> None:
        """Close the store (its last file and metadata.yaml), then the node."""
        if self.writer is not None:
            self._in_writer(self.writer.close)
            self.writer = None
            if self.first_recorded is not None:
                elapsed = time.perf_counter() - self.first_recorded
                self.get_logger().info(
                    f'recording took {self.writer_seconds:.3f} s of the {elapsed:.3f} s since '
                    f'the first message ({100 * self.writer_seconds / elapsed:.1f}%)')
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Run the rollout node alone."""
    from mixcvar_ros.nodes.launch import run_node
    return run_node(RolloutNode, args, 'rollout', __doc__)


if __name__ == '__main__':
    sys.exit(main())
