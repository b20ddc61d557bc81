"""Tests of mixcvar/DrivingGame-v0 (CeSoR's Driving Game) and its vectorised core."""

from __future__ import annotations

import math
import warnings

import gymnasium
import numpy as np
import pytest

import sim_bridge.envs as envs
from sim_bridge.envs.common import InvalidParameterError, ResetNeededError
from sim_bridge.envs.driving import (
    CAR_LENGTH, curriculum_episode_len, DrivingBatch, DrivingContext, DrivingGameEnv,
    LAB_LEADER_PROBS, reward_terms, sim_step_reward)

L2 = math.log(2.0)
BRAKE, LEFT, KEEP, RIGHT, GAS = range(5)
NOTHING, ACCELERATE, DECELERATE, HARD_BRAKE, TURN = range(5)


def sp(z: float) -> float:
    """Return softplus(z) = log(1 + e^z)."""
    return math.log1p(math.exp(z))


def quiet(actions: tuple[int, ...] = (), episode_len: float = 30.0) -> DrivingContext:
    """Return a context whose leader does ``actions`` then nothing."""
    n = math.ceil(round(episode_len * 10) / 15)
    return DrivingContext(leader_actions=tuple(actions) + (NOTHING,) * (n - len(actions)),
                          episode_len=episode_len)


def place(batch: DrivingBatch, x: float, y: float, v: float, theta: float,
          acc: float = 0.0) -> None:
    """Put game 0's agent at a chosen state."""
    batch.x[0], batch.y[0], batch.v[0], batch.theta[0], batch.acc[0] = x, y, v, theta, acc


def leader(batch: DrivingBatch, i: int) -> tuple[float, float, float]:
    """Return the x, vx and y of game 0's leader at sim index i."""
    return (float(batch.leader_x[0, i]), float(batch.leader_vx[0, i]),
            float(batch.leader_y[0, i]))


def test_registered_spaces_and_checker() -> None:
    from gymnasium.utils.env_checker import check_env

    env = envs.make(envs.DRIVING_ID)
    assert isinstance(env.unwrapped, DrivingGameEnv)
    assert env.observation_space.shape == (5,) and env.action_space == gymnasium.spaces.Discrete(5)
    assert env.unwrapped.dt == pytest.approx(0.5)
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        check_env(env.unwrapped)


def test_one_bicycle_sim_step_by_hand() -> None:
    batch = DrivingBatch(1, quiet(episode_len=0.1))        # one sim step, then the time limit
    batch.reset([0], np.random.default_rng(0))
    x, y, v, th = -20.0, 2.0, 30.0, 0.01
    place(batch, x, y, v, th)
    obs, reward, terminated, truncated = batch.step(np.array([RIGHT]))
    # RIGHT: a0 = 0, a1 = +0.03486 scaled by (40/30)^2; midpoint heading for x and y.
    delta = 0.03486 * (40.0 / 30.0) ** 2
    omega = v / CAR_LENGTH * math.tan(delta)
    th_mid = th - 0.05 * omega
    expected = (x + 0.1 * v * math.cos(th_mid), y + 0.1 * v * math.sin(th_mid), v,
                th - 0.1 * omega)
    got = (batch.x[0], batch.y[0], batch.v[0], batch.theta[0])
    assert got == pytest.approx(expected, abs=1e-12)
    assert truncated[0] and not terminated[0] and batch.termination(0) == 'time'
    lx, lvx, ly = leader(batch, 1)
    dvx = expected[2] * math.cos(expected[3]) - lvx
    assert reward[0] == pytest.approx(float(sim_step_reward(
        expected[0] - lx, expected[1] - ly, dvx, expected[1], 0.0)), abs=1e-12)
    # GAS for one sim step: v_mid = v + 0.2, heading unchanged; the jerk is |4 - 0|.
    batch.reset([0], np.random.default_rng(0))
    place(batch, x, y, v, 0.0)
    _, reward, _, _ = batch.step(np.array([GAS]))
    assert (batch.x[0], batch.y[0], batch.v[0]) == pytest.approx((x + 0.1 * 30.2, y, 30.4))
    lx, lvx, ly = leader(batch, 1)
    assert reward[0] == pytest.approx(float(sim_step_reward(
        batch.x[0] - lx, batch.y[0] - ly, 30.4 - lvx, y, 4.0)), abs=1e-12)


