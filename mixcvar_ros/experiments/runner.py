"""Run many (method, seed) learner processes of one domain, in parallel and resumably.

Each run is the user's own command (engine `graph`: `python -m mixcvar_ros learner`; engine
`local`: the same TrainingRun without ROS) with its run directory and a ROS domain id leased
from this host's pool (experiments/domains.py) for as long as its learner lives. `run.json`
records command, overrides, domain, status and wall time: a `done` run is skipped next time,
an unfinished one with the same settings resumes from its newest checkpoint, anything else
starts again with the old attempt kept as `<name>.attempt<k>` (docs/reliability.md).
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path

import yaml

from mixcvar_ros.core.experiment import DOMAINS, OFF_POLICY, ExperimentConfig, load_experiment
from mixcvar_ros.core.process import ros_child_environment
from mixcvar_ros.core.runs.metrics import read_metrics
from mixcvar_ros.core.runs.runstate import checkpoint_updates, node_state_path, state_dir
from mixcvar_ros.experiments import domains
from mixcvar_ros.experiments.progress import CampaignProgress, RunProgress
from mixcvar_ros.experiments.grid import EMPTY_POINT, ExperimentError, Point, point_label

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
    point: Point = EMPTY_POINT                      # its grid point (also in overrides)

    @property
    def name(self) -> str:
        """Return the run's directory name, `<method>-seed<k>`."""
        return f'{self.method}-seed{self.seed}'

    @property
    def label(self) -> str:
        """Return the run's name in the campaign: `<grid point>/<name>`, or the name alone."""
        return f'{point_label(self.point)}/{self.name}' if self.point else self.name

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
    node: str = ''                   # the Ray node of the latest attempt ('' on the local pool)
    start_time: float = 0.0          # Unix time the latest attempt started
    end_time: float = 0.0            # ... and ended (0 while it runs)


def plan(domain: str, methods: Sequence[str], seeds: Sequence[int], out: Path,
         overrides: tuple[tuple[str, str], ...] = (), engine: str = 'graph',
         tensorboard: bool = True, points: Sequence[Point] = (EMPTY_POINT,)) -> list[RunSpec]:
    """Return the runs of an experiment, seed-major so that early results cover every method.

    With grid points, each point's runs go to `out/<point label>/` and its values follow the
    overrides.
    """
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
    return [RunSpec(domain, m, s, out / point_label(p) / f'{m}-seed{s}', overrides + p, engine,
                    tensorboard, point=p)
            for s in seeds for p in points for m in methods]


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


def begin_attempt(spec: RunSpec, domain_id: int, python: str, print_fn: Callable[[str], None],
                  fresh: bool = False, node: str = '') -> tuple[list[str], RunRecord, bool, float]:
    """Prepare the run directory for a new attempt and write its run.json.

    An unfinished run with the same settings and a checkpoint resumes (unless fresh); anything
    else starts from scratch with its previous attempt kept. Return the command, the record,
    whether it resumes and the wall time of the attempts it continues.
    """
    previous = read_record(spec.run_dir)
    resume = (not fresh and previous is not None and previous.engine == spec.engine
              and previous.overrides == dict(spec.overrides) and spec.resumable())
    if resume:
        print_fn(f'{spec.label}: resuming from its newest checkpoint')
    else:
        kept = keep_previous_attempt(spec.run_dir)    # start from scratch, keep the rest
        if kept is not None:
            print_fn(f'{spec.label}: previous attempt kept in {kept}')
        spec.run_dir.mkdir(parents=True)
    command = spec.command(python, resume=resume)
    record = RunRecord(spec.name, command, dict(spec.overrides), domain_id,
                       engine=spec.engine, started=time.strftime('%Y-%m-%dT%H:%M:%S'),
                       resumed=previous.resumed + 1 if resume else 0, node=node,
                       start_time=time.time(),
                       wall_time_s=previous.wall_time_s if resume else 0.0)   # the attempts so far
    write_record(spec.run_dir, record)
    return command, record, resume, record.wall_time_s


