"""The driver's end of a Ray campaign: one actor on the driver's node (ray_backend.py).

Every run's task reports its progress here and, without a shared filesystem, sends its run
directory as an archive, which the desk unpacks into the output directory; a retry fetches the
newest one from here. It imports neither torch nor the runner, so the actor starts quickly.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from mixcvar_ros.experiments.archive import pack_run, unpack_run


class CampaignDesk:
    """The driver's end of a campaign: tasks report here; archives land in the output dir."""

    def __init__(self, out: str):
        self.out = Path(out)
        self.current: dict[str, str] = {}          # label -> the attempt that owns the run
        self.state: dict[str, dict] = {}
        self.events: list[str] = []

    def begin(self, label: str, attempt: str, node: str) -> None:
        """Make attempt the run's owner (a retry supersedes the attempt its node lost)."""
        self.current[label] = attempt
        self.state[label] = {'state': 'running', 'node': node, 'rows': 0, 'env_steps': 0,
                             'domain_id': None}

    def report(self, label: str, attempt: str, **values) -> None:
        """Take a running attempt's progress (rows, env_steps, domain_id)."""
        if self.current.get(label) == attempt:
            self.state[label].update(values)

    def note(self, label: str, text: str) -> None:
        """Keep an event line for the driver to print."""
        self.events.append(f'{label}: {text}')

    def push(self, label: str, attempt: str, data: bytes) -> dict:
        """Unpack a run's archive into the output directory; refuse a superseded attempt's."""
        if self.current.get(label) != attempt:
            return {'accepted': False, 'reason': 'superseded by a newer attempt'}
        info = unpack_run(data, self.out / label)
        return {'accepted': True, 'files': info.files, 'bytes': info.bytes,
                'archive_bytes': info.archive_bytes}

    def record(self, label: str, attempt: str, text: str) -> bool:
        """Take a resumed attempt's new run.json into the driver's copy of the run.

        A worker lost before its next archive leaves the count of resumes right all the same.
        """
        run_dir = self.out / label
        if self.current.get(label) != attempt or not run_dir.is_dir():
            return False
        json.loads(text)                 # a broken record must not replace a readable one
        tmp = run_dir / 'run.json.tmp'
        tmp.write_text(text)
        os.replace(tmp, run_dir / 'run.json')
        return True

    def fetch(self, label: str) -> bytes | None:
        """Return the run's directory as the driver holds it (None: not there yet)."""
        run_dir = self.out / label
        return pack_run(run_dir, include_bag=True) if run_dir.is_dir() else None

    def snapshot(self, since: int) -> tuple[dict[str, dict], list[str]]:
        """Return every run's state and the event lines from index since on."""
        return self.state, self.events[since:]
