"""Before/after of the graph's training time: the learner run from two checkouts, alternated.

Each round runs `python -m mixcvar_ros learner` (every node hosted in one process) once from
each checkout, in turn, with the same parameters, and reads the training seconds from the last
metrics row; rounds alternate which checkout goes first. Use a clone of the older commit as
`before`:

    git clone -q . /tmp/before && git -C /tmp/before checkout -q <commit>
    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python bench/graph_ab.py /tmp/before . \\
        --rounds 4 --domain 166 -p experiment:=half_cheetah -p max_updates:=8

Results and how to read them: docs/performance.md ("Eighth round").
"""

from __future__ import annotations

import argparse
import csv
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path


def train_seconds(tree: Path, params: list[str], run_dir: Path, env: dict[str, str]) -> float:
    """Run the learner from one checkout; return the training seconds of its last row."""
    args = [a for p in params for a in ('-p', p)]
    done = subprocess.run([sys.executable, '-m', 'mixcvar_ros', 'learner', '--ros-args', *args,
                           '-p', f'run_dir:={run_dir}'], cwd=tree, env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if done.returncode != 0:
        raise RuntimeError(f'{tree}: the learner exited {done.returncode}:\n{done.stdout[-2000:]}')
    with open(run_dir / 'metrics.csv', newline='') as f:
        return float(list(csv.DictReader(f))[-1]['wall_time_s'])


def main(argv: list[str] | None = None) -> int:
    """Alternate the two checkouts for --rounds rounds; print each time and the medians."""
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('before', type=Path, help='checkout of the older code')
    p.add_argument('after', type=Path, help='checkout of the newer code')
    p.add_argument('--rounds', type=int, default=3)
    p.add_argument('--domain', type=int, default=166, help='ROS_DOMAIN_ID of the runs')
    p.add_argument('-p', dest='params', action='append', default=[],
                   help='a learner parameter NAME:=VALUE (repeatable)')
    args = p.parse_args(argv)
    env = {**os.environ, 'ROS_DOMAIN_ID': str(args.domain),
           'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    times: dict[str, list[float]] = {'before': [], 'after': []}
    with tempfile.TemporaryDirectory(prefix='graph-ab-') as work:
        for r in range(args.rounds):
            order = ('before', 'after') if r % 2 == 0 else ('after', 'before')
            for name in order:
                seconds = train_seconds(getattr(args, name).resolve(), args.params,
                                        Path(work) / f'{name}-{r}', env)
                times[name].append(seconds)
                print(f'round {r} {name:6s} training {seconds:7.2f} s', flush=True)
    for name, values in times.items():
        print(f'{name:6s} median {statistics.median(values):.2f} s  '
              f'({", ".join(f"{v:.2f}" for v in values)})')
    return 0


if __name__ == '__main__':
    sys.exit(main())
