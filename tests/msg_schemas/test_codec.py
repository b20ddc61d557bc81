"""msg_schemas.codec: round trips of every record and the specific error for each defect."""

from __future__ import annotations

import array
import json
import math
import pickle
from types import SimpleNamespace

import numpy as np
import pytest
from safetensors.numpy import save as st_save
from std_msgs.msg import (Float64MultiArray, Int64MultiArray, MultiArrayDimension, String,
                          UInt8MultiArray)

from msg_schemas import codec
from msg_schemas.codec import (DTypeError, LayoutError, MessageTypeError, NonFiniteError,
                               NotIntegralError, PayloadError, SchemaError, SizeMismatchError,
                               ValueRangeError)
from msg_schemas.records import (ActionBatch, CollectRequest, EpisodeRecord, INFO_FIELDS,
                                 IQLRequest, MetricsRecord, RewardBatch, ShutdownNotice,
                                 StateBatch)

BATCHES = (1, 5, 64)


def make_state(rng: np.random.Generator, batch: int, obs_dim: int = 17) -> StateBatch:
    """Return a random StateBatch."""
    return StateBatch(seq=int(rng.integers(0, 10 ** 9)), active=rng.random(batch) < 0.6,
                      episode=rng.integers(-1, 10 ** 6, batch), step=rng.integers(0, 500, batch),
                      version=rng.integers(-1, 300, batch),
                      neutral_version=int(rng.integers(-1, 9)),
                      obs=rng.normal(size=(batch, obs_dim)) * 100)


def make_action(rng: np.random.Generator, batch: int, act_dim: int = 6) -> ActionBatch:
    """Return a random ActionBatch."""
    return ActionBatch(seq=int(rng.integers(0, 10 ** 9)), version=rng.integers(-1, 300, batch),
                       neutral_version=int(rng.integers(-1, 9)),
                       actions=rng.normal(size=(batch, act_dim)))


def make_reward(rng: np.random.Generator, batch: int, obs_dim: int = 17) -> RewardBatch:
    """Return a random RewardBatch (idle slots have reward 0, some info is NaN)."""
    stepped = rng.random(batch) < 0.7
    info = rng.normal(size=(batch, len(INFO_FIELDS)))
    info[rng.random(info.shape) < 0.3] = np.nan
    return RewardBatch(seq=int(rng.integers(0, 10 ** 9)), stepped=stepped,
                       reward=np.where(stepped, rng.normal(size=batch) * 50, 0.0),
                       terminated=stepped & (rng.random(batch) < 0.2),
                       truncated=stepped & (rng.random(batch) < 0.1),
                       next_obs=rng.normal(size=(batch, obs_dim)), info=info)


def make_episode(rng: np.random.Generator, steps: int, obs_dim: int = 17,
                 act_dim: int = 6) -> EpisodeRecord:
    """Return a random EpisodeRecord."""
    return EpisodeRecord(slot=int(rng.integers(0, 64)), episode=int(rng.integers(0, 10 ** 6)),
                         version=int(rng.integers(-1, 300)),
                         neutral_version=int(rng.integers(-1, 9)),
                         observations=rng.normal(size=(steps, obs_dim)),
                         actions=rng.normal(size=(steps, act_dim)),
                         rewards=rng.normal(size=steps),
                         final_observation=rng.normal(size=obs_dim),
                         terminated=bool(rng.random() < 0.5),
                         info={'risk_averse': True, 'landing_side': -1, 'final_x': 0.25,
                               'noisy_steps': np.int64(3), 'note': None})


def assert_records_equal(got: tuple, want: tuple) -> None:
    """Assert two records have equal fields (arrays exactly, NaN == NaN)."""
    assert type(got) is type(want)
    for name, a, b in zip(want._fields, got, want):
        if isinstance(b, np.ndarray):
            assert isinstance(a, np.ndarray), name
            np.testing.assert_array_equal(a, b, err_msg=name)
        else:
            assert a == b, name


@pytest.fixture
def rng() -> np.random.Generator:
    """Seeded generator."""
    return np.random.default_rng(1234)


# ----------------------------------------------------------------------------- round trips

