"""The acting side of the off-policy learners (SAC, DRL-mkv, DRL-lim), learning or deployed."""

from __future__ import annotations

import gymnasium
import numpy as np
import torch

from mixcvar_ros.core.experiment import ExperimentConfig
from mixcvar_ros.core.runs.build import ACTING_COMPONENT, acting_module, build_agent
from mixcvar_ros.core.runs.checkpoint import BlobInfo, load_checkpoint, load_into


class OffPolicyActor:
    """The acting side of an off-policy learner: its weights, action rule and exploration.

    A state that requires version -1 comes before learning_starts: its actions are uniform
    over the action space. Otherwise the agent acts at env_steps = version * weights_every_steps
    (DRL's epsilon schedule). Every draw comes from the generator the caller seeds per state.
    """

    def __init__(self, cfg: ExperimentConfig, obs_space: gymnasium.Space,
                 act_space: gymnasium.Space):
        self.cfg = cfg
        self.act_space = act_space
        self.agent = build_agent(cfg, obs_space, act_space)
        self.module = acting_module(self.agent)
        self.component = ACTING_COMPONENT[cfg.algorithm]
        self.tracks_k = cfg.algorithm == 'drl_lim'
        self.discrete = isinstance(act_space, gymnasium.spaces.Discrete)
        self.obs_dim = int(np.prod(obs_space.shape))
        if not self.discrete:   # (low, high - low) of the uniform actions before learning
            low = torch.as_tensor(act_space.low, dtype=torch.float64)
            self._box = (low, torch.as_tensor(act_space.high, dtype=torch.float64) - low)

    def load(self, blob: bytes) -> BlobInfo:
        """Install a weights blob from the learner (checked before anything changes)."""
        return load_into(self.module, blob, self.component)

    def load_file(self, path: str) -> BlobInfo:
        """Install a checkpoint file (checkpoints/policy.safetensors of an off-policy run)."""
        return load_checkpoint(path, self.module, self.component)

    def random_actions(self, n: int, generator: torch.Generator) -> np.ndarray:
        """Return n uniform actions, (n, act_width)."""
        if self.discrete:
            return torch.randint(int(self.act_space.n), (n, 1), generator=generator).numpy()
        low, span = self._box
        u = torch.rand((n, len(low)), generator=generator, dtype=torch.float64)
        return (low + u * span).numpy()

    def initial_k(self, obs: np.ndarray) -> np.ndarray:
        """Return DRL-lim's k0 for episode-start observations."""
        with torch.inference_mode():
            k = self.agent.initial_k(torch.as_tensor(obs, dtype=torch.float32))
        return k.double().numpy().reshape(-1)

    def act(self, obs: np.ndarray, k: np.ndarray | None, version: int, deterministic: bool,
            generator: torch.Generator) -> np.ndarray:
        """Return actions (n, act_width) for observations, by the learner's version rule."""
        n = len(obs)
        if version < 0 and not deterministic:
            return self.random_actions(n, generator)
        obs_t = torch.as_tensor(obs, dtype=torch.float32)
        with torch.inference_mode():
            if self.cfg.algorithm == 'sac':
                actions = self.module.act(obs_t, deterministic, generator)
            else:
                k_t = None if k is None else torch.as_tensor(k, dtype=torch.float32)
                steps = max(version, 0) * self.cfg.weights_every_steps
                actions = self.agent.act(obs_t, k_t, steps, deterministic, generator)
        return actions.double().numpy().reshape(n, -1)
