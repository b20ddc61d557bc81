"""The off-policy learners' speed next to the scripts a user would write (issue 15's targets).

Side by side, interleaved in rounds: gradient updates/s of `core.algorithms.sac.SAC` and
`core.algorithms.drl.DRLAgent` against bench/sac_reference.py and bench/quantile_reference.py (same
networks and batch; target >= 1.0x), and env steps/s of the graph's SAC run on HalfCheetah
(one env, one update per step, from metrics.csv after learning_starts) against the
reference's own training loop (target >= 0.85x). What each side does: docs/performance.md.

With ``--device cuda`` it measures the `device` parameter instead, side by side in rounds: SAC's
updates/s (a replay minibatch sampled and one update, HalfCheetah's sizes) on cuda and on the
cpu, and the graph's SAC env steps/s with device:=cuda and device:=cpu. Where
torch.cuda.is_available() is False it says so and measures nothing.

Run: ``.venv/bin/python bench/offpolicy_speed.py [--steps 3000] [--learning-starts 1000]
[--rounds 2] [--device cuda [--updates 2000] [--threads 1]]``.
"""

from __future__ import annotations

import argparse
import csv
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mixcvar_ros.core.process import ros_child_environment  # noqa: E402


def environment(domain_id: int) -> dict[str, str]:
    """Return a child's environment: loopback DDS in its own domain, one torch thread."""
    return ros_child_environment(domain_id, OMP_NUM_THREADS='1', PYTHONPATH=str(REPO))


def run(command: list[str], domain_id: int) -> str:
    """Run a command from the repository root; return its stdout and stderr together."""
    done = subprocess.run(command, cwd=REPO, env=environment(domain_id), text=True,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, check=False)
    if done.returncode != 0:
        raise RuntimeError(f'{" ".join(command)} failed ({done.returncode}):\n{done.stdout}')
    return done.stdout


def reference_loop(steps: int, learning_starts: int, domain_id: int) -> float:
    """Return the reference SAC loop's env steps/s over its steps with one update each."""
    out = run([sys.executable, 'bench/sac_reference.py', '--env-loop', '--steps', str(steps),
               '--learning-starts', str(learning_starts)], domain_id)
    return float(re.search(r'steps with one update each: ([0-9,.]+)', out).group(1)
                 .replace(',', ''))


def graph_loop(steps: int, learning_starts: int, domain_id: int, device: str = 'cpu') -> float:
    """Return the graph's SAC env steps/s between learning_starts and the end (metrics.csv)."""
    with tempfile.TemporaryDirectory() as tmp:
        run([sys.executable, '-m', 'mixcvar_ros', 'learner', '--ros-args',
             '-p', 'experiment:=half_cheetah', '-p', 'algorithm:=sac',
             '-p', f'max_env_steps:={steps}', '-p', f'learning_starts:={learning_starts}',
             '-p', f'log_every_steps:={learning_starts}', '-p', f'device:={device}',
             '-p', f'run_dir:={tmp}/run'], domain_id)
        with open(f'{tmp}/run/metrics.csv') as fh:
            rows = {int(r['env_steps']): float(r['wall_time_s']) for r in csv.DictReader(fh)}
    return (steps - learning_starts) / (rows[steps] - rows[learning_starts])


def update_ratio(script: str, pattern: str, domain_id: int) -> tuple[str, float]:
    """Run a core-vs-reference updates/s bench; return its table and median ratio."""
    out = run([sys.executable, script, '--rounds', '3'], domain_id)
    return out, float(re.search(pattern, out).group(1))