@pytest.mark.parametrize('batch', BATCHES)
def test_state_round_trip(rng, batch):
    record = make_state(rng, batch)
    msg = codec.encode_state(record)
    assert isinstance(msg, Float64MultiArray) and msg.data.typecode == 'd'
    got = codec.decode_state(msg)
    assert_records_equal(got, record)
    assert got.active.dtype == np.bool_ and got.obs.dtype == np.float64
    assert got.episode.dtype == got.step.dtype == got.version.dtype == np.int64
    assert got.obs.flags.c_contiguous and got.obs.shape == (batch, 17)


@pytest.mark.parametrize('batch', BATCHES)
@pytest.mark.parametrize('act_dim', (1, 6))
def test_action_round_trip(rng, batch, act_dim):
    record = make_action(rng, batch, act_dim)
    got = codec.decode_action(codec.encode_action(record))
    assert_records_equal(got, record)
    assert got.actions.shape == (batch, act_dim) and got.version.dtype == np.int64


@pytest.mark.parametrize('batch', BATCHES)
def test_reward_round_trip_keeps_nan_info(rng, batch):
    record = make_reward(rng, batch, obs_dim=107)
    got = codec.decode_reward(codec.encode_reward(record))
    assert_records_equal(got, record)
    assert got.stepped.dtype == got.terminated.dtype == got.truncated.dtype == np.bool_
    assert got.info.shape == (batch, len(INFO_FIELDS))


@pytest.mark.parametrize('batch', BATCHES)
def test_requests_round_trip(rng, batch):
    collect = CollectRequest(int(rng.integers(0, 10 ** 12)), int(rng.integers(-1, 9)),
                             int(rng.integers(-1, 9)), batch)
    msg = codec.encode_collect(collect)
    assert isinstance(msg, Int64MultiArray)
    assert codec.decode_collect(msg) == collect
    iql = IQLRequest(update=batch, episodes=batch * 10, neutral_version=batch + 1)
    assert codec.decode_iql_request(codec.encode_iql_request(iql)) == iql


@pytest.mark.parametrize('steps', BATCHES)
def test_episode_round_trip(rng, steps):
    record = make_episode(rng, steps)
    msg = codec.encode_episode(record)
    assert isinstance(msg, UInt8MultiArray) and msg.layout.dim[0].label == 'safetensors'
    got = codec.decode_episode(msg)
    want = record._replace(info={**record.info, 'noisy_steps': 3})
    assert_records_equal(got, want)
    assert isinstance(got.terminated, bool) and got.observations.dtype == np.float64


def test_weights_round_trip_is_a_checkpoint_blob():
    torch = pytest.importorskip('torch')
    from mixcvar_ros.core.runs.checkpoint import read_info, to_bytes
    blob = to_bytes(torch.nn.Linear(3, 2), 'pi_neutral', version=4)
    msg = codec.encode_weights(blob)
    assert msg.layout.dim[0].label == 'safetensors' and msg.layout.dim[0].size == len(blob)
    back = codec.decode_weights(msg)
    assert back == blob
    info, tensors = read_info(back)
    assert info.component == 'pi_neutral' and info.version == 4
    assert sorted(tensors) == ['bias', 'weight']


def test_decoded_arrays_do_not_alias_the_message(rng):
    msg = codec.encode_state(make_state(rng, 4))
    got = codec.decode_state(msg)
    got.obs[:] = 0.0
    assert codec.decode_state(msg).obs.any()


def test_encoders_and_decoders_cover_every_topic():
    from msg_schemas.qos import TOPICS
    assert set(codec.ENCODERS) == set(codec.DECODERS) == set(TOPICS.values())


# ----------------------------------------------------------------------------- malformed

def state_msg(rng: np.random.Generator, batch: int = 3, obs_dim: int = 4) -> Float64MultiArray:
    """Return a valid state message to break."""
    return codec.encode_state(make_state(rng, batch, obs_dim))


def poke(msg: Float64MultiArray, index: int, value: float) -> Float64MultiArray:
    """Set one value of msg.data (index counts from the start of data, header included)."""
    data = np.frombuffer(msg.data, dtype=np.float64).copy()
    data[index] = value
    msg.data = array.array('d', data.tobytes())
    return msg


