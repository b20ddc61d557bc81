"""The closed loop on standard messages: a learner's InvertedPendulum policy, ONNX, controller.

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ROS_DOMAIN_ID=57 .venv/bin/python \
        bench/closed_loop.py [--checkpoint RUN] [--episodes 5] [--hz 50]

Exports the checkpoint (default: tests/mixcvar_ros/nodes/data/inverted_pendulum_mix.safetensors,
a learner's 600-update MIX run) with `python -m mixcvar_ros export`, takes `evaluate
--deterministic`'s return over 100 episodes from the evaluation seed, then runs robot_sim (real
time, its own process, episodes from the same seed) against the controller at --hz in a venv
of only `mixcvar_ros[deploy,ros-wheels]` (no torch), and prints each episode's return and
length, their mean against evaluate's, and the controller's loop statistics. docs/deploy.md.
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from std_msgs.msg import Float64  # noqa: E402

from mixcvar_ros.deploy.footprint import (checkout_requirements, checkout_venv,  # noqa: E402
                                          child_environment, closure)

DEFAULT = REPO / 'tests' / 'mixcvar_ros' / 'nodes' / 'data' / 'inverted_pendulum_mix.safetensors'
SETTINGS = ['--experiment', 'inverted_pendulum', '--algorithm', 'mix']
EVALUATION_SEED = 1_000_003


def main() -> int:
    """Export, evaluate, run the loop; print the comparison."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--checkpoint', type=Path, default=DEFAULT)
    parser.add_argument('--episodes', type=int, default=5)
    parser.add_argument('--hz', type=float, default=50.0)
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix='closed-loop-'))
    settings = SETTINGS if args.checkpoint.is_file() else []
    try:
        onnx = tmp / 'pendulum.onnx'
        subprocess.run([sys.executable, '-m', 'mixcvar_ros', 'export', '--checkpoint',
                        str(args.checkpoint), '--out', str(onnx), *settings], cwd=REPO,
                       check=True)
        report = tmp / 'evaluation.json'
        subprocess.run([sys.executable, '-m', 'mixcvar_ros', 'evaluate', '--checkpoint',
                        str(args.checkpoint), '--deterministic', '--json', str(report),
                        *settings], cwd=REPO, check=True)
        evaluation = json.loads(report.read_text())
        reqs = checkout_requirements(REPO, tmp)
        python = checkout_venv(REPO, closure(reqs[''] + reqs['deploy'] + reqs['ros-wheels'])
                               .values(), tmp / 'venv')
        returns, lengths, status = run_loop(python, onnx, args.episodes, args.hz)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    expected = evaluation['mean_return']
    mean = sum(returns) / len(returns)
    print(f'\nevaluate --deterministic, {evaluation["episodes"]} episodes: {expected:.2f} '
          f'(± {evaluation["se_return"]:.2f} SE)')
    print(f'closed loop, controller at {args.hz:g} Hz (ONNX, no torch) against robot_sim in '
          f'real time: returns {", ".join(f"{r:.2f}" for r in returns)} (lengths '
          f'{", ".join(str(n) for n in lengths)}); mean {mean:.2f}, '
          f'{100 * (mean - expected) / abs(expected):+.2f}% of evaluate\'s')
    print('controller: ' + ', '.join(f'{k} {status.get(k, "")}' for k in (
        'loop_rate_hz', 'inference_p50_ms', 'inference_p99_ms', 'observation_to_command_p50_ms',
        'observation_to_command_p99_ms', 'ticks', 'safe_ticks')))
    return 0


def run_loop(python: Path, onnx: Path, episodes: int, hz: float):
    """Run robot_sim for the episodes against the controller; return returns, lengths, status."""
    sim = subprocess.Popen([sys.executable, '-m', 'mixcvar_ros', 'robot_sim', '--ros-args',
                            '-p', f'episodes:={episodes}', '-p', f'seed:={EVALUATION_SEED}'],
                           cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    controller = subprocess.Popen(
        [str(python), '-m', 'mixcvar_ros', 'controller', '--ros-args', '--params-file',
         str(REPO / 'config' / 'deploy' / 'inverted_pendulum.yaml'), '-p', f'policy:={onnx}',
         '-p', f'control_hz:={hz}', '-p', 'autostart:=true', '-p', 'stats_window_s:=3600.0'],
        cwd=REPO, env=child_environment(), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        text=True)
    context = rclpy.Context()
    rclpy.init(args=['bench'], context=context)
    node = rclpy.create_node('bench_observer', context=context)
    returns, steps, statuses = [], [0], []
    lengths: list[int] = []

    def on_return(msg):
        returns.append(msg.data)
        lengths.append(steps[0])
        steps[0] = 0

    node.create_subscription(Float64, 'episode_return', on_return, 10)
    node.create_subscription(Float64, 'reward', lambda m: steps.__setitem__(0, steps[0] + 1), 50)
    node.create_subscription(DiagnosticArray, '/diagnostics',
                             lambda m: statuses.extend(m.status), 10)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        deadline = time.monotonic() + 60 + episodes * 300 * 0.04 * 1.5
        while len(returns) < episodes:
            if controller.poll() is not None:
                raise RuntimeError(f'the controller stopped: {controller.stderr.read()}')
            if time.monotonic() > deadline:
                raise RuntimeError(f'only {len(returns)} episodes before the deadline')
            executor.spin_once(timeout_sec=0.1)
        end = time.monotonic() + 1.5      # the next diagnostics
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.1)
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
    return returns, lengths, {kv.key: kv.value for kv in statuses[-1].values}


if __name__ == '__main__':
    sys.exit(main())
