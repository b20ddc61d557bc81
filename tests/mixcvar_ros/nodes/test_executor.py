"""The executor choice (single | events) and the torch thread limit of every process."""

import csv
import os
import subprocess
import sys
from pathlib import Path

from mixcvar_ros.nodes.launch import EXECUTORS

REPO = Path(__file__).resolve().parents[3]
PENDULUM_IQL = ['-p', 'experiment:=inverted_pendulum', '-p', 'batch_size:=6', '-p', 'num_envs:=3',
                '-p', 'iql_every:=1', '-p', 'iql_batch_size:=32', '-p', 'iql_transitions:=256',
                '-p', 'hidden_sizes:=[32, 32]', '-p', 'max_updates:=3', '-p', 'seed:=3']


def rows_without_wall_time(run_dir):
    """Return metrics.csv rows without the wall-clock column."""
    with (Path(run_dir) / 'metrics.csv').open() as fh:
        return [{k: v for k, v in r.items() if k != 'wall_time_s'} for r in csv.DictReader(fh)]


def test_events_executor_runs_the_same_graph(graph, tmp_path):
    """Lockstep makes a run a function of its seeds: both executors give the same metrics."""
    runs = []
    for kind in EXECUTORS:
        g = graph(*PENDULUM_IQL, '-p', f'run_dir:={tmp_path / kind}', executor=kind)
        runs.append(rows_without_wall_time(g.run()))
        assert g.node('policy').versions_acted == {0, 1, 2}
        assert sum(n.io.dropped.total for n in (g.learner, *g.hosted)) == 0
        g.close()
    assert runs[0] == runs[1]
    assert [int(r['iql_updates']) for r in runs[0]] == [0, 1, 2]


def run_learner(tmp_path, *params, env_extra=None):
    """Run `python -m mixcvar_ros learner` to completion; return the finished process."""
    env = dict(os.environ, **(env_extra or {}))
    return subprocess.run(
        [sys.executable, '-m', 'mixcvar_ros', 'learner', '--ros-args', '-p', 'max_updates:=2',
         '-p', 'batch_size:=8', '-p', 'num_envs:=4', '-p', f'run_dir:={tmp_path}',
         '-r', f'__ns:=/executor_{os.getpid()}', *params],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=240)


def test_learner_process_with_events_executor(tmp_path):
    out = run_learner(tmp_path, '-p', 'executor:=events')
    assert out.returncode == 0, out.stderr
    assert [r['episodes'] for r in rows_without_wall_time(tmp_path)] == ['8', '16']


def test_unknown_executor_is_refused(tmp_path):
    out = run_learner(tmp_path, '-p', 'executor:=multi')
    assert out.returncode == 2
    assert 'executor must be one of' in out.stderr


def test_bad_thread_count_is_refused(tmp_path):
    out = run_learner(tmp_path, env_extra={'MIXCVAR_TORCH_THREADS': 'many'})
    assert out.returncode == 2
    assert 'MIXCVAR_TORCH_THREADS' in out.stderr