def row_index(msg: Float64MultiArray, slot: int, column: int) -> int:
    """Return the data index of (slot, column)."""
    return msg.layout.data_offset + slot * msg.layout.dim[1].size + column


def raises(error: type, *words: str):
    """pytest.raises for error whose message contains all the words."""
    class Check:
        def __enter__(self):
            self.ctx = pytest.raises(error)
            self.info = self.ctx.__enter__()
            return self.info

        def __exit__(self, *exc):
            result = self.ctx.__exit__(*exc)
            text = str(self.info.value)
            for word in words:
                assert word in text, f'{word!r} not in {text!r}'
            return result
    return Check()


@pytest.mark.parametrize('label', ['slots', 'batch', ''])
def test_wrong_slot_label(rng, label):
    msg = state_msg(rng)
    msg.layout.dim[0].label = label
    with raises(LayoutError, 'state', 'dim[0].label', "'slot'"):
        codec.decode_state(msg)


@pytest.mark.parametrize('label, words', [
    ('active,episode,step,version,obs[4]', ('no "|"',)),
    ('seq|active,episode,step,version,obs[4]', ('header',)),
    ('seq,neutral_version|active,episode,step,obs[4]', ('fields',)),
    ('seq,neutral_version|active,episode,stp,version,obs[4]', ("'stp'", "'step'")),
    ('seq,neutral_version|active,episode,step,version,obs', ("'obs'", "'obs[k]'")),
    ('seq,neutral_version|active,episode,step,version,obs[0]', ("'obs[0]'",)),
    ('seq,neutral_version|active,episode,step,version[1],obs[4]', ("'version[1]'",)),
])
def test_wrong_field_labels(rng, label, words):
    msg = state_msg(rng)
    msg.layout.dim[1].label = label
    with raises(LayoutError, 'state', 'dim[1].label', *words):
        codec.decode_state(msg)


def test_wrong_dim_count_stride_and_offset(rng):
    msg = state_msg(rng)
    msg.layout.dim = list(msg.layout.dim)[:1]
    with raises(LayoutError, 'layout.dim', 'expected 2'):
        codec.decode_state(msg)
    msg = state_msg(rng)
    msg.layout.dim[0].stride = 7
    with raises(LayoutError, 'stride'):
        codec.decode_state(msg)
    msg = state_msg(rng)
    msg.layout.data_offset = 0
    with raises(LayoutError, 'data_offset', 'seq,neutral_version'):
        codec.decode_state(msg)


def test_sizes_that_do_not_match(rng):
    msg = state_msg(rng, batch=3, obs_dim=4)
    msg.layout.dim[1].size = 9
    with raises(SizeMismatchError, 'dim[1].size', '8 columns'):
        codec.decode_state(msg)
    msg = state_msg(rng, batch=3, obs_dim=4)
    msg.data = msg.data[:-1]
    with raises(SizeMismatchError, 'data', '25 values', '2 + 3 x 8 = 26'):
        codec.decode_state(msg)
    msg = state_msg(rng, batch=3, obs_dim=4)
    msg.layout.dim[0].size, msg.layout.dim[0].stride = 4, 32
    with raises(SizeMismatchError, 'data'):
        codec.decode_state(msg)
    msg = state_msg(rng)
    msg.layout.dim[0].size = msg.layout.dim[0].stride = 0
    with raises(SizeMismatchError, 'dim[0].size', '>= 1'):
        codec.decode_state(msg)


@pytest.mark.parametrize('value', [np.nan, np.inf, -np.inf])
def test_non_finite_obs(rng, value):
    msg = state_msg(rng, batch=3, obs_dim=4)
    poke(msg, row_index(msg, 2, 4 + 1), value)
    with raises(NonFiniteError, 'state', 'obs', 'slot 2', 'column 1'):
        codec.decode_state(msg)


