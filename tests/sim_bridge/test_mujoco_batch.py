"""The batched MuJoCo slots are the per-slot gym envs bit for bit, resets and snapshots too."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

import sim_bridge.envs as envs
from sim_bridge.envs.common import InvalidParameterError, ResetNeededError
from sim_bridge.envs.mujoco_batch import AntSlots, HalfCheetahSlots, InvertedPendulumSlots
from sim_bridge.vector import VectorEnv

# (env id, kwargs, slots): short horizons and regions near the start, so that 2,000 calls
# hold many episodes that end (terminated and truncated) and steps in and out of the region.
CASES = {
    'pendulum-entry': (envs.INVERTED_PENDULUM_ID, {'horizon': 8}, 4),
    'pendulum-per_step': (envs.INVERTED_PENDULUM_ID,
                          {'horizon': 8, 'noise_mode': 'per_step'}, 4),
    'cheetah-per_step': (envs.HALF_CHEETAH_ID, {'horizon': 300, 'region_threshold': -0.5}, 3),
    'cheetah-entry': (envs.HALF_CHEETAH_ID, {'horizon': 300, 'region_threshold': -0.5,
                                             'noise_mode': 'entry'}, 3),
    'ant-per_step': (envs.ANT_ID, {'horizon': 60, 'region_threshold': -0.3,
                                   'terminate_when_unhealthy': True}, 2),
}
CALLS = 2000


def typed(info: dict[str, Any]) -> list[tuple[str, str, Any]]:
    """Return an info dict as (key, type, value) in its order: equal means identical."""
    return [(key, type(value).__name__, value) for key, value in info.items()]


def run(vec: VectorEnv, calls: int, seed: int = 0) -> list[Any]:
    """Step random actions and reset finished slots; log everything VectorEnv returns.

    Batches alternate float32 and float64, the mask holds some slots back, and a finished
    slot restarts after a random pause (0-2 calls), in any order of slots.
    """
    rng = np.random.default_rng(seed)
    space = vec.single_action_space
    log: list[Any] = [('reset', vec.reset(), [typed(i) for i in vec.reset_infos])]
    idle = np.zeros(vec.num_envs, dtype=np.int64)
    for call in range(calls):
        actions = rng.uniform(space.low, space.high, (vec.num_envs, *space.shape))
        actions = actions.astype(np.float32 if call % 2 else np.float64)
        mask = rng.random(vec.num_envs) < 0.9
        step = vec.step(actions, mask)
        log.append((step.obs, step.reward, step.terminated, step.truncated, step.stepped,
                    [typed(i) for i in step.infos]))
        idle[~vec.active] += 1
        again = np.flatnonzero(~vec.active & (idle > rng.integers(0, 3, vec.num_envs)))
        if again.size:
            idle[again] = 0
            again = again[::-1] if call % 3 else again      # any order of slots
            log.append(('reset', vec.reset(again.tolist()),
                        [typed(vec.reset_infos[i]) for i in again.tolist()]))
    return log


def assert_identical(first: list[Any], second: list[Any]) -> None:
    """Assert two run() logs are identical: arrays with np.array_equal, infos with types."""
    assert len(first) == len(second)
    for a, b in zip(first, second):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            if isinstance(x, np.ndarray):
                assert x.dtype == y.dtype and np.array_equal(x, y)
            else:
                assert x == y


@pytest.mark.parametrize('case', list(CASES))
def test_batched_slots_are_the_gym_envs_bit_for_bit(case: str) -> None:
    env_id, kwargs, slots = CASES[case]
    with VectorEnv(env_id, slots, seed=3, env_kwargs=kwargs, backend='loop') as per_slot, \
            VectorEnv(env_id, slots, seed=3, env_kwargs=kwargs) as batched:
        assert batched.batched and not per_slot.batched
        expected = run(per_slot, CALLS)
        assert_identical(expected, run(batched, CALLS))
        # The run covered what it is about: both ends of an episode, the region and its noise.
        steps = [entry for entry in expected if not isinstance(entry[0], str)]
        assert sum(int(s[3].sum()) for s in steps) >= 2 * slots          # truncated
        if env_id != envs.HALF_CHEETAH_ID:
            assert sum(int(s[2].sum()) for s in steps) >= 2 * slots      # terminated
        infos = [dict((k, v) for k, _, v in i) for s in steps for i in s[5] if i]
        assert {i['in_noisy_region'] for i in infos} == {True, False}
        assert sum(i['reward_noise'] != 0.0 for i in infos) >= 2
        # Snapshots are interchangeable: same generator states, the same continuations.
        per_slot.active[:] = False                  # episodes given up, as the bridge does
        batched.active[:] = False
        snapshot = batched.snapshot()
        assert snapshot['slots'] == per_slot.snapshot()['slots']
        again = run(batched, 150, seed=1)
        batched.restore(snapshot)
        assert_identical(again, run(batched, 150, seed=1))
        per_slot.restore(snapshot)
        assert_identical(again, run(per_slot, 150, seed=1))
        with VectorEnv(env_id, slots, seed=3, env_kwargs=kwargs) as fresh:
            fresh.restore(snapshot)                 # a restarted process's env
            assert_identical(again, run(fresh, 150, seed=1))


def test_sharded_batched_slots_step_as_in_one_process() -> None:
    kwargs = {'horizon': 80, 'region_threshold': -0.5}
    with VectorEnv(envs.HALF_CHEETAH_ID, 3, seed=5, env_kwargs=kwargs, backend='loop') as one, \
            VectorEnv(envs.HALF_CHEETAH_ID, 3, seed=5, env_kwargs=kwargs, shards=2) as two:
        assert two.batched and type(two._backend.local) is HalfCheetahSlots
        assert_identical(run(one, 200), run(two, 200))


def test_the_default_backend_is_batched_for_every_mujoco_domain() -> None:
    for env_id, cls in ((envs.INVERTED_PENDULUM_ID, InvertedPendulumSlots),
                        (envs.HALF_CHEETAH_ID, HalfCheetahSlots), (envs.ANT_ID, AntSlots)):
        assert envs.batched_slots(env_id) is cls
        with VectorEnv(env_id, 2, seed=0) as vec:
            assert type(vec._backend) is cls and vec.batched
            template = cls.env_class()
            assert vec.single_observation_space == template.observation_space
            assert vec.single_action_space == template.action_space
            assert vec.dt == template.dt
    assert envs.batched_slots(envs.MAZE_ID) is None
    with VectorEnv(envs.MAZE_ID, 2, seed=0) as vec:
        assert not vec.batched and vec.backend == 'batched'     # the per-slot loop


def test_kwargs_are_the_envs_own_and_rendering_needs_per_slot_envs() -> None:
    kwargs = {'exclude_current_positions_from_observation': True, 'ctrl_cost_weight': 0.3,
              'include_cfrc_ext_in_observation': False}
    with VectorEnv(envs.ANT_ID, 2, seed=1, env_kwargs=kwargs, backend='loop') as per_slot, \
            VectorEnv(envs.ANT_ID, 2, seed=1, env_kwargs=kwargs) as batched:
        assert batched.single_observation_space.shape == (27,)
        assert_identical(run(per_slot, 40), run(batched, 40))
    with pytest.raises(InvalidParameterError, match='noise_mode'):
        HalfCheetahSlots(2, {'noise_mode': 'never'})
    with pytest.raises(InvalidParameterError, match='backend="loop"'):
        HalfCheetahSlots(2, {'render_mode': 'rgb_array'})
    with pytest.raises(InvalidParameterError, match='num_envs'):
        AntSlots(0, {})


def test_stepping_a_finished_slot_needs_a_reset() -> None:
    slots = InvertedPendulumSlots(2, {})
    with pytest.raises(ResetNeededError, match=r'slots \[0, 1\]'):
        slots.step(np.zeros((2, 1)), np.ones(2, dtype=bool))
    slots.reset([1], [7])
    assert slots.step(np.zeros((2, 1)), np.array([False, True])).infos[1]['episode_steps'] == 1