def test_policy_input_uses_the_leader_seven_sim_steps_back() -> None:
    env = DrivingGameEnv(episode_len=3.0)
    obs, _ = env.reset(seed=2, options={'leader_actions': (ACCELERATE, TURN)})
    core = env.core
    lx, lvx, ly = leader(core, 0)
    assert obs == pytest.approx([(core.x[0] - lx) / 5, (core.v[0] * math.cos(core.theta[0])
                                 - lvx) / 2, 0.0, (core.y[0] - ly) / 2, 10 * core.theta[0]])
    for _ in range(2):
        obs, *_ = env.step(GAS)
    lx, lvx, ly = leader(core, 10 - 7)
    assert obs == pytest.approx([(core.x[0] - lx) / 5, (core.v[0] * math.cos(core.theta[0])
                                 - lvx) / 2, 4.0 / 2, (core.y[0] - ly) / 2, 10 * core.theta[0]])


def test_leader_profiles_change_speed_as_derived() -> None:
    batch = DrivingBatch(1)
    batch.reset([0], np.random.default_rng(1), [quiet((ACCELERATE, DECELERATE, HARD_BRAKE,
                                                       NOTHING))])
    vx = batch.leader_vx[0, ::15][:5]
    assert np.diff(vx) == pytest.approx([0.75, -1.49, -4.48, 0.0], abs=0.01)
    # Exact sums of the triangle: peak * 0.1 * (2 * 28) / 7.5.
    assert np.diff(vx)[:3] == pytest.approx([0.7466667, -1.4933333, -4.48], abs=1e-6)


def test_lane_changes_alternate_and_end_level() -> None:
    batch = DrivingBatch(1)
    batch.reset([0], np.random.default_rng(1), [quiet((TURN, NOTHING, TURN, NOTHING))])
    y = batch.leader_y[0]
    assert y[0] == 2.0                                  # CeSoR's leader always starts at +2
    assert y[15] - y[0] == pytest.approx(-4.0, abs=0.01)
    # During the following 'nothing' interval y drifts by 1.5 s * vy: vy is about 0.
    assert abs((y[30] - y[15]) / 1.5) < 0.01
    assert y[45] - y[30] == pytest.approx(4.0, abs=0.01)  # the second turn goes back


def test_each_reward_term_at_chosen_states() -> None:
    # dx = -1 (ahead of the lag), dy = 0.5, dvx = -3, y = 3.0 (off the road), jerk 4.
    terms = reward_terms(-1.0, 0.5, -3.0, 3.0, 4.0)
    assert terms == pytest.approx([
        5.0,                               # collision: |dx| < 3.476 and |dy| < 1.738
        sp(0.5 * (-1.0 + 2.5)) - L2 + 1,   # forward: softplus(0.5 * 1.5) - log 2 + 1
        0.0,                               # backward: only for dx < -2.5
        sp(0.1 * 3.0) - L2,                # speed
        0.5 * 4.0,                         # jerk
        sp(1.0 * 0.5) - L2,                # lane
        sp(0.5 * (3.0 - 2.0)) - L2,        # road, y > 2
    ], abs=1e-12)
    # Far behind (dx = -12.5), lanes apart (dy = 4), in the road (y = -2.5), smooth.
    terms = reward_terms(-12.5, 4.0, 1.0, -2.5, 0.0)
    assert terms == pytest.approx([
        0.0, 0.0,
        sp(0.05 * (-2.5 + 12.5)) - L2,     # backward: softplus(0.05 * 10) - log 2
        sp(0.1) - L2, 0.0, sp(4.0) - L2,
        sp(-0.5 * (-2.5 + 2.0)) - L2,      # road, y < -2
    ], abs=1e-12)
    # Exactly at the lag both longitudinal terms vanish (a collision: |dx| < 3.476); on the
    # lane centre r6 = 0; just outside the car's half width there is no collision.
    assert reward_terms(-2.5, 0.0, 0.0, 2.0, 0.0) == pytest.approx([5.0] + [0.0] * 6, abs=1e-12)
    assert reward_terms(-2.5, 1.74, 0.0, 2.0, 0.0)[0] == 0.0
    assert float(sim_step_reward(-1.0, 0.5, -3.0, 3.0, 4.0)) == pytest.approx(
        -sum(reward_terms(-1.0, 0.5, -3.0, 3.0, 4.0)))


