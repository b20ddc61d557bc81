"""Records, messages and checks the msg_schemas tests share."""

from __future__ import annotations

import array

import numpy as np
import pytest
from std_msgs.msg import Float64MultiArray

from msg_schemas import tables
from msg_schemas.records import (ActionBatch, EpisodeRecord, INFO_FIELDS, RewardBatch,
                                 StateBatch)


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


def state_msg(rng: np.random.Generator, batch: int = 3, obs_dim: int = 4) -> Float64MultiArray:
    """Return a valid state message to break."""
    return tables.encode_state(make_state(rng, batch, obs_dim))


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
