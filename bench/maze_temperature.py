"""MIX on the maze for a few pi_neutral temperatures and seeds (ROS-free, one process).

    PYTHONPATH=. .venv/bin/python bench/maze_temperature.py [--updates 600] [--seeds 3]

Prints, per (temperature, seed), the long-path rate averaged over the last 20 updates and the
episodes it took the batch rate to first reach 0.5 and 0.9.
"""

from __future__ import annotations

import argparse
import tempfile
import time

from mixcvar_ros.core.experiment import load_experiment
from mixcvar_ros.core.runs.local import LocalTrainer
from sim_bridge.hooks import ENV_HOOKS


def first_episode(rows: list[dict], threshold: float) -> int | None:
    """Return the episodes count at the first update whose rate reached threshold."""
    return next((r['episodes'] for r in rows if r['risk_averse_rate'] >= threshold), None)


def main() -> None:
    """Run the sweep and print one line per run."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--updates', type=int, default=600)
    parser.add_argument('--seeds', type=int, default=3)
    parser.add_argument('--temperatures', type=float, nargs='+', default=[0.05, 0.1, 0.2])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        for temperature in args.temperatures:
            for seed in range(args.seeds):
                cfg = load_experiment('maze', {'max_updates': args.updates, 'seed': seed,
                                               'neutral_temperature': temperature,
                                               'run_dir': f'{tmp}/T{temperature}-s{seed}'})
                trainer = LocalTrainer(cfg, ENV_HOOKS, log=lambda line: None)
                start = time.monotonic()
                rows = []
                while not trainer.done:
                    rows.append(trainer.step())
                trainer.metrics.close()
                trainer.env.close()
                final = sum(r['risk_averse_rate'] for r in rows[-20:]) / min(20, len(rows))
                print(f'T={temperature} seed={seed}: final long-path rate {final:.2f}, '
                      f'>=0.5 at {first_episode(rows, 0.5)} episodes, >=0.9 at '
                      f'{first_episode(rows, 0.9)} episodes, {time.monotonic() - start:.1f} s',
                      flush=True)


if __name__ == '__main__':
    main()
