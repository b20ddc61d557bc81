"""The paper's risk-modified environments, registered with gymnasium on import.

``import sim_bridge.envs`` registers the ids in ENV_IDS, so that for example
``gymnasium.make('mixcvar/RiskyMaze-v0')`` works; :func:`make` does the same but raises
:class:`UnknownEnvironmentError` (a ValueError) for an unknown id. Heavy simulators
(Box2D, MuJoCo) are imported only when their environment is built.
"""

from __future__ import annotations

import difflib
import importlib
from typing import Any

import gymnasium

from sim_bridge.envs.common import (
    EnvironmentInputError, InvalidActionError, InvalidParameterError, NOISE_MODES,
    RegionNoise, ResetNeededError, UnknownEnvironmentError)
from sim_bridge.envs.driving import DrivingBatch, DrivingContext, DrivingGameEnv
from sim_bridge.envs.lunar_lander import RiskyLunarLanderEnv
from sim_bridge.envs.maze import (
    LONG_PATH, MAZE_LAYOUT, optimal_q_values, risk_neutral_policy, RiskyMazeEnv, SHORT_PATH)
from sim_bridge.envs.mujoco_risk import (
    RiskyAntEnv, RiskyHalfCheetahEnv, RiskyInvertedPendulumEnv, RiskyMujocoEnv)

MAZE_ID = 'mixcvar/RiskyMaze-v0'
LUNAR_LANDER_ID = 'mixcvar/RiskyLunarLander-v0'
INVERTED_PENDULUM_ID = 'mixcvar/RiskyInvertedPendulum-v0'
HALF_CHEETAH_ID = 'mixcvar/RiskyHalfCheetah-v0'
ANT_ID = 'mixcvar/RiskyAnt-v0'
DRIVING_ID = 'mixcvar/DrivingGame-v0'

ENTRY_POINTS: dict[str, str] = {
    MAZE_ID: 'sim_bridge.envs.maze:RiskyMazeEnv',
    LUNAR_LANDER_ID: 'sim_bridge.envs.lunar_lander:RiskyLunarLanderEnv',
    INVERTED_PENDULUM_ID: 'sim_bridge.envs.mujoco_risk:RiskyInvertedPendulumEnv',
    HALF_CHEETAH_ID: 'sim_bridge.envs.mujoco_risk:RiskyHalfCheetahEnv',
    ANT_ID: 'sim_bridge.envs.mujoco_risk:RiskyAntEnv',
    DRIVING_ID: 'sim_bridge.envs.driving:DrivingGameEnv',
}
ENV_IDS: tuple[str, ...] = tuple(ENTRY_POINTS)
"""Every environment id this package registers."""
BATCHED_ENTRY_POINTS: dict[str, str] = {
    INVERTED_PENDULUM_ID: 'sim_bridge.envs.mujoco_batch:InvertedPendulumSlots',
    HALF_CHEETAH_ID: 'sim_bridge.envs.mujoco_batch:HalfCheetahSlots',
    ANT_ID: 'sim_bridge.envs.mujoco_batch:AntSlots',
    DRIVING_ID: 'sim_bridge.envs.driving:DrivingSlots',
}
"""The ids whose B slots one object steps (a SlotBackend, ``cls(B, env_kwargs)``) with the
results of B per-slot envs; VectorEnv's default backend uses it."""

__all__ = [
    'ANT_ID', 'BATCHED_ENTRY_POINTS', 'DRIVING_ID', 'DrivingBatch', 'DrivingContext',
    'DrivingGameEnv', 'ENV_IDS', 'EnvironmentInputError', 'HALF_CHEETAH_ID',
    'INVERTED_PENDULUM_ID', 'InvalidActionError', 'InvalidParameterError', 'LONG_PATH',
    'LUNAR_LANDER_ID', 'MAZE_ID', 'MAZE_LAYOUT', 'NOISE_MODES', 'RegionNoise',
    'ResetNeededError', 'RiskyAntEnv', 'RiskyHalfCheetahEnv', 'RiskyInvertedPendulumEnv',
    'RiskyLunarLanderEnv', 'RiskyMazeEnv', 'RiskyMujocoEnv', 'SHORT_PATH',
    'UnknownEnvironmentError', 'batched_slots', 'check_env_id', 'env_spaces', 'make',
    'optimal_q_values', 'register_envs', 'risk_neutral_policy',
]


def register_envs() -> None:
    """Register every id of ENV_IDS with gymnasium (a no-op for ids already there)."""
    for env_id, entry_point in ENTRY_POINTS.items():
        if env_id not in gymnasium.registry:
            # The horizon is the envs' own ``horizon`` argument (no TimeLimit wrapper), so
            # the episode-end info (risk_averse, landing side, final X) is always complete.
            gymnasium.register(id=env_id, entry_point=entry_point)


def check_env_id(env_id: str) -> str:
    """Return ``env_id`` if gymnasium knows it, else raise UnknownEnvironmentError."""
    if isinstance(env_id, str) and env_id in gymnasium.registry:
        return env_id
    close = difflib.get_close_matches(str(env_id), list(ENV_IDS), n=1)
    hint = f' Did you mean {close[0]!r}?' if close else ''
    raise UnknownEnvironmentError(
        f'unknown environment id {env_id!r}.{hint} This package provides: {", ".join(ENV_IDS)}')


def batched_slots(env_id: str) -> type | None:
    """Return the batched SlotBackend class of ``env_id`` (imported now), None if it has none."""
    entry = BATCHED_ENTRY_POINTS.get(env_id)
    if entry is None:
        return None
    module, name = entry.split(':')
    return getattr(importlib.import_module(module), name)


def make(env_id: str, **kwargs: Any) -> gymnasium.Env:
    """Create an environment like gymnasium.make, with UnknownEnvironmentError for bad ids."""
    return gymnasium.make(check_env_id(env_id), **kwargs)


def env_spaces(env_id: str, env_kwargs: dict) -> tuple[gymnasium.Space, gymnasium.Space]:
    """Return the observation and action spaces of an env id (a probe env, closed at once)."""
    env = make(env_id, **env_kwargs)
    try:
        return env.observation_space, env.action_space
    finally:
        env.close()


register_envs()
