"""The learner node: parameters (ranges, types, read-only, live), runs, and a clean SIGTERM."""

import csv
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rclpy.parameter import Parameter

REPO = Path(__file__).resolve().parents[3]


@pytest.fixture
def maze(graph, tmp_path):
    """Return the maze graph (learner hosting every node) with a small budget."""
    return graph('-p', 'max_updates:=3', '-p', f'run_dir:={tmp_path / "run"}')


def rows(run_dir):
    """Return metrics.csv as dicts."""
    with (Path(run_dir) / 'metrics.csv').open() as fh:
        return list(csv.DictReader(fh))


def test_yaml_gives_defaults_and_overrides_win(maze):
    learner = maze.learner
    assert learner.config.experiment == 'maze'
    assert learner.get_parameter('batch_size').value == 50      # config/maze.yaml
    assert learner.get_parameter('optimizer').value == 'sgd'
    assert learner.get_parameter('max_updates').value == 3      # -p override
    assert maze.node('sim_bridge').config.batch_size == 50      # shared '/**' values


def test_params_file_selects_the_domain_for_every_node(graph, tmp_path):
    # ROS gives the file's node-specific `learner:` values precedence over a wildcard -p, so
    # the budget is cut live instead (max_updates is a live parameter).
    g = graph('--params-file', str(REPO / 'config' / 'inverted_pendulum.yaml'),
              '-p', 'batch_size:=4', '-p', f'run_dir:={tmp_path}')
    assert g.learner.config.experiment == 'inverted_pendulum'
    assert g.learner.get_parameter('alpha').value == pytest.approx(0.2)   # the '/**' section
    assert g.learner.get_parameter('max_updates').value == 600            # the learner: section
    assert g.node('sim_bridge').env.env_id == 'mixcvar/RiskyInvertedPendulum-v0'
    assert g.node('iql').config.iql_expectile == pytest.approx(0.9)       # the iql: section
    assert g.learner.set_parameters([Parameter('max_updates', value=1)])[0].successful
    g.spin_until(lambda: g.learner.run.updates >= 1)
    assert len(rows(g.run())) == 1


def test_out_of_range_wrong_type_and_read_only_sets_are_refused(maze):
    learner = maze.learner
    bad_range = learner.set_parameters([Parameter('alpha', value=1.5)])[0]
    assert not bad_range.successful and 'alpha' in bad_range.reason
    wrong_type = learner.set_parameters([Parameter('batch_size', value='many')])[0]
    assert not wrong_type.successful
    read_only = learner.set_parameters([Parameter('seed', value=3)])[0]
    assert not read_only.successful and 'read-only' in read_only.reason
    choice = learner.set_parameters([Parameter('algorithm', value='ppo')])[0]
    assert not choice.successful
    assert learner.get_parameter('alpha').value == pytest.approx(0.1)


def test_live_learning_rate_change_applies_at_the_next_update(maze):
    learner = maze.learner
    maze.spin_until(lambda: learner.run.updates >= 1)
    done = learner.run.updates      # an executor turn can hold more than one update
    assert done < 3
    assert learner.set_parameters([Parameter('lr', value=0.05)])[0].successful
    assert learner.run.learner.optimizer.param_groups[0]['lr'] == pytest.approx(0.01)
    run_dir = maze.run()
    table = rows(run_dir)
    assert [float(r['lr']) for r in table] == [0.01] * done + [0.05] * (3 - done)
    assert [int(r['episodes']) for r in table] == [50, 100, 150]


def run_learner(args, **kwargs):
    """Start `python -m mixcvar_ros learner` with args."""
    return subprocess.Popen([sys.executable, '-m', 'mixcvar_ros', 'learner', '--ros-args', *args],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ), **kwargs)


