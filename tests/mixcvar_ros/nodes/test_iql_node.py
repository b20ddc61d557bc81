"""The iql node offline: train pi_neutral from a bag, then use it as a fixed pre-trained one."""

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import rclpy
import torch
from rclpy.parameter import Parameter

from mixcvar_ros.core.runs.checkpoint import read_info
from mixcvar_ros.nodes import launch
from mixcvar_ros.nodes.iql import IQLNode

REPO = Path(__file__).resolve().parents[3]
SMALL = ['-p', 'experiment:=inverted_pendulum', '-p', 'hidden_sizes:=[32, 32]',
         '-p', 'iql_batch_size:=32', '-p', 'iql_transitions:=256']


def test_offline_iql_from_a_bag_then_a_fixed_pretrained_pi_neutral(graph, tmp_path):
    g = graph(*SMALL, '-p', 'max_updates:=3', '-p', 'batch_size:=6', '-p', 'iql_every:=100',
              '-p', f'run_dir:={tmp_path / "first"}')
    g.run()
    g.close()
    bag = tmp_path / 'first' / 'bag'
    checkpoint = tmp_path / 'pi_neutral.safetensors'
    run = subprocess.run(
        [sys.executable, '-m', 'mixcvar_ros', 'iql', '--ros-args', *SMALL,
         '-p', 'offline:=true', '-p', f'bag:={bag}', '-p', 'offline_updates:=2',
         '-p', f'checkpoint:={checkpoint}'],
        cwd=REPO, env=dict(os.environ), capture_output=True, text=True, timeout=180)
    assert run.returncode == 0, run.stderr
    assert 'offline IQL on' in run.stderr
    info, tensors = read_info(checkpoint.read_bytes())
    assert info.component == 'pi_neutral' and info.version == 2

    fixed = graph(*SMALL, '-p', 'max_updates:=2', '-p', 'batch_size:=6',
                  '-p', 'neutral_source:=checkpoint', '-p', f'neutral_checkpoint:={checkpoint}',
                  '-p', f'run_dir:={tmp_path / "second"}')
    fixed.run()
    for policy in (fixed.learner.run.policy, fixed.node('policy').policy):
        state = policy.neutral.state_dict()
        assert all(torch.equal(state[name], tensors[name]) for name in tensors)
    assert fixed.node('iql').active is False           # nothing trains pi_neutral now


def test_a_stop_asked_after_an_update_s_last_step_keeps_that_update(graph, tmp_path, monkeypatch):
    # The signal lands between the update's last gradient step and the loop's check of it
    # (seen under load): the update is whole, so the checkpoint counts it.
    g = graph(*SMALL, '-p', 'max_updates:=3', '-p', 'batch_size:=6', '-p', 'iql_every:=100',
              '-p', f'run_dir:={tmp_path / "first"}')
    g.run()
    g.close()
    checkpoint = tmp_path / 'stopped.safetensors'
    context = rclpy.Context()
    rclpy.init(args=['iql', '--ros-args', *SMALL], context=context)
    try:
        node = IQLNode(context=context, parameter_overrides=[
            Parameter('offline', value=True), Parameter('offline_updates', value=5),
            Parameter('bag', value=str(tmp_path / 'first' / 'bag')),
            Parameter('checkpoint', value=str(checkpoint))])
        steps = []
        train_once = node.train_once

        def train_then_signal(should_stop=None):
            stats = train_once(should_stop=should_stop)
            steps.append(stats.steps)         # SIGTERM arrives now, after the last step
            return stats
        node.train_once = train_then_signal
        monkeypatch.setattr(launch, 'signalled', lambda: bool(steps))
        node.start()
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
    assert steps == [256 // 32]                            # one whole update, then the stop
    info, _ = read_info(checkpoint.read_bytes())
    assert info.version == 1


def test_offline_iql_on_a_missing_bag_exits_2_naming_it(tmp_path):
    run = subprocess.run(
        [sys.executable, '-m', 'mixcvar_ros', 'iql', '--ros-args', *SMALL,
         '-p', 'offline:=true', '-p', f'bag:={tmp_path / "nothing"}'],
        cwd=REPO, env=dict(os.environ), capture_output=True, text=True, timeout=120)
    assert run.returncode == 2
    assert 'nothing' in run.stderr


def test_a_dqn_pi_neutral_trains_alone_first_then_stays_fixed_in_the_graph(graph, tmp_path):
    # The appendix's pre-trained pi_neutral through the graph: the iql node runs DQN after
    # each of the first 2 batches (40 episodes); then MIX learns with pi_neutral fixed.
    g = graph('-p', 'experiment:=lunar_lander', '-p', 'hidden_sizes:=[32, 32]',
              '-p', 'batch_size:=20', '-p', 'max_updates:=4', '-p', 'neutral_source:=dqn',
              '-p', 'neutral_pretrain_episodes:=40', '-p', 'neutral_temperature:=1.0',
              '-p', 'iql_batch_size:=32', '-p', 'iql_transitions:=256',
              '-p', f'run_dir:={tmp_path}')
    run_dir = g.run()
    with (run_dir / 'metrics.csv').open() as fh:
        rows = list(csv.DictReader(fh))
    assert [int(r['neutral_only']) for r in rows] == [1, 1, 0, 0]
    assert [int(r['iql_updates']) for r in rows] == [0, 1, 2, 2]
    iql, policy = g.node('iql'), g.node('policy')
    assert iql.version == 2 and policy.neutral_version == 2
    assert g.learner.run.learner.updates == 2              # policy-gradient steps taken
    obs = torch.randn(16, 8)
    with torch.no_grad():                                   # pi_neutral = softmax(Q / T)
        expected = torch.log_softmax(iql.iql.q_net.net(obs), dim=-1)
        for mixture in (g.learner.run.policy, policy.policy):
            assert torch.allclose(mixture.neutral.log_probs(obs), expected, atol=1e-6)


@pytest.mark.skipif(torch.cuda.is_available(), reason='this machine has CUDA')
def test_device_cuda_without_cuda_exits_2_naming_the_parameter(tmp_path):
    run = subprocess.run(
        [sys.executable, '-m', 'mixcvar_ros', 'iql', '--ros-args', *SMALL, '-p', 'device:=cuda',
         '-p', f'run_dir:={tmp_path}'],
        cwd=REPO, env=dict(os.environ), capture_output=True, text=True, timeout=120)
    assert run.returncode == 2
    assert "iql: cannot start: device is 'cuda' but torch.cuda.is_available() is False" \
        in run.stderr