def test_collision_is_a_penalty_not_a_termination() -> None:
    results = {}
    for rc0 in (5.0, 0.0):
        batch = DrivingBatch(1, quiet(), reward_constants=(rc0, 0.5, 0.05, 0.1, 0.5, 1.0, 0.5))
        batch.reset([0], np.random.default_rng(3))
        lx, lvx, ly = leader(batch, 0)
        place(batch, lx, ly, lvx, 0.0)                   # on top of the leader, same speed
        _, reward, terminated, truncated = batch.step(np.array([KEEP]))
        results[rc0] = reward[0]
        assert not terminated[0] and not truncated[0] and batch.collisions[0] == 5
    assert results[5.0] - results[0.0] == pytest.approx(-5 * 5.0)
    env = DrivingGameEnv()
    env.reset(seed=0)
    lx, lvx, ly = leader(env.core, 0)
    place(env.core, lx, ly, lvx, 0.0)
    *_, info = env.step(KEEP)
    assert info['collisions'] == 5 and info['termination'] is None


@pytest.mark.parametrize('y0, k', [(10.5, 0), (9.90, 2)])
def test_point_of_no_return_pays_the_frozen_lump_sum(y0: float, k: int) -> None:
    batch = DrivingBatch(1, quiet())
    batch.reset([0], np.random.default_rng(4))
    lx0 = leader(batch, 0)[0]
    v, th = 40.0, 0.01 if k else 0.0
    place(batch, lx0 - 20.0, y0, v, th)        # y grows ~0.04 m per sim step
    _, reward, terminated, truncated = batch.step(np.array([GAS]))
    assert terminated[0] and not truncated[0] and batch.termination(0) == 'no_return'
    assert batch.index[0] == k + 1
    # Replay by hand: sim steps before k are normal, then the agent is frozen at step k.
    x, y, speed, expected = lx0 - 20.0, y0, v, 0.0
    for j in range(k + 1):
        v_mid = speed + 0.2
        x, y, speed = x + 0.1 * v_mid * math.cos(th), y + 0.1 * v_mid * math.sin(th), \
            speed + 0.4
        jerk = 4.0 if j == 0 else 0.0
        if j < k:
            lx, lvx, ly = leader(batch, j + 1)
            expected += float(sim_step_reward(x - lx, y - ly, speed * math.cos(th) - lvx, y,
                                              jerk))
    assert abs(y) > 10.0
    future = np.arange(k + 1, 300)               # the current index up to ceil(T/dt) - 1
    lump = sim_step_reward(x - batch.leader_x[0, future], y - batch.leader_y[0, future],
                           speed * math.cos(th) - batch.leader_vx[0, future], y,
                           4.0 if k == 0 else 0.0)
    assert reward[0] == pytest.approx(expected + float(lump.sum()), rel=1e-10)
    assert (batch.x[0], batch.y[0]) == pytest.approx((x, y))


def test_dx_beyond_ten_also_ends_the_episode() -> None:
    env = DrivingGameEnv()
    env.reset(seed=5)
    lx = leader(env.core, 0)[0]
    place(env.core, lx + 9.0, 2.0, 60.0, 0.0)
    _, reward, terminated, truncated, info = env.step(GAS)
    assert terminated and not truncated and info['termination'] == 'no_return'
    assert info['no_return'] and info['dx'] > 10.0 and reward < -500.0
    with pytest.raises(ResetNeededError):
        env.step(KEEP)


