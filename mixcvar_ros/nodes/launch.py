"""Running nodes: one primary node per process, with the nodes it hosts, on one executor.

`run_node` is every executable's `main` (`ros2 run mixcvar_ros <node>`). Each process drives
one executor (`executor`: `single` or `events`) with a spin_once loop, as rclpy's
MultiThreadedExecutor is unusable here (docs/performance.md); SIGINT/SIGTERM end the loop, the
primary node concludes (checkpoints, then plots) and the nodes are destroyed in order; a second
signal exits at once. Torch gets `MIXCVAR_TORCH_THREADS` intra-op threads (default 1).
"""

from __future__ import annotations

import os
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import rclpy
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from mixcvar_ros.core.process import limit_torch_threads
from mixcvar_ros.nodes.bus import disable_local_delivery, local_bus
from mixcvar_ros.nodes.exits import (EXIT_CANNOT_START, EXIT_FAILED, SETUP_ERRORS, Stop,
                                     stop_requested)
from mixcvar_ros.nodes.params import EXECUTOR, declare_node_params


EXECUTORS = ('single', 'events')


def declare_executor(node: Node) -> str:
    """Declare (once) and return the node's read-only `executor` parameter, checked."""
    if not node.has_parameter('executor'):
        declare_node_params(node, [EXECUTOR])
    kind = node.get_parameter('executor').value
    if kind not in EXECUTORS:
        raise ValueError(f'executor must be one of {EXECUTORS}, got {kind!r}')
    return kind


def make_executor(kind: str, context: rclpy.Context | None = None) -> Executor:
    """Return a new executor of a kind in EXECUTORS (on the default context unless given)."""
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor(context=context)
    if kind == 'single':
        return SingleThreadedExecutor(context=context)
    raise ValueError(f'executor must be one of {EXECUTORS}, got {kind!r}')


class StopFlag:
    """Set by SIGINT / SIGTERM; the spin loop checks it between callbacks.

    The first signal asks the process to stop: the loop ends within one callback, what a
    resume needs is written, then plots and metadata. A second signal ends the process at
    once, skipping what is left of that: the first one puts both signals back to the OS
    default, which needs no Python code to run (a busy interpreter would merge two pending
    signals into one). `signalled()` tells long work outside the spin loop to stop.
    """

    current: StopFlag | None = None      # the flag of this process's run_node, if any

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, object] = {}

    def __enter__(self) -> StopFlag:
        """Install the handlers."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        StopFlag.current = self
        return self

    def _handle(self, signum, frame) -> None:
        self.requested = True
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_DFL)
        os.write(2, f'{signal.Signals(signum).name}: stopping (a second signal exits at '
                    f'once)\n'.encode())

    def __exit__(self, *exc: object) -> None:
        """Restore the previous handlers."""
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        StopFlag.current = None


def signalled() -> bool:
    """Return True once SIGINT or SIGTERM asked this process's run_node to stop."""
    return StopFlag.current is not None and StopFlag.current.requested


def wants_help(argv: Sequence[str]) -> bool:
    """Return True if -h/--help is among the arguments (also after --ros-args)."""
    return any(a in ('-h', '--help') for a in list(argv)[1:])


def spin(nodes: Sequence[Node], stop: StopFlag,
         until: Callable[[], bool] = lambda: False, executor: str | None = None) -> None:
    """Spin the nodes on one executor until stopped, until() is true or a node sets `stop`.

    The executor kind is `executor`, else the first node's `executor` parameter.
    """
    kind = executor if executor is not None else declare_executor(nodes[0])
    runner = make_executor(kind)
    for node in nodes:
        runner.add_node(node)
    bus = local_bus(nodes[0].context)
    if bus is not None:
        bus.restart()       # what was published before this executor spun
    try:
        while not (stop.requested or until() or stop_requested(nodes)) and rclpy.ok():
            try:
                runner.spin_once(timeout_sec=0.1)
            except OSError as exc:      # a write error that no node handled: stop cleanly
                nodes[0].get_logger().error(f'stopping: {exc}')
                nodes[0].stop = Stop(f'error: {exc}', EXIT_FAILED)
    finally:
        for node in nodes:
            runner.remove_node(node)
        if kind == 'events':
            runner.shutdown()


