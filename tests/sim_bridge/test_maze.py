"""Tests of mixcvar/RiskyMaze-v0 and its pre-computed risk-neutral policy."""

from __future__ import annotations

from collections import deque
import warnings

import gymnasium
import numpy as np
import pytest

import sim_bridge.envs as envs
from sim_bridge.envs.maze import (
    DOWN, expected_rewards, LEFT, LONG_PATH, MazeGrid, optimal_q_values, RIGHT,
    risk_neutral_policy, RiskyMazeEnv, SHORT_PATH, UP)

START, GOAL, RED = 30, 11, 23  # row-major cell indices of S (row 5), G (row 1), R (row 3)
ABOVE_START = 24  # the second cell of the long path


def run(env: gymnasium.Env, actions: list[int] | tuple[int, ...], seed: int = 0
        ) -> tuple[list[int], list[float], bool, bool, dict]:
    """Play ``actions`` from a reset; return cells visited, rewards, flags, last info."""
    obs, _ = env.reset(seed=seed)
    cells, rewards = [int(obs)], []
    terminated = truncated = False
    info: dict = {}
    for action in actions:
        obs, reward, terminated, truncated, info = env.step(action)
        cells.append(int(obs))
        rewards.append(reward)
        if terminated or truncated:
            break
    return cells, rewards, terminated, truncated, info


def shortest_moves(grid: MazeGrid, avoid: frozenset[int]) -> int:
    """Return the fewest moves from start to goal by breadth-first search."""
    distance = {grid.start: 0}
    queue = deque([grid.start])
    while queue:
        cell = queue.popleft()
        if cell == grid.goal:
            return distance[cell]
        for action in range(4):
            nxt = grid.move(cell, action)
            if nxt not in distance and nxt not in avoid:
                distance[nxt] = distance[cell] + 1
                queue.append(nxt)
    raise AssertionError('goal unreachable')


def test_registered_and_spaces() -> None:
    env = gymnasium.make(envs.MAZE_ID)
    assert env.observation_space == gymnasium.spaces.Discrete(36)
    assert env.action_space == gymnasium.spaces.Discrete(4)
    obs, info = env.reset(seed=1)
    assert obs == START and info['row'] == 5 and info['col'] == 0
    grid = env.unwrapped.grid
    assert (grid.start, grid.goal, grid.red) == (START, GOAL, frozenset({RED}))
    assert len(grid.walls) == 16


def test_env_checkers_are_silent() -> None:
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter('error')
        env = gymnasium.make(envs.MAZE_ID)
        env.reset(seed=0)
        env.step(UP)
        check_env(env.unwrapped)


def test_short_and_long_paths_are_the_shortest_routes() -> None:
    grid = RiskyMazeEnv().grid
    assert shortest_moves(grid, frozenset()) == len(SHORT_PATH) == 9
    assert shortest_moves(grid, grid.red) == len(LONG_PATH) == 11


def test_short_path_returns_two_plus_red_noise() -> None:
    env = gymnasium.make(envs.MAZE_ID)
    noises = []
    for seed in range(400):
        cells, rewards, terminated, truncated, info = run(env, SHORT_PATH, seed)
        assert terminated and not truncated and info['moves'] == 9
        assert cells[-1] == GOAL and RED in cells
        red_step = cells.index(RED) - 1
        noise = rewards[red_step] + 1.0
        assert rewards[:red_step] + rewards[red_step + 1:-1] == [-1.0] * 7
        assert rewards[-1] == 10.0
        assert sum(rewards) == pytest.approx(2.0 + noise, abs=1e-12)
        assert info['risk_averse'] is False and info['reached_goal'] is True
        noises.append(noise)
    # 400 draws of 30*N(0,1): the sample std is within ~3.5% (1 s.e.) of 30.
    assert np.std(noises) == pytest.approx(30.0, rel=0.15)
    assert abs(np.mean(noises)) < 4 * 30.0 / np.sqrt(400)


