"""The whole node graph: versions, exactly-on-policy batches, the store, determinism."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mcap.reader import make_reader
from mixcvar_ros.nodes.bus import local_bus
from msg_schemas.codec import decode_reward, decode_state
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64MultiArray
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

REPO = Path(__file__).resolve().parents[3]


def metrics(run_dir):
    """Return metrics.csv rows."""
    with (Path(run_dir) / 'metrics.csv').open() as fh:
        return list(csv.DictReader(fh))


def bag_metrics(bag_dir):
    """Return the metrics rows recorded on the 'metrics' topic, in order."""
    from diagnostic_msgs.msg import DiagnosticArray
    from msg_schemas.codec import decode_metrics
    found = []
    for path in sorted(Path(bag_dir).glob('*.mcap')):
        with path.open('rb') as fh:
            for schema, channel, message in make_reader(fh).iter_messages(log_time_order=True):
                if channel.topic.endswith('/metrics'):
                    assert schema.name == 'diagnostic_msgs/msg/DiagnosticArray'
                    found.append(decode_metrics(deserialize_message(message.data,
                                                                    DiagnosticArray)))
    return found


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
    g.spin_until(lambda: rollout.metrics_update == 3, 10.0)   # the last row is on its way
    g.node('rollout').writer.close()
    states, rewards = bag_steps(run_dir / 'bag')
    ended = sum(int(np.count_nonzero(r.terminated | r.truncated)) for r in rewards)
    assert ended == 60                                # the store holds exactly these episodes
    assert sum(int(r.stepped.sum()) for r in rewards) == int(rows[-1]['env_steps'])
    # Every state's active episodes required one version, the batch's.
    for s in states:
        versions = set(s.version[s.active].tolist())
        assert len(versions) <= 1
    # Each metrics row went out on the 'metrics' topic, named column by column, and was stored.
    published = bag_metrics(run_dir / 'bag')
    assert [m.source for m in published] == [f'maze/{algorithm}/seed0'] * 3
    for row, message in zip(rows, published):
        for column in ('update', 'episodes', 'env_steps', 'cvar_return', 'mean_return'):
            assert message.values[column] == float(row[column])


def test_pendulum_graph_trains_iql_between_updates(graph, tmp_path):
    g = graph('-p', 'experiment:=inverted_pendulum', '-p', 'max_updates:=5',
              '-p', 'batch_size:=6', '-p', 'iql_every:=2', '-p', 'iql_transitions:=512',
              '-p', 'iql_batch_size:=32', '-p', 'tensorboard:=true',
              '-p', 'hidden_sizes:=[32, 32]', '-p', f'run_dir:={tmp_path}')
    run_dir = g.run()
    rows = metrics(run_dir)
    # IQL runs after updates 2 and 4, before the next batch is collected; each row is
    # written before its update's IQL step.
    assert [int(r['iql_updates']) for r in rows] == [0, 0, 1, 1, 2]
    assert g.node('iql').version == 2
    assert g.node('policy').neutral_version == 2
    assert (run_dir / 'checkpoints' / 'pi_neutral.safetensors').exists()
    # tensorboard:=true: the learner's metrics under tb/, the iql node's losses under tb/iql.
    g.node('iql').tensorboard.close()
    learner, iql = (EventAccumulator(str(run_dir / d)) for d in ('tb', 'tb/iql'))
    learner.Reload(), iql.Reload()
    assert [p.step for p in learner.Scalars('metrics/cvar_return')] == [1, 2, 3, 4, 5]
    assert [p.step for p in iql.Scalars('iql/q_loss')] == [1, 2]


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


def bag_order(bag_dir):
    """Return (topic, seq, active or stepped) of the step messages in the order recorded."""
    order = []
    for path in sorted(Path(bag_dir).glob('*.mcap')):
        with path.open('rb') as fh:
            for _, channel, message in make_reader(fh).iter_messages(log_time_order=False):
                msg = deserialize_message(message.data, Float64MultiArray)
                if channel.topic.endswith('/state'):
                    state = decode_state(msg)
                    order.append(('state', state.seq, state.active))
                elif channel.topic.endswith('/reward'):
                    reward = decode_reward(msg)
                    order.append(('reward', reward.seq, reward.stepped))
    return order


def test_two_lanes_pipeline_the_slots_and_keep_batches_exact(graph, tmp_path):
    args = ['-p', 'experiment:=inverted_pendulum', '-p', 'batch_size:=12', '-p', 'num_envs:=8',
            '-p', 'max_updates:=3', '-p', 'iql_every:=1', '-p', 'iql_batch_size:=32',
            '-p', 'iql_transitions:=256', '-p', 'hidden_sizes:=[32, 32]', '-p', 'lanes:=2']
    runs = []
    for name in ('a', 'b'):
        g = graph(*args, '-p', f'run_dir:={tmp_path / name}')
        runs.append(metrics(g.run()))
        assert g.node('policy').versions_acted == {0, 1, 2}
        g.close()
    rows = runs[0]
    assert [int(r['episodes']) for r in rows] == [12, 24, 36]
    assert without_wall_time(runs[0]) == without_wall_time(runs[1])     # still seeded
    order = bag_order(tmp_path / 'a' / 'bag')
    states = {seq: active for kind, seq, active in order if kind == 'state'}
    rewards = [(seq, stepped) for kind, seq, stepped in order if kind == 'reward']
    # Every state's group was stepped exactly (nothing else), once.
    assert sorted(seq for seq, _ in rewards) == sorted(states)
    assert all(np.array_equal(states[seq], stepped) for seq, stepped in rewards)
    assert sum(int(stepped.sum()) for _, stepped in rewards) == int(rows[-1]['env_steps'])
    # Two states were in flight at once (the next state went out before a reward), and
    # the groups in flight together never shared a slot.
    in_flight, overlapped = {}, 0
    for kind, seq, mask in order:
        if kind == 'state':
            assert not any(np.any(mask & other) for other in in_flight.values())
            in_flight[seq] = mask
            overlapped += len(in_flight) > 1
        else:
            del in_flight[seq]
    assert overlapped > len(states) // 2
    # The bag of a lanes run reads back into the same episodes the learner trained on.
    _, bag_rewards = bag_steps(tmp_path / 'a' / 'bag')
    assert sum(int(np.count_nonzero(r.terminated | r.truncated)) for r in bag_rewards) == 36


def test_a_sharded_bridge_trains_exactly_as_one_process(graph, tmp_path):
    """shards:=2 steps half the slots in a worker process; nothing else changes."""
    args = ['-p', 'experiment:=inverted_pendulum', '-p', 'batch_size:=6', '-p', 'num_envs:=4',
            '-p', 'max_updates:=3', '-p', 'iql_every:=1', '-p', 'iql_batch_size:=32',
            '-p', 'iql_transitions:=256', '-p', 'hidden_sizes:=[32, 32]',
            '-p', 'checkpoint_every:=1']           # the bridge saves its state each update
    runs, orders = {}, {}
    for shards in (1, 2):
        g = graph(*args, '-p', f'shards:={shards}', '-p', f'run_dir:={tmp_path / str(shards)}')
        assert len(getattr(g.node('sim_bridge').env._backend, 'workers', ())) == shards - 1
        runs[shards] = without_wall_time(metrics(g.run()))
        g.close()
        orders[shards] = bag_order(tmp_path / str(shards) / 'bag')
    assert runs[1] == runs[2] and len(runs[1]) == 3
    assert len(orders[1]) == len(orders[2])
    assert all(a[:2] == b[:2] and np.array_equal(a[2], b[2])
               for a, b in zip(orders[1], orders[2]))


def test_the_batched_slots_train_exactly_as_the_per_slot_gym_envs(graph, tmp_path):
    """backend:=loop (a gymnasium env per slot) and the batched default: the same run."""
    args = ['-p', 'experiment:=half_cheetah', '-p', 'batch_size:=3', '-p', 'num_envs:=3',
            '-p', 'max_updates:=2', '-p', 'iql_every:=1', '-p', 'iql_batch_size:=64',
            '-p', 'iql_transitions:=256', '-p', 'hidden_sizes:=[32, 32]']
    runs = {}
    for backend in ('loop', 'batched'):
        g = graph(*args, '-p', f'backend:={backend}', '-p', f'run_dir:={tmp_path / backend}')
        assert g.node('sim_bridge').env.batched == (backend == 'batched')
        runs[backend] = without_wall_time(metrics(g.run()))
        g.close()
    assert runs['loop'] == runs['batched'] and len(runs['loop']) == 2


@pytest.mark.parametrize('lanes', [1, 2])
def test_two_processes_find_each_other_and_train_as_one_does(graph, tmp_path, lanes):
    common = ['-p', 'max_updates:=2', '-p', 'batch_size:=8', '-p', 'num_envs:=4',
              '-p', f'lanes:={lanes}']
    env = dict(os.environ)
    bridge = subprocess.Popen(
        [sys.executable, '-m', 'mixcvar_ros', 'sim_bridge', '--ros-args', *common,
         '-r', '__ns:=/two'], cwd=REPO, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        g = graph(*common, '-p', 'nodes:=[policy, rollout, iql]',
                  '-p', f'run_dir:={tmp_path / "two"}', '-r', '__ns:=/two')
        two = metrics(g.run(timeout=180))
        assert [int(r['episodes']) for r in two] == [8, 16]
    finally:
        bridge.terminate()
        out, err = bridge.communicate(timeout=30)
    assert bridge.returncode == 0, err
    g.close()
    # The bridge in its own process steps the same episodes as when the learner hosts it.
    one = metrics(graph(*common, '-p', f'run_dir:={tmp_path / "one"}').run())
    assert without_wall_time(two) == without_wall_time(one)


def test_recorder_in_its_own_process_gets_every_step_of_the_in_process_loop(graph, tmp_path):
    """Learner hosting sim_bridge and policy (the split layout), rollout and iql outside."""
    common = ['-p', 'max_updates:=2', '-p', 'batch_size:=8', '-p', 'num_envs:=4']
    run_dir = tmp_path / 'split'
    env = dict(os.environ)
    outside = [subprocess.Popen(
        [sys.executable, '-m', 'mixcvar_ros', name, '--ros-args', *common,
         '-p', f'run_dir:={run_dir}', '-r', '__ns:=/split'], cwd=REPO, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for name in ('rollout', 'iql')]
    try:
        g = graph(*common, '-p', 'nodes:=[sim_bridge, policy]', '-p', f'run_dir:={run_dir}',
                  '-r', '__ns:=/split')
        bus = local_bus(g.context)
        # bridge -> policy, policy -> bridge and learner -> bridge, policy in-process; all but
        # the weights also on DDS for the rollout (and iql, which reads collect).
        assert bus.topics == {'state', 'action', 'collect', 'weights/policy'}
        assert bus.shared == {'state', 'action', 'collect'}
        split = metrics(g.run(timeout=180))
        for _ in range(20):                # what was queued when the learner finished
            g.executor.spin_once(timeout_sec=0.01)
        assert bus.delivered > 0 and not bus.pending
        assert sum(n.io.dropped.total for n in (g.learner, *g.hosted)) == 0
        g.close()
    finally:
        for proc in outside:
            proc.terminate()
        for proc in outside:
            _, err = proc.communicate(timeout=30)
            assert proc.returncode == 0, err
    assert [int(r['episodes']) for r in split] == [8, 16]
    one = metrics(graph(*common, '-p', f'run_dir:={tmp_path / "one"}').run())
    assert without_wall_time(split) == without_wall_time(one)
    # The recorder outside got every step: the bag holds every episode the learner trained on.
    states, rewards = bag_steps(run_dir / 'bag')
    assert len(states) == len(rewards)
    assert sum(int(np.count_nonzero(r.terminated | r.truncated)) for r in rewards) == 16
    assert sum(int(np.count_nonzero(r.stepped)) for r in rewards) == int(split[-1]['env_steps'])
