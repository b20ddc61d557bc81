"""What every node of the graph shares: record publishers and subscribers, dropped counts.

The per-step topics (state, action, reward: Float64MultiArray tables) skip rclpy's message
objects on the hot path: records are encoded straight to CDR bytes and published raw, and
subscriptions take the raw bytes and parse them with numpy (docs/performance.md). Every check
of msg_schemas.codec still runs on both sides.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from typing import Any

from rclpy.node import Node
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message

from mixcvar_ros.store.transitions import parse_float64_multiarray
from msg_schemas.codec import CDR_ENCODERS, DECODERS, ENCODERS, SchemaError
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


class RecordIO:
    """Publishes and subscribes records of msg_schemas on the graph's topics for one node."""

    def __init__(self, node: Node):
        self.node = node
        self.dropped = DropCounter(node)
        self._publishers: dict[str, Any] = {}

    def publisher(self, name: str) -> None:
        """Create the publisher of a record topic."""
        msg_type = TOPIC_TYPES[name]
        self._publishers[name] = self.node.create_publisher(msg_type, name,
                                                            qos_for(name))

    def publish(self, name: str, record: Any) -> None:
        """Encode and publish a record (the table topics as serialized CDR)."""
        encode = CDR_ENCODERS.get(name)
        if encode is not None:
            self._publishers[name].publish(encode(record))
        else:
            self._publishers[name].publish(ENCODERS[name](record))

    def subscribe(self, name: str, callback: Callable[..., None], raw: bool = False) -> None:
        """Subscribe to a record topic; malformed messages are dropped, counted and logged.

        With raw=True the callback also gets the message's serialized CDR bytes (what a bag
        stores), so recording costs no second serialization.
        """
        msg_type, decode = TOPIC_TYPES[name], DECODERS[name]
        table = name in CDR_ENCODERS    # parsed from CDR by numpy, no rclpy message

        def on_message(msg: Any) -> None:
            data = None
            try:
                if table:
                    data = bytes(msg)
                    msg, _ = parse_float64_multiarray(data, 0, len(data))
                elif raw:
                    data = bytes(msg)
                    msg = deserialize_message(data, msg_type)
                record = decode(msg)
            except (SchemaError, ValueError, TypeError) as exc:
                self.dropped.drop(name, str(exc) or type(exc).__name__)
                return
            if raw:
                callback(record, data)
            else:
                callback(record)

        self.node.create_subscription(msg_type, name, on_message, subscriber_qos(name),
                                      raw=raw or table)