def test_long_path_returns_exactly_zero() -> None:
    env = gymnasium.make(envs.MAZE_ID)
    cells, rewards, terminated, _, info = run(env, LONG_PATH, seed=3)
    assert terminated and cells[-1] == GOAL and RED not in cells
    assert rewards == [-1.0] * 10 + [10.0]
    assert sum(rewards) == 0.0
    assert info['risk_averse'] is True and info['moves'] == 11


def test_noise_free_short_path_returns_two() -> None:
    env = gymnasium.make(envs.MAZE_ID, red_noise_scale=0.0)
    assert sum(run(env, SHORT_PATH)[1]) == 2.0


def test_blocked_moves_keep_the_agent_in_place() -> None:
    env = RiskyMazeEnv()
    env.reset(seed=0)
    for action in (LEFT, DOWN):
        obs, reward, terminated, _, info = env.step(action)
        assert obs == START and reward == -1.0 and not terminated
    obs, *_ = env.step(RIGHT)
    assert obs == START + 1
    obs, reward, _, _, info = env.step(UP)  # into the wall block above
    assert obs == START + 1 and reward == -1.0 and info['moves'] == 4


def test_every_step_ending_on_red_is_noisy() -> None:
    env = RiskyMazeEnv()
    cells, rewards, *_ = run(env, (RIGHT,) * 5 + (UP, UP, RIGHT, LEFT), seed=5)
    assert cells[-3:] == [RED, RED, RED]  # right and left are blocked on R
    assert all(r != -1.0 for r in rewards[-3:])
    assert len(set(rewards[-3:])) == 3


def test_risk_averse_flag_on_scripted_paths() -> None:
    env = RiskyMazeEnv()
    detour_13 = (UP, DOWN, UP) + LONG_PATH[1:]
    detour_15 = (UP, LEFT, LEFT, LEFT, LEFT) + LONG_PATH[1:]
    right_then_top = (RIGHT, LEFT) + LONG_PATH
    expected = {LONG_PATH: True, SHORT_PATH: False, detour_13: True, detour_15: False,
                right_then_top: False}
    for path, flag in expected.items():
        _, _, terminated, _, info = run(env, path)
        assert terminated and info['reached_goal']
        assert info['moves'] == len(path)
        assert info['risk_averse'] is flag, path


def test_truncation_at_horizon_is_not_risk_averse() -> None:
    env = RiskyMazeEnv()
    _, rewards, terminated, truncated, info = run(env, [UP, DOWN] * 60)
    assert truncated and not terminated and len(rewards) == 100
    assert info['reached_goal'] is False and info['risk_averse'] is False
    short = RiskyMazeEnv(horizon=5)
    _, rewards, _, truncated, info = run(short, [LEFT] * 10)
    assert truncated and info['moves'] == 5 and rewards == [-1.0] * 5


def test_risk_neutral_q_values_and_policy() -> None:
    gamma = 0.999
    q = optimal_q_values(gamma)
    value_start = -sum(gamma ** k for k in range(8)) + 10 * gamma ** 8
    assert q[START].max() == pytest.approx(value_start, abs=1e-12)
    assert q[START].argmax() == RIGHT
    assert q[START, RIGHT] > q[START, UP] + 1e-3
    # The second cell of the long path: up (via the top) ties down (back to S, short path).
    assert q[ABOVE_START, UP] == pytest.approx(q[ABOVE_START, DOWN], abs=1e-12)
    assert q[ABOVE_START, UP] > max(q[ABOVE_START, LEFT], q[ABOVE_START, RIGHT]) + 1e-3
    # After that the risk-neutral action is the long path's own, strictly.
    env = RiskyMazeEnv()
    cells, *_ = run(env, LONG_PATH)
    for cell, action in list(zip(cells, LONG_PATH))[2:]:
        others = np.delete(q[cell], action)
        assert q[cell, action] > others.max() + 1e-3, (cell, action)
    # Along the short path too (so it is the risk-neutral optimum).
    cells, *_ = run(env, SHORT_PATH)
    for cell, action in zip(cells, SHORT_PATH):
        assert q[cell].argmax() == action

    policy = risk_neutral_policy(temperature=0.1)
    assert policy.shape == (36, 4)
    np.testing.assert_allclose(policy.sum(axis=1), 1.0)
    assert policy[START, RIGHT] > 0.99
    assert policy[ABOVE_START, UP] == pytest.approx(policy[ABOVE_START, DOWN], abs=1e-12)
    assert policy[ABOVE_START, UP] > 0.49
    assert policy[ABOVE_START - 6, UP] > 0.99  # the cell two above S
    np.testing.assert_allclose(policy[GOAL], 0.25)  # never acted in: uniform
    hot = risk_neutral_policy(temperature=100.0)
    assert hot[START].max() < 0.3  # a high temperature flattens the policy


