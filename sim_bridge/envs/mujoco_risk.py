"""MuJoCo environments with a noisy region on the X axis (the paper's MuJoCo domains).

Each wraps gymnasium's v5 env (made directly, without gymnasium.make's wrappers) and
changes only what the paper changes:
- InvertedPendulum: 300 steps, terminate at |angle| > 0.2, reward 1 per balanced step,
  plus 10*N(0,1) in the region cart X > 0.04.
- HalfCheetah, Ant: the X position kept in the observation, the forward reward replaced
  by the distance reward (|x_t| - |x_{t-1}|) / dt so both directions pay alike, the v5
  control/contact costs (and Ant's healthy reward), 500 steps, plus 50*N(0,1) in X < -3.

``noise_mode``: ``"entry"`` (once per episode; the pendulum's) or ``"per_step"`` (every
step inside; HalfCheetah's and Ant's default), docs/environments.md says why.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from sim_bridge.envs.common import (
    action_checker, check_finite, check_horizon, derive_seed, InvalidParameterError,
    quiet_mujoco_compile, RegionNoise, ResetNeededError)


class RiskyMujocoEnv(gymnasium.Env[np.ndarray, np.ndarray]):
    """Base class: a v5 MuJoCo env, a horizon and Gaussian reward noise in an X region.

    ``region_side`` is ``"above"`` (noisy where X > threshold) or ``"below"`` (X <
    threshold); X is ``qpos[0]`` after the step. Subclasses build the inner env and may
    replace the base reward and termination in :meth:`_shape`.
    """

    metadata: dict[str, Any] = {
        'render_modes': ['human', 'rgb_array', 'depth_array', 'rgbd_tuple']}

    def __init__(self, inner: gymnasium.Env, *, noise_scale: float, noise_mode: str,
                 region_threshold: float, region_side: str, horizon: int) -> None:
        """Wrap ``inner`` (a v5 MujocoEnv) with the noisy region and the horizon."""
        if region_side not in ('above', 'below'):
            raise InvalidParameterError(
                f'region_side must be "above" or "below", got {region_side!r}')
        self.inner = inner
        self.noise = RegionNoise(noise_scale, noise_mode)
        self.region_threshold = check_finite('region_threshold', region_threshold)
        self.region_side = region_side
        self.horizon = check_horizon(horizon)
        self.observation_space = inner.observation_space
        self.action_space = inner.action_space
        self._check_action = action_checker(self.action_space)
        self.render_mode = inner.render_mode
        self.metadata = dict(inner.metadata)
        self._steps = 0
        self._done = True
        self._started = False

    @property
    def noise_scale(self) -> float:
        """Return the standard deviation of the region noise."""
        return self.noise.scale

    @property
    def noise_mode(self) -> str:
        """Return ``"entry"`` or ``"per_step"``."""
        return self.noise.mode

    @property
    def dt(self) -> float:
        """Return the simulated seconds per step."""
        return float(self.inner.dt)

    @property
    def model(self) -> Any:
        """Return the inner env's ``mujoco.MjModel``."""
        return self.inner.model

    @property
    def data(self) -> Any:
        """Return the inner env's ``mujoco.MjData``."""
        return self.inner.data

    @property
    def x_position(self) -> float:
        """Return the current X position (``qpos[0]``)."""
        return float(self.inner.data.qpos[0])

    def in_region(self, x: float) -> bool:
        """Return whether X position ``x`` lies in the noisy region."""
        if self.region_side == 'above':
            return x > self.region_threshold
        return x < self.region_threshold

    def set_state(self, qpos: np.ndarray, qvel: np.ndarray) -> None:
        """Set the simulator state (for tests and scripted starts)."""
        self.inner.set_state(np.asarray(qpos, dtype=np.float64),
                             np.asarray(qvel, dtype=np.float64))

    def observation(self) -> np.ndarray:
        """Return the observation of the current simulator state."""
        return self.inner._get_obs()

    def reset(self, *, seed: int | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Start an episode; ``seed`` seeds both the initial state and the reward noise."""
        super().reset(seed=seed)
        # The inner env's generator (initial-state noise) is seeded from ours, so the two
        # streams are unrelated and both follow from ``seed``.
        inner_seed = derive_seed(self.np_random) if (seed is not None or not self._started) \
            else None
        obs, inner_info = self.inner.reset(seed=inner_seed, options=options)
        self.noise.reset()
        self._steps = 0
        self._done = False
        self._started = True
        x = self.x_position
        info = {'x_position': x, 'in_noisy_region': self.in_region(x)}
        for key in ('y_position', 'distance_from_origin'):
            if key in inner_info:
                info[key] = inner_info[key]
        return obs, info

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Step the simulator and add the region noise to the (shaped) reward."""
        if self._done:
            raise ResetNeededError(
                f'{type(self).__name__}: call reset() before step()' if not self._started
                else f'{type(self).__name__}: the episode has ended; call reset() before step()')
        ctrl = self._check_action(action)
        x_before = self.x_position
        obs, inner_reward, inner_terminated, _, info = self.inner.step(ctrl)
        reward, terminated = self._shape(obs, float(inner_reward), bool(inner_terminated),
                                         x_before, info)
        self._steps += 1
        x = self.x_position
        inside = self.in_region(x)
        noise = self.noise.sample(inside, self.np_random)
        truncated = not terminated and self._steps >= self.horizon
        self._done = terminated or truncated
        info.update({
            'x_position': x,
            'in_noisy_region': inside,
            'reward_noise': noise,
            'visited_noisy_region': self.noise.entered,
            'steps_in_noisy_region': self.noise.steps_inside,
            'episode_steps': self._steps,
        })
        return obs, reward + noise, terminated, truncated, info

    def _shape(self, obs: np.ndarray, reward: float, terminated: bool, x_before: float,
               info: dict[str, Any]) -> tuple[float, bool]:
        """Return the base reward and termination of a step (default: the inner env's)."""
        return reward, terminated

    def render(self) -> Any:
        """Render through the inner env."""
        return self.inner.render()

    def close(self) -> None:
        """Close the inner env (its viewer, if any)."""
        self.inner.close()


def _build(cls: type, **kwargs: Any) -> gymnasium.Env:
    """Instantiate a v5 env class with MuJoCo's compiler notices kept off stderr."""
    with quiet_mujoco_compile():
        return cls(**kwargs)


class RiskyInvertedPendulumEnv(RiskyMujocoEnv):
    """InvertedPendulum-v5, 300 steps, |angle| > 0.2 ends it, 10*N(0,1) where cart X > 0.04.

    The base reward is v5's: 1 for every step that ends balanced, 0 for the step that
    falls. Observation (4,): cart X, pole angle, and their velocities.
    """

    def __init__(self, noise_scale: float = 10.0, noise_mode: str = 'entry',
                 region_threshold: float = 0.04, horizon: int = 300,
                 angle_limit: float = 0.2, reset_noise_scale: float = 0.01,
                 render_mode: str | None = None, **v5_kwargs: Any) -> None:
        """Build the pendulum; the risk parameters default to the paper's values."""
        from gymnasium.envs.mujoco.inverted_pendulum_v5 import InvertedPendulumEnv

        self.angle_limit = check_finite('angle_limit', angle_limit)
        inner = _build(InvertedPendulumEnv, reset_noise_scale=reset_noise_scale,
                       render_mode=render_mode, **v5_kwargs)
        super().__init__(inner, noise_scale=noise_scale, noise_mode=noise_mode,
                         region_threshold=region_threshold, region_side='above',
                         horizon=horizon)

    def _shape(self, obs: np.ndarray, reward: float, terminated: bool, x_before: float,
               info: dict[str, Any]) -> tuple[float, bool]:
        """Terminate beyond ``angle_limit``; pay 1 for a step that ends balanced."""
        fallen = bool(not np.isfinite(obs).all() or abs(obs[1]) > self.angle_limit)
        info['angle'] = float(obs[1])
        info['reward_survive'] = float(not fallen)
        return float(not fallen), fallen


class _RiskyLocomotionEnv(RiskyMujocoEnv):
    """Shared part of HalfCheetah and Ant: the distance reward replaces the forward one."""

    def __init__(self, inner: gymnasium.Env, forward_reward_weight: float, **kwargs: Any
                 ) -> None:
        """Wrap ``inner``, built with forward_reward_weight=0 so it pays only its costs."""
        self.forward_reward_weight = check_finite('forward_reward_weight',
                                                  forward_reward_weight)
        super().__init__(inner, **kwargs)

    def _shape(self, obs: np.ndarray, reward: float, terminated: bool, x_before: float,
               info: dict[str, Any]) -> tuple[float, bool]:
        """Add the distance reward (|x_t| - |x_{t-1}|) / dt to the inner env's costs."""
        distance = (abs(self.x_position) - abs(x_before)) / self.dt
        distance_reward = self.forward_reward_weight * distance
        info['reward_distance'] = distance_reward
        # The inner env was built with forward_reward_weight=0: its reward_forward is 0.
        info['reward_forward'] = distance_reward
        return reward + distance_reward, terminated


class RiskyHalfCheetahEnv(_RiskyLocomotionEnv):
    """HalfCheetah-v5 with X in the observation (18,), distance reward, 50*N(0,1) in X < -3."""

    def __init__(self, noise_scale: float = 50.0, noise_mode: str = 'per_step',
                 region_threshold: float = -3.0, horizon: int = 500,
                 forward_reward_weight: float = 1.0, ctrl_cost_weight: float = 0.1,
                 reset_noise_scale: float = 0.1, render_mode: str | None = None,
                 **v5_kwargs: Any) -> None:
        """Build the cheetah; the risk parameters default to the paper's values."""
        from gymnasium.envs.mujoco.half_cheetah_v5 import HalfCheetahEnv

        v5_kwargs.setdefault('exclude_current_positions_from_observation', False)
        inner = _build(HalfCheetahEnv, forward_reward_weight=0.0,
                       ctrl_cost_weight=ctrl_cost_weight, reset_noise_scale=reset_noise_scale,
                       render_mode=render_mode, **v5_kwargs)
        super().__init__(inner, forward_reward_weight, noise_scale=noise_scale,
                         noise_mode=noise_mode, region_threshold=region_threshold,
                         region_side='below', horizon=horizon)


class RiskyAntEnv(_RiskyLocomotionEnv):
    """Ant-v5 with X, Y in the observation (107,), distance reward, 50*N(0,1) in X < -3.

    The episode ends only at the horizon unless ``terminate_when_unhealthy=True`` (the
    paper: "The game ends when a maximum episode length 500 is reached"). The healthy
    reward, control and contact costs are v5's.
    """

    def __init__(self, noise_scale: float = 50.0, noise_mode: str = 'per_step',
                 region_threshold: float = -3.0, horizon: int = 500,
                 terminate_when_unhealthy: bool = False, forward_reward_weight: float = 1.0,
                 ctrl_cost_weight: float = 0.5, contact_cost_weight: float = 5e-4,
                 healthy_reward: float = 1.0, reset_noise_scale: float = 0.1,
                 render_mode: str | None = None, **v5_kwargs: Any) -> None:
        """Build the ant; the risk parameters default to the paper's values."""
        from gymnasium.envs.mujoco.ant_v5 import AntEnv

        v5_kwargs.setdefault('exclude_current_positions_from_observation', False)
        inner = _build(AntEnv, forward_reward_weight=0.0,
                       terminate_when_unhealthy=bool(terminate_when_unhealthy),
                       ctrl_cost_weight=ctrl_cost_weight,
                       contact_cost_weight=contact_cost_weight, healthy_reward=healthy_reward,
                       reset_noise_scale=reset_noise_scale, render_mode=render_mode,
                       **v5_kwargs)
        self.terminate_when_unhealthy = bool(terminate_when_unhealthy)
        super().__init__(inner, forward_reward_weight, noise_scale=noise_scale,
                         noise_mode=noise_mode, region_threshold=region_threshold,
                         region_side='below', horizon=horizon)
