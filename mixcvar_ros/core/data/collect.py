"""Exactly-on-policy episode collection from a vectorised environment (no ROS).

`EpisodeCollector.collect(n)` runs B slots until n complete episodes exist, starting no more
than n episodes, so every episode of a batch comes from the same policy version. Slots whose
quota is filled stay idle until the next call.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import gymnasium
import numpy as np
import torch

from mixcvar_ros.core.data.episodes import Episode, summarize_info
from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.models.policies import Policy


def env_action(space: gymnasium.Space, actions: np.ndarray) -> np.ndarray:
    """Map sampled actions onto what the env accepts: clip Gaussian samples into the box.

    Log-probabilities stay those of the unclipped samples, the standard treatment of a
    Gaussian policy on a bounded action space.
    """
    if isinstance(space, gymnasium.spaces.Box):
        return np.clip(actions, space.low, space.high).astype(space.dtype)
    return actions.astype(np.int64)


@dataclass
class SlotTrace:
    """One slot's episode so far: what EpisodeCollector.finish_episode makes an Episode of."""

    observations: list = field(default_factory=list)
    actions: list = field(default_factory=list)
    rewards: list = field(default_factory=list)
    noisy_steps: int = 0

    def add(self, obs, action, reward: float, info: dict) -> None:
        """Append one step (rows of that step's own arrays) and count a noisy-region step."""
        self.observations.append(obs)
        self.actions.append(action)
        self.rewards.append(reward)
        self.noisy_steps += int(bool(info.get('in_noisy_region', False)))


class EpisodeCollector:
    """Collects complete episodes of one policy from a sim_bridge VectorEnv."""

    def __init__(self, vec_env, policy: Policy, seed: int = 0, deterministic: bool = False):
        self.env = vec_env
        self.policy = policy
        self.deterministic = deterministic      # act by the policy's mode, not a sample
        self.generator = torch.Generator().manual_seed(int(seed))
        self.action_space = vec_env.single_action_space
        self.total_steps = 0

    def collect(self, n: int, version: int = 0,
                contexts: Sequence[dict[str, Any]] | None = None) -> list[Episode]:
        """Run the slots until n episodes are complete; return them in completion order.

        contexts: reset options of each of the n episodes, in the order they start.
        """
        env = self.env
        if contexts is not None and len(contexts) != n:
            raise CoreInputError(f'contexts must hold one entry per episode ({n}), '
                                 f'got {len(contexts)}')
        traces = [SlotTrace() for _ in range(env.num_envs)]
        first = list(range(min(n, env.num_envs)))
        obs = env.reset(first, None if contexts is None else list(contexts[:len(first)]))
        started, done = len(first), []
        while len(done) < n:
            with torch.no_grad():
                sampled = self.policy.act(self.policy.obs_tensor(obs), self.deterministic,
                                          self.generator).numpy()
            if not self.policy.discrete:
                sampled = sampled.reshape((env.num_envs,) + self.action_space.shape)
            step = env.step(env_action(self.action_space, sampled))
            acted_on, obs = obs, step.obs
            for i in np.flatnonzero(step.stepped):
                trace = traces[i]
                trace.add(acted_on[i], sampled[i], step.reward[i], step.infos[i])
                if step.terminated[i] or step.truncated[i]:
                    done.append(self.finish_episode(trace, step, i, version))
                    traces[i] = SlotTrace()
                    if started < n:
                        obs = env.reset([i], None if contexts is None else [contexts[started]])
                        started += 1
            self.total_steps += int(step.stepped.sum())
        return done

    @staticmethod
    def finish_episode(trace: SlotTrace, step, i: int, version: int) -> Episode:
        """Return the Episode of a slot's trace ended at this step."""
        return Episode(
            observations=np.asarray(trace.observations),
            actions=np.asarray(trace.actions),
            rewards=np.asarray(trace.rewards, dtype=np.float64),
            final_observation=np.asarray(step.obs[i]),
            terminated=bool(step.terminated[i]),
            policy_version=version,
            info=summarize_info(step.infos[i], trace.noisy_steps),
        )


def rollout_actor(actor, vec_env, n: int, version: int, seed: int = 0,
                  deterministic: bool = False) -> list[Episode]:
    """Run n episodes of a loaded actor on a sim_bridge VectorEnv (DRL-lim's k included).

    The loop of core.data.collect.EpisodeCollector, with k started at each reset and moved by
    each reward; its traces and episode records are the collector's.
    """
    generator = torch.Generator().manual_seed(int(seed))
    b = vec_env.num_envs
    first = list(range(min(n, b)))
    obs = vec_env.reset(first).reshape(b, -1)
    k = np.zeros(b)
    if actor.tracks_k:
        k[first] = actor.initial_k(obs[first].astype(np.float32))
    traces = [SlotTrace() for _ in range(b)]
    started, done = len(first), []
    while len(done) < n:
        active = vec_env.active.copy()
        actions = np.zeros((b, max(1, int(np.prod(actor.act_space.shape)))))
        rows = np.flatnonzero(active)
        actions[rows] = actor.act(obs[rows].astype(np.float32),
                                  k[rows] if actor.tracks_k else None, version,
                                  deterministic, generator)
        shaped = (np.rint(actions[:, 0]).astype(np.int64) if actor.discrete
                  else actions.reshape((b,) + actor.act_space.shape))
        step = vec_env.step(env_action(actor.act_space, shaped), active)
        for i in np.flatnonzero(step.stepped).tolist():
            traces[i].add(obs[i], actions[i], step.reward[i], step.infos[i])
            if actor.tracks_k:
                k[i] = actor.agent.next_k(k[i], step.reward[i], actor.cfg.gamma)
            if step.terminated[i] or step.truncated[i]:
                done.append(EpisodeCollector.finish_episode(traces[i], step, i, version))
                traces[i] = SlotTrace()
                if started < n:
                    vec_env.reset([i])
                    started += 1
                    if actor.tracks_k:
                        k[i] = actor.initial_k(
                            vec_env.observations.reshape(b, -1)[[i]].astype(np.float32))[0]
        obs = vec_env.observations.reshape(b, -1)
    return done[:n]
