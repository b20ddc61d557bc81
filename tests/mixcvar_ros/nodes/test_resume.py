"""Runs that survive: no clobbering, exact resume after SIGKILL, restarted nodes, liveliness."""

from __future__ import annotations

import csv
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mixcvar_ros.store.transitions import TransitionIndex

REPO = Path(__file__).resolve().parents[3]
MAZE = ['-p', 'batch_size:=20', '-p', 'num_envs:=8', '-p', 'max_updates:=40',
        '-p', 'checkpoint_every:=10']
PENDULUM = ['-p', 'experiment:=inverted_pendulum', '-p', 'batch_size:=6', '-p', 'max_updates:=20',
            '-p', 'iql_every:=3', '-p', 'iql_transitions:=512', '-p', 'iql_batch_size:=32',
            '-p', 'hidden_sizes:=[32, 32]', '-p', 'checkpoint_every:=5']
GONE = re.compile(r'\[(\d+\.\d+)\] \[[^]]*\]: peer (\w+) is gone')


def rows(run_dir: Path) -> list[dict]:
    """Return metrics.csv without the wall-clock column ([] while it is not there)."""
    try:
        with (run_dir / 'metrics.csv').open() as fh:
            return [{k: v for k, v in r.items() if k != 'wall_time_s'}
                    for r in csv.DictReader(fh)]
    except OSError:
        return []


def start(name: str, args: list[str], log: Path | None = None) -> subprocess.Popen:
    """Start `python -m mixcvar_ros <name> --ros-args <args>` (output to log, or piped)."""
    out = log.open('w') if log is not None else subprocess.PIPE
    return subprocess.Popen([sys.executable, '-m', 'mixcvar_ros', name, '--ros-args', *args],
                            cwd=REPO, stdout=out, stderr=subprocess.STDOUT if log else
                            subprocess.PIPE, text=True, env=dict(os.environ))


def wait_rows(run_dir: Path, count: int, process: subprocess.Popen, timeout: float = 120):
    """Wait until metrics.csv has count rows (the process must stay alive meanwhile)."""
    deadline = time.monotonic() + timeout
    while len(rows(run_dir)) < count:
        assert process.poll() is None, 'the learner ended early'
        assert time.monotonic() < deadline, 'no progress'
        time.sleep(0.02)


def finish(process: subprocess.Popen, timeout: float = 180) -> str:
    """Wait for a process; return its stderr (or '' when it wrote to a log)."""
    _, err = process.communicate(timeout=timeout)
    return err or ''


def everything_under(folder: Path) -> dict[str, tuple[int, int]]:
    """Return (size, mtime) of every file under folder."""
    return {str(p.relative_to(folder)): (p.stat().st_size, p.stat().st_mtime_ns)
            for p in folder.rglob('*') if p.is_file()}


def test_a_run_dir_that_holds_a_run_is_refused_and_left_as_it_was(tmp_path):
    run = tmp_path / 'run'
    first = start('learner', [*MAZE, '-p', 'max_updates:=3', '-p', f'run_dir:={run}'])
    assert first.wait(timeout=120) == 0, finish(first)
    before = everything_under(run)
    again = start('learner', [*MAZE, '-p', 'max_updates:=3', '-p', f'run_dir:={run}'])
    err = finish(again)
    assert again.returncode == 2
    assert f'cannot start: run_dir {run} already holds a run' in err and 'resume:=true' in err
    assert everything_under(run) == before              # not one byte touched
    assert len(rows(run)) == 3


def test_a_learner_killed_during_start_up_is_started_afresh_by_resume(tmp_path):
    # Killed before its first metrics row: metrics.csv (a header), checkpoints/run/epoch.json,
    # maybe a bag; no complete checkpoint. Neither message points at the other any more.
    run = tmp_path / 'run'
    slow = start('learner', ['-p', 'batch_size:=100000', '-p', 'num_envs:=8',
                             '-p', f'run_dir:={run}'])
    deadline = time.monotonic() + 120
    while not ((run / 'metrics.csv').exists()
               and (run / 'checkpoints' / 'run' / 'epoch.json').exists()):
        assert slow.poll() is None and time.monotonic() < deadline, finish(slow)
        time.sleep(0.02)
    slow.send_signal(signal.SIGKILL)
    slow.wait(timeout=30)
    assert rows(run) == []
    left = sorted(p.name for p in run.iterdir())
    again = start('learner', [*MAZE, '-p', 'max_updates:=3', '-p', f'run_dir:={run}'])
    err = finish(again)
    assert again.returncode == 2
    assert f'run_dir {run} holds a run that never wrote a metrics row' in err
    assert '-p resume:=true starts it afresh' in err
    resumed = start('learner', [*MAZE, '-p', 'max_updates:=3', '-p', f'run_dir:={run}',
                                '-p', 'resume:=true'])
    err = finish(resumed)
    assert resumed.returncode == 0, err
    assert 'held a run that never wrote a metrics row: starting it afresh' in err
    assert [int(r['update']) for r in rows(run)] == [1, 2, 3]
    assert all((run / f'{name}.attempt1').exists() for name in left)
    assert (run / 'checkpoints.attempt1' / 'run' / 'epoch.json').is_file()


