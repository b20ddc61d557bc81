"""A campaign's small outputs kept in the repository as each run finishes (`--keep-data`).

run.json and evaluation.json as they are, metrics.csv and eval.csv gzipped, in the run
directory's place under the data folder, so `--out DATA --aggregate-only` rebuilds the
tables and figures from them after the machine that ran the campaign is gone. Bags and
checkpoints stay out. With `--commit-data` each run's files are committed on their own. A run
that the output folder lacks but the data folder holds as done is restored from it, so the same
command on a fresh machine skips it.
"""

from __future__ import annotations

import gzip
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path

from mixcvar_ros.experiments.runner import read_record, RUN_FILE, RunSpec, finished

AS_IS = ('run.json', 'evaluation.json')
GZIPPED = ('metrics.csv', 'eval.csv')


class DataKeeper:
    """Copies a finished run's small outputs from under `out` to the same place under `data`."""

    def __init__(self, out: Path, data: Path, commit: bool = False,
                 print_fn: Callable[[str], None] = print):
        self.out, self.data = out.absolute(), data.absolute()
        self.commit, self.print = commit, print_fn

    def target(self, spec: RunSpec) -> Path:
        """Return where a run's kept files go."""
        return self.data / spec.run_dir.absolute().relative_to(self.out)

    def keep(self, spec: RunSpec) -> list[Path]:
        """Copy a finished run's small outputs (and commit them); return the files written."""
        if not finished(spec):
            return []
        target = self.target(spec)
        target.mkdir(parents=True, exist_ok=True)
        written = []
        for name in AS_IS:
            if (spec.run_dir / name).is_file():
                shutil.copyfile(spec.run_dir / name, target / name)
                written.append(target / name)
        for name in GZIPPED:
            if (spec.run_dir / name).is_file():
                # mtime 0: the same run gives the same bytes, so a re-keep commits nothing
                with open(spec.run_dir / name, 'rb') as raw, gzip.GzipFile(
                        target / f'{name}.gz', 'wb', mtime=0) as packed:
                    shutil.copyfileobj(raw, packed)
                written.append(target / f'{name}.gz')
        if self.commit and written:
            self.commit_files(written, f'results data: {spec.domain} {spec.label}')
        return written

    def restore(self, spec: RunSpec) -> bool:
        """Copy a done run's kept files back into a run directory that has none; True if so.

        Only where the data folder's run.json says done with the run's own overrides and
        engine; a run directory that exists (an interrupted run, say) is never touched.
        """
        target = self.target(spec)
        record = read_record(target)
        if (spec.run_dir / RUN_FILE).exists() or record is None or record.status != 'done' \
                or record.overrides != dict(spec.overrides) or record.engine != spec.engine:
            return False
        spec.run_dir.mkdir(parents=True, exist_ok=True)
        for name in GZIPPED:
            if (target / f'{name}.gz').is_file():
                with gzip.open(target / f'{name}.gz', 'rb') as packed, \
                        open(spec.run_dir / name, 'wb') as raw:
                    shutil.copyfileobj(packed, raw)
        for name in AS_IS:          # run.json last: the run counts as done once it is there
            if name != RUN_FILE and (target / name).is_file():
                shutil.copyfile(target / name, spec.run_dir / name)
        shutil.copyfile(target / RUN_FILE, spec.run_dir / RUN_FILE)
        return True

    def commit_files(self, paths: list[Path], message: str) -> None:
        """Commit exactly these files in the repository that holds them (a failure is said)."""
        folder = str(paths[0].parent)
        steps = (['git', '-C', folder, 'add', '--', *map(str, paths)],
                 ['git', '-C', folder, 'commit', '--quiet', '-m', message, '--',
                  *map(str, paths)])
        for step in steps:
            done = subprocess.run(step, capture_output=True, text=True)
            if done.returncode != 0 and 'nothing to commit' not in done.stdout + done.stderr:
                self.print(f'keep-data: {" ".join(step[3:5])} failed: '
                           f'{(done.stderr or done.stdout).strip()}')
                return
