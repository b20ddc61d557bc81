"""What a run needs from the environments, passed in: the core never imports sim_bridge."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np


class EnvHooks(Protocol):
    """The environment side of a run (sim_bridge.hooks.ENV_HOOKS is the one we ship)."""

    def vector_env(self, env_id: str, num_envs: int, seed: int, env_kwargs: dict,
                   stream: int = 0) -> Any:
        """Return a vector env of num_envs slots (reset/step/snapshot/restore by slot)."""

    def neutral_table(self, temperature: float, gamma: float) -> np.ndarray:
        """Return the maze's precomputed risk-neutral policy, (states, actions)."""

    def episode_len(self, episodes: int, total: int) -> float:
        """Return the Driving Game curriculum's episode length after `episodes` of `total`."""
