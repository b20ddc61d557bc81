"""Peers and status: noticing a missing peer node, and each node's `~/status` service.

PeerWatch notices missing peers through QoS liveliness (and the ROS graph) and logs each
change once; with a `peer_timeout` a peer missing that long stops the node (exit code 3).
Measurements: docs/reliability.md.
"""

from __future__ import annotations

import json
import time
import weakref
from collections import Counter
from collections.abc import Callable
from typing import Any

from rclpy.duration import Duration
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import LivelinessPolicy, QoSProfile
from std_msgs.msg import Empty
from std_srvs.srv import Trigger

from mixcvar_ros.nodes.exits import EXIT_PEER_MISSING, Stop
from mixcvar_ros.nodes.params import PEER_TIMEOUT, declare_node_params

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
    return float(declare_node_params(node, [PEER_TIMEOUT])['peer_timeout'])


def add_status_service(node: Node, report: Callable[[], dict]) -> None:
    """Offer `~/status` (std_srvs/Trigger): JSON of report() plus the node's drop counts.

    What `python -m mixcvar_ros status` shows for each node of an experiment.
    """
    def answer(request: Any, response: Any) -> Any:
        io = getattr(node, 'io', None)
        dropped = {} if io is None else {f'{topic}: {why}': n
                                         for (topic, why), n in io.dropped.counts.items()}
        response.success = True
        response.message = json.dumps({**report(), 'dropped': dropped}, default=str)
        return response

    node.create_service(Trigger, '~/status', answer)
