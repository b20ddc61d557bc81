"""msg_schemas.tables: round trips of state, action and reward, and each defect's error."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from std_msgs.msg import Float64MultiArray

from msg_schemas import tables
from msg_schemas.errors import (LayoutError, NonFiniteError, NotIntegralError, SizeMismatchError,
                                ValueRangeError)
from msg_schemas.records import ActionBatch, INFO_FIELDS, RewardBatch
from schema_samples import (assert_records_equal, make_action, make_reward, make_state, poke,
                            raises, row_index, state_msg)

BATCHES = (1, 5, 64)


@pytest.mark.parametrize('batch', BATCHES)
def test_state_round_trip(rng, batch):
    record = make_state(rng, batch)
    msg = tables.encode_state(record)
    assert isinstance(msg, Float64MultiArray) and msg.data.typecode == 'd'
    got = tables.decode_state(msg)
    assert_records_equal(got, record)
    assert got.active.dtype == np.bool_ and got.obs.dtype == np.float64
    assert got.episode.dtype == got.step.dtype == got.version.dtype == np.int64
    assert got.obs.flags.c_contiguous and got.obs.shape == (batch, 17)


@pytest.mark.parametrize('batch', BATCHES)
@pytest.mark.parametrize('act_dim', (1, 6))
def test_action_round_trip(rng, batch, act_dim):
    record = make_action(rng, batch, act_dim)
    got = tables.decode_action(tables.encode_action(record))
    assert_records_equal(got, record)
    assert got.actions.shape == (batch, act_dim) and got.version.dtype == np.int64


@pytest.mark.parametrize('batch', BATCHES)
def test_reward_round_trip_keeps_nan_info(rng, batch):
    record = make_reward(rng, batch, obs_dim=107)
    got = tables.decode_reward(tables.encode_reward(record))
    assert_records_equal(got, record)
    assert got.stepped.dtype == got.terminated.dtype == got.truncated.dtype == np.bool_
    assert got.info.shape == (batch, len(INFO_FIELDS))


def test_decoded_arrays_do_not_alias_the_message(rng):
    msg = tables.encode_state(make_state(rng, 4))
    got = tables.decode_state(msg)
    got.obs[:] = 0.0
    assert tables.decode_state(msg).obs.any()


@pytest.mark.parametrize('label', ['slots', 'batch', ''])
def test_wrong_slot_label(rng, label):
    msg = state_msg(rng)
    msg.layout.dim[0].label = label
    with raises(LayoutError, 'state', 'dim[0].label', "'slot'"):
        tables.decode_state(msg)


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
        tables.decode_state(msg)


def test_wrong_dim_count_stride_and_offset(rng):
    msg = state_msg(rng)
    msg.layout.dim = list(msg.layout.dim)[:1]
    with raises(LayoutError, 'layout.dim', 'expected 2'):
        tables.decode_state(msg)
    msg = state_msg(rng)
    msg.layout.dim[0].stride = 7
    with raises(LayoutError, 'stride'):
        tables.decode_state(msg)
    msg = state_msg(rng)
    msg.layout.data_offset = 0
    with raises(LayoutError, 'data_offset', 'seq,neutral_version'):
        tables.decode_state(msg)


def test_sizes_that_do_not_match(rng):
    msg = state_msg(rng, batch=3, obs_dim=4)
    msg.layout.dim[1].size = 9
    with raises(SizeMismatchError, 'dim[1].size', '8 columns'):
        tables.decode_state(msg)
    msg = state_msg(rng, batch=3, obs_dim=4)
    msg.data = msg.data[:-1]
    with raises(SizeMismatchError, 'data', '25 values', '2 + 3 x 8 = 26'):
        tables.decode_state(msg)
    msg = state_msg(rng, batch=3, obs_dim=4)
    msg.layout.dim[0].size, msg.layout.dim[0].stride = 4, 32
    with raises(SizeMismatchError, 'data'):
        tables.decode_state(msg)
    msg = state_msg(rng)
    msg.layout.dim[0].size = msg.layout.dim[0].stride = 0
    with raises(SizeMismatchError, 'dim[0].size', '>= 1'):
        tables.decode_state(msg)


@pytest.mark.parametrize('value', [np.nan, np.inf, -np.inf])
def test_non_finite_obs(rng, value):
    msg = state_msg(rng, batch=3, obs_dim=4)
    poke(msg, row_index(msg, 2, 4 + 1), value)
    with raises(NonFiniteError, 'state', 'obs', 'slot 2', 'column 1'):
        tables.decode_state(msg)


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
        tables.decode_state(poke(state_msg(rng), index, value))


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
        tables.decode_state(msg)


def test_duck_typed_messages_decode(rng):
    record = make_state(rng, 3)
    msg = tables.encode_state(record)
    for data in (np.frombuffer(msg.data, np.float64).copy(), list(msg.data)):
        assert_records_equal(tables.decode_state(SimpleNamespace(layout=msg.layout, data=data)),
                             record)


def test_bad_actions(rng):
    msg = tables.encode_action(make_action(rng, 3, 2))
    poke(msg, row_index(msg, 0, 2), np.nan)
    with raises(NonFiniteError, 'action: actions:', 'slot 0', 'column 1'):
        tables.decode_action(msg)
    msg = tables.encode_action(make_action(rng, 3, 2))
    poke(msg, row_index(msg, 2, 0), -3.0)
    with raises(ValueRangeError, 'action: version:', 'slot 2'):
        tables.decode_action(msg)
    msg = tables.encode_action(make_action(rng, 3, 2))
    msg.layout.dim[1].label = 'seq,neutral_version|version,action[2]'
    with raises(LayoutError, "'actions[k]'"):
        tables.decode_action(msg)


def test_bad_rewards(rng):
    record = make_reward(rng, 4, obs_dim=3)
    record = record._replace(stepped=np.array([True, False, True, True]),
                             reward=np.array([1.0, 0.0, 2.0, 3.0]))
    width = 4 + 3 + len(INFO_FIELDS)
    msg = poke(tables.encode_reward(record), 1 + 1 * width + 3, 5.0)
    with raises(ValueRangeError, 'reward: reward:', 'slot 1', 'did not step'):
        tables.decode_reward(msg)
    msg = poke(tables.encode_reward(record), 1 + 2 * width + 7 + 1, np.inf)
    with raises(NonFiniteError, 'info.x_position', 'slot 2', 'only NaN'):
        tables.decode_reward(msg)
    msg = poke(tables.encode_reward(record), 1 + 0 * width + 1, 3.0)
    with raises(ValueRangeError, 'terminated', '0 or 1'):
        tables.decode_reward(msg)
    msg = poke(tables.encode_reward(record), 1 + 3 * width + 4, np.nan)
    with raises(NonFiniteError, 'next_obs', 'slot 3'):
        tables.decode_reward(msg)
    msg = poke(tables.encode_reward(record), 1 + 3 * width + 3, np.nan)
    with raises(NonFiniteError, 'reward: reward:', 'slot 3'):
        tables.decode_reward(msg)


def test_an_action_with_drl_lims_k_round_trips_and_stays_optional():
    from rclpy.serialization import deserialize_message
    record = ActionBatch(seq=4, version=np.array([3, -1]), neutral_version=-1,
                         actions=np.array([[2.0], [0.0]]), k=np.array([-12.5, 0.0]))
    msg = tables.encode_action(record)
    assert msg.layout.dim[1].label == 'seq,neutral_version|version,actions[1],k'
    back = tables.decode_action(msg)
    assert back.k.tolist() == [-12.5, 0.0] and back.actions.tolist() == [[2.0], [0.0]]
    trusted = tables.trusted_action_cdr(record)
    assert trusted == tables.encode_action_cdr(record)
    assert tables.decode_action(deserialize_message(trusted, Float64MultiArray)).k.tolist() == \
        [-12.5, 0.0]
    # Without k the label and the record are as before.
    plain = tables.decode_action(tables.encode_action(record._replace(k=None)))
    assert plain.k is None and plain.actions.tolist() == [[2.0], [0.0]]
    with pytest.raises(NonFiniteError, match='k'):
        tables.encode_action(record._replace(k=np.array([np.nan, 0.0])))


def test_reward_info_has_the_base_or_the_driving_layout(rng):
    from msg_schemas.records import BASE_INFO_FIELDS
    full = make_reward(rng, 4)
    base = full._replace(info=full.info[:, :len(BASE_INFO_FIELDS)])
    for record, last in ((full, 'info.dx'), (base, 'info.landing_side')):
        msg = tables.encode_reward(record)
        assert msg.layout.dim[1].label.endswith(last)
        got = tables.decode_reward(msg)
        assert_records_equal(got, record)
        assert tables.encode_reward_cdr(record) == tables.trusted_reward_cdr(record)
    with pytest.raises(SizeMismatchError, match='base or all'):
        tables.encode_reward(full._replace(info=full.info[:, :6]))


def test_column_numbers_come_from_the_one_spec_of_each_layout():
    state = tables.STATE_SPEC
    assert [state.column(f) for f in ('active', 'episode', 'step', 'version', 'obs')] == [
        0, 1, 2, 3, 4]
    assert tables.ACTION_SPEC.column('actions') == tables.ACTION_K_SPEC.column('actions') == 1
    reward = tables.REWARD_SPEC
    assert [reward.column(f) for f in ('stepped', 'terminated', 'truncated', 'reward',
                                       'next_obs')] == [0, 1, 2, 3, 4]
    with pytest.raises(KeyError, match='depends on the widths'):
        reward.column('info')
    with pytest.raises(KeyError, match='depends on the widths'):
        tables.ACTION_K_SPEC.column('k')
    full = tables.REWARD_FULL_SPEC
    table = full.table(full.label((3,)))
    assert table.spans == (0, 1, 2, 3, slice(4, 7), slice(7, 7 + len(INFO_FIELDS)))
    assert sorted(full.fields) == sorted(RewardBatch._fields[1:])
    assert tables.ACTION_K_SPEC.fields == ('version', 'actions', 'k')
