"""Run many (method, seed) learner processes of one domain, in parallel and resumably.

Each run is the user's own command (engine `graph`: `python -m mixcvar_ros learner`; engine
`local`: the same TrainingRun without ROS) with its run directory and a ROS domain id per
worker slot. `run.json` records command, overrides, domain, status and wall time: a `done` run
is skipped next time, an unfinished one with the same settings resumes from its newest
checkpoint, anything else starts again with the old attempt kept as `<name>.attempt<k>`
(docs/reliability.md).
"""

from __future__ import annotations

import difflib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import yaml

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.experiment import (DOMAINS, OFF_POLICY, ExperimentConfig, check_value,
                                         load_experiment, parse_value)
from mixcvar_ros.core.process import ros_child_environment
from mixcvar_ros.core.runs.runstate import checkpoint_updates, node_state_path, state_dir

# The methods that are an algorithm with settings: SoR and / or CeSoR's sampler (the Driving
# Game's), and the appendix's pre-trained pi_neutral (DQN for 3k episodes, then fixed; T = 1
# is our choice, docs/algorithms.md).
COMPOSED: dict[str, dict[str, object]] = {
    'cesor': {'algorithm': 'cvar_pg', 'risk_schedule': 'soft', 'episode_sampler': 'cross_entropy'},
    'mix_sor': {'algorithm': 'mix', 'risk_schedule': 'soft'},
    'mix_cesor': {'algorithm': 'mix', 'risk_schedule': 'soft', 'episode_sampler': 'cross_entropy'},
    'mix_dqn': {'algorithm': 'mix', 'neutral_source': 'dqn', 'neutral_pretrain_episodes': 3000,
                'neutral_temperature': 1.0},
}
METHODS = ('mix', 'cvar_pg', 'reinforce', *OFF_POLICY, *COMPOSED)


def method_settings(method: str) -> dict[str, object]:
    """Return the parameters a method sets: its algorithm, and the composed ones' settings."""
    return dict(COMPOSED.get(method, {'algorithm': method}))


ENGINES = ('graph', 'local')
RUN_FILE = 'run.json'


class ExperimentError(CoreInputError):
    """An experiment invocation that cannot run as given."""


