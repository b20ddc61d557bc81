"""Any ROS message as plain data: its type by name, its fields as dicts, JSON or ros2's YAML.

rosidl_runtime_py (what `ros2 topic echo` uses) is no wheel in the registries; the generated
Python classes describe themselves (`get_fields_and_field_types()`), which is all it reads. So
every message type whose Python package is installed (std_msgs, geometry_msgs, sensor_msgs,
nav_msgs, ..., any of a colcon workspace) is shown, ours or not.
"""

from __future__ import annotations

import array
import importlib
import math
from collections.abc import Mapping
from typing import Any

import numpy as np

# Arrays and strings longer than this are cut (as `ros2 topic echo` does, --full-length not).
TRUNCATE_LENGTH = 128


class UnknownTypeError(ValueError):
    """A message type whose Python package is not installed, or a malformed type name."""


def message_class(type_name: str) -> type:
    """Return the Python class of 'pkg/msg/Type' (also 'pkg/Type'); UnknownTypeError if none."""
    parts = type_name.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or not all(parts):
        raise UnknownTypeError(f'{type_name!r} is not a message type name (pkg/msg/Type)')
    package, kind, name = parts
    try:
        cls = getattr(importlib.import_module(f'{package}.{kind}'), name)
    except (ImportError, AttributeError):
        raise UnknownTypeError(f'the message type {type_name} is not installed here (its '
                               f'Python package {package} is missing)') from None
    if not hasattr(type(cls), '__import_type_support__'):
        raise UnknownTypeError(f'{type_name!r} is not a ROS message class')
    return cls


def to_data(msg: Any, truncate: int | None = TRUNCATE_LENGTH, arrays: bool = True,
            strings: bool = True) -> Any:
    """Return a message (or field value) as dicts, lists, numbers and strings.

    Sequences and strings longer than `truncate` keep their first `truncate` items and end
    with '...' (None: everything); arrays=False / strings=False leave those fields out
    (ros2's --no-arr / --no-str).
    """
    if hasattr(msg, 'get_fields_and_field_types'):
        out = {}
        for field, kind in msg.get_fields_and_field_types().items():
            is_array = '[' in kind or kind.startswith('sequence<')
            if (not arrays and is_array) or (not strings and 'string' in kind
                                             and not is_array):
                continue
            value = getattr(msg, field)
            if kind in ('octet', 'byte') and isinstance(value, bytes) and len(value) == 1:
                value = value[0]           # one byte (a DiagnosticStatus level): its number
            out[field] = to_data(value, truncate, arrays, strings)
        return out
    if isinstance(msg, (array.array, np.ndarray, list, tuple)):
        items = list(msg) if not isinstance(msg, np.ndarray) else msg.tolist()
        cut = truncate is not None and len(items) > truncate
        kept = items[:truncate] if cut else items
        values = [to_data(v, truncate, arrays, strings) for v in kept]
        return values + ['...'] if cut else values
    if isinstance(msg, bytes):
        values = list(msg)
        return values[:truncate] + ['...'] if truncate is not None and len(values) > truncate \
            else values
    if isinstance(msg, str):
        return msg[:truncate] + '...' if truncate is not None and len(msg) > truncate else msg
    if isinstance(msg, np.generic):
        return msg.item()
    return msg


def json_safe(value: Any) -> Any:
    """Return value with NaN and infinities as None: strict JSON has no such numbers."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    return value


def to_json(data: Any) -> str:
    """Return one line of strict JSON (NaN and infinities as null)."""
    import json
    return json.dumps(json_safe(data), allow_nan=False, default=str)


def to_yaml(data: Any) -> str:
    """Return data as `ros2 topic echo` prints a message: block YAML, then '---'."""
    import yaml
    return yaml.safe_dump(data, default_flow_style=False, sort_keys=False, width=10**6) + '---'
