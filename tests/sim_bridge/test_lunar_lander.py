"""Tests of mixcvar/RiskyLunarLander-v0: landing side, landing noise, horizon, inputs."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest

import sim_bridge.envs as envs
from sim_bridge.envs.lunar_lander import RiskyLunarLanderEnv

SETTLE_STEPS = 20  # free fall after reset so the legs swing down to their joint limits


def force_landing(env: RiskyLunarLanderEnv, seed: int, offset: float, max_steps: int = 80
                  ) -> tuple[list[float], dict]:
    """Reset, move the lander just above the ground at pad centre + ``offset`` and drop it.

    Returns the rewards of the steps after the move, up to and including the landing
    step, and the info of the landing step.
    """
    from gymnasium.envs.box2d.lunar_lander import LEG_DOWN, SCALE, VIEWPORT_W

    env.reset(seed=seed)
    for _ in range(SETTLE_STEPS):
        env.step(0)
    lander = env.lander_env
    x0, y0 = lander.lander.position
    target_x = VIEWPORT_W / SCALE / 2 + offset
    target_y = lander.helipad_y + LEG_DOWN / SCALE + 0.1
    for body in [lander.lander, *lander.legs]:
        x, y = body.position
        body.position = (x - x0 + target_x, y - y0 + target_y)
        body.linearVelocity = (0.0, 0.0)
        body.angularVelocity = 0.0
    rewards = []
    for _ in range(max_steps):
        _, reward, terminated, truncated, info = env.step(0)
        rewards.append(reward)
        if info['landed']:
            return rewards, info
        assert not (terminated or truncated)
    raise AssertionError('no landing')


def test_registered_with_paper_defaults() -> None:
    env = gymnasium.make(envs.LUNAR_LANDER_ID)
    assert env.observation_space.shape == (8,)
    assert env.action_space == gymnasium.spaces.Discrete(4)
    inner = env.unwrapped
    assert (inner.noise_scale, inner.horizon, inner.split_x) == (100.0, 500, 0.0)
    _, info = env.reset(seed=0)
    assert info['landed'] is False and info['landing_side'] is None


def test_gymnasium_env_checker_is_silent() -> None:
    from gymnasium.utils.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter('error')
        warnings.filterwarnings('ignore', 'builtin type', DeprecationWarning)  # Box2D's SWIG
        env = gymnasium.make(envs.LUNAR_LANDER_ID)
        env.reset(seed=0)
        env.step(0)
        check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize('offset,side', [(-1.0, 'left'), (1.0, 'right'), (-0.3, 'left'),
                                         (0.3, 'right'), (-1.8, 'left'), (1.8, 'right')])
def test_forced_landing_side_and_noise(offset: float, side: str) -> None:
    noisy = RiskyLunarLanderEnv()
    quiet = RiskyLunarLanderEnv(noise_scale=0.0)
    rewards, info = force_landing(noisy, seed=4, offset=offset)
    base, base_info = force_landing(quiet, seed=4, offset=offset)
    assert info['landing_side'] == side == base_info['landing_side']
    assert np.sign(info['landing_x']) == (1 if side == 'right' else -1)
    assert info['landing_step'] == SETTLE_STEPS + len(rewards)
    # Identical dynamics: the rewards differ by the landing noise only, on that step only.
    assert rewards[:-1] == base[:-1]
    noise = rewards[-1] - base[-1]
    assert noise == pytest.approx(info['reward_noise'], abs=1e-9)
    if side == 'right':
        assert abs(noise) > 0.0
    else:
        assert noise == 0.0 and info['reward_noise'] == 0.0


def test_landing_noise_is_paid_once() -> None:
    env = RiskyLunarLanderEnv()
    force_landing(env, seed=2, offset=1.0)
    for _ in range(200):
        _, _, terminated, truncated, info = env.step(0)
        assert info['reward_noise'] == 0.0 and info['landing_side'] == 'right'
        if terminated or truncated:
            break
    assert terminated  # it comes to rest on the pad


def test_right_landing_noise_has_std_100() -> None:
    noisy = RiskyLunarLanderEnv()
    quiet = RiskyLunarLanderEnv(noise_scale=0.0)
    noises = []
    for seed in range(300):
        rewards, _ = force_landing(noisy, seed, offset=1.0)
        base, _ = force_landing(quiet, seed, offset=1.0)
        noises.append(rewards[-1] - base[-1])
    # 300 draws of 100*N(0,1): the sample std has ~4% standard error.
    assert np.std(noises) == pytest.approx(100.0, rel=0.15)
    assert abs(np.mean(noises)) < 4 * 100.0 / np.sqrt(300)


def test_natural_landings_with_gymnasium_heuristic() -> None:
    from gymnasium.envs.box2d.lunar_lander import heuristic

    env = RiskyLunarLanderEnv()
    sides = []
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        for _ in range(500):
            obs, _, terminated, truncated, info = env.step(heuristic(env.lander_env, obs))
            if terminated or truncated:
                break
        assert info['landed']
        assert info['landing_side'] == ('right' if info['landing_x'] > 0 else 'left')
        sides.append(info['landing_side'])
    assert set(sides) <= {'left', 'right'}


def test_horizon_truncates() -> None:
    env = gymnasium.make(envs.LUNAR_LANDER_ID, horizon=7)
    env.reset(seed=0)
    for step in range(7):
        _, _, terminated, truncated, info = env.step(2)
    assert truncated and not terminated and info['episode_steps'] == 7


def test_same_seed_same_trajectory() -> None:
    def rollout(seed: int) -> list[float]:
        env = RiskyLunarLanderEnv()
        obs, _ = env.reset(seed=seed)
        rng = np.random.default_rng(0)
        out = list(obs)
        for _ in range(300):
            obs, reward, terminated, truncated, _ = env.step(int(rng.integers(4)))
            out.extend([*obs, reward])
            if terminated or truncated:
                obs, _ = env.reset()
        return out

    assert rollout(5) == rollout(5)
    assert rollout(5) != rollout(6)


@pytest.mark.parametrize('action', [4, -1, 0.0, np.array([0]), False])
def test_bad_actions_raise(action: object) -> None:
    env = gymnasium.make(envs.LUNAR_LANDER_ID)
    env.reset(seed=0)
    with pytest.raises(envs.InvalidActionError, match='action'):
        env.step(action)


def test_bad_parameters() -> None:
    with pytest.raises(envs.InvalidParameterError):
        RiskyLunarLanderEnv(noise_scale=float('nan'))
    with pytest.raises(envs.InvalidParameterError):
        RiskyLunarLanderEnv(horizon=-5)


@pytest.mark.parametrize('noise_scale', [0.0, 100.0])
def test_return_parts_add_up_to_gymnasiums_reward_terms(noise_scale):
    from sim_bridge.envs.lunar_lander import return_parts

    env = RiskyLunarLanderEnv(noise_scale=noise_scale, horizon=150)
    rng = np.random.default_rng(3)
    seen = {'terminated': 0, 'truncated': 0, 'noisy': 0}
    for seed in range(12):
        obs, info = env.reset(seed=seed)
        observations, actions, rewards, noise = [], [], [], 0.0
        done = False
        while not done:
            # mostly the main engine: some episodes hover to the horizon, some crash
            action = int(rng.choice(4, p=[0.2, 0.1, 0.6, 0.1]))
            observations.append(obs)
            actions.append(action)
            obs, reward, terminated, truncated, info = env.step(action)
            rewards.append(reward)
            noise += info['reward_noise']
            done = terminated or truncated
        seen['terminated' if terminated else 'truncated'] += 1
        seen['noisy'] += noise != 0.0
        parts = return_parts(np.array(observations), obs, np.array(actions), np.array(rewards),
                             terminated, info['reward_noise'])
        assert sum(parts.values()) == pytest.approx(sum(rewards), abs=1e-9)
        assert parts['noise'] == pytest.approx(noise, abs=1e-3)    # float32 obs: ~1e-5
        assert parts['terminal'] in ((-100.0, 100.0) if terminated else (0.0,))
        assert parts['fuel'] == pytest.approx(
            -0.3 * actions[:len(actions) - terminated].count(2)
            - 0.03 * sum(a in (1, 3) for a in actions[:len(actions) - terminated]))
    assert seen['terminated'] and seen['truncated']
    assert bool(seen['noisy']) == (noise_scale > 0)                # a right landing, paid
    env.close()
