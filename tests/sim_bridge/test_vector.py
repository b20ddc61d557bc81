"""Tests of sim_bridge.vector.VectorEnv: idle slots, episode boundaries, seeding, inputs."""

from __future__ import annotations

from typing import Any

import gymnasium
from gymnasium import spaces
import numpy as np
import pytest

import sim_bridge.envs as envs
from sim_bridge.envs.common import InvalidParameterError
from sim_bridge.envs.maze import DOWN, LEFT, LONG_PATH, RIGHT, SHORT_PATH, UP
from sim_bridge.vector import BACKENDS, DEFAULT_BACKEND, slot_seed, VectorEnv, VectorStep

GOAL = 11


def random_batch(vec: VectorEnv, rng: np.random.Generator) -> np.ndarray:
    """Draw one action per slot inside the single action space."""
    space = vec.single_action_space
    if isinstance(space, gymnasium.spaces.Discrete):
        return rng.integers(0, space.n, size=vec.num_envs)
    return rng.uniform(space.low, space.high, size=(vec.num_envs, *space.shape))


def scripted_run(vec: VectorEnv, calls: int, rng_seed: int = 0,
                 reset_limit: int = 3) -> list[Any]:
    """Step with random actions, resetting finished slots until each had ``reset_limit``."""
    rng = np.random.default_rng(rng_seed)
    log: list[Any] = [vec.reset()]
    for _ in range(calls):
        result = vec.step(random_batch(vec, rng))
        log.append((result.obs, result.reward, result.terminated, result.truncated,
                    result.stepped, [sorted(i.items()) for i in result.infos]))
        done = np.flatnonzero(result.terminated | result.truncated)
        again = [int(i) for i in done if vec.episode_index[i] < reset_limit - 1]
        if again:
            log.append(vec.reset(again))
    return log


def assert_logs_equal(first: list[Any], second: list[Any]) -> None:
    """Assert two scripted_run logs are identical, arrays compared exactly."""
    assert len(first) == len(second)
    for a, b in zip(first, second):
        if isinstance(a, np.ndarray):
            np.testing.assert_array_equal(a, b)
        else:
            for x, y in zip(a[:5], b[:5]):
                np.testing.assert_array_equal(x, y)
            assert a[5] == b[5]


def test_default_backend_and_spaces() -> None:
    assert DEFAULT_BACKEND in BACKENDS
    with VectorEnv(envs.INVERTED_PENDULUM_ID, 3, seed=0) as vec:
        assert vec.backend == DEFAULT_BACKEND and vec.num_envs == 3
        assert vec.single_observation_space.shape == (4,)
        assert vec.single_action_space.shape == (1,)
        assert not vec.active.any() and (vec.episode_index == -1).all()
        obs = vec.reset()
        assert obs.shape == (3, 4) and obs.dtype == np.float64
        assert vec.active.all() and (vec.episode_index == 0).all()
        result = vec.step(np.zeros((3, 1)))
        assert isinstance(result, VectorStep)
        assert result.reward.dtype == np.float64 and result.stepped.all()
        assert all('x_position' in info for info in result.infos)


def test_finished_slot_idles_until_reset() -> None:
    with VectorEnv(envs.MAZE_ID, 2, seed=0, env_kwargs={'red_noise_scale': 0.0}) as vec:
        vec.reset()
        # Slot 0 takes the long path, slot 1 bumps into the wall forever.
        for t, action in enumerate(LONG_PATH):
            result = vec.step(np.array([action, LEFT]))
            assert result.stepped.all()
        assert result.terminated.tolist() == [True, False]
        assert result.obs[0] == GOAL  # the final observation, not a reset one
        assert result.infos[0]['risk_averse'] is True
        assert vec.active.tolist() == [False, True]
        assert vec.episode_steps.tolist() == [11, 11]
        for _ in range(3):
            result = vec.step(np.array([UP, LEFT]))
            assert result.stepped.tolist() == [False, True]
            assert result.reward[0] == 0.0 and result.infos[0] == {}
            assert not result.terminated[0] and not result.truncated[0]
            assert result.obs[0] == GOAL
        assert vec.episode_steps.tolist() == [11, 14]
        obs = vec.reset([0])
        assert obs.tolist() == [30, 30] and vec.active.all()
        assert vec.episode_index.tolist() == [1, 0] and vec.episode_steps.tolist() == [0, 14]
        assert vec.step(np.array([RIGHT, LEFT])).obs.tolist() == [31, 30]