@pytest.mark.parametrize('index, value, error, words', [
    (0, 3.5, NotIntegralError, ('seq', '3.5')),
    (0, -1.0, ValueRangeError, ('seq',)),
    (0, np.nan, NonFiniteError, ('seq',)),
    (0, 2.0 ** 60, ValueRangeError, ('seq',)),
    (1, -2.0, ValueRangeError, ('neutral_version',)),
    (1, 0.25, NotIntegralError, ('neutral_version',)),
])
def test_bad_header_values(rng, index, value, error, words):
    with raises(error, 'state', *words):
        codec.decode_state(poke(state_msg(rng), index, value))


@pytest.mark.parametrize('column, value, error, name', [
    (0, 0.5, ValueRangeError, 'active'),
    (0, 2.0, ValueRangeError, 'active'),
    (0, np.nan, NonFiniteError, 'active'),
    (1, -2.0, ValueRangeError, 'episode'),
    (1, np.inf, NonFiniteError, 'episode'),
    (2, 1.5, NotIntegralError, 'step'),
    (2, -1.0, ValueRangeError, 'step'),
    (3, 0.5, NotIntegralError, 'version'),
])
def test_bad_per_slot_integers(rng, column, value, error, name):
    msg = state_msg(rng)
    poke(msg, row_index(msg, 1, column), value)
    with raises(error, f'state: {name}:', 'slot 1'):
        codec.decode_state(msg)


def test_wrong_message_type_and_dtype(rng):
    with raises(MessageTypeError, 'Int64MultiArray'):
        codec.decode_state(codec.encode_collect(CollectRequest(0, 0, 0, 1)))
    with raises(MessageTypeError, 'UInt8MultiArray'):
        codec.decode_episode(codec.encode_collect(CollectRequest(0, 0, 0, 1)))
    with raises(MessageTypeError, 'layout'):
        codec.decode_state(SimpleNamespace(data=array.array('d')))
    msg = state_msg(rng, batch=1, obs_dim=1)
    duck = SimpleNamespace(layout=msg.layout, data=array.array('f', [0.0] * 7))
    with raises(DTypeError, 'typecode'):
        codec.decode_state(duck)
    duck = SimpleNamespace(layout=msg.layout, data=[True] * 7)
    with raises(DTypeError, 'bool'):
        codec.decode_state(duck)


def test_duck_typed_messages_decode(rng):
    record = make_state(rng, 3)
    msg = codec.encode_state(record)
    for data in (np.frombuffer(msg.data, np.float64).copy(), list(msg.data)):
        assert_records_equal(codec.decode_state(SimpleNamespace(layout=msg.layout, data=data)),
                             record)


def test_bad_actions(rng):
    msg = codec.encode_action(make_action(rng, 3, 2))
    poke(msg, row_index(msg, 0, 2), np.nan)
    with raises(NonFiniteError, 'action: actions:', 'slot 0', 'column 1'):
        codec.decode_action(msg)
    msg = codec.encode_action(make_action(rng, 3, 2))
    poke(msg, row_index(msg, 2, 0), -3.0)
    with raises(ValueRangeError, 'action: version:', 'slot 2'):
        codec.decode_action(msg)
    msg = codec.encode_action(make_action(rng, 3, 2))
    msg.layout.dim[1].label = 'seq,neutral_version|version,action[2]'
    with raises(LayoutError, "'actions[k]'"):
        codec.decode_action(msg)


def test_bad_rewards(rng):
    record = make_reward(rng, 4, obs_dim=3)
    record = record._replace(stepped=np.array([True, False, True, True]),
                             reward=np.array([1.0, 0.0, 2.0, 3.0]))
    width = 4 + 3 + len(INFO_FIELDS)
    msg = poke(codec.encode_reward(record), 1 + 1 * width + 3, 5.0)
    with raises(ValueRangeError, 'reward: reward:', 'slot 1', 'did not step'):
        codec.decode_reward(msg)
    msg = poke(codec.encode_reward(record), 1 + 2 * width + 7 + 1, np.inf)
    with raises(NonFiniteError, 'info.x_position', 'slot 2', 'only NaN'):
        codec.decode_reward(msg)
    msg = poke(codec.encode_reward(record), 1 + 0 * width + 1, 3.0)
    with raises(ValueRangeError, 'terminated', '0 or 1'):
        codec.decode_reward(msg)
    msg = poke(codec.encode_reward(record), 1 + 3 * width + 4, np.nan)
    with raises(NonFiniteError, 'next_obs', 'slot 3'):
        codec.decode_reward(msg)
    msg = poke(codec.encode_reward(record), 1 + 3 * width + 3, np.nan)
    with raises(NonFiniteError, 'reward: reward:', 'slot 3'):
        codec.decode_reward(msg)


