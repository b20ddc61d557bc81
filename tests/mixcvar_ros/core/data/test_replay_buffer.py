"""The ring replay buffer: overwrite order, bounded memory, sampling and exact resume."""

import numpy as np
import pytest
import torch

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.data.ring_buffer import ReplayBuffer
from mixcvar_ros.core.runs.runstate import load_state, save_state


def rows(start, n, obs_dim=3, act_dim=2):
    """Return n transitions whose every field encodes the row id start..start+n-1."""
    ids = np.arange(start, start + n, dtype=np.float64)
    obs = np.repeat(ids[:, None], obs_dim, axis=1)
    actions = (ids.astype(np.int64) if act_dim is None
               else np.repeat(ids[:, None], act_dim, axis=1) / 1000.0)
    return dict(obs=obs, actions=actions, rewards=-ids, next_obs=obs + 0.5,
                terminated=(ids % 2 == 0).astype(np.float64), k=ids * 10.0)


def test_ring_keeps_the_newest_capacity_rows_and_memory_stays_bounded():
    buf = ReplayBuffer(5, 3, 2)
    nbytes = buf.nbytes
    assert nbytes == 5 * (3 + 2 + 1 + 3 + 1 + 1) * 4
    buf.add(**rows(0, 3))
    assert len(buf) == 3 and buf.added == 3
    assert buf.state()['rewards'].tolist() == [0.0, -1.0, -2.0]
    buf.add(**rows(3, 4))   # wraps: rows 0 and 1 are overwritten
    assert len(buf) == 5 and buf.added == 7
    state = buf.state()
    assert state['rewards'].tolist() == [-2.0, -3.0, -4.0, -5.0, -6.0]
    assert state['obs'][:, 0].tolist() == [2.0, 3.0, 4.0, 5.0, 6.0]
    assert state['k'].tolist() == [20.0, 30.0, 40.0, 50.0, 60.0]
    # A chunk longer than the ring keeps only its last `capacity` rows.
    buf.add(**rows(100, 12))
    assert buf.added == 19 and len(buf) == 5
    assert buf.state()['rewards'].tolist() == [-107.0, -108.0, -109.0, -110.0, -111.0]
    for start in range(200, 2200, 7):
        buf.add(**rows(start, 7))
    assert buf.nbytes == nbytes and len(buf) == 5
    newest = 2195 + 6   # the last chunk holds rows 2195..2201
    assert buf.state()['rewards'].tolist() == [-float(i) for i in range(newest - 4, newest + 1)]


def test_sample_shapes_dtypes_and_rows_stay_together():
    buf = ReplayBuffer(50, 3, 2, seed=1)
    buf.add(**rows(0, 20))
    batch = buf.sample(64)
    assert batch.obs.shape == (64, 3) and batch.obs.dtype == torch.float32
    assert batch.actions.shape == (64, 2) and batch.actions.dtype == torch.float32
    for name in ('rewards', 'terminated', 'k'):
        assert getattr(batch, name).shape == (64,)
        assert getattr(batch, name).dtype == torch.float32
    assert batch.next_obs.shape == (64, 3)
    ids = batch.obs[:, 0]
    # Every field of a sampled row belongs to the same stored transition.
    assert torch.equal(batch.rewards, -ids)
    assert torch.equal(batch.k, ids * 10.0)
    assert torch.equal(batch.next_obs[:, 1], ids + 0.5)
    assert torch.equal(batch.terminated, (ids % 2 == 0).float())
    assert torch.allclose(batch.actions[:, 0], ids / 1000.0)
    assert set(ids.tolist()) <= set(range(20))

    discrete = ReplayBuffer(10, 3, None)
    discrete.add(**rows(0, 4, act_dim=None))
    batch = discrete.sample(8)
    assert batch.actions.shape == (8,) and batch.actions.dtype == torch.long
    assert torch.equal(batch.actions.float(), batch.obs[:, 0])


def test_k_defaults_to_zero():
    buf = ReplayBuffer(10, 3, 2)
    data = rows(0, 4)
    del data['k']
    buf.add(**data)
    assert buf.state()['k'].tolist() == [0.0] * 4