@pytest.mark.parametrize('args, kill_after', [(MAZE, 27), (PENDULUM, 13)],
                         ids=['maze', 'pendulum_with_iql'])
def test_sigkill_then_resume_ends_as_the_run_that_was_not_killed(tmp_path, args, kill_after):
    whole = start('learner', [*args, '-p', f'run_dir:={tmp_path / "whole"}'])
    assert whole.wait(timeout=180) == 0, finish(whole)
    run = tmp_path / 'killed'
    killed = start('learner', [*args, '-p', f'run_dir:={run}'])
    wait_rows(run, kill_after, killed)
    killed.send_signal(signal.SIGKILL)
    killed.wait()
    resumed = start('learner', [*args, '-p', f'run_dir:={run}', '-p', 'resume:=true'])
    err = finish(resumed)
    assert resumed.returncode == 0, err
    assert re.search(r'resumed from the checkpoint at update \d+ \(epoch 1\)', err)
    assert 'went back to the state of update' in err
    assert rows(run) == rows(tmp_path / 'whole')
    # The store kept what the killed run recorded: the crashed file was repaired, and the
    # steps it made after its checkpoint are there but superseded.
    assert 'left incomplete by a crash; repaired' in err
    with TransitionIndex(run / 'bag', warn=False) as index:
        assert index.superseded_steps > 0
        assert index.episodes_ended >= int(rows(run)[-1]['episodes'])


class FiveProcesses:
    """The graph as five processes in one namespace, each logging to its own file."""

    NODES = ('sim_bridge', 'policy', 'rollout', 'iql', 'learner')

    def __init__(self, folder: Path, args: list[str]):
        self.folder = folder
        self.args = [*args, '-r', '__ns:=/five', '-p', f'run_dir:={folder / "run"}']
        self.procs: dict[str, list[subprocess.Popen]] = {}
        for name in self.NODES:
            self.start(name)

    def start(self, name: str, *extra: str) -> None:
        """Start (or start again) one node with its own command."""
        runs = self.procs.setdefault(name, [])
        learner = ['-p', 'nodes:=[]'] if name == 'learner' else []
        log = self.folder / f'{name}.{len(runs)}.log'
        runs.append(start(name, [*self.args, *learner, *extra], log))

    def kill(self, name: str) -> float:
        """SIGKILL a node; return when."""
        self.procs[name][-1].send_signal(signal.SIGKILL)
        self.procs[name][-1].wait()
        return time.time()

    def logs(self) -> str:
        """Return every log written so far."""
        return ''.join(p.read_text() for p in sorted(self.folder.glob('*.log')))

    def close(self) -> dict[str, int | None]:
        """Wait for the helpers to stop by themselves (the shutdown notice), then clean up."""
        codes = {}
        for name, runs in self.procs.items():
            try:
                codes[name] = runs[-1].wait(timeout=20)
            except subprocess.TimeoutExpired:
                codes[name] = None
        for runs in self.procs.values():
            for process in runs:
                if process.poll() is None:
                    process.kill()
                    process.wait()
        return codes


