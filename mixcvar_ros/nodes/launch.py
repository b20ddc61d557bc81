"""Running nodes: one per process (`ros2 run mixcvar_ros <node>`) or several on one executor.

rclpy 7.1.6's MultiThreadedExecutor is unusable here (PLATFORM.md), so every process drives a
SingleThreadedExecutor with a spin_once loop; SIGINT/SIGTERM end the loop, and nodes are then
destroyed in order (the rollout closes its store, the learner writes checkpoints and plots).
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable, Sequence

import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from mixcvar_ros.core.errors import CoreInputError

SETUP_ERRORS = (CoreInputError, InvalidParameterValueException, InvalidParameterTypeException,
                ValueError)


class StopFlag:
    """Set by SIGINT / SIGTERM; the spin loop checks it between callbacks."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, object] = {}

    def __enter__(self) -> StopFlag:
        """Install the handlers."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        self.requested = True

    def __exit__(self, *exc: object) -> None:
        """Restore the previous handlers."""
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def wants_help(argv: Sequence[str]) -> bool:
    """Return True if -h/--help is among the non-ROS arguments."""
    return any(a in ('-h', '--help') for a in remove_ros_args(list(argv))[1:])


def help_text(name: str, doc: str, node_cls: type | None = None) -> str:
    """Return the --help text of an executable."""
    return (f'usage: ros2 run mixcvar_ros {name} [--ros-args -p NAME:=VALUE ... '
            f'| --params-file FILE]\n\n{doc.strip()}\n')


def spin(nodes: Sequence[Node], stop: StopFlag,
         until: Callable[[], bool] = lambda: False) -> None:
    """Spin the nodes on one SingleThreadedExecutor until stopped or until() is true."""
    executor = SingleThreadedExecutor()
    for node in nodes:
        executor.add_node(node)
    try:
        while not (stop.requested or until()) and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
    finally:
        for node in nodes:
            executor.remove_node(node)


def run_single(node_cls: type, args: list[str] | None, name: str, doc: str) -> int:
    """Run one node in this process until SIGINT / SIGTERM; 2 on invalid parameters."""
    argv = list(sys.argv if args is None else args)
    if wants_help(argv):
        sys.stdout.write(help_text(name, doc))
        return 0
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        with StopFlag() as stop:
            try:
                node = node_cls()
            except SETUP_ERRORS as exc:
                sys.stderr.write(f'{name}: {exc}\n')
                return 2
            # A node that ends its own work (offline iql, replay) sets `finished`.
            spin([node], stop, until=lambda: bool(getattr(node, 'finished', False)))
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
