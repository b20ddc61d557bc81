"""When the controller must not trust its observation, and how it measures its own loop.

The watchdog keeps, per source, the latest usable values and when they arrived (a steady clock,
not the header stamps: a robot's clocks need not agree), or the fault of the latest message.
At each tick it names every reason to act safely: a source that never arrived, one older than
max_obs_age_s, one whose latest message was unusable. It recovers by itself: the first tick
with every source fresh and usable acts on the policy again.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

SAFE_ACTIONS = ('zero', 'hold', 'neutral')


@dataclass
class SourceState:
    """What the watchdog knows of one source."""

    values: np.ndarray | None = None   # the latest usable values
    received: float | None = None      # when they arrived (steady clock, seconds)
    fault: str | None = None           # why the latest message was unusable, if it was
    messages: int = 0
    rejected: int = 0


class Watchdog:
    """Per-source freshness and faults; `check(now)` lists the reasons to act safely."""

    def __init__(self, sources: Sequence[str], max_age_s: float):
        self.max_age_s = float(max_age_s)
        self.sources = {name: SourceState() for name in sources}

    def received(self, name: str, now: float, values: np.ndarray | None,
                 fault: str | None) -> None:
        """Record a message of a source: its values, or the fault that makes it unusable."""
        state = self.sources[name]
        state.messages += 1
        if fault is not None:
            state.rejected += 1
            state.fault = fault
            return
        state.values, state.received, state.fault = values, now, None

    def age(self, name: str, now: float) -> float:
        """Return the age of a source's usable values (inf if it has none)."""
        received = self.sources[name].received
        return float('inf') if received is None else now - received

    def check(self, now: float) -> list[str]:
        """Return why the observation cannot be used now (empty when it can)."""
        reasons = []
        for name, state in self.sources.items():
            if state.fault is not None:
                reasons.append(state.fault)
            elif state.received is None:
                reasons.append(f'{name}: no message has arrived yet')
            elif now - state.received > self.max_age_s:
                reasons.append(f'{name}: observation is {now - state.received:.3f} s old '
                               f'(max_obs_age_s {self.max_age_s:g})')
        return reasons

    def values(self) -> dict[str, np.ndarray]:
        """Return every source's latest usable values."""
        return {name: state.values for name, state in self.sources.items()}


class Window:
    """The last `size` samples of a quantity: percentiles of a latency, an age."""

    def __init__(self, size: int):
        self.samples: deque[float] = deque(maxlen=int(size))

    def add(self, value: float) -> None:
        """Add a sample."""
        self.samples.append(float(value))

    def percentile(self, q: float) -> float:
        """Return the q-th percentile of the window (nan when empty)."""
        return float(np.percentile(self.samples, q)) if self.samples else float('nan')

    def mean(self) -> float:
        """Return the average of the window, nan when empty."""
        return float(np.mean(self.samples)) if self.samples else float('nan')

    def __len__(self) -> int:
        return len(self.samples)


class RateMeter:
    """The achieved rate of a loop over its last `size` ticks: (n - 1) / their time span."""

    def __init__(self, size: int):
        self.ticks: deque[float] = deque(maxlen=max(2, int(size)))

    def tick(self, now: float) -> None:
        """Record a tick at a steady-clock time."""
        self.ticks.append(now)

    def rate(self) -> float:
        """Return ticks per second over the window (nan with fewer than two ticks)."""
        if len(self.ticks) < 2 or self.ticks[-1] <= self.ticks[0]:
            return float('nan')
        return (len(self.ticks) - 1) / (self.ticks[-1] - self.ticks[0])

    def reset(self) -> None:
        """Forget every tick (a loop that starts again)."""
        self.ticks.clear()
