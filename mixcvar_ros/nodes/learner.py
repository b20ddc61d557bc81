"""The learner node: trains (pi_adj, w) by CVaR-PG and writes the run directory.

Until the node graph collects episodes over topics, the learner steps its environments
in-process through the ROS-free trainer (core.trainer.LocalTrainer); the node adds ROS
parameters (declared with descriptors, validated, some changeable live), logging and a clean
stop on Ctrl-C / SIGTERM.
"""

from __future__ import annotations

import signal
import sys

import rclpy
from rclpy.exceptions import InvalidParameterTypeException, InvalidParameterValueException
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rclpy.utilities import remove_ros_args

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.experiment import LIVE_PARAMETERS
from mixcvar_ros.core.trainer import LocalTrainer
from mixcvar_ros.nodes.params import FIELDS, declare_experiment, validate_parameters

USAGE = """usage: ros2 run mixcvar_ros learner [--ros-args -p NAME:=VALUE ... | --params-file FILE]

Trains a risk-averse policy with CVaR policy gradient (algorithm mix | cvar_pg | reinforce) on
one of the paper's domains, and writes metrics.csv, checkpoints/*.safetensors and plots/ to the
run directory. -p experiment:=<domain> picks the domain whose params YAML gives the defaults.

parameters:
"""


def usage() -> str:
    """Return the --help text: every parameter with its description."""
    from mixcvar_ros.nodes.params import field_default
    lines = [USAGE]
    for name, f in FIELDS.items():
        flag = '' if name in LIVE_PARAMETERS else ' [read-only]'
        lines.append(f'  {name} (default {field_default(name)!r}){flag}\n'
                     f'      {f.metadata["description"]}')
    return '\n'.join(lines) + '\n'


class LearnerNode(Node):
    """Holds the run's parameters and drives one policy update per `train_step()`."""

    def __init__(self):
        super().__init__('learner')
        self.config = declare_experiment(self)
        self._pending: dict[str, object] = {}
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.trainer = LocalTrainer(self.config, log=self.get_logger().info)
        self.get_logger().info(
            f'{self.config.experiment}: {self.config.algorithm} on {self.config.env_id}, '
            f'N={self.config.batch_size}, alpha={self.config.alpha}, '
            f'{self.config.max_updates} updates -> {self.trainer.run_dir}')

    def _on_set_parameters(self, parameters):
        result = validate_parameters(parameters)
        if result.successful:
            for param in parameters:
                if param.name in LIVE_PARAMETERS:
                    self._pending[param.name] = param.value
        return result

    @property
    def finished(self) -> bool:
        """Return True once the budget of updates is spent."""
        return self.trainer.done

    def train_step(self) -> None:
        """Apply parameter changes made since the last update, then run one update."""
        for name, value in self._pending.items():
            self.trainer.apply_live(name, value)
            self.get_logger().info(f'parameter {name} := {value} applies from update '
                                   f'{self.trainer.updates + 1}')
        self._pending.clear()
        row = self.trainer.step()
        self.get_logger().info(self.trainer.progress_line(row))


def main(args: list[str] | None = None) -> int:
    """Run the learner until max_updates or Ctrl-C / SIGTERM; exit 0 after a clean stop."""
    argv = sys.argv if args is None else args
    if any(a in ('-h', '--help') for a in remove_ros_args(argv)[1:]):
        sys.stdout.write(usage())
        return 0
    stop = {'requested': False}

    def request_stop(signum, frame):
        stop['requested'] = True

    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    previous = {s: signal.signal(s, request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
    node = None
    try:
        try:
            node = LearnerNode()
        except (CoreInputError, InvalidParameterValueException,
                InvalidParameterTypeException) as exc:
            sys.stderr.write(f'learner: invalid parameter: {exc}\n')
            return 2
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        while not (stop['requested'] or node.finished):
            executor.spin_once(timeout_sec=0.0)   # serve parameter requests between updates
            node.train_step()
        run_dir = node.trainer.finish()
        reason = 'stopped by signal' if stop['requested'] else 'budget reached'
        node.get_logger().info(f'{reason} after {node.trainer.updates} updates')
        sys.stdout.write(f'run directory: {run_dir.resolve()}\n')
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)


if __name__ == '__main__':
    sys.exit(main())
