"""The run every learner is: run directory, metrics rows, TensorBoard, buffer parts, finish.

Run holds what the episodic runs (episodic.TrainingRun, local.LocalTrainer) and the
off-policy run (offpolicy.OffPolicyRun) share; whoever drives a run (the learner node, the
local loop) talks to this interface alone.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from pathlib import Path

import torch

from mixcvar_ros.core.errors import CheckpointError
from mixcvar_ros.core.experiment import ExperimentConfig
from mixcvar_ros.core.runs.hooks import EnvHooks
from mixcvar_ros.core.runs.metrics import MetricsWriter, TensorBoardWriter
from mixcvar_ros.core.runs.plots import plot_run
from mixcvar_ros.core.runs.runstate import (RunDirError, check_new_run_dir, load_state,
                                            metrics_rows, never_started, run_contents,
                                            save_state, set_aside_attempt)


def default_run_dir(cfg: ExperimentConfig) -> Path:
    """Return runs/<experiment>-<algorithm>-s<seed>-<timestamp> under the working directory."""
    stamp = time.strftime('%Y%m%d-%H%M%S')
    return Path('runs') / f'{cfg.experiment}-{cfg.algorithm}-s{cfg.seed}-{stamp}'


class BufferParts:
    """A buffer's rows on disk as part files, each written once: (start, stop) of each part."""

    def __init__(self, folder: Path):
        self.folder = folder
        self.parts: list[tuple[int, int]] = []

    def path(self, start: int, stop: int) -> Path:
        """Return the file of the rows [start, stop)."""
        return self.folder / f'{start:012d}-{stop:012d}.safetensors'

    @property
    def stored(self) -> int:
        """Return the rows on disk so far (the end of the last part)."""
        return self.parts[-1][1] if self.parts else 0

    def save_new(self, total: int, rows: Callable[[int, int], dict]) -> None:
        """Write the rows added since the last part, rows(stored, total), as a new part."""
        stored = self.stored
        if total > stored:
            save_state(self.path(stored, total), 'buffer', rows(stored, total))
            self.parts.append((stored, total))

    def drop_through(self, oldest: int) -> None:
        """Delete the parts whose rows all come before row `oldest` (overwritten since)."""
        for start, stop in [p for p in self.parts if p[1] <= oldest]:
            self.path(start, stop).unlink(missing_ok=True)
        self.parts = [p for p in self.parts if p[1] > oldest]

    def restore(self, parts: Iterable) -> Iterable[tuple[int, dict]]:
        """Take the parts of a saved state; yield (start, rows) of each, oldest first."""
        self.parts = [tuple(p) for p in parts]
        for start, stop in self.parts:
            yield start, load_state(self.path(start, stop), 'buffer')