@dataclass(frozen=True)
class RunSpec:
    """One learner process of an experiment."""

    domain: str
    method: str
    seed: int
    run_dir: Path
    overrides: tuple[tuple[str, str], ...] = ()   # (parameter, value as on the command line)
    engine: str = 'graph'                           # graph: the learner node; local: no ROS
    tensorboard: bool = True                        # event files in <run>/tb for each run

    @property
    def name(self) -> str:
        """Return the run's directory name, `<method>-seed<k>`."""
        return f'{self.method}-seed{self.seed}'

    def parameters(self) -> list[tuple[str, str]]:
        """Return every `-p name:=value` of the run, overrides last (they win)."""
        board = [('tensorboard', 'true')] if self.tensorboard else []
        return [('experiment', self.domain),
                *((name, str(value)) for name, value in method_settings(self.method).items()),
                ('seed', str(self.seed)), ('run_dir', str(self.run_dir)), *board,
                *self.overrides]

    def command(self, python: str = sys.executable, resume: bool = False) -> list[str]:
        """Return the run's command line (the learner, or the ROS-free local engine)."""
        parameters = self.parameters() + ([('resume', 'true')] if resume else [])
        if self.engine == 'local':
            return [python, '-m', 'mixcvar_ros.experiments.local',
                    *(f'{name}:={value}' for name, value in parameters)]
        args = [python, '-m', 'mixcvar_ros', 'learner', '--ros-args']
        for name, value in parameters:
            args += ['-p', f'{name}:={value}']
        return args

    def resumable(self) -> bool:
        """Return True if the run directory holds a checkpoint of this engine's learner."""
        if self.method in OFF_POLICY:
            return (state_dir(self.run_dir) / 'offpolicy' / 'state.safetensors').exists()
        name = 'local' if self.engine == 'local' else 'learner'
        return any(node_state_path(self.run_dir, u, name).exists()
                   for u in checkpoint_updates(self.run_dir))

    def config(self) -> ExperimentConfig:
        """Return the run's config: the domain YAML, the method, then the overrides."""
        values = {name: yaml.safe_load(value) for name, value in self.overrides}
        return load_experiment(self.domain, {**method_settings(self.method), **values})

    def max_updates(self) -> int:
        """Return the metrics rows of a finished run.

        That is max_updates, or one per log_every_steps env steps of an off-policy budget.
        """
        cfg = self.config()
        if cfg.off_policy:
            return -(-cfg.env_step_budget // cfg.log_every_steps)
        return cfg.max_updates


@dataclass
class RunRecord:
    """What run.json holds."""

    name: str
    command: list[str]
    overrides: dict[str, str]
    ros_domain_id: int
    engine: str = 'graph'
    status: str = 'running'          # running | done | failed
    returncode: int | None = None
    started: str = ''
    wall_time_s: float = 0.0         # over every attempt that this directory holds
    updates: int = 0
    resumed: int = 0                 # times the run was resumed from a checkpoint


RUNNER_SETS = ('experiment', 'algorithm', 'seed', 'run_dir', 'resume')


def parse_overrides(items: Sequence[str]) -> tuple[tuple[str, str], ...]:
    """Parse and check `NAME=VALUE` strings (the runner's --set) into override pairs.

    Each value is read as YAML (as ROS reads `-p NAME:=VALUE`) and checked against the
    parameter's type, range and choices, so a bad one is refused before any run starts; the
    pairs hold the values as both engines then receive them (an integer given for a
    floating-point parameter becomes 1.0).
    """
    known = {f.name for f in fields(ExperimentConfig)}
    pairs = []
    for item in items:
        name, sep, text = item.partition('=')
        if not sep or not name or not text:
            raise ExperimentError(f'--set expects NAME=VALUE, got {item!r}')
        if name in RUNNER_SETS:
            raise ExperimentError(f'--set {name}: the runner sets {", ".join(RUNNER_SETS)} '
                                  f'itself (use --methods, --seeds, --out)')
        if name not in known:
            close = difflib.get_close_matches(name, sorted(known), n=1)
            hint = f'; did you mean {close[0]}?' if close else ''
            raise ExperimentError(f'--set {name}: no such parameter{hint}')
        try:
            value = check_value(name, parse_value(text))
        except (yaml.YAMLError, CoreInputError) as exc:
            raise ExperimentError(f'--set {item}: {exc}') from None
        pairs.append((name, yaml.safe_dump(value, default_flow_style=True).strip()
                      .removesuffix('...').strip() if not isinstance(value, str) else text))
    return tuple(pairs)


def plan(domain: str, methods: Sequence[str], seeds: Sequence[int], out: Path,
         overrides: tuple[tuple[str, str], ...] = (), engine: str = 'graph',
         tensorboard: bool = True) -> list[RunSpec]:
    """Return the runs of an experiment, seed-major so that early results cover every method."""
    if domain not in DOMAINS:
        raise ExperimentError(f'domain must be one of {tuple(DOMAINS)}, got {domain!r}')
    bad = [m for m in methods if m not in METHODS]
    if bad or not methods:
        raise ExperimentError(f'methods must be among {METHODS}, got {list(methods)}')
    if not seeds or any(s < 0 for s in seeds):
        raise ExperimentError(f'seeds must be non-negative integers, got {list(seeds)}')
    if engine not in ENGINES:
        raise ExperimentError(f'engine must be one of {ENGINES}, got {engine!r}')
    off_policy = [m for m in methods if m in OFF_POLICY]
    if off_policy and engine == 'local':
        raise ExperimentError(f'{", ".join(off_policy)} run in the graph only (engine graph)')
    if off_policy:
        from mixcvar_ros.core.runs.build import supported_algorithms
        from sim_bridge.envs import env_spaces
        cfg = load_experiment(domain)
        supported = supported_algorithms(*env_spaces(cfg.env_id, cfg.env_kwargs()))
        cannot = [m for m in methods if m not in supported]
        if cannot:
            raise ExperimentError(f'{domain} cannot run {", ".join(cannot)}; it supports '
                                  f'{", ".join(supported)}')
    return [RunSpec(domain, m, s, out / f'{m}-seed{s}', overrides, engine, tensorboard)
            for s in seeds for m in methods]


def read_record(run_dir: Path) -> RunRecord | None:
    """Return a run directory's run.json, None if absent or unreadable.

    Keys this version does not know (written by an older or newer runner) are ignored, so a
    finished run stays finished across runner versions.
    """
    try:
        data = json.loads((run_dir / RUN_FILE).read_text())
        known = {f.name for f in fields(RunRecord)}
        return RunRecord(**{k: v for k, v in data.items() if k in known})
    except (OSError, ValueError, TypeError):
        return None


def keep_previous_attempt(run_dir: Path) -> Path | None:
    """Move an unfinished run's directory to `<name>.attempt<k>` beside it; return where.

    A run restarts from scratch, but what its last attempt wrote (logs, metrics, checkpoints)
    is kept: a run.json the runner misjudges must never cost a finished run's data.
    """
    if not run_dir.exists():
        return None
    k = 1
    while (kept := run_dir.with_name(f'{run_dir.name}.attempt{k}')).exists():
        k += 1
    run_dir.rename(kept)
    return kept


def finished(spec: RunSpec) -> bool:
    """Return True if the run's run.json says done (what aggregates and evaluations read)."""
    record = read_record(spec.run_dir)
    return record is not None and record.status == 'done'


def is_done(spec: RunSpec) -> bool:
    """Return True if the run finished before with the same overrides and engine."""
    record = read_record(spec.run_dir)
    return (record is not None and record.status == 'done'
            and record.overrides == dict(spec.overrides) and record.engine == spec.engine)


def write_record(run_dir: Path, record: RunRecord) -> None:
    """Write run.json atomically."""
    tmp = run_dir / (RUN_FILE + '.tmp')
    tmp.write_text(json.dumps(asdict(record), indent=1))
    os.replace(tmp, run_dir / RUN_FILE)


def last_update(run_dir: Path) -> int:
    """Return the number of metric rows written so far (the run's progress)."""
    try:
        with (run_dir / 'metrics.csv').open() as fh:
            return max(0, sum(1 for _ in fh) - 1)
    except OSError:
        return 0


def ros_environment(domain_id: int) -> dict[str, str]:
    """Return a run's environment: loopback discovery in its own domain, one torch thread."""
    env = ros_child_environment(domain_id)
    # One process per core: torch's intra-op threads would oversubscribe the cores and spin
    # (measured: a maze run 3x slower with 2 threads while another run shares the 2 cores).
    env.setdefault('OMP_NUM_THREADS', '1')
    env.setdefault('PYTHONUNBUFFERED', '1')
    return env


def _end_with_parent() -> None:
    """In the child: get SIGTERM if the runner dies (even by SIGKILL), so no run is orphaned."""
    import ctypes
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass                                # not Linux: runs then outlive a killed runner


@dataclass
class _Running:
    spec: RunSpec
    slot: int
    process: subprocess.Popen
    record: RunRecord
    started: float
    log: object
    budget: int                                  # the run's max_updates, read once
    resuming: bool = False
    earlier_s: float = 0.0                       # wall time of the attempts it continues


# Seconds between progress reports: the live line on a terminal, printed lines otherwise.
LIVE_EVERY_S, LINES_EVERY_S = 0.5, 10.0


class LiveLine:
    """One status line redrawn in place on a terminal; printed lines go above it."""

    def __init__(self, stream=None) -> None:
        self.stream = stream or sys.stdout
        self.shown = False

    def show(self, text: str) -> None:
        """Replace the status line with text (cut to the terminal's width: no wrapping)."""
        import shutil
        width = shutil.get_terminal_size().columns - 1
        self.stream.write(f'\r\x1b[K{text[:width]}')
        self.stream.flush()
        self.shown = True

    def print(self, line: str) -> None:
        """Print a line above the status line (which the next show() draws again)."""
        self.stream.write(('\r\x1b[K' if self.shown else '') + line + '\n')
        self.stream.flush()
        self.shown = False

    def close(self) -> None:
        """End the status line."""
        if self.shown:
            self.stream.write('\n')
            self.stream.flush()
            self.shown = False


def progress_bar(fraction: float, width: int = 24) -> str:
    """Return `[#####.....]  42%` for a fraction in [0, 1]."""
    fraction = min(max(fraction, 0.0), 1.0)
    filled = int(round(fraction * width))
    return f'[{"#" * filled}{"." * (width - filled)}] {100 * fraction:3.0f}%'


class Runner:
    """Starts the planned runs, at most `jobs` at a time, and reports progress.

    On a terminal (`live`, default: stdout is one) a status line with a progress bar is
    redrawn every LIVE_EVERY_S; otherwise a progress line is printed every `progress_every`
    seconds (default LINES_EVERY_S).
    """

    def __init__(self, specs: Sequence[RunSpec], jobs: int, domain_base: int,
                 print_fn: Callable[[str], None] | None = None,
                 progress_every: float | None = None,
                 python: str = sys.executable, cwd: Path | None = None,
                 live: bool | None = None, stream=None):
        if jobs < 1:
            raise ExperimentError(f'jobs must be >= 1, got {jobs}')
        if not 0 <= domain_base or domain_base + jobs - 1 > 232:
            raise ExperimentError(f'domain ids {domain_base}..{domain_base + jobs - 1} are '
                                  f'outside 0..232')
        self.specs = list(specs)
        self.jobs = jobs
        self.domain_base = domain_base
        stream = stream or sys.stdout
        self.live = LiveLine(stream) if (stream.isatty() if live is None else live) else None
        self.print = print_fn or (self.live.print if self.live is not None
                                  else lambda line: print(line, file=stream, flush=True))
        self.progress_every = (progress_every if progress_every is not None else
                               LIVE_EVERY_S if self.live is not None else LINES_EVERY_S)
        self.python = python
        self.cwd = cwd
        self.stop_requested = False
        self._running: list[_Running] = []

    def _start(self, spec: RunSpec, slot: int, fresh: bool = False) -> _Running:
        previous = read_record(spec.run_dir)
        resume = (not fresh and previous is not None and previous.engine == spec.engine
                  and previous.overrides == dict(spec.overrides) and spec.resumable())
        if resume:
            self.print(f'{spec.name}: resuming from its newest checkpoint')
        else:
            kept = keep_previous_attempt(spec.run_dir)    # start from scratch, keep the rest
            if kept is not None:
                self.print(f'{spec.name}: previous attempt kept in {kept}')
            spec.run_dir.mkdir(parents=True)
        command = spec.command(self.python, resume=resume)
        record = RunRecord(spec.name, command, dict(spec.overrides), self.domain_base + slot,
                           engine=spec.engine, started=time.strftime('%Y-%m-%dT%H:%M:%S'),
                           resumed=previous.resumed + 1 if resume else 0)
        write_record(spec.run_dir, record)
        log = (spec.run_dir / 'learner.log').open('a' if resume else 'w')
        process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT,
                                   env=ros_environment(record.ros_domain_id), cwd=self.cwd,
                                   start_new_session=True, preexec_fn=_end_with_parent)
        return _Running(spec, slot, process, record, time.monotonic(), log, spec.max_updates(),
                        resume, previous.wall_time_s if resume else 0.0)

    def _finish(self, run: _Running, returncode: int) -> None:
        run.log.close()
        run.record.returncode = returncode
        run.record.wall_time_s = round(run.earlier_s + time.monotonic() - run.started, 1)
        run.record.updates = last_update(run.spec.run_dir)
        complete = run.record.updates >= run.budget
        run.record.status = 'done' if returncode == 0 and complete else 'failed'
        write_record(run.spec.run_dir, run.record)

    def _report(self, running: list[_Running], finished: int) -> None:
        """Say how far the campaign is: each running run's updates, finished runs."""
        done = {id(r): min(last_update(r.spec.run_dir), r.budget) for r in running}
        states = ', '.join(f'{r.spec.name} {done[id(r)]}/{r.budget}' for r in running)
        line = f'[{finished}/{len(self.specs)} finished] running: {states}'
        if self.live is None:
            self.print(line)
            return
        # The bar: finished runs whole, running ones by their share of updates.
        share = finished + sum(done[id(r)] / max(r.budget, 1) for r in running)
        self.live.show(f'{progress_bar(share / len(self.specs))} {line}')

    def _stop(self, signum, frame) -> None:
        if self.stop_requested:     # a second signal: the runs are killed, the runner exits
            for run in self._running:
                os.killpg(run.process.pid, signal.SIGKILL)
            os.write(2, f'{signal.Signals(signum).name} again: runs killed, exiting now\n'
                     .encode())
            os._exit(128 + signum)
        self.stop_requested = True

    def run(self) -> dict[str, int]:
        """Run everything not done yet; return counts of done, skipped and failed runs."""
        todo = [s for s in self.specs if not is_done(s)]
        skipped = len(self.specs) - len(todo)
        counts = {'done': 0, 'skipped': skipped, 'failed': 0, 'interrupted': 0}
        if skipped:
            self.print(f'{skipped} of {len(self.specs)} runs already done: skipped')
        previous = {sig: signal.signal(sig, self._stop)
                    for sig in (signal.SIGINT, signal.SIGTERM)}
        running: list[_Running] = []
        self._running = running
        free = list(range(self.jobs))
        last_report = time.monotonic()
        try:
            while (todo or running) and not self.stop_requested:
                while todo and free:
                    run = self._start(todo.pop(0), free.pop(0))
                    running.append(run)
                    self.print(f'start {run.spec.name} (ROS_DOMAIN_ID={run.record.ros_domain_id}'
                               f') -> {run.spec.run_dir}')
                time.sleep(0.2)
                for run in list(running):
                    code = run.process.poll()
                    if code is None:
                        continue
                    self._finish(run, code)
                    running.remove(run)
                    if run.resuming and code == 2:     # the learner refused to resume it
                        self.print(f'{run.spec.name}: cannot resume (see its learner.log); '
                                   f'starting it again from scratch')
                        running.append(self._start(run.spec, run.slot, fresh=True))
                        continue
                    free.append(run.slot)
                    counts['done' if run.record.status == 'done' else 'failed'] += 1
                    unit = 'metrics rows' if run.spec.method in OFF_POLICY else 'updates'
                    self.print(f'{run.record.status} {run.spec.name}: {run.record.updates} '
                               f'{unit} in {run.record.wall_time_s:.0f} s (exit {code})'
                               + ('' if run.record.status == 'done'
                                  else f'; see {run.spec.run_dir / "learner.log"}'))
                if running and time.monotonic() - last_report >= self.progress_every:
                    last_report = time.monotonic()
                    self._report(running, counts['done'] + counts['failed'] + skipped)
        finally:
            if self.live is not None:
                self.live.close()
            for run in running:                  # interrupted: stop the learners cleanly
                os.killpg(run.process.pid, signal.SIGTERM)
            for run in running:
                try:
                    code = run.process.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    os.killpg(run.process.pid, signal.SIGKILL)
                    code = run.process.wait()
                self._finish(run, code)
                run.record.status = 'failed'
                write_record(run.spec.run_dir, run.record)
                counts['interrupted'] += 1
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        return counts
