"""The iql node offline: train pi_neutral from a bag, then use it as a fixed pre-trained one."""

import os
import subprocess
import sys
from pathlib import Path

import torch

from mixcvar_ros.core.checkpoint import read_info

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


def test_offline_iql_on_a_missing_bag_exits_2_naming_it(tmp_path):
    run = subprocess.run(
        [sys.executable, '-m', 'mixcvar_ros', 'iql', '--ros-args', *SMALL,
         '-p', 'offline:=true', '-p', f'bag:={tmp_path / "nothing"}'],
        cwd=REPO, env=dict(os.environ), capture_output=True, text=True, timeout=120)
    assert run.returncode == 2
    assert 'nothing' in run.stderr