def test_truncation_ends_a_slot() -> None:
    with VectorEnv(envs.MAZE_ID, 2, seed=0, env_kwargs={'horizon': 4}) as vec:
        vec.reset()
        for _ in range(4):
            result = vec.step(np.array([LEFT, DOWN]))
        assert result.truncated.all() and not result.terminated.any()
        assert not vec.active.any()
        assert not vec.step(np.array([LEFT, DOWN])).stepped.any()


def test_resetting_an_active_slot_abandons_its_episode() -> None:
    with VectorEnv(envs.MAZE_ID, 2, seed=0) as vec:
        vec.reset()
        vec.step(np.array([RIGHT, RIGHT]))
        obs = vec.reset([1])
        assert obs.tolist() == [31, 30]
        assert vec.episode_index.tolist() == [0, 1] and vec.episode_steps.tolist() == [1, 0]
        assert vec.reset([]).tolist() == [31, 30]


def test_slot_streams_match_single_envs_seeded_by_slot_seed() -> None:
    with VectorEnv(envs.MAZE_ID, 3, seed=42) as vec:
        vec.reset()
        singles = [envs.make(envs.MAZE_ID) for _ in range(3)]
        for i, env in enumerate(singles):
            env.reset(seed=slot_seed(42, i))
        for episode in range(3):
            for action in SHORT_PATH:
                result = vec.step(np.full(3, action))
                for i, env in enumerate(singles):
                    _, reward, terminated, _, _ = env.step(action)
                    assert result.reward[i] == reward and result.terminated[i] == terminated
            assert result.terminated.all()
            # Later resets continue each slot's stream (unseeded), like env.reset().
            vec.reset()
            for env in singles:
                env.reset()
    assert slot_seed(42, 0) != slot_seed(42, 1) != slot_seed(43, 1)


def test_slot_stream_does_not_depend_on_batch_size() -> None:
    rewards = []
    for batch in (1, 4):
        with VectorEnv(envs.MAZE_ID, batch, seed=7) as vec:
            vec.reset()
            for action in SHORT_PATH:
                result = vec.step(np.full(batch, action))
            rewards.append(result.reward[0])
            rewards.append(vec.step(np.zeros(batch, dtype=np.int64)).stepped.any())
    assert rewards[0] == rewards[2] and not rewards[1] and not rewards[3]


@pytest.mark.parametrize('env_id', [envs.MAZE_ID, envs.INVERTED_PENDULUM_ID])
def test_same_calls_same_results(env_id: str) -> None:
    logs = []
    for _ in range(2):
        with VectorEnv(env_id, 4, seed=5) as vec:
            logs.append(scripted_run(vec, 120))
    assert_logs_equal(*logs)
    with VectorEnv(env_id, 4, seed=6) as vec:
        other = scripted_run(vec, 120)
    assert not all(np.array_equal(a[1], b[1]) for a, b in zip(logs[0], other)
                   if not isinstance(a, np.ndarray))


@pytest.mark.parametrize('backend', [b for b in BACKENDS if b != 'loop'])
@pytest.mark.parametrize('env_id', [envs.MAZE_ID, envs.INVERTED_PENDULUM_ID])
def test_backends_agree(env_id: str, backend: str) -> None:
    with VectorEnv(env_id, 3, seed=9, backend='loop') as vec:
        expected = scripted_run(vec, 80)
    with VectorEnv(env_id, 3, seed=9, backend=backend) as vec:
        assert_logs_equal(expected, scripted_run(vec, 80))


