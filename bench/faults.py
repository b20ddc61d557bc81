"""Fault injection: SIGKILL nodes at seeded random points, restart them, check what survived.

    python bench/faults.py [--scenarios all] [--seed 0] [--out runs/faults]

Scenarios: kill-<node> for each node of the five-process layout, kill-learner-one-process,
kills-during-checkpoints (8 kills, checkpoint_every 1) and full-disk (a 3 MB tmpfs, root only),
each in its own ROS domain on InvertedPendulum with IQL; signals (every command stopped by
SIGTERM or SIGINT, and by a second signal, with two busy loops on the cores). Reports exit
codes, closed episodes lost (must be 0), whether the metrics equal an unkilled run's, how soon
the others noticed, and how soon each command stopped; writes <out>/faults.json and
<out>/faults.md (docs/reliability.md, "Fault tests" and "Signals").
"""

from __future__ import annotations

import argparse
import csv
import json
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mixcvar_ros.core.process import ros_child_environment  # noqa: E402
from mixcvar_ros.store.transitions import TransitionIndex  # noqa: E402

ARGS = ['-p', 'experiment:=inverted_pendulum', '-p', 'batch_size:=6', '-p', 'max_updates:=40',
        '-p', 'iql_every:=4', '-p', 'iql_transitions:=1024', '-p', 'iql_batch_size:=64',
        '-p', 'hidden_sizes:=[64, 64]', '-p', 'checkpoint_every:=5']
NODES = ('sim_bridge', 'policy', 'rollout', 'iql', 'learner')
GONE = re.compile(r'\[(\d+\.\d+)\] \[[^]]*\]: peer (\w+) is gone')
CUT = re.compile(r'(\d+) episodes dropped so far')


def rows(run_dir: Path) -> list[dict]:
    """Return metrics.csv without wall time ([] if absent)."""
    try:
        with (run_dir / 'metrics.csv').open() as fh:
            return [{k: v for k, v in r.items() if k != 'wall_time_s'}
                    for r in csv.DictReader(fh)]
    except OSError:
        return []


class Scenario:
    """One scenario's processes, logs and result."""

    def __init__(self, out: Path, name: str, domain: int):
        self.folder = out / name
        shutil.rmtree(self.folder, ignore_errors=True)
        self.folder.mkdir(parents=True)
        self.name = name
        self.run_dir = self.folder / 'run'
        self.env = ros_child_environment(domain)
        self.procs: dict[str, list[subprocess.Popen]] = {}
        self.result: dict = {'scenario': name}

    def start(self, node: str, *extra: str, layout: str = 'five') -> subprocess.Popen:
        """Start a node of the run (its nth start logs to <node>.<n>.log)."""
        runs = self.procs.setdefault(node, [])
        args = [*ARGS, '-r', '__ns:=/faults', '-p', f'run_dir:={self.run_dir}', *extra]
        if node == 'learner' and layout == 'five':
            args += ['-p', 'nodes:=[]']
        log = (self.folder / f'{node}.{len(runs)}.log').open('w')
        process = subprocess.Popen(
            [sys.executable, '-m', 'mixcvar_ros', node, '--ros-args', *args], cwd=REPO,
            env=self.env, stdout=log, stderr=subprocess.STDOUT)
        runs.append(process)
        return process

    def wait_update(self, update: int, timeout: float = 300) -> None:
        """Wait until metrics.csv has that many rows."""
        deadline = time.monotonic() + timeout
        while len(rows(self.run_dir)) < update:
            if time.monotonic() > deadline:
                raise TimeoutError(f'{self.name}: no update {update}')
            time.sleep(0.02)

    def wait_learner(self, timeout: float = 300) -> int | None:
        """Wait for the (last) learner to end; None on timeout."""
        try:
            return self.procs['learner'][-1].wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            return None

    def kill(self, node: str) -> float:
        """SIGKILL the node's last process; return the time."""
        process = self.procs[node][-1]
        process.send_signal(signal.SIGKILL)
        process.wait()
        return time.time()

    def close(self) -> dict[str, int | None]:
        """Let the helpers stop on the shutdown notice; kill what is left; return exit codes."""
        codes = {}
        for node, runs in self.procs.items():
            try:
                codes[node] = runs[-1].wait(timeout=20)
            except subprocess.TimeoutExpired:
                codes[node] = None
        for runs in self.procs.values():
            for process in runs:
                if process.poll() is None:
                    process.kill()
                    process.wait()
        return codes

    def logs(self) -> str:
        """Return every log of the scenario."""
        return ''.join(p.read_text(errors='replace') for p in sorted(self.folder.glob('*.log')))

    def check_store(self) -> None:
        """Record trained episodes against the store's, and the episodes the rollout cut."""
        table = rows(self.run_dir)
        trained = int(table[-1]['episodes']) if table else 0
        try:
            with TransitionIndex(self.run_dir / 'bag', warn=False) as index:
                stored = index.episodes_ended
                self.result['superseded_steps'] = index.superseded_steps
        except Exception as exc:            # a bag that cannot be read is the finding
            stored, self.result['store_error'] = 0, str(exc)
        self.result.update(trained_episodes=trained, stored_episodes=stored,
                           lost_closed_episodes=max(0, trained - stored),
                           cut_episodes=max([int(n) for n in CUT.findall(self.logs())],
                                            default=0))