def learner_wall_time(run_dir: Path) -> float:
    """Return the learner's own clock at its last metrics row, or 0.0 without one."""
    try:
        rows = read_metrics(run_dir / 'metrics.csv')
        wall = rows[-1].get('wall_time_s', math.nan) if rows else math.nan
    except (OSError, ValueError, csv.Error):
        return 0.0
    return wall if math.isfinite(wall) else 0.0


def end_attempt(run_dir: Path, record: RunRecord, returncode: int, wall_time_s: float,
                budget: int) -> None:
    """Write run.json at the end of an attempt: done if it exited 0 with every update."""
    record.returncode = returncode
    # An attempt lost with its machine never wrote its time; the learner's clock, restored from
    # the checkpoint it resumed from, still counts that attempt up to the checkpoint.
    record.wall_time_s = round(max(wall_time_s, learner_wall_time(run_dir)), 1)
    record.updates = last_update(run_dir)
    record.status = 'done' if returncode == 0 and record.updates >= budget else 'failed'
    record.end_time = time.time()
    write_record(run_dir, record)


def ros_environment(domain_id: int) -> dict[str, str]:
    """Return a run's environment: loopback discovery in its own domain, one torch thread."""
    env = ros_child_environment(domain_id)
    # One process per core: torch's intra-op threads would oversubscribe the cores and spin
    # (measured: a maze run 3x slower with 2 threads while another run shares the 2 cores).
    env.setdefault('OMP_NUM_THREADS', '1')
    env.setdefault('PYTHONUNBUFFERED', '1')
    return env


def end_with_parent() -> None:
    """In the child: get SIGTERM if the runner dies (even by SIGKILL), so no run is orphaned."""
    import ctypes
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass                                # not Linux: runs then outlive a killed runner


@dataclass
class _Running:
    spec: RunSpec
    process: subprocess.Popen
    record: RunRecord
    started: float
    log: object
    budget: int                                  # the run's max_updates, read once
    lease: domains.DomainLease                   # its ROS domain id, the learner holds it too
    resuming: bool = False
    earlier_s: float = 0.0                       # wall time of the attempts it continues


# Seconds between progress lines off a terminal (on one, progress.CampaignProgress's bar).
LINES_EVERY_S = 10.0


