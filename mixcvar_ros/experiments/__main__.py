"""`python -m mixcvar_ros.experiments <domain> --methods ... --seeds N`: reproduce a figure.

Runs every (method, seed, grid point) as its own learner process, --jobs at a time or on a Ray
cluster (--backend ray), skips done runs and resumes the rest, then aggregates into
<out>/aggregate/. README ("Reproducing the paper's experiments") and docs/cluster.md describe
every option.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.core.experiment import DOMAINS
from mixcvar_ros.core.process import exit_now, limit_torch_threads
from mixcvar_ros.experiments.aggregate import aggregate_campaign
from mixcvar_ros.experiments.evaluate import EVALUATION_SEED, evaluate, evaluate_one
from mixcvar_ros.experiments.grid import grid_points, parse_grid, parse_overrides, point_label
from mixcvar_ros.experiments.keep import DataKeeper
from mixcvar_ros.experiments.runner import ENGINES, LINES_EVERY_S, METHODS, Runner, plan
from mixcvar_ros.experiments.selection import parse_criterion, select, selection_table

BACKENDS = ('local', 'ray')
# Options that only the Ray backend reads, with their defaults (refused on the local pool).
RAY_ONLY = {'address': None, 'cpus_per_run': 1.0, 'gpus_per_run': 0.0, 'no_shared_fs': False,
            'collect_bags': False, 'retries': 3, 'ship_project': False}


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
    p.add_argument('--jobs', type=int, default=None,
                   help='learner processes at a time on the local backend (default: the '
                   'number of cores)')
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
                   help='the lowest ROS domain id a run may take: each run leases the lowest '
                   'id in base..232 that no other run on this host holds (both backends; '
                   'default: $ROS_DOMAIN_ID + 1, or 101)')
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
    p.add_argument('--keep-data', type=Path, default=None, metavar='DIR',
                   help='as each run finishes, copy its small outputs (run.json, '
                        'evaluation.json, metrics.csv and eval.csv gzipped; no bags or '
                        'checkpoints) to the same place under DIR; --out DIR '
                        '--aggregate-only then rebuilds the tables from them')
    p.add_argument('--commit-data', action='store_true',
                   help='with --keep-data: git-commit each run\'s kept files as they are '
                        'written, so they survive a lost machine')
    grid = p.add_argument_group('grids (the paper\'s protocol: a grid, then seeds at the choice)')
    grid.add_argument('--grid', action='append', default=[], metavar='NAME=V1,V2,...',
                      help='run every value of a learner parameter (repeatable: the cross '
                      'product); runs go to <out>/<NAME=V,...>/<method>-seed<k>')
    grid.add_argument('--select', default=None, metavar='METRIC[:final|:auc]',
                      help='choose each method\'s grid point by the mean over its seeds of '
                      'METRIC (cvar_return, mean_return, risk_averse_rate, final_x; higher is '
                      'better) over the last --final-window updates (final, the default) or '
                      'every update (auc); aggregate/selection.md')
    grid.add_argument('--then-seeds', type=int, default=0, metavar='K',
                      help='then run K further seeds at each method\'s chosen point '
                      '(aggregate/selected/)')
    cluster = p.add_argument_group('backends')
    cluster.add_argument('--backend', choices=BACKENDS, default='local',
                         help='local: a pool of --jobs processes on this machine (default); '
                         'ray: each run a task on a Ray cluster (docs/cluster.md)')
    cluster.add_argument('--address', default=None,
                         help='ray: the cluster to join (default: Ray\'s own rule, '
                         '$RAY_ADDRESS or a `ray start` on this machine, else a local Ray)')
    cluster.add_argument('--cpus-per-run', type=float, default=1.0,
                         help='ray: CPUs each run reserves (default 1)')
    cluster.add_argument('--gpus-per-run', type=float, default=0.0,
                         help='ray: GPUs each run reserves (default 0)')
    cluster.add_argument('--no-shared-fs', action='store_true',
                         help='ray: the workers do not see --out; each run\'s directory comes '
                         'back to this machine as an archive at every checkpoint and at its end')
    cluster.add_argument('--collect-bags', action='store_true',
                         help='ray with --no-shared-fs: bring finished runs\' bags back too')
    cluster.add_argument('--retries', type=int, default=3,
                         help='ray: times a run is retried when its node or worker dies '
                         '(default 3); it resumes from its newest checkpoint')
    cluster.add_argument('--ship-project', action='store_true',
                         help='ray: send this checkout\'s packages with the job (Ray '
                         'runtime_env py_modules) instead of using the workers\' installed ones')
    return p


def make_runner(args, out: Path, on_done=None):
    """Return a function that runs specs on the chosen backend and returns the counts."""
    domain_base = (args.domain_base if args.domain_base is not None
                   else default_domain_base())
    if args.backend == 'local':
        jobs = args.jobs if args.jobs is not None else os.cpu_count() or 1
        Runner([], jobs, domain_base)         # checks jobs and the domain ids at once
        return jobs, lambda specs: Runner(specs, jobs, domain_base,
                                          progress_every=args.progress_every,
                                          on_done=on_done).run()
    try:
        from mixcvar_ros.experiments.ray_backend import RayOptions, RayRunner
    except ImportError as exc:
        raise CoreInputError(f'--backend ray needs Ray: pip install mixcvar_ros[cluster] '
                             f'({exc})') from None
    runner = RayRunner(RayOptions(
        address=args.address, cpus_per_run=args.cpus_per_run, gpus_per_run=args.gpus_per_run,
        shared_fs=not args.no_shared_fs, collect_bags=args.collect_bags, retries=args.retries,
        ship_project=args.ship_project, domain_first=domain_base,
        progress_every=(args.progress_every if args.progress_every is not None
                        else LINES_EVERY_S)), out, on_done=on_done)
    return None, runner.run


def run_finished(args, keeper: DataKeeper | None):
    """Return what the runner calls as each run finishes: evaluate it (--evaluate), keep it."""
    if not args.evaluate and keeper is None:
        return None

    def finished(spec) -> None:
        if args.evaluate:
            # Now, while its weights are here: the evaluation is kept with the run's data, so a
            # machine lost before the campaign's end loses none (the end reuses it).
            try:
                evaluate_one(spec, args.evaluate, args.evaluation_seed)
            except Exception as exc:     # noqa: B902 - one run's evaluation must not end the pool
                print(f'evaluation of {spec.label} failed ({exc}); tried again at the end',
                      flush=True)
        if keeper is not None:
            keeper.keep(spec)
    return finished


def check_options(args) -> None:
    """Refuse option combinations that would be silently ignored."""
    if args.backend == 'local':
        given = [f'--{name.replace("_", "-")}' for name, default in RAY_ONLY.items()
                 if getattr(args, name) != default]
        if given:
            raise CoreInputError(f'{", ".join(given)}: only with --backend ray')
    elif args.jobs is not None:
        raise CoreInputError('--jobs is the local pool\'s; on Ray, runs take --cpus-per-run '
                             'each and the cluster\'s size sets how many run at once')
    if args.collect_bags and not args.no_shared_fs:
        raise CoreInputError('--collect-bags only with --no-shared-fs (on a shared '
                             'filesystem every bag stays in its run directory)')
    if args.commit_data and args.keep_data is None:
        raise CoreInputError('--commit-data needs --keep-data (the folder to commit)')
    if args.then_seeds < 0:
        raise CoreInputError('--then-seeds must be >= 0')
    if args.then_seeds and not args.select:
        raise CoreInputError('--then-seeds needs --select (which point to run them at)')
    if args.select and not args.grid:
        raise CoreInputError('--select needs --grid (the points to choose from)')


def then_phase(args, criterion, specs, out: Path, overrides, counts, run_phase, restore):
    """Select each method's point (with --select), then run the further seeds there.

    Return the selections, the further runs' specs and the methods left without a choice.
    """
    if criterion is None:
        return None, [], []
    selections = select(specs, criterion)
    print(selection_table(selections), flush=True)
    first_then = args.first_seed + args.seeds
    then = list(range(first_then, first_then + args.then_seeds))
    final_specs, unselected = [], []
    for method, chosen in selections.items():
        if chosen.chosen is None:
            unselected.append(method)
        elif then:
            final_specs += plan(args.domain, [method], then, out, overrides, args.engine,
                                not args.no_tensorboard, [tuple(chosen.chosen_values.items())])
    if final_specs and args.aggregate_only:
        restore(final_specs)
    elif final_specs and not counts['interrupted']:
        run_phase(final_specs, f'{args.then_seeds} further seeds at each chosen point')
    return selections, final_specs, unselected


def main(argv: list[str] | None = None) -> int:
    """Run the experiment, then aggregate; exit 1 if any run failed, 2 on bad arguments."""
    cli = parser()
    args = cli.parse_args(argv)
    out = args.out or Path('runs') / 'experiments' / args.domain
    try:
        overrides = parse_overrides(args.overrides)
        axes = parse_grid(args.grid, fixed=[name for name, _ in overrides])
        criterion = parse_criterion(args.select, args.final_window) if args.select else None
        check_options(args)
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
                     overrides, args.engine, not args.no_tensorboard, grid_points(axes))
        keeper = (DataKeeper(out, args.keep_data, args.commit_data)
                  if args.keep_data is not None else None)
        jobs, run_specs = make_runner(args, out, run_finished(args, keeper))
    except (CoreInputError, ValueError) as exc:
        sys.stderr.write(f'experiments: {exc}\n')
        return 2
    counts = {'done': 0, 'skipped': 0, 'failed': 0, 'interrupted': 0}

    def restore_phase(phase_specs) -> None:
        if keeper is None:
            return
        restored = [spec.label for spec in phase_specs if keeper.restore(spec)]
        if restored:
            print(f'{len(restored)} done runs restored from {args.keep_data} (their '
                  f'metrics, evaluation and run.json; no checkpoints or bags)', flush=True)

    def run_phase(phase_specs, what: str) -> None:
        at_once = f'{jobs} at a time' if jobs else f'backend {args.backend}'
        print(f'{args.domain}: {len(phase_specs)} runs ({what}, engine {args.engine}), '
              f'{at_once} -> {out}', flush=True)
        restore_phase(phase_specs)
        for spec in phase_specs if keeper is not None else ():
            keeper.keep(spec)           # done before: kept again (the same bytes)
        phase = run_specs(phase_specs)
        print(f'runs: {phase}', flush=True)
        for key, value in phase.items():
            counts[key] = counts.get(key, 0) + value

    grid_text = f' at {len(specs) // len(args.methods) // args.seeds} grid points' if axes else ''
    try:
        if args.aggregate_only:
            restore_phase(specs)        # from --keep-data into an --out that lacks them
        else:
            run_phase(specs, f'{", ".join(args.methods)} x {args.seeds} seeds{grid_text}')
        selections, final_specs, unselected = then_phase(args, criterion, specs, out, overrides,
                                                         counts, run_phase, restore_phase)
    except CoreInputError as exc:       # e.g. a cluster that cannot be joined
        sys.stderr.write(f'experiments: {exc}\n')
        return 2
    summaries = aggregate_campaign(specs, out / 'aggregate', args.smooth, args.final_window,
                                   args.x_axis, selections, final_specs)
    if summaries:
        print((out / 'aggregate' / 'summary.md').read_text())
        print(f'aggregate: {(out / "aggregate").resolve()}')
    else:
        print('no finished runs to aggregate')
    if args.evaluate:
        # One evaluation per grid point (beside its aggregate), and one of the further seeds.
        groups: dict[str, list] = {}
        for spec in specs:
            groups.setdefault(point_label(spec.point), []).append(spec)
        if final_specs:
            groups['selected'] = final_specs
        for label, group in groups.items():
            if evaluate(group, args.evaluate, out / 'aggregate' / label, args.evaluation_seed):
                print((out / 'aggregate' / label / 'evaluation.md').read_text())
            for spec in group if keeper is not None else ():
                keeper.keep(spec)           # now with its evaluation.json
    if unselected:
        print(f'no grid point chosen for {", ".join(unselected)} (aggregate/selection.md)')
    return 1 if counts['failed'] or counts['interrupted'] or unselected else 0


if __name__ == '__main__':
    exit_now(main())      # the teardown with torch loaded costs ~1 s
