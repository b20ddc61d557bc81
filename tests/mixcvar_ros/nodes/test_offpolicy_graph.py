"""SAC, DRL-mkv and DRL-lim through the graph: exact step accounting, k, determinism, refusals."""

import csv
from pathlib import Path

import numpy as np
import pytest
import rclpy
from rclpy.serialization import deserialize_message
from std_msgs.msg import Float64MultiArray

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.store.reader import BagReader
from msg_schemas.codec import decode_action, decode_reward

SMALL = ('-p', 'max_env_steps:=300', '-p', 'learning_starts:=100', '-p', 'log_every_steps:=100',
         '-p', 'replay_batch_size:=32', '-p', 'hidden_sizes:=[32,32]')


def rows(run_dir):
    """Return metrics.csv as dicts."""
    with (Path(run_dir) / 'metrics.csv').open() as fh:
        return list(csv.DictReader(fh))


def stored_steps(bag_dir):
    """Return the bag's (action, reward) records by seq."""
    actions, rewards = {}, {}
    with BagReader(bag_dir) as bag:
        for message in bag:
            if message.topic == '/action':
                record = decode_action(deserialize_message(message.data, Float64MultiArray))
                actions[record.seq] = record
            elif message.topic == '/reward':
                record = decode_reward(deserialize_message(message.data, Float64MultiArray))
                rewards[record.seq] = record
    return actions, rewards


@pytest.mark.parametrize('experiment, algorithm', [
    ('inverted_pendulum', 'sac'), ('lunar_lander', 'drl_mkv'), ('lunar_lander', 'drl_lim'),
    ('inverted_pendulum', 'drl_lim')])
def test_every_env_step_is_learned_from_once(graph, tmp_path, experiment, algorithm):
    g = graph('-p', f'experiment:={experiment}', '-p', f'algorithm:={algorithm}', *SMALL,
              '-p', f'run_dir:={tmp_path}')
    run_dir = g.run(timeout=300)
    table = rows(run_dir)
    # A row every 100 env steps; updates start after learning_starts, one per env step.
    assert [int(r['env_steps']) for r in table] == [100, 200, 300]
    assert [int(r['update']) for r in table] == [0, 100, 200]
    assert [int(r['weights_lag']) for r in table] == [0, 0, 0]
    assert int(table[-1]['policy_version']) == 300
    assert g.node('sim_bridge').steps == 300 == g.learner.run.env_steps
    assert len(g.learner.run.buffer) == 300
    g.close()       # the rollout closes the store
    actions, rewards = stored_steps(Path(run_dir) / 'bag')
    assert sum(int(r.stepped.sum()) for r in rewards.values()) == 300
    # Uniform actions before learning_starts carry no version; later ones the env steps so far.
    seqs = sorted(rewards)
    versions = [int(actions[s].version[0]) for s in seqs]
    assert versions[:100] == [-1] * 100 and versions[100:] == list(range(100, 300))
    if algorithm == 'drl_lim':
        gamma = g.learner.config.gamma
        for before, after in zip(seqs, seqs[1:]):
            r = rewards[before]
            if not (r.terminated[0] or r.truncated[0]):   # k moves on within an episode
                expected = (actions[before].k[0] - r.reward[0]) / gamma
                assert actions[after].k[0] == pytest.approx(expected, rel=1e-9, abs=1e-9)
    else:
        assert all(a.k is None for a in actions.values())
    for name in ('policy', f'{algorithm}_critic' if algorithm != 'sac' else 'sac_actor'):
        assert (Path(run_dir) / 'checkpoints' / f'{name}.safetensors').stat().st_size > 0


def test_a_run_is_a_function_of_its_seed(graph, tmp_path):
    def metrics(run):
        g = graph('-p', 'experiment:=lunar_lander', '-p', 'algorithm:=drl_lim', *SMALL,
                  '-p', f'run_dir:={tmp_path / run}')
        run_dir = g.run(timeout=300)
        return [{k: v for k, v in r.items() if k != 'wall_time_s'} for r in rows(run_dir)]
    first, second = metrics('a'), metrics('b')
    assert first == second
    assert len({r['mean_return'] for r in first}) > 1


@pytest.mark.parametrize('experiment, algorithm', [('lunar_lander', 'sac'), ('maze', 'drl_mkv')])
def test_an_algorithm_the_domain_cannot_run_is_refused(tmp_path, experiment, algorithm):
    from mixcvar_ros.nodes.learner import LearnerNode
    context = rclpy.Context()
    rclpy.init(args=['learner', '--ros-args', '-p', f'experiment:={experiment}',
                     '-p', f'algorithm:={algorithm}', '-p', f'run_dir:={tmp_path}'],
               context=context)
    try:
        with pytest.raises(CoreInputError, match='it supports mix, cvar_pg, reinforce'):
            LearnerNode(context=context)
    finally:
        rclpy.shutdown(context=context)
    assert not (tmp_path / 'metrics.csv').exists()


