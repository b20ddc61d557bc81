"""An in-memory transition buffer: every transition collected so far, sampled uniformly.

The local (ROS-free) trainer feeds IQL from it; the node graph uses the MCAP store instead.
"""

from __future__ import annotations

import numpy as np

from mixcvar_ros.core.data.episodes import Episode, episode_transitions
from mixcvar_ros.core.algorithms.iql import TransitionBatch


class TransitionBuffer:
    """Append-only arrays of (s, a, r, s', terminal) that grow by doubling."""

    FIELDS = ('obs', 'actions', 'rewards', 'next_obs', 'terminals')

    def __init__(self, discrete: bool, seed: int = 0):
        self.discrete = discrete
        self.size = 0
        self._arrays: dict[str, np.ndarray] = {}
        self.rng = np.random.default_rng(seed)     # sampling; its state goes into checkpoints

    def add_episode(self, episode: Episode) -> None:
        """Append every transition of an episode."""
        rows = episode_transitions(episode)
        n = episode.length
        self.extend({k: np.asarray(v, dtype=bool if k == 'terminals' else np.float32)
                     .reshape((n,) + np.shape(v)[1:]) for k, v in rows.items()})

    def extend(self, rows: dict[str, np.ndarray]) -> None:
        """Append transitions given as arrays of equal length (an episode, a checkpoint part)."""
        n = len(rows['rewards'])
        if not n:
            return
        if not self._arrays:
            self._arrays = {k: np.empty((max(1024, n),) + v.shape[1:], dtype=v.dtype)
                            for k, v in rows.items()}
        capacity = len(self._arrays['rewards'])
        if self.size + n > capacity:
            grow = max(2 * capacity, self.size + n)
            for k, v in self._arrays.items():
                bigger = np.empty((grow,) + v.shape[1:], dtype=v.dtype)
                bigger[:self.size] = v[:self.size]
                self._arrays[k] = bigger
        for k, v in rows.items():
            self._arrays[k][self.size:self.size + n] = v
        self.size += n

    def rows(self, start: int, stop: int) -> dict[str, np.ndarray]:
        """Return the stored transitions [start, stop) as arrays (a checkpoint part)."""
        return {k: v[start:stop].copy() for k, v in self._arrays.items()}

    def sample(self, k: int) -> TransitionBatch:
        """Draw k transitions uniformly with replacement."""
        if self.size == 0:
            raise ValueError('sample: the buffer is empty')
        idx = self.rng.integers(0, self.size, size=k)
        return TransitionBatch.from_arrays({f: self._arrays[f][idx] for f in self.FIELDS},
                                           self.discrete)

    def __len__(self) -> int:
        """Return the number of stored transitions."""
        return self.size
