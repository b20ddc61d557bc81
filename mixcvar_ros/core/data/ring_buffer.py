"""A preallocated ring replay buffer of transitions (SAC's and DRL-lim's off-policy data).

Columns are numpy arrays of `capacity` rows allocated once, so memory is bounded by the
capacity whatever is added; when full, new rows overwrite the oldest. Sampling is uniform
with replacement over the stored rows and draws one index array from the buffer's own
numpy Generator, so a state() taken mid-run and loaded elsewhere continues the same draws.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.runs.runstate import generator_state, restore_generator


class ReplayBatch(NamedTuple):
    """A minibatch of transitions as torch tensors."""

    obs: torch.Tensor         # (B, obs_dim) float32
    actions: torch.Tensor     # (B,) long (discrete) or (B, act_dim) float32
    rewards: torch.Tensor     # (B,) float32
    next_obs: torch.Tensor    # (B, obs_dim) float32
    terminated: torch.Tensor  # (B,) float32, 1.0 = true termination (no bootstrap)
    k: torch.Tensor           # (B,) float32, DRL-lim's tracking variable at s (zeros if unused)


# The columns in the order of ReplayBatch; state() and load_state() use these names.
COLUMNS = ReplayBatch._fields


class ReplayBuffer:
    """Ring buffer of up to `capacity` transitions; act_dim None stores discrete actions."""

    def __init__(self, capacity: int, obs_dim: int, act_dim: int | None, seed: int = 0):
        for name, value in (('capacity', capacity), ('obs_dim', obs_dim)):
            if int(value) < 1:
                raise CoreInputError(f'{name} must be >= 1, got {value}')
        if act_dim is not None and int(act_dim) < 1:
            raise CoreInputError(f'act_dim must be >= 1 or None (discrete), got {act_dim}')
        self.capacity = int(capacity)
        self.obs_dim = int(obs_dim)
        self.act_dim = None if act_dim is None else int(act_dim)
        self.discrete = act_dim is None
        self.rng = np.random.default_rng(seed)
        self.added = 0   # rows ever added; the next row goes to added % capacity
        self._size = 0   # rows stored, min(added, capacity)
        self.columns: dict[str, np.ndarray] = {
            'obs': np.zeros((self.capacity, self.obs_dim), np.float32),
            'actions': (np.zeros(self.capacity, np.int64) if self.discrete
                        else np.zeros((self.capacity, self.act_dim), np.float32)),
            'rewards': np.zeros(self.capacity, np.float32),
            'next_obs': np.zeros((self.capacity, self.obs_dim), np.float32),
            'terminated': np.zeros(self.capacity, np.float32),
            'k': np.zeros(self.capacity, np.float32),
        }

    def __len__(self) -> int:
        """Return the number of rows stored (at most capacity)."""
        return self._size

    @property
    def nbytes(self) -> int:
        """Return the bytes held by the columns (fixed at construction)."""
        return sum(column.nbytes for column in self.columns.values())

    def _checked(self, name: str, value: object, shape: tuple[int, ...]) -> np.ndarray:
        """Return value as the column's dtype, refusing a wrong shape or non-finite values."""
        column = self.columns[name]
        array = np.asarray(value)
        if array.shape != shape:
            raise CoreInputError(f'{name} must have shape {shape}, got {array.shape}')
        if column.dtype == np.int64:
            if not (np.issubdtype(array.dtype, np.integer) or array.dtype == np.bool_):
                if not np.all(np.isfinite(array)) or np.any(array != np.round(array)):
                    raise CoreInputError(f'{name} must hold integer action indices')
            if np.any(array < 0):
                raise CoreInputError(f'{name} must hold non-negative action indices')
            return array.astype(np.int64, copy=False)
        array = array.astype(np.float32, copy=False)
        if not np.all(np.isfinite(array)):
            raise CoreInputError(f'{name} holds NaN or inf values')
        return array

    def add(self, obs: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
            next_obs: np.ndarray, terminated: np.ndarray, k: np.ndarray | None = None) -> None:
        """Append n rows (leading dim n of every argument), overwriting the oldest when full."""
        n = int(np.shape(rewards)[0]) if np.ndim(rewards) == 1 else -1
        if n < 0:
            raise CoreInputError(f'rewards must have shape (n,), got {np.shape(rewards)}')
        act_shape = (n,) if self.discrete else (n, self.act_dim)
        rows = {
            'obs': self._checked('obs', obs, (n, self.obs_dim)),
            'actions': self._checked('actions', actions, act_shape),
            'rewards': self._checked('rewards', rewards, (n,)),
            'next_obs': self._checked('next_obs', next_obs, (n, self.obs_dim)),
            'terminated': self._checked('terminated', terminated, (n,)),
            'k': (np.zeros(n, np.float32) if k is None else self._checked('k', k, (n,))),
        }
        if np.any((rows['terminated'] != 0.0) & (rows['terminated'] != 1.0)):
            raise CoreInputError('terminated must hold 0 or 1')
        # Of a chunk longer than the ring only its last `capacity` rows survive.
        skip = max(0, n - self.capacity)
        start = (self.added + skip) % self.capacity
        count = n - skip
        first = min(count, self.capacity - start)   # rows up to the end of the ring
        for name, values in rows.items():
            column = self.columns[name]
            column[start:start + first] = values[skip:skip + first]
            column[:count - first] = values[skip + first:]
        self.added += n
        self._size = min(self.capacity, self._size + n)

    def sample(self, batch_size: int) -> ReplayBatch:
        """Return batch_size rows drawn uniformly with replacement from the stored rows."""
        if self._size == 0:
            raise CoreInputError('cannot sample from an empty replay buffer')
        if int(batch_size) < 1:
            raise CoreInputError(f'batch_size must be >= 1, got {batch_size}')
        idx = self.rng.integers(0, self._size, int(batch_size))
        return ReplayBatch(*[torch.from_numpy(self.columns[name].take(idx, axis=0))
                             for name in COLUMNS])

    def _order(self) -> np.ndarray:
        """Return the physical row indices of the stored rows, oldest first."""
        oldest = self.added % self.capacity if self._size == self.capacity else 0
        return (oldest + np.arange(self._size)) % self.capacity

    def rows(self, start: int, stop: int) -> dict[str, np.ndarray]:
        """Return the rows added as the start-th to (stop - 1)-th, all still stored."""
        if not (max(0, self.added - self._size) <= start <= stop <= self.added):
            raise CoreInputError(f'rows [{start}, {stop}) are not all stored (added '
                                 f'{self.added}, holding the last {self._size})')
        index = np.arange(start, stop) % self.capacity
        return {name: self.columns[name][index] for name in COLUMNS}

    def state(self) -> dict:
        """Return the stored rows (oldest first), counters and rng state, for resuming."""
        order = self._order()
        return {'capacity': self.capacity, 'obs_dim': self.obs_dim, 'act_dim': self.act_dim,
                'added': self.added, 'rng': generator_state(self.rng),
                **{name: self.columns[name][order] for name in COLUMNS}}

    def load_state(self, state: dict) -> None:
        """Continue from a state() of a buffer of the same capacity and dimensions."""
        for name in ('capacity', 'obs_dim', 'act_dim'):
            if state[name] != getattr(self, name):
                raise CoreInputError(f'state has {name}={state[name]}, '
                                     f'the buffer {getattr(self, name)}')
        size = len(state['rewards'])
        added = int(state['added'])
        if size != min(added, self.capacity):
            raise CoreInputError(f'state holds {size} rows but added={added}')
        for name in COLUMNS:
            rows = np.asarray(state[name])
            if rows.shape != (size, *self.columns[name].shape[1:]):
                raise CoreInputError(f'state {name} has shape {rows.shape}')
        restore_generator(self.rng, state['rng'])
        self.added, self._size = added, size
        # The same physical layout as the original, so the same indices give the same rows.
        order = self._order()
        for name in COLUMNS:
            self.columns[name][order] = state[name]
