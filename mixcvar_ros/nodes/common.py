"""What every node of the graph shares: record publishers and subscribers, dropped counts.

The per-step topics skip rclpy's message objects: records are encoded straight to CDR bytes
and subscriptions parse raw bytes with numpy, with every msg_schemas.codec check on both sides.
`enable_local_delivery(context)` lets a process that hosts a topic's publisher and readers
skip DDS between them (queued, FIFO, on the nodes' executor); the topic still goes out on DDS
whenever a reader elsewhere is matched, and always when `shared`. PeerWatch notices missing
peers. Details and measurements: docs/performance.md, docs/reliability.md.
"""

from __future__ import annotations

import os
import time
import weakref
from collections import Counter, OrderedDict, deque
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from rclpy.duration import Duration
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.node import Node
from rclpy.qos import LivelinessPolicy, QoSProfile
from rclpy.serialization import deserialize_message, serialize_message

from mixcvar_ros.nodes.launch import EXIT_PEER_MISSING, Stop
from msg_schemas.cdr import parse_float64_multiarray
from msg_schemas.codec import (CDR_ENCODERS, DECODERS, ENCODERS, TRUSTED_CDR_ENCODERS,
                               SchemaError)
from msg_schemas.qos import TOPIC_TYPES, qos_for


def subscriber_qos(name: str) -> QoSProfile:
    """Return the topic's QoS with a reader queue of at least 10.

    The latched topics keep depth 1 on the writer side, but a reader queue of 1 would let a
    message that arrives right after (say, a malformed one) replace the latest weights before
    the executor takes them.
    """
    profile = qos_for(name)
    if profile.depth >= 10:
        return profile
    return QoSProfile(history=profile.history, depth=10, reliability=profile.reliability,
                      durability=profile.durability)


class DropCounter:
    """Counts dropped messages per (topic, reason) and logs the first ones, then every 100th."""

    def __init__(self, node: Node):
        self.node = node
        self.counts: Counter[tuple[str, str]] = Counter()

    def drop(self, topic: str, reason: str) -> None:
        """Count one dropped message and log it (rate-limited)."""
        key = (topic, reason.split(':')[0][:80])
        self.counts[key] += 1
        n = self.counts[key]
        if n <= 3 or n % 100 == 0:
            self.node.get_logger().warning(f'dropped message #{n} on {topic!r}: {reason}')

    @property
    def total(self) -> int:
        """Return the number of dropped messages."""
        return sum(self.counts.values())

    def on(self, topic: str) -> int:
        """Return the number of dropped messages on one topic."""
        return sum(n for (t, _), n in self.counts.items() if t == topic)


class Payload:
    """A record published in-process and its serialized CDR, made on first use (once)."""

    __slots__ = ('record', '_encode', '_data')

    def __init__(self, record: Any, encode: Callable[[Any], bytes]) -> None:
        self.record = record
        self._encode = encode
        self._data: bytes | None = None

    @property
    def data(self) -> bytes:
        """Return the record's serialized CDR (what a DDS reader gets, what a bag stores)."""
        if self._data is None:
            self._data = self._encode(self.record)
        return self._data


def serializer(name: str) -> Callable[[Any], bytes]:
    """Return the function making a record's serialized CDR for in-process publication."""
    if name in TRUSTED_CDR_ENCODERS:
        return TRUSTED_CDR_ENCODERS[name]
    encode = ENCODERS[name]
    return lambda record: serialize_message(encode(record))


def decode_bytes(name: str, data: bytes) -> Any:
    """Decode a record topic's serialized CDR with every check (what a DDS reader does)."""
    if name in CDR_ENCODERS:
        msg, _ = parse_float64_multiarray(data, 0, len(data))
    else:
        msg = deserialize_message(data, TOPIC_TYPES[name])
    return DECODERS[name](msg)