def test_bad_requests():
    msg = codec.encode_collect(CollectRequest(1, 2, 3, 4))
    msg.data = array.array('q', [1, 2, 3, 0, 0, 0])
    with raises(ValueRangeError, 'collect: episodes:'):
        codec.decode_collect(msg)
    msg.data = array.array('q', [1, 2, 3, 4, 0, 2])
    with raises(ValueRangeError, 'collect: checkpoint:'):
        codec.decode_collect(msg)
    msg.data = array.array('q', [1, 2, 3, 4, 5])
    with raises(SizeMismatchError, 'collect: data:', '5 values'):
        codec.decode_collect(msg)
    msg = codec.encode_collect(CollectRequest(1, 2, 3, 4))
    msg.layout.dim[0].label = 'id,version,neutral_version,episodes'
    with raises(LayoutError, 'collect: dim[0].label'):
        codec.decode_collect(msg)
    msg = codec.encode_iql_request(IQLRequest(1, 2, 3))
    msg.layout.dim[0].size = 3
    with raises(SizeMismatchError, 'iql_request: dim[0].size'):
        codec.decode_iql_request(msg)
    with raises(ValueRangeError, 'iql_request: neutral_version'):
        codec.encode_iql_request(IQLRequest(1, 2, -1))
    with raises(DTypeError, 'collect: episodes:', 'float'):
        codec.encode_collect(CollectRequest(1, 2, 3, 4.0))


def test_requests_of_the_older_layout_decode_with_epoch_0():
    """Bags recorded before epochs existed hold 4-field collects and 3-field iql requests."""
    msg = codec.encode_collect(CollectRequest(7, 2, 1, 50, epoch=3, checkpoint=1))
    assert msg.layout.dim[0].label == ('request_id,version,neutral_version,episodes,epoch,'
                                       'checkpoint')
    assert codec.decode_collect(msg) == CollectRequest(7, 2, 1, 50, 3, 1)
    msg.layout.dim[0].label = 'request_id,version,neutral_version,episodes'
    msg.layout.dim[0].size = msg.layout.dim[0].stride = 4
    msg.data = array.array('q', [7, 2, 1, 50])
    assert codec.decode_collect(msg) == CollectRequest(7, 2, 1, 50, 0, 0)
    old = codec.encode_iql_request(IQLRequest(4, 200, 2))
    old.layout.dim[0].label = 'update,episodes,neutral_version'
    old.layout.dim[0].size = old.layout.dim[0].stride = 3
    old.data = array.array('q', [4, 200, 2])
    assert codec.decode_iql_request(old) == IQLRequest(4, 200, 2, 0)
    msg.layout.dim[0].label = 'request_id,version'        # no layout has only two fields
    msg.layout.dim[0].size = msg.layout.dim[0].stride = 2
    msg.data = array.array('q', [7, 2])
    with raises(LayoutError, 'collect: dim[0].label'):
        codec.decode_collect(msg)


def test_shutdown_notice_round_trip_and_bad_ones():
    notice = ShutdownNotice('budget reached', 600, 1)
    msg = codec.encode_shutdown(notice)
    assert isinstance(msg, String) and json.loads(msg.data)['reason'] == 'budget reached'
    assert codec.decode_shutdown(msg) == notice
    with raises(PayloadError, 'shutdown: data:'):
        codec.decode_shutdown(String(data='not json'))
    with raises(LayoutError, 'shutdown: data:'):
        codec.decode_shutdown(String(data='{"reason": "x"}'))
    with raises(DTypeError, 'shutdown: reason:'):
        codec.encode_shutdown(ShutdownNotice('', 1))
    with raises(MessageTypeError, 'shutdown: message:'):
        codec.decode_shutdown(UInt8MultiArray())


