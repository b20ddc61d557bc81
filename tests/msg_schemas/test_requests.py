"""msg_schemas.requests: collect and iql_request round trips, old layouts, contexts, errors."""

from __future__ import annotations

import array

import numpy as np
import pytest
from std_msgs.msg import Int64MultiArray

from msg_schemas import requests
from msg_schemas.errors import DTypeError, LayoutError, SizeMismatchError, ValueRangeError
from msg_schemas.records import CollectRequest, IQLRequest
from schema_samples import raises

BATCHES = (1, 5, 64)


@pytest.mark.parametrize('batch', BATCHES)
def test_requests_round_trip(rng, batch):
    collect = CollectRequest(int(rng.integers(0, 10 ** 12)), int(rng.integers(-1, 9)),
                             int(rng.integers(-1, 9)), batch)
    msg = requests.encode_collect(collect)
    assert isinstance(msg, Int64MultiArray)
    assert requests.decode_collect(msg) == collect
    iql = IQLRequest(update=batch, episodes=batch * 10, neutral_version=batch + 1)
    assert requests.decode_iql_request(requests.encode_iql_request(iql)) == iql


def test_bad_requests():
    msg = requests.encode_collect(CollectRequest(1, 2, 3, 4))
    msg.data = array.array('q', [1, 2, 3, 0, 0, 0])
    with raises(ValueRangeError, 'collect: episodes:'):
        requests.decode_collect(msg)
    msg.data = array.array('q', [1, 2, 3, 4, 0, 2])
    with raises(ValueRangeError, 'collect: checkpoint:'):
        requests.decode_collect(msg)
    msg.data = array.array('q', [1, 2, 3, 4, 5])
    with raises(SizeMismatchError, 'collect: data:', '5 values'):
        requests.decode_collect(msg)
    msg = requests.encode_collect(CollectRequest(1, 2, 3, 4))
    msg.layout.dim[0].label = 'id,version,neutral_version,episodes'
    with raises(LayoutError, 'collect: dim[0].label'):
        requests.decode_collect(msg)
    msg = requests.encode_iql_request(IQLRequest(1, 2, 3))
    msg.layout.dim[0].size = 3
    with raises(SizeMismatchError, 'iql_request: dim[0].size'):
        requests.decode_iql_request(msg)
    with raises(ValueRangeError, 'iql_request: neutral_version'):
        requests.encode_iql_request(IQLRequest(1, 2, -1))
    with raises(DTypeError, 'collect: episodes:', 'float'):
        requests.encode_collect(CollectRequest(1, 2, 3, 4.0))


def test_requests_of_the_older_layout_decode_with_epoch_0():
    """Bags recorded before epochs existed hold 4-field collects and 3-field iql requests."""
    msg = requests.encode_collect(CollectRequest(7, 2, 1, 50, epoch=3, checkpoint=1))
    assert msg.layout.dim[0].label == ('request_id,version,neutral_version,episodes,epoch,'
                                       'checkpoint')
    assert requests.decode_collect(msg) == CollectRequest(7, 2, 1, 50, 3, 1)
    msg.layout.dim[0].label = 'request_id,version,neutral_version,episodes'
    msg.layout.dim[0].size = msg.layout.dim[0].stride = 4
    msg.data = array.array('q', [7, 2, 1, 50])
    assert requests.decode_collect(msg) == CollectRequest(7, 2, 1, 50, 0, 0)
    old = requests.encode_iql_request(IQLRequest(4, 200, 2))
    old.layout.dim[0].label = 'update,episodes,neutral_version'
    old.layout.dim[0].size = old.layout.dim[0].stride = 3
    old.data = array.array('q', [4, 200, 2])
    assert requests.decode_iql_request(old) == IQLRequest(4, 200, 2, 0)
    msg.layout.dim[0].label = 'request_id,version'        # no layout has only two fields
    msg.layout.dim[0].size = msg.layout.dim[0].stride = 2
    msg.data = array.array('q', [7, 2])
    with raises(LayoutError, 'collect: dim[0].label'):
        requests.decode_collect(msg)


def contexts_of(rng: np.random.Generator, episodes: int) -> np.ndarray:
    """Return valid collect contexts: leader probabilities in parts per 1e9, tag, length."""
    from msg_schemas.records import CONTEXT_SCALE
    parts = rng.multinomial(CONTEXT_SCALE, [0.35, 0.3, 0.248, 0.002, 0.1], size=episodes)
    tags = rng.integers(0, 2, (episodes, 1))
    lengths = rng.integers(0, 300, (episodes, 1)) * 100
    return np.hstack([parts, tags, lengths]).astype(np.int64)


def test_collect_contexts_round_trip_and_the_label_names_them(rng):
    record = CollectRequest(7, 3, -1, 5, epoch=1, contexts=contexts_of(rng, 5))
    msg = requests.encode_collect(record)
    assert [d.label for d in msg.layout.dim] == [
        'request_id,version,neutral_version,episodes,epoch,checkpoint',
        'context|p_nothing,p_accelerate,p_decelerate,p_hard_brake,p_turn,tag,episode_len_ms']
    got = requests.decode_collect(msg)
    assert got[:6] == record[:6]
    np.testing.assert_array_equal(got.contexts, record.contexts)
    assert got.contexts.dtype == np.int64
    plain = requests.decode_collect(requests.encode_collect(record._replace(contexts=None)))
    assert plain.contexts is None


@pytest.mark.parametrize('change, error, words', [
    (lambda c: c[:4], SizeMismatchError, 'one row of'),
    (lambda c: c.astype(np.float64), DTypeError, 'must be integers'),
    (lambda c: np.where(np.arange(7) == 0, -c, c), ValueRangeError, 'is negative'),
    (lambda c: c * np.array([2, 1, 1, 1, 1, 1, 1]), ValueRangeError, 'sum to'),
    (lambda c: c + np.array([0, 0, 0, 0, 0, 2 ** 31, 0]), ValueRangeError, 'tag'),
    (lambda c: c + np.array([0, 0, 0, 0, 0, 0, 50]), ValueRangeError, 'multiple of 100'),
])
def test_malformed_contexts_are_refused_naming_what_is_wrong(rng, change, error, words):
    record = CollectRequest(7, 3, -1, 5, contexts=change(contexts_of(rng, 5)))
    with pytest.raises(error, match=words):
        requests.encode_collect(record)


def test_malformed_context_messages_are_refused(rng):
    msg = requests.encode_collect(CollectRequest(7, 3, -1, 5, contexts=contexts_of(rng, 5)))
    wrong_label = Int64MultiArray(layout=msg.layout, data=msg.data)
    wrong_label.layout.dim[1].label = 'context|p'
    with pytest.raises(LayoutError, match='dim\\[1\\].label'):
        requests.decode_collect(wrong_label)
    short = requests.encode_collect(CollectRequest(7, 3, -1, 5, contexts=contexts_of(rng, 5)))
    short.data = short.data[:-1]
    with pytest.raises(SizeMismatchError, match='values'):
        requests.decode_collect(short)
    rows = requests.encode_collect(CollectRequest(7, 3, -1, 5, contexts=contexts_of(rng, 5)))
    rows.layout.dim[1].size = 4                     # 4 contexts for 5 episodes
    rows.data = rows.data[:-7]
    with pytest.raises(SizeMismatchError, match='one row of'):
        requests.decode_collect(rows)
