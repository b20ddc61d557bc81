"""The experiment runner: real learner processes, two seeds, a few updates, then a resume."""

import csv
import io
import json
import os
import shutil
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from mixcvar_ros.core.runs.metrics import read_metrics
from mixcvar_ros.experiments import domains
from mixcvar_ros.experiments.local import parse_assignments
from mixcvar_ros.experiments.grid import ExperimentError, parse_overrides
from mixcvar_ros.core.runs.runstate import node_state_path
from mixcvar_ros.experiments.runner import (Runner, RunRecord, begin_attempt, end_attempt, is_done,
                                            keep_previous_attempt, plan, read_record,
                                            write_record)

REPO = Path(__file__).resolve().parents[3]


def without_wall_time(text):
    """Return metrics.csv text as rows of strings, without the wall-clock column."""
    return [{k: v for k, v in row.items() if k != 'wall_time_s'}
            for row in csv.DictReader(io.StringIO(text))]


def test_plan_is_seed_major_with_one_directory_per_run(tmp_path):
    specs = plan('maze', ['mix', 'reinforce'], [0, 1], tmp_path, (('max_updates', '5'),))
    assert [s.name for s in specs] == ['mix-seed0', 'reinforce-seed0', 'mix-seed1',
                                       'reinforce-seed1']
    command = specs[1].command('python')
    assert command[:5] == ['python', '-m', 'mixcvar_ros', 'learner', '--ros-args']
    assert 'algorithm:=reinforce' in command and 'max_updates:=5' in command
    assert 'tensorboard:=true' in command
    assert 'tensorboard:=true' not in plan('maze', ['mix'], [0], tmp_path,
                                           tensorboard=False)[0].command('python')
    assert command.index('max_updates:=5') > command.index('seed:=0')   # overrides win
    assert specs[0].max_updates() == 5
    assert plan('maze', ['mix'], [0], tmp_path)[0].max_updates() == 600   # the domain YAML


@pytest.mark.parametrize('args, message', [
    (('maze', ['mix'], [0]), None),
    (('pong', ['mix'], [0]), 'domain must be one of'),
    (('maze', ['ppo'], [0]), 'methods must be among'),
    (('maze', ['mix'], []), 'seeds must be'),
    (('maze', ['mix'], [-1]), 'seeds must be'),
])
def test_plan_refuses_bad_arguments(tmp_path, args, message):
    if message is None:
        assert plan(*args, tmp_path)
        return
    with pytest.raises(ExperimentError, match=message):
        plan(*args, tmp_path)


def test_overrides_are_checked():
    assert parse_overrides(['max_updates=3', 'lr=0.1']) == (('max_updates', '3'), ('lr', '0.1'))
    assert parse_overrides(['lr=1']) == (('lr', '1.0'),)      # what both engines then accept
    # 3e-4 is a float to ROS's `-p`, a string to YAML 1.1: the runner takes it as ROS does.
    assert parse_overrides(['iql_lr=3e-4', 'lr=1E-3']) == (('iql_lr', '0.0003'), ('lr', '0.001'))
    assert parse_assignments(['iql_lr:=3e-4', 'env:=1e3x']) == {'iql_lr': 3e-4, 'env': '1e3x'}
    for bad, message in (('max_updates', 'expects NAME=VALUE'), ('=3', 'expects NAME=VALUE'),
                         ('nonsense=1', 'no such parameter'),
                         ('max_update=5', 'no such parameter; did you mean max_updates?'),
                         ('max_updates=abc', "max_updates must be of type int, got 'abc'"),
                         ('alpha=2', 'alpha must be in'), ('seed=3', 'the runner sets'),
                         ('run_dir=/tmp', 'the runner sets')):
        with pytest.raises(ExperimentError, match='--set') as caught:
            parse_overrides([bad])
        assert message in str(caught.value), bad
    with pytest.raises(ExperimentError, match='outside 0..232'):
        Runner([], jobs=2, domain_base=232)


def run_experiments(out, base, *extra):
    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    return subprocess.run(
        [sys.executable, '-m', 'mixcvar_ros.experiments', 'maze', '--methods', 'mix',
         'cvar_pg', '--seeds', '2', '--jobs', '2', '--set', 'max_updates=3',
         '--set', 'batch_size=10', '--out', str(out), '--domain-base', str(base), *extra],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=600)