def test_time_limit_truncates() -> None:
    env = DrivingGameEnv(episode_len=3.0)
    _, info = env.reset(seed=6, options={'leader_probs': (1, 0, 0, 0, 0)})
    assert info['leader_actions'] == (NOTHING, NOTHING)
    lx, lvx, ly = leader(env.core, 0)
    place(env.core, lx - 8.0, ly, lvx, 0.0)
    for step in range(6):
        _, _, terminated, truncated, info = env.step(KEEP)
        assert not terminated and truncated == (step == 5)
    assert info['termination'] == 'time' and info['time_s'] == pytest.approx(3.0)
    assert DrivingContext().sim_steps == 300 and DrivingContext().intervals == 20


def test_same_seed_and_context_repeat_and_others_differ() -> None:
    def play(seed: int, options: dict | None) -> np.ndarray:
        env = DrivingGameEnv()
        obs, _ = env.reset(seed=seed, options=options)
        actions = np.random.default_rng(9).choice([BRAKE, KEEP, GAS, LEFT, RIGHT], 60,
                                                  p=[0.2, 0.5, 0.2, 0.05, 0.05])
        rows = [obs]
        for action in actions:
            obs, reward, terminated, truncated, _ = env.step(int(action))
            rows.append(np.append(obs, reward))
            if terminated or truncated:
                break
        return np.concatenate(rows)

    context = {'leader_probs': (0.1, 0.2, 0.3, 0.2, 0.2), 'mid_ratio': 0.2}
    first = play(7, context)
    assert np.array_equal(first, play(7, context))
    assert not np.array_equal(first[:5], play(8, context)[:5])
    other = play(7, {'leader_probs': (0.0, 0.0, 0.0, 1.0, 0.0), 'mid_ratio': 0.2})
    assert not np.array_equal(first, other)


def test_the_gym_env_is_the_batch_core_with_one_game() -> None:
    env = DrivingGameEnv()
    batch = DrivingBatch(3)
    rngs = [np.random.default_rng(s) for s in (11, 12, 13)]
    obs = batch.reset([0, 1, 2], rngs)
    actions = np.random.default_rng(0).integers(0, 5, (8, 3))
    for game, seed in enumerate((11, 12, 13)):
        first, _ = env.reset(seed=seed)
        np.testing.assert_allclose(first, obs[game], rtol=1e-12, atol=1e-12)
    env.reset(seed=12)
    for row in actions:
        step = batch.step(row)
        if env.core.done[0]:
            break
        got = env.step(int(row[1]))
        np.testing.assert_allclose(got[0], step[0][1], rtol=1e-12, atol=1e-12)
        assert got[1] == pytest.approx(step[1][1], rel=1e-12)


def test_default_context_and_info_counts() -> None:
    env = DrivingGameEnv()
    _, info = env.reset(seed=0)
    assert env.context.leader_probs == LAB_LEADER_PROBS == (0.35, 0.30, 0.248, 0.002, 0.10)
    assert env.context.mid_ratio == 0.3 and env.context.episode_len == 30.0
    counts = [info[f'leader_{name}'] for name in
              ('nothing', 'accelerate', 'decelerate', 'hard_brake', 'turn')]
    assert sum(counts) == 20 and tuple(counts) == info['leader_action_counts']
    assert np.bincount(info['leader_actions'], minlength=5).tolist() == counts
    assert {'collisions', 'termination', 'dx', 'dy', 'leader_forced'} <= set(info)
    # Drawn actions follow the probabilities (5 000 draws, 3 standard errors).
    batch = DrivingBatch(250)
    batch.reset(np.arange(250), np.random.default_rng(1))
    freq = batch.leader_counts.sum(axis=0) / 5000
    se = np.sqrt(np.array(LAB_LEADER_PROBS) * (1 - np.array(LAB_LEADER_PROBS)) / 5000)
    assert np.all(np.abs(freq - LAB_LEADER_PROBS) <= 3 * se + 1e-3)


def test_forced_acceleration_below_twenty() -> None:
    batch = DrivingBatch(1)
    ctx = DrivingContext(leader_actions=(HARD_BRAKE,) * 20)
    batch.reset([0], np.random.default_rng(2), [ctx])
    starts = batch.leader_vx[0, ::15][:21]
    changes = np.diff(starts)
    for start, change in zip(starts[:-1], changes):
        expected = 0.7466667 if start < 20.0 else -4.48
        assert change == pytest.approx(expected, abs=1e-6)
    assert starts.min() > 20.0 - 4.49
    assert batch.leader_forced[0] == int(np.sum(starts[:-1] < 20.0)) > 0
    assert batch.leader_counts[0, HARD_BRAKE] == 20       # counts are of the drawn sequence