def test_metrics_round_trip_by_key_and_bad_ones():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    record = MetricsRecord('maze/mix/seed0', {'update': 3, 'cvar_return': -0.1 + -0.2,
                                              'mean_w': float('nan')})
    msg = codec.encode_metrics(record)
    status = msg.status[0]
    assert (status.name, status.hardware_id, status.message) == (
        'mixcvar_ros/metrics', 'maze/mix/seed0', 'update 3')
    assert [(kv.key, kv.value) for kv in status.values] == [
        ('update', '3'), ('cvar_return', repr(-0.1 + -0.2)), ('mean_w', 'nan')]
    back = codec.decode_metrics(msg)
    assert back.source == 'maze/mix/seed0' and back.values['cvar_return'] == -0.1 + -0.2
    assert math.isnan(back.values['mean_w'])
    with raises(DTypeError, 'metrics: values.flag:'):
        codec.encode_metrics(MetricsRecord('x', {'flag': True}))
    with raises(NonFiniteError, 'metrics: values.loss:'):
        codec.encode_metrics(MetricsRecord('x', {'loss': float('inf')}))
    other = DiagnosticArray(status=[DiagnosticStatus(name='motor', values=[
        KeyValue(key='temp', value='hot')])])
    with raises(LayoutError, 'metrics: status:'):
        codec.decode_metrics(other)              # someone else's diagnostics, not a row
    other.status.append(DiagnosticStatus(name='mixcvar_ros/metrics', values=[
        KeyValue(key='update', value='three')]))
    with raises(DTypeError, 'metrics: values.update:'):
        codec.decode_metrics(other)
    with raises(MessageTypeError, 'metrics: message:'):
        codec.decode_metrics(String(data='{}'))


# ----------------------------------------------------------------------------- safetensors

def episode_msg(blob: bytes) -> UInt8MultiArray:
    """Wrap arbitrary bytes the way an episodes message is laid out."""
    msg = UInt8MultiArray()
    msg.layout.dim = [MultiArrayDimension(label='safetensors', size=len(blob), stride=len(blob))]
    msg.data = array.array('B', blob)
    return msg


def episode_blob(rng: np.random.Generator, drop: str = '', meta_changes: dict | None = None,
                 **tensors: np.ndarray) -> bytes:
    """Return an episode's safetensors bytes with tensors/metadata changed."""
    msg = codec.encode_episode(make_episode(rng, 5, 3, 2))
    header = codec.parse_safetensors_header(bytes(msg.data), 'test')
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
        codec.decode_episode(episode_msg(blob))
    with raises(PayloadError, 'weights', *words):
        codec.decode_weights(episode_msg(blob))
    with raises(PayloadError, 'weights'):
        codec.encode_weights(blob)


def test_random_garbage_never_decodes(rng):
    for size in (8, 9, 100, 4096):
        blob = rng.integers(0, 256, size, dtype=np.uint8).tobytes()
        with pytest.raises(PayloadError):
            codec.decode_episode(episode_msg(blob))


def test_truncated_and_padded_safetensors(rng):
    blob = bytes(codec.encode_episode(make_episode(rng, 5)).data)
    with raises(PayloadError, 'truncated or padded'):
        codec.decode_episode(episode_msg(blob[:-8]))
    with raises(PayloadError, 'truncated or padded'):
        codec.decode_weights(episode_msg(blob + b'\x00'))
    head = int.from_bytes(blob[:8], 'little')
    with raises(PayloadError, 'not JSON'):
        codec.decode_weights(episode_msg(blob[:8] + b'\xff' + blob[9:8 + head] + blob[8 + head:]))


