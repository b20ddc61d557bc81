"""Measure env-steps/s of each risky environment, single and vectorised.

Usage::

    .venv/bin/python bench/env_speed.py                      # every env, B = 1, 16, 64
    .venv/bin/python bench/env_speed.py --envs mixcvar/RiskyAnt-v0 --backends loop gym_async

"single" is one ``gymnasium.make`` env in a plain loop; the vector rows use
``sim_bridge.vector.VectorEnv`` with each backend (``batched``: one object for all slots
where the domain has one, else the per-slot ``loop``). bench/physics_limit.py puts the
MuJoCo rows next to raw ``mj_step``. Actions are uniform random (drawn
before timing); a finished episode is reset at once, as the bridge node does, and resets
count in the time. Prints a Markdown table; the Driving Game's DrivingBatch has rows of
its own (random actions, and a lane-keeping follower: docs/environments.md).
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
import json
import os
import sys
import time

import gymnasium
from gymnasium import spaces
import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from sim_bridge.envs import ENV_IDS  # noqa: E402
from sim_bridge.envs.driving import DrivingBatch  # noqa: E402
from sim_bridge.vector import BACKENDS, VectorEnv  # noqa: E402


@dataclass
class Measurement:
    """One benchmark row: env, mode, batch size and the measured rate."""

    env_id: str
    mode: str
    batch: int
    steps_per_s: float


def random_actions(space: spaces.Space, count: int, batch: int | None,
                   rng: np.random.Generator) -> np.ndarray:
    """Draw ``count`` random (batches of) actions inside ``space``."""
    shape = (count,) if batch is None else (count, batch)
    if isinstance(space, spaces.Discrete):
        return rng.integers(space.start, space.start + space.n, size=shape)
    assert isinstance(space, spaces.Box)
    return rng.uniform(space.low, space.high, size=(*shape, *space.shape)).astype(space.dtype)


def bench_single(env_id: str, seconds: float, seed: int) -> float:
    """Return steps/s of one gymnasium.make env with random actions."""
    env = gymnasium.make(env_id)
    rng = np.random.default_rng(seed)
    actions = random_actions(env.action_space, 4096, None, rng)
    env.reset(seed=seed)
    steps = 0
    start = time.perf_counter()
    while True:
        _, _, terminated, truncated, _ = env.step(actions[steps % len(actions)])
        steps += 1
        if terminated or truncated:
            env.reset()
        if steps % 256 == 0:
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                break
    env.close()
    return steps / elapsed


def bench_vector(env_id: str, batch: int, backend: str, seconds: float, seed: int) -> float:
    """Return env-steps/s of a VectorEnv of ``batch`` slots with random actions."""
    vec = VectorEnv(env_id, batch, seed=seed, backend=backend)
    rng = np.random.default_rng(seed)
    actions = random_actions(vec.single_action_space, 256, batch, rng)
    vec.reset()
    steps = 0
    calls = 0
    start = time.perf_counter()
    while True:
        result = vec.step(actions[calls % len(actions)])
        calls += 1
        steps += int(result.stepped.sum())
        done = np.flatnonzero(result.terminated | result.truncated)
        if done.size:
            vec.reset(done.tolist())
        if calls % 16 == 0:
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                break
    vec.close()
    return steps / elapsed


def follower_actions(obs: np.ndarray) -> np.ndarray:
    """Return a simple follower's actions: keep the lane, brake when close, gas when far."""
    actions = np.full(len(obs), 2)
    lateral = 0.2 * obs[:, 3] + obs[:, 4]                 # mostly damp the heading
    actions[lateral > 0.5] = 3                            # drifting to +y: steer to -y
    actions[lateral < -0.5] = 1
    actions[(obs[:, 0] < -2.0) & (obs[:, 1] < 0.5)] = 4   # > 10 m behind, not closing: gas
    actions[(obs[:, 0] > -1.0) | (obs[:, 1] > 1.5)] = 0   # < 5 m behind or closing fast: brake
    return actions