def test_the_policy_node_deploys_an_off_policy_checkpoint(graph, tmp_path):
    from mixcvar_ros.nodes.policy import PolicyNode
    from msg_schemas.records import StateBatch
    g = graph('-p', 'experiment:=lunar_lander', '-p', 'algorithm:=drl_mkv', *SMALL,
              '-p', f'run_dir:={tmp_path}')
    run_dir = g.run(timeout=300)
    learned = g.learner.run.agent
    context = rclpy.Context()
    rclpy.init(args=['policy', '--ros-args', '-p', 'experiment:=lunar_lander',
                     '-p', 'algorithm:=drl_mkv', '-p', 'hidden_sizes:=[32,32]',
                     '-p', 'deterministic:=true',
                     '-p', f'checkpoint:={run_dir / "checkpoints" / "policy.safetensors"}'],
               context=context)
    policy = PolicyNode(context=context)
    try:
        assert policy.version == 300
        obs = np.random.default_rng(0).normal(size=(4, 8))
        sent = []
        policy.io.publish = lambda name, record: sent.append(record)
        policy.on_state(StateBatch(seq=1, active=np.ones(4, bool), episode=np.zeros(4, int),
                                   step=np.ones(4, int), version=np.full(4, 7),
                                   neutral_version=-1, obs=obs))
        import torch
        with torch.no_grad():
            greedy = learned.act(torch.as_tensor(obs, dtype=torch.float32), None, 10**9,
                                 True, None)
        assert sent[0].actions[:, 0].tolist() == greedy.numpy().astype(float).tolist()
    finally:
        policy.destroy_node()
        rclpy.shutdown(context=context)


def test_a_stopped_run_resumes_from_its_last_state(graph, tmp_path):
    args = ('-p', 'experiment:=inverted_pendulum', '-p', 'algorithm:=drl_lim', *SMALL,
            '-p', 'state_every_steps:=100', '-p', f'run_dir:={tmp_path}')
    first = graph(*args)
    first.spin_until(lambda: first.learner.run.env_steps >= 230, timeout=300)
    first.close()                   # stopped between states: the one at 200 steps is kept
    second = graph(*args, '-p', 'resume:=true')
    assert second.learner.run.env_steps == 200 and len(second.learner.run.buffer) == 200
    assert second.learner.epoch == 1
    second.run(timeout=300)
    table = rows(tmp_path)
    assert [int(r['env_steps']) for r in table] == [100, 200, 300]
    assert [int(r['update']) for r in table] == [0, 100, 200]
    # The bridge took up the count where the learner's state left it.
    assert second.node('sim_bridge').steps == 100 == second.learner.run.env_steps - 200


def test_an_off_policy_learner_reads_the_step_topics_in_process():
    from mixcvar_ros.nodes.learner import local_topics
    hosted = ['sim_bridge', 'policy']           # rollout and iql elsewhere
    topics, shared = local_topics(hosted, off_policy=True)
    assert {'state', 'action', 'reward'} <= set(topics)
    assert {'state', 'action', 'reward'} <= set(shared)     # the rollout records them
    episodic, _ = local_topics(hosted)
    assert 'reward' not in episodic


def test_malformed_step_messages_are_dropped_and_counted_by_the_learner(graph, tmp_path):
    from test_bad_input import Attacker
    g = graph('-p', 'experiment:=lunar_lander', '-p', 'algorithm:=drl_lim', *SMALL,
              '-p', f'run_dir:={tmp_path}')
    from rclpy.parameter import Parameter
    refused = g.learner.set_parameters([Parameter('lr', value=0.5)])[0]
    assert not refused.successful and 'drl_lim takes no live changes' in refused.reason
    attacker = Attacker(g.context)
    g.executor.add_node(attacker)
    try:
        g.spin_until(lambda: g.learner.run.env_steps >= 50)
        for _ in range(3):
            attacker.fire()
            for _ in range(50):
                g.executor.spin_once(timeout_sec=0.01)
        g.run(timeout=300)
    finally:
        g.executor.remove_node(attacker)
        attacker.destroy_node()
    learner = g.learner
    assert learner.io.dropped.on('state') >= 6 and learner.io.dropped.on('action') >= 3
    assert learner.io.dropped.on('reward') >= 3
    assert g.node('policy').io.dropped.on('reward') >= 3       # DRL-lim's k reads it too
    # Nothing of it reached the buffer: every env step stepped is learned from once.
    assert learner.run.env_steps == len(learner.run.buffer) == g.node('sim_bridge').steps


def test_an_episodic_run_stops_at_max_env_steps(graph, tmp_path):
    g = graph('-p', 'max_updates:=50', '-p', 'max_env_steps:=1500', '-p', f'run_dir:={tmp_path}')
    g.run()
    table = rows(tmp_path)
    steps = [int(r['env_steps']) for r in table]
    assert steps[-1] >= 1500 > steps[-2] and len(table) < 50


def test_a_policy_in_its_own_process_gives_the_same_run(graph, tmp_path):
    """DRL-lim's k and the actions cross DDS; the run is the one-process run, wall time aside."""
    import os
    import subprocess
    import sys
    repo = Path(__file__).resolve().parents[3]
    common = ['-p', 'experiment:=lunar_lander', '-p', 'algorithm:=drl_lim', *SMALL]

    def table(run_dir):
        return [{k: v for k, v in r.items() if k != 'wall_time_s'} for r in rows(run_dir)]
    g = graph(*common, '-p', f'run_dir:={tmp_path / "one"}')
    one = table(g.run(timeout=300))
    policy = subprocess.Popen(
        [sys.executable, '-m', 'mixcvar_ros', 'policy', '--ros-args', *common,
         '-r', '__ns:=/apart'], cwd=repo, env=dict(os.environ), stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE, text=True)
    try:
        split = graph(*common, '-p', 'nodes:=[sim_bridge, rollout]',
                      '-p', f'run_dir:={tmp_path / "apart"}', '-r', '__ns:=/apart')
        apart = table(split.run(timeout=300))
        split.learner.announce_end('budget reached')     # as main() does: the policy stops
        _, err = policy.communicate(timeout=60)
    finally:
        if policy.poll() is None:
            policy.kill()
    assert policy.returncode == 0, err
    assert apart == one