def test_safetensors_layout_errors(rng):
    msg = codec.encode_episode(make_episode(rng, 3))
    msg.layout.dim[0].label = 'bytes'
    with raises(LayoutError, 'episodes: dim[0].label', "'safetensors'"):
        codec.decode_episode(msg)
    msg = codec.encode_episode(make_episode(rng, 3))
    msg.layout.dim[0].size += 1
    with raises(SizeMismatchError, 'episodes: dim[0].size'):
        codec.decode_episode(msg)
    msg = codec.encode_weights(st_save({'w': np.zeros(3)}))
    msg.layout.dim = []
    with raises(LayoutError, 'weights: layout.dim'):
        codec.decode_weights(msg)
    with raises(DTypeError, 'weights: blob'):
        codec.encode_weights('not bytes')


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
        codec.decode_episode(episode_msg(blob))


def test_encoders_refuse_what_decoders_refuse(rng):
    record = make_state(rng, 3, 4)
    obs = record.obs.copy()
    obs[1, 2] = np.nan
    with raises(NonFiniteError, 'state: obs:'):
        codec.encode_state(record._replace(obs=obs))
    with raises(SizeMismatchError, 'state: active:', '(3,)'):
        codec.encode_state(record._replace(active=np.ones(4, bool)))
    with raises(DTypeError, 'state: seq:'):
        codec.encode_state(record._replace(seq=1.0))
    with raises(ValueRangeError, 'state: seq:'):
        codec.encode_state(record._replace(seq=-1))
    with raises(NotIntegralError, 'state: step:'):
        codec.encode_state(record._replace(step=np.array([0.0, 1.5, 2.0])))
    with raises(SizeMismatchError, 'state: obs:'):
        codec.encode_state(record._replace(obs=np.zeros((3, 0))))
    with raises(DTypeError, 'state: version:'):
        codec.encode_state(record._replace(version=np.array(['a', 'b', 'c'])))
    reward = make_reward(rng, 3, 4)
    with raises(SizeMismatchError, 'reward: info:'):
        codec.encode_reward(reward._replace(info=np.zeros((3, 3))))
    with raises(ValueRangeError, 'reward: reward:', 'did not step'):
        codec.encode_reward(reward._replace(stepped=np.zeros(3, bool), reward=np.ones(3)))
    episode = make_episode(rng, 4)
    with raises(PayloadError, 'episodes: info:', 'JSON'):
        codec.encode_episode(episode._replace(info={'x': float('nan')}))
    with raises(PayloadError, 'episodes: info:'):
        codec.encode_episode(episode._replace(info={'x': object()}))
    with raises(DTypeError, 'episodes: info:'):
        codec.encode_episode(episode._replace(info=[1]))
    with raises(DTypeError, 'episodes: terminated:'):
        codec.encode_episode(episode._replace(terminated='no'))
    with raises(SizeMismatchError, 'episodes: rewards'):
        codec.encode_episode(episode._replace(rewards=np.zeros(3)))


def test_errors_are_value_errors_that_name_topic_and_field(rng):
    msg = poke(state_msg(rng), 0, 0.5)
    with pytest.raises(ValueError) as info:
        codec.decode_state(msg)
    error = info.value
    assert isinstance(error, SchemaError) and isinstance(error, NotIntegralError)
    assert (error.topic, error.field) == ('state', 'seq')
    again = pickle.loads(pickle.dumps(error))
    assert type(again) is NotIntegralError and str(again) == str(error)


def test_field_label_and_episode_metadata_are_readable(rng):
    assert codec.field_label('state', 17) == \
        'seq,neutral_version|active,episode,step,version,obs[17]'
    assert codec.field_label('action', 1) == 'seq,neutral_version|version,actions[1]'
    assert codec.field_label('reward', 3) == (
        'seq|stepped,terminated,truncated,reward,next_obs[3],info.in_noisy_region,'
        'info.x_position,info.risk_averse,info.landing_side')
    blob = bytes(codec.encode_episode(make_episode(rng, 2)).data)
    meta = codec.parse_safetensors_header(blob)['__metadata__']
    assert meta['schema'] == codec.EPISODE_SCHEMA and meta['terminated'] in ('true', 'false')
    assert json.loads(meta['info'])['noisy_steps'] == 3