def test_bad_actions_raise() -> None:
    with VectorEnv(envs.MAZE_ID, 3, seed=0) as maze, \
            VectorEnv(envs.INVERTED_PENDULUM_ID, 2, seed=0) as pendulum:
        maze.reset()
        pendulum.reset()
        bad = {
            maze: [np.array([0, 1]), np.array([[0], [1], [2]]), np.array([0.0, 1.0, 2.0]),
                   np.array([0, 4, 1]), np.array([-1, 0, 0]), [0, 1, 2]],
            pendulum: [np.zeros((2,)), np.zeros((2, 1), dtype=np.int64), np.zeros((3, 1)),
                       np.array([[0.0], [3.1]]), np.array([[np.nan], [0.0]])],
        }
        for vec, batches in bad.items():
            for actions in batches:
                with pytest.raises(envs.InvalidActionError, match='actions'):
                    vec.step(actions)
        assert (maze.episode_steps == 0).all() and (pendulum.episode_steps == 0).all()
        with pytest.raises(envs.InvalidActionError, match=r'slots \[1\]'):
            maze.step(np.array([0, 7, 1]))


def test_idle_slots_actions_are_ignored() -> None:
    with VectorEnv(envs.INVERTED_PENDULUM_ID, 2, seed=0) as vec:
        vec.reset([0])
        result = vec.step(np.array([[0.0], [np.nan]]))
        assert result.stepped.tolist() == [True, False]


def test_bad_construction_arguments() -> None:
    with pytest.raises(envs.UnknownEnvironmentError, match='RiskyAnt-v0'):
        VectorEnv('mixcvar/RiskyAnt-v1', 2, seed=0)
    with pytest.raises(envs.InvalidParameterError, match='num_envs'):
        VectorEnv(envs.MAZE_ID, 0, seed=0)
    with pytest.raises(envs.InvalidParameterError, match='backend'):
        VectorEnv(envs.MAZE_ID, 2, seed=0, backend='threads')
    with pytest.raises(envs.InvalidParameterError, match='noise_mode'):
        VectorEnv(envs.HALF_CHEETAH_ID, 2, seed=0, env_kwargs={'noise_mode': 'never'})
    with VectorEnv(envs.MAZE_ID, 2, seed=0) as vec:
        with pytest.raises(envs.InvalidParameterError, match='slot'):
            vec.reset([2])
        with pytest.raises(envs.InvalidParameterError, match='twice'):
            vec.reset([1, 1])
    with pytest.raises(RuntimeError, match='closed'):
        vec.step(np.zeros(2, dtype=np.int64))


def test_mask_steps_only_the_slots_in_it() -> None:
    with VectorEnv(envs.INVERTED_PENDULUM_ID, 4, seed=3) as grouped, \
            VectorEnv(envs.INVERTED_PENDULUM_ID, 4, seed=3) as whole:
        grouped.reset()
        whole.reset()
        actions = np.full((4, 1), 0.1)
        first = grouped.step(actions, np.array([True, True, False, False]))
        assert first.stepped.tolist() == [True, True, False, False]
        assert grouped.episode_steps.tolist() == [1, 1, 0, 0]
        second = grouped.step(actions, np.array([False, False, True, True]))
        assert second.stepped.tolist() == [False, False, True, True]
        # Each slot has its own stream: two half steps are one whole step.
        expected = whole.step(actions)
        np.testing.assert_array_equal(second.obs, expected.obs)
        np.testing.assert_array_equal(first.reward[:2], expected.reward[:2])
        # Slots outside the mask are not checked either: their actions are not used.
        assert grouped.step(np.array([[0.0], [np.nan], [0.0], [0.0]]),
                            np.array([True, False, False, False])).stepped.sum() == 1
        with pytest.raises(envs.InvalidParameterError, match='mask'):
            grouped.step(actions, np.array([1, 0, 0, 0]))
        with pytest.raises(envs.InvalidParameterError, match='mask'):
            grouped.step(actions, np.ones(3, dtype=bool))


def test_gym_backends_refuse_to_step_part_of_the_active_slots() -> None:
    with VectorEnv(envs.MAZE_ID, 2, seed=0, backend='gym_sync') as vec:
        vec.reset()
        with pytest.raises(envs.InvalidParameterError, match="needs 'loop'"):
            vec.step(np.zeros(2, dtype=np.int64), np.array([True, False]))
        assert vec.step(np.zeros(2, dtype=np.int64), np.ones(2, dtype=bool)).stepped.all()


@pytest.mark.parametrize('env_id', ['mixcvar/RiskyMaze-v0', 'mixcvar/RiskyLunarLander-v0',
                                    'mixcvar/RiskyInvertedPendulum-v0'])
