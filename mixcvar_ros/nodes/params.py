"""Declaring ExperimentConfig fields as ROS parameters, with descriptors and validation."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from typing import Any, NamedTuple

from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType, SetParametersResult,
)
from rclpy.node import Node
from rclpy.parameter import Parameter

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.experiment import ExperimentConfig, check_value, domain_parameters

FIELDS = {f.name: f for f in dataclasses.fields(ExperimentConfig)}


def field_default(name: str) -> Any:
    """Return the dataclass default of a field."""
    f = FIELDS[name]
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default


def descriptor(name: str, live: bool = True) -> ParameterDescriptor:
    """Return the ParameterDescriptor of a field: description, choices, range, read-only.

    live=False makes it read-only whatever the field says: in a node that reads it once.
    """
    meta = FIELDS[name].metadata
    text = meta['description']
    if 'choices' in meta:
        text += f' (one of: {", ".join(repr(c) for c in meta["choices"])})'
    desc = ParameterDescriptor(name=name, description=text,
                               read_only=bool(meta.get('read_only', False)) or not live)
    if 'min' in meta:
        if FIELDS[name].type == 'int':
            desc.integer_range = [IntegerRange(from_value=int(meta['min']),
                                               to_value=int(meta['max']), step=1)]
        else:
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(meta['min']), to_value=float(meta['max']), step=0.0)]
    return desc


def declare_experiment(node: Node, names: Iterable[str] | None = None,
                       live: bool = False) -> ExperimentConfig:
    """Declare the fields as parameters and return the validated config.

    `experiment` is declared first: its params YAML provides the defaults of the others, so
    `-p experiment:=<domain>` selects a domain while explicit `-p`/--params-file values win.
    Only a node that applies changes while running (the learner) passes live=True; elsewhere
    every field is read-only.
    """
    experiment = node.declare_parameter('experiment', field_default('experiment'),
                                        descriptor('experiment')).value
    check_value('experiment', experiment)
    defaults = domain_parameters(experiment)
    values = {'experiment': experiment}
    for name in (names or FIELDS):
        if name == 'experiment':
            continue
        default = defaults.get(name, field_default(name))
        if FIELDS[name].type == 'float':
            default = float(default)
        values[name] = node.declare_parameter(name, default, descriptor(name, live)).value
    if 'hidden_sizes' in values:
        values['hidden_sizes'] = list(values['hidden_sizes'])
    return ExperimentConfig(**values)


def validate_parameters(parameters: list[Parameter]) -> SetParametersResult:
    """Check new values against the fields' types, ranges and choices (ros2 param set)."""
    for param in parameters:
        if param.name not in FIELDS:
            continue
        value = param.value
        if param.type_ == Parameter.Type.INTEGER_ARRAY:
            value = list(value)
        try:
            check_value(param.name, value)
        except CoreInputError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
    return SetParametersResult(successful=True)


class NodeParam(NamedTuple):
    """A node's own parameter (not an experiment field): what declaring it and --help need."""

    name: str
    default: Any                   # its type is the parameter's; [] for a list of strings
    description: str
    read_only: bool = True
    low: float | None = None       # the range of a number
    high: float | None = None

    def descriptor(self) -> ParameterDescriptor:
        """Return the parameter's descriptor: description, read-only, range."""
        desc = ParameterDescriptor(name=self.name, description=self.description,
                                   read_only=self.read_only)
        if isinstance(self.default, list):
            desc.type = ParameterType.PARAMETER_STRING_ARRAY
        elif self.low is not None and isinstance(self.default, int) \
                and not isinstance(self.default, bool):
            desc.integer_range = [IntegerRange(from_value=int(self.low),
                                               to_value=int(self.high), step=1)]
        elif self.low is not None:
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(self.low), to_value=float(self.high), step=0.0)]
        return desc

    def range_text(self) -> str:
        """Return the range as --help shows it ('' if none)."""
        return '' if self.low is None else range_text(self.low, self.high)


def range_text(low: float, high: float) -> str:
    """Return ' [low, high]' with whole numbers written whole."""
    def number(value: float) -> str:
        return f'{int(value)}' if float(value).is_integer() else f'{value:g}'
    return f' [{number(low)}, {number(high)}]'


def declare_node_params(node: Node, params: Iterable[NodeParam],
                        defaults: dict[str, Any] | None = None) -> dict[str, Any]:
    """Declare a node's own parameters (defaults may replace some); return their values."""
    values = {}
    for param in params:
        default = (defaults or {}).get(param.name, param.default)
        if isinstance(default, list) and not default:
            default = Parameter.Type.STRING_ARRAY     # typed, with no value yet
        value = node.declare_parameter(param.name, default, param.descriptor()).value
        values[param.name] = list(value or []) if isinstance(param.default, list) else value
    return values


# Parameters of every graph node (executor: of the process, declared by its first node).
EXECUTOR = NodeParam('executor', 'single', 'executor of this process: single '
                     '(SingleThreadedExecutor) | events (rclpy.experimental.EventsExecutor)')
PEER_TIMEOUT = NodeParam('peer_timeout', 0.0, 'stop (exit code 3) when a peer node has been '
                         'missing this many seconds; 0 = wait forever', low=0.0, high=86400.0)
