"""Per-update metrics of a run: metrics.csv (and metrics.jsonl) in the run directory."""

from __future__ import annotations

import csv
import gzip
import io
import json
import math
from pathlib import Path
from typing import TextIO

from mixcvar_ros.core.runs.runstate import write_atomic

COLUMNS = ('update', 'episodes', 'env_steps', 'mean_return', 'cvar_return', 'risk_averse_rate',
           'grad_norm', 'mean_w', 'wall_time_s', 'q_alpha', 'n_tail', 'n_contributing',
           'objective_cvar', 'final_x', 'wasted_fraction', 'iql_updates', 'lr', 'alpha',
           'policy_version', 'weights_lag', 'w_min', 'w_max', 'adj_share', 'entropy_adj',
           'entropy_neutral', 'risk_alpha', 'is_weight_mean', 'ce_p_nothing', 'ce_p_accelerate',
           'ce_p_decelerate', 'ce_p_hard_brake', 'ce_p_turn', 'neutral_only', 'log_std_mean',
           'log_std_min', 'log_std_max', 'log_std_step', 'entropy_policy')
# eval.csv: one row per (update, policy evaluated) of the evaluation episodes (issue 17).
EVAL_COLUMNS = ('update', 'episodes', 'env_steps', 'policy', 'eval_episodes', 'mean_return',
                'cvar_return', 'risk_averse_rate', 'final_x', 'mean_length')


class MetricsWriter:
    """Append one row per update to metrics.csv and metrics.jsonl, flushed each time.

    A new writer creates both files. With `keep_until=u` it continues a run instead: the rows
    of updates <= u are kept (rewritten atomically, so a crash leaves the old or the new file)
    and later ones, written after the checkpoint it resumes from, are dropped (`key` names
    the column compared: env_steps for the off-policy learners).
    """

    def __init__(self, run_dir: str | Path, keep_until: int | None = None,
                 key: str = 'update', name: str = 'metrics',
                 columns: tuple[str, ...] = COLUMNS):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.columns = columns
        self.csv_path = self.run_dir / f'{name}.csv'
        self.jsonl_path = self.run_dir / f'{name}.jsonl'
        if keep_until is None:
            self._csv = self.csv_path.open('x', newline='')
            self._jsonl = self.jsonl_path.open('x')
            self._writer = csv.DictWriter(self._csv, fieldnames=columns)
            self._writer.writeheader()
            self._csv.flush()
            return
        self._keep(keep_until, key)
        self._csv = self.csv_path.open('a', newline='')
        self._jsonl = self.jsonl_path.open('a')
        self._writer = csv.DictWriter(self._csv, fieldnames=columns)

    def _keep(self, until: int, key: str) -> None:
        """Rewrite both files with only the rows whose key column is <= until."""
        rows: list[dict] = []
        if self.csv_path.exists():
            with self.csv_path.open(newline='') as fh:
                rows = [r for r in csv.DictReader(fh) if _number(r, key) <= until]
        lines: list[str] = []
        if self.jsonl_path.exists():
            for line in self.jsonl_path.read_text().splitlines():
                try:
                    if int(json.loads(line).get(key, 0)) <= until:
                        lines.append(line)
                except (ValueError, TypeError, AttributeError):
                    continue            # a line cut by the crash
        text = io.StringIO()
        writer = csv.DictWriter(text, fieldnames=self.columns, extrasaction='ignore')
        writer.writeheader()
        writer.writerows(rows)
        write_atomic(self.csv_path, text.getvalue().encode())
        write_atomic(self.jsonl_path, ''.join(line + '\n' for line in lines).encode())

    def write(self, row: dict) -> None:
        """Write a row (missing columns are left empty)."""
        clean = {k: row.get(k, '') for k in self.columns}
        self._writer.writerow(clean)
        self._csv.flush()
        self._jsonl.write(json.dumps({k: (None if isinstance(v, float) and math.isnan(v) else v)
                                      for k, v in clean.items() if v != ''}) + '\n')
        self._jsonl.flush()

    def close(self) -> None:
        """Close both files."""
        self._csv.close()
        self._jsonl.close()


def _number(row: dict, key: str) -> float:
    """Return a CSV row's update (or other key) number (inf for a row cut by a crash)."""
    try:
        return int(row.get(key) or '')
    except ValueError:
        return math.inf


def table_path(path: str | Path) -> Path | None:
    """Return a run's CSV, or its gzip copy (a campaign's kept data) if only that exists."""
    path = Path(path)
    packed = path.with_name(path.name + '.gz')
    return path if path.is_file() else packed if packed.is_file() else None


def open_table(path: str | Path) -> TextIO:
    """Open a run's CSV for reading, plain or gzipped (table_path); FileNotFoundError if none."""
    found = table_path(path)
    if found is None:
        raise FileNotFoundError(f'{path} (nor {Path(path).name}.gz)')
    if found.suffix == '.gz':
        return gzip.open(found, 'rt', newline='')
    return found.open(newline='')


def read_metrics(path: str | Path) -> list[dict[str, float]]:
    """Read metrics.csv back as rows of floats (empty cells become nan)."""
    with open_table(path) as fh:
        return [{k: float(v) if v not in ('', None) else math.nan for k, v in row.items()}
                for row in csv.DictReader(fh)]


class TensorBoardWriter:
    """A run's TensorBoard event files: every metrics column, w(s) histograms, IQL's losses.

    Scalars go under metrics/<column> (and iql/<loss>), one point per update, so `tensorboard
    --logdir runs/experiments/<domain>` compares the runs. A resumed run passes the update it
    resumes from as purge_step: TensorBoard then hides what the stopped run logged after it.
    """

    def __init__(self, folder: str | Path, purge_step: int | None = None):
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(folder), purge_step=purge_step)

    def row(self, row: dict, step: int) -> None:
        """Log a metrics row's numbers (the NaN ones are left out)."""
        for key, value in row.items():
            if key != 'update' and isinstance(value, (int, float)) and not isinstance(
                    value, bool) and math.isfinite(value):
                self.writer.add_scalar(f'metrics/{key}', value, step)

    def scalars(self, prefix: str, values: dict, step: int) -> None:
        """Log some named numbers under a prefix (IQL's losses)."""
        for key, value in values.items():
            if isinstance(value, (int, float)) and math.isfinite(value):
                self.writer.add_scalar(f'{prefix}/{key}', value, step)

    def histogram(self, name: str, values, step: int) -> None:
        """Log the distribution of some values (w(s) over a batch's states)."""
        self.writer.add_histogram(name, values, step)

    def close(self) -> None:
        """Flush and close the event file."""
        self.writer.close()
