"""The environment side of a core run (mixcvar_ros.core.runs.hooks.EnvHooks), from sim_bridge.

The ROS-free core never imports sim_bridge; whoever starts a run passes ENV_HOOKS in.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sim_bridge.envs.driving import curriculum_episode_len
from sim_bridge.envs.maze import risk_neutral_policy
from sim_bridge.vector import VectorEnv


class SimBridgeHooks:
    """sim_bridge's vector env, the maze's value iteration and the Driving curriculum."""

    def vector_env(self, env_id: str, num_envs: int, seed: int, env_kwargs: dict,
                   stream: int = 0) -> Any:
        """Return a sim_bridge VectorEnv of num_envs slots."""
        return VectorEnv(env_id, num_envs, seed, env_kwargs, stream=stream)

    def neutral_table(self, temperature: float, gamma: float) -> np.ndarray:
        """Return the maze's precomputed risk-neutral policy (softmax of Q / temperature)."""
        return risk_neutral_policy(temperature, gamma)

    def episode_len(self, episodes: int, total: int) -> float:
        """Return CeSoR's episode-length curriculum after `episodes` of `total`."""
        return curriculum_episode_len(episodes, total)


ENV_HOOKS = SimBridgeHooks()
