"""Assembling episodes from the graph's step streams (state, action, reward), paired by seq.

The three topics arrive independently (in order per topic, not across topics), so steps are
buffered by sequence number until all three parts of a step are there. Each slot's trace
becomes an Episode when its reward says terminated or truncated. A trace must start at the
episode's first step and follow it step by step (the state's `step` column): an episode this
assembler did not see from its start (a restarted rollout), or one its bridge gave up (a new
request, a restarted or rewound bridge), is dropped and counted in `cut_episodes`, never
completed from pieces.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np

from mixcvar_ros.core.data.episodes import Episode, summarize_info

# How the numeric info columns of the reward stream map back onto env info values.
LANDING_SIDES = {-1.0: 'left', 1.0: 'right'}
LANDING_CODES = {side: code for code, side in LANDING_SIDES.items()}


def info_from_row(names: Sequence[str], row: np.ndarray) -> dict[str, Any]:
    """Return the env info a numeric info row stands for (NaN = not reported)."""
    info: dict[str, Any] = {}
    for name, value in zip(names, row):
        if np.isnan(value):
            continue
        if name == 'landing_side':
            info[name] = LANDING_SIDES.get(float(value))
        elif name in ('in_noisy_region', 'risk_averse', 'no_return'):
            info[name] = bool(value)
        else:
            info[name] = float(value)
    return info


def info_rows(names: Sequence[str], infos: Sequence[dict[str, Any]]) -> np.ndarray:
    """Return the numeric info rows, (len(infos), len(names)), of env info dicts.

    NaN where a field is absent or None (numpy converts None so). One list per row and
    one conversion: the bridge calls this every step for the slots that stepped.
    """
    nan = float('nan')
    rows = [[info.get(name, nan) for name in names] for info in infos]
    if 'landing_side' in names:
        column = names.index('landing_side')
        for row in rows:
            side = row[column]
            if side == side:        # reported: 'left' / 'right' / anything else (0)
                row[column] = LANDING_CODES.get(side, 0.0)
    return np.array(rows, dtype=np.float64).reshape(len(infos), len(names))


def info_to_row(names: Sequence[str], info: dict[str, Any]) -> np.ndarray:
    """Return the numeric info row of an env info dict (NaN where a field is absent)."""
    return info_rows(names, [info])[0]


class AssembledEpisode(NamedTuple):
    """A completed episode and where it came from."""

    slot: int
    episode: int
    neutral_version: int
    data: Episode
    first_seq: int              # seq of its first step (its epoch: records.seq_epoch)


class EpisodeAssembler:
    """Pairs StateBatch / ActionBatch / RewardBatch records by seq into per-slot episodes.

    Each completed step is one row of ring buffers over all B slots (numpy per step, not
    per slot); a slot's trace is its start row, and an episode is gathered from the rows
    when it ends. The ring grows when the oldest running trace would be overwritten.
    """

    def __init__(self, info_names: Sequence[str], max_pending: int = 1000,
                 capacity: int = 256):
        self.info_names = tuple(info_names)
        self.max_pending = max_pending
        self._parts: dict[int, dict[str, Any]] = {}
        # The noisy-region flag is kept every step; the rest of info only at episode ends.
        self._noisy_column = (self.info_names.index('in_noisy_region')
                              if 'in_noisy_region' in self.info_names else None)
        self._capacity = capacity
        self._shape: tuple[int, ...] = ()     # (B, obs_dim, act_dim) of the rings
        self._rows = 0                        # steps stored; a step's ring row is rows % capacity
        self._next_check = 0                  # the row at which the ring's room is checked next
        self.steps = 0
        self.discarded_steps = 0   # incomplete steps pushed out by max_pending
        self.cut_episodes = 0      # episodes dropped: not seen whole (see the module doc)
        self.completed: tuple[Any, Any, Any] | None = None   # the last add()'s complete step

    def add(self, kind: str, record: Any) -> list[AssembledEpisode]:
        """Add a 'state', 'action' or 'reward' record; return the episodes it completed."""
        self.completed = None
        parts = self._parts.setdefault(int(record.seq), {})
        parts[kind] = record
        if len(self._parts) > self.max_pending:
            oldest = min(self._parts)
            del self._parts[oldest]
            self.discarded_steps += 1
        if len(parts) < 3:
            return []
        del self._parts[int(record.seq)]
        self.completed = (parts['state'], parts['action'], parts['reward'])
        return self._step(*self.completed)

    def _allocate(self, shape: tuple[int, ...]) -> None:
        """(Re)start the rings for B slots; traces running in other shapes are cut."""
        if self._shape:
            self.cut_episodes += int(np.count_nonzero(self._start >= 0))
        batch, obs_dim, act_dim = self._shape = shape
        cap = self._capacity
        self._obs = np.empty((cap, batch, obs_dim))
        self._act = np.empty((cap, batch, act_dim))
        self._rew = np.empty((cap, batch))
        self._stepped = np.zeros((cap, batch), dtype=bool)
        self._noisy = np.zeros((cap, batch), dtype=bool)
        self._start = np.full(batch, -1, dtype=np.int64)      # trace's first row, -1: none
        self._episode = np.full(batch, -1, dtype=np.int64)
        self._first_step = np.zeros(batch, dtype=np.int64)    # > 0: seen from its middle
        self._length = np.zeros(batch, dtype=np.int64)
        self._first_seq = np.zeros(batch, dtype=np.int64)

    def _grow(self, oldest: int) -> None:
        """Double the rings, keeping the rows from the oldest running trace's start."""
        old, cap = self._capacity, self._capacity * 2
        rows = np.arange(oldest, self._rows)
        for name in ('_obs', '_act', '_rew', '_stepped', '_noisy'):
            ring = getattr(self, name)
            grown = np.zeros((cap,) + ring.shape[1:], dtype=ring.dtype)
            grown[rows % cap] = ring[rows % old]
            setattr(self, name, grown)
        self._capacity = cap

    def _step(self, state: Any, action: Any, reward: Any) -> list[AssembledEpisode]:
        stepped = reward.stepped
        count = int(np.count_nonzero(stepped))
        if not count:
            return []
        shape = state.obs.shape + action.actions.shape[1:]
        if shape != self._shape:
            self._allocate(shape)
        start, row = self._start, self._rows
        if row >= self._next_check:
            # Checked every quarter ring: a trace can grow that much before the next check.
            oldest = int(np.min(start, where=start >= 0, initial=row))
            if row - oldest + self._capacity // 4 >= self._capacity:
                self._grow(oldest)
            self._next_check = row + self._capacity // 4
        k = row % self._capacity
        self._obs[k] = state.obs
        self._act[k] = action.actions
        self._rew[k] = reward.reward
        self._stepped[k] = stepped
        if self._noisy_column is not None:
            flag = reward.info[:, self._noisy_column]
            self._noisy[k] = (flag != 0.0) & (flag == flag)      # NaN: not reported
        self._rows += 1
        self.steps += count
        # A trace goes on only with the same episode and the next step number.
        going_on = stepped & (start >= 0) & (self._episode == state.episode) & (
            state.step == self._first_step + self._length)
        new = stepped & ~going_on
        if new.any():
            given_up = new & (start >= 0) & (self._first_step == 0)
            self.cut_episodes += int(np.count_nonzero(given_up))
            start[new] = row
            self._episode[new] = state.episode[new]
            self._first_step[new] = state.step[new]
            self._length[new] = 0
            self._first_seq[new] = int(state.seq)
            self.cut_episodes += int(np.count_nonzero(new & (state.step > 0)))
        self._length[stepped] += 1
        ended = stepped & (reward.terminated | reward.truncated)
        if not ended.any():
            return []
        done = []
        for i in np.flatnonzero(ended).tolist():
            first = int(start[i])
            start[i] = -1
            if self._first_step[i]:
                continue                    # seen from its middle: counted when it began
            start_row, end_row = first % self._capacity, row % self._capacity
            if start_row <= end_row and self._length[i] == row - first + 1:
                rows = slice(start_row, end_row + 1)      # every row its own, no wrap: a slice
            else:
                rows = np.arange(first, row + 1) % self._capacity
                rows = rows[self._stepped[rows, i]]
            info = info_from_row(self.info_names, reward.info[i])
            noisy = int(np.count_nonzero(self._noisy[rows, i]))
            done.append(AssembledEpisode(i, int(self._episode[i]), int(action.neutral_version),
                                         Episode(
                observations=self._obs[rows, i].copy(), actions=self._act[rows, i].copy(),
                rewards=self._rew[rows, i].copy(), final_observation=reward.next_obs[i].copy(),
                terminated=bool(reward.terminated[i]), policy_version=int(action.version[i]),
                info=summarize_info(info, noisy)), int(self._first_seq[i])))
        return done
