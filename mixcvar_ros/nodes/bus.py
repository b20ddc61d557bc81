"""In-process delivery of record topics between the nodes one process hosts.

`enable_local_delivery(context)` lets a process that hosts a topic's publisher and readers
skip DDS between them (queued, FIFO, on the nodes' executor); the topic still goes out on DDS
whenever a reader elsewhere is matched, and always when `shared` (nodes.records.RecordIO does
both). Details and measurements: docs/performance.md.
"""

from __future__ import annotations

import math
import os
import time
from collections import Counter, deque
from collections.abc import Callable, Sequence
from typing import Any

from rclpy.node import Node

from msg_schemas.codec import TRUSTED_CDR_ENCODERS
from msg_schemas.qos import TOPIC_TYPES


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


TURN_ENV = 'MIXCVAR_BUS_TURN_S'


def turn_seconds(environ: dict[str, str] | None = None) -> float:
    """Return the seconds of deliveries per executor turn: MIXCVAR_BUS_TURN_S, else TURN_S."""
    text = (os.environ if environ is None else environ).get(TURN_ENV, '').strip()
    if not text:
        return LocalBus.TURN_S
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0.0 < value <= 10.0:
        raise ValueError(f'{TURN_ENV} must be seconds in (0, 10], got {text!r}')
    return value


class LocalBus:
    """In-process delivery of record topics for the nodes of one rclpy context."""

    # A guard against a local DDS reader that is never spun, not a window: copies are retired
    # when they or a later copy arrive, so any turn length keeps far fewer waiting.
    MAX_AWAITED = 1 << 16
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
        # Per local DDS reader, the copies of local publications it will get, oldest first.
        self.awaited: dict[str, list[deque[bytes]]] = {}
        self.dds_readers: Counter[str] = Counter()    # local readers' DDS subscriptions
        self.delivered = 0
        self._node: Node | None = None      # whose executor runs the deliveries
        self._scheduled = False
        self.turn_s = turn_seconds()        # bench/engines.py --turns compares lengths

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

    def add_dds_reader(self, topic: str) -> deque[bytes]:
        """Register a local reader's DDS subscription; return the copies it awaits."""
        self.dds_readers[topic] += 1
        queue: deque[bytes] = deque(maxlen=self.MAX_AWAITED)
        self.awaited.setdefault(topic, []).append(queue)
        return queue

    def expect_echo(self, topic: str, data: bytes) -> None:
        """Expect the DDS copy of data at each local reader of the topic (to drop it)."""
        for queue in self.awaited.get(topic, ()):
            queue.append(data)

    @staticmethod
    def is_echo(awaited: deque[bytes], data: bytes) -> bool:
        """Return True for the DDS copy of a local publication that this reader awaits.

        DDS delivers one writer's messages in order, so the copies awaited before this one
        were dropped on the way (a full keep-last queue) and will never come: they retire too.
        """
        try:
            position = awaited.index(data)
        except ValueError:
            return False        # someone else's message, or a copy that already retired
        for _ in range(position + 1):
            awaited.popleft()
        return True

    @property
    def echoes(self) -> dict[str, int]:
        """Return the DDS copies still awaited, per topic (empty: none)."""
        counts = {topic: sum(map(len, queues)) for topic, queues in self.awaited.items()}
        return {topic: n for topic, n in counts.items() if n}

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
        """Deliver for up to turn_s seconds, then give the executor its turn.

        The step loop of one process keeps its queue full, and the executor must get its
        turn for timers, services and DDS messages (a turn costs more than a delivery).
        """
        try:
            self._deliver(self.turn_s)    # still marked scheduled: its publications run here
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
