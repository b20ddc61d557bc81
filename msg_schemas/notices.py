"""The learner's notices: metrics rows (DiagnosticArray) and the shutdown notice (String).

Layouts: msg_schemas/README.md.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
from std_msgs.msg import String

from msg_schemas.checks import MAX_INT64, int_scalar
from msg_schemas.errors import (DTypeError, LayoutError, MessageTypeError, NonFiniteError,
                                PayloadError)
from msg_schemas.records import MetricsRecord, ShutdownNotice

METRICS_STATUS = 'mixcvar_ros/metrics'


def encode_metrics(record: MetricsRecord) -> Any:
    """Encode a metrics row as a DiagnosticArray of one status whose values are the columns.

    DiagnosticStatus name 'mixcvar_ros/metrics', hardware_id the run (record.source),
    message 'update <n>', one KeyValue per column with the number as text (repr: exact;
    'nan' where the run has no value), which PlotJuggler and rqt plot by key.
    """
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    topic = 'metrics'
    if not isinstance(record.source, str):
        raise DTypeError(topic, 'source', f'must be a str, got {type(record.source).__name__}')
    values = []
    for key, value in record.values.items():
        numeric = isinstance(value, (int, float, np.integer, np.floating))
        if isinstance(value, bool) or not numeric:
            raise DTypeError(topic, f'values.{key}', f'must be a number, got {value!r}')
        if math.isinf(float(value)):
            raise NonFiniteError(topic, f'values.{key}', f'{value!r} (NaN is allowed, not inf)')
        values.append(KeyValue(key=str(key), value=repr(float(value)) if isinstance(
            value, (float, np.floating)) else str(int(value))))
    update = record.values.get('update', '')
    status = DiagnosticStatus(level=DiagnosticStatus.OK, name=METRICS_STATUS,
                              message=f'update {update}', hardware_id=record.source,
                              values=values)
    return DiagnosticArray(status=[status])


def decode_metrics(msg: Any) -> MetricsRecord:
    """Decode and validate a 'metrics' DiagnosticArray."""
    topic = 'metrics'
    statuses = getattr(msg, 'status', None)
    if statuses is None:
        raise MessageTypeError(topic, 'message', f'expected diagnostic_msgs/msg/DiagnosticArray, '
                                                 f'got {type(msg).__name__}')
    ours = [s for s in statuses if getattr(s, 'name', '') == METRICS_STATUS]
    if len(ours) != 1:
        raise LayoutError(topic, 'status', f'{len(ours)} statuses named {METRICS_STATUS!r}, '
                                           f'expected 1')
    values = {}
    for pair in ours[0].values:
        try:
            number = float(pair.value)
        except ValueError:
            raise DTypeError(topic, f'values.{pair.key}', f'{pair.value!r} is not a '
                                                          f'number') from None
        if math.isinf(number):
            raise NonFiniteError(topic, f'values.{pair.key}', f'{pair.value!r}')
        values[pair.key] = number
    return MetricsRecord(ours[0].hardware_id, values)


# ------------------------------------------------------------ the shutdown notice (String)

def encode_shutdown(record: ShutdownNotice) -> String:
    """Encode a ShutdownNotice as a std_msgs/String holding a JSON object."""
    topic = 'shutdown'
    if not isinstance(record.reason, str) or not record.reason:
        raise DTypeError(topic, 'reason', f'must be a non-empty str, got {record.reason!r}')
    update = int_scalar(record.update, topic, 'update', 0, MAX_INT64)
    epoch = int_scalar(record.epoch, topic, 'epoch', 0, MAX_INT64)
    return String(data=json.dumps({'reason': record.reason, 'update': update, 'epoch': epoch}))


def decode_shutdown(msg: Any) -> ShutdownNotice:
    """Decode and validate a 'shutdown' String."""
    topic = 'shutdown'
    data = getattr(msg, 'data', None)
    if not isinstance(data, str):
        raise MessageTypeError(topic, 'message', f'expected std_msgs/msg/String, got '
                                                 f'{type(msg).__name__}')
    try:
        fields = json.loads(data)
    except (TypeError, ValueError) as exc:
        raise PayloadError(topic, 'data', f'is not JSON: {exc}') from None
    if not isinstance(fields, dict) or sorted(fields) != ['epoch', 'reason', 'update']:
        raise LayoutError(topic, 'data', f'{data!r}, expected a JSON object with reason, '
                                         f'update and epoch')
    if not isinstance(fields['reason'], str) or not fields['reason']:
        raise DTypeError(topic, 'reason', f'must be a non-empty string, got {fields["reason"]!r}')
    return ShutdownNotice(fields['reason'],
                          int_scalar(fields['update'], topic, 'update', 0, MAX_INT64),
                          int_scalar(fields['epoch'], topic, 'epoch', 0, MAX_INT64))