def test_smoke_two_seeds_then_resume(tmp_path):
    base = int(os.environ['ROS_DOMAIN_ID']) % 100 + 110    # 110..210: never the suite's own
    out = tmp_path / 'maze'
    # Another campaign on this host holds the base id: the runs lease the next free ones.
    other = domains.try_acquire(base, base, 'another campaign')
    try:
        first = run_experiments(out, base)
    finally:
        if other is not None:
            other.release()
    assert first.returncode == 0, first.stdout + first.stderr
    names = ['mix-seed0', 'cvar_pg-seed0', 'mix-seed1', 'cvar_pg-seed1']
    domain_ids = set()
    for name in names:
        record = json.loads((out / name / 'run.json').read_text())
        assert record['status'] == 'done' and record['returncode'] == 0, name
        assert record['updates'] == 3
        assert record['overrides'] == {'max_updates': '3', 'batch_size': '10'}
        domain_ids.add(record['ros_domain_id'])
        rows = read_metrics(out / name / 'metrics.csv')
        assert [r['episodes'] for r in rows] == [10, 20, 30]
        assert (out / name / 'checkpoints' / 'policy.safetensors').is_file()
        assert (out / name / 'bag' / 'metadata.yaml').is_file()
    # One id per worker slot, above the held one (and never the shell's), freed at the end.
    assert len(domain_ids) == 2 and min(domain_ids) > base
    assert domains.held_ids(min(domain_ids), max(domain_ids)) == []
    # One TensorBoard run per run: `tensorboard --logdir <out>` compares seeds and methods.
    from tensorboard.backend.event_processing.event_multiplexer import EventMultiplexer
    board = EventMultiplexer().AddRunsFromDirectory(str(out))
    board.Reload()
    assert set(board.Runs()) == {f'{name}/tb' for name in names}
    for name in names:
        points = board.Scalars(f'{name}/tb', 'metrics/cvar_return')
        cvar = [r['cvar_return'] for r in read_metrics(out / name / 'metrics.csv')]
        assert [p.step for p in points] == [1, 2, 3]
        assert [p.value for p in points] == pytest.approx(cvar, rel=1e-6)
    summary = json.loads((out / 'aggregate' / 'summary.json').read_text())
    seeds = {m['method']: m['seeds'] for m in summary['methods']}
    assert seeds == {'mix': [0, 1], 'cvar_pg': [0, 1]}
    for name in ('learning_curves.png', 'grad_norm.png', 'w_map.png',
                 'quantile_function.png'):
        assert (out / 'aggregate' / name).stat().st_size > 10_000, name

    # Again: finished runs are skipped untouched, also one whose run.json an older runner
    # wrote with a field this one lacks. An unfinished run with a checkpoint resumes from it
    # (here update 0: the same updates again, the same rows); one without starts again from
    # scratch, its attempt kept.
    kept = (out / 'mix-seed0' / 'metrics.csv').stat().st_mtime_ns
    record = json.loads((out / 'mix-seed0' / 'run.json').read_text())
    (out / 'mix-seed0' / 'run.json').write_text(json.dumps({**record, 'extra': {}}))
    for name in ('cvar_pg-seed1', 'mix-seed1'):
        record = json.loads((out / name / 'run.json').read_text())
        record['status'] = 'failed'
        (out / name / 'run.json').write_text(json.dumps(record))
    failed_metrics = (out / 'cvar_pg-seed1' / 'metrics.csv').read_text()
    shutil.rmtree(out / 'mix-seed1' / 'checkpoints')
    lost_metrics = (out / 'mix-seed1' / 'metrics.csv').read_text()
    second = run_experiments(out, base)
    assert second.returncode == 0, second.stdout + second.stderr
    assert '2 of 4 runs already done: skipped' in second.stdout
    assert 'start mix-seed0' not in second.stdout
    assert (out / 'mix-seed0' / 'metrics.csv').stat().st_mtime_ns == kept
    assert 'cvar_pg-seed1: resuming from its newest checkpoint' in second.stdout
    resumed = json.loads((out / 'cvar_pg-seed1' / 'run.json').read_text())
    assert resumed['status'] == 'done' and resumed['resumed'] == 1
    assert 'resume:=true' in resumed['command']
    assert not (out / 'cvar_pg-seed1.attempt1').exists()
    assert without_wall_time((out / 'cvar_pg-seed1' / 'metrics.csv').read_text()) == \
        without_wall_time(failed_metrics)
    assert json.loads((out / 'mix-seed1' / 'run.json').read_text())['status'] == 'done'
    assert (out / 'mix-seed1.attempt1' / 'metrics.csv').read_text() == lost_metrics
    assert 'mix-seed1: previous attempt kept in' in second.stdout