def test_same_seed_same_samples_and_uniform_over_stored_rows():
    draws = []
    for seed in (7, 7, 8):
        buf = ReplayBuffer(100, 3, 2, seed=seed)
        buf.add(**rows(0, 40))
        draws.append(torch.cat([buf.sample(32).obs[:, 0] for _ in range(3)]))
    assert torch.equal(draws[0], draws[1])
    assert not torch.equal(draws[0], draws[2])
    buf = ReplayBuffer(8, 3, 2, seed=0)
    buf.add(**rows(0, 12))   # rows 4..11 stored
    counts = np.bincount(buf.sample(40_000).obs[:, 0].long().numpy(), minlength=12)
    assert counts[:4].sum() == 0
    assert np.all(np.abs(counts[4:] / 40_000 - 1 / 8) < 0.01)


def test_state_and_load_state_continue_exactly(tmp_path):
    original = ReplayBuffer(6, 3, 2, seed=3)
    original.add(**rows(0, 4))
    original.add(**rows(4, 5))   # wrapped: the oldest row is not at index 0
    original.sample(10)
    path = save_state(tmp_path / 'replay.safetensors', 'replay', original.state())
    resumed = ReplayBuffer(6, 3, 2, seed=99)
    resumed.load_state(load_state(path, 'replay'))
    assert len(resumed) == 6 and resumed.added == 9
    for _ in range(3):
        a, b = original.sample(16), resumed.sample(16)
        assert all(torch.equal(x, y) for x, y in zip(a, b))
    original.add(**rows(50, 2))
    resumed.add(**rows(50, 2))
    for x, y in zip(original.sample(32), resumed.sample(32)):
        assert torch.equal(x, y)
    with pytest.raises(CoreInputError, match='capacity'):
        ReplayBuffer(7, 3, 2).load_state(original.state())


def test_partly_filled_state_round_trips():
    original = ReplayBuffer(10, 3, None, seed=4)
    original.add(**rows(0, 3, act_dim=None))
    resumed = ReplayBuffer(10, 3, None)
    resumed.load_state(original.state())
    assert len(resumed) == 3
    assert torch.equal(original.sample(20).actions, resumed.sample(20).actions)


@pytest.mark.parametrize('field, value', [
    ('obs', np.zeros((4, 2))),
    ('actions', np.zeros((4, 3))),
    ('rewards', np.array([0.0, np.nan, 0.0, 0.0])),
    ('next_obs', np.full((4, 3), np.inf)),
    ('terminated', np.array([0.0, 0.5, 1.0, 0.0])),
    ('k', np.array([0.0, 0.0, np.nan, 0.0])),
    ('k', np.zeros(3)),
])
def test_bad_rows_are_refused_naming_the_field(field, value):
    buf = ReplayBuffer(10, 3, 2)
    data = rows(0, 4)
    data[field] = value
    with pytest.raises(CoreInputError, match=field):
        buf.add(**data)
    assert len(buf) == 0 and buf.added == 0


def test_discrete_actions_must_be_indices_and_bad_arguments_are_refused():
    buf = ReplayBuffer(10, 3, None)
    data = rows(0, 4, act_dim=None)
    data['actions'] = np.array([0.0, 1.5, 2.0, 3.0])
    with pytest.raises(CoreInputError, match='actions'):
        buf.add(**data)
    data['actions'] = np.array([0, -1, 2, 3])
    with pytest.raises(CoreInputError, match='actions'):
        buf.add(**data)
    with pytest.raises(CoreInputError, match='empty'):
        buf.sample(4)
    for kwargs, name in ((dict(capacity=0, obs_dim=3, act_dim=2), 'capacity'),
                         (dict(capacity=5, obs_dim=0, act_dim=2), 'obs_dim'),
                         (dict(capacity=5, obs_dim=3, act_dim=0), 'act_dim')):
        with pytest.raises(CoreInputError, match=name):
            ReplayBuffer(**kwargs)