def test_an_action_with_drl_lims_k_round_trips_and_stays_optional():
    from rclpy.serialization import deserialize_message
    record = ActionBatch(seq=4, version=np.array([3, -1]), neutral_version=-1,
                         actions=np.array([[2.0], [0.0]]), k=np.array([-12.5, 0.0]))
    msg = codec.encode_action(record)
    assert msg.layout.dim[1].label == 'seq,neutral_version|version,actions[1],k'
    back = codec.decode_action(msg)
    assert back.k.tolist() == [-12.5, 0.0] and back.actions.tolist() == [[2.0], [0.0]]
    trusted = codec.trusted_action_cdr(record)
    assert trusted == codec.encode_action_cdr(record)
    assert codec.decode_action(deserialize_message(trusted, Float64MultiArray)).k.tolist() == \
        [-12.5, 0.0]
    # Without k the label and the record are as before.
    plain = codec.decode_action(codec.encode_action(record._replace(k=None)))
    assert plain.k is None and plain.actions.tolist() == [[2.0], [0.0]]
    with pytest.raises(NonFiniteError, match='k'):
        codec.encode_action(record._replace(k=np.array([np.nan, 0.0])))


# ------------------------------------------------------- per-episode contexts, driving info

def contexts_of(rng: np.random.Generator, episodes: int) -> np.ndarray:
    """Return valid collect contexts: leader probabilities in parts per 1e9, tag, length."""
    from msg_schemas.records import CONTEXT_SCALE
    parts = rng.multinomial(CONTEXT_SCALE, [0.35, 0.3, 0.248, 0.002, 0.1], size=episodes)
    tags = rng.integers(0, 2, (episodes, 1))
    lengths = rng.integers(0, 300, (episodes, 1)) * 100
    return np.hstack([parts, tags, lengths]).astype(np.int64)


def test_collect_contexts_round_trip_and_the_label_names_them(rng):
    record = CollectRequest(7, 3, -1, 5, epoch=1, contexts=contexts_of(rng, 5))
    msg = codec.encode_collect(record)
    assert [d.label for d in msg.layout.dim] == [
        'request_id,version,neutral_version,episodes,epoch,checkpoint',
        'context|p_nothing,p_accelerate,p_decelerate,p_hard_brake,p_turn,tag,episode_len_ms']
    got = codec.decode_collect(msg)
    assert got[:6] == record[:6]
    np.testing.assert_array_equal(got.contexts, record.contexts)
    assert got.contexts.dtype == np.int64
    plain = codec.decode_collect(codec.encode_collect(record._replace(contexts=None)))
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
        codec.encode_collect(record)


def test_malformed_context_messages_are_refused(rng):
    msg = codec.encode_collect(CollectRequest(7, 3, -1, 5, contexts=contexts_of(rng, 5)))
    wrong_label = Int64MultiArray(layout=msg.layout, data=msg.data)
    wrong_label.layout.dim[1].label = 'context|p'
    with pytest.raises(LayoutError, match='dim\\[1\\].label'):
        codec.decode_collect(wrong_label)
    short = codec.encode_collect(CollectRequest(7, 3, -1, 5, contexts=contexts_of(rng, 5)))
    short.data = short.data[:-1]
    with pytest.raises(SizeMismatchError, match='values'):
        codec.decode_collect(short)
    rows = codec.encode_collect(CollectRequest(7, 3, -1, 5, contexts=contexts_of(rng, 5)))
    rows.layout.dim[1].size = 4                     # 4 contexts for 5 episodes
    rows.data = rows.data[:-7]
    with pytest.raises(SizeMismatchError, match='one row of'):
        codec.decode_collect(rows)


def test_reward_info_has_the_base_or_the_driving_layout(rng):
    from msg_schemas.records import BASE_INFO_FIELDS
    full = make_reward(rng, 4)
    base = full._replace(info=full.info[:, :len(BASE_INFO_FIELDS)])
    for record, last in ((full, 'info.dx'), (base, 'info.landing_side')):
        msg = codec.encode_reward(record)
        assert msg.layout.dim[1].label.endswith(last)
        got = codec.decode_reward(msg)
        assert_records_equal(got, record)
        assert codec.encode_reward_cdr(record) == codec.trusted_reward_cdr(record)
    with pytest.raises(SizeMismatchError, match='base or all'):
        codec.encode_reward(full._replace(info=full.info[:, :6]))
