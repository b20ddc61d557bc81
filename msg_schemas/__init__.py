"""How every record of the node graph maps onto common_interfaces messages (no custom .msg).

The records (`msg_schemas.records`) are plain NamedTuples and import without ROS; the
codec (encode/decode/validate) and the QoS profiles need std_msgs / rclpy and are imported
on first use of their names here, so `import msg_schemas.records` stays ROS-free (as do
`msg_schemas.errors`, `msg_schemas.cdr` and `msg_schemas.qos_yaml`).
"""

from __future__ import annotations

import importlib
from typing import Any

from msg_schemas.records import (ActionBatch, CollectRequest, EpisodeRecord, INFO_FIELDS,
                                 IQLRequest, RewardBatch, StateBatch)

_LAZY = {
    'errors': (
        'SchemaError', 'MessageTypeError', 'LayoutError', 'SizeMismatchError', 'DTypeError',
        'NonFiniteError', 'NotIntegralError', 'ValueRangeError', 'PayloadError',
    ),
    'tables': ('encode_state', 'decode_state', 'encode_action', 'decode_action',
               'encode_reward', 'decode_reward', 'field_label'),
    'requests': ('encode_collect', 'decode_collect', 'encode_iql_request', 'decode_iql_request'),
    'payloads': ('encode_episode', 'decode_episode', 'encode_weights', 'decode_weights',
                 'parse_safetensors_header', 'EPISODE_SCHEMA', 'SAFETENSORS_LABEL'),
    'codec': ('ENCODERS', 'DECODERS'),
    'qos': (
        'TOPICS', 'TOPIC_TYPES', 'STEP_QOS', 'LATCHED_QOS', 'EPISODES_QOS', 'qos_for',
        'topic_key', 'type_name', 'offered_qos_yaml',
    ),
}
_WHERE = {name: module for module, names in _LAZY.items() for name in names}

__all__ = ['ActionBatch', 'CollectRequest', 'EpisodeRecord', 'INFO_FIELDS', 'IQLRequest',
           'RewardBatch', 'StateBatch', *_WHERE]


def __getattr__(name: str) -> Any:
    """Import codec / qos names on first use (most need std_msgs and rclpy)."""
    module = _WHERE.get(name)
    if module is None:
        raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
    value = getattr(importlib.import_module(f'{__name__}.{module}'), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    """List the public API, lazy names included."""
    return sorted(set(globals()) | set(__all__))
