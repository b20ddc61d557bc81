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
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np

from mixcvar_ros.core.episodes import Episode, summarize_info

# How the numeric info columns of the reward stream map back onto env info values.
LANDING_SIDES = {-1.0: 'left', 1.0: 'right'}


def info_from_row(names: Sequence[str], row: np.ndarray) -> dict[str, Any]:
    """Return the env info a numeric info row stands for (NaN = not reported)."""
    info: dict[str, Any] = {}
    for name, value in zip(names, row):
        if np.isnan(value):
            continue
        if name == 'landing_side':
            info[name] = LANDING_SIDES.get(float(value))
        elif name in ('in_noisy_region', 'risk_averse'):
            info[name] = bool(value)
        else:
            info[name] = float(value)
    return info


def info_rows(names: Sequence[str], infos: Sequence[dict[str, Any]]) -> np.ndarray:
    """Return the numeric info rows, (len(infos), len(names)), of env info dicts.

    NaN where a field is absent. Built as Python lists and converted once: the bridge calls
    this every step for the slots that stepped.
    """
    nan, sides = float('nan'), {'left': -1.0, 'right': 1.0}
    rows = []
    for info in infos:
        row = []
        for name in names:
            value = info.get(name)
            if name == 'landing_side':
                row.append(sides.get(value, 0.0) if name in info else nan)
            else:
                row.append(nan if value is None else float(value))
        rows.append(row)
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


@dataclass
class _Trace:
    episode: int
    first_seq: int
    first_step: int               # 0 unless seen from its middle (then dropped at its end)
    observations: list = field(default_factory=list)
    actions: list = field(default_factory=list)
    rewards: list = field(default_factory=list)
    noisy_steps: int = 0


class EpisodeAssembler:
    """Pairs StateBatch / ActionBatch / RewardBatch records by seq into per-slot episodes."""

    def __init__(self, info_names: Sequence[str], max_pending: int = 1000):
        self.info_names = tuple(info_names)
        self.max_pending = max_pending
        self._parts: dict[int, dict[str, Any]] = {}
        self._traces: dict[int, _Trace] = {}
        # The noisy-region flag is counted every step; the rest of info only at episode ends.
        self._noisy_column = (self.info_names.index('in_noisy_region')
                              if 'in_noisy_region' in self.info_names else None)
        self.steps = 0
        self.discarded_steps = 0   # incomplete steps pushed out by max_pending
        self.cut_episodes = 0      # episodes dropped: not seen whole (see the module doc)

    def add(self, kind: str, record: Any) -> list[AssembledEpisode]:
        """Add a 'state', 'action' or 'reward' record; return the episodes it completed."""
        parts = self._parts.setdefault(int(record.seq), {})
        parts[kind] = record
        if len(self._parts) > self.max_pending:
            oldest = min(self._parts)
            del self._parts[oldest]
            self.discarded_steps += 1
        if len(parts) < 3:
            return []
        del self._parts[int(record.seq)]
        return self._step(parts['state'], parts['action'], parts['reward'])

    def _step(self, state: Any, action: Any, reward: Any) -> list[AssembledEpisode]:
        # One numpy gather per field for the slots that stepped, then plain Python per slot:
        # a step of a short-episode env has few slots, and per-slot numpy calls cost more
        # than the work.
        done = []
        slots = np.flatnonzero(reward.stepped)
        if not len(slots):
            return done
        self.steps += len(slots)
        observations, actions = state.obs[slots], action.actions[slots]
        rewards = reward.reward[slots].tolist()
        episodes = state.episode[slots].tolist()
        step_numbers = state.step[slots].tolist()
        ended = (reward.terminated[slots] | reward.truncated[slots]).tolist()
        if self._noisy_column is not None:
            flag = reward.info[slots, self._noisy_column]
            noisy = ((flag != 0.0) & (flag == flag)).tolist()     # NaN: not reported
        else:
            noisy = [False] * len(slots)
        traces = self._traces
        seq = int(state.seq)
        for k, i in enumerate(slots.tolist()):
            episode = episodes[k]
            trace = traces.get(i)
            if trace is None or trace.episode != episode or (
                    step_numbers[k] != trace.first_step + len(trace.rewards)):
                if trace is not None and not trace.first_step:
                    self.cut_episodes += 1      # given up before its end
                trace = traces[i] = _Trace(episode, seq, step_numbers[k])
                self.cut_episodes += trace.first_step > 0   # seen from its middle
            trace.observations.append(observations[k])
            trace.actions.append(actions[k])
            trace.rewards.append(rewards[k])
            trace.noisy_steps += noisy[k]
            if ended[k]:
                del traces[i]
                if trace.first_step:
                    continue
                info = info_from_row(self.info_names, reward.info[i])
                done.append(AssembledEpisode(i, episode, int(action.neutral_version), Episode(
                    observations=np.asarray(trace.observations),
                    actions=np.asarray(trace.actions),
                    rewards=np.asarray(trace.rewards, dtype=np.float64),
                    final_observation=np.asarray(reward.next_obs[i]),
                    terminated=bool(reward.terminated[i]),
                    policy_version=int(action.version[i]),
                    info=summarize_info(info, trace.noisy_steps)), trace.first_seq))
        return done
