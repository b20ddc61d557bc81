"""msg_schemas.codec: every topic's encoder and decoder, and errors that say what is wrong."""

from __future__ import annotations

import array
import json
import pickle
from types import SimpleNamespace

import numpy as np
import pytest

from msg_schemas import codec, payloads
from msg_schemas.codec import (DTypeError, MessageTypeError, NonFiniteError, NotIntegralError,
                               PayloadError, SchemaError, SizeMismatchError, ValueRangeError)
from msg_schemas.records import CollectRequest
from schema_samples import make_episode, make_reward, make_state, poke, raises, state_msg


def test_encoders_and_decoders_cover_every_topic():
    from msg_schemas.qos import TOPICS
    assert set(codec.ENCODERS) == set(codec.DECODERS) == set(TOPICS.values())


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
    meta = payloads.parse_safetensors_header(blob)['__metadata__']
    assert meta['schema'] == payloads.EPISODE_SCHEMA and meta['terminated'] in ('true', 'false')
    assert json.loads(meta['info'])['noisy_steps'] == 3