def test_a_short_run_writes_the_run_directory(tmp_path):
    proc = run_learner(['-p', 'max_updates:=4', '-p', f'run_dir:={tmp_path}'])
    out, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err
    assert f'run directory: {tmp_path}' in out
    table = rows(tmp_path)
    assert len(table) == 4
    for column in ('update', 'episodes', 'env_steps', 'mean_return', 'cvar_return',
                   'risk_averse_rate', 'grad_norm', 'mean_w', 'wall_time_s'):
        assert table[-1][column] != ''
    assert float(table[-1]['cvar_return']) <= float(table[-1]['mean_return'])
    for name in ('policy', 'pi_adj_w'):
        assert (tmp_path / 'checkpoints' / f'{name}.safetensors').stat().st_size > 0
    assert (tmp_path / 'plots' / 'learning_curves.png').stat().st_size > 0
    assert 'update 4/4' in err   # the progress lines go to the ROS log (stderr)
    # Every row also went out on the metrics topic and into the store, the last one included.
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message

    from mixcvar_ros.store.reader import BagReader
    from msg_schemas.codec import decode_metrics
    with BagReader(tmp_path / 'bag') as bag:
        stored = [decode_metrics(deserialize_message(m.data, DiagnosticArray)).values
                  for m in bag if m.topic == '/metrics']
    assert [v['update'] for v in stored] == [1, 2, 3, 4]
    assert stored[-1]['cvar_return'] == float(table[-1]['cvar_return'])
    # The rollout says what recording cost (bench/throughput.py reads this line).
    spent, elapsed = (float(v) for v in re.search(
        r'recording took ([0-9.]+) s of the ([0-9.]+) s since the first message', err).groups())
    assert 0 < spent < elapsed


def test_invalid_parameter_exits_2_with_a_reason(tmp_path):
    proc = run_learner(['-p', 'alpha:=0.0', '-p', f'run_dir:={tmp_path}'])
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2
    assert 'alpha' in err


@pytest.mark.skipif(__import__('torch').cuda.is_available(), reason='this machine has CUDA')
def test_device_cuda_without_cuda_exits_2_naming_the_parameter_and_why(tmp_path):
    proc = run_learner(['-p', 'device:=cuda', '-p', f'run_dir:={tmp_path / "run"}'])
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2
    assert ("learner: cannot start: device is 'cuda' but torch.cuda.is_available() is False"
            in err)
    assert not (tmp_path / 'run').exists()      # refused before anything was written


def test_help_lists_the_device_parameter_cpu_by_default():
    done = subprocess.run([sys.executable, '-m', 'mixcvar_ros', 'learner', '--help'], cwd=REPO,
                          capture_output=True, text=True, env=dict(os.environ), timeout=120)
    assert done.returncode == 0, done.stderr
    entry = ' '.join(re.search(r"\n  device = 'cpu'\n((?:      .*\n)+)", done.stdout)
                     .group(1).split())      # the entry's description, lines joined
    assert entry.startswith('torch device of the networks that train')
    assert entry.endswith("(one of: 'cpu', 'cuda')")


def test_sigterm_stops_cleanly_with_checkpoint_and_plots(tmp_path):
    proc = run_learner(['-p', 'max_updates:=100000', '-p', f'run_dir:={tmp_path}'])
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if (tmp_path / 'metrics.csv').exists() and len(rows(tmp_path)) >= 2:
            break
        time.sleep(0.2)
    asked = time.time()
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    # Stopped (no more updates; the resume state is the last checkpoint's) within 2 s: the
    # log line's wall-clock stamp. The final weights, then the plots, come after it.
    stamp = float(re.search(r'\[(\d+\.\d+)\] \[learner\]: stopped by signal after', err).group(1))
    assert stamp - asked < 2.0, err
    assert (tmp_path / 'checkpoints' / 'policy.safetensors').exists()
    assert (tmp_path / 'plots' / 'learning_curves.png').exists()
    assert 2 <= len(rows(tmp_path)) < 100000


