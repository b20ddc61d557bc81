"""Episode assembly from the step streams: pairing by seq, noisy steps, episode-end info."""

import numpy as np

from mixcvar_ros.core.data.assembler import EpisodeAssembler, info_from_row, info_to_row
from msg_schemas.records import INFO_FIELDS, ActionBatch, RewardBatch, StateBatch

NAN = np.nan


def step(seq, episode, obs, action, reward, ended, noisy, landing=NAN):
    """Return the (state, action, reward) records of one two-slot step; slot 1 idles."""
    info = np.full((2, len(INFO_FIELDS)), NAN)
    info[0, 0] = noisy
    info[0, 3] = landing
    stepped = np.array([True, False])
    return (StateBatch(seq, stepped.copy(), np.array([episode, -1]), np.array([seq, 0]),
                       np.array([3, -1]), -1, np.array([[obs], [0.0]])),
            ActionBatch(seq, np.array([3, -1]), 2, np.array([[action], [0.0]])),
            RewardBatch(seq, stepped, np.array([reward, 0.0]), np.array([ended, False]),
                        np.zeros(2, bool), np.array([[obs + 1.0], [0.0]]), info))


def test_steps_pair_by_seq_in_any_order_and_episodes_carry_their_info():
    assembler = EpisodeAssembler(INFO_FIELDS)
    first = step(0, 0, 1.0, 0.5, 2.0, False, 1.0)
    second = step(1, 0, 2.0, -0.5, 3.0, True, NAN, landing=-1.0)
    assert assembler.add('reward', second[2]) == []          # seq 1 before seq 0
    assert assembler.add('state', first[0]) == []
    assert assembler.add('action', second[1]) == []
    assert assembler.add('reward', first[2]) == []
    assert assembler.add('action', first[1]) == []           # seq 0 complete, not ended
    done = assembler.add('state', second[0])
    assert len(done) == 1 and assembler.steps == 2
    slot, episode, neutral, data, first_seq = done[0]
    assert (slot, episode, neutral, first_seq) == (0, 0, 2, 0)
    np.testing.assert_array_equal(data.observations, [[1.0], [2.0]])
    np.testing.assert_array_equal(data.actions, [[0.5], [-0.5]])
    np.testing.assert_array_equal(data.rewards, [2.0, 3.0])
    np.testing.assert_array_equal(data.final_observation, [3.0])
    assert data.terminated and data.policy_version == 3
    # one of the two steps was in the noisy region; the info is the last step's
    assert data.info == {'noisy_steps': 1, 'landing_side': 'left'}


def feed(assembler, records):
    """Add each record of each step in order; return the episodes completed."""
    done = []
    for parts in records:
        for kind, record in zip(('state', 'action', 'reward'), parts):
            done += assembler.add(kind, record)
    return done


def test_an_episode_seen_from_its_middle_is_dropped_and_counted():
    """A rollout restarted mid-episode gets its later steps only: never an episode."""
    assembler = EpisodeAssembler(INFO_FIELDS)
    done = feed(assembler, [step(3, 0, 1.0, 0.5, 2.0, False, 0.0),
                            step(4, 0, 2.0, 0.5, 2.0, True, 0.0)])
    assert done == [] and assembler.cut_episodes == 1
    # The slot's next episode starts at step 0 and is assembled as usual.
    first = step(5, 1, 1.0, 0.5, 2.0, True, 0.0)
    first[0].step[0] = 0
    assert len(feed(assembler, [first])) == 1 and assembler.cut_episodes == 1


def test_an_episode_restarted_by_its_bridge_replaces_the_unfinished_one():
    """A rewound bridge runs an episode of the same index again from step 0."""
    assembler = EpisodeAssembler(INFO_FIELDS)
    old = step(0, 7, 1.0, 0.5, 2.0, False, 0.0)
    assert feed(assembler, [old, step(1, 7, 2.0, 0.5, 2.0, False, 0.0)]) == []
    again = step(10, 7, 1.0, 0.5, 5.0, False, 0.0)
    again[0].step[0] = 0
    end = step(11, 7, 2.0, 0.5, 6.0, True, 0.0)
    end[0].step[0] = 1
    done = feed(assembler, [again, end])
    assert assembler.cut_episodes == 1 and len(done) == 1
    np.testing.assert_array_equal(done[0].data.rewards, [5.0, 6.0])   # only the new run
    assert done[0].first_seq == 10


def test_info_rows_round_trip():
    info = {'in_noisy_region': True, 'x_position': -3.5, 'landing_side': 'right'}
    row = info_to_row(INFO_FIELDS, info)
    assert np.isnan(row[2])                                  # risk_averse not reported
    assert info_from_row(INFO_FIELDS, row) == info
    assert info_from_row(INFO_FIELDS, info_to_row(INFO_FIELDS, {'landing_side': None})) == {
        'landing_side': None}


def test_long_episodes_of_interleaved_slot_groups_come_out_whole():
    """Episodes longer than the ring, two groups stepping by turns (lanes): each in order."""
    rng = np.random.default_rng(3)
    batch, lengths = 4, [37, 5, 23, 61]     # slot i's episode has lengths[i] steps
    assembler = EpisodeAssembler(INFO_FIELDS, capacity=8)
    steps_done = np.zeros(batch, dtype=int)
    expected = {i: rng.normal(size=(n, 2)) for i, n in enumerate(lengths)}
    done, seq = [], 0
    while (steps_done < lengths).any():
        for group in (np.array([0, 1]), np.array([2, 3])):      # lane 0, then lane 1
            active = np.zeros(batch, bool)
            active[group] = steps_done[group] < np.array(lengths)[group]
            if not active.any():
                continue
            obs = np.zeros((batch, 2))
            rewards = np.zeros(batch)
            ended = np.zeros(batch, bool)
            for i in np.flatnonzero(active):
                obs[i] = expected[i][steps_done[i]]
                rewards[i] = steps_done[i]
                ended[i] = steps_done[i] == lengths[i] - 1
            info = np.full((batch, len(INFO_FIELDS)), NAN)
            state = StateBatch(seq, active, np.zeros(batch, np.int64), steps_done.copy(),
                               np.zeros(batch, np.int64), -1, obs)
            action = ActionBatch(seq, np.zeros(batch, np.int64), -1, obs[:, :1] * 2)
            reward = RewardBatch(seq, active, rewards, ended, np.zeros(batch, bool),
                                 obs + 1.0, info)
            done += feed(assembler, [(state, action, reward)])
            steps_done[active] += 1
            seq += 1
    assert sorted(d.slot for d in done) == [0, 1, 2, 3] and assembler.cut_episodes == 0
    for d in done:
        np.testing.assert_array_equal(d.data.observations, expected[d.slot])
        np.testing.assert_array_equal(d.data.actions, expected[d.slot][:, :1] * 2)
        np.testing.assert_array_equal(d.data.rewards, np.arange(lengths[d.slot]))
        np.testing.assert_array_equal(d.data.final_observation, expected[d.slot][-1] + 1.0)
    assert assembler.steps == sum(lengths)