def reference(out: Path, domain: int) -> list[dict]:
    """Return the metrics of the run never killed (one process)."""
    scenario = Scenario(out, 'reference', domain)
    scenario.start('learner', layout='one')
    assert scenario.wait_learner() == 0, 'the reference run failed'
    scenario.close()
    return rows(scenario.run_dir)


def kill_in_five(out: Path, victim: str, at: int, domain: int, expected: list[dict]) -> dict:
    """Kill one node of the five-process layout after update `at`; restart it."""
    scenario = Scenario(out, f'kill-{victim}', domain)
    for node in NODES:
        scenario.start(node)
    started = time.monotonic()
    scenario.wait_update(at)
    # Peers see each other about a second after they start: a kill before that is a
    # node that never appeared, not one that went away.
    time.sleep(max(0.0, 5.0 - (time.monotonic() - started)))
    at = len(rows(scenario.run_dir))
    killed = scenario.kill(victim)
    time.sleep(3.0)
    scenario.start(victim, *(('-p', 'resume:=true') if victim == 'learner' else ()))
    code = scenario.wait_learner()
    codes = scenario.close()
    noticed = [float(t) - killed for t, name in GONE.findall(scenario.logs()) if name == victim]
    scenario.result.update(killed_after_update=at, learner_exit=code, exit_codes=codes,
                           finished=len(rows(scenario.run_dir)) == len(expected),
                           exact=rows(scenario.run_dir) == expected,
                           time_to_notice_s=round(min(noticed), 2) if noticed else None)
    scenario.check_store()
    return scenario.result


def kill_one_process(out: Path, name: str, kills: list[tuple[int, float]], domain: int,
                     expected: list[dict], extra: tuple[str, ...] = ()) -> dict:
    """Kill the one-process learner and resume it, once per (updates, seconds) in kills.

    Each kill comes `seconds` after the run (resumed or not) has made `updates` more rows
    than it had when it started.
    """
    scenario = Scenario(out, name, domain)
    scenario.start('learner', *extra, layout='one')
    done = []
    for more, delay in kills:
        start_rows = len(rows(scenario.run_dir))
        try:
            scenario.wait_update(min(start_rows + more, len(expected) - 1))
        except TimeoutError:
            break
        time.sleep(delay)
        if scenario.procs['learner'][-1].poll() is not None:
            break
        scenario.kill('learner')
        done.append(len(rows(scenario.run_dir)))
        scenario.start('learner', *extra, '-p', 'resume:=true', layout='one')
    code = scenario.wait_learner()
    scenario.close()
    scenario.result.update(killed_at_rows=done, learner_exit=code,
                           finished=len(rows(scenario.run_dir)) == len(expected),
                           exact=rows(scenario.run_dir) == expected,
                           resumes_refused=scenario.logs().count('cannot start'))
    scenario.check_store()
    return scenario.result


