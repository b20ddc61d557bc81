"""MultiArray CDR without rclpy: the table encoders (rclpy's bytes, padding zeroed), the parser."""

from __future__ import annotations

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import get_typestore, Stores
from std_msgs.msg import Float64MultiArray

from msg_schemas.cdr import parse_float64_multiarray
from msg_schemas import codec
from msg_schemas.codec import NonFiniteError, ValueRangeError
from msg_schemas.records import INFO_FIELDS, ActionBatch, RewardBatch, StateBatch


def records(batch: int, width: int, rng: np.random.Generator) -> dict[str, tuple]:
    """Return one record per table topic."""
    active = rng.random(batch) < 0.7
    info = np.full((batch, len(INFO_FIELDS)), np.nan)
    info[:, 1] = rng.normal(size=batch)
    return {
        'state': StateBatch(3, active, np.arange(batch), np.arange(batch) * 2,
                            np.where(active, 4, -1), -1, rng.normal(size=(batch, width))),
        'action': ActionBatch(3, np.where(active, 4, -1), 2, rng.normal(size=(batch, width))),
        'reward': RewardBatch(3, active, np.where(active, rng.normal(size=batch), 0.0),
                              np.zeros(batch, bool), active & (rng.random(batch) < 0.3),
                              rng.normal(size=(batch, width)), info),
    }


def padding_zeroed(rclpy_bytes: bytes, ours: bytes) -> bool:
    """Return True if the two differ only where ours holds zero padding before the data."""
    _, start = parse_float64_multiarray(ours, 0, len(ours))
    return len(rclpy_bytes) == len(ours) and rclpy_bytes[start:] == ours[start:] and all(
        a == b or b == 0 for a, b in zip(rclpy_bytes[:start], ours[:start]))


@pytest.mark.parametrize('batch', [1, 2, 3, 16, 64])
@pytest.mark.parametrize('width', [1, 4, 11, 17, 18, 27])
def test_cdr_encoders_match_rclpy(batch, width):
    rng = np.random.default_rng(batch * 100 + width)
    for topic, record in records(batch, width, rng).items():
        ours = codec.CDR_ENCODERS[topic](record)
        theirs = serialize_message(codec.ENCODERS[topic](record))
        assert padding_zeroed(theirs, ours), topic
        # rclpy, rosbags and the numpy parser all read our bytes back to the record.
        for msg in (deserialize_message(ours, Float64MultiArray),
                    get_typestore(Stores.ROS2_JAZZY).deserialize_cdr(ours, 'std_msgs/msg/'
                                                                     'Float64MultiArray'),
                    parse_float64_multiarray(ours, 0, len(ours))[0]):
            got = codec.DECODERS[topic](msg)
            for a, b in zip(got, record):
                np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_cdr_encoders_check_like_the_message_encoders():
    rng = np.random.default_rng(0)
    recs = records(4, 3, rng)
    bad_obs = recs['state'].obs.copy()
    bad_obs[1, 2] = np.inf
    with pytest.raises(NonFiniteError, match='obs'):
        codec.encode_state_cdr(recs['state']._replace(obs=bad_obs))
    with pytest.raises(ValueRangeError, match='seq'):
        codec.encode_action_cdr(recs['action']._replace(seq=-1))
    idle_reward = recs['reward']._replace(stepped=np.zeros(4, bool), reward=np.ones(4))
    with pytest.raises(ValueRangeError, match='did not step'):
        codec.encode_reward_cdr(idle_reward)


def test_truncated_cdr_is_a_value_error():
    record = records(2, 3, np.random.default_rng(1))['state']
    data = codec.encode_state_cdr(record)
    with pytest.raises(ValueError):
        parse_float64_multiarray(data[:40], 0, 40)


@pytest.mark.parametrize('topic', ['state', 'action', 'reward'])
def test_trusted_encoders_make_the_bytes_of_the_checked_ones(topic):
    """In-process records skip the checks; the bytes recorded and sent stay the same."""
    rng = np.random.default_rng(7)
    for batch, width in ((1, 1), (5, 3), (16, 27)):
        record = records(batch, width, rng)[topic]
        assert codec.TRUSTED_CDR_ENCODERS[topic](record) == codec.CDR_ENCODERS[topic](record)


def test_cdr_parser_matches_rclpy():
    rng = np.random.default_rng(5)
    recs = records(5, 7, rng)
    recs['action'] = records(5, 3, rng)['action']
    cdrs = [serialize_message(codec.ENCODERS[topic](record)) for topic, record in recs.items()]
    for cdr in cdrs:
        for pad in range(8):                         # any alignment in the chunk
            buf = b'\xab' * pad + cdr + b'\xcd' * 3
            msg, position = parse_float64_multiarray(buf, pad, pad + len(cdr))
            ref = deserialize_message(cdr, Float64MultiArray)
            assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [
                (d.label, d.size, d.stride) for d in ref.layout.dim]
            assert msg.layout.data_offset == ref.layout.data_offset
            assert np.array_equal(msg.data, np.frombuffer(ref.data, np.float64), equal_nan=True)
            assert buf[position:position + 8] == np.float64(ref.data[0]).tobytes()
    with pytest.raises(ValueError, match='cut off|runs past'):
        parse_float64_multiarray(cdrs[0], 0, len(cdrs[0]) - 9)
