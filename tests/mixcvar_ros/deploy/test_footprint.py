"""The deploy extra without torch: its closure, and the controller run in a venv of only that."""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import torch
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from std_msgs.msg import Float64MultiArray

from mixcvar_ros.core.models.export import ExportedPolicy, export_onnx
from mixcvar_ros.core.models.policies import GaussianMixturePolicy
from mixcvar_ros.deploy.footprint import (checkout_requirements, checkout_venv,
                                          child_environment, closure, install_size)
from mixcvar_ros.deploy.policy import Layout

REPO = Path(__file__).resolve().parents[3]
HEAVY = ('torch', 'gymnasium', 'mujoco', 'tensorboard', 'matplotlib', 'onnx')


@pytest.fixture(scope='module')
def deploy_venv(tmp_path_factory):
    """Return (python of a venv holding only mixcvar_ros[deploy,ros-wheels]'s closure, sizes)."""
    tmp = tmp_path_factory.mktemp('deploy')
    reqs = checkout_requirements(REPO, tmp)
    deploy = closure(reqs[''] + reqs['deploy'] + reqs['ros-wheels'])
    full = closure(reqs[''] + reqs['train'] + reqs['ros-wheels'])
    python = checkout_venv(REPO, deploy.values(), tmp / 'venv')
    sizes = (install_size(deploy.values()), install_size(full.values()))
    return python, set(deploy), sizes


def test_the_deploy_extra_pulls_in_no_torch(deploy_venv):
    python, names, (deploy_bytes, full_bytes) = deploy_venv
    assert 'onnxruntime' in names and 'ros-rclpy' in names
    assert not [n for n in HEAVY if n in names], sorted(names)
    assert deploy_bytes < 0.5 * full_bytes
    print(f'installed files: deploy {deploy_bytes / 2**20:.0f} MiB against the full install '
          f'{full_bytes / 2**20:.0f} MiB ({len(names)} distributions)')
    probe = subprocess.run([str(python), '-c', (
        'import sys, importlib.util\n'
        'import mixcvar_ros.nodes.controller, mixcvar_ros.deploy.policy\n'
        'print(importlib.util.find_spec("torch") is None, "torch" in sys.modules,'
        ' "gymnasium" in sys.modules)')], env=child_environment(), capture_output=True, text=True,
        timeout=120, cwd=REPO)
    assert probe.returncode == 0, probe.stderr
    assert probe.stdout.split() == ['True', 'False', 'False']


def test_the_controller_runs_in_the_venv_without_torch(deploy_venv, tmp_path):
    python = deploy_venv[0]
    torch.manual_seed(0)
    policy = GaussianMixturePolicy(4, 1, (16,), [-3.0], [3.0])
    layout = Layout(('slider.position', 'hinge.position', 'slider.velocity',
                     'hinge.velocity'), ('slide',), (-3.0,), (3.0,))
    onnx = export_onnx(ExportedPolicy(policy), tmp_path / 'p.onnx', {'version': 11}, layout)
    from mixcvar_ros.nodes.robot_sim import RobotSimNode
    context = rclpy.Context()
    rclpy.init(args=['robot', '--ros-args', '-p', 'real_time_factor:=2.0'], context=context)
    executor = SingleThreadedExecutor(context=context)
    sim = RobotSimNode(context=context)
    observer = rclpy.create_node('observer', context=context)
    commands, statuses = [], []
    observer.create_subscription(Float64MultiArray, 'commands',
                                 lambda m: commands.append(list(m.data)), 10)
    observer.create_subscription(DiagnosticArray, '/diagnostics',
                                 lambda m: statuses.extend(s.message for s in m.status), 10)
    for node in (sim, observer):
        executor.add_node(node)
    controller = subprocess.Popen(
        [str(python), '-m', 'mixcvar_ros', 'controller', '--ros-args', '--params-file',
         str(REPO / 'config' / 'deploy' / 'inverted_pendulum.yaml'), '-p', f'policy:={onnx}',
         '-p', 'autostart:=true', '-p', 'diagnostics_hz:=5.0'], cwd=tmp_path,
        env=child_environment(), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 60
        # The sim steps on its own clock: count the commands it took, not its steps.
        while sim.commands < 50 or 'acting on the policy' not in statuses:
            assert controller.poll() is None, controller.stdout.read()
            assert time.monotonic() < deadline, 'the torch-free controller sent under 50 commands'
            executor.spin_once(timeout_sec=0.05)
        controller.send_signal(signal.SIGINT)
        end = time.monotonic() + 10
        while controller.poll() is None and time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        out = controller.communicate(timeout=10)[0]
        assert controller.returncode == 0, out
        for _ in range(20):
            executor.spin_once(timeout_sec=0.05)
    finally:
        if controller.poll() is None:
            controller.kill()
        for node in (observer, sim):
            executor.remove_node(node)
            node.destroy_node()
        rclpy.shutdown(context=context)
    assert sim.commands >= 50 and sim.dropped == 0
    assert np.any(np.array(commands[:-1]) != 0.0) and commands[-1] == [0.0]   # safe at the end