class Runner:
    """Starts the planned runs, at most `jobs` at a time, and reports progress.

    Progress is progress.CampaignProgress, as on the Ray backend: on a terminal (`live`,
    default: stdout is one) a bar over every run's metrics rows, redrawn as they come;
    otherwise a line every `progress_every` seconds (default LINES_EVERY_S).
    """

    def __init__(self, specs: Sequence[RunSpec], jobs: int, domain_base: int,
                 print_fn: Callable[[str], None] | None = None,
                 progress_every: float | None = None,
                 python: str = sys.executable, cwd: Path | None = None,
                 on_done: Callable[[RunSpec], None] | None = None, live: bool | None = None):
        if jobs < 1:
            raise ExperimentError(f'jobs must be >= 1, got {jobs}')
        if not 0 <= domain_base or domain_base + jobs - 1 > domains.LAST_DOMAIN_ID:
            raise ExperimentError(f'domain ids {domain_base}..{domain_base + jobs - 1} are '
                                  f'outside 0..{domains.LAST_DOMAIN_ID}')
        self.specs = list(specs)
        self.jobs = jobs
        self.domain_base = domain_base
        self.print = print_fn or (lambda line: print(line, flush=True))
        self.live = live
        self.progress_every = LINES_EVERY_S if progress_every is None else progress_every
        self.python = python
        self.cwd = cwd
        self.on_done = on_done        # called with each run that finishes its budget
        self.stop_requested = False
        self._running: list[_Running] = []

    def _lease(self, spec: RunSpec) -> domains.DomainLease | None:
        # The lowest id in base..232 that no campaign, test or Ray worker on this host holds.
        return domains.try_acquire(self.domain_base, domains.LAST_DOMAIN_ID, spec.label)

    def _start(self, spec: RunSpec, lease: domains.DomainLease,
               fresh: bool = False) -> _Running:
        try:
            command, record, resume, earlier_s = begin_attempt(spec, lease.domain_id,
                                                               self.python, self.print, fresh)
            log = (spec.run_dir / 'learner.log').open('a' if resume else 'w')
            # The learner inherits the lease, so the id stays taken until it has exited.
            process = subprocess.Popen(command, stdout=log, stderr=subprocess.STDOUT,
                                       env=ros_environment(record.ros_domain_id), cwd=self.cwd,
                                       start_new_session=True, preexec_fn=end_with_parent,
                                       pass_fds=[lease.fd])
        except BaseException:
            lease.release()
            raise
        return _Running(spec, process, record, time.monotonic(), log, spec.max_updates(),
                        lease, resume, earlier_s)

    def _finish(self, run: _Running, returncode: int) -> None:
        run.log.close()
        run.lease.release()
        end_attempt(run.spec.run_dir, run.record, returncode,
                    run.earlier_s + time.monotonic() - run.started, run.budget)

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
        # A resumed run's rows so far are not this campaign's progress: the ETA counts from them.
        view = CampaignProgress([RunProgress(s.label, s.max_updates(), last_update(s.run_dir))
                                 for s in todo], skipped,
                                self.progress_every, self.print, self.live)
        say = view.event
        waiting = False                  # said that every domain id is taken, until one frees
        fresh: set[str] = set()          # runs whose learner refused to resume: start anew
        try:
            while (todo or running) and not self.stop_requested:
                while todo and len(running) < self.jobs:
                    if (lease := self._lease(todo[0])) is None:
                        if not waiting:
                            say(f'every ROS domain id in {self.domain_base}..'
                                f'{domains.LAST_DOMAIN_ID} is taken on this host '
                                f'({domains.pool_dir()}); waiting for one')
                        waiting = True
                        break
                    waiting = False
                    spec = todo.pop(0)
                    run = self._start(spec, lease, fresh=spec.label in fresh)
                    running.append(run)
                    view.runs[run.spec.label].state = 'running'
                    say(f'start {run.spec.label} (ROS_DOMAIN_ID={run.record.ros_domain_id}'
                        f') -> {run.spec.run_dir}')
                time.sleep(0.2)
                for run in list(running):
                    code = run.process.poll()
                    if code is None:
                        continue
                    self._finish(run, code)
                    running.remove(run)
                    if run.resuming and code == 2:     # the learner refused to resume it
                        say(f'{run.spec.label}: cannot resume (see its learner.log); '
                            f'starting it again from scratch')
                        todo.insert(0, run.spec)
                        fresh.add(run.spec.label)
                        continue
                    counts['done' if run.record.status == 'done' else 'failed'] += 1
                    if run.record.status == 'done' and self.on_done is not None:
                        self.on_done(run.spec)
                    unit = 'metrics rows' if run.spec.method in OFF_POLICY else 'updates'
                    shown = view.runs[run.spec.label]
                    shown.rows, shown.state = run.record.updates, run.record.status
                    say(f'{run.record.status} {run.spec.label}: {run.record.updates} '
                        f'{unit} in {run.record.wall_time_s:.0f} s (exit {code})'
                        + ('' if run.record.status == 'done'
                           else f'; see {run.spec.run_dir / "learner.log"}'))
                for run in running:
                    view.runs[run.spec.label].rows = last_update(run.spec.run_dir)
                view.update()
        finally:
            view.close()
            for run in running:                  # interrupted: stop the learners cleanly
                os.killpg(run.process.pid, signal.SIGTERM)
            for run in running:
                try:
                    code = run.process.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    os.killpg(run.process.pid, signal.SIGKILL)
                    code = run.process.wait()
                self._finish(run, code)
                if run.record.status == 'done':      # it had ended its budget meanwhile
                    counts['done'] += 1
                    if self.on_done is not None:
                        self.on_done(run.spec)
                    continue
                run.record.status = 'failed'
                write_record(run.spec.run_dir, run.record)
                counts['interrupted'] += 1
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        return counts
