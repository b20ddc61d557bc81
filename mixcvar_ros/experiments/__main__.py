"""`python -m mixcvar_ros.experiments <domain> --methods ... --seeds N`: reproduce a figure.

Runs every (method, seed) as its own `python -m mixcvar_ros learner` process (or, with
`--engine local`, the same training loop without ROS) with the domain's
params YAML (the appendix's hyperparameters) plus any `--set NAME=VALUE`, up to --jobs at a time
(default: the number of cores), each worker slot in its own ROS domain id, then aggregates:
<out>/<method>-seed<k>/ per run, <out>/aggregate/ with summary.md, summary.json, curves.csv
and the figures. Finished runs are skipped when the command is run again; unfinished ones
resume from their newest checkpoint (or restart, their attempt kept, when they have none).
`--aggregate-only` redraws from what is there; `--evaluate K` also rolls out each finished
run's final policy on K fresh episodes (aggregate/evaluation.md).
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.experiment import DOMAINS
from mixcvar_ros.core.process import exit_now, limit_torch_threads
from mixcvar_ros.experiments.aggregate import aggregate
from mixcvar_ros.experiments.evaluate import EVALUATION_SEED, evaluate
from mixcvar_ros.experiments.runner import ENGINES, METHODS, Runner, parse_overrides, plan


def default_domain_base() -> int:
    """Return the first ROS domain id of the workers: one above this shell's, else 101."""
    current = os.environ.get('ROS_DOMAIN_ID', '')
    return int(current) + 1 if current.isdigit() else 101


def parser() -> argparse.ArgumentParser:
    """Return the command-line parser."""
    p = argparse.ArgumentParser(prog='python -m mixcvar_ros.experiments',
                                description=__doc__.split('\n\n', 1)[1],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument('domain', choices=tuple(DOMAINS), help='the paper domain')
    p.add_argument('--methods', nargs='+', default=list(METHODS[:3]), choices=METHODS,
                   help='learners to run: episodic mix cvar_pg reinforce (the default), '
                   'off-policy sac drl_mkv drl_lim (their budget: the paper\'s env steps)')
    p.add_argument('--seeds', type=int, default=10, help='seeds 0..N-1 (default 10)')
    p.add_argument('--first-seed', type=int, default=0, help='first seed (default 0)')
    p.add_argument('--jobs', type=int, default=os.cpu_count() or 1,
                   help='learner processes at a time (default: the number of cores)')
    p.add_argument('--out', type=Path, default=None,
                   help='experiment directory (default: runs/experiments/<domain>)')
    p.add_argument('--set', dest='overrides', action='append', default=[],
                   metavar='NAME=VALUE', help='override a parameter of every run '
                   '(e.g. max_updates=100); recorded in each run.json')
    p.add_argument('--no-tensorboard', action='store_true',
                   help='do not write TensorBoard event files (default: each run writes '
                   '<run>/tb, so `tensorboard --logdir <out>` compares them)')
    p.add_argument('--engine', choices=ENGINES, default='graph',
                   help='graph: each run is the learner node hosting the others (default); '
                   'local: the same training loop without ROS (see docs/results.md)')
    p.add_argument('--domain-base', type=int, default=None,
                   help='ROS domain id of worker slot 0; slot k uses base + k '
                   '(default: $ROS_DOMAIN_ID + 1, or 101)')
    p.add_argument('--progress-every', type=float, default=None,
                   help='seconds between progress reports (default: a live progress bar on a '
                   'terminal, redrawn every 0.5 s; else a line every 10 s)')
    p.add_argument('--smooth', type=int, default=10,
                   help='moving-average window of the curves, in updates (default 10)')
    p.add_argument('--final-window', type=int, default=10,
                   help='updates averaged for the summary\'s final values (default 10)')
    p.add_argument('--x-axis', choices=('split', 'env_steps'), default='split',
                   help='split: episodic methods against training episodes, off-policy ones '
                   'against env steps (the paper\'s two panels; default); env_steps: all '
                   'against env steps')
    p.add_argument('--aggregate-only', action='store_true',
                   help='do not start runs; aggregate the finished ones')
    p.add_argument('--evaluate', type=int, default=0, metavar='K',
                   help='also roll out each finished run\'s final policy on K fresh '
                   'episodes: how episodes end, e.g. LunarLander landings by side '
                   '(aggregate/evaluation.md; default 0: off)')
    p.add_argument('--evaluation-seed', type=int, default=EVALUATION_SEED,
                   help=f'seed of the evaluation episodes (default {EVALUATION_SEED})')
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the experiment, then aggregate; exit 1 if any run failed, 2 on bad arguments."""
    cli = parser()
    args = cli.parse_args(argv)
    out = args.out or Path('runs') / 'experiments' / args.domain
    try:
        overrides = parse_overrides(args.overrides)
    except CoreInputError as exc:
        cli.error(str(exc))             # usage and the reason, exit 2, before any run
    try:
        limit_torch_threads()       # the figures' rollouts, as in every run's process
        if args.seeds < 1 or args.first_seed < 0:
            raise CoreInputError('--seeds must be >= 1 and --first-seed >= 0')
        if args.evaluate < 0 or args.evaluation_seed < 0:
            raise CoreInputError('--evaluate and --evaluation-seed must be >= 0')
        specs = plan(args.domain, args.methods,
                     list(range(args.first_seed, args.first_seed + args.seeds)), out,
                     overrides, args.engine, not args.no_tensorboard)
        runner = Runner(specs, args.jobs, args.domain_base if args.domain_base is not None
                        else default_domain_base(), progress_every=args.progress_every)
    except (CoreInputError, ValueError) as exc:
        sys.stderr.write(f'experiments: {exc}\n')
        return 2
    counts = {'failed': 0, 'interrupted': 0}
    if not args.aggregate_only:
        print(f'{args.domain}: {len(specs)} runs ({", ".join(args.methods)} x {args.seeds} '
              f'seeds, engine {args.engine}), {runner.jobs} at a time -> {out}', flush=True)
        counts = runner.run()
        print(f'runs: {counts}', flush=True)
    summaries = aggregate(specs, out / 'aggregate', args.smooth, args.final_window,
                          args.x_axis)
    if summaries:
        print((out / 'aggregate' / 'summary.md').read_text())
        print(f'aggregate: {(out / "aggregate").resolve()}')
    else:
        print('no finished runs to aggregate')
    if args.evaluate and evaluate(specs, args.evaluate, out / 'aggregate',
                                  args.evaluation_seed):
        print((out / 'aggregate' / 'evaluation.md').read_text())
    return 1 if counts['failed'] or counts['interrupted'] else 0


if __name__ == '__main__':
    exit_now(main())      # the teardown with torch loaded costs ~1 s
