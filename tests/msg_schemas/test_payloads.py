"""msg_schemas.payloads: episodes and weights as safetensors, and garbage bytes refused."""

from __future__ import annotations

import array
import pickle

import numpy as np
import pytest
from safetensors.numpy import save as st_save
from std_msgs.msg import MultiArrayDimension, UInt8MultiArray

from msg_schemas import payloads
from msg_schemas.errors import (DTypeError, LayoutError, NonFiniteError, PayloadError,
                                SizeMismatchError, ValueRangeError)
from schema_samples import assert_records_equal, make_episode, raises

BATCHES = (1, 5, 64)


@pytest.mark.parametrize('steps', BATCHES)
def test_episode_round_trip(rng, steps):
    record = make_episode(rng, steps)
    msg = payloads.encode_episode(record)
    assert isinstance(msg, UInt8MultiArray) and msg.layout.dim[0].label == 'safetensors'
    got = payloads.decode_episode(msg)
    want = record._replace(info={**record.info, 'noisy_steps': 3})
    assert_records_equal(got, want)
    assert isinstance(got.terminated, bool) and got.observations.dtype == np.float64


def test_weights_round_trip_is_a_checkpoint_blob():
    torch = pytest.importorskip('torch')
    from mixcvar_ros.core.runs.checkpoint import read_info, to_bytes
    blob = to_bytes(torch.nn.Linear(3, 2), 'pi_neutral', version=4)
    msg = payloads.encode_weights(blob)
    assert msg.layout.dim[0].label == 'safetensors' and msg.layout.dim[0].size == len(blob)
    back = payloads.decode_weights(msg)
    assert back == blob
    info, tensors = read_info(back)
    assert info.component == 'pi_neutral' and info.version == 4
    assert sorted(tensors) == ['bias', 'weight']


def episode_msg(blob: bytes) -> UInt8MultiArray:
    """Wrap arbitrary bytes the way an episodes message is laid out."""
    msg = UInt8MultiArray()
    msg.layout.dim = [MultiArrayDimension(label='safetensors', size=len(blob), stride=len(blob))]
    msg.data = array.array('B', blob)
    return msg


def episode_blob(rng: np.random.Generator, drop: str = '', meta_changes: dict | None = None,
                 **tensors: np.ndarray) -> bytes:
    """Return an episode's safetensors bytes with tensors/metadata changed."""
    msg = payloads.encode_episode(make_episode(rng, 5, 3, 2))
    header = payloads.parse_safetensors_header(bytes(msg.data), 'test')
    from safetensors.numpy import load
    arrays = {**load(bytes(msg.data)), **tensors}
    arrays.pop(drop, None)
    meta = {**header['__metadata__'], **(meta_changes or {})}
    return st_save(arrays, metadata={k: v for k, v in meta.items() if v is not None})


@pytest.mark.parametrize('blob, words', [
    (b'', ('too short',)),
    (b'\x00' * 7, ('too short',)),
    (b'\xff' * 64, ('header length',)),
    ((10).to_bytes(8, 'little') + b'not json!!', ('not JSON',)),
    ((4).to_bytes(8, 'little') + b'[1] ', ('not a JSON object',)),
    (pickle.dumps({'observations': [1.0]}), ('header length',)),
])
def test_garbage_bytes_in_episodes_and_weights(blob, words):
    with raises(PayloadError, 'episodes', *words):
        payloads.decode_episode(episode_msg(blob))
    with raises(PayloadError, 'weights', *words):
        payloads.decode_weights(episode_msg(blob))
    with raises(PayloadError, 'weights'):
        payloads.encode_weights(blob)


def test_random_garbage_never_decodes(rng):
    for size in (8, 9, 100, 4096):
        blob = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
        with pytest.raises(PayloadError):
            payloads.decode_episode(episode_msg(blob))


def test_truncated_and_padded_safetensors(rng):
    blob = bytes(payloads.encode_episode(make_episode(rng, 5)).data)
    with raises(PayloadError, 'truncated or padded'):
        payloads.decode_episode(episode_msg(blob[:-8]))
    with raises(PayloadError, 'truncated or padded'):
        payloads.decode_weights(episode_msg(blob + b'\x00'))
    head = int.from_bytes(blob[:8], 'little')
    with raises(PayloadError, 'not JSON'):
        payloads.decode_weights(episode_msg(blob[:8] + b'\xff' + blob[9:8 + head]
                                            + blob[8 + head:]))


def test_safetensors_layout_errors(rng):
    msg = payloads.encode_episode(make_episode(rng, 3))
    msg.layout.dim[0].label = 'bytes'
    with raises(LayoutError, 'episodes: dim[0].label', "'safetensors'"):
        payloads.decode_episode(msg)
    msg = payloads.encode_episode(make_episode(rng, 3))
    msg.layout.dim[0].size += 1
    with raises(SizeMismatchError, 'episodes: dim[0].size'):
        payloads.decode_episode(msg)
    msg = payloads.encode_weights(st_save({'w': np.zeros(3)}))
    msg.layout.dim = []
    with raises(LayoutError, 'weights: layout.dim'):
        payloads.decode_weights(msg)
    with raises(DTypeError, 'weights: blob'):
        payloads.encode_weights('not bytes')


@pytest.mark.parametrize('changes, error, words', [
    ({'drop': 'rewards'}, LayoutError, ('tensors',)),
    ({'extra': np.zeros(2)}, LayoutError, ('tensors',)),
    ({'rewards': np.zeros(5, dtype=np.float32)}, DTypeError, ('rewards', 'F32')),
    ({'actions': np.zeros((4, 2))}, SizeMismatchError, ('actions', 'T = 5')),
    ({'final_observation': np.zeros(4)}, SizeMismatchError, ('final_observation',)),
    ({'observations': np.zeros((5, 3, 1))}, SizeMismatchError, ('observations',)),
    ({'observations': np.zeros((0, 3)), 'actions': np.zeros((0, 2)), 'rewards': np.zeros(0)},
     SizeMismatchError, ('T = 0',)),
    ({'observations': np.full((5, 3), np.nan)}, NonFiniteError, ('observations',)),
    ({'rewards': np.array([0, 1, np.inf, 0, 0.0])}, NonFiniteError, ('rewards', '(2,)')),
    ({'meta_changes': {'schema': 'something/else'}}, PayloadError, ('schema',)),
    ({'meta_changes': {'schema': None}}, PayloadError, ('schema',)),
    ({'meta_changes': {'slot': '1.5'}}, PayloadError, ('__metadata__.slot',)),
    ({'meta_changes': {'slot': '-1'}}, ValueRangeError, ('slot',)),
    ({'meta_changes': {'episode': None}}, PayloadError, ('__metadata__.episode',)),
    ({'meta_changes': {'terminated': 'yes'}}, PayloadError, ('terminated',)),
    ({'meta_changes': {'info': '{broken'}}, PayloadError, ('info', 'not JSON')),
    ({'meta_changes': {'info': '[1, 2]'}}, PayloadError, ('info', 'JSON object')),
])
def test_bad_episode_payloads(rng, changes, error, words):
    changes = dict(changes)
    drop = changes.pop('drop', '')
    meta = changes.pop('meta_changes', None)
    blob = episode_blob(rng, drop=drop, meta_changes=meta, **changes)
    with raises(error, 'episodes', *words):
        payloads.decode_episode(episode_msg(blob))