def test_a_snapshot_between_episodes_repeats_them_exactly(env_id):
    def episodes(vec, seed):
        rng = np.random.default_rng(seed)
        space, out = vec.single_action_space, []
        for _ in range(3):
            vec.reset()
            while vec.active.any():
                if isinstance(space, spaces.Discrete):
                    actions = rng.integers(0, space.n, vec.num_envs)
                else:
                    actions = rng.uniform(space.low, space.high, (vec.num_envs, *space.shape))
                step = vec.step(actions)
                out.append((step.obs.copy(), step.reward.copy()))
        return out

    vec = VectorEnv(env_id, 3, 11)
    episodes(vec, 0)
    snapshot = vec.snapshot()
    first = episodes(vec, 1)
    vec.restore(snapshot)
    again = episodes(vec, 1)
    other = VectorEnv(env_id, 3, 11)            # a new process's env, as a restart has
    other.restore(snapshot)
    elsewhere = episodes(other, 1)
    for (obs, rew), (obs2, rew2), (obs3, rew3) in zip(first, again, elsewhere):
        assert np.array_equal(obs, obs2) and np.array_equal(rew, rew2)
        assert np.array_equal(obs, obs3) and np.array_equal(rew, rew3)
    vec.reset([0])
    with pytest.raises(InvalidParameterError, match='every slot idle'):
        vec.snapshot()
    with pytest.raises(InvalidParameterError, match='does not fit'):
        VectorEnv(env_id, 2, 11).restore(snapshot)
    vec.close()
    other.close()


def test_other_streams_give_other_episodes():
    first = VectorEnv('mixcvar/RiskyInvertedPendulum-v0', 2, 5).reset()
    again = VectorEnv('mixcvar/RiskyInvertedPendulum-v0', 2, 5).reset()
    other = VectorEnv('mixcvar/RiskyInvertedPendulum-v0', 2, 5, stream=1).reset()
    assert np.array_equal(first, again) and not np.array_equal(first, other)


@pytest.mark.parametrize('env_id', [envs.MAZE_ID, envs.INVERTED_PENDULUM_ID,
                                    'mixcvar/RiskyLunarLander-v0'])
def test_sharded_slots_step_exactly_as_in_one_process(env_id: str) -> None:
    """Shards change where slots step, not what they do: same logs, snapshots across them."""
    with VectorEnv(env_id, 5, seed=9) as vec:
        expected = scripted_run(vec, 90)
        vec.active[:] = False               # episodes given up, as the bridge does
        snapshot = vec.snapshot()
    with VectorEnv(env_id, 5, seed=9, shards=2) as vec:
        workers = vec._backend.workers
        assert len(workers) == 1 and [len(r) for r in vec._backend.ranges] == [2, 3]
        assert_logs_equal(expected, scripted_run(vec, 90))
        vec.active[:] = False
        in_shards = vec.snapshot()
    assert all(w.poll() is not None for w in workers)        # closed: the workers ended
    assert len(in_shards['slots']) == 5
    for mine, theirs in zip(in_shards['slots'], snapshot['slots']):
        assert mine == theirs
    with VectorEnv(env_id, 5, seed=9, shards=3) as one, VectorEnv(env_id, 5, seed=9) as two:
        one.restore(in_shards)
        two.restore(in_shards)
        assert_logs_equal(scripted_run(two, 40), scripted_run(one, 40))


def test_a_worker_shard_raises_its_error_here_and_bad_shards_are_refused() -> None:
    with VectorEnv(envs.MAZE_ID, 4, seed=1, shards=2) as vec:
        vec.reset()
        backend = vec._backend
        backend.step(np.zeros(4, dtype=np.int64), np.ones(4, dtype=bool))
        with pytest.raises(envs.common.InvalidActionError, match='outside the action space'):
            backend.step(np.full(4, 7, dtype=np.int64), np.array([False, False, True, False]))
        # The worker goes on after an error.
        assert vec.step(np.zeros(4, dtype=np.int64)).stepped[2:].all()
    for bad in (0, 5, True, 1.5):
        with pytest.raises(InvalidParameterError, match='shards'):
            VectorEnv(envs.MAZE_ID, 4, seed=1, shards=bad)
    with pytest.raises(InvalidParameterError, match='loop backend'):
        VectorEnv(envs.MAZE_ID, 4, seed=1, backend='gym_sync', shards=2)


