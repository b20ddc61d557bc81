"""`python -m mixcvar_ros.experiments.local NAME:=VALUE ...`: one run without ROS.

The experiment runner's `--engine local`: the same TrainingRun as the learner node (the same
update, metrics.csv, checkpoints and plots), with episodes collected in this process by
core.data.collect.EpisodeCollector and IQL trained in this process
(core.runs.local.LocalTrainer) instead of by the sim_bridge / policy / rollout / iql nodes.
Nothing is recorded to MCAP.
Values are parsed as YAML, as `-p NAME:=VALUE` is by ROS. SIGINT / SIGTERM stop after the
current update and still write the checkpoints. `resume:=true` continues the run in run_dir
from its last checkpoint (a run_dir that holds a run is refused without it);
`tensorboard:=true` also writes TensorBoard event files to run_dir/tb.
"""

from __future__ import annotations

import signal
import sys

import yaml

from mixcvar_ros.core.errors import CheckpointError, CoreInputError
from mixcvar_ros.core.experiment import load_experiment, parse_value
from mixcvar_ros.core.process import exit_now, limit_torch_threads


def parse_assignments(argv: list[str]) -> dict[str, object]:
    """Parse NAME:=VALUE arguments into a dict of typed values."""
    values: dict[str, object] = {}
    for item in argv:
        name, sep, text = item.partition(':=')
        if not sep or not name:
            raise CoreInputError(f'expected NAME:=VALUE, got {item!r}')
        try:
            values[name] = parse_value(text)
        except yaml.YAMLError as exc:
            raise CoreInputError(f'{name}: cannot parse {text!r}: {exc}') from None
    return values


def main(argv: list[str] | None = None) -> int:
    """Train one run to max_updates (or until a signal); 2 on bad arguments."""
    from mixcvar_ros.core.runs.local import LocalTrainer
    from sim_bridge.hooks import ENV_HOOKS

    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ('-h', '--help') for a in argv):
        sys.stdout.write(__doc__)
        return 0
    try:
        limit_torch_threads()       # as every node does: the same work on the same threads
        values = parse_assignments(argv)
        experiment = str(values.pop('experiment', 'maze'))
        resume = bool(values.pop('resume', False))
        tensorboard = bool(values.pop('tensorboard', False))
        trainer = LocalTrainer(load_experiment(experiment, values), ENV_HOOKS,
                               log=lambda line: print(line, flush=True), resume=resume,
                               tensorboard=tensorboard)
    except (CoreInputError, CheckpointError, ValueError) as exc:
        sys.stderr.write(f'local: {exc}\n')
        return 2
    stop = []

    def on_signal(signum, frame) -> None:
        stop.append(signum)     # a second signal: the OS ends the process at once
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_DFL)
    previous = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            while not trainer.done and not stop:
                trainer.step()
                print(trainer.progress_line(), flush=True)
        finally:
            run_dir = trainer.finish()      # the run's state first, then the plots
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    print(f'{"stopped by signal" if stop else "budget reached"} after {trainer.updates} '
          f'updates\nrun directory: {run_dir.resolve()}', flush=True)
    return 0


if __name__ == '__main__':
    exit_now(main())      # the teardown with torch loaded costs ~1 s
