"""The experiment runner's Ray backend: every run one Ray task, anywhere on a cluster.

Each (method, seed, grid point) is a task (`execute_run`) that runs the same command the local
pool runs, in a process of its own, under a ROS domain id taken from the host's pool
(experiments/domains.py) with loopback discovery. A task whose node or worker dies is retried
by Ray (`max_retries`) and resumes from the run's newest checkpoint; a run that fails for its
own reason returns a failed result with its log's tail and is not retried. A `CampaignDesk`
actor on the driver's node collects every task's progress and, without a shared filesystem,
receives each run's directory as an archive at every checkpoint and at its end (the bag only
with collect_bags once the run is done) and hands the newest one to a retry. docs/cluster.md.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import signal
import site
import subprocess
import sys
import tempfile
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

from mixcvar_ros.core.experiment import OFF_POLICY
from mixcvar_ros.core.runs.runstate import checkpoint_updates, state_dir
from mixcvar_ros.experiments import domains
from mixcvar_ros.experiments.archive import pack_run, unpack_run
from mixcvar_ros.experiments.desk import CampaignDesk
from mixcvar_ros.experiments.progress import CampaignProgress, RunProgress
from mixcvar_ros.experiments.grid import ExperimentError
from mixcvar_ros.experiments.runner import (RUN_FILE, RunSpec, begin_attempt, end_attempt,
                                            end_with_parent, is_done, keep_previous_attempt,
                                            read_record, ros_environment, write_record)

MARKER = '.mixcvar-campaign'          # in the output directory: proves a worker sees it
LOG_TAIL_LINES = 20
REPORT_EVERY_S = 1.0
STOP_WAIT_S = 60.0                    # a learner's grace after SIGTERM before SIGKILL
CANCEL_WAIT_S = 120.0                 # the driver's wait for cancelled tasks to save their runs


@dataclass(frozen=True)
class RayOptions:
    """How runs use the cluster (the command line's Ray options)."""

    address: str | None = None        # None: Ray's own rule (RAY_ADDRESS, a local `ray start`)
    cpus_per_run: float = 1.0         # Ray's num_cpus of each run's task
    gpus_per_run: float = 0.0         # Ray's num_gpus of each run's task
    shared_fs: bool = True            # False: run directories come back as archives
    collect_bags: bool = False        # without a shared filesystem: bring the bags back too
    retries: int = 3                  # re-executions of a task whose node or worker died
    ship_project: bool = False        # send this checkout's packages with the job (runtime_env)
    domain_first: int = 101           # the per-host pool of ROS domain ids: first..last
    domain_last: int = domains.LAST_DOMAIN_ID
    progress_every: float = 30.0      # seconds between progress lines off a terminal


def run_progress(run_dir: Path) -> tuple[int, int]:
    """Return (metrics rows, env steps of the last row) of a run directory so far."""
    try:
        with (run_dir / 'metrics.csv').open() as fh:
            lines = fh.read().splitlines()
    except OSError:
        return 0, 0
    if len(lines) < 2:
        return 0, 0
    header, last = lines[0].split(','), lines[-1].split(',')
    try:
        return len(lines) - 1, int(float(last[header.index('env_steps')]))
    except (ValueError, IndexError):
        return len(lines) - 1, 0


def log_tail(path: Path, lines: int = LOG_TAIL_LINES) -> str:
    """Return the last lines of a log file ('' if it cannot be read)."""
    try:
        with path.open('rb') as fh:
            fh.seek(0, os.SEEK_END)
            fh.seek(max(0, fh.tell() - 64 * 1024))
            text = fh.read().decode(errors='replace')
    except OSError:
        return ''
    return '\n'.join(text.splitlines()[-lines:])


def checkpoint_mark(run_dir: Path) -> tuple:
    """Return what changes when the run writes a checkpoint (its update folders, its state)."""
    offpolicy = state_dir(run_dir) / 'offpolicy' / 'state.safetensors'
    try:
        stamp = offpolicy.stat().st_mtime_ns
    except OSError:
        stamp = 0
    return tuple(checkpoint_updates(run_dir)), stamp


def package_roots() -> list[str]:
    """Return the folders holding this worker's mixcvar_ros, sim_bridge and msg_schemas."""
    import msg_schemas
    import sim_bridge

    import mixcvar_ros

    installed = {str(Path(p).resolve()) for p in site.getsitepackages()}
    roots = []
    for module in (mixcvar_ros, sim_bridge, msg_schemas):
        root = str(Path(module.__file__).resolve().parents[1])
        if root not in installed and root not in roots:
            roots.append(root)
    return roots


def hold_lock(path: Path, timeout_s: float) -> int:
    """Return a descriptor holding an exclusive flock on path, waiting up to timeout_s."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return fd
        except BlockingIOError:
            if time.monotonic() > deadline:
                os.close(fd)
                raise TimeoutError(f'{path} stayed locked for {timeout_s:.0f} s') from None
            time.sleep(0.25)


def collect(ref):
    """Return an object's value without blocking in Ray.

    A task blocked in ray.get, or even in ray.wait with a zero timeout, lends its CPU to the
    node's next task, which then runs a second learner on the CPU this run reserved (measured
    on the simulated cluster); a future resolved by Ray's own thread lends nothing.
    """
    future = ref.future()
    while not future.done():
        time.sleep(0.05)
    return future.result()


def lock_name(label: str) -> str:
    """Return a run's lock file name (its label with the grid folder flattened)."""
    return label.replace('/', '__') + '.lock'