def same_record(a: Any, b: Any) -> bool:
    """Return True if two records hold the same values with the same array dtypes."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)
                and a.dtype == b.dtype and a.shape == b.shape
                and bool(np.array_equal(a, b, equal_nan=a.dtype.kind == 'f')))
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same_record(a[k], b[k]) for k in a)
    if isinstance(a, (tuple, list)) and isinstance(b, (tuple, list)):
        return len(a) == len(b) and all(same_record(x, y) for x, y in zip(a, b))
    if isinstance(a, float) and isinstance(b, float) and a != a and b != b:
        return True             # NaN, as in the metrics rows
    return a == b


# MIXCVAR_CHECK_RECORDS=1: every in-process record is also encoded, decoded with every check
# and compared with the object its readers get (the debug mode of "check once").
CHECK_RECORDS = os.environ.get('MIXCVAR_CHECK_RECORDS', '') not in ('', '0')


class LocalBus:
    """In-process delivery of record topics for the nodes of one rclpy context."""

    MAX_ECHOES = 1024      # DDS copies awaited per topic; a copy that never arrives is forgotten
    TURN_S = 0.05          # seconds of deliveries per executor turn (docs/performance.md)

    def __init__(self, topics: frozenset[str] = frozenset(TRUSTED_CDR_ENCODERS),
                 shared: frozenset[str] = frozenset()) -> None:
        self.topics = topics                 # record topics delivered in-process
        # Of those, the topics with readers in other processes by construction: every
        # publication also goes out on DDS, so their transient-local history is complete.
        self.shared = shared
        self.readers: dict[str, list[Callable[[Payload], None]]] = {}
        self.pending: deque[tuple[Callable[[Payload], None], Payload]] = deque()
        # The latest publications per topic (its QoS depth; all are transient-local): what a
        # reader created later gets first, as from DDS, and what the first outside reader gets.
        self.history: dict[str, deque[Payload]] = {}
        # Per topic, so a burst of states cannot push a weights echo out of the window: its
        # late DDS copy would then arrive as new (old weights over newer ones).
        self.echoes: dict[str, OrderedDict[bytes, int]] = {}
        self.dds_readers: Counter[str] = Counter()    # local readers' DDS subscriptions
        self.delivered = 0
        self._node: Node | None = None      # whose executor runs the deliveries
        self._scheduled = False

    def add_reader(self, node: Node, topic: str, deliver: Callable[[Payload], None]) -> None:
        """Register a subscriber of the (resolved) topic in this process; give it the history."""
        self._node = self._node or node
        self.readers.setdefault(topic, []).append(deliver)
        for payload in self.history.get(topic, ()):
            self.pending.append((deliver, payload))
        if self.pending:
            self._schedule()

    def _schedule(self) -> None:
        executor = self._node.executor if self._node is not None else None
        if executor is None or self._scheduled:
            return      # not spun yet: spin() calls restart()
        self._scheduled = True
        executor.create_task(self.drain)

    def restart(self) -> None:
        """Schedule the queue on the executor now spinning the nodes (launch.spin)."""
        self._scheduled = False
        if self.pending:
            self._schedule()

    def publish(self, topic: str, payload: Payload, depth: int, echoed: bool) -> None:
        """Queue the record for every local reader; echoed: it also went out on DDS."""
        history = self.history.get(topic)
        if history is None:
            history = self.history[topic] = deque(maxlen=depth)
        history.append(payload)
        readers = self.readers.get(topic, ())
        if not readers:
            return
        for deliver in readers:
            self.pending.append((deliver, payload))
        if echoed:
            self.expect_echo(topic, payload.data)
        self._schedule()

    def expect_echo(self, topic: str, data: bytes) -> None:
        """Expect the DDS copy of data at each local reader of the topic (to drop it)."""
        window = self.echoes.setdefault(topic, OrderedDict())
        window[data] = window.get(data, 0) + self.dds_readers[topic]
        while len(window) > self.MAX_ECHOES:
            window.popitem(last=False)

    def is_echo(self, topic: str, data: bytes) -> bool:
        """Return True (once per local reader) for the DDS copy of a local publication."""
        window = self.echoes.get(topic)
        left = window.get(data) if window is not None else None
        if left is None:
            return False
        if left > 1:
            window[data] = left - 1
            return True
        del window[data]
        if not window:
            del self.echoes[topic]      # so that `not echoes` means nothing is awaited
        return True

    def _deliver(self, seconds: float) -> None:
        """Deliver the queue in order, with what the deliveries publish, for that long."""
        pending = self.pending
        deadline = time.perf_counter() + seconds
        while pending:
            deliver, payload = pending.popleft()
            self.delivered += 1
            deliver(payload)
            if not self.delivered & 15 and time.perf_counter() > deadline:
                break

    def drain(self) -> None:
        """Deliver for up to TURN_S seconds, then give the executor its turn.

        The step loop of one process keeps its queue full, and the executor must get its
        turn for timers, services and DDS messages (a turn costs more than a delivery).
        """
        try:
            self._deliver(self.TURN_S)    # still marked scheduled: its publications run here
        finally:
            self._scheduled = False
            if self.pending:
                self._schedule()

    def flush(self, seconds: float = 2.0) -> None:
        """Deliver what is queued, without the executor (the run's last weights, say)."""
        self._deliver(seconds)


_BUSES: dict[int, tuple[Any, LocalBus]] = {}


def enable_local_delivery(context: Any, topics: Sequence[str] = tuple(TRUSTED_CDR_ENCODERS),
                          shared: Sequence[str] = ()) -> LocalBus:
    """Turn on in-process delivery of these record topics for nodes created in context next.

    Every publisher of a listed topic must live in this process. Its readers elsewhere must
    be named in `shared`: those topics are published on DDS every time. The others go out on
    DDS only while a reader outside is matched; the first such reader also gets the topic's
    history (its QoS depth), later ones only what is published after they matched.
    """
    unknown = set(topics) - set(TOPIC_TYPES)
    if unknown:
        raise ValueError(f'no in-process delivery for {sorted(unknown)}')
    if not set(shared) <= set(topics):
        raise ValueError(f'shared topics {sorted(set(shared) - set(topics))} are not '
                         f'delivered in-process')
    _BUSES[id(context)] = (context, LocalBus(frozenset(topics), frozenset(shared)))
    return _BUSES[id(context)][1]


def local_bus(context: Any) -> LocalBus | None:
    """Return the context's LocalBus, None if in-process delivery is off for it."""
    entry = _BUSES.get(id(context))
    return entry[1] if entry is not None and entry[0] is context else None


def disable_local_delivery(context: Any) -> None:
    """Forget the context's LocalBus (when its nodes are destroyed)."""
    entry = _BUSES.get(id(context))
    if entry is not None and entry[0] is context:
        del _BUSES[id(context)]


class RecordIO:
    """Publishes and subscribes records of msg_schemas on the graph's topics for one node."""

    def __init__(self, node: Node):
        self.node = node
        self.dropped = DropCounter(node)
        self._publishers: dict[str, Any] = {}
        self.bus = local_bus(node.context)
        self._local_topics: dict[str, str] = {}       # record topic -> resolved name
        self._serializers: dict[str, Callable[[Any], bytes]] = {}
        self._depths: dict[str, int] = {}
        self.outside: Counter[str] = Counter()        # readers in other processes, per topic

    def _local_topic(self, name: str) -> str | None:
        """Return the resolved topic name if the topic is delivered in-process, else None."""
        if self.bus is None or name not in self.bus.topics:
            return None
        if name not in self._local_topics:
            self._local_topics[name] = self.node.resolve_topic_name(name)
        return self._local_topics[name]

    def publisher(self, name: str) -> None:
        """Create the publisher of a record topic."""
        msg_type = TOPIC_TYPES[name]
        topic = self._local_topic(name)
        events = None
        if topic is not None:
            self._serializers[name] = serializer(name)
            self._depths[name] = qos_for(name).depth
            events = PublisherEventCallbacks(matched=lambda _info: self._matched(name, topic))
        self._publishers[name] = self.node.create_publisher(msg_type, name, qos_for(name),
                                                            event_callbacks=events)

    def _matched(self, name: str, topic: str) -> None:
        """Recount the readers outside this process; the first one gets the history."""
        publisher = self._publishers[name]
        before = self.outside[name]
        self.outside[name] = max(0, publisher.get_subscription_count()
                                 - self.bus.dds_readers[topic])
        if before == 0 < self.outside[name] and name not in self.bus.shared:
            for payload in self.bus.history.get(topic, ()):
                self.bus.expect_echo(topic, payload.data)
                publisher.publish(payload.data)

    def publish(self, name: str, record: Any) -> None:
        """Publish a record: to the readers in this process as it is, on DDS as CDR."""
        topic = self._local_topic(name)
        if topic is not None:
            payload = Payload(record, self._serializers[name])
            if CHECK_RECORDS:
                check_record(name, payload)
            outside = name in self.bus.shared or self.outside[name] > 0
            self.bus.publish(topic, payload, self._depths[name], echoed=outside)
            if outside:
                self._publishers[name].publish(payload.data)
            return
        encode = CDR_ENCODERS.get(name)
        if encode is not None:
            self._publishers[name].publish(encode(record))
        else:
            self._publishers[name].publish(ENCODERS[name](record))

    def wait_for_acks(self, name: str, timeout: float) -> bool:
        """Wait up to timeout seconds until every reader acknowledged the topic's messages."""
        return self._publishers[name].wait_for_all_acked(Duration(seconds=timeout))

    def subscribe(self, name: str, callback: Callable[..., None], raw: bool = False,
                  qos: QoSProfile | None = None,
                  accept: Callable[[], bool] | None = None) -> None:
        """Subscribe to a record topic; malformed messages are dropped, counted and logged.

        With raw=True the callback also gets the message's serialized CDR bytes (what a bag
        stores), so recording costs no second serialization. `qos` replaces the graph's
        reader profile; `accept()`, asked before decoding, skips a message when False (a
        throttled viewer pays nothing for what it does not show).
        """
        msg_type, decode = TOPIC_TYPES[name], DECODERS[name]
        table = name in CDR_ENCODERS    # parsed from CDR by numpy, no rclpy message
        topic = self._local_topic(name)
        bus = self.bus
        if topic is not None:
            if raw:
                def deliver(payload: Payload) -> None:
                    callback(payload.record, payload.data)
            else:
                def deliver(payload: Payload) -> None:
                    callback(payload.record)

            def gated(payload: Payload) -> None:
                if accept():
                    deliver(payload)
            bus.dds_readers[topic] += 1
            bus.add_reader(self.node, topic, deliver if accept is None else gated)

        def on_message(msg: Any) -> None:
            if accept is not None and not accept():
                return
            data = None
            try:
                if topic is not None:
                    data = msg                  # raw: the serialized CDR
                    if bus.is_echo(topic, data):
                        return          # already delivered in-process
                    record = decode_bytes(name, data)
                elif table:
                    data = bytes(msg)
                    msg, _ = parse_float64_multiarray(data, 0, len(data))
                    record = decode(msg)
                elif raw:
                    data = bytes(msg)
                    record = decode(deserialize_message(data, msg_type))
                else:
                    record = decode(msg)
            except (SchemaError, ValueError, TypeError) as exc:
                self.dropped.drop(name, str(exc) or type(exc).__name__)
                return
            if raw:
                callback(record, data)
            else:
                callback(record)

        self.node.create_subscription(msg_type, name, on_message,
                                      qos if qos is not None else subscriber_qos(name),
                                      raw=raw or table or topic is not None)


def check_record(name: str, payload: Payload) -> None:
    """Check an in-process record as a DDS reader would, and that readers get the same."""
    decoded = decode_bytes(name, payload.data)
    if not same_record(decoded, payload.record):
        raise SchemaError(name, 'record', 'the in-process record differs from what its bytes '
                                          'decode to')


# Liveliness: every node offers one (never published) topic `peers/<node name>` whose
# AUTOMATIC liveliness DDS asserts for it; a peer that dies (even by SIGKILL) is noticed when
# its lease runs out, long before DDS discovery drops its participant (20 s by default).
LIVELINESS_LEASE_S = 1.0
_LIVELINESS_QOS = QoSProfile(depth=1, liveliness=LivelinessPolicy.AUTOMATIC,
                             liveliness_lease_duration=Duration(seconds=LIVELINESS_LEASE_S))
# Seconds after start before a peer that was never seen is reported missing.
STARTUP_GRACE_S = 3.0
# The node names with a PeerWatch in each process (per rclpy context): hosted together, they
# live and die together, and DDS reports no liveliness between them.
_WATCHED: weakref.WeakKeyDictionary[Any, set[str]] = weakref.WeakKeyDictionary()


class PeerWatch:
    """Notices missing peers of a node through QoS liveliness and says so, once.

    `peers` maps a peer's node name to what this node waits for from it (a callable, so the
    log says what is pending now). Each change is logged once: missing (or never seen after
    STARTUP_GRACE_S) and back. `on_back(name)` runs when a peer that was missing returns;
    with timeout > 0, a peer missing that long sets the node's `stop` (exit code 3).

    A peer's first liveliness report can take seconds after discovery, so a peer also counts
    as up once the ROS graph shows its `peers/<name>` publisher. One that dies before
    liveliness reported it is noticed through the graph: when a new instance of it appears
    while the dead one is still listed (a restart), or when DDS drops the dead participant.
    """

    def __init__(self, node: Node, peers: dict[str, Callable[[], str]], timeout: float = 0.0,
                 on_back: Callable[[str], None] | None = None) -> None:
        from rclpy.event_handler import SubscriptionEventCallbacks
        from std_msgs.msg import Empty

        self.node = node
        self.peers = dict(peers)
        self.timeout = float(timeout)
        self.on_back = on_back
        self.alive: dict[str, bool] = {name: False for name in self.peers}
        self.seen: set[str] = set()
        self.missing_since: dict[str, float] = {name: time.monotonic() for name in self.peers}
        self.reported: set[str] = set()
        self.lost = Counter()            # times each peer went away (for tests and status)
        self.reported_by_liveliness: set[str] = set()
        self.instances: dict[str, set[tuple[int, ...]]] = {name: set() for name in self.peers}
        self._local = _WATCHED.setdefault(node.context, set())
        self._local.add(node.get_name())
        self._token = node.create_publisher(Empty, f'peers/{node.get_name()}', _LIVELINESS_QOS)
        self._topics = {name: node.resolve_topic_name(f'peers/{name}') for name in self.peers}
        for name in self.peers:
            node.create_subscription(
                Empty, f'peers/{name}', lambda _msg: None, _LIVELINESS_QOS,
                event_callbacks=SubscriptionEventCallbacks(
                    liveliness=lambda info, name=name: self._liveliness(name, info.alive_count)))
        self._timer = node.create_timer(0.5, self._check)

    def _liveliness(self, name: str, alive_count: int) -> None:
        self.node.get_logger().debug(f'liveliness of {name}: {alive_count} alive')
        if alive_count > 0:
            self.reported_by_liveliness.add(name)
        self._changed(name, alive_count)

    def _changed(self, name: str, alive_count: int) -> None:
        alive = alive_count > 0
        if alive == self.alive[name]:
            return
        self.alive[name] = alive
        log = self.node.get_logger()
        if alive:
            returned = name in self.seen
            self.seen.add(name)
            self.missing_since.pop(name, None)
            if name in self.reported:
                self.reported.discard(name)
                log.info(f'peer {name} is back' if returned else f'peer {name} is up')
                if returned and self.on_back is not None:
                    self.on_back(name)
        else:
            self.lost[name] += 1
            self.missing_since[name] = time.monotonic()
            self.reported.add(name)
            log.warning(f'peer {name} is gone; {self.node.get_name()} waits for '
                        f'{self.peers[name]()} from it')

    def _check(self) -> None:
        now = time.monotonic()
        for name in self._local & set(self.missing_since):
            self.alive[name] = True          # in this process: alive while this node is
            self.seen.add(name)
            del self.missing_since[name]
        if self._local.issuperset(self.peers):
            self._timer.cancel()             # all hosted here: nothing left to watch
            return
        for name in self.peers:
            if name in self._local:
                continue
            found = {tuple(info.endpoint_gid) for info in
                     self.node.get_publishers_info_by_topic(self._topics[name])}
            known, self.instances[name] = self.instances[name], found
            if name in self.reported_by_liveliness:
                continue
            if self.alive[name] and known and found - known:
                self._changed(name, 0)           # a new instance: the one we knew died
                self._changed(name, 1)
            elif bool(found) != self.alive[name]:
                self._changed(name, len(found))
        for name, since in list(self.missing_since.items()):
            waited = now - since
            if name not in self.seen and name not in self.reported and waited > STARTUP_GRACE_S:
                self.reported.add(name)
                self.node.get_logger().warning(
                    f'peer {name} has not appeared after {waited:.0f} s; '
                    f'{self.node.get_name()} waits for {self.peers[name]()} from it '
                    f'(start it in this namespace)')
            if self.timeout > 0 and waited > self.timeout:
                self.missing_since.pop(name)
                if getattr(self.node, 'stop', None) is None:
                    self.node.stop = Stop(f'peer {name} missing for more than {self.timeout:g} '
                                          f's (missing now: {", ".join(self.missing)})',
                                          EXIT_PEER_MISSING)

    @property
    def missing(self) -> list[str]:
        """Return the peers not alive now."""
        return [name for name, alive in self.alive.items() if not alive]


def declare_peer_timeout(node: Node) -> float:
    """Declare and return a node's read-only `peer_timeout` (seconds; 0 waits forever)."""
    from mixcvar_ros.nodes.params import PEER_TIMEOUT, declare_node_params

    return float(declare_node_params(node, [PEER_TIMEOUT])['peer_timeout'])


def add_status_service(node: Node, report: Callable[[], dict]) -> None:
    """Offer `~/status` (std_srvs/Trigger): JSON of report() plus the node's drop counts.

    What `python -m mixcvar_ros status` shows for each node of an experiment.
    """
    import json

    from std_srvs.srv import Trigger

    def answer(request: Any, response: Any) -> Any:
        io = getattr(node, 'io', None)
        dropped = {} if io is None else {f'{topic}: {why}': n
                                         for (topic, why), n in io.dropped.counts.items()}
        response.success = True
        response.message = json.dumps({**report(), 'dropped': dropped}, default=str)
        return response

    node.create_service(Trigger, '~/status', answer)
