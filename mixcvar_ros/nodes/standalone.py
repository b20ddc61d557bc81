"""What the deploy-side nodes (controller, robot_sim) share, without torch or the experiments.

Their parameters with descriptors and ranges, their --help, a spin loop that ends on
SIGINT / SIGTERM, and their main; these nodes run in the torch-free [deploy] install
(docs/deploy.md).
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import ParameterException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions


class Param(NamedTuple):
    """One parameter of the controller: default (its type), description, range or choices."""

    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()

    def descriptor(self) -> ParameterDescriptor:
        """Return the descriptor: description, range; arrays of numbers accept ints too."""
        text = self.description + (f' (one of: {", ".join(self.choices)})'
                                   if self.choices else '')
        desc = ParameterDescriptor(name=self.name, description=text)
        if self.default == [0.0]:
            desc.dynamic_typing = True      # YAML [1, 2] is an integer array
        elif isinstance(self.default, float) and self.low is not None:
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(self.low), to_value=float(self.high), step=0.0)]
        elif isinstance(self.default, int) and not isinstance(self.default, bool) \
                and self.low is not None:
            desc.integer_range = [IntegerRange(from_value=int(self.low), to_value=int(self.high),
                                               step=1)]
        return desc

    def declared_default(self) -> Any:
        """Return what declare_parameter takes: a value, or a type for an empty array."""
        if self.default == []:
            return Parameter.Type.STRING_ARRAY
        if self.default == [0.0]:
            return None             # not set, any type (see descriptor)
        return self.default


NUMBERS: list[float] = [0.0]       # marks an array of numbers (declared empty)


def help_text(name: str, doc: str, params: Sequence[Param]) -> str:
    """Return --help: the module's summary and every parameter with its default."""
    lines = [f'usage: python -m mixcvar_ros {name} [--ros-args -p NAME:=VALUE ... '
             f'--params-file FILE]', '', doc.strip(), '', 'parameters:']
    for p in params:
        default = '[]' if p.default in ([], NUMBERS) else repr(p.default)
        span = f' [{p.low:.10g}, {p.high:.10g}]' if p.low is not None else ''
        lines.append(f'  {p.name} (default {default}{span}): {p.description}'
                     + (f' (one of: {", ".join(p.choices)})' if p.choices else ''))
    return '\n'.join(lines) + '\n'


def spin_until_signal(node, others: Sequence = (), until=lambda: False) -> None:
    """Spin the node (and others) with a spin_once loop until SIGINT, SIGTERM or until()."""
    stop = []
    previous = {s: signal.signal(s, lambda *_: stop.append(1))
                for s in (signal.SIGINT, signal.SIGTERM)}
    executor = SingleThreadedExecutor(context=node.context)
    for n in (node, *others):
        executor.add_node(n)
    try:
        while not stop and not until() and rclpy.ok(context=node.context):
            executor.spin_once(timeout_sec=0.1)
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        for n in (node, *others):
            executor.remove_node(n)


def standalone_main(name: str, doc: str, params: Sequence[Param], make_node: Callable[[], Node],
                    run: Callable[[Any], int], argv: Sequence[str] | None = None,
                    before_destroy: Callable[[Any], None] = lambda node: None) -> int:
    """Answer --help, or start rclpy, build the node (2 on invalid parameters) and run(node).

    rclpy's own signal handlers stay off, so that SIGINT / SIGTERM end `spin_until_signal`
    and the node's ending (`before_destroy`) still runs.
    """
    argv = list(sys.argv if argv is None else argv)
    if any(a in ('-h', '--help') for a in argv[1:]):
        sys.stdout.write(help_text(name, doc, params))
        return 0
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        try:
            node = make_node()
        except (ValueError, TypeError, ParameterException) as exc:
            sys.stderr.write(f'{name}: cannot start: {exc}\n')
            return 2
        return run(node)
    finally:
        if node is not None:
            before_destroy(node)
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
