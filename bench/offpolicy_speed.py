"""The off-policy learners' speed next to the scripts a user would write (issue 15's targets).

Side by side, interleaved in rounds: gradient updates/s of `core.algorithms.sac.SAC` and
`core.algorithms.drl.DRLAgent` against bench/sac_reference.py and bench/quantile_reference.py (same
networks and batch; target >= 1.0x), and env steps/s of the graph's SAC run on HalfCheetah
(one env, one update per step, from metrics.csv after learning_starts) against the
reference's own training loop (target >= 0.85x). What each side does: docs/performance.md.

Run: ``.venv/bin/python bench/offpolicy_speed.py [--steps 3000] [--learning-starts 1000]
[--rounds 2]``.
"""

from __future__ import annotations

import argparse
import csv
import re
import statistics
import subprocess
import sys
import tempfile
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


def graph_loop(steps: int, learning_starts: int, domain_id: int) -> float:
    """Return the graph's SAC env steps/s between learning_starts and the end (metrics.csv)."""
    with tempfile.TemporaryDirectory() as tmp:
        run([sys.executable, '-m', 'mixcvar_ros', 'learner', '--ros-args',
             '-p', 'experiment:=half_cheetah', '-p', 'algorithm:=sac',
             '-p', f'max_env_steps:={steps}', '-p', f'learning_starts:={learning_starts}',
             '-p', f'log_every_steps:={learning_starts}', '-p', f'run_dir:={tmp}/run'],
            domain_id)
        with open(f'{tmp}/run/metrics.csv') as fh:
            rows = {int(r['env_steps']): float(r['wall_time_s']) for r in csv.DictReader(fh)}
    return (steps - learning_starts) / (rows[steps] - rows[learning_starts])


def update_ratio(script: str, pattern: str, domain_id: int) -> tuple[str, float]:
    """Run a core-vs-reference updates/s bench; return its table and median ratio."""
    out = run([sys.executable, script, '--rounds', '3'], domain_id)
    return out, float(re.search(pattern, out).group(1))


def main() -> None:
    """Measure every target side by side and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--steps', type=int, default=3000)
    parser.add_argument('--learning-starts', type=int, default=1000)
    parser.add_argument('--rounds', type=int, default=2)
    parser.add_argument('--domain-id', type=int, default=77)
    args = parser.parse_args()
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


if __name__ == '__main__':
    main()
