"""Soak: one learner process on InvertedPendulum for a long time, its memory sampled.

    python bench/soak.py --seconds 3600 --out runs/soak [--store-max-mb 64] [--every 10]

Starts `python -m mixcvar_ros learner` (MIX, the whole graph in one process, a budget it
does not reach) in its own ROS domain on loopback, samples the process's RSS and the store's
size every --every seconds, stops it with SIGTERM at the end, and writes
<out>/soak.json (the samples) and prints a summary: RSS after warm-up and at the end, the
growth between them (the target: within 5%), and the store's size against its cap. With
--tracemalloc it also asks the learner to dump tracemalloc's top allocations at the end
(MIXCVAR_TRACEMALLOC=<file>), for finding what grows.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mixcvar_ros.core.process import ros_child_environment  # noqa: E402


def rss_mib(pid: int) -> float:
    """Return a process's resident set size in MiB (from /proc)."""
    for line in Path(f'/proc/{pid}/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024
    return float('nan')


def tree_mib(path: Path) -> float:
    """Return the size of the files under path in MiB."""
    return sum(p.stat().st_size for p in path.rglob('*') if p.is_file()) / 2 ** 20


def main() -> int:
    """Run the soak and print its summary."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--seconds', type=float, default=3600.0)
    parser.add_argument('--every', type=float, default=10.0)
    parser.add_argument('--warmup', type=float, default=120.0,
                        help='seconds before the reference RSS sample')
    parser.add_argument('--store-max-mb', type=int, default=64)
    parser.add_argument('--store-split-mb', type=int, default=8)
    parser.add_argument('--out', type=Path, default=REPO / 'runs' / 'soak')
    parser.add_argument('--tracemalloc', action='store_true')
    args = parser.parse_args()
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    run_dir = out / time.strftime('run-%Y%m%d-%H%M%S')
    env = ros_child_environment(random.Random(os.getpid()).randint(150, 200))
    if args.tracemalloc:
        env['MIXCVAR_TRACEMALLOC'] = str(out / 'tracemalloc.txt')
    command = [sys.executable, '-m', 'mixcvar_ros', 'learner', '--ros-args',
               '-p', 'experiment:=inverted_pendulum', '-p', 'max_updates:=100000000',
               '-p', f'run_dir:={run_dir}', '-p', f'store_max_mb:={args.store_max_mb}',
               '-p', f'store_split_mb:={args.store_split_mb}']
    log = (out / 'learner.log').open('w')
    process = subprocess.Popen(command, cwd=REPO, env=env, stdout=log,
                               stderr=subprocess.STDOUT)
    started = time.monotonic()
    samples = []
    try:
        while time.monotonic() - started < args.seconds and process.poll() is None:
            time.sleep(args.every)
            bag = run_dir / 'bag'
            samples.append({'t_s': round(time.monotonic() - started, 1),
                            'rss_mib': round(rss_mib(process.pid), 1),
                            'store_mib': round(tree_mib(bag), 2) if bag.exists() else 0.0,
                            'updates': sum(1 for _ in (run_dir / 'metrics.csv').open()) - 1
                            if (run_dir / 'metrics.csv').exists() else 0})
            print(json.dumps(samples[-1]), flush=True)
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
            process.wait(timeout=120)
        log.close()
    warm = [s for s in samples if s['t_s'] >= args.warmup]
    result = {'command': command, 'seconds': args.seconds, 'samples': samples,
              'exit': process.returncode}
    if warm:
        first, last = warm[0]['rss_mib'], warm[-1]['rss_mib']
        result.update(rss_after_warmup_mib=first, rss_end_mib=last,
                      rss_max_mib=max(s['rss_mib'] for s in warm),
                      growth=round((last - first) / first, 4),
                      store_max_seen_mib=max(s['store_mib'] for s in samples),
                      store_cap_mib=args.store_max_mb)
        print(f'RSS {first:.1f} MiB at {warm[0]["t_s"]:.0f} s -> {last:.1f} MiB at '
              f'{warm[-1]["t_s"]:.0f} s ({100 * result["growth"]:+.1f}%), max '
              f'{result["rss_max_mib"]:.1f}; store at most {result["store_max_seen_mib"]:.1f} '
              f'MiB (cap {args.store_max_mb} MiB, + one open file of up to '
              f'{args.store_split_mb}); learner exit {process.returncode}')
    (out / 'soak.json').write_text(json.dumps(result, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