class MemoryTrace:
    """With MIXCVAR_TRACEMALLOC=<file>: what grew between a warm-up snapshot and the end.

    A diagnosis aid for soaks (bench/soak.py --tracemalloc): tracemalloc runs from the start,
    a first snapshot is taken after MIXCVAR_TRACEMALLOC_WARMUP seconds (default 60), and at
    the end the 25 allocation sites that grew most since then are written to the file.
    """

    def __init__(self) -> None:
        self.path = os.environ.get('MIXCVAR_TRACEMALLOC', '')
        self.first = None
        if not self.path:
            return
        import threading
        import tracemalloc

        tracemalloc.start(8)
        warmup = float(os.environ.get('MIXCVAR_TRACEMALLOC_WARMUP', '60'))
        self._timer = threading.Timer(warmup, self._baseline)
        self._timer.daemon = True
        self._timer.start()

    def _baseline(self) -> None:
        import tracemalloc
        self.first = tracemalloc.take_snapshot()

    def finish(self) -> None:
        """Write the allocation sites that grew since the warm-up snapshot."""
        if not self.path:
            return
        import tracemalloc
        self._timer.cancel()
        last = tracemalloc.take_snapshot()
        lines = []
        if self.first is not None:
            for stat in last.compare_to(self.first, 'traceback')[:25]:
                lines.append(f'{stat.size_diff / 2**20:+.2f} MiB ({stat.count_diff:+d} '
                             f'blocks), now {stat.size / 2**20:.2f} MiB')
                lines += [f'    {frame}' for frame in stat.traceback.format()]
        Path(self.path).write_text('\n'.join(lines) + '\n')


def run_node(node_cls: type, args: list[str] | None, name: str, doc: str) -> int:
    """Run a primary node, and the nodes it hosts, until it is done or SIGINT / SIGTERM.

    Returns the exit code: 2 for invalid arguments or parameters ("<name>: cannot start:
    ..."), else that of the Stop a node set, else 0. Steps the primary node may define:
    `host_nodes()` (create the nodes it hosts), `start()` (once they exist), `finished`
    (it ended its own work), `wind_down(spin_until)` (after the spin loop: let what is in
    flight arrive) and `conclude(ended, signalled)` (say how the run ended; return the code).
    """
    from mixcvar_ros.nodes.cli import check_command_line, help_text

    argv = list(sys.argv if args is None else args)
    if wants_help(argv):
        sys.stdout.write(help_text(name, doc, argv))
        return 0
    try:
        limit_torch_threads()
        argv = check_command_line(name, argv)
    except ValueError as exc:
        sys.stderr.write(f'{name}: cannot start: {exc}\n')
        return EXIT_CANNOT_START
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    node, hosted = None, []
    memory = MemoryTrace()
    # The handlers stay until the end: a second signal while the run concludes (plots) or
    # the nodes close (the store's footer) exits at once.
    with StopFlag() as stop:
        try:
            try:
                node = node_cls()
                kind = declare_executor(node)
                hosted = node.host_nodes() if hasattr(node, 'host_nodes') else []
            except SETUP_ERRORS as exc:
                sys.stderr.write(f'{name}: cannot start: {exc}\n')
                return EXIT_CANNOT_START
            nodes = [node, *hosted]
            if hasattr(node, 'start'):
                node.start()
            spin(nodes, stop, until=lambda: bool(getattr(node, 'finished', False)),
                 executor=kind)
            if hasattr(node, 'wind_down'):
                node.wind_down(lambda until: spin(nodes, stop, until=until, executor=kind))
            bus = local_bus(node.context)
            if bus is not None and not stop.requested:
                bus.flush()     # what the last callbacks published, for the hosted readers
            ended = stop_requested(nodes)
            if hasattr(node, 'conclude'):
                code = node.conclude(ended, stop.requested)
            elif ended is not None:
                node.get_logger().info(f'stopping: {ended.reason}')
                code = ended.code
            else:
                code = 0
            memory.finish()
            return code
        finally:
            for hosted_node in reversed(hosted):
                hosted_node.destroy_node()
            if node is not None:
                node.destroy_node()
                disable_local_delivery(node.context)
            if rclpy.ok():
                rclpy.shutdown()
