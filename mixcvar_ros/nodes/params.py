"""Declaring ExperimentConfig fields as ROS parameters, with descriptors and validation."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable
from typing import Any

from rcl_interfaces.msg import (
    FloatingPointRange, IntegerRange, ParameterDescriptor, SetParametersResult,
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
