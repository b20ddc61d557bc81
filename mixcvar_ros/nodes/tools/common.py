"""What every tool shares: a hidden helper node, discovery, names and "did you mean"."""

from __future__ import annotations

import difflib
import os
import time
from collections.abc import Callable, Iterable
from typing import Any


class ToolError(Exception):
    """A tool cannot do what it was asked (unknown node or topic, no answer); exit `code`."""

    def __init__(self, message: str, code: int = 1):
        super().__init__(message)
        self.code = code


def full_name(ns: str, name: str) -> str:
    """Return `name` resolved in namespace `ns` ('/exp1' + 'learner' -> '/exp1/learner')."""
    if name.startswith('/'):
        return name
    return f'{ns.rstrip("/")}/{name}'


def is_hidden(name: str) -> bool:
    """Return True for a hidden name: one of its parts starts with '_' (as ros2 hides them)."""
    return any(part.startswith('_') for part in name.split('/') if part)


def did_you_mean(name: str, candidates: Iterable[str]) -> str:
    """Return '; did you mean X or Y?' for the close candidates ('' if none)."""
    known = sorted(set(candidates))
    close = difflib.get_close_matches(name, known, n=3, cutoff=0.6)
    if not close:      # a relative name: compare with the candidates' last parts too
        last = {c.rsplit('/', 1)[-1]: c for c in known}
        close = [last[m] for m in difflib.get_close_matches(name.rsplit('/', 1)[-1], list(last),
                                                            n=3, cutoff=0.6)]
    return f'; did you mean {" or ".join(close)}?' if close else ''


# Seconds a new participant may need to discover a graph on loopback (measured: 0-1.7 s on a
# 2-core host at load 12, more with a full test suite beside it): lists wait this long.
DISCOVERY_S = 3.0


class Session:
    """rclpy and one hidden helper node (`_mixcvar_tool_<pid>`) on a SingleThreadedExecutor.

    DDS stays on the environment's discovery range and domain. `close()` ends both.
    """

    def __init__(self, ns: str = '/'):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.ns = ns
        self.context = rclpy.Context()
        rclpy.init(args=[], context=self.context)
        self.node = rclpy.create_node(f'_mixcvar_tool_{os.getpid()}', context=self.context,
                                      start_parameter_services=False)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def close(self) -> None:
        """Destroy the helper node and shut its context down."""
        self.executor.remove_node(self.node)
        self.node.destroy_node()
        if self.context.ok():
            self.context.try_shutdown()

    def __enter__(self) -> Session:
        """Return the session."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Close the session."""
        self.close()

    def spin_until(self, done: Callable[[], bool], timeout: float) -> bool:
        """Spin until done() or timeout seconds; return done()."""
        deadline = time.monotonic() + timeout
        while not done() and time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)
        return done()

    def spin_for(self, seconds: float) -> None:
        """Spin for a while (messages, discovery)."""
        self.spin_until(lambda: False, seconds)

    def graph(self) -> tuple:
        """Return a snapshot of what discovery shows: nodes, topics and their endpoints."""
        node = self.node
        topics = tuple(sorted((name, tuple(types)) for name, types in
                              node.get_topic_names_and_types()))
        counts = tuple((name, node.count_publishers(name), node.count_subscribers(name))
                       for name, _ in topics)
        return tuple(sorted(self.node_names())), topics, counts

    def settle(self, timeout: float, until: Callable[[], bool] = lambda: True,
               quiet: float = 0.6) -> bool:
        """Spin until until() holds and discovery has shown nothing new for `quiet` seconds.

        Discovery of a graph takes a few hundred milliseconds (seconds on a busy host); a
        fresh process has no daemon that already knows it, as the ros2 CLI has, so the first
        DISCOVERY_S count as unsettled. Returns until() at the end (at most `timeout` s).
        """
        start = time.monotonic()
        deadline = start + timeout
        last, since = None, start
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)
            now, at = self.graph(), time.monotonic()
            if now != last:
                last, since = now, at
            elif until() and at - since >= quiet and at - start >= DISCOVERY_S:
                return True
        return until()

    def node_names(self, include_hidden: bool = False) -> list[str]:
        """Return the full names of the nodes discovery shows (hidden ones on request)."""
        names = [full_name(ns, name) for name, ns in
                 self.node.get_node_names_and_namespaces()]
        return sorted(n for n in names if include_hidden or not is_hidden(n))

    def topic_types(self, include_hidden: bool = False) -> dict[str, list[str]]:
        """Return {topic: [types]} of the topics discovery shows."""
        return {name: list(types) for name, types in self.node.get_topic_names_and_types()
                if include_hidden or not is_hidden(name)}

    def find_node(self, name: str, timeout: float) -> str:
        """Return the full name of a node (relative names in the session's namespace).

        ToolError naming the node, with the close matches, if discovery never shows it.
        """
        target = full_name(self.ns, name)
        self.settle(timeout, until=lambda: target in self.node_names(True), quiet=0.3)
        if target not in self.node_names(True):
            raise ToolError(f'no node {target} (is it running, in this ROS_DOMAIN_ID?)'
                            + did_you_mean(target, self.node_names()))
        return target

    def find_topic(self, name: str, timeout: float) -> tuple[str, list[str]]:
        """Return (full topic name, its types); ToolError with the close matches if unknown."""
        target = full_name(self.ns, name)
        self.settle(timeout, until=lambda: target in self.topic_types(True), quiet=0.3)
        types = self.topic_types(True)
        if target not in types:
            raise ToolError(f'no topic {target} (nothing publishes or subscribes to it)'
                            + did_you_mean(target, self.topic_types()))
        return target, types[target]


def format_value(value: Any) -> str:
    """Return a parameter value as YAML flow text ([32, 32], 0.1, 'maze')."""
    import yaml
    text = yaml.safe_dump(value, default_flow_style=True, width=10**6).strip()
    return text.removesuffix('...').strip()
