"""msg_schemas.notices: the shutdown notice and metrics rows, and malformed ones refused."""

from __future__ import annotations

import json
import math

from std_msgs.msg import String, UInt8MultiArray

from msg_schemas import notices
from msg_schemas.errors import (DTypeError, LayoutError, MessageTypeError, NonFiniteError,
                                PayloadError)
from msg_schemas.records import MetricsRecord, ShutdownNotice
from schema_samples import raises


def test_shutdown_notice_round_trip_and_bad_ones():
    notice = ShutdownNotice('budget reached', 600, 1)
    msg = notices.encode_shutdown(notice)
    assert isinstance(msg, String) and json.loads(msg.data)['reason'] == 'budget reached'
    assert notices.decode_shutdown(msg) == notice
    with raises(PayloadError, 'shutdown: data:'):
        notices.decode_shutdown(String(data='not json'))
    with raises(LayoutError, 'shutdown: data:'):
        notices.decode_shutdown(String(data='{"reason": "x"}'))
    with raises(DTypeError, 'shutdown: reason:'):
        notices.encode_shutdown(ShutdownNotice('', 1))
    with raises(MessageTypeError, 'shutdown: message:'):
        notices.decode_shutdown(UInt8MultiArray())


def test_metrics_round_trip_by_key_and_bad_ones():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    record = MetricsRecord('maze/mix/seed0', {'update': 3, 'cvar_return': -0.1 + -0.2,
                                              'mean_w': float('nan')})
    msg = notices.encode_metrics(record)
    status = msg.status[0]
    assert (status.name, status.hardware_id, status.message) == (
        'mixcvar_ros/metrics', 'maze/mix/seed0', 'update 3')
    assert [(kv.key, kv.value) for kv in status.values] == [
        ('update', '3'), ('cvar_return', repr(-0.1 + -0.2)), ('mean_w', 'nan')]
    back = notices.decode_metrics(msg)
    assert back.source == 'maze/mix/seed0' and back.values['cvar_return'] == -0.1 + -0.2
    assert math.isnan(back.values['mean_w'])
    with raises(DTypeError, 'metrics: values.flag:'):
        notices.encode_metrics(MetricsRecord('x', {'flag': True}))
    with raises(NonFiniteError, 'metrics: values.loss:'):
        notices.encode_metrics(MetricsRecord('x', {'loss': float('inf')}))
    other = DiagnosticArray(status=[DiagnosticStatus(name='motor', values=[
        KeyValue(key='temp', value='hot')])])
    with raises(LayoutError, 'metrics: status:'):
        notices.decode_metrics(other)              # someone else's diagnostics, not a row
    other.status.append(DiagnosticStatus(name='mixcvar_ros/metrics', values=[
        KeyValue(key='update', value='three')]))
    with raises(DTypeError, 'metrics: values.update:'):
        notices.decode_metrics(other)
    with raises(MessageTypeError, 'metrics: message:'):
        notices.decode_metrics(String(data='{}'))