def sac_updates_per_s(device: str, updates: int, seed: int = 0) -> float:
    """Return SAC's updates/s on a device: HalfCheetah's sizes, the paper's config, as a run does.

    Each update is OffPolicyRun's: a minibatch of 256 sampled from a (CPU) replay buffer of
    50,000 random transitions, then SAC.update, which moves it to the device.
    """
    import numpy as np
    import torch

    from mixcvar_ros.core.algorithms.device import resolve_device
    from mixcvar_ros.core.algorithms.sac import SAC, SACConfig
    from mixcvar_ros.core.data.ring_buffer import ReplayBuffer
    from sim_bridge.envs import env_spaces

    obs_space, act_space = env_spaces('mixcvar/RiskyHalfCheetah-v0', {})
    obs_dim, act_dim = int(np.prod(obs_space.shape)), int(np.prod(act_space.shape))
    target = resolve_device(device)
    torch.manual_seed(seed)
    agent = SAC(obs_dim, act_dim, act_space.low.tolist(), act_space.high.tolist(), SACConfig(),
                seed=seed, device=target)
    rng = np.random.default_rng(seed)
    buffer = ReplayBuffer(50_000, obs_dim, act_dim, seed=seed)
    buffer.add(rng.normal(size=(50_000, obs_dim)), rng.uniform(-1, 1, (50_000, act_dim)),
               rng.normal(size=50_000), rng.normal(size=(50_000, obs_dim)),
               (rng.random(50_000) < 0.01).astype(np.float32))
    size = agent.config.batch_size
    for _ in range(max(20, updates // 10)):          # warm-up: kernels, allocator, caches
        agent.update(buffer.sample(size))
    if target.type == 'cuda':
        torch.cuda.synchronize(target)
    start = time.perf_counter()
    for _ in range(updates):
        agent.update(buffer.sample(size))            # its stats' .tolist() waits for the GPU
    if target.type == 'cuda':
        torch.cuda.synchronize(target)
    return updates / (time.perf_counter() - start)


def compare_devices(args: argparse.Namespace) -> int:
    """Print SAC's updates/s and the graph's env steps/s on cuda against cpu, in rounds."""
    import torch

    from mixcvar_ros.core.algorithms.device import resolve_device
    from mixcvar_ros.core.errors import CoreInputError
    try:
        resolve_device('cuda')
    except CoreInputError as exc:
        print(f'--device cuda: skipped, nothing was measured: {exc}')
        return 0
    torch.set_num_threads(args.threads)
    print(f'{torch.cuda.get_device_name(0)}; torch {torch.__version__}, '
          f'{args.threads} CPU thread(s)')
    updates: dict[str, list[float]] = {'cpu': [], 'cuda': []}
    graph: dict[str, list[float]] = {'cpu': [], 'cuda': []}
    for i in range(args.rounds):
        for device in ('cpu', 'cuda'):
            updates[device].append(sac_updates_per_s(device, args.updates, seed=i))
        cpu, cuda = updates['cpu'][-1], updates['cuda'][-1]
        print(f'round {i + 1}: SAC updates/s cpu {cpu:,.0f}, cuda {cuda:,.0f}, cuda/cpu '
              f'{cuda / cpu:.2f}', flush=True)
        for device in ('cpu', 'cuda'):
            graph[device].append(graph_loop(args.steps, args.learning_starts, args.domain_id,
                                            device))
        cpu, cuda = graph['cpu'][-1], graph['cuda'][-1]
        print(f'round {i + 1}: graph SAC env steps/s (one update each) cpu {cpu:.1f}, cuda '
              f'{cuda:.1f}, cuda/cpu {cuda / cpu:.2f}', flush=True)

    def ratio(table: dict[str, list[float]]) -> float:
        return statistics.median(c / p for c, p in zip(table['cuda'], table['cpu']))
    print(f'\nSAC updates/s (HalfCheetah sizes, 256x256, batch 256, {args.updates} updates): '
          f'cpu {statistics.median(updates["cpu"]):,.0f}, cuda '
          f'{statistics.median(updates["cuda"]):,.0f}, median cuda/cpu {ratio(updates):.2f}x')
    print(f'graph SAC on HalfCheetah: cpu {statistics.median(graph["cpu"]):.1f}, cuda '
          f'{statistics.median(graph["cuda"]):.1f} env steps/s, median cuda/cpu '
          f'{ratio(graph):.2f}x ({args.steps} steps, learning starts {args.learning_starts})')
    return 0


def main() -> int:
    """Measure every target side by side and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--steps', type=int, default=3000)
    parser.add_argument('--learning-starts', type=int, default=1000)
    parser.add_argument('--rounds', type=int, default=2)
    parser.add_argument('--domain-id', type=int, default=77)
    parser.add_argument('--device', choices=('cpu', 'cuda'), default='cpu',
                        help='cuda: SAC on cuda against cpu instead of the targets above')
    parser.add_argument('--updates', type=int, default=2000,
                        help='--device cuda: timed SAC updates per device and round')
    parser.add_argument('--threads', type=int, default=1,
                        help='--device cuda: torch CPU threads (the graph runs on 1)')
    args = parser.parse_args()
    if args.device == 'cuda':
        return compare_devices(args)
    sac_table, sac_ratio = update_ratio('bench/sac_reference.py',
                                        r'ours/reference: median ([0-9.]+)', args.domain_id)
    print(sac_table)
    print(run([sys.executable, 'bench/quantile_reference.py'], args.domain_id))
    graph, reference = [], []
    for i in range(args.rounds):
        reference.append(reference_loop(args.steps, args.learning_starts, args.domain_id))
        graph.append(graph_loop(args.steps, args.learning_starts, args.domain_id))
        print(f'round {i + 1}: reference loop {reference[-1]:.1f}, graph {graph[-1]:.1f} '
              f'env steps/s (with one SAC update each), ratio {graph[-1] / reference[-1]:.3f}',
              flush=True)
    ratio = statistics.median(g / r for g, r in zip(graph, reference))
    print(f'\nSAC core updates/s vs reference: {sac_ratio:.3f}x (target >= 1.0)')
    print(f'graph SAC on HalfCheetah vs the reference loop: {ratio:.3f}x (target >= 0.85), '
          f'{args.steps} steps, learning starts {args.learning_starts}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
