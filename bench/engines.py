"""The node graph next to the in-process loop: training env steps/s and time outside training.

Each row runs the command a user runs: the learner (`python -m mixcvar_ros learner`, every
node hosted in one process) and the ROS-free local engine (`python -m
mixcvar_ros.experiments.local`), on the same experiment, seed and budget. Rows of one domain
alternate engines; the verdict is the median ratio over rounds. --runner also times the
experiment runner outside training; --before DIR also runs the graph from an older checkout;
--sharding compares `shards:=K` with one process, --turns the in-process delivery turn lengths.

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python bench/engines.py --rounds 3 \
        --domain 150 --out engines.json

Results and how to read them: docs/performance.md ("Fifth round").
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from mixcvar_ros.core.process import ros_child_environment  # noqa: E402
from mixcvar_ros.nodes.bus import TURN_ENV  # noqa: E402

# Budgets per domain: the maze's default run, and fixed budgets for the MuJoCo domains.
BUDGETS = {
    'maze': {},
    'inverted_pendulum': {'max_updates': '200'},
    'half_cheetah': {'max_updates': '8'},
}
COMPARED = ('episodes', 'env_steps', 'mean_return', 'cvar_return', 'risk_averse_rate')
# Sharded stepping (sim_bridge -p shards:=K) against one process, graph engine, B = 16.
SHARDING = {
    'ant': {'num_envs': '16', 'batch_size': '16', 'max_updates': '3', 'iql_every': '100000'},
    'half_cheetah': {'num_envs': '16', 'batch_size': '16', 'max_updates': '6',
                     'iql_every': '100000'},
}


def steal_jiffies() -> tuple[int, int]:
    """Return (steal, total) CPU jiffies from /proc/stat (0, 1 where it is unreadable)."""
    try:
        fields = [int(v) for v in Path('/proc/stat').read_text().split('\n')[0].split()[1:]]
    except (OSError, ValueError):
        return 0, 1
    return (fields[7] if len(fields) > 7 else 0), sum(fields)


def command(engine: str, domain: str, run_dir: Path, extra: dict[str, str]) -> list[str]:
    """Return the user's command line for one engine."""
    params = {'experiment': domain, 'run_dir': str(run_dir), 'tensorboard': 'false', **extra}
    if engine == 'local':
        return [sys.executable, '-m', 'mixcvar_ros.experiments.local',
                *(f'{k}:={v}' for k, v in params.items())]
    args = [sys.executable, '-m', 'mixcvar_ros', 'learner', '--ros-args']
    for k, v in params.items():
        args += ['-p', f'{k}:={v}']
    return args


def run_row(engine: str, domain: str, run_dir: Path, extra: dict[str, str],
            env: dict[str, str], timeout: float, tree: Path | None = None) -> dict:
    """Run one engine once (from another checkout's sources if tree); return its rates."""
    steal0, total0 = steal_jiffies()
    started = time.perf_counter()
    done = subprocess.run(command(engine, domain, run_dir, extra), env=env, timeout=timeout,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          cwd=tree)
    wall = time.perf_counter() - started
    steal1, total1 = steal_jiffies()
    if done.returncode != 0:
        raise RuntimeError(f'{engine} {domain} exited {done.returncode}:\n{done.stdout[-3000:]}')
    with open(run_dir / 'metrics.csv', newline='') as f:
        last = list(csv.DictReader(f))[-1]
    train = float(last['wall_time_s'])
    return {'engine': engine, 'domain': domain, 'wall_s': wall, 'train_s': train,
            'outside_s': wall - train, 'env_steps': int(last['env_steps']),
            'steps_per_s': int(last['env_steps']) / train,
            'steal_pct': 100.0 * (steal1 - steal0) / max(total1 - total0, 1),
            'last': {k: last[k] for k in COMPARED}}


def runner_row(engine: str, work: Path, env: dict[str, str], domain_id: int,
               timeout: float) -> dict:
    """Run the experiment runner for one maze run; return its time outside training."""
    out = Path(tempfile.mkdtemp(prefix=f'runner-{engine}-', dir=work))
    started = time.perf_counter()
    done = subprocess.run([sys.executable, '-m', 'mixcvar_ros.experiments', 'maze',
                           '--methods', 'mix', '--seeds', '1', '--engine', engine,
                           '--out', str(out), '--domain-base', str(domain_id)],
                          env=env, timeout=timeout, stdout=subprocess.PIPE,
                          stderr=subprocess.STDOUT, text=True)
    wall = time.perf_counter() - started
    if done.returncode != 0:
        raise RuntimeError(f'runner {engine} exited {done.returncode}:\n{done.stdout[-3000:]}')
    metrics = next(out.glob('*/metrics.csv'))
    with open(metrics, newline='') as f:
        train = float(list(csv.DictReader(f))[-1]['wall_time_s'])
    return {'engine': engine, 'wall_s': wall, 'train_s': train, 'outside_s': wall - train}