def spec_payload(spec: RunSpec) -> dict:
    """Return a run's spec as plain data for the task."""
    return {'domain': spec.domain, 'method': spec.method, 'seed': spec.seed,
            'run_dir': str(spec.run_dir.absolute()),
            'overrides': [list(p) for p in spec.overrides],
            'engine': spec.engine, 'tensorboard': spec.tensorboard,
            'point': [list(p) for p in spec.point]}


def spec_from_payload(data: dict) -> RunSpec:
    """Return the RunSpec of spec_payload()."""
    return RunSpec(data['domain'], data['method'], data['seed'], Path(data['run_dir']),
                   tuple(tuple(p) for p in data['overrides']), data['engine'],
                   data['tensorboard'], point=tuple(tuple(p) for p in data['point']))


def stop_process(process: subprocess.Popen) -> int:
    """SIGTERM the learner's process group (it saves its checkpoint), SIGKILL if it hangs."""
    try:
        os.killpg(process.pid, signal.SIGTERM)
        return process.wait(timeout=STOP_WAIT_S)
    except ProcessLookupError:
        return process.wait()
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        return process.wait()


def execute_run(payload: dict, desk) -> dict:
    """Run one learner to its end on this node (the body of every run's Ray task)."""
    spec = spec_from_payload(payload['spec'])
    campaign = payload['campaign']
    label, attempt = spec.label, uuid.uuid4().hex
    node = ray.get_runtime_context().get_node_id()
    # Not waited for (see collect()): the desk runs one caller's calls in order, so begin
    # comes before this task's reports and archives.
    desk.begin.remote(label, attempt, node)
    result = {'label': label, 'status': 'failed', 'node': node, 'returncode': None,
              'updates': 0, 'wall_time_s': 0.0, 'ros_domain_id': None, 'reason': '',
              'log_tail': '', 'resumed': 0}
    if campaign['shared_fs']:
        marker = Path(campaign['out']) / MARKER
        try:
            seen = marker.read_text().strip()
        except OSError:
            seen = ''
        if seen != campaign['token']:
            result['reason'] = (f'{campaign["out"]} is not this campaign\'s output directory on '
                                f'node {node[:8]} (no shared filesystem there? use '
                                f'--no-shared-fs)')
            return result
        locks = Path(campaign['out']) / '.runner-locks'
    else:
        scratch = Path(tempfile.gettempdir()) / 'mixcvar_ros-runs' / campaign['token']
        spec = replace(spec, run_dir=scratch / label)
        locks = scratch / '.runner-locks'
    # A retry waits here until the learner of the attempt it replaces has exited.
    run_lock = hold_lock(locks / lock_name(label), timeout_s=2 * STOP_WAIT_S + 60)
    lease = None
    try:
        if not campaign['shared_fs']:
            shutil.rmtree(spec.run_dir, ignore_errors=True)
            data = collect(desk.fetch.remote(label))
            if data is not None:
                unpack_run(data, spec.run_dir)
            spec.run_dir.parent.mkdir(parents=True, exist_ok=True)
        lease = domains.acquire(campaign['domain_first'], campaign['domain_last'], holder=label)
        result = supervise(spec, lease, run_lock, desk, attempt, node, payload['cwd'], result,
                           push=None if campaign['shared_fs'] else
                           (lambda final: push_archive(spec, desk, attempt, final,
                                                       campaign['collect_bags'])))
    finally:
        if lease is not None:
            lease.release()
        os.close(run_lock)
    if not campaign['shared_fs']:        # the driver has it all now
        for leftover in [spec.run_dir, *spec.run_dir.parent.glob(f'{spec.run_dir.name}.attempt*')]:
            shutil.rmtree(leftover, ignore_errors=True)
    return result


