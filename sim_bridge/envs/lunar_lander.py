"""LunarLander-v3 (discrete) with a noisy bonus for landing right of the pad centre.

The ground is split by the vertical line through the centre of the landing pad
(observation x = 0). The first step at which both legs touch the ground counts as the
landing; if the lander's x is then > ``split_x``, ``noise_scale * N(0,1)`` is added to
that step's reward, once per episode.
"""

from __future__ import annotations

import os
from typing import Any
import warnings

import gymnasium
import numpy as np

from sim_bridge.envs.common import (
    check_discrete_action, check_finite, check_horizon, check_nonnegative, derive_seed,
    ResetNeededError)

LANDING_SIDES = ('left', 'right')
MAIN_ENGINE_COST, SIDE_ENGINE_COST = 0.30, 0.03       # gymnasium's fuel cost per frame (discrete)
RETURN_PARTS = ('shaping', 'fuel', 'terminal', 'noise')


def shaping(obs: np.ndarray) -> np.ndarray:
    """Return gymnasium's potential of each observation row: distance, speed, tilt, legs."""
    obs = np.asarray(obs, dtype=np.float64)
    return (-100 * np.hypot(obs[..., 0], obs[..., 1]) - 100 * np.hypot(obs[..., 2], obs[..., 3])
            - 100 * np.abs(obs[..., 4]) + 10 * obs[..., 6] + 10 * obs[..., 7])


def return_parts(observations: np.ndarray, final_observation: np.ndarray, actions: np.ndarray,
                 rewards: np.ndarray, terminated: bool, last_noise: float) -> dict[str, float]:
    """Split an episode's return into gymnasium's terms and our landing noise.

    Each step pays the change of `shaping` minus the fuel, except a terminal step, which pays
    +100 (at rest) or -100 (crash, out of view) instead; `last_noise` is the last step's
    `info['reward_noise']`. The noise part is what remains (it holds float32 rounding too).
    """
    obs = np.concatenate([np.asarray(observations), np.asarray(final_observation)[None]])
    actions = np.asarray(actions).reshape(-1)
    steps = len(actions) - int(terminated)         # steps that pay shaping and fuel
    potential = shaping(obs)
    parts = {'shaping': float(potential[steps] - potential[0]),
             'fuel': -float(MAIN_ENGINE_COST * np.count_nonzero(actions[:steps] == 2)
                            + SIDE_ENGINE_COST * np.count_nonzero(np.isin(actions[:steps],
                                                                          (1, 3)))),
             'terminal': float(rewards[-1] - last_noise) if terminated else 0.0}
    parts['noise'] = float(np.sum(rewards)) - sum(parts.values())
    return parts


class RiskyLunarLanderEnv(gymnasium.Env[np.ndarray, np.int64]):
    """Discrete LunarLander-v3, 500 steps, +100*N(0,1) once for a landing right of centre.

    Observation, actions and the base reward are gymnasium's LunarLander-v3 (8 floats,
    4 actions: noop, left engine, main engine, right engine). ``info`` on every step
    carries ``landed``, ``landing_side`` ('left', 'right' or None), ``landing_x`` (the
    observation x at landing), ``landing_step`` and ``reward_noise`` of this step.
    """

    metadata = {'render_modes': ['human', 'rgb_array'], 'render_fps': 50}

    def __init__(self, noise_scale: float = 100.0, horizon: int = 500, split_x: float = 0.0,
                 gravity: float = -10.0, enable_wind: bool = False, wind_power: float = 15.0,
                 turbulence_power: float = 1.5, render_mode: str | None = None) -> None:
        """Build the lander; the risk parameters default to the paper's values."""
        # Imported here so that importing sim_bridge.envs does not load Box2D and pygame.
        # pygame (imported by gymnasium's box2d package) prints a banner on stdout and warns
        # that pkg_resources is deprecated; neither concerns our users.
        os.environ.setdefault('PYGAME_HIDE_SUPPORT_PROMPT', '1')
        with warnings.catch_warnings():
            warnings.filterwarnings('ignore', message='pkg_resources is deprecated',
                                    category=DeprecationWarning)
            from gymnasium.envs.box2d.lunar_lander import LunarLander

        self.noise_scale = check_nonnegative('noise_scale', noise_scale)
        self.horizon = check_horizon(horizon)
        self.split_x = check_finite('split_x', split_x)
        self.render_mode = render_mode
        self.lander_env = LunarLander(
            render_mode=render_mode, continuous=False, gravity=gravity,
            enable_wind=enable_wind, wind_power=wind_power, turbulence_power=turbulence_power)
        self.observation_space = self.lander_env.observation_space
        self.action_space = self.lander_env.action_space
        self._steps = 0
        self._landing_side: str | None = None
        self._landing_x: float | None = None
        self._landing_step: int | None = None
        self._done = True
        self._started = False

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``seed`` seeds both the terrain/start and the landing noise."""
        super().reset(seed=seed)
        # The lander's own generator is seeded from ours so the two streams are unrelated.
        inner_seed = derive_seed(self.np_random) if (seed is not None or not self._started) \
            else None
        obs, _ = self.lander_env.reset(seed=inner_seed, options=options)
        self._steps = 0
        self._landing_side = None
        self._landing_x = None
        self._landing_step = None
        self._done = False
        self._started = True
        return obs, self._info(0.0)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Step the lander; pay the landing noise on the first two-leg touchdown right."""
        if self._done:
            raise ResetNeededError(
                'RiskyLunarLander: call reset() before step()' if not self._started
                else 'RiskyLunarLander: the episode has ended; call reset() before step()')
        move = check_discrete_action(self.action_space, action)
        obs, reward, terminated, _, _ = self.lander_env.step(move)
        self._steps += 1
        noise = 0.0
        both_legs = obs[6] > 0.5 and obs[7] > 0.5
        if both_legs and self._landing_side is None:
            self._landing_x = float(obs[0])
            self._landing_step = self._steps
            self._landing_side = 'right' if self._landing_x > self.split_x else 'left'
            if self._landing_side == 'right':
                noise = float(self.noise_scale * self.np_random.standard_normal())
        truncated = not terminated and self._steps >= self.horizon
        self._done = bool(terminated or truncated)
        return obs, float(reward) + noise, bool(terminated), truncated, self._info(noise)

    def render(self) -> Any:
        """Render through gymnasium's LunarLander."""
        return self.lander_env.render()

    def close(self) -> None:
        """Close the inner lander (its pygame window, if any)."""
        self.lander_env.close()

    def _info(self, noise: float) -> dict[str, Any]:
        """Describe the landing so far and this step's noise."""
        return {
            'landed': self._landing_side is not None,
            'landing_side': self._landing_side,
            'landing_x': self._landing_x,
            'landing_step': self._landing_step,
            'reward_noise': noise,
            'episode_steps': self._steps,
        }