def sharding(domains: list[str], args: argparse.Namespace, work: Path,
             env: dict[str, str]) -> int:
    """Run the graph with shards:=1 and shards:=K in turn; print the ratios."""
    rows = []
    for domain in domains:
        for k in range(args.rounds):
            order = (1, args.shards) if k % 2 == 0 else (args.shards, 1)
            for shards in order:
                run_dir = work / f'{domain}-shards{shards}-{k}'
                row = run_row('graph', domain, run_dir,
                              {**SHARDING[domain], 'shards': str(shards)}, env, args.timeout)
                row.update(round=k, shards=shards)
                rows.append(row)
                print(f'{domain:13s} round {k} shards {shards}: {row["steps_per_s"]:8,.0f} env '
                      f'steps/s, steal {row["steal_pct"]:.0f}%  {row["last"]}', flush=True)
    print(f'\n| domain, B = 16 | shards 1 | shards {args.shards} | ratio (median of rounds) '
          f'| rounds |')
    print('|---|---|---|---|---|')
    ratios = {}
    for domain in domains:
        by = {(r['round'], r['shards']): r['steps_per_s'] for r in rows
              if r['domain'] == domain}
        each = [by[(k, args.shards)] / by[(k, 1)] for k in range(args.rounds)]
        ratios[domain] = statistics.median(each)
        one = statistics.median(by[(k, 1)] for k in range(args.rounds))
        many = statistics.median(by[(k, args.shards)] for k in range(args.rounds))
        print(f'| {domain} | {one:,.0f} | {many:,.0f} | **{ratios[domain]:.2f}x** | '
              f'{", ".join(f"{x:.2f}" for x in each)} |')
    if args.out:
        args.out.write_text(json.dumps({'rows': rows, 'ratios': ratios}, indent=1))
    return 0