def full_disk(out: Path, domain: int) -> dict:
    """Run on a 3 MB tmpfs until it fills."""
    scenario = Scenario(out, 'full-disk', domain)
    disk = scenario.folder / 'disk'
    disk.mkdir()
    mounted = subprocess.run(['mount', '-t', 'tmpfs', '-o', 'size=3m', 'tmpfs', str(disk)],
                             capture_output=True, text=True)
    if mounted.returncode:
        return {'scenario': 'full-disk', 'skipped': mounted.stderr.strip()}
    try:
        scenario.run_dir = disk / 'run'
        scenario.start('learner', '-p', 'max_updates:=100000', '-p', 'batch_size:=16',
                       layout='one')
        code = scenario.wait_learner(timeout=120)
        scenario.close()
        logs = scenario.logs()
        scenario.result.update(
            learner_exit=code, tracebacks=logs.count('Traceback'),
            error_lines=[line for line in logs.splitlines() if '[ERROR]' in line][:3],
            metadata_written=(scenario.run_dir / 'bag' / 'metadata.yaml').is_file(),
            updates=len(rows(scenario.run_dir)))
        scenario.check_store()
        try:                          # what a third-party reader makes of the bag
            from rosbags.highlevel import AnyReader
            with AnyReader([scenario.run_dir / 'bag']) as reader:
                scenario.result['rosbags_messages'] = sum(1 for _ in reader.messages())
        except Exception as exc:
            scenario.result['rosbags_error'] = f'{type(exc).__name__}: {exc}'
        shutil.copytree(scenario.run_dir, scenario.folder / 'run-copy')
    finally:
        subprocess.run(['umount', str(disk)], capture_output=True)
    return scenario.result


# --- signals: how soon each command stops on SIGTERM / SIGINT, with both cores busy ---------

STOPPED = re.compile(r'\[(\d+\.\d+)\] \[[^]]*\]: stopped by signal')


class Busy:
    """Two busy loops (both cores of the build machines), for as long as the block runs."""

    def __enter__(self) -> Busy:
        """Start them."""
        self.loops = [subprocess.Popen([sys.executable, '-c', 'while True: pass'])
                      for _ in range(2)]
        return self

    def __exit__(self, *exc: object) -> None:
        """Stop them."""
        for loop in self.loops:
            loop.kill()
            loop.wait()


def wait_for(predicate, timeout: float = 180.0) -> bool:
    """Poll predicate() every 20 ms; return whether it held before the timeout."""
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def signal_one(scenario: Scenario, name: str, argv: list[str], ready, signum: int,
               again: bool = False) -> dict:
    """Start a command, wait until ready(log text), signal it; time its stop and exit.

    'stopped' is the wall-clock stamp of its "stopped by signal" log line, where it logs one
    (what resume needs is on disk from then on); 'exited' is when the process ended. With
    again=True a second signal follows 0.1 s after the first, and is what is timed.
    """
    log_path = scenario.folder / f'{name} {signal.Signals(signum).name}{" twice" * again}.log'
    with log_path.open('w') as log:
        process = subprocess.Popen(argv, cwd=REPO, env=scenario.env, stdout=log,
                                   stderr=subprocess.STDOUT)
    text = lambda: log_path.read_text(errors='replace')      # noqa: E731
    if not wait_for(lambda: ready(text()) or process.poll() is not None):
        process.kill()
        return {'command': name, 'signal': signal.Signals(signum).name, 'error': 'not ready'}
    if process.poll() is not None:
        return {'command': name, 'signal': signal.Signals(signum).name,
                'error': f'ended before the signal (exit {process.returncode})'}
    process.send_signal(signum)
    asked_wall, asked = time.time(), time.monotonic()
    if again:
        time.sleep(0.1)
        asked_wall, asked = time.time(), time.monotonic()
        process.send_signal(signum)
    try:
        code = process.wait(timeout=120)
    except subprocess.TimeoutExpired:
        process.kill()
        code = None
    exited = time.monotonic() - asked
    stamps = [float(t) for t in STOPPED.findall(text())]
    return {'command': name, 'signal': signal.Signals(signum).name + (' twice' if again else ''),
            'stopped_s': round(stamps[0] - asked_wall, 2) if stamps and not again else None,
            'exited_s': round(exited, 2), 'exit': code,
            'tracebacks': text().count('Traceback')}


def rows_at_least(run_dir: Path, n: int):
    """Return a ready() that waits for n metrics rows."""
    return lambda _text: len(rows(run_dir)) >= n


