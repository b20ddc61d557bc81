"""The controller's loop on a HalfCheetah MIX policy (2x256): latency and rate, ONNX and torch.

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=57 .venv/bin/python \
        bench/controller_latency.py [--seconds 30] [--hz 100] [--pip]

For each path, robot_sim (HalfCheetah, real time, its own process) feeds a controller process
at --hz with config/deploy/half_cheetah.yaml's maps; the controller's diagnostics over the
whole run give the achieved loop rate, inference p50/p99, tick-to-command p50/p99 and
observation-to-command p50/p99 (a new observation's receipt to the first command computed from
it). The ONNX path runs in a venv of only `mixcvar_ros[deploy,ros-wheels]` (linked, no torch),
the torch path in this venv from a policy.safetensors. Then: the policies' decide() alone
(10,000 calls), and the install sizes of the deploy and full closures (--pip: real installs
into fresh venvs from the package index). The policy is untrained (seed 0). docs/deploy.md.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import rclpy  # noqa: E402
import torch  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from mixcvar_ros.core.models.export import ExportedPolicy, TorchPolicy, export_onnx  # noqa: E402
from mixcvar_ros.core.models.policies import GaussianMixturePolicy  # noqa: E402
from mixcvar_ros.core.runs.checkpoint import save_checkpoint  # noqa: E402
from mixcvar_ros.deploy.footprint import (checkout_requirements, checkout_venv,  # noqa: E402
                                          child_environment, closure, install_size)
from mixcvar_ros.deploy.policy import OnnxPolicy  # noqa: E402
from mixcvar_ros.experiments.export import env_layout  # noqa: E402

ENV = 'mixcvar/RiskyHalfCheetah-v0'
CONFIG = REPO / 'config' / 'deploy' / 'half_cheetah.yaml'
KEYS = ('loop_rate_hz', 'inference_p50_ms', 'inference_p99_ms', 'tick_to_command_p50_ms',
        'tick_to_command_p99_ms', 'observation_to_command_p50_ms',
        'observation_to_command_p99_ms', 'ticks', 'safe_ticks')


def policy_files(tmp: Path) -> tuple[Path, Path]:
    """Write the untrained HalfCheetah MIX policy as policy.onnx and policy.safetensors."""
    import sim_bridge.envs
    torch.manual_seed(0)
    env = sim_bridge.envs.make(ENV)
    layout = env_layout(env)
    policy = GaussianMixturePolicy(18, 6, (256, 256), env.action_space.low.tolist(),
                                   env.action_space.high.tolist())
    env.close()
    onnx = export_onnx(ExportedPolicy(policy), tmp / 'policy.onnx', {'version': 0}, layout)
    tensors = save_checkpoint(tmp / 'run' / 'checkpoints' / 'policy.safetensors', policy,
                              'policy', 0)
    return onnx, tensors


def acting(status) -> bool:
    """Return True for a status of a controller acting on its policy (OK or a rate WARN)."""
    values = {kv.key: kv.value for kv in status.values}
    return values.get('lifecycle_state') == 'active' and values.get('watchdog') == 'ok'


def run_path(python: Path, policy: Path, seconds: float, hz: float, extra: list[str],
             nice: int = 0) -> dict:
    """Run robot_sim and a controller for `seconds`; return the controller's last status."""
    env = child_environment()
    sim = subprocess.Popen([sys.executable, '-m', 'mixcvar_ros', 'robot_sim', '--ros-args',
                            '-p', f'env:={ENV}', '-p', 'start_on_command:=false'], cwd=REPO,
                           env=dict(os.environ), stdout=subprocess.DEVNULL,
                           stderr=subprocess.DEVNULL)
    command = [str(python), '-m', 'mixcvar_ros', 'controller', '--ros-args', '--params-file',
               str(CONFIG), '-p', f'policy:={policy}', '-p', f'control_hz:={hz}',
               '-p', 'autostart:=true', '-p', f'stats_window_s:={float(seconds)}', *extra]
    controller = subprocess.Popen((['nice', '-n', str(nice)] if nice else []) + command,
                                  cwd=REPO, env=env, stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True)
    context = rclpy.Context()
    rclpy.init(args=['bench'], context=context)
    node = rclpy.create_node('bench_observer', context=context)
    statuses = []
    node.create_subscription(DiagnosticArray, '/diagnostics',
                             lambda m: statuses.extend(m.status), 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        start = None
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
            if start is None and any(acting(s) for s in statuses):
                start = time.monotonic()
            if start is not None and time.monotonic() - start > seconds + 1.5:
                break
            if controller.poll() is not None:
                raise RuntimeError(f'the controller stopped: {controller.stderr.read()}')
        if start is None:
            raise RuntimeError('the controller never acted')
        values = {kv.key: kv.value for kv in statuses[-1].values}
    finally:
        for proc in (controller, sim):
            proc.send_signal(signal.SIGINT)
        for proc in (controller, sim):
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
        executor.remove_node(node)
        node.destroy_node()
        rclpy.shutdown(context=context)
    return {k: values.get(k, '') for k in KEYS}


def decide_times(policy, calls: int = 10_000) -> tuple[float, float]:
    """Return p50 and p99 (ms) of decide() on random HalfCheetah observations."""
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(calls, 18))
    times = np.empty(calls)
    for i in range(calls):
        start = time.perf_counter()
        policy.decide(obs[i], True)
        times[i] = time.perf_counter() - start
    return float(np.percentile(times, 50) * 1e3), float(np.percentile(times, 99) * 1e3)