def turns(domains: list[str], args: argparse.Namespace, work: Path,
          env: dict[str, str], extra: dict[str, str]) -> int:
    """Run the graph at each delivery turn length (MIXCVAR_BUS_TURN_S) in rotating order."""
    rows = []
    for domain in domains:
        for k in range(args.rounds):
            shift = k % len(args.turns)
            for turn in args.turns[shift:] + args.turns[:shift]:
                run_dir = work / f'{domain}-turn{turn}-{k}'
                row = run_row('graph', domain, run_dir, {**BUDGETS[domain], **extra},
                              {**env, TURN_ENV: str(turn)}, args.timeout)
                row.update(round=k, turn_s=turn)
                rows.append(row)
                print(f'{domain:13s} round {k} turn {turn:5.3f} s: {row["steps_per_s"]:8,.0f} '
                      f'env steps/s, steal {row["steal_pct"]:.0f}%  {row["last"]}', flush=True)
    print('\n| domain | ' + ' | '.join(f'turn {t} s' for t in args.turns)
          + ' | each / the first, per round |')
    print('|---|' + '---|' * (len(args.turns) + 1))
    for domain in domains:
        by = {(r['round'], r['turn_s']): r['steps_per_s'] for r in rows if r['domain'] == domain}
        med = [statistics.median(by[(k, t)] for k in range(args.rounds)) for t in args.turns]
        ratios = '; '.join(', '.join(f'{by[(k, t)] / by[(k, args.turns[0])]:.2f}'
                                     for k in range(args.rounds)) for t in args.turns[1:])
        print(f'| {domain} | ' + ' | '.join(f'{m:,.0f}' for m in med) + f' | {ratios} |')
    if args.out:
        args.out.write_text(json.dumps({'rows': rows}, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    """Run the rounds, print the table and the verdicts."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--domains', nargs='+', default=list(BUDGETS), choices=list(BUDGETS))
    p.add_argument('--rounds', type=int, default=3, help='rounds per domain (default 3)')
    p.add_argument('--set', nargs='*', default=[], metavar='NAME:=VALUE',
                   help='extra parameters for both engines (e.g. max_updates:=100)')
    p.add_argument('--sharding', nargs='*', default=None, choices=list(SHARDING),
                   help='instead: the graph with sim_bridge shards:=K against shards:=1 on '
                        'these domains (default both) at B = 16')
    p.add_argument('--shards', type=int, default=2, help='K for --sharding (default 2)')
    p.add_argument('--turns', nargs='+', type=float, default=None, metavar='SECONDS',
                   help='compare the graph at these delivery turn lengths (the first is the '
                        'reference), on --domains')
    p.add_argument('--before', type=Path, default=None, metavar='DIR',
                   help='also run the graph from this checkout (e.g. a clone of an older '
                        'commit) in each round, for before/after ratios')
    p.add_argument('--runner', action='store_true',
                   help='also time the experiment runner outside training, per engine')
    p.add_argument('--domain', type=int, default=150, help='ROS_DOMAIN_ID of the graph rows')
    p.add_argument('--timeout', type=float, default=900.0, help='seconds per row')
    p.add_argument('--work', type=Path, default=None, help='keep run directories here')
    p.add_argument('--out', type=Path, default=None, help='write every row as JSON')
    args = p.parse_args(argv)
    extra = dict(item.split(':=', 1) for item in args.set)
    env = ros_child_environment(args.domain)
    work = args.work or Path(tempfile.mkdtemp(prefix='engines-'))
    if args.sharding is not None:
        return sharding(args.sharding or list(SHARDING), args, work, env)
    if args.turns:
        return turns(args.domains, args, work, env, extra)
    rows, runner = [], []
    for domain in args.domains:
        for k in range(args.rounds):
            order = ('graph', 'local') if k % 2 == 0 else ('local', 'graph')
            if args.before:
                order = ('before', *order) if k % 2 == 0 else (*order, 'before')
            for engine in order:
                run_dir = (work / f'{domain}-{engine}-{k}').resolve()
                row = run_row('graph' if engine == 'before' else engine, domain, run_dir,
                              {**BUDGETS[domain], **extra}, env, args.timeout,
                              args.before.resolve() if engine == 'before' else None)
                row['engine'], row['round'] = engine, k
                rows.append(row)
                print(f'{domain:18s} round {k} {engine:5s}: {row["steps_per_s"]:9,.0f} env '
                      f'steps/s, train {row["train_s"]:6.2f} s, outside {row["outside_s"]:5.2f} '
                      f's, steal {row["steal_pct"]:.0f}%  {row["last"]}', flush=True)
    if args.runner:
        for k, engine in enumerate(('graph', 'local')):
            runner.append(runner_row(engine, work, env, args.domain + 1 + k, args.timeout))
            print(f'runner {engine}: {runner[-1]}', flush=True)
    print('\n| domain | graph env steps/s | local env steps/s | graph / local (median of rounds) '
          '| rounds | outside training, graph / local (s) |')
    print('|---|---|---|---|---|---|')
    verdicts = {}
    for domain in args.domains:
        mine = [r for r in rows if r['domain'] == domain]
        graph = {r['round']: r for r in mine if r['engine'] == 'graph'}
        local = {r['round']: r for r in mine if r['engine'] == 'local'}
        ratios = [graph[k]['steps_per_s'] / local[k]['steps_per_s'] for k in graph]
        verdicts[domain] = statistics.median(ratios)
        med = {e: statistics.median(r['steps_per_s'] for r in d.values())
               for e, d in (('graph', graph), ('local', local))}
        outside = {e: statistics.median(r['outside_s'] for r in d.values())
                   for e, d in (('graph', graph), ('local', local))}
        print(f'| {domain} | {med["graph"]:,.0f} | {med["local"]:,.0f} | '
              f'**{verdicts[domain]:.2f}x** | {", ".join(f"{x:.2f}" for x in ratios)} | '
              f'{outside["graph"]:.1f} / {outside["local"]:.1f} |')
    for domain, ratio in verdicts.items():
        print(f'target graph >= 0.8x local on {domain}: {ratio:.2f}x '
              f'{"met" if ratio >= 0.8 else "NOT met"}')
    for domain in args.domains if args.before else ():
        pairs = [(r['train_s'], b['train_s']) for r in rows for b in rows
                 if r['domain'] == b['domain'] == domain and r['round'] == b['round']
                 and r['engine'] == 'graph' and b['engine'] == 'before']
        print(f'{domain}: graph training s, now / before, per round: '
              + ', '.join(f'{a:.2f} / {b:.2f}' for a, b in pairs)
              + f'; median ratio before / now {statistics.median(b / a for a, b in pairs):.3f}')
    if args.out:
        args.out.write_text(json.dumps({'rows': rows, 'runner': runner,
                                        'ratios': verdicts}, indent=1))
    return 0


if __name__ == '__main__':
    sys.exit(main())
