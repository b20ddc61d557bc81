"""Encode, decode and validate every record as a std_msgs message (see README.md for layouts).

Each `encode_X(record)` validates the record and returns a new std_msgs message; each
`decode_X(msg)` validates everything about the message and returns the record, or raises a
`SchemaError` subclass whose text names the topic, the field and what is wrong. The same
checks run on both sides, so an encoder never emits what a decoder would refuse.

Decoders accept rclpy messages and also the duck-typed messages other readers produce
(rosbags, mcap_ros2: `data` as numpy array, list or bytes), so recorded bags decode the same
way. Decoded records own their arrays (nothing aliases the message buffer). The functions live
by message kind (tables, requests, payloads, notices); this module gathers them by topic.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from msg_schemas.errors import (DTypeError, LayoutError, MessageTypeError, NonFiniteError,
                                NotIntegralError, PayloadError, SchemaError, SizeMismatchError,
                                ValueRangeError)
from msg_schemas.notices import decode_metrics, decode_shutdown, encode_metrics, encode_shutdown
from msg_schemas.payloads import decode_episode, decode_weights, encode_episode, encode_weights
from msg_schemas.requests import (decode_collect, decode_iql_request, encode_collect,
                                  encode_iql_request)
from msg_schemas.tables import (decode_action, decode_reward, decode_state, encode_action,
                                encode_action_cdr, encode_reward, encode_reward_cdr,
                                encode_state, encode_state_cdr, field_label, trusted_action_cdr,
                                trusted_reward_cdr, trusted_state_cdr)

__all__ = [
    'SchemaError', 'MessageTypeError', 'LayoutError', 'SizeMismatchError', 'DTypeError',
    'NonFiniteError', 'NotIntegralError', 'ValueRangeError', 'PayloadError',
    'encode_state', 'decode_state', 'encode_action', 'decode_action', 'encode_reward',
    'decode_reward', 'encode_state_cdr', 'encode_action_cdr', 'encode_reward_cdr',
    'encode_collect', 'decode_collect', 'encode_iql_request', 'decode_iql_request',
    'encode_episode', 'decode_episode', 'encode_weights', 'decode_weights',
    'encode_metrics', 'decode_metrics', 'encode_shutdown', 'decode_shutdown', 'field_label',
    'ENCODERS', 'CDR_ENCODERS', 'TRUSTED_CDR_ENCODERS', 'DECODERS',
]

ENCODERS: dict[str, Callable[[Any], Any]] = {
    'state': encode_state, 'action': encode_action, 'reward': encode_reward,
    'collect': encode_collect, 'episodes': encode_episode, 'iql_request': encode_iql_request,
    'weights/policy': encode_weights, 'weights/pi_neutral': encode_weights,
    'shutdown': encode_shutdown, 'metrics': encode_metrics,
}
# The per-step table topics, encoded straight to serialized CDR (what a publisher sends).
CDR_ENCODERS: dict[str, Callable[[Any], bytes]] = {
    'state': encode_state_cdr, 'action': encode_action_cdr, 'reward': encode_reward_cdr,
}
# The table topics' CDR bytes of a record our own node made, without the checks (they ran
# where it was made; the nodes' RecordIO verifies them in debug mode).
TRUSTED_CDR_ENCODERS: dict[str, Callable[[Any], bytes]] = {
    'state': trusted_state_cdr, 'action': trusted_action_cdr, 'reward': trusted_reward_cdr,
}
DECODERS: dict[str, Callable[[Any], Any]] = {
    'state': decode_state, 'action': decode_action, 'reward': decode_reward,
    'collect': decode_collect, 'episodes': decode_episode, 'iql_request': decode_iql_request,
    'weights/policy': decode_weights, 'weights/pi_neutral': decode_weights,
    'shutdown': decode_shutdown, 'metrics': decode_metrics,
}
