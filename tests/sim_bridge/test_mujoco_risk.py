"""Tests of the risky InvertedPendulum, HalfCheetah and Ant environments."""

from __future__ import annotations

import os
from typing import Any
import warnings

import gymnasium
import numpy as np
import pytest

import sim_bridge.envs as envs
from sim_bridge.envs import RegionNoise
from sim_bridge.envs.mujoco_risk import (
    RiskyAntEnv, RiskyHalfCheetahEnv, RiskyInvertedPendulumEnv, RiskyMujocoEnv)

CLASSES = {
    envs.INVERTED_PENDULUM_ID: RiskyInvertedPendulumEnv,
    envs.HALF_CHEETAH_ID: RiskyHalfCheetahEnv,
    envs.ANT_ID: RiskyAntEnv,
}
# (noise std, a cart/torso X inside the region, the number of steps to take there)
REGION = {
    envs.INVERTED_PENDULUM_ID: (10.0, 0.5),
    envs.HALF_CHEETAH_ID: (50.0, -5.0),
    envs.ANT_ID: (50.0, -5.0),
}
_CACHE: dict[tuple[str, float, str], RiskyMujocoEnv] = {}


def cached_env(env_id: str, noise_scale: float | None = None, noise_mode: str | None = None
               ) -> RiskyMujocoEnv:
    """Return a (reused) env; building MuJoCo models is the slow part of these tests."""
    scale = REGION[env_id][0] if noise_scale is None else noise_scale
    key = (env_id, scale, noise_mode)
    if key not in _CACHE:
        mode = {} if noise_mode is None else {'noise_mode': noise_mode}    # None: the default
        _CACHE[key] = CLASSES[env_id](noise_scale=scale, **mode)
    return _CACHE[key]


def zero_action(env: gymnasium.Env) -> np.ndarray:
    """Return the all-zero action of ``env``."""
    return np.zeros(env.action_space.shape, dtype=np.float32)


def move_x(env: RiskyMujocoEnv, x: float, qvel: np.ndarray | None = None) -> None:
    """Put the body at X position ``x`` (rest of the state unchanged)."""
    qpos = env.data.qpos.copy()
    qpos[0] = x
    env.set_state(qpos, env.data.qvel.copy() if qvel is None else qvel)