def bench_driving_batch(batch: int, seconds: float, seed: int, policy: str) -> float:
    """Return env-steps/s of DrivingBatch (B games per call), finished games reset at once."""
    games = DrivingBatch(batch)
    rngs = [np.random.default_rng([seed, i]) for i in range(batch)]
    obs = games.reset(np.arange(batch), rngs)
    actions = random_actions(spaces.Discrete(5), 256, batch, np.random.default_rng(seed))
    steps = 0
    calls = 0
    start = time.perf_counter()
    while True:
        stepping = ~games.done
        action = actions[calls % len(actions)] if policy == 'random' else follower_actions(obs)
        obs, _, _, _ = games.step(action)
        calls += 1
        steps += int(stepping.sum())
        done = np.flatnonzero(games.done)
        if done.size:
            obs[done] = games.reset(done, [rngs[i] for i in done.tolist()])
        if calls % 16 == 0:
            elapsed = time.perf_counter() - start
            if elapsed >= seconds:
                break
    return steps / elapsed


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the table."""
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--envs', nargs='+', default=list(ENV_IDS))
    parser.add_argument('--batch-sizes', nargs='+', type=int, default=[1, 16, 64])
    parser.add_argument('--backends', nargs='+', default=list(BACKENDS), choices=BACKENDS)
    parser.add_argument('--seconds', type=float, default=2.0, help='time per measurement')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--repeats', type=int, default=1,
                        help='measure this many times and keep the best (less noise from '
                             'other load on the machine)')
    parser.add_argument('--driving-batch-sizes', nargs='*', type=int, default=[80],
                        help='B of the DrivingBatch rows (none: skip them)')
    parser.add_argument('--json', help='also write the measurements to this JSON file')
    args = parser.parse_args(argv)
    import sim_bridge.envs  # noqa: F401  (registers the ids)

    rows: list[Measurement] = []
    print(f'# env_speed: {os.cpu_count()} CPUs, best of {args.repeats} x {args.seconds} s, '
          f'load average before: {os.getloadavg()[0]:.2f}', flush=True)
    header = ['env', 'single'] + [f'{b} B={n}' for b in args.backends for n in args.batch_sizes]
    print('| ' + ' | '.join(header) + ' |', flush=True)
    print('|' + '---|' * len(header), flush=True)
    for env_id in args.envs:
        cells = [env_id.split('/')[-1]]
        rate = max(bench_single(env_id, args.seconds, args.seed) for _ in range(args.repeats))
        rows.append(Measurement(env_id, 'single', 1, rate))
        cells.append(f'{rate:,.0f}')
        for backend in args.backends:
            for batch in args.batch_sizes:
                rate = max(bench_vector(env_id, batch, backend, args.seconds, args.seed)
                           for _ in range(args.repeats))
                rows.append(Measurement(env_id, backend, batch, rate))
                cells.append(f'{rate:,.0f}')
        print('| ' + ' | '.join(cells) + ' |', flush=True)
    if args.driving_batch_sizes:
        print('\n| DrivingBatch (numpy core) | ' + ' | '.join(
            f'{p} B={n}' for p in ('random', 'follower') for n in args.driving_batch_sizes)
              + ' |', flush=True)
        print('|' + '---|' * (1 + 2 * len(args.driving_batch_sizes)), flush=True)
        cells = ['DrivingGame-v0']
        for policy in ('random', 'follower'):
            for batch in args.driving_batch_sizes:
                rate = max(bench_driving_batch(batch, args.seconds, args.seed, policy)
                           for _ in range(args.repeats))
                rows.append(Measurement('mixcvar/DrivingGame-v0', f'batch_{policy}', batch,
                                        rate))
                cells.append(f'{rate:,.0f}')
        print('| ' + ' | '.join(cells) + ' |', flush=True)
    print(f'# load average after: {os.getloadavg()[0]:.2f}', flush=True)
    if args.json:
        with open(args.json, 'w', encoding='utf-8') as stream:
            json.dump([dataclasses.asdict(row) for row in rows], stream, indent=1)
    return 0


if __name__ == '__main__':
    sys.exit(main())