def test_a_shard_socket_is_polled_for_a_while_then_left_to_block(monkeypatch) -> None:
    """await_message returns once a message is there, else after its seconds (0: at once)."""
    import socket
    import time
    from multiprocessing.connection import Connection

    from sim_bridge.shards import await_message, shard_spin_seconds

    ours, theirs = (Connection(s.detach()) for s in socket.socketpair())
    try:
        theirs.send_bytes(b'S')
        started = time.perf_counter()
        await_message(ours, 5.0)
        assert time.perf_counter() - started < 1.0          # did not spin the 5 s
        assert ours.recv_bytes() == b'S'
        started = time.perf_counter()
        await_message(ours, 0.05)                                  # nothing comes: gives up
        assert time.perf_counter() - started >= 0.05
        monkeypatch.setattr(Connection, 'poll', lambda *_: pytest.fail('polled'))
        await_message(ours, 0.0)
    finally:
        ours.close()
        theirs.close()
    assert shard_spin_seconds({}) == 0.002
    assert shard_spin_seconds({'MIXCVAR_SHARD_SPIN_S': '0'}) == 0.0
    for bad in ('fast', '-1', '2', 'nan'):
        with pytest.raises(InvalidParameterError, match='MIXCVAR_SHARD_SPIN_S'):
            shard_spin_seconds({'MIXCVAR_SHARD_SPIN_S': bad})


def driving_run(vec: VectorEnv, calls: int, contexts: list[dict]) -> list[Any]:
    """Step random actions, resetting each finished slot with its context; log everything."""
    rng = np.random.default_rng(0)
    log: list[Any] = [vec.reset(options=contexts)]
    for _ in range(calls):
        step = vec.step(rng.integers(0, 5, vec.num_envs))
        log.append((step.obs, step.reward, step.terminated, step.truncated, step.stepped,
                    step.infos))
        done = np.flatnonzero(~vec.active).tolist()
        if done:
            log.append(vec.reset(done, [contexts[i] for i in done]))
    return log


def test_driving_slots_are_the_per_slot_games_batched_with_their_contexts() -> None:
    """One DrivingBatch for all slots (or per shard) gives the episodes of per-slot envs."""
    contexts = [{'leader_probs': [0.2] * 5, 'tag': i % 2} if i % 3 else None for i in range(6)]
    with VectorEnv(envs.DRIVING_ID, 6, seed=4) as batched, \
            VectorEnv(envs.DRIVING_ID, 6, seed=4, backend='loop') as per_slot, \
            VectorEnv(envs.DRIVING_ID, 6, seed=4, shards=2) as sharded:
        assert type(batched._backend).__name__ == 'DrivingSlots'
        assert type(per_slot._backend).__name__ == 'LoopBackend'
        expected = driving_run(per_slot, 70, contexts)
        assert_logs_equal(expected, driving_run(batched, 70, contexts))
        assert_logs_equal(expected, driving_run(sharded, 70, contexts))
        batched.active[:] = False
        per_slot.active[:] = False
        assert batched.snapshot()['slots'] == per_slot.snapshot()['slots']
        snapshot = batched.snapshot()
        again = driving_run(batched, 30, contexts)
        batched.restore(snapshot)
        assert_logs_equal(again, driving_run(batched, 30, contexts))
    infos = expected[1][5]
    assert infos[1]['context_tag'] == 1 and infos[1]['context_p_turn'] == 0.2
    assert infos[0]['context_tag'] == 0 and infos[0]['context_p_turn'] == 0.1   # the default


def test_reset_options_are_one_per_slot_and_need_the_loop_backend() -> None:
    with VectorEnv(envs.DRIVING_ID, 2, seed=1) as vec:
        with pytest.raises(InvalidParameterError, match='one entry per slot'):
            vec.reset([0, 1], [None])
        with pytest.raises(InvalidParameterError, match='must sum to 1'):
            vec.reset([0], [{'leader_probs': [0.5] * 5}])
    with VectorEnv(envs.MAZE_ID, 2, seed=1, backend='gym_sync') as vec:
        with pytest.raises(InvalidParameterError, match='loop backend'):
            vec.reset([0], [{'tag': 1}])
        vec.reset()                             # no options: fine