def signals(out: Path, domain: int) -> list[dict]:
    """Time every command's stop on SIGTERM (and SIGINT, and a second signal), under load."""
    scenario = Scenario(out, 'signals', domain)
    py = [sys.executable, '-m', 'mixcvar_ros']
    found = []

    def learner(run: str, *extra: str) -> list[str]:
        return [*py, 'learner', '--ros-args', *ARGS, '-p', 'max_updates:=100000',
                '-r', f'__ns:=/{run.replace("-", "_")}',
                '-p', f'run_dir:={scenario.folder / run}', *extra]
    with Busy():
        for signum in (signal.SIGTERM, signal.SIGINT):
            tag = signal.Signals(signum).name.lower()
            found.append(signal_one(scenario, 'learner', learner(f'learner-{tag}'),
                                    rows_at_least(scenario.folder / f'learner-{tag}', 2), signum))
        found.append(signal_one(scenario, 'learner', learner('learner-twice'),
                                rows_at_least(scenario.folder / 'learner-twice', 2),
                                signal.SIGTERM, again=True))
        bag = scenario.folder / 'learner-sigterm' / 'bag'
        found.append(signal_one(scenario, 'iql (offline)', [
            *py, 'iql', '--ros-args', *ARGS, '-p', 'offline:=true', '-p', f'bag:={bag}',
            '-p', 'offline_updates:=1000', '-p', 'iql_transitions:=100000'],
            lambda text: 'IQL update 1 on' in text, signal.SIGTERM))
        found.append(signal_one(scenario, 'replay', [
            *py, 'replay', '--ros-args', '-p', f'bag:={bag}', '-p', 'rate:=1.0',
            '-p', 'wait_for_subscribers:=0', '-r', '__ns:=/replayed'],
            lambda text: 'replaying' in text, signal.SIGTERM))
        found.append(signal_one(scenario, 'foxglove (live view)', [
            *py, 'foxglove', '--ros-args', '-p', 'port:=0', '-r', '__ns:=/viewed'],
            lambda text: 'Foxglove live view' in text, signal.SIGTERM))
        found.append(signal_one(scenario, 'topic hz', [*py, 'topic', 'hz', '/rosout'],
                                lambda text: 'Subscribed to' in text, signal.SIGINT))
        local = scenario.folder / 'local'
        found.append(signal_one(scenario, 'experiments.local', [
            sys.executable, '-m', 'mixcvar_ros.experiments.local', 'experiment:=maze',
            'max_updates:=100000', f'run_dir:={local}'], rows_at_least(local, 2),
            signal.SIGTERM))
        campaign = scenario.folder / 'campaign'
        found.append(signal_one(scenario, 'experiments (runner)', [
            sys.executable, '-m', 'mixcvar_ros.experiments', 'maze', '--methods', 'mix',
            '--seeds', '1', '--jobs', '1', '--no-tensorboard', '--set', 'max_updates=100000',
            '--out', str(campaign), '--domain-base', str(domain + 1)],
            rows_at_least(campaign / 'mix-seed0', 2), signal.SIGTERM))
        # The five-process layout: each helper signalled in turn while the others run.
        five = Scenario(out, 'signals-five', domain + 2)
        for node in NODES:
            five.start(node, '-p', 'max_updates:=100000')
        if wait_for(lambda: len(rows(five.run_dir)) >= 2):
            for node in ('sim_bridge', 'policy', 'rollout', 'iql', 'learner'):
                process = five.procs[node][-1]
                process.send_signal(signal.SIGTERM)
                asked = time.monotonic()
                try:
                    code = process.wait(timeout=60)
                except subprocess.TimeoutExpired:
                    process.kill()
                    code = None
                found.append({'command': f'{node} (five processes)', 'signal': 'SIGTERM',
                              'stopped_s': None, 'exited_s': round(time.monotonic() - asked, 2),
                              'exit': code, 'tracebacks': five.logs().count('Traceback')})
        five.close()
    return found


def signal_table(found: list[dict]) -> str:
    """Return the markdown table of docs/reliability.md, "Signals"."""
    lines = ['| command | signal | stopped after | exited after | exit | tracebacks |',
             '|---|---|---|---|---|---|']
    for r in found:
        if 'error' in r:
            lines.append(f'| {r["command"]} | {r["signal"]} | {r["error"]} | | | |')
            continue
        stopped = f'{r["stopped_s"]} s' if r['stopped_s'] is not None else ''
        lines.append(f'| {r["command"]} | {r["signal"]} | {stopped} | {r["exited_s"]} s | '
                     f'{r["exit"]} | {r["tracebacks"]} |')
    return '\n'.join(lines) + '\n'