def push_archive(spec: RunSpec, desk, attempt: str, final: bool, collect_bags: bool):
    """Send the run directory to the driver (a finished run's bag only with collect_bags).

    Return the reference of the desk's answer, which raises if the archive was refused.
    """
    record = read_record(spec.run_dir)
    done = final and record is not None and record.status == 'done'
    return desk.push.remote(spec.label, attempt,
                            pack_run(spec.run_dir, include_bag=collect_bags or not done))


def supervise(spec: RunSpec, lease: domains.DomainLease, run_lock: int, desk, attempt: str,
              node: str, cwd: str, result: dict, push: Callable[[bool], object] | None) -> dict:
    """Start the learner (resuming where it can), watch it, and return the run's result.

    The learner inherits the domain lease and the run's lock: both stay taken until it has
    exited, even if this task's worker dies first.
    """
    domain_id = lease.domain_id
    env_roots = package_roots()
    budget = spec.max_updates()
    fresh = False
    while True:
        command, record, resume, earlier_s = begin_attempt(
            spec, domain_id, sys.executable, lambda text: desk.note.remote(spec.label, text),
            fresh, node=node)
        if push is not None and resume:
            collect(desk.record.remote(spec.label, attempt,
                                       (spec.run_dir / RUN_FILE).read_text()))
        env = ros_environment(domain_id)
        env['PYTHONPATH'] = os.pathsep.join([*env_roots, env.get('PYTHONPATH', '')]).strip(
            os.pathsep)
        started = time.monotonic()
        with (spec.run_dir / 'learner.log').open('a' if resume else 'w') as log:
            process = subprocess.Popen(
                command, stdout=log, stderr=subprocess.STDOUT, env=env,
                cwd=cwd if Path(cwd).is_dir() else None, start_new_session=True,
                preexec_fn=end_with_parent, pass_fds=[lease.fd, run_lock])
            try:
                code = watch(process, spec, desk, attempt, domain_id, push)
            except KeyboardInterrupt:          # ray.cancel: stop it resumable, then report
                code = stop_process(process)
                end_attempt(spec.run_dir, record, code, earlier_s + time.monotonic() - started,
                            budget)
                done = record.status == 'done'       # it had ended its budget meanwhile
                if not done:
                    record.status = 'failed'
                    write_record(spec.run_dir, record)
                if push is not None:
                    collect(push(True))
                return {**result, 'status': 'done' if done else 'interrupted', 'returncode': code,
                        'updates': record.updates, 'wall_time_s': record.wall_time_s,
                        'ros_domain_id': domain_id}
        end_attempt(spec.run_dir, record, code, earlier_s + time.monotonic() - started, budget)
        if resume and code == 2:               # the learner refused to resume it: start again
            desk.note.remote(spec.label, 'cannot resume (see its learner.log); starting it '
                             'again from scratch')
            fresh = True
            continue
        break
    if push is not None:
        collect(push(True))
    failed = record.status != 'done'
    return {**result, 'status': record.status, 'returncode': code, 'updates': record.updates,
            'wall_time_s': record.wall_time_s, 'ros_domain_id': domain_id,
            'resumed': record.resumed,
            'log_tail': log_tail(spec.run_dir / 'learner.log') if failed else '',
            'reason': (f'exit {code}' if code else
                       f'exited 0 after {record.updates} of {budget} updates') if failed else ''}


def watch(process: subprocess.Popen, spec: RunSpec, desk, attempt: str, domain_id: int,
          push: Callable[[bool], object] | None) -> int:
    """Wait for the learner, reporting progress and (no shared fs) pushing its checkpoints.

    One archive is in flight at a time; a checkpoint made meanwhile goes with the next one.
    """
    mark = checkpoint_mark(spec.run_dir)
    last, in_flight = None, None
    while True:
        try:
            code = process.wait(timeout=REPORT_EVERY_S)
            break
        except subprocess.TimeoutExpired:
            pass
        rows, steps = run_progress(spec.run_dir)
        if (rows, steps) != last:
            last = (rows, steps)
            desk.report.remote(spec.label, attempt, rows=rows, env_steps=steps,
                               domain_id=domain_id)
        if push is None:
            continue
        if in_flight is not None and in_flight.done():
            in_flight.result()                     # raises if the desk refused the archive
            in_flight = None
        if in_flight is None and (now := checkpoint_mark(spec.run_dir)) != mark:
            mark, in_flight = now, push(False).future()
    if in_flight is not None:
        in_flight.result()
    return code