def test_records_of_other_versions_and_kept_attempts(tmp_path):
    spec = plan('maze', ['mix'], [0], tmp_path, (('max_updates', '5'),))[0]
    assert read_record(spec.run_dir) is None and keep_previous_attempt(spec.run_dir) is None
    spec.run_dir.mkdir()
    record = RunRecord(spec.name, ['python'], {'max_updates': '5'}, 7, engine='graph',
                       status='done')
    write_record(spec.run_dir, record)
    assert is_done(spec)
    data = json.loads((spec.run_dir / 'run.json').read_text())
    (spec.run_dir / 'run.json').write_text(json.dumps({**data, 'from_the_future': 1}))
    assert read_record(spec.run_dir) == record and is_done(spec)
    (spec.run_dir / 'run.json').write_text('{"name": ')          # torn write: not done
    assert read_record(spec.run_dir) is None and not is_done(spec)
    assert keep_previous_attempt(spec.run_dir) == tmp_path / 'mix-seed0.attempt1'
    spec.run_dir.mkdir()
    assert keep_previous_attempt(spec.run_dir) == tmp_path / 'mix-seed0.attempt2'
    assert not spec.run_dir.exists()
    assert (tmp_path / 'mix-seed0.attempt1' / 'run.json').read_text() == '{"name": '


def test_wall_time_counts_every_attempt_also_one_lost_with_its_machine(tmp_path):
    spec = plan('maze', ['mix'], [0], tmp_path)[0]
    spec.run_dir.mkdir(parents=True)
    # A lost machine: run.json still says running, with no time; the learner's clock (restored
    # from its checkpoint on resume) reached 1,500 s at its last metrics row.
    write_record(spec.run_dir, RunRecord(spec.name, [], {}, 7, status='running'))
    node_state_path(spec.run_dir, 900, 'learner').parent.mkdir(parents=True)
    node_state_path(spec.run_dir, 900, 'learner').write_bytes(b'')
    (spec.run_dir / 'metrics.csv').write_text('update,wall_time_s\n899,1499.0\n900,1500.0\n')
    _, record, resume, earlier_s = begin_attempt(spec, 7, 'python', print)
    assert resume and earlier_s == 0.0 and record.resumed == 1
    with (spec.run_dir / 'metrics.csv').open('a') as fh:
        fh.write('901,1501.5\n')
    end_attempt(spec.run_dir, record, 0, earlier_s + 120.0, 901)
    assert read_record(spec.run_dir).wall_time_s == 1501.5      # not the 120 s of this attempt
    # A stopped attempt wrote its time: the next one starts from it and records it at once.
    _, record, _, earlier_s = begin_attempt(spec, 7, 'python', print)
    assert earlier_s == 1501.5 and read_record(spec.run_dir).wall_time_s == 1501.5
    end_attempt(spec.run_dir, record, 0, earlier_s + 60.0, 901)
    assert read_record(spec.run_dir).wall_time_s == 1561.5
    # No metrics to read (or a broken file): the runner's own count stands.
    (spec.run_dir / 'metrics.csv').write_text('update,wall_time_s\n1,not-a-number\n')
    end_attempt(spec.run_dir, record, 1, 30.0, 901)
    assert read_record(spec.run_dir).wall_time_s == 30.0


