"""Campaign backends: scheduling overhead per run, and a campaign's wall time, Ray vs local.

    python bench/campaign_overhead.py [--short 8] [--runs 8] [--out runs/campaign_overhead]

Everything runs inside a network namespace of its own (root, `unshare --net`, only `lo`):
a simulated Ray cluster of two 1-CPU worker nodes (tests/.../ray_cluster.py) and, for the
comparison, the local pool with `--jobs 2`, so both use two learner processes at a time.
1. Overhead: `--short` maze runs of 1 update (10 episodes) through each backend's runner
   API; overhead per run = (2 x the phase's wall time - the runs' own wall times) / runs,
   i.e. the slot time each run costs outside its learner process.
2. A campaign: `--runs` maze runs (mix, cvar_pg x seeds, 50 updates of 50 episodes) with
   `python -m mixcvar_ros.experiments`, end to end (start, runs, aggregate): local, Ray with
   the shared filesystem, Ray with `--no-shared-fs` (archives at each checkpoint and the end).
Writes <out>/campaign_overhead.json and prints a markdown table (docs/performance.md).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / 'tests' / 'mixcvar_ros' / 'experiments'))

SHORT = (('max_updates', '1'), ('batch_size', '10'))
CAMPAIGN = ['--set', 'max_updates=50', '--set', 'batch_size=50']


def overhead(backend: str, address: str, runs: int, out: Path) -> dict:
    """Time `runs` 1-update maze runs through one backend's runner (inside the namespace)."""
    from mixcvar_ros.experiments.runner import Runner, plan, read_record

    seeds = list(range(runs // 2))
    specs = plan('maze', ['mix', 'cvar_pg'], seeds, out / backend, SHORT, tensorboard=False)
    quiet = (lambda line: None)
    start, started_at = time.monotonic(), time.time()
    if backend == 'local':
        counts = Runner(specs, 2, 150, print_fn=quiet).run()
    else:
        from mixcvar_ros.experiments.ray_backend import RayOptions, RayRunner
        runner = RayRunner(RayOptions(address=address, domain_first=150), out / backend,
                           print_fn=quiet, live=False)
        runner.connect()                  # joining the cluster is timed apart from the runs
        connected = time.monotonic()
        counts = runner.run(specs)
    wall = time.monotonic() - start
    records = [read_record(s.run_dir) for s in specs]
    own = sum(r.wall_time_s for r in records)
    # The gap between one run's end and the next start in the same slot (node or pool slot).
    ends = sorted(r.end_time for r in records)
    gaps = sorted(min(r.start_time - e for e in ends if e <= r.start_time + 1e-3)
                  for r in records if any(e <= r.start_time + 1e-3 for e in ends))
    result = {'backend': backend, 'runs': len(specs), 'counts': counts,
              'phase_wall_s': round(wall, 2), 'runs_own_wall_s': round(own, 2),
              'overhead_per_run_s': round((2 * wall - own) / len(specs), 2),
              'first_run_after_s': round(min(r.start_time for r in records) - started_at, 2),
              'median_gap_s': round(gaps[len(gaps) // 2], 2) if gaps else None}
    if backend == 'ray':
        result['connect_s'] = round(connected - start, 2)
        result['phase_wall_s'] = round(wall - result['connect_s'], 2)
        result['overhead_per_run_s'] = round((2 * result['phase_wall_s'] - own) / len(specs), 2)
        result['first_run_after_s'] = round(result['first_run_after_s'] - result['connect_s'], 2)
    return result


def campaign(backend: str, address: str, runs: int, out: Path) -> dict:
    """Time one end-to-end campaign of `runs` maze runs on one backend."""
    args = [sys.executable, '-m', 'mixcvar_ros.experiments', 'maze', '--methods', 'mix',
            'cvar_pg', '--seeds', str(runs // 2), *CAMPAIGN, '--no-tensorboard',
            '--out', str(out / f'campaign-{backend.replace(" --", "-")}'), '--domain-base', '160']
    ray = ['--backend', 'ray', '--address', address]
    args += {'local': ['--jobs', '2'], 'ray': ray, 'ray --no-shared-fs': [*ray, '--no-shared-fs'],
             }[backend]
    start = time.monotonic()
    result = subprocess.run(args, cwd=REPO, capture_output=True, text=True)
    wall = time.monotonic() - start
    if result.returncode != 0:
        raise RuntimeError(f'{backend} campaign failed:\n{result.stdout[-2000:]}'
                           f'{result.stderr[-2000:]}')
    from mixcvar_ros.experiments.runner import read_record
    walls = [read_record(p.parent).wall_time_s
             for p in (out / f'campaign-{backend.replace(" --", "-")}').glob('*/run.json')]
    return {'backend': backend, 'runs': len(walls), 'campaign_wall_s': round(wall, 1),
            'run_wall_s_median': round(sorted(walls)[len(walls) // 2], 1)}


def inside(args) -> int:
    """Measure inside the cluster's namespace; print the results as JSON."""
    results = {'overhead': [overhead(b, args.address, args.short, args.out)
                            for b in ('local', 'ray')],
               'campaign': [campaign(b, args.address, args.runs, args.out)
                            for b in ('local', 'ray', 'ray --no-shared-fs') if args.runs]}
    print(json.dumps(results))
    return 0


def main() -> int:
    """Start the simulated cluster, measure inside its namespace, print the table."""
    cli = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    cli.add_argument('--short', type=int, default=8, help='1-update runs per backend')
    cli.add_argument('--runs', type=int, default=8, help='runs of the timed campaign')
    cli.add_argument('--out', type=Path, default=REPO / 'runs' / 'campaign_overhead')
    cli.add_argument('--inside', action='store_true', help=argparse.SUPPRESS)
    cli.add_argument('--address', default=None, help=argparse.SUPPRESS)
    args = cli.parse_args()
    args.out = args.out.absolute()
    if args.inside:
        return inside(args)
    from ray_cluster import namespace_problem, SimulatedCluster

    problem = namespace_problem()
    if problem:
        sys.exit(f'campaign_overhead: {problem}')
    if args.out.exists() and any(args.out.iterdir()):
        sys.exit(f'campaign_overhead: {args.out} is not empty')
    started = time.monotonic()
    cluster = SimulatedCluster(workers=2, cpus=1.0, env=dict(os.environ, PYTHONPATH=str(REPO)))
    startup = time.monotonic() - started
    try:
        result = subprocess.run(cluster.inside([sys.executable, __file__, '--inside',
                                                '--address', cluster.address, '--short',
                                                str(args.short), '--runs', str(args.runs),
                                                '--out', str(args.out)]),
                                cwd=REPO, env=cluster.env, capture_output=True, text=True)
    finally:
        cluster.close()
    if result.returncode != 0:
        sys.exit(f'campaign_overhead failed:\n{result.stdout[-3000:]}{result.stderr[-3000:]}')
    data = json.loads(result.stdout.strip().splitlines()[-1])
    data['cluster_startup_s'] = round(startup, 1)
    data['load_average'] = os.getloadavg()
    (args.out / 'campaign_overhead.json').write_text(json.dumps(data, indent=1))
    print('| backend | 1-update runs | their own wall (s) | phase wall (s) '
          '| overhead per run (s) | first run starts after (s) | median gap between runs (s) |'
          '\n|---|---|---|---|---|---|---|')
    for r in data['overhead']:
        print(f'| {r["backend"]} | {r["runs"]} | {r["runs_own_wall_s"]} | {r["phase_wall_s"]} '
              f'| {r["overhead_per_run_s"]} | {r["first_run_after_s"]} | {r["median_gap_s"]} |')
    print('\n| backend | runs | campaign wall (s) | median run wall (s) |\n|---|---|---|---|')
    for r in data['campaign']:
        print(f'| {r["backend"]} | {r["runs"]} | {r["campaign_wall_s"]} '
              f'| {r["run_wall_s_median"]} |')
    ray_connect = data['overhead'][1]['connect_s']
    print(f'\ncluster start {data["cluster_startup_s"]} s, driver connect {ray_connect} s, '
          f'load average {", ".join(f"{v:.1f}" for v in data["load_average"])}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
