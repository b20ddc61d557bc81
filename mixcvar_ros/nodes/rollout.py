"""The rollout node: records the step streams to the MCAP store and assembles episodes.

It subscribes `state`, `action` and `reward` as serialized messages, appends each one to the
run's rosbag2-compatible MCAP store (run_dir/bag) exactly as received, pairs them by seq into
per-slot episodes, and publishes every completed episode on `episodes` for the learner and iql.
An existing run_dir/bag is never overwritten: the node refuses to start (BagExistsError).
With `record:=false` nothing is written (episodes are still assembled and published): for runs
that need no store, and to measure what recording costs; refused when IQL trains pi_neutral,
since IQL samples the store.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from rcl_interfaces.msg import IntegerRange, ParameterDescriptor
from rclpy.node import Node

from mixcvar_ros.core.assembler import EpisodeAssembler
from mixcvar_ros.nodes.common import RecordIO
from mixcvar_ros.nodes.params import declare_experiment
from mixcvar_ros.store.writer import BagWriter
from msg_schemas.records import INFO_FIELDS, EpisodeRecord
from msg_schemas.qos import offered_qos_yaml, qos_for, type_name

RECORDED = ('state', 'action', 'reward', 'collect')
COMPRESSIONS = ('zstd', 'lz4', 'none')


class RolloutNode(Node):
    """Appends the step streams to the store and publishes completed episodes."""

    def __init__(self, **kwargs):
        super().__init__('rollout', **kwargs)
        self.config = declare_experiment(
            self, ('run_dir', 'algorithm', 'neutral_source', 'neutral_checkpoint'))
        compression = self.declare_parameter('store_compression', 'zstd', ParameterDescriptor(
            description='MCAP chunk compression: zstd | lz4 | none', read_only=True)).value
        split_mb = self.declare_parameter('store_split_mb', 256, ParameterDescriptor(
            description='start a new .mcap file after this many MiB', read_only=True,
            integer_range=[IntegerRange(from_value=1, to_value=1 << 20, step=1)])).value
        split_descriptor = ParameterDescriptor(
            description='also start a new .mcap file after this many episodes; 0 = by size only',
            read_only=True, integer_range=[IntegerRange(from_value=0, to_value=1 << 30, step=1)])
        self.split_episodes = self.declare_parameter('store_split_episodes', 0,
                                                     split_descriptor).value
        max_mb = self.declare_parameter('store_max_mb', 0, ParameterDescriptor(
            description='cap the store at this many MiB, dropping the oldest files; 0 = none',
            read_only=True,
            integer_range=[IntegerRange(from_value=0, to_value=1 << 30, step=1)])).value
        if compression not in COMPRESSIONS:
            raise ValueError(f'store_compression must be one of {COMPRESSIONS}, '
                             f'got {compression!r}')
        self.record = self.declare_parameter('record', True, ParameterDescriptor(
            description='write the step streams to run_dir/bag (false: assemble episodes '
                        'only; not with IQL, which samples the store)', read_only=True)).value
        cfg = self.config
        if not self.record and cfg.algorithm == 'mix' and cfg.neutral_source == 'iql':
            raise ValueError('record:=false: MIX with neutral_source iql trains pi_neutral on '
                             'the store, which would stay empty')
        if self.record and not cfg.run_dir:
            raise ValueError('run_dir must be set for the rollout node (the store goes to '
                             'run_dir/bag)')
        self.bag_dir = Path(cfg.run_dir) / 'bag' if cfg.run_dir else None
        self.writer = BagWriter(self.bag_dir, compression=compression,
                                max_file_bytes=split_mb << 20, max_total_bytes=max_mb << 20,
                                on_drop=self._on_drop) if self.record else None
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
        self.get_logger().info(f'recording to {self.bag_dir}' if self.record
                               else 'not recording (record:=false)')
        for name in RECORDED:
            topic = self.resolve_topic_name(name)
            if self.writer is not None:
                self.writer.add_topic(topic, type_name(name),
                                      offered_qos_yaml(qos_for(name)))
            self.io.subscribe(name, self._recorder(name, topic), raw=True)

    def _recorder(self, name: str, topic: str):
        writer = self.writer

        def on_message(record, data: bytes) -> None:
            if writer is not None:
                if self.first_recorded is None:
                    self.first_recorded = time.perf_counter()
                self._in_writer(writer.write, topic, data, self._now_ns())
            if name == 'collect':
                self.batch_left = record.episodes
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
                    observations=episode.observations.astype('float64'),
                    actions=episode.actions.astype('float64').reshape(episode.length, -1),
                    rewards=episode.rewards,
                    final_observation=episode.final_observation.astype('float64'),
                    terminated=episode.terminated, info=episode.info))
                self.episodes_published += 1
                if (self.split_episodes and writer is not None
                        and self.episodes_published % self.split_episodes == 0):
                    self._in_writer(writer.split)
        return on_message

    def _in_writer(self, call, *args) -> None:
        """Call a writer method, adding its time to writer_seconds."""
        started = time.perf_counter()
        call(*args)
        self.writer_seconds += time.perf_counter() - started

    def _on_drop(self, dropped) -> None:
        self.get_logger().warning(
            f'store over store_max_mb: dropped the oldest file {dropped.path} '
            f'({dropped.message_count} messages, {dropped.size_bytes} bytes)')

    def destroy_node(self) -> None:
        """Close the store (its last file and metadata.yaml), then the node."""
        if self.writer is not None:
            self._in_writer(self.writer.close)
            if self.first_recorded is not None:
                elapsed = time.perf_counter() - self.first_recorded
                self.get_logger().info(
                    f'recording took {self.writer_seconds:.3f} s of the {elapsed:.3f} s since '
                    f'the first message ({100 * self.writer_seconds / elapsed:.1f}%)')
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Run the rollout node alone."""
    from mixcvar_ros.nodes.launch import run_single
    return run_single(RolloutNode, args, 'rollout', __doc__)


if __name__ == '__main__':
    sys.exit(main())