def test_bad_command_line_exits_2(tmp_path):
    result = subprocess.run([sys.executable, '-m', 'mixcvar_ros.experiments', 'maze',
                             '--set', 'nonsense=1', '--out', str(tmp_path)],
                            cwd=REPO, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert 'error: --set nonsense: no such parameter' in result.stderr
    assert not tmp_path.exists() or not any(tmp_path.iterdir())      # before any run


def test_local_engine_command_and_run(tmp_path):
    spec = plan('maze', ['mix'], [3], tmp_path, (('max_updates', '3'), ('batch_size', '10')),
                engine='local')[0]
    command = spec.command(sys.executable)
    assert command[1:3] == ['-m', 'mixcvar_ros.experiments.local']
    assert 'seed:=3' in command and 'batch_size:=10' in command
    result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    rows = read_metrics(spec.run_dir / 'metrics.csv')
    assert [r['episodes'] for r in rows] == [10, 20, 30]
    assert (spec.run_dir / 'checkpoints' / 'pi_adj_w.safetensors').is_file()
    assert not (spec.run_dir / 'bag').exists()          # the local engine records no MCAP
    with pytest.raises(ExperimentError, match='engine must be one of'):
        plan('maze', ['mix'], [0], tmp_path, engine='rocket')


def test_a_run_waits_for_a_free_domain_id_and_holds_it_while_it_lives(tmp_path, monkeypatch):
    monkeypatch.setenv(domains.POOL_ENV, str(tmp_path / 'pool'))
    spec = plan('maze', ['mix'], [0], tmp_path / 'runs', (('max_updates', '2'),
                ('batch_size', '10')), engine='local')[0]
    other = domains.try_acquire(232, 232, 'another campaign')       # the only id it may take
    lines, seen_held = [], []

    def watch(line):
        lines.append(line)
        if line.startswith('start '):
            seen_held.append(domains.held_ids(232, 232))

    threading.Timer(2.0, other.release).start()
    counts = Runner([spec], jobs=1, domain_base=232, print_fn=watch, live=False,
                    cwd=REPO).run()
    assert counts['done'] == 1
    assert any('every ROS domain id in 232..232 is taken on this host' in line
               for line in lines), lines
    assert seen_held == [[232]]                     # taken by the run once the other let go
    assert read_record(spec.run_dir).ros_domain_id == 232
    assert domains.held_ids(232, 232) == []         # freed when the learner ended


@pytest.mark.parametrize('argument, message', [
    ('lr=0.1', 'expected NAME:=VALUE'),
    ('lr:=-1.0', 'lr must be in'),
    ('nonsense:=1', 'unknown parameters'),
])
def test_local_engine_refuses_bad_arguments(argument, message):
    result = subprocess.run([sys.executable, '-m', 'mixcvar_ros.experiments.local',
                             'experiment:=maze', argument], cwd=REPO, capture_output=True,
                            text=True, timeout=60)
    assert result.returncode == 2
    assert message in result.stderr


def test_composed_methods_are_their_algorithm_with_sor_and_the_sampler(tmp_path):
    specs = plan('driving', ['cesor', 'mix_sor', 'mix_cesor'], [0], tmp_path,
                 (('risk_schedule', 'none'),))
    cesor, mix_sor, mix_cesor = specs
    assert cesor.name == 'cesor-seed0' and cesor.run_dir == tmp_path / 'cesor-seed0'
    command = cesor.command('python')
    assert 'algorithm:=cvar_pg' in command and 'episode_sampler:=cross_entropy' in command
    assert command.index('risk_schedule:=none') > command.index('risk_schedule:=soft')
    cfg = mix_cesor.config()
    assert (cfg.algorithm, cfg.episode_sampler) == ('mix', 'cross_entropy')
    assert cfg.risk_schedule == 'none'                   # the override wins
    assert mix_sor.config().episode_sampler == 'original'
    assert (cfg.activation, cfg.hidden_sizes, cfg.batch_size, cfg.alpha) == (
        'tanh', [32, 32], 80, 0.05)


def test_mix_dqn_is_mix_with_the_appendixs_pretrained_pi_neutral(tmp_path):
    spec, = plan('lunar_lander', ['mix_dqn'], [0], tmp_path, ())
    command = spec.command('python')
    assert 'neutral_source:=dqn' in command and 'neutral_pretrain_episodes:=3000' in command
    cfg = spec.config()
    assert (cfg.algorithm, cfg.neutral_source, cfg.neutral_pretrain_episodes,
            cfg.neutral_temperature) == ('mix', 'dqn', 3000, 1.0)
    assert cfg.learns_neutral and cfg.dqn_config().temperature == 1.0


FAKE_LEARNER = '''#!/bin/sh
# Stands in for `python -m mixcvar_ros learner ...`: a metrics row every 0.25 s.
for arg in "$@"; do case "$arg" in run_dir:=*) dir="${arg#run_dir:=}";; esac; done
echo update,episodes > "$dir/metrics.csv"
for i in 1 2 3 4 5 6 7 8; do sleep 0.25; echo "$i,$i" >> "$dir/metrics.csv"; done
'''


@pytest.mark.parametrize('live', [True, False])
def test_progress_is_shown_while_the_runs_go(tmp_path, live, capsys):
    """A terminal gets a bar redrawn as rows come; a log gets lines (every 10 s by default)."""
    python = tmp_path / 'fake-python'
    python.write_text(FAKE_LEARNER)
    python.chmod(0o755)
    specs = plan('maze', ['mix', 'reinforce'], [0], tmp_path / 'out',
                 (('max_updates', '8'),), tensorboard=False)
    runner = Runner(specs, 2, 150, python=str(python), live=live,
                    progress_every=None if live else 0.3)
    assert Runner(specs, 2, 150, live=False).progress_every == 10.0
    assert runner.run()['done'] == 2
    out, err = capsys.readouterr()
    assert 'done mix-seed0: 8 updates' in out and 'done reinforce-seed0: 8 updates' in out
    middle = ('mix-seed0 3/8', 'mix-seed0 4/8', 'mix-seed0 5/8')
    if live:              # tqdm on stderr, redrawn in place, the running runs beside it
        frames = err.split('\r')
        assert sum('row' in f for f in frames) >= 3 and any(m in err for m in middle)
        assert '16/16' in err
    else:
        lines = [line for line in out.splitlines() if line.startswith('[0/2 done, 2 running')]
        assert any(m in line for line in lines for m in middle) and '\r' not in out


RESUMING_LEARNER = '''#!/bin/sh
# A learner that resumes at its checkpoint's row: 2 s to start, then a row every 0.25 s.
for arg in "$@"; do case "$arg" in run_dir:=*) dir="${arg#run_dir:=}";; esac; done
sleep 2
for i in 13 14 15 16 17 18 19 20; do sleep 0.25; echo "$i,$i" >> "$dir/metrics.csv"; done
'''


def test_a_resumed_run_s_earlier_rows_give_no_eta(tmp_path):
    """The ETA is the rate of this campaign's rows: a resumed run's 12 earlier ones are not."""
    python = tmp_path / 'fake-python'
    python.write_text(RESUMING_LEARNER)
    python.chmod(0o755)
    spec, = plan('maze', ['mix'], [0], tmp_path / 'out', (('max_updates', '20'),),
                 tensorboard=False)
    spec.run_dir.mkdir(parents=True)
    write_record(spec.run_dir, RunRecord(spec.name, [], dict(spec.overrides), 0,
                                         status='failed', updates=12))
    (spec.run_dir / 'metrics.csv').write_text(
        'update,episodes\n' + ''.join(f'{i},{i}\n' for i in range(1, 13)))
    checkpoint = node_state_path(spec.run_dir, 12, 'learner')
    checkpoint.parent.mkdir(parents=True)
    checkpoint.write_bytes(b'')
    lines = []
    runner = Runner([spec], 1, 150, python=str(python), live=False, progress_every=0.3,
                    print_fn=lines.append)
    assert runner.run()['done'] == 1
    progress = [line for line in lines if line.startswith('[0/1 done, 1 running')]
    before = [line for line in progress if 'mix-seed0 12/20' in line]
    after = [line for line in progress if 'mix-seed0 1' in line and '12/20' not in line]
    assert before and not any('ETA' in line for line in before), progress
    assert after and all('ETA' in line for line in after), progress