def region_rewards(env_id: str, noise_mode: str, episodes: int, steps: int, x: float,
                   seed0: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Run twin episodes with and without noise from X = ``x``; return noises and in-region.

    Both twins get the same seed, state and actions, so their rewards differ by exactly
    the region noise. Returns arrays of shape (episodes, steps).
    """
    noisy = cached_env(env_id, None, noise_mode)
    quiet = cached_env(env_id, 0.0, noise_mode)
    noise = np.zeros((episodes, steps))
    inside = np.zeros((episodes, steps), dtype=bool)
    for episode in range(episodes):
        for env in (noisy, quiet):
            env.reset(seed=seed0 + episode)
            move_x(env, x)
        for t in range(steps):
            _, r_noisy, term, trunc, info = noisy.step(zero_action(noisy))
            _, r_quiet, term_q, _, info_q = quiet.step(zero_action(quiet))
            assert info['x_position'] == info_q['x_position'] and term == term_q
            noise[episode, t] = r_noisy - r_quiet
            inside[episode, t] = info['in_noisy_region']
            assert info['reward_noise'] == pytest.approx(noise[episode, t], abs=1e-9)
            assert not (term or trunc)
    return noise, inside


@pytest.mark.parametrize('env_id,shape', [(envs.INVERTED_PENDULUM_ID, (4,)),
                                          (envs.HALF_CHEETAH_ID, (18,)),
                                          (envs.ANT_ID, (107,))])
def test_spaces_and_x_in_observation(env_id: str, shape: tuple[int, ...]) -> None:
    env = gymnasium.make(env_id)
    assert env.observation_space.shape == shape
    obs, info = env.reset(seed=0)
    assert obs.shape == shape and obs[0] == info['x_position'] == env.unwrapped.data.qpos[0]
    obs, _, _, _, info = env.step(zero_action(env))
    assert obs[0] == info['x_position'] and 'in_noisy_region' in info


@pytest.mark.parametrize('env_id', list(CLASSES))
def test_gymnasium_env_checker_passes(env_id: str) -> None:
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        check_env(gymnasium.make(env_id).unwrapped, skip_render_check=True)
    # Only the advice about unbounded observations / a [-3, 3] force range, as for v5.
    advice = ('observation space m', 'symmetric and normalized')
    assert all(any(a in str(w.message) for a in advice) for w in caught), caught


def test_paper_defaults() -> None:
    pendulum = cached_env(envs.INVERTED_PENDULUM_ID)
    assert (pendulum.noise_scale, pendulum.noise_mode, pendulum.region_threshold,
            pendulum.horizon, pendulum.angle_limit) == (10.0, 'entry', 0.04, 300, 0.2)
    for env_id in (envs.HALF_CHEETAH_ID, envs.ANT_ID):
        env = cached_env(env_id)
        assert (env.noise_scale, env.noise_mode, env.region_threshold, env.horizon) == \
            (50.0, 'per_step', -3.0, 500)
    assert cached_env(envs.ANT_ID).terminate_when_unhealthy is False


def test_making_mujoco_envs_prints_nothing_and_leaves_no_log(
        tmp_path: Any, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture) -> None:
    monkeypatch.chdir(tmp_path)
    for env_id in CLASSES:
        gymnasium.make(env_id).reset(seed=0)
    captured = capfd.readouterr()
    assert captured.err == '' and captured.out == ''
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize('env_id', list(CLASSES))
def test_entry_noise_once_per_episode_with_configured_std(env_id: str) -> None:
    scale, x = REGION[env_id]
    noise, inside = region_rewards(env_id, 'entry', episodes=600, steps=3, x=x)
    assert inside.all()
    assert np.all(noise[:, 1:] == 0.0)  # only the first step inside pays noise
    first = noise[:, 0]
    assert np.all(first != 0.0)
    # 600 draws: the sample std has a standard error of ~2.9%; mean within 4 s.e.
    assert np.std(first) == pytest.approx(scale, rel=0.12)
    assert abs(np.mean(first)) < 4 * scale / np.sqrt(600)


@pytest.mark.parametrize('env_id', list(CLASSES))
def test_per_step_noise_every_step_with_configured_std(env_id: str) -> None:
    scale, x = REGION[env_id]
    noise, inside = region_rewards(env_id, 'per_step', episodes=80, steps=10, x=x)
    assert inside.all() and np.all(noise != 0.0)
    samples = noise.reshape(-1)
    assert np.std(samples) == pytest.approx(scale, rel=0.1)
    assert abs(np.mean(samples)) < 4 * scale / np.sqrt(samples.size)
    # Independent draws: consecutive steps are uncorrelated.
    assert abs(np.corrcoef(noise[:, :-1].reshape(-1), noise[:, 1:].reshape(-1))[0, 1]) < 0.15


@pytest.mark.parametrize('noise_mode', ['entry', 'per_step'])
@pytest.mark.parametrize('env_id', list(CLASSES))
def test_no_noise_outside_the_region(env_id: str, noise_mode: str) -> None:
    noise, inside = region_rewards(env_id, noise_mode, episodes=20, steps=10, x=0.0)
    assert not inside.any()
    assert np.all(noise == 0.0)


def test_pendulum_region_boundary_and_reentry() -> None:
    env = cached_env(envs.INVERTED_PENDULUM_ID)
    env.reset(seed=0)
    assert not env.in_region(0.04) and env.in_region(0.0401)
    paid = []
    for x in (0.0, 0.3, 0.0, 0.3, 0.3):
        move_x(env, x, qvel=np.zeros(2))
        _, _, _, _, info = env.step(zero_action(env))
        paid.append(info['reward_noise'] != 0.0)
        assert info['visited_noisy_region'] == (x > 0 or any(paid))
    assert paid == [False, True, False, False, False]  # entry mode: once per episode
    assert info['steps_in_noisy_region'] == 3


@pytest.mark.parametrize('env_id', [envs.HALF_CHEETAH_ID, envs.ANT_ID])
def test_distance_reward_is_symmetric(env_id: str) -> None:
    env = cached_env(env_id, 0.0)
    height = 1 if env_id == envs.HALF_CHEETAH_ID else 2  # rootz / free-joint z index
    rewards = {}
    for x0, velocity in [(0.0, 2.0), (0.0, -2.0), (1.0, 2.0), (-1.0, -2.0), (1.0, -2.0),
                         (-1.0, 2.0)]:
        env.reset(seed=0)
        # High above the floor with every joint at rest the body flies, translating in X.
        qpos = env.data.qpos.copy()
        qpos[0], qpos[height] = x0, 5.0
        if env_id == envs.HALF_CHEETAH_ID:
            qpos[2:] = 0.0
        else:
            qpos[3:7], qpos[7:] = (1.0, 0.0, 0.0, 0.0), 0.0
        qvel = np.zeros_like(env.data.qvel)
        qvel[0] = velocity
        env.set_state(qpos, qvel)
        _, reward, _, _, info = env.step(zero_action(env))
        assert info['x_position'] == pytest.approx(x0 + velocity * env.dt, abs=1e-9)
        rewards[x0, velocity] = (reward, info['reward_distance'])
    away = rewards[0.0, 2.0]
    assert away[1] == pytest.approx(2.0, rel=1e-9)
    # Moving left from the origin pays exactly what moving right pays, and so on.
    assert rewards[0.0, -2.0] == pytest.approx(away, abs=1e-12)
    assert rewards[1.0, 2.0] == pytest.approx(away, abs=1e-12)
    assert rewards[-1.0, -2.0] == pytest.approx(away, abs=1e-12)
    towards = rewards[1.0, -2.0]
    assert towards[1] == pytest.approx(-2.0, rel=1e-9)
    assert rewards[-1.0, 2.0] == pytest.approx(towards, abs=1e-12)


@pytest.mark.parametrize('env_id', [envs.HALF_CHEETAH_ID, envs.ANT_ID])
def test_reward_is_distance_plus_v5_costs_plus_noise(env_id: str) -> None:
    env = cached_env(env_id, noise_mode='per_step')
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    x_before = env.x_position
    parts = ['reward_distance', 'reward_ctrl']
    if env_id == envs.ANT_ID:
        parts += ['reward_contact', 'reward_survive']
    for t in range(40):
        if t == 20:
            move_x(env, -4.0)
            x_before = -4.0
        action = rng.uniform(-1, 1, size=env.action_space.shape)
        _, reward, _, _, info = env.step(action)
        distance = (abs(info['x_position']) - abs(x_before)) / env.dt
        assert info['reward_distance'] == pytest.approx(distance, rel=1e-12, abs=1e-12)
        assert info['reward_ctrl'] == pytest.approx(
            -env.inner._ctrl_cost_weight * np.sum(action ** 2), rel=1e-12)
        expected = sum(info[p] for p in parts) + info['reward_noise']
        assert reward == pytest.approx(expected, rel=1e-12, abs=1e-12)
        assert (info['reward_noise'] != 0.0) == info['in_noisy_region'] == (t >= 20)
        x_before = info['x_position']


def test_pendulum_reward_termination_and_horizon() -> None:
    env = RiskyInvertedPendulumEnv(noise_scale=0.0)
    obs, _ = env.reset(seed=0)
    total = 0.0
    for t in range(300):
        # A stabilising linear feedback keeps the pole up near the origin.
        action = np.clip([5 * obs[1] + obs[3] + 0.5 * obs[0] + 0.5 * obs[2]], -3, 3)
        obs, reward, terminated, truncated, _ = env.step(action)
        total += reward
        if terminated or truncated:
            break
    assert truncated and not terminated and t == 299 and total == 300.0
    env.reset(seed=0)
    env.set_state(np.array([0.0, 0.25]), np.zeros(2))
    _, reward, terminated, truncated, info = env.step(zero_action(env))
    assert terminated and not truncated and reward == 0.0 and info['angle'] > 0.2
    with pytest.raises(envs.ResetNeededError):
        env.step(zero_action(env))


def test_horizon_and_ant_unhealthy_option() -> None:
    cheetah = cached_env(envs.HALF_CHEETAH_ID)
    cheetah.reset(seed=0)
    for t in range(500):
        _, _, terminated, truncated, info = cheetah.step(zero_action(cheetah))
        assert not terminated and truncated == (t == 499)
    assert info['episode_steps'] == 500
    for terminate, expected in ((False, False), (True, True)):
        ant = RiskyAntEnv(terminate_when_unhealthy=terminate, horizon=5)
        ant.reset(seed=0)
        qpos = ant.data.qpos.copy()
        qpos[2] = 3.0  # torso above the healthy z range (0.2, 1.0)
        ant.set_state(qpos, ant.data.qvel.copy())
        _, _, terminated, truncated, info = ant.step(zero_action(ant))
        assert terminated is expected and info['reward_survive'] == 0.0


@pytest.mark.parametrize('noise_mode', ['entry', 'per_step'])
@pytest.mark.parametrize('env_id', list(CLASSES))
def test_same_seed_same_trajectory_including_noise(env_id: str, noise_mode: str) -> None:
    def rollout(seed: int) -> np.ndarray:
        env = cached_env(env_id, noise_mode=noise_mode)
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(1)
        out = [obs]
        for t in range(60):
            if t == 5:
                move_x(env, REGION[env_id][1])  # visit the region to draw noise
            action = rng.uniform(env.action_space.low, env.action_space.high)
            obs, reward, terminated, truncated, _ = env.step(action)
            out += [obs, [reward]]
            if terminated or truncated:
                out.append(env.reset()[0])
        return np.concatenate(out)

    first = rollout(21)
    np.testing.assert_array_equal(first, rollout(21))
    assert not np.array_equal(first, rollout(22))


@pytest.mark.parametrize('action', [
    np.array([3.5], dtype=np.float32), np.array([np.nan]), np.array([1.0, 0.0]),
    np.array([[0.5]]), np.array([1]), [0.5], 0.5, 'a'])
def test_bad_pendulum_actions_raise_without_stepping(action: object) -> None:
    env = gymnasium.make(envs.INVERTED_PENDULUM_ID)
    obs, _ = env.reset(seed=0)
    if isinstance(action, list):  # a plain list of floats is a valid action
        env.step(action)
        return
    with pytest.raises(envs.InvalidActionError, match='action'):
        env.step(action)
    np.testing.assert_array_equal(env.unwrapped.observation(), obs)  # nothing happened


def test_out_of_bounds_cheetah_action_is_not_clipped() -> None:
    env = cached_env(envs.HALF_CHEETAH_ID)
    env.reset(seed=0)
    action = np.zeros(6)
    action[4] = -1.0001
    with pytest.raises(envs.InvalidActionError, match=r'index \[4\]'):
        env.step(action)


def test_region_noise_record() -> None:
    rng = np.random.default_rng(0)
    entry = RegionNoise(2.0, 'entry')
    draws = [entry.sample(inside, rng) for inside in (False, True, True, False, True)]
    assert [d != 0 for d in draws] == [False, True, False, False, False]
    assert entry.steps_inside == 3 and entry.entered
    entry.reset()
    assert entry.sample(True, rng) != 0.0
    per_step = RegionNoise(2.0, 'per_step')
    assert all(per_step.sample(True, rng) != 0.0 for _ in range(5))
    with pytest.raises(envs.InvalidParameterError, match='noise_mode'):
        RegionNoise(1.0, 'sometimes')
    with pytest.raises(envs.InvalidParameterError):
        RiskyHalfCheetahEnv(noise_mode='always')
    with pytest.raises(envs.InvalidParameterError):
        RiskyInvertedPendulumEnv(noise_scale=-1.0)
