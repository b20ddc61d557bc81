"""The whole node graph: versions, exactly-on-policy batches, the store, determinism."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mcap.reader import make_reader
from msg_schemas.codec import decode_reward, decode_state
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64MultiArray

REPO = Path(__file__).resolve().parents[3]


def metrics(run_dir):
    """Return metrics.csv rows."""
    with (Path(run_dir) / 'metrics.csv').open() as fh:
        return list(csv.DictReader(fh))


def bag_steps(bag_dir):
    """Return (states, rewards) decoded from the store, in order."""
    states, rewards = [], []
    for path in sorted(Path(bag_dir).glob('*.mcap')):
        with path.open('rb') as fh:
            for _, channel, message in make_reader(fh).iter_messages(log_time_order=True):
                msg = deserialize_message(message.data, Float64MultiArray)
                if channel.topic.endswith('/state'):
                    states.append(decode_state(msg))
                elif channel.topic.endswith('/reward'):
                    rewards.append(decode_reward(msg))
    return states, rewards


@pytest.mark.parametrize('algorithm', ['mix', 'cvar_pg', 'reinforce'])
def test_maze_graph_in_one_process(graph, tmp_path, algorithm):
    g = graph('-p', 'max_updates:=3', '-p', 'batch_size:=20', '-p', 'num_envs:=8',
              '-p', f'algorithm:={algorithm}', '-p', f'run_dir:={tmp_path}')
    run_dir = g.run()
    rows = metrics(run_dir)
    assert [int(r['update']) for r in rows] == [1, 2, 3]
    assert [int(r['episodes']) for r in rows] == [20, 40, 60]
    assert all(float(r['wasted_fraction']) == 0.0 for r in rows)
    # The policy node acted with exactly the versions the batches were collected with.
    assert g.node('policy').versions_acted == {0, 1, 2}
    rollout = g.node('rollout')
    assert rollout.episodes_published == 60
    g.node('rollout').writer.close()
    states, rewards = bag_steps(run_dir / 'bag')
    ended = sum(int(np.count_nonzero(r.terminated | r.truncated)) for r in rewards)
    assert ended == 60                                # the store holds exactly these episodes
    assert sum(int(r.stepped.sum()) for r in rewards) == int(rows[-1]['env_steps'])
    # Every state's active episodes required one version, the batch's.
    for s in states:
        versions = set(s.version[s.active].tolist())
        assert len(versions) <= 1


def test_pendulum_graph_trains_iql_between_updates(graph, tmp_path):
    g = graph('-p', 'experiment:=inverted_pendulum', '-p', 'max_updates:=5',
              '-p', 'batch_size:=6', '-p', 'iql_every:=2', '-p', 'iql_transitions:=512',
              '-p', 'iql_batch_size:=32',
              '-p', 'hidden_sizes:=[32, 32]', '-p', f'run_dir:={tmp_path}')
    run_dir = g.run()
    rows = metrics(run_dir)
    # IQL runs after updates 2 and 4, before the next batch is collected; each row is
    # written before its update's IQL step.
    assert [int(r['iql_updates']) for r in rows] == [0, 0, 1, 1, 2]
    assert g.node('iql').version == 2
    assert g.node('policy').neutral_version == 2
    assert (run_dir / 'checkpoints' / 'pi_neutral.safetensors').exists()


def without_wall_time(rows):
    """Drop the columns that depend on wall-clock time."""
    return [{k: v for k, v in r.items() if k != 'wall_time_s'} for r in rows]


@pytest.mark.parametrize('domain', [
    ['-p', 'batch_size:=10', '-p', 'num_envs:=4'],
    ['-p', 'experiment:=inverted_pendulum', '-p', 'batch_size:=6', '-p', 'iql_every:=1',
     '-p', 'iql_batch_size:=32', '-p', 'iql_transitions:=256', '-p', 'hidden_sizes:=[32, 32]'],
], ids=['maze', 'pendulum_with_iql'])
def test_same_seed_same_metrics(graph, tmp_path, domain):
    runs = []
    for name in ('a', 'b'):
        g = graph(*domain, '-p', 'max_updates:=3', '-p', 'seed:=5',
                  '-p', f'run_dir:={tmp_path / name}')
        runs.append(without_wall_time(metrics(g.run())))
        g.close()   # a graph left alive in the namespace would talk to the next one
    assert runs[0] == runs[1]
    assert len(runs[0]) == 3


def test_two_processes_find_each_other(graph, tmp_path):
    env = dict(os.environ)
    bridge = subprocess.Popen(
        [sys.executable, '-m', 'mixcvar_ros', 'sim_bridge', '--ros-args', '-p', 'batch_size:=8',
         '-p', 'num_envs:=4', '-r', '__ns:=/two'], cwd=REPO, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        g = graph('-p', 'max_updates:=2', '-p', 'batch_size:=8', '-p', 'num_envs:=4',
                  '-p', 'nodes:=[policy, rollout, iql]', '-p', f'run_dir:={tmp_path}',
                  '-r', '__ns:=/two')
        run_dir = g.run(timeout=180)
        assert [int(r['episodes']) for r in metrics(run_dir)] == [8, 16]
    finally:
        bridge.terminate()
        out, err = bridge.communicate(timeout=30)
    assert bridge.returncode == 0, err