@pytest.mark.parametrize('victim', ['learner', 'rollout', 'iql'])
def test_a_killed_node_started_again_rejoins_the_five_process_graph(tmp_path, victim):
    graph = FiveProcesses(tmp_path, PENDULUM)
    run = tmp_path / 'run'
    started = time.monotonic()
    try:
        learner = graph.procs['learner'][0]
        wait_rows(run, 8, learner)
        time.sleep(max(0.0, 5.0 - (time.monotonic() - started)))    # until peers saw it
        killed_at = graph.kill(victim)
        time.sleep(3)
        graph.start(victim, *(('-p', 'resume:=true') if victim == 'learner' else ()))
        deadline = time.monotonic() + 180
        while graph.procs['learner'][-1].poll() is None:
            assert time.monotonic() < deadline, graph.logs()[-3000:]
            time.sleep(0.1)
        assert graph.procs['learner'][-1].returncode == 0
    finally:
        codes = graph.close()
    assert codes == {name: 0 for name in FiveProcesses.NODES}, graph.logs()[-3000:]
    logs = graph.logs()
    table = rows(run)
    assert [int(r['update']) for r in table] == list(range(1, 21))
    # The peers noticed the kill and said which node it was: about a second later through
    # liveliness; if DDS had not reported the victim's liveliness yet (it can take seconds on
    # a loaded machine), when its replacement appeared (3 s later, plus discovery).
    noticed = [float(t) - killed_at for t, name in GONE.findall(logs) if name == victim]
    assert noticed and min(noticed) < 8.0, noticed
    # Every episode the learner trained on is in the store.
    with TransitionIndex(run / 'bag', warn=False) as index:
        assert index.episodes_ended >= int(table[-1]['episodes'])
    if victim == 'learner':
        one = tmp_path / 'one'
        reference = start('learner', [*PENDULUM, '-p', f'run_dir:={one}'])
        assert reference.wait(timeout=180) == 0
        reference_rows = rows(one)
        assert len(reference_rows) == len(table)
        differ = [int(a['update']) for a, b in zip(table, reference_rows) if a != b]
        warnings = [line for line in logs.splitlines() if '[WARN]' in line]
        assert not differ, (differ, warnings[-20:])   # an exact continuation
    if victim == 'iql':
        assert 'restarted: pi_neutral version' in logs


def test_a_peer_that_stays_away_stops_the_learner_with_exit_3(tmp_path):
    learner = start('learner', ['-p', 'nodes:=[]', '-p', 'peer_timeout:=2.0',
                                '-p', f'run_dir:={tmp_path}', '-r', '__ns:=/alone'])
    err = finish(learner, timeout=60)
    assert learner.returncode == 3, err
    assert 'peer sim_bridge missing for more than 2 s (missing now: sim_bridge, policy, rollout)' \
        in err
    assert (tmp_path / 'checkpoints' / 'policy.safetensors').is_file()


@pytest.mark.parametrize('args, message', [
    (['--params-file', '/no/such/file.yaml'], 'cannot read the params file /no/such/file.yaml'),
    (['-p', 'run_dir:=/etc/hostname/run'], 'run_dir /etc/hostname/run: /etc/hostname is not a'),
])
def test_what_cannot_start_says_so_in_one_line(args, message):
    process = start('learner', args)
    err = finish(process, timeout=60)
    assert process.returncode == 2
    assert err.strip().count('\n') == 0 and message in err and 'Traceback' not in err


def test_a_params_file_that_is_not_node_sections_is_refused(tmp_path):
    (tmp_path / 'bad.yaml').write_text('just a string\n')
    process = start('sim_bridge', ['--params-file', str(tmp_path / 'bad.yaml')])
    err = finish(process, timeout=60)
    assert process.returncode == 2 and 'must map node names' in err


def test_a_full_disk_stops_the_run_with_one_error_and_keeps_the_store(tmp_path):
    disk = tmp_path / 'disk'
    disk.mkdir()
    mounted = subprocess.run(['mount', '-t', 'tmpfs', '-o', 'size=2m', 'tmpfs', str(disk)],
                             capture_output=True)
    if mounted.returncode != 0:
        pytest.skip('cannot mount a tmpfs here: ' + mounted.stderr.decode().strip())
    try:
        learner = start('learner', ['-p', 'experiment:=inverted_pendulum',
                                    '-p', 'max_updates:=100000', '-p', 'batch_size:=16',
                                    '-p', 'iql_every:=10', '-p', 'iql_transitions:=512',
                                    '-p', 'iql_batch_size:=32', '-p', f'run_dir:={disk / "run"}'])
        err = finish(learner, timeout=120)
        assert learner.returncode == 1, err
        assert 'Traceback' not in err
        assert len(re.findall(r'No space left on device', err)) >= 1
        assert re.search(r'\[ERROR\].*No space left on device', err)
        assert len(rows(disk / 'run')) > 0
        # What was closed stays complete: the store reads back, its metadata written.
        with TransitionIndex(disk / 'run' / 'bag', warn=False) as index:
            assert len(index) > 0
        assert (disk / 'run' / 'bag' / 'metadata.yaml').is_file()
    finally:
        subprocess.run(['umount', str(disk)], capture_output=True)
