"""ONNX export: every policy kind matches torch in onnxruntime, and the policy node serves it."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import torch
from rclpy.executors import SingleThreadedExecutor

from mixcvar_ros.core.models.export import ExportedPolicy, OnnxPolicy, compare, export_onnx
from mixcvar_ros.core.models.policies import (CategoricalMixturePolicy, CategoricalMLPPolicy,
                                              GaussianMixturePolicy, GaussianMLPPolicy,
                                              TabularMixturePolicy, TabularSoftmaxPolicy)
from mixcvar_ros.experiments.local import main as local_main

REPO = Path(__file__).resolve().parents[3]


def randomised(policy):
    """Give a policy's parameters random values (a fresh one is too symmetric to test)."""
    torch.manual_seed(1)
    with torch.no_grad():
        for p in policy.parameters():
            p.normal_(0.0, 0.5)
    return policy


POLICIES = {
    'tabular': lambda: randomised(TabularSoftmaxPolicy(36, 4)),
    'tabular_mixture': lambda: randomised(TabularMixturePolicy(36, 4)),
    'categorical': lambda: randomised(CategoricalMLPPolicy(8, 4, (16, 16))),
    'categorical_mixture': lambda: randomised(CategoricalMixturePolicy(8, 4, (16, 16))),
    'gaussian': lambda: randomised(GaussianMLPPolicy(5, 2, (16,), [-1.0, -3.0], [1.0, 3.0])),
    'gaussian_mixture': lambda: randomised(GaussianMixturePolicy(5, 2, (16,), [-1.0, -3.0],
                                                                 [1.0, 3.0])),
}


@pytest.mark.parametrize('name', sorted(POLICIES))
def test_onnxruntime_gives_torchs_actions(tmp_path, name):
    policy = POLICIES[name]()
    rng = np.random.default_rng(0)
    obs = (rng.integers(0, 36, 1000) if policy.tabular
           else rng.normal(size=(1000, policy.arch['obs_dim'])).astype(np.float32))
    path = export_onnx(policy, tmp_path / f'{name}.onnx', {'version': 7})
    differences = compare(path, policy, obs)
    assert max(differences.values()) < 1e-5, differences
    runtime = OnnxPolicy(path)
    assert runtime.version == 7 and runtime.architecture == policy.architecture()
    deterministic = runtime.act(obs, deterministic=True)
    with torch.no_grad():
        expected = policy.act(policy.obs_tensor(obs), deterministic=True).numpy()
    np.testing.assert_allclose(deterministic, expected, atol=1e-5)
    # Sampled actions follow the distribution: the mean of many draws for one observation.
    one = np.repeat(obs[:1], 20000, axis=0)
    draws = runtime.act(one, rng=np.random.default_rng(3))
    with torch.no_grad():
        reference = policy.sample(policy.obs_tensor(one), torch.Generator().manual_seed(3))
    if policy.discrete:
        counts = np.bincount(draws, minlength=4) / len(draws)
        want = np.bincount(reference.numpy(), minlength=4) / len(draws)
        assert np.abs(counts - want).max() < 0.02
    else:
        assert np.abs(draws.mean(0) - reference.numpy().mean(0)).max() < 0.05
    assert ExportedPolicy(policy).kind in ('categorical', 'gaussian', 'gaussian_mixture')


def test_export_command_checks_and_the_policy_node_serves_the_file(tmp_path):
    run = tmp_path / 'run'
    assert local_main(['experiment:=inverted_pendulum', 'max_updates:=3', 'batch_size:=6',
                       'iql_every:=1', 'iql_transitions:=256', 'iql_batch_size:=32',
                       'hidden_sizes:=[32, 32]', f'run_dir:={run}']) == 0
    out = tmp_path / 'policy.onnx'
    result = subprocess.run([sys.executable, '-m', 'mixcvar_ros', 'export', '--checkpoint',
                             str(run), '--format', 'onnx', '--out', str(out)], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert 'on 1000 observations' in result.stdout and 'largest difference' in result.stdout
    for output in ('action', 'w', 'adj_mean', 'neutral_mean'):
        assert f'  {output}: largest difference' in result.stdout

    from mixcvar_ros.nodes.policy import PolicyNode
    from mixcvar_ros.nodes.sim_bridge import SimBridgeNode
    context = rclpy.Context()
    rclpy.init(args=['test', '--ros-args', '-p', 'experiment:=inverted_pendulum',
                     '-p', 'hidden_sizes:=[32, 32]', '-p', 'autostart:=true',
                     '-p', 'num_envs:=3', '-p', f'checkpoint:={out}',
                     '-p', 'deterministic:=true', '-r', '__ns:=/onnx'], context=context)
    executor = SingleThreadedExecutor(context=context)
    nodes = [SimBridgeNode(context=context), PolicyNode(context=context)]
    bridge, policy = nodes
    for node in nodes:
        executor.add_node(node)
    try:
        assert policy.onnx is not None and policy.version == 3
        deadline = time.monotonic() + 30
        while bridge.steps < 100:
            assert time.monotonic() < deadline, 'the ONNX policy drove no steps'
            executor.spin_once(timeout_sec=0.05)
        assert policy.actions_sent > 0 and policy.io.dropped.total == 0
    finally:
        for node in nodes:
            executor.remove_node(node)
            node.destroy_node()
        rclpy.shutdown(context=context)
    bad = subprocess.run([sys.executable, '-m', 'mixcvar_ros', 'policy', '--ros-args',
                          '-p', 'experiment:=inverted_pendulum', '-p', f'checkpoint:={out}'],
                         cwd=REPO, capture_output=True, text=True, timeout=60,
                         env=dict(os.environ))     # 128x128 here, the file's are 32x32
    assert bad.returncode == 2 and 'this experiment needs' in bad.stderr


def test_export_command_takes_an_off_policy_run(tmp_path):
    run = tmp_path / 'lim'
    trained = subprocess.run([sys.executable, '-m', 'mixcvar_ros', 'learner', '--ros-args',
                              '-p', 'experiment:=inverted_pendulum', '-p', 'algorithm:=drl_lim',
                              '-p', 'max_env_steps:=300', '-p', 'learning_starts:=100',
                              '-p', 'log_every_steps:=100', '-p', 'replay_batch_size:=32',
                              '-p', 'hidden_sizes:=[32,32]', '-p', f'run_dir:={run}'],
                             cwd=REPO, capture_output=True, text=True, timeout=300)
    assert trained.returncode == 0, trained.stderr
    out = tmp_path / 'lim.onnx'
    result = subprocess.run([sys.executable, '-m', 'mixcvar_ros', 'export', '--checkpoint',
                             str(run), '--out', str(out), '--check', '200'], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert 'inputs obs, k, normal' in result.stdout and '  k0: largest difference' in result.stdout
    runtime = OnnxPolicy(out)
    assert runtime.kind == 'quantile_continuous' and runtime.tracks_k
    assert runtime.layout.action == ('slide',) and runtime.metadata['algorithm'] == 'drl_lim'
    assert runtime.metadata['run'] == str(run.resolve()) and runtime.version == 300
