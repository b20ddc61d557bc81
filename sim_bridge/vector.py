"""Step a batch of B environments of one id together, with explicit episode boundaries.

No autoreset: a finished slot idles until ``reset([i])``, so a caller can collect batches of
one policy version. Slot ``i`` is seeded once with ``slot_seed(seed, i)``, independent of B.
Backends give the same results at different speeds (docs/environments.md): ``batched`` (the
default: one object steps all slots where the id has one, BATCHED_ENTRY_POINTS, else as
``loop``), ``loop`` (per-slot gym envs), ``gym_sync`` and ``gym_async``; ``shards`` K > 1 runs
batched or loop over K groups of slots, K - 1 in worker processes.
"""

from __future__ import annotations

from typing import Any, NamedTuple, Sequence

from gymnasium import spaces
import numpy as np

from sim_bridge.backends import GymVectorBackend, slot_arrays, slot_backend
from sim_bridge.envs import batched_slots, check_env_id
from sim_bridge.envs.common import InvalidActionError, InvalidParameterError, SlotBackend
from sim_bridge.shards import ShardedBackend


BACKENDS = ('batched', 'loop', 'gym_sync', 'gym_async')


DEFAULT_BACKEND = 'batched'


IN_PROCESS_BACKENDS = ('batched', 'loop')
"""The backends that step any subset of the active slots, and can be sharded."""


class VectorStep(NamedTuple):
    """The result of one VectorEnv.step over all B slots."""

    obs: np.ndarray
    """(B, *obs_shape): next observation; a slot that just ended has its final one."""
    reward: np.ndarray
    """(B,) float64, 0 for slots that did not step."""
    terminated: np.ndarray
    """(B,) bool."""
    truncated: np.ndarray
    """(B,) bool."""
    stepped: np.ndarray
    """(B,) bool: which slots actually stepped in this call."""
    infos: list[dict[str, Any]]
    """Per-slot info of this step ({} for slots that did not step)."""


def slot_seed(seed: int, slot: int, stream: int = 0) -> int:
    """Return the seed of slot ``slot``'s first reset: child ``slot`` of SeedSequence(seed).

    ``stream`` k > 0 gives independent streams (child (slot, k)): a bridge restarted without
    a state to resume from draws new episodes, never repeats of the ones it already ran.
    """
    key = (slot,) if stream == 0 else (slot, stream)
    sequence = np.random.SeedSequence(seed, spawn_key=key)
    return int(sequence.generate_state(1, dtype=np.uint64)[0])


