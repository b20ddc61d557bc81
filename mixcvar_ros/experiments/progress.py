"""A live view of a whole campaign: runs done / running / failed, each run's progress, an ETA.

On a terminal it is a tqdm bar over every run's metrics rows (its rate gives the ETA) with the
counts and the running runs beside it; elsewhere (a log file, CI) a line every `every_s`
seconds with the same numbers. Event lines (a run started, finished, failed) go above the bar.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class RunProgress:
    """What the view shows of one run."""

    label: str
    budget: int                     # metrics rows of the finished run
    rows: int = 0
    env_steps: int = 0
    state: str = 'pending'          # pending | running | done | failed | interrupted
    node: str = ''


def eta_text(seconds: float) -> str:
    """Return a duration as '1h02m', '3m05s' or '12s'."""
    seconds = max(0, int(seconds))
    if seconds >= 3600:
        return f'{seconds // 3600}h{seconds % 3600 // 60:02d}m'
    if seconds >= 60:
        return f'{seconds // 60}m{seconds % 60:02d}s'
    return f'{seconds}s'


class CampaignProgress:
    """The campaign's progress view; call `update()` often, `event()` per run event."""

    def __init__(self, runs: list[RunProgress], skipped: int = 0, every_s: float = 30.0,
                 print_fn: Callable[[str], None] | None = None, live: bool | None = None):
        self.runs = {r.label: r for r in runs}
        self.skipped = skipped
        self.every_s = every_s
        self.print = print_fn or (lambda line: print(line, flush=True))
        self.live = sys.stdout.isatty() if live is None else live
        self.start_rows = {r.label: r.rows for r in runs}
        self.started = time.monotonic()
        self.last_line = self.started
        self.bar = None
        if self.live:
            from tqdm import tqdm
            self.bar = tqdm(total=sum(r.budget for r in runs), unit='row', dynamic_ncols=True,
                            initial=sum(min(r.rows, r.budget) for r in runs), smoothing=0.1)
            self.shown = self.bar.n

    def counts(self) -> dict[str, int]:
        """Return how many runs are in each state (skipped: done before this campaign)."""
        out = {'done': 0, 'running': 0, 'failed': 0, 'pending': 0, 'interrupted': 0}
        for r in self.runs.values():
            out[r.state] += 1
        return {**out, 'skipped': self.skipped}

    def eta_s(self) -> float | None:
        """Return the seconds left at the campaign's rate so far (None before any progress)."""
        for r in self.runs.values():    # a resume rolls a run's rows back to its checkpoint
            self.start_rows[r.label] = min(self.start_rows[r.label], r.rows)
        made = sum(min(r.rows, r.budget) - min(self.start_rows[r.label], r.budget)
                   for r in self.runs.values())
        left = sum(r.budget - min(r.rows, r.budget) for r in self.runs.values()
                   if r.state in ('pending', 'running'))
        elapsed = time.monotonic() - self.started
        return left * elapsed / made if made > 0 else None

    def status_text(self, eta: bool = True) -> str:
        """Return the one-line state of the campaign (with the ETA unless tqdm shows its own)."""
        c = self.counts()
        total = len(self.runs) + self.skipped
        parts = [f'{c["done"] + c["skipped"]}/{total} done', f'{c["running"]} running',
                 f'{c["failed"]} failed', f'{c["pending"]} pending']
        left = self.eta_s() if eta else None
        return ', '.join(parts) + (f', ETA {eta_text(left)}' if left is not None else '')

    def running_text(self, limit: int | None = None) -> str:
        """Return the running runs' progress, `label rows/budget`."""
        running = [r for r in self.runs.values() if r.state == 'running']
        shown = [f'{r.label} {r.rows}/{r.budget}' for r in running[:limit]]
        if limit is not None and len(running) > limit:
            shown.append(f'+{len(running) - limit} more')
        return ', '.join(shown)

    def event(self, line: str) -> None:
        """Print a run event above the bar."""
        if self.bar is not None:
            self.bar.write(line)
        else:
            self.print(line)

    def update(self) -> None:
        """Refresh the bar, or print a progress line when every_s has passed."""
        if self.bar is not None:
            # A run that failed or was interrupted takes its unmade rows out of the total.
            total = sum(r.budget if r.state in ('pending', 'running', 'done')
                        else min(r.rows, r.budget) for r in self.runs.values())
            if total != self.bar.total:
                self.bar.total = total
            now = sum(min(r.rows, r.budget) for r in self.runs.values())
            if now > self.shown:
                self.bar.update(now - self.shown)
                self.shown = now
            self.bar.set_description_str(self.status_text(eta=False), refresh=False)
            self.bar.set_postfix_str(self.running_text(limit=3), refresh=False)
            self.bar.refresh()
        elif time.monotonic() - self.last_line >= self.every_s:
            self.last_line = time.monotonic()
            running = self.running_text()
            self.print(f'[{self.status_text()}]' + (f' running: {running}' if running else ''))

    def close(self) -> None:
        """Close the bar (the runner prints its summary after)."""
        if self.bar is not None:
            self.bar.close()
            self.bar = None