def table(results: list[dict]) -> str:
    """Return the markdown table of docs/reliability.md."""
    lines = ['| scenario | what happened | lost (closed episodes) | time to notice |',
             '|---|---|---|---|']
    for r in results:
        if 'skipped' in r:
            lines.append(f'| {r["scenario"]} | skipped: {r["skipped"]} | | |')
            continue
        what = []
        if 'killed_after_update' in r:
            what.append(f'killed after update {r["killed_after_update"]}')
        if 'killed_at_rows' in r:
            what.append(f'{len(r["killed_at_rows"])} kills at rows {r["killed_at_rows"]}')
        if r.get('exit_codes'):
            what.append('exits ' + ', '.join(f'{k} {v}' for k, v in r['exit_codes'].items()))
        elif 'learner_exit' in r:
            what.append(f'learner exit {r["learner_exit"]}')
        if 'finished' in r:
            what.append('finished' if r['finished'] else 'NOT finished')
        if 'exact' in r:
            what.append('metrics identical to the run never killed' if r['exact']
                        else 'metrics differ from the run never killed')
        if r.get('cut_episodes'):
            what.append(f'{r["cut_episodes"]} cut episodes dropped')
        if r.get('error_lines'):
            what.append(f'{len(r["error_lines"])} error line(s), {r["tracebacks"]} tracebacks, '
                        f'metadata.yaml {"written" if r["metadata_written"] else "MISSING"}, '
                        f'{r["updates"]} updates kept')
        if 'rosbags_messages' in r:
            what.append(f'rosbags reads the bag ({r["rosbags_messages"]} messages)')
        if 'rosbags_error' in r:
            what.append(f'rosbags cannot open the bag ({r["rosbags_error"]})')
        lost = (f'{r["lost_closed_episodes"]} of {r["trained_episodes"]}'
                if 'lost_closed_episodes' in r else '')
        notice = f'{r["time_to_notice_s"]} s' if r.get('time_to_notice_s') is not None else ''
        lines.append(f'| {r["scenario"]} | {"; ".join(what)} | {lost} | {notice} |')
    return '\n'.join(lines) + '\n'


def main() -> int:
    """Run the scenarios and write the results."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--out', type=Path, default=REPO / 'runs' / 'faults')
    parser.add_argument('--scenarios', nargs='*', default=['all'])
    args = parser.parse_args()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed)
    domain = 160 + args.seed % 20
    wanted = set(args.scenarios)
    everything = 'all' in wanted
    started = time.monotonic()
    results = []
    kills = everything or any(w.startswith(('kill', 'full')) for w in wanted)
    expected = reference(out, domain) if kills else []
    for victim in NODES:
        if everything or f'kill-{victim}' in wanted:
            results.append(kill_in_five(out, victim, rng.randint(5, 30), domain + 1, expected))
            print(json.dumps(results[-1]), flush=True)
    if everything or 'kill-learner-one-process' in wanted:
        results.append(kill_one_process(out, 'kill-learner-one-process',
                                        [(rng.randint(5, 30), 0.0)], domain + 2, expected))
        print(json.dumps(results[-1]), flush=True)
    if everything or 'kills-during-checkpoints' in wanted:
        # Checkpoints change nothing the run learns: the same reference holds.
        # A state write at every update, and kills at random moments between two rows.
        results.append(kill_one_process(out, 'kills-during-checkpoints',
                                        [(1, rng.uniform(0.0, 0.3)) for _ in range(8)],
                                        domain + 4, expected, ('-p', 'checkpoint_every:=1')))
        print(json.dumps(results[-1]), flush=True)
    if everything or 'full-disk' in wanted:
        results.append(full_disk(out, domain + 5))
        print(json.dumps(results[-1]), flush=True)
    stops = []
    if everything or 'signals' in wanted:
        stops = signals(out, domain + 6)
        print(json.dumps(stops), flush=True)
    (out / 'faults.json').write_text(json.dumps({'seed': args.seed, 'args': ARGS,
                                                 'seconds': round(time.monotonic() - started),
                                                 'results': results, 'signals': stops},
                                                indent=1))
    text = table(results) + ('\n' + signal_table(stops) if stops else '')
    (out / 'faults.md').write_text(text)
    sys.stdout.write(text)
    return 0


if __name__ == '__main__':
    sys.exit(main())