class VectorEnv:
    """B environments of one id, stepped together, each slot idle until told to reset."""

    def __init__(self, env_id: str, num_envs: int, seed: int,
                 env_kwargs: dict[str, Any] | None = None,
                 backend: str = DEFAULT_BACKEND, stream: int = 0, shards: int = 1) -> None:
        """Create ``num_envs`` environments of ``env_id`` (kwargs ``env_kwargs``).

        ``stream`` selects independent seed streams for the slots (slot_seed); 0 is the
        default, which every earlier result used. ``shards`` > 1 (batched or loop backend)
        steps the slots in that many processes, the same envs and results.
        """
        check_env_id(env_id)
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) \
                or num_envs < 1:
            raise InvalidParameterError(f'num_envs must be a positive integer, got {num_envs!r}')
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise InvalidParameterError(f'seed must be a non-negative integer, got {seed!r}')
        if backend not in BACKENDS:
            raise InvalidParameterError(f'backend must be one of {BACKENDS}, got {backend!r}')
        if isinstance(shards, bool) or not isinstance(shards, (int, np.integer)) or not (
                1 <= shards <= num_envs) or (shards > 1 and backend not in IN_PROCESS_BACKENDS):
            raise InvalidParameterError(f'shards must be an integer in [1, num_envs={num_envs}] '
                                        f'(more than 1 with the batched or loop backend), got '
                                        f'{shards!r}')
        self.shards = int(shards)
        self.env_id = env_id
        self.num_envs = int(num_envs)
        self.seed = int(seed)
        self.stream = int(stream)
        self.backend = backend
        self.env_kwargs = dict(env_kwargs or {})
        self.batched = backend == 'batched' and batched_slots(env_id) is not None
        """Whether one object steps the slots (of each shard), not one gym env per slot."""
        self._backend: SlotBackend
        if self.shards > 1:
            self._backend = ShardedBackend(env_id, self.num_envs, self.env_kwargs, self.shards,
                                           self.batched)
        elif backend in IN_PROCESS_BACKENDS:
            self._backend = slot_backend(env_id, self.num_envs, self.env_kwargs, self.batched)
        else:
            self._backend = GymVectorBackend(env_id, self.num_envs, self.env_kwargs,
                                             asynchronous=backend == 'gym_async')
        self.single_observation_space: spaces.Space = self._backend.observation_space
        self.single_action_space: spaces.Space = self._backend.action_space
        # Control period in seconds (MuJoCo: frame_skip * timestep); 0 where the env has none.
        self.dt = float(self._backend.dt)
        if not isinstance(self.single_action_space, (spaces.Discrete, spaces.Box)):
            self._backend.close()
            raise InvalidParameterError(
                f'{env_id}: only Discrete and Box action spaces are supported, '
                f'got {self.single_action_space}')
        if isinstance(self.single_action_space, spaces.Box):
            self._low = self.single_action_space.low.reshape(-1).astype(np.float64)
            self._high = self.single_action_space.high.reshape(-1).astype(np.float64)
            self._bounded = bool(np.isfinite(self._low).all() and np.isfinite(self._high).all())
        obs_space = self.single_observation_space
        self._obs = np.zeros((self.num_envs, *obs_space.shape), dtype=obs_space.dtype)
        self.active = np.zeros(self.num_envs, dtype=bool)
        self.episode_index = np.full(self.num_envs, -1, dtype=np.int64)
        """Index of each slot's current (or last) episode, -1 before its first reset."""
        self.episode_steps = np.zeros(self.num_envs, dtype=np.int64)
        """Steps taken in each slot's current (or last) episode."""
        self.reset_infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        """Each slot's info from its latest reset."""
        self._seeded = np.zeros(self.num_envs, dtype=bool)
        self._closed = False

    def reset(self, slots: Sequence[int] | None = None,
              options: Sequence[dict[str, Any] | None] | None = None) -> np.ndarray:
        """Start a new episode in ``slots`` (all if None); return the obs of ALL slots.

        ``options``: one reset-options dict (or None) per chosen slot, e.g. the Driving Game's
        context. Resetting a slot that is inside an episode abandons that episode.
        """
        self._check_open()
        chosen = list(range(self.num_envs)) if slots is None else self._check_slots(slots)
        if not chosen:
            return self._obs.copy()
        if options is not None and len(options) != len(chosen):
            raise InvalidParameterError(f'options must hold one entry per slot reset '
                                        f'({len(chosen)}), got {len(options)}')
        seeds: list[int | None] = []
        for i in chosen:
            seeds.append(None if self._seeded[i] else slot_seed(self.seed, i, self.stream))
            self._seeded[i] = True
        for i, (obs, info) in zip(chosen, self._backend.reset(chosen, seeds, options)):
            self._obs[i] = obs
            self.reset_infos[i] = info
            self.active[i] = True
            self.episode_index[i] += 1
            self.episode_steps[i] = 0
        return self._obs.copy()

    def step(self, actions: np.ndarray, mask: np.ndarray | None = None) -> VectorStep:
        """Step every active slot (only those in ``mask`` if given) with its action.

        The actions of idle slots and of slots outside ``mask`` are ignored: those slots keep
        their state, so a caller can step groups of slots at different times.
        """
        self._check_open()
        active = self.active.copy()
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape != (self.num_envs,) or mask.dtype != bool:
                raise InvalidParameterError(f'mask must be a bool array of shape '
                                            f'({self.num_envs},), got {mask.dtype} {mask.shape}')
            if self.backend not in IN_PROCESS_BACKENDS and np.any(active & ~mask):
                raise InvalidParameterError(f'the {self.backend!r} backend steps every active '
                                            f'slot; stepping some of them needs \'loop\' or '
                                            f'\'batched\'')
            active &= mask
        batch = self._check_actions(actions, active)
        count = np.count_nonzero(active)        # (ndarray.any/all cost a Python call more)
        if count == 0:
            out = slot_arrays(self.single_observation_space, self.num_envs)
            return VectorStep(self._obs.copy(), out.reward, out.terminated, out.truncated,
                              active, out.infos)
        out = self._backend.step(batch, active)
        # Every backend steps exactly the active slots; rows of the others are not results.
        if count == self.num_envs:
            self._obs[:] = out.obs
            reward = np.asarray(out.reward, dtype=np.float64)
            terminated = np.asarray(out.terminated, dtype=bool)
            truncated = np.asarray(out.truncated, dtype=bool)
            self.episode_steps += 1
        else:
            self._obs[active] = out.obs[active]
            reward = np.where(active, out.reward, 0.0)
            terminated, truncated = out.terminated & active, out.truncated & active
            self.episode_steps[active] += 1
        self.active[terminated | truncated] = False
        return VectorStep(self._obs.copy(), reward, terminated, truncated, active, out.infos)

    def snapshot(self) -> dict[str, Any]:
        """Return the state that the next episodes depend on; every slot must be idle.

        Between episodes a slot is its generators and counters (a reset rebuilds the rest),
        so ``restore`` of a snapshot makes the following episodes repeat exactly.
        """
        self._check_open()
        if self.active.any():
            busy = np.flatnonzero(self.active).tolist()
            raise InvalidParameterError(f'snapshot needs every slot idle; slots {busy} are in '
                                        f'an episode')
        return {'env_id': self.env_id, 'num_envs': self.num_envs, 'seed': self.seed,
                'stream': self.stream, 'seeded': self._seeded.copy(),
                'episode_index': self.episode_index.copy(),
                'episode_steps': self.episode_steps.copy(), 'obs': self._obs.copy(),
                'slots': self._backend.rng_states()}

    def restore(self, state: dict[str, Any]) -> None:
        """Return to a snapshot() of a VectorEnv of the same id, size and seed."""
        self._check_open()
        for key in ('env_id', 'num_envs', 'seed'):
            if state[key] != getattr(self, key):
                raise InvalidParameterError(f'snapshot of {key} {state[key]!r} does not fit '
                                            f'this VectorEnv ({getattr(self, key)!r})')
        self._backend.set_rng_states(state['slots'])
        self.stream = int(state['stream'])
        self._seeded[:] = state['seeded']
        self.episode_index[:] = state['episode_index']
        self.episode_steps[:] = state['episode_steps']
        self._obs[:] = state['obs']
        self.active[:] = False

    @property
    def observations(self) -> np.ndarray:
        """Return a copy of every slot's current observation, shape (B, *obs_shape)."""
        return self._obs.copy()

    def close(self) -> None:
        """Close every environment (and worker processes); further calls raise."""
        if not self._closed:
            self._closed = True
            self.active[:] = False
            self._backend.close()

    def __enter__(self) -> VectorEnv:
        """Return self (use as a context manager to close on exit)."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Close the environments."""
        self.close()

    def _check_open(self) -> None:
        """Raise if close() was called."""
        if self._closed:
            raise RuntimeError('VectorEnv is closed')

    def _check_slots(self, slots: Sequence[int]) -> list[int]:
        """Return ``slots`` as a list of distinct valid slot indices, else raise."""
        chosen: list[int] = []
        for slot in slots:
            if isinstance(slot, (bool, np.bool_)) or not isinstance(slot, (int, np.integer)) \
                    or not 0 <= slot < self.num_envs:
                raise InvalidParameterError(
                    f'slot {slot!r} is not an index in 0..{self.num_envs - 1}')
            if int(slot) in chosen:
                raise InvalidParameterError(f'slot {slot} is listed twice')
            chosen.append(int(slot))
        return chosen

    def _check_actions(self, actions: Any, active: np.ndarray) -> np.ndarray:
        """Validate the batch of actions; bounds are checked for the slots to step only."""
        if not isinstance(actions, np.ndarray):
            raise InvalidActionError(
                f'actions must be a numpy array, got {type(actions).__name__}')
        space = self.single_action_space
        expected = (self.num_envs, *space.shape)
        if actions.shape != expected:
            raise InvalidActionError(
                f'actions must have shape {expected} (num_envs, *action_shape), '
                f'got {actions.shape}')
        if isinstance(space, spaces.Discrete):
            if actions.dtype.kind not in 'iu':
                raise InvalidActionError(
                    f'actions for {space} must have an integer dtype, got {actions.dtype}')
            low, high = space.start, space.start + space.n - 1
            bad = active & ((actions < low) | (actions > high))
            if bad.any():
                slots = np.flatnonzero(bad).tolist()
                raise InvalidActionError(
                    f'actions {actions[bad].tolist()} of slots {slots} are outside {space} '
                    f'(valid: {low}..{high})')
            return actions
        assert isinstance(space, spaces.Box)
        if actions.dtype.kind != 'f':
            raise InvalidActionError(
                f'actions for {space} must have a floating dtype, got {actions.dtype}')
        flat = actions.reshape(self.num_envs, -1)
        # NaN fails both comparisons; infinities need their own test only for open bounds.
        inside = (flat >= self._low) & (flat <= self._high)
        if not self._bounded:
            inside &= np.isfinite(flat)
        if np.count_nonzero(inside) == inside.size:     # the common case: every action fits
            return actions
        bad = active & ~inside.all(axis=1)
        if np.count_nonzero(bad):
            slots = np.flatnonzero(bad).tolist()
            raise InvalidActionError(
                f'actions of slots {slots} are non-finite or outside the bounds '
                f'[{space.low.tolist()}, {space.high.tolist()}]: {actions[bad].tolist()}')
        return actions