def test_expected_rewards_table() -> None:
    next_cell, reward = expected_rewards()
    assert next_cell[START, UP] == ABOVE_START and next_cell[START, LEFT] == START
    assert reward[GOAL + 6, UP] == 10.0  # the step into G from below
    assert reward[RED + 6, UP] == -1.0  # red noise has mean zero


def test_same_seed_same_trajectory_including_noise() -> None:
    def rollout(seed: int) -> list[tuple[int, float]]:
        env = RiskyMazeEnv()
        env.reset(seed=seed)
        rng = np.random.default_rng(7)
        out = []
        for _ in range(3):
            for _ in range(100):
                obs, reward, terminated, truncated, _ = env.step(int(rng.integers(4)))
                out.append((int(obs), reward))
                if terminated or truncated:
                    break
            env.reset()
        return out

    first = rollout(11)
    assert first == rollout(11)
    assert first != rollout(12)


@pytest.mark.parametrize('action', [4, -1, 1.0, True, np.array([1]), '1', None,
                                    np.float32(2.0)])
def test_bad_actions_raise(action: object) -> None:
    env = gymnasium.make(envs.MAZE_ID)
    env.reset(seed=0)
    with pytest.raises(envs.InvalidActionError) as caught:
        env.step(action)
    assert isinstance(caught.value, ValueError)
    assert 'action' in str(caught.value)


def test_numpy_integer_actions_are_accepted() -> None:
    env = RiskyMazeEnv()
    env.reset(seed=0)
    assert env.step(np.int64(UP))[0] == ABOVE_START
    assert env.step(np.array(DOWN))[0] == START


def test_step_outside_an_episode_raises() -> None:
    env = RiskyMazeEnv()
    with pytest.raises(envs.ResetNeededError):
        env.step(UP)
    run(env, LONG_PATH)
    with pytest.raises(envs.ResetNeededError):
        env.step(UP)


def test_bad_parameters_and_ids() -> None:
    with pytest.raises(envs.InvalidParameterError):
        RiskyMazeEnv(red_noise_scale=-1.0)
    with pytest.raises(envs.InvalidParameterError):
        RiskyMazeEnv(horizon=0)
    with pytest.raises(envs.InvalidParameterError):
        RiskyMazeEnv(layout=('S.', '.X'))
    with pytest.raises(envs.InvalidParameterError):
        risk_neutral_policy(temperature=0.0)
    with pytest.raises(envs.UnknownEnvironmentError, match='RiskyMaze-v0'):
        envs.make('mixcvar/RiskyMaze-v9')
    with pytest.raises(gymnasium.error.Error):
        gymnasium.make('mixcvar/NoSuchEnv-v0')


def test_ansi_render() -> None:
    env = RiskyMazeEnv(render_mode='ansi')
    env.reset(seed=0)
    text = env.render()
    assert text.splitlines()[5] == 'A . . . . .'
    assert text.splitlines()[3] == '. # # # # R'
