"""The in-process backends of a VectorEnv: per-slot gym envs, a domain's batched object, gym's.

Each implements sim_bridge.envs.common.SlotBackend over its slots; sim_bridge.shards runs
them in worker processes too.
"""

from __future__ import annotations

import functools
from typing import Any, Callable, NamedTuple, Sequence

import gymnasium
from gymnasium import spaces
import numpy as np

from sim_bridge.envs import batched_slots
from sim_bridge.envs.common import (InvalidParameterError, rng_state, set_rng_state, SlotBackend,
                                    SlotSteps)


# Key under which _IdleWrapper passes a slot's true step result through gymnasium's
# vector info merging (an object array keeps each slot's dict and flags untouched).
_SLOT_KEY = 'mixcvar_slot'


class _SlotResult(NamedTuple):
    """One slot's outcome, carried through gymnasium vector envs by _IdleWrapper."""

    stepped: bool
    terminated: bool
    truncated: bool
    info: dict[str, Any]


def make_env(env_id: str, env_kwargs: dict[str, Any]) -> gymnasium.Env:
    """Create one slot's environment (no passive checker: the VectorEnv validates)."""
    # Imported for the side effect of registering the ids in a fresh worker process.
    import sim_bridge.envs  # noqa: F401

    return gymnasium.make(env_id, disable_env_checker=True, **env_kwargs)


class _IdleWrapper(gymnasium.Wrapper):
    """Make a finished env a no-op inside gymnasium's vector envs.

    gymnasium steps every sub-env on every call and, with autoreset disabled, asserts
    that none is stepped after it ended. This wrapper reports terminated/truncated as
    False to gymnasium, passes the true flags in ``info[_SLOT_KEY]``, and ignores steps
    (returning its last observation and reward 0) while its episode is over.
    """

    def __init__(self, env: gymnasium.Env) -> None:
        """Wrap ``env``; it starts idle until its first reset."""
        super().__init__(env)
        self._idle = True
        self._last_obs: Any = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the env and become active."""
        obs, info = self.env.reset(**kwargs)
        self._idle = False
        self._last_obs = obs
        return obs, {_SLOT_KEY: _SlotResult(False, False, False, info)}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Step the env, or do nothing if its episode is over."""
        if self._idle:
            obs = self._last_obs
            if obs is None:
                obs = self.observation_space.sample() * 0
            return obs, 0.0, False, False, {_SLOT_KEY: _SlotResult(False, False, False, {})}
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._last_obs = obs
        self._idle = bool(terminated or truncated)
        result = _SlotResult(True, bool(terminated), bool(truncated), info)
        return obs, float(reward), False, False, {_SLOT_KEY: result}


def _wrapped_env(env_id: str, env_kwargs: dict[str, Any]) -> gymnasium.Env:
    """Create one slot's env wrapped for gymnasium's vector envs (picklable factory)."""
    return _IdleWrapper(make_env(env_id, env_kwargs))


def slot_arrays(space: spaces.Space, count: int) -> SlotSteps:
    """Return a SlotSteps of ``count`` slots that did not step (zeros, no infos)."""
    return SlotSteps(np.zeros((count, *space.shape), dtype=space.dtype), np.zeros(count),
                     np.zeros(count, dtype=bool), np.zeros(count, dtype=bool),
                     [{} for _ in range(count)])


class LoopBackend:
    """The slots' envs in this process, only the active ones stepped."""

    def __init__(self, env_id: str, num_envs: int, env_kwargs: dict[str, Any]) -> None:
        """Create ``num_envs`` envs."""
        self.envs = [make_env(env_id, env_kwargs) for _ in range(num_envs)]
        first = self.envs[0]
        self.observation_space = first.observation_space
        self.action_space = first.action_space
        self.dt = control_period(first)

    def reset(self, slots: Sequence[int], seeds: Sequence[int | None],
              options: Sequence[dict[str, Any] | None] | None = None
              ) -> list[tuple[Any, dict[str, Any]]]:
        """Reset the given slots (each with its reset options); return their (obs, info)."""
        options = options if options is not None else [None] * len(slots)
        return [self.envs[i].reset(seed=s, options=o) for i, s, o in zip(slots, seeds, options)]

    def step(self, actions: np.ndarray, active: np.ndarray) -> SlotSteps:
        """Step the active slots, each env on its own."""
        out = slot_arrays(self.observation_space, len(self.envs))
        for i in np.flatnonzero(active).tolist():
            obs, out.reward[i], out.terminated[i], out.truncated[i], out.infos[i] = \
                self.envs[i].step(actions[i])
            out.obs[i] = obs
        return out

    def rng_states(self) -> list[dict[str, Any]]:
        """Return every env's rng_state()."""
        return [rng_state(env) for env in self.envs]

    def set_rng_states(self, states: Sequence[dict[str, Any]]) -> None:
        """Put every env's generators back (restore)."""
        for env, state in zip(self.envs, states):
            set_rng_state(env, state)

    def close(self) -> None:
        """Close every env."""
        for env in self.envs:
            env.close()


