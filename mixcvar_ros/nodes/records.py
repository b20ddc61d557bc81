"""Records of msg_schemas on the graph's topics: each node's publishers, subscribers, drop counts.

The per-step topics skip rclpy's message objects: records are encoded straight to CDR bytes
and subscriptions parse raw bytes with numpy, with every msg_schemas.codec check on both sides.
Between the nodes of one process, records go through nodes.bus as objects, checked once where
they are made (MIXCVAR_CHECK_RECORDS=1 checks every one). Malformed messages are dropped and
counted, never raised. Details and measurements: docs/performance.md, docs/reliability.md.
"""

from __future__ import annotations

import os
from collections import Counter
from collections.abc import Callable
from typing import Any

import numpy as np
from rclpy.duration import Duration
from rclpy.event_handler import PublisherEventCallbacks
from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message, serialize_message

from mixcvar_ros.nodes.bus import Payload, local_bus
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
            awaited = bus.add_dds_reader(topic)
            bus.add_reader(self.node, topic, deliver if accept is None else gated)

        def on_message(msg: Any) -> None:
            if accept is not None and not accept():
                return
            data = None
            try:
                if topic is not None:
                    data = msg                  # raw: the serialized CDR
                    if bus.is_echo(awaited, data):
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
