"""Per-update metrics of a run: metrics.csv (and metrics.jsonl) in the run directory."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

COLUMNS = ('update', 'episodes', 'env_steps', 'mean_return', 'cvar_return', 'risk_averse_rate',
           'grad_norm', 'mean_w', 'wall_time_s', 'q_alpha', 'n_tail', 'n_contributing',
           'objective_cvar', 'final_x', 'wasted_fraction', 'iql_updates', 'lr', 'alpha',
           'policy_version')


class MetricsWriter:
    """Append one row per update to metrics.csv and metrics.jsonl, flushed each time."""

    def __init__(self, run_dir: str | Path):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.csv_path = self.run_dir / 'metrics.csv'
        self._csv = self.csv_path.open('w', newline='')
        self._jsonl = (self.run_dir / 'metrics.jsonl').open('w')
        self._writer = csv.DictWriter(self._csv, fieldnames=COLUMNS)
        self._writer.writeheader()
        self._csv.flush()

    def write(self, row: dict) -> None:
        """Write a row (missing columns are left empty)."""
        clean = {k: row.get(k, '') for k in COLUMNS}
        self._writer.writerow(clean)
        self._csv.flush()
        self._jsonl.write(json.dumps({k: (None if isinstance(v, float) and math.isnan(v) else v)
                                      for k, v in clean.items() if v != ''}) + '\n')
        self._jsonl.flush()

    def close(self) -> None:
        """Close both files."""
        self._csv.close()
        self._jsonl.close()


def read_metrics(path: str | Path) -> list[dict[str, float]]:
    """Read metrics.csv back as rows of floats (empty cells become nan)."""
    with Path(path).open() as fh:
        return [{k: float(v) if v not in ('', None) else math.nan for k, v in row.items()}
                for row in csv.DictReader(fh)]