def control_period(env: gymnasium.Env) -> float:
    """Return an env's seconds per step (MuJoCo: frame_skip * timestep), 0 if it has none."""
    return float(getattr(env.unwrapped, 'dt', 0.0) or 0.0)


def slot_backend(env_id: str, num_envs: int, env_kwargs: dict[str, Any],
                 batched: bool) -> SlotBackend:
    """Return the in-process backend of ``num_envs`` slots: batched where the id has one."""
    cls = batched_slots(env_id) if batched else None
    if cls is not None:
        return cls(num_envs, env_kwargs)
    return LoopBackend(env_id, num_envs, env_kwargs)


class GymVectorBackend:
    """gymnasium's SyncVectorEnv or AsyncVectorEnv with autoreset disabled."""

    def __init__(self, env_id: str, num_envs: int, env_kwargs: dict[str, Any],
                 asynchronous: bool) -> None:
        """Create the gymnasium vector env of ``num_envs`` wrapped envs."""
        # A probe env in this process fails fast, with our own exception types, on bad
        # kwargs (a worker process would report them as a generic error).
        probe = make_env(env_id, env_kwargs)
        probe.close()
        self.observation_space = probe.observation_space
        self.action_space = probe.action_space
        self.dt = control_period(probe)
        self.asynchronous = asynchronous
        fns: list[Callable[[], gymnasium.Env]] = [
            functools.partial(_wrapped_env, env_id, env_kwargs) for _ in range(num_envs)]
        mode = gymnasium.vector.AutoresetMode.DISABLED
        self.num_envs = num_envs
        self.vec: gymnasium.vector.VectorEnv
        if asynchronous:
            self.vec = gymnasium.vector.AsyncVectorEnv(fns, autoreset_mode=mode)
        else:
            self.vec = gymnasium.vector.SyncVectorEnv(fns, autoreset_mode=mode)

    def reset(self, slots: Sequence[int], seeds: Sequence[int | None],
              options: Sequence[dict[str, Any] | None] | None = None
              ) -> list[tuple[Any, dict[str, Any]]]:
        """Reset the given slots through reset_mask; return their (obs, info)."""
        if options is not None and any(o for o in options):
            raise InvalidParameterError('per-slot reset options need the batched or loop '
                                        'backend: gymnasium\'s vector envs take one options '
                                        'dict')
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[list(slots)] = True
        seed_list: list[int | None] = [None] * self.num_envs
        for i, s in zip(slots, seeds):
            seed_list[i] = s
        obs, infos = self.vec.reset(seed=seed_list, options={'reset_mask': mask})
        return [(obs[i], infos[_SLOT_KEY][i].info) for i in slots]

    def step(self, actions: np.ndarray, active: np.ndarray) -> SlotSteps:
        """Step all slots (idle ones are no-ops inside _IdleWrapper)."""
        obs, reward, _, _, infos = self.vec.step(actions)
        out = slot_arrays(self.observation_space, self.num_envs)
        for i in range(self.num_envs):
            slot: _SlotResult = infos[_SLOT_KEY][i]
            if slot.stepped:
                out.obs[i], out.reward[i] = obs[i], reward[i]
                out.terminated[i], out.truncated[i], out.infos[i] = (
                    slot.terminated, slot.truncated, slot.info)
        return out

    def rng_states(self) -> list[dict[str, Any]]:
        """Return every env's rng_state() (gym_sync: the envs are in this process)."""
        return [rng_state(env) for env in self._envs()]

    def set_rng_states(self, states: Sequence[dict[str, Any]]) -> None:
        """Put every env's generators back (restore)."""
        for env, state in zip(self._envs(), states):
            set_rng_state(env, state)

    def _envs(self) -> list[gymnasium.Env]:
        """Return the envs of a SyncVectorEnv; AsyncVectorEnv's run in workers."""
        if self.asynchronous:
            raise InvalidParameterError('snapshots need the envs in this process; the '
                                        "'gym_async' backend runs them in workers")
        return list(self.vec.envs)

    def close(self) -> None:
        """Close the gymnasium vector env (and its workers)."""
        self.vec.close()