def test_a_second_signal_exits_at_once_and_the_run_still_resumes(tmp_path):
    # Each in its own namespace: the first leaves no DDS goodbye (it exits at once).
    proc = run_learner(['-p', 'max_updates:=100000', '-p', 'checkpoint_every:=2',
                        '-p', 'batch_size:=20', '-p', 'num_envs:=8', '-r', '__ns:=/twice',
                        '-p', f'run_dir:={tmp_path}'])
    deadline = time.monotonic() + 120
    while not (tmp_path / 'metrics.csv').exists() or len(rows(tmp_path)) < 3:
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    time.sleep(0.05)
    asked = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGTERM, err              # ended by the OS, at once
    assert 'SIGTERM: stopping (a second signal exits at once)' in err
    assert time.monotonic() - asked < 1.0
    again = run_learner(['-p', 'max_updates:=100000', '-p', 'checkpoint_every:=2',
                         '-p', 'batch_size:=20', '-p', 'num_envs:=8', '-r', '__ns:=/again',
                         '-p', f'run_dir:={tmp_path}', '-p', 'resume:=true'])
    done = len(rows(tmp_path))
    while len(rows(tmp_path)) <= done:
        assert time.monotonic() < deadline + 120 and again.poll() is None
        time.sleep(0.05)
    again.send_signal(signal.SIGTERM)
    _, err = again.communicate(timeout=60)
    assert again.returncode == 0 and 'resumed from the checkpoint at update' in err, err


ALL_BUT_SHUTDOWN = {'state', 'action', 'reward', 'episodes', 'collect', 'weights/policy',
                    'iql_request', 'metrics', 'weights/pi_neutral'}


@pytest.mark.parametrize('hosted, local, shared', [
    (['sim_bridge', 'policy', 'rollout', 'iql'], ALL_BUT_SHUTDOWN, set()),
    (['sim_bridge', 'policy', 'rollout'],
     {'state', 'action', 'reward', 'episodes', 'collect', 'weights/policy', 'metrics',
      'iql_request'},                                   # the rollout flushes on it
     {'collect', 'iql_request'}),                       # iql elsewhere reads both
    (['sim_bridge', 'policy'], {'state', 'action', 'collect', 'weights/policy'},
     {'state', 'action', 'collect'}),
    (['policy', 'rollout', 'iql'],
     {'action', 'episodes', 'collect', 'weights/policy', 'iql_request', 'metrics',
      'weights/pi_neutral'}, {'action', 'collect'}),
    (['rollout', 'iql'], {'episodes', 'collect', 'iql_request', 'metrics', 'weights/pi_neutral'},
     {'collect', 'weights/pi_neutral'}),
    (['sim_bridge'], {'collect'}, {'collect'}),
    ([], set(), set()),
    # A hosted live view reads in-process; one elsewhere never makes a topic shared.
    (['sim_bridge', 'policy', 'rollout', 'iql', 'live_view'], ALL_BUT_SHUTDOWN, set()),
    (['sim_bridge', 'policy', 'live_view'],
     {'state', 'action', 'reward', 'collect', 'weights/policy', 'metrics'},
     {'state', 'action', 'reward', 'collect', 'metrics'}),
    (['live_view'], {'weights/policy', 'metrics'}, {'weights/policy', 'metrics'}),
])
def test_local_topics_follow_who_is_hosted(hosted, local, shared):
    """In-process delivery needs the publisher here; readers elsewhere make a topic shared."""
    from mixcvar_ros.nodes.learner import local_topics
    topics, shared_topics = local_topics(hosted)
    assert (set(topics), set(shared_topics)) == (local, shared)


def test_the_graph_learner_writes_evaluation_episodes(graph, tmp_path):
    g = graph('-p', 'max_updates:=4', '-p', 'eval_every:=2', '-p', 'eval_episodes:=5',
              '-p', f'run_dir:={tmp_path}')
    g.run()
    with (tmp_path / 'eval.csv').open() as fh:
        table = list(csv.DictReader(fh))
    assert [(r['update'], r['policy']) for r in table] == [
        (u, p) for u in ('2', '4')
        for p in ('mixture', 'mixture_greedy', 'neutral', 'adjustable')]
    assert all(0.0 <= float(r['risk_averse_rate']) <= 1.0 and r['eval_episodes'] == '5'
               for r in table)
    assert len(rows(tmp_path)) == 4