def pip_size(spec: str, tmp: Path) -> float:
    """Install a spec into a fresh venv with pip (torch pinned first for the full one); MiB."""
    venv = tmp / f'pip-{len(list(tmp.iterdir()))}'
    subprocess.run([sys.executable, '-m', 'venv', str(venv)], check=True)
    pip = [str(venv / 'bin' / 'python'), '-m', 'pip', 'install', '--quiet', '-c',
           str(REPO / 'constraints.txt')]
    if 'train' in spec:
        subprocess.run(pip + ['torch==2.13.0'], check=True)
    subprocess.run(pip + [spec], check=True, cwd=REPO)
    out = subprocess.run(['du', '-sk', str(venv)], capture_output=True, text=True, check=True)
    return int(out.stdout.split()[0]) / 1024


def main() -> int:
    """Run both paths and print the tables."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--seconds', type=float, default=30.0)
    parser.add_argument('--hz', type=float, default=100.0)
    parser.add_argument('--pip', action='store_true', help='also pip-install both into venvs')
    parser.add_argument('--nice', type=int, default=0,
                        help='run the controller at this niceness (negative: a higher priority, '
                             'as a robot runs its control loop; needs root)')
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix='controller-bench-'))
    try:
        onnx, tensors = policy_files(tmp)
        reqs = checkout_requirements(REPO, tmp)
        deploy = closure(reqs[''] + reqs['deploy'] + reqs['ros-wheels'])
        full = closure(reqs[''] + reqs['train'] + reqs['ros-wheels'])
        python = checkout_venv(REPO, deploy.values(), tmp / 'deploy-venv')
        rows = {
            'onnx (deploy venv, no torch)': run_path(python, onnx, args.seconds, args.hz, [],
                                                     args.nice),
            'torch (policy.safetensors)': run_path(
                Path(sys.executable), tensors, args.seconds, args.hz,
                ['-p', 'experiment:=half_cheetah', '-p', 'algorithm:=mix'], args.nice),
        }
        print(f'\ncontroller at {args.hz:g} Hz, HalfCheetah MIX 2x256 (untrained), robot_sim in '
              f'real time (20 Hz), {args.seconds:g} s per path, controller niceness '
              f'{args.nice}; times in ms; load average {os.getloadavg()[0]:.1f} on '
              f'{os.cpu_count()} cores')
        print('| path | loop rate (Hz) | inference p50 | p99 | tick to command p50 | p99 | '
              'observation to command p50 | p99 | ticks | safe ticks |')
        print('|---|---|---|---|---|---|---|---|---|---|')
        for name, row in rows.items():
            print(f'| {name} | ' + ' | '.join(row[k] for k in KEYS) + ' |')
        import sim_bridge.envs
        env = sim_bridge.envs.make(ENV)
        layout = env_layout(env)
        env.close()
        torch.set_num_threads(1)
        twin = TorchPolicy(ExportedPolicy(GaussianMixturePolicy(
            18, 6, (256, 256), [-1.0] * 6, [1.0] * 6)), layout)
        print('\ndecide() alone, one observation, 10,000 calls (ms):')
        for name, policy in (('onnxruntime', OnnxPolicy(onnx)), ('torch', twin)):
            p50, p99 = decide_times(policy)
            print(f'  {name}: p50 {p50:.3f}, p99 {p99:.3f}')
        mib = 2 ** 20
        print(f'\ninstalled files (this venv\'s distributions): mixcvar_ros[deploy,ros-wheels] '
              f'{install_size(deploy.values()) / mib:.0f} MiB in {len(deploy)} distributions; '
              f'mixcvar_ros[train,ros-wheels] {install_size(full.values()) / mib:.0f} MiB in '
              f'{len(full)}')
        largest = sorted(((install_size([d]), n) for n, d in deploy.items()), reverse=True)[:6]
        print('  largest in deploy: ' + ', '.join(f'{n} {s / mib:.0f} MiB' for s, n in largest))
        if args.pip:
            deploy_mib = pip_size('.[deploy,ros-wheels]', tmp)
            print(f'  pip into fresh venvs (du): deploy {deploy_mib:.0f} MiB, full '
                  f'{pip_size(".[train,ros-wheels]", tmp):.0f} MiB')
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