class RayRunner:
    """Runs specs as Ray tasks on the cluster at options.address; same counts as Runner."""

    def __init__(self, options: RayOptions, out: Path,
                 print_fn: Callable[[str], None] | None = None, live: bool | None = None,
                 on_done: Callable[[RunSpec], None] | None = None):
        if options.cpus_per_run <= 0 or options.gpus_per_run < 0 or options.retries < 0:
            raise ExperimentError('--cpus-per-run must be > 0, --gpus-per-run and --retries '
                                  '>= 0')
        if not 0 <= options.domain_first <= options.domain_last <= domains.LAST_DOMAIN_ID:
            raise ExperimentError(f'ROS domain ids {options.domain_first}..'
                                  f'{options.domain_last} are outside 0..'
                                  f'{domains.LAST_DOMAIN_ID}')
        self.options = options
        self.out = out.absolute()
        self.print = print_fn or (lambda line: print(line, flush=True))
        self.live = live
        self.on_done = on_done        # called with each run that finishes its budget
        self.token = uuid.uuid4().hex[:12]
        self.desk = None
        self.stops = 0                    # SIGINT / SIGTERM received; a second one forces

    def connect(self) -> None:
        """Join the cluster and start the campaign's desk on this (the driver's) node."""
        if self.desk is not None:
            return
        runtime_env = {}
        if self.options.ship_project:
            import msg_schemas
            import sim_bridge

            import mixcvar_ros
            runtime_env['py_modules'] = [mixcvar_ros, sim_bridge, msg_schemas]
        try:
            ray.init(address=self.options.address, runtime_env=runtime_env or None,
                     ignore_reinit_error=True, log_to_driver=True)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            raise ExperimentError(f'cannot join the Ray cluster at '
                                  f'{self.options.address or "(Ray default)"}: {exc}') from None
        here = ray.get_runtime_context().get_node_id()
        desk = ray.remote(CampaignDesk).options(
            num_cpus=0, max_restarts=0,
            scheduling_strategy=NodeAffinitySchedulingStrategy(here, soft=False))
        self.desk = desk.remote(str(self.out))
        try:
            ray.get(self.desk.snapshot.remote(0))
        except ray.exceptions.RayActorError as exc:
            self.desk = None
            raise ExperimentError(
                'the cluster\'s workers cannot run this version of mixcvar_ros (install it on '
                'every worker as the README says, or pass --ship-project): '
                + str(exc).strip().splitlines()[-1]) from None
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / MARKER).write_text(self.token + '\n')

    def _stop(self, signum, frame) -> None:
        self.stops += 1

    def run(self, specs: Sequence[RunSpec]) -> dict[str, int]:
        """Run every spec not done yet; return counts of done, skipped, failed, interrupted."""
        todo = [s for s in specs if not is_done(s)]
        counts = {'done': 0, 'skipped': len(specs) - len(todo), 'failed': 0, 'interrupted': 0}
        if counts['skipped']:
            self.print(f'{counts["skipped"]} of {len(specs)} runs already done: skipped')
        if not todo:
            return counts
        self.connect()
        if not self.options.shared_fs:
            for spec in todo:
                self._keep_unresumable(spec)
        campaign = {'token': self.token, 'out': str(self.out),
                    'shared_fs': self.options.shared_fs,
                    'collect_bags': self.options.collect_bags,
                    'domain_first': self.options.domain_first,
                    'domain_last': self.options.domain_last}
        task = ray.remote(execute_run)
        refs = {}
        for spec in todo:
            options = dict(num_cpus=self.options.cpus_per_run, max_retries=self.options.retries,
                           retry_exceptions=False, name=f'mixcvar_ros {spec.label}')
            if self.options.gpus_per_run:
                options['num_gpus'] = self.options.gpus_per_run
            payload = {'spec': spec_payload(spec), 'campaign': campaign, 'cwd': os.getcwd()}
            refs[task.options(**options).remote(payload, self.desk)] = spec
        view = CampaignProgress(
            [RunProgress(s.label, s.max_updates(), *run_progress(s.run_dir)) for s in todo],
            counts['skipped'], self.options.progress_every, self.print, self.live)
        previous = {sig: signal.signal(sig, self._stop) for sig in (signal.SIGINT, signal.SIGTERM)}
        pending = list(refs)
        seen = 0
        try:
            while pending and not self.stops:
                ready, pending = ray.wait(pending, num_returns=len(pending), timeout=0.5)
                for ref in ready:
                    self._finished(refs[ref], self._result(ref, refs[ref]), view, counts)
                seen = self._refresh(view, seen)
            if pending:
                view.event(f'stopping: cancelling {len(pending)} runs, each saves its state '
                           f'(again to force)')
                for ref in pending:
                    ray.cancel(ref)
                deadline = time.monotonic() + CANCEL_WAIT_S
                while pending and self.stops < 2 and time.monotonic() < deadline:
                    ready, pending = ray.wait(pending, num_returns=len(pending), timeout=0.5)
                    for ref in ready:
                        self._finished(refs[ref], self._result(ref, refs[ref]), view, counts)
                for ref in pending:                        # still not back: stop them hard
                    ray.cancel(ref, force=True)
                    self._finished(refs[ref], {'status': 'interrupted'}, view, counts)
                self._refresh(view, seen)
        finally:
            view.close()
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        return counts

    def _keep_unresumable(self, spec: RunSpec) -> None:
        """Move aside a run directory that a task would not resume (no shared filesystem).

        The task starts such a run again in its node's scratch folder; its previous attempt
        is kept here beside it, as the local runner keeps it.
        """
        previous = read_record(spec.run_dir)
        if spec.run_dir.exists() and not (
                previous is not None and previous.engine == spec.engine
                and previous.overrides == dict(spec.overrides) and spec.resumable()):
            self.print(f'{spec.label}: previous attempt kept in '
                       f'{keep_previous_attempt(spec.run_dir)}')

    def _result(self, ref, spec: RunSpec) -> dict:
        """Return a finished task's result; a task Ray gave up on becomes a failed one."""
        try:
            return ray.get(ref)
        except ray.exceptions.TaskCancelledError:
            return {'status': 'interrupted'}
        except ray.exceptions.RayTaskError as exc:             # our code raised: not retried
            return {'status': 'failed', 'reason': 'the task raised',
                    'log_tail': str(exc).strip()[-2000:]}
        except ray.exceptions.RayError as exc:                  # retries used up
            return {'status': 'failed', 'reason': f'lost its node or worker '
                    f'{self.options.retries + 1} times ({type(exc).__name__})'}

    def _refresh(self, view: CampaignProgress, seen: int) -> int:
        """Take the desk's progress into the view; return how many events were printed."""
        state, events = ray.get(self.desk.snapshot.remote(seen))
        for line in events:
            view.event(line)
        for label, values in state.items():
            run = view.runs.get(label)
            if run is not None and run.state in ('pending', 'running'):
                run.state = 'running'
                run.rows, run.env_steps = values['rows'], values['env_steps']
                run.node = values['node']
        view.update()
        return seen + len(events)

    def _finished(self, spec: RunSpec, result: dict, view: CampaignProgress,
                  counts: dict[str, int]) -> None:
        """Count and print a run's end, its log's tail once if it failed."""
        status = result.get('status', 'failed')
        run = view.runs[spec.label]
        run.state = status if status in ('done', 'failed', 'interrupted') else 'failed'
        counts[run.state] += 1
        run.rows = max(run.rows, result.get('updates') or 0)
        unit = 'metrics rows' if spec.method in OFF_POLICY else 'updates'
        if status == 'done' and self.on_done is not None:
            self.on_done(spec)
        if status == 'done':
            view.event(f'done {spec.label}: {result["updates"]} {unit} in '
                       f'{result["wall_time_s"]:.0f} s on node {result["node"][:8]} '
                       f'(ROS_DOMAIN_ID={result["ros_domain_id"]})')
        elif status == 'interrupted':
            view.event(f'interrupted {spec.label}: resumable from its newest checkpoint')
        else:
            tail = result.get('log_tail', '')
            view.event(f'failed {spec.label}: {result.get("reason", "")}'
                       + ('; its log ends:\n    ' + tail.replace('\n', '\n    ')
                          if tail else ''))