class Run:
    """One learner's run directory and records: the base of the episodic and off-policy runs.

    A subclass builds its learner, restores its resume state (setting resumed_from), then
    calls open_records(); each metrics row goes through record().
    """

    STATE_NAME = 'run'        # the name of the run's own state file
    ROW_KEY = 'update'        # the metrics column a resume cuts at, and TensorBoard's step
    PLOT_X = 'episodes'       # the learning curves' horizontal axis
    INPUTS: tuple[str, ...] = ()    # the graph topics the run learns from
    learns_neutral = False    # whether pi_neutral is learned during the run (IQL or DQN)

    def __init__(self, cfg: ExperimentConfig, log: Callable[[str], None] = print,
                 resume: bool = False, tensorboard: bool = False,
                 hooks: EnvHooks | None = None):
        self.cfg, self.log, self.hooks = cfg, log, hooks
        self.run_dir = Path(cfg.run_dir) if cfg.run_dir else default_run_dir(cfg)
        check_new_run_dir(self.run_dir, resume)     # before anything in it is written
        self.resuming = bool(resume and run_contents(self.run_dir))
        torch.manual_seed(cfg.seed)
        self.updates = 0
        self.episodes = 0
        self.env_steps = 0
        self.started = time.monotonic()
        self.resumed_from: int | None = None     # the ROW_KEY value of the state resumed
        self.resume_state: dict | None = None
        self.state_saved_at: int | None = None   # ROW_KEY value of the last state written
        self.last_row: dict | None = None
        self.new_rows: list[dict] = []           # recorded, not yet taken by the driver
        self.state_extra: dict = {}              # the driver's own part of the state (epoch)
        self.epoch = 0          # the driver's incarnation, carried by every policy blob
        self._tensorboard = tensorboard
        self.metrics: MetricsWriter | None = None
        self.tensorboard: TensorBoardWriter | None = None

    def no_resume_point(self, missing: str) -> None:
        """Resuming with nothing to resume from: start afresh if the run never started.

        A run killed before its first metrics row (during start-up) has no complete
        checkpoint and nothing to lose: what it left is kept as `<name>.attempt<k>` and the
        run starts from the beginning. Anything else raises RunDirError: `missing` says what
        a resume would need.
        """
        if not never_started(self.run_dir):
            raise RunDirError(f'run_dir {self.run_dir} holds a run ({metrics_rows(self.run_dir)} '
                              f'metrics rows) but {missing} to resume from; choose a new '
                              f'run_dir')
        kept = set_aside_attempt(self.run_dir)
        self.log(f'run_dir {self.run_dir} held a run that never wrote a metrics row: starting '
                 f'it afresh (kept {", ".join(p.name for p in kept)})')
        self.resuming = False

    def open_records(self) -> None:
        """Open metrics.csv/jsonl (cut after the resume point) and the TensorBoard writer."""
        self.metrics = MetricsWriter(self.run_dir, keep_until=self.resumed_from,
                                     key=self.ROW_KEY)
        if self._tensorboard:
            self.tensorboard = TensorBoardWriter(self.run_dir / 'tb', purge_step=(
                self.resumed_from + 1 if self.resumed_from is not None else None))

    def check_same_config(self, saved: dict, free: set[str]) -> None:
        """Refuse to resume with a setting, other than those in `free`, that differs."""
        differ = [f'{name} is {getattr(self.cfg, name)!r} here, {saved[name]!r} in the run'
                  for name in sorted(saved) if name not in free
                  and getattr(self.cfg, name, None) != saved[name]]
        if differ:
            raise CheckpointError(f'cannot resume {self.run_dir} with other settings: '
                                  + '; '.join(differ))

    def record(self, row: dict) -> None:
        """Write a metrics row (CSV, JSONL, TensorBoard) and queue it for the driver."""
        self.metrics.write(row)
        if self.tensorboard is not None:
            self.tensorboard.row(row, row[self.ROW_KEY])
        self.new_rows.append(row)
        self.last_row = row

    def take_rows(self) -> list[dict]:
        """Return the rows recorded since the last call (the node publishes them)."""
        rows, self.new_rows = self.new_rows, []
        return rows

    @property
    def title(self) -> str:
        """Return the plots' title: experiment / algorithm / seed."""
        return f'{self.cfg.experiment} / {self.cfg.algorithm} / seed {self.cfg.seed}'

    @property
    def done(self) -> bool:
        """Return True once the run's budget is spent."""
        raise NotImplementedError

    @property
    def weights_version(self) -> int:
        """Return the version of the acting weights policy_blob() gives."""
        raise NotImplementedError

    def policy_blob(self) -> bytes:
        """Return the weights the policy node acts with, tagged with weights_version."""
        raise NotImplementedError

    def budget_text(self) -> str:
        """Return the run's budget in words, for the start-up log line."""
        raise NotImplementedError

    def peer_waits(self) -> dict[str, Callable[[], str]]:
        """Return, per peer node, what the run waits for from it (for the peer watch's log)."""
        raise NotImplementedError

    def collect_request(self, count: int | None = None, present: list | tuple = ()) -> dict:
        """Return the fields of the next collect request (version, episodes, contexts)."""
        raise NotImplementedError

    @property
    def request_checkpoint(self) -> bool:
        """Return True when the next collect request must also checkpoint the bridge."""
        return False

    def resume_text(self, epoch: int) -> str:
        """Return the log line that says where a resumed run goes on from."""
        raise NotImplementedError

    def live_refusal(self, names: list[str]) -> str | None:
        """Return why these live parameter changes are refused (None: they are taken)."""
        return None

    def progress_line(self) -> str:
        """Return the one-line progress report of the latest row."""
        raise NotImplementedError

    def save_checkpoints(self) -> list[Path]:
        """Write the weights under run_dir/checkpoints/ (policy.safetensors: what is served)."""
        raise NotImplementedError

    @property
    def plot_due(self) -> bool:
        """Return True when finish() draws the learning curves (there are rows to draw)."""
        return self.updates > 0

    def finish(self) -> Path:
        """Close the records and draw the learning curves; return the run directory.

        Subclasses write their last row, state and checkpoints first.
        """
        self.metrics.close()
        if self.tensorboard is not None:
            self.tensorboard.close()
        if self.plot_due:
            plot_run(self.run_dir, self.title, self.cfg.domain.risk_averse_meaning,
                     x=self.PLOT_X)
        return self.run_dir
