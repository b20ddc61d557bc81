"""The bag player (node `replay`): republishes a bag's topics in log-time order (`ros2 bag play`).

`-p bag:=<dir or .mcap>` names any rosbag2 MCAP bag (damaged files are replayed as far as they
are readable). Each message goes out as its recorded CDR bytes with the recorded type and QoS,
in log-time order across topics, at `rate` (1.0 the recorded timing, 0 as fast as subscribers
keep up; live). `topics`, `remap_namespace`, `wait_for_subscribers` and `loop` select what and
where; how rate 0 waits for acknowledgments and what that costs across processes:
docs/store.md, "Replay". At the end it logs a summary and reports `finished`.
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.publisher import Publisher
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from mixcvar_ros.nodes.params import NodeParam, declare_node_params
from mixcvar_ros.nodes.tools.messages import message_class
from mixcvar_ros.store import BagMessage, BagReader, StoreError, StoreWarning, TopicSummary
from mixcvar_ros.store.reindex import reindex_hint
from msg_schemas.qos import offered_qos, qos_for, topic_key

# The QoS of a topic whose bag entry offers none and that is not one of the graph's topics.
DEFAULT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
ACK_SLICE_NS = 5_000_000           # longest one acknowledgment wait blocks the executor
DRAIN_TIMEOUT_NS = 10_000_000_000  # at the end: how long to wait for the last acknowledgments
WAIT_PERIOD_S = 0.05               # how often subscriber counts are checked before the start
REPORT_EVERY_NS = 10_000_000_000   # progress / waiting lines in the log
EARLY_NS = 200_000                 # a message this close to its time is published now


def recorded_namespace(topics: list[str]) -> str:
    """Return the namespace the graph's known topic names were recorded under ('/' if none).

    '/exp1/state' and '/exp1/weights/policy' give '/exp1'; topics of several namespaces give
    their common prefix ('/a/exp1', '/a/exp2' -> '/a').
    """
    found: list[list[str]] = []
    for topic in topics:
        try:
            key = topic_key(topic)
        except KeyError:
            continue
        name = topic.strip('/')
        found.append(name[:-len(key)].strip('/').split('/') if name != key else [])
    if not found:
        return '/'
    common = found[0]
    for parts in found[1:]:
        n = 0
        while n < min(len(common), len(parts)) and common[n] == parts[n]:
            n += 1
        common = common[:n]
    return '/' + '/'.join(p for p in common if p)


def replay_name(topic: str, prefix: str) -> str:
    """Return the name to publish a recorded topic on: relative if it is under the prefix."""
    if prefix == '/':
        return topic.lstrip('/')
    if topic.startswith(prefix + '/'):
        return topic[len(prefix) + 1:]
    return topic


PARAMETERS = (
    NodeParam('bag', '', 'bag directory or .mcap file to replay (required)'),
    NodeParam('rate', 1.0, '1.0 = the recorded timing, 2.0 = twice as fast, 0 = as fast as '
              'subscribers keep up', read_only=False, low=0.0, high=1e6),
    NodeParam('topics', [], 'recorded or relative topic names to replay (empty: all)'),
    NodeParam('remap_namespace', '', "recorded namespace prefix replaced by this node's "
              "namespace ('/' = all names; empty = the namespace the graph's topics were "
              'recorded under)'),
    NodeParam('wait_for_subscribers', 1, 'start once every replayed topic has this many '
              'subscribers (0 = at once)', low=0, high=1000),
    NodeParam('loop', False, 'start again from the beginning when the bag is exhausted',
              read_only=False),
)


@dataclass
class PlayedTopic:
    """One replayed topic: recorded name, where it goes, its publisher and counters."""

    recorded: str
    type_name: str
    name: str
    publisher: Publisher
    qos: QoSProfile
    check_at: int                   # unconfirmed messages at which acks are checked (0: never)
    limit: int                      # unconfirmed messages at which rate 0 waits for acks
    unconfirmed: int = 0            # published since all subscribers last acknowledged
    published: int = 0


class BagPlayerNode(Node):
    """Republishes a bag's recorded messages in log-time order, timed or as fast as possible."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__('replay', **kwargs)
        self.reader: BagReader | None = None
        try:
            self._set_up()
        except BaseException:
            self.destroy_node()           # a node that cannot start leaves nothing behind
            raise

    def _set_up(self) -> None:
        """Declare the parameters, open the bag, create the publishers and the timer."""
        own = declare_node_params(self, PARAMETERS)
        bag, self.rate, wanted = own['bag'], float(own['rate']), own['topics']
        prefix, self.loop = own['remap_namespace'], bool(own['loop'])
        self.wait_for_subscribers = own['wait_for_subscribers']

        if not bag:
            raise ValueError('the bag parameter is required: -p bag:=<bag directory or '
                             '.mcap file>')
        self.bag_path = Path(bag)
        try:
            self.reader = BagReader(self.bag_path, warn=False)
        except StoreError as exc:
            raise ValueError(f'cannot replay bag {bag!r}: {exc.problem}') from None
        except OSError as exc:
            raise ValueError(f'cannot replay bag {bag!r}: {exc}') from None
        self.problems: list[StoreWarning] = list(self.reader.problems)
        for problem in self.problems:
            self.get_logger().warning(f'bag problem: {problem}')
        hint = reindex_hint(self.bag_path, self.problems)
        if hint:
            self.get_logger().warning(hint)
        self.topics = self._make_topics(self.reader.topics, list(wanted or []), prefix)
        self.total = sum(self.reader.topics[t].message_count for t in self.topics)
        self.counts: Counter[str] = Counter()
        self.loops = 0
        self._iter: Iterator[BagMessage] | None = None
        self._next: BagMessage | None = None
        self._started_ns = 0
        self._ended_ns = 0
        self._anchor_wall_ns = 0
        self._anchor_log_ns = 0
        self._finished = False
        self._draining_since = 0
        self._waiting_since = time.monotonic_ns()
        self._last_report_ns = self._waiting_since
        self._clock = Clock(clock_type=ClockType.STEADY_TIME)
        self._timer = self.create_timer(0.0, self._tick, clock=self._clock)
        self.ack_wait_ns = 0               # time spent held back by acknowledgments
        self._held_since = 0
        self.add_post_set_parameters_callback(self._on_parameters_set)
        mapping = ', '.join(f'{t.recorded} -> {t.name}' for t in self.topics.values())
        self.get_logger().info(
            f'replaying {self.total} messages of {self.bag_path} at '
            f'{self._rate_text()}: {mapping}')

    # -- set-up ----------------------------------------------------------------------------

    def _make_topics(self, summaries: dict[str, TopicSummary], wanted: list[str],
                     prefix: str) -> dict[str, PlayedTopic]:
        """Select, map and create publishers for the replayed topics (by recorded name)."""
        if prefix:
            if not prefix.startswith('/'):
                raise ValueError(f'remap_namespace must be absolute (start with /), got '
                                 f'{prefix!r}')
            prefix = '/' + prefix.strip('/')
        else:
            prefix = recorded_namespace(list(summaries))
        names = {topic: replay_name(topic, prefix) for topic in summaries}
        selected = list(summaries)
        if wanted:
            by_name: dict[str, str] = {}
            for topic, name in names.items():
                by_name[topic] = by_name[name] = by_name[name.lstrip('/')] = topic
            unknown = [w for w in wanted if w not in by_name and w.lstrip('/') not in by_name]
            if unknown:
                raise ValueError(f'topics {unknown} are not in the bag {str(self.bag_path)!r}'
                                 f'; it has {sorted(summaries) or "no readable topics"}')
            chosen = {by_name.get(w, by_name.get(w.lstrip('/'))) for w in wanted}
            selected = [t for t in summaries if t in chosen]
        if prefix != '/' and selected and not any(names[t] != t for t in selected):
            raise ValueError(f'no replayed topic is under remap_namespace {prefix!r} '
                             f'(topics: {selected})')
        topics: dict[str, PlayedTopic] = {}
        resolved: dict[str, str] = {}
        for topic in selected:
            summary = summaries[topic]
            try:
                msg_type = message_class(summary.type_name)
            except ValueError as exc:
                if wanted:
                    raise ValueError(f'topic {topic!r}: {exc}') from None
                self.get_logger().warning(f'skipping topic {topic!r}: {exc}')
                continue
            qos = self._topic_qos(topic, summary.offered_qos_profiles)
            name = names[topic]
            full = self.resolve_topic_name(name)
            if full in resolved:
                raise ValueError(f'recorded topics {resolved[full]!r} and {topic!r} would both '
                                 f'be replayed on {full!r}; set remap_namespace or topics')
            resolved[full] = topic
            publisher = self.create_publisher(msg_type, name, qos)
            # A keep-last writer overwrites its oldest message once `depth` newer ones are
            # queued, acknowledged or not: rate 0 never lets that many go unacknowledged.
            # Best-effort topics have no acknowledgments; keep-all writers never overwrite.
            if (qos.reliability != ReliabilityPolicy.RELIABLE
                    or qos.history == HistoryPolicy.KEEP_ALL):
                check_at = limit = 0
            else:
                check_at, limit = max(1, qos.depth // 2), max(1, qos.depth - 1)
            topics[topic] = PlayedTopic(topic, summary.type_name, publisher.topic_name,
                                        publisher, qos, check_at, limit)
        if not topics:
            raise ValueError(f'nothing to replay in {str(self.bag_path)!r}: no readable topic '
                             'of an installed message type')
        return topics

    def _topic_qos(self, topic: str, offered_yaml: str) -> QoSProfile:
        """Return the bag's offered QoS of a topic, else the graph's, else DEFAULT_QOS."""
        try:
            profile = offered_qos(offered_yaml)
        except ValueError as exc:
            self.get_logger().warning(f'topic {topic!r}: {exc}; using the default QoS')
            profile = None
        if profile is not None:
            return profile
        try:
            return qos_for(topic)
        except KeyError:
            return DEFAULT_QOS

    def _on_parameters_set(self, parameters: list[Parameter]) -> None:
        """Apply live changes of rate (re-anchoring the timing) and loop."""
        for param in parameters:
            if param.name == 'rate':
                now = time.monotonic_ns()
                self._anchor_log_ns = self._bag_time(now)
                self._anchor_wall_ns = now
                self.rate = float(param.value)
                self.get_logger().info(f'rate := {self._rate_text()}')
                if not self._finished:
                    self._schedule(0)
            elif param.name == 'loop':
                self.loop = bool(param.value)

    # -- state -----------------------------------------------------------------------------

    @property
    def finished(self) -> bool:
        """Return True once the bag is exhausted (not looping) and the summary is logged."""
        return self._finished

    @property
    def started(self) -> bool:
        """Return True once the subscribers are there and publishing has begun."""
        return self._started_ns > 0

    @property
    def published(self) -> int:
        """Return the number of messages published so far (all loops)."""
        return sum(self.counts.values())

    def _rate_text(self) -> str:
        return ('as fast as subscribers keep up' if self.rate == 0
                else f'{self.rate:g}x the recorded timing')

    def _bag_time(self, now_ns: int) -> int:
        """Return the bag log time that wall time now_ns corresponds to."""
        if self._next is None:
            return self._anchor_log_ns
        if self.rate == 0 or not self.started:
            return self._next.log_time_ns
        virtual = self._anchor_log_ns + int((now_ns - self._anchor_wall_ns) * self.rate)
        return min(virtual, self._next.log_time_ns)

    def _schedule(self, delay_ns: int) -> None:
        """Run the next tick after delay_ns (0: in the next executor cycle)."""
        self._timer.timer_period_ns = max(0, int(delay_ns))
        self._timer.reset()

    # -- the replay loop -------------------------------------------------------------------

    def _tick(self) -> None:
        """Publish the next message when it is due; one message per executor cycle."""
        if self._finished:
            return
        now = time.monotonic_ns()
        if not self.started:
            if not self._subscribers_ready(now):
                self._schedule(int(WAIT_PERIOD_S * 1e9))
                return
            self._start(now)
        if self._draining_since:
            self._drain(now)
            return
        if self._next is None:
            self._end_of_bag(now)
            return
        msg = self._next
        if self.rate > 0:
            due = self._anchor_wall_ns + int((msg.log_time_ns - self._anchor_log_ns)
                                             / self.rate)
            if due - now > EARLY_NS:
                self._schedule(due - now)
                return
        topic = self.topics[msg.topic]
        if self.rate == 0 and not self._acknowledged(topic, now):
            self._held_since = self._held_since or now
            return
        if self._held_since:
            self.ack_wait_ns += now - self._held_since
            self._held_since = 0
        topic.publisher.publish(msg.data)
        topic.published += 1
        self.counts[msg.topic] += 1
        if topic.check_at:
            topic.unconfirmed += 1
        self._next = next(self._iter, None) if self._iter is not None else None
        if self._next is None or self.rate == 0:
            self._schedule(0)
        else:
            due = self._anchor_wall_ns + int((self._next.log_time_ns - self._anchor_log_ns)
                                             / self.rate)
            self._schedule(due - time.monotonic_ns())
        if now - self._last_report_ns > REPORT_EVERY_NS:
            self._last_report_ns = now
            self.get_logger().info(f'replayed {self.published} messages'
                                   + (f' (loop {self.loops + 1})' if self.loop else
                                      f' of {self.total}'))

    def _subscribers_ready(self, now: int) -> bool:
        """Return True if every topic has wait_for_subscribers subscribers; log who is missing."""
        need = self.wait_for_subscribers
        counts = [(t.name, t.publisher.get_subscription_count()) for t in self.topics.values()]
        missing = [(name, count) for name, count in counts if count < need]
        if not missing:
            return True
        if now - self._last_report_ns > REPORT_EVERY_NS or (
                self._last_report_ns == self._waiting_since
                and now - self._waiting_since > 2_000_000_000):
            self._last_report_ns = now
            text = ', '.join(f'{name} ({count})' for name, count in missing)
            nobody = 'nobody subscribes yet; ' if all(c == 0 for _, c in missing) else ''
            self.get_logger().warning(f'waiting for {need} subscriber(s) on {text}: {nobody}'
                                      'start the consumer, or pass -p wait_for_subscribers:=0 '
                                      'to start at once')
        return False

    def _start(self, now: int) -> None:
        """Begin publishing from the first message."""
        self._started_ns = now
        self._last_report_ns = now
        self._restart(now)
        self._schedule(0)

    def _restart(self, now: int) -> None:
        """(Re)open the message stream at the bag's first message and anchor the timing."""
        self._iter = self.reader.messages(list(self.topics))
        self._next = next(self._iter, None)
        self._anchor_wall_ns = now
        self._anchor_log_ns = self._next.log_time_ns if self._next is not None else 0

    def _acknowledged(self, topic: PlayedTopic, now: int) -> bool:
        """Return False (and retry next cycle) while the topic has too many unacknowledged.

        From `check_at` unconfirmed messages on, each message first checks (without waiting)
        whether every subscriber has acknowledged everything; at `limit` it waits for that.
        """
        if not topic.check_at or topic.unconfirmed < topic.check_at:
            return True
        wait = ACK_SLICE_NS if topic.unconfirmed >= topic.limit else 0
        if topic.publisher.wait_for_all_acked(Duration(nanoseconds=wait)):
            topic.unconfirmed = 0
            return True
        if topic.unconfirmed < topic.limit:
            return True
        if now - self._last_report_ns > REPORT_EVERY_NS:
            self._last_report_ns = now
            self.get_logger().warning(f'waiting for the subscribers of {topic.name} to '
                                      'acknowledge its messages')
        self._schedule(0)
        return False

    def _end_of_bag(self, now: int) -> None:
        """Loop, or wait for the last acknowledgments and then finish."""
        if self.loop and self.published:
            self.loops += 1
            self._restart(now)
            self._schedule(0)
            return
        self._ended_ns = self._draining_since = now
        self._drain(now)

    def _drain(self, now: int) -> None:
        """Finish once every subscriber acknowledged the last messages (or after a timeout).

        A process that ended before that would take unacknowledged messages with it.
        """
        waiting = [t for t in self.topics.values() if t.unconfirmed]
        for topic in waiting:
            if not topic.publisher.wait_for_all_acked(Duration(nanoseconds=ACK_SLICE_NS)):
                break
            topic.unconfirmed = 0
        waiting = [t for t in waiting if t.unconfirmed]
        if waiting:
            if now - self._draining_since < DRAIN_TIMEOUT_NS:
                self._schedule(0)
                return
            self.get_logger().warning(
                'finished without acknowledgments from every subscriber of '
                + ', '.join(t.name for t in waiting))
        self._finish()

    def _finish(self) -> None:
        """Log the summary, stop the timer and report finished."""
        self._timer.cancel()
        wall = (self._ended_ns - self._started_ns) / 1e9
        per_topic = ', '.join(f'{t.name} {self.counts[name]}' for name, t in self.topics.items())
        rate = f', {self.published / wall:.0f} msg/s' if wall > 0 else ''
        loops = f' in {self.loops + 1} loops' if self.loops else ''
        held = (f' ({self.ack_wait_ns / 1e9:.3f} s of it waiting for acknowledgments)'
                if self.ack_wait_ns else '')
        problems = ('no problems in the bag' if not self.problems else
                    f'{len(self.problems)} problem(s) in the bag: '
                    + '; '.join(str(p) for p in self.problems))
        self.get_logger().info(f'finished: replayed {self.published} messages{loops} in '
                               f'{wall:.3f} s{held}{rate} ({per_topic}); {problems}')
        self._finished = True

    def destroy_node(self) -> None:
        """Release the bag, then the node."""
        if self.reader is not None:
            self.reader.close()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Run the bag player until the bag is exhausted or SIGINT / SIGTERM."""
    from mixcvar_ros.nodes.launch import run_node
    return run_node(BagPlayerNode, args, 'replay', __doc__)


if __name__ == '__main__':
    sys.exit(main())