@pytest.mark.parametrize('options, key', [
    ({'leader_probs': (0.5, 0.5)}, 'leader_probs'),
    ({'leader_probs': (0.5, 0.6, -0.1, 0.0, 0.0)}, 'leader_probs'),
    ({'leader_probs': (0.3, 0.3, 0.3, 0.0, 0.0)}, 'leader_probs'),
    ({'leader_probs': 'abcde'}, 'leader_probs'),
    ({'leader_actions': (0, 1, 2)}, 'leader_actions'),
    ({'leader_actions': (5,) * 20}, 'leader_actions'),
    ({'episode_len': 0.0}, 'episode_len'),
    ({'episode_len': 3.05}, 'episode_len'),
    ({'mid_ratio': 1.5}, 'mid_ratio'),
    ({'x0_scale': -1.0}, 'x0_scale'),
    ({'v0_shift': float('nan')}, 'v0_shift'),
    ({'p_oil': 2.0}, 'p_oil'),
    ({'leader_prob': LAB_LEADER_PROBS}, 'leader_prob'),
])
def test_bad_contexts_are_refused(options: dict, key: str) -> None:
    env = DrivingGameEnv()
    with pytest.raises(InvalidParameterError, match=key):
        env.reset(seed=0, options=options)
    with pytest.raises(InvalidParameterError):
        DrivingGameEnv(mid_ratio=-0.1)


def test_context_fields_shape_the_start() -> None:
    env = DrivingGameEnv()
    env.reset(seed=0, options={'x0_scale': 0.0, 'v0_shift': 5.0, 'mid_ratio': 1.0,
                               'leader_actions': (TURN,) * 4, 'episode_len': 6})
    core = env.core
    assert core.x[0] == pytest.approx(-5 * CAR_LENGTH) and core.y[0] == 0.0
    assert abs(core.theta[0]) == pytest.approx(0.2007 * 40 / core.v[0])
    assert core.sim_steps[0] == 60 and core.leader_actions(0) == (TURN,) * 4
    ys = np.array([DrivingGameEnv().reset(seed=s, options={'mid_ratio': 0.0})[1]['dy']
                   for s in range(40)]) + 2.0       # the leader starts at y = +2
    assert set(np.round(ys, 9)) == {-2.0, 2.0}


def test_curriculum_and_oil_options() -> None:
    # L = int(6 + 24 * min(i, 500) / 500) for 1000 training episodes.
    assert [curriculum_episode_len(i, 1000) for i in (0, 125, 250, 500, 900)] == \
        [6, 12, 18, 30, 30]
    env = DrivingGameEnv(p_oil=1.0, episode_len=1.5)
    env.reset(seed=0)
    v = env.core.v[0]
    env.step(GAS)
    assert env.core.v[0] == pytest.approx(v + 5 * 0.1 * 4.0 / 2)   # oil halves the gas


def test_render_draws_both_cars() -> None:
    env = gymnasium.make(envs.DRIVING_ID, render_mode='rgb_array')
    env.reset(seed=0)
    lx, lvx, ly = leader(env.unwrapped.core, 0)
    place(env.unwrapped.core, lx - 10.0, -2.0, 40.0, 0.0)
    frame = env.render()
    assert frame.shape == (120, 480, 3) and frame.dtype == np.uint8
    colours = {tuple(c) for c in frame.reshape(-1, 3).tolist()}
    assert (220, 40, 40) in colours and (40, 80, 230) in colours
    assert DrivingGameEnv().render() is None


def test_vector_env_runs_the_driving_game() -> None:
    from sim_bridge.vector import VectorEnv

    with VectorEnv(envs.DRIVING_ID, 4, seed=0) as vec:
        obs = vec.reset()
        assert obs.shape == (4, 5)
        step = vec.step(np.full(4, KEEP))
        assert step.stepped.all() and np.isfinite(step.reward).all()
