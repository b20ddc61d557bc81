"""The env layer next to the physics: raw mj_step, per-slot gym VectorEnv, batched VectorEnv.

For each MuJoCo domain and one batch size B, in one process pinned to one core, rounds of
three measurements in rotating order (so that load drifts hit all alike):

- raw: B MjData of the env's model in a plain Python loop, ``mj_step(nstep=frame_skip)``
  per slot with random controls (each slot restarted at the env's horizon); Ant also has
  raw+post, raw with the ``mj_rnePostConstraint`` its contact forces need (the v5 env and
  the batched slots call it after every step);
- gym: ``VectorEnv(backend='loop')``, one gymnasium env per slot;
- batched: ``VectorEnv()`` (the default backend: sim_bridge.envs.mujoco_batch).

The VectorEnv rows step random actions of the space's dtype and reset a finished slot at
once (resets count). --rollout adds mujoco.rollout's physics (one env step per call, 1 and
2 threads) for the choice of the batched physics loop. docs/performance.md has the results.

    .venv/bin/python bench/physics_limit.py --rounds 3 --seconds 3 --json physics.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')       # one core: no BLAS threads either
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

import sim_bridge.envs as envs  # noqa: E402
from sim_bridge.vector import VectorEnv  # noqa: E402

DOMAINS = {'half_cheetah': envs.HALF_CHEETAH_ID, 'ant': envs.ANT_ID,
           'inverted_pendulum': envs.INVERTED_PENDULUM_ID}
KINDS = ('raw', 'gym', 'batched')


def steal_jiffies() -> tuple[int, int]:
    """Return (steal, total) CPU jiffies from /proc/stat (0, 1 where it is unreadable)."""
    try:
        fields = [int(v) for v in Path('/proc/stat').read_text().split('\n')[0].split()[1:]]
    except (OSError, ValueError):
        return 0, 1
    return (fields[7] if len(fields) > 7 else 0), sum(fields)


def timed(step: Callable[[int], int], seconds: float) -> tuple[float, float]:
    """Call step(call) for ``seconds``; return env steps per wall second and per CPU second.

    The CPU rate (the process's CPU time, all its threads) is what load from other
    processes changes least.
    """
    steps, calls = 0, 0
    start, cpu = time.perf_counter(), time.process_time()
    while True:
        steps += step(calls)
        calls += 1
        if calls % 8 == 0 and time.perf_counter() - start >= seconds:
            return (steps / (time.perf_counter() - start), steps / (time.process_time() - cpu))


def raw_stepper(env_id: str, batch: int, seed: int, post: bool = False
                ) -> Callable[[int], int]:
    """Return a step function of B MjData in a plain loop: set ctrl, mj_step x frame_skip.

    ``post``: also mj_rnePostConstraint after each slot's step.
    """
    env = envs.make(env_id).unwrapped
    model, frame_skip, horizon = env.model, int(env.inner.frame_skip), env.horizon
    datas = [mujoco.MjData(model) for _ in range(batch)]
    rng = np.random.default_rng(seed)
    space = env.action_space
    actions = rng.uniform(space.low, space.high, (256, batch, *space.shape))
    env.close()

    def step(call: int) -> int:
        if call % horizon == 0:                 # an episode's restart, as the envs have
            for data in datas:
                mujoco.mj_resetData(model, data)
                mujoco.mj_forward(model, data)
        for data, ctrl in zip(datas, actions[call % 256]):
            data.ctrl[:] = ctrl
            mujoco.mj_step(model, data, frame_skip)
            if post:
                mujoco.mj_rnePostConstraint(model, data)
        return batch
    return step


def vector_stepper(env_id: str, batch: int, seed: int, backend: str
                   ) -> tuple[VectorEnv, Callable[[int], int]]:
    """Return a VectorEnv and its step function: random actions, finished slots reset."""
    vec = VectorEnv(env_id, batch, seed=seed, backend=backend)
    space = vec.single_action_space
    rng = np.random.default_rng(seed)
    actions = rng.uniform(space.low, space.high, (256, batch, *space.shape)).astype(space.dtype)
    vec.reset()

    def step(call: int) -> int:
        result = vec.step(actions[call % 256])
        done = np.flatnonzero(result.terminated | result.truncated)
        if done.size:
            vec.reset(done.tolist())
        return int(result.stepped.sum())
    return vec, step


def rollout_stepper(env_id: str, batch: int, seed: int, threads: int
                    ) -> tuple[Any, Callable[[int], int]]:
    """Return mujoco.rollout's physics for one env step of B slots per call (no warmstart)."""
    from mujoco import rollout

    env = envs.make(env_id).unwrapped
    model, frame_skip = env.model, int(env.inner.frame_skip)
    space = env.action_space
    env.close()
    datas = [mujoco.MjData(model) for _ in range(threads)]
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state = np.empty((batch, mujoco.mj_stateSize(model, spec)))
    mujoco.mj_forward(model, datas[0])
    mujoco.mj_getState(model, datas[0], state[0], spec)
    state[:] = state[0]
    rng = np.random.default_rng(seed)
    controls = rng.uniform(space.low, space.high, (256, batch, 1, model.nu))
    pool = rollout.Rollout(nthread=threads) if threads > 1 else None
    out = np.empty((batch, frame_skip, state.shape[1]))

    def step(call: int) -> int:
        run = pool.rollout if pool is not None else rollout.rollout
        run([model] * batch, datas, state, controls[call % 256], nstep=frame_skip, state=out)
        state[:] = out[:, -1]
        return batch
    return pool, step


def main(argv: list[str] | None = None) -> int:
    """Run the rounds and print one table row per domain."""
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument('--domains', nargs='+', default=list(DOMAINS), choices=list(DOMAINS))
    parser.add_argument('--batch', type=int, default=16, help='slots B (default 16)')
    parser.add_argument('--rounds', type=int, default=3)
    parser.add_argument('--seconds', type=float, default=3.0, help='time per measurement')
    parser.add_argument('--cpu', type=int, default=None,
                        help='the core to pin to (default: the last one this process may use)')
    parser.add_argument('--rollout', action='store_true',
                        help='also time mujoco.rollout (1 and 2 threads; physics only)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--json', help='also write every measurement to this JSON file')
    args = parser.parse_args(argv)
    cpu = args.cpu if args.cpu is not None else max(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    print(f'# physics_limit: B={args.batch}, {args.rounds} rounds x {args.seconds} s per '
          f'measurement, pinned to CPU {cpu} of {os.cpu_count()}, mujoco {mujoco.__version__}',
          flush=True)
    rows: list[dict[str, Any]] = []
    for domain in args.domains:
        env_id = DOMAINS[domain]
        post = envs.batched_slots(env_id).post_constraint
        kinds = KINDS + (('raw+post',) if post else ()) + (
            ('rollout1', 'rollout2') if args.rollout else ())
        closers: list[Any] = []
        steppers: dict[str, Callable[[int], int]] = {
            'raw': raw_stepper(env_id, args.batch, args.seed)}
        if post:
            steppers['raw+post'] = raw_stepper(env_id, args.batch, args.seed, post=True)
        for kind, backend in (('gym', 'loop'), ('batched', 'batched')):
            vec, steppers[kind] = vector_stepper(env_id, args.batch, args.seed, backend)
            closers.append(vec)
        if args.rollout:
            for threads in (1, 2):
                pool, steppers[f'rollout{threads}'] = rollout_stepper(env_id, args.batch,
                                                                      args.seed, threads)
                closers.append(pool)
        steal0, total0 = steal_jiffies()
        for k in range(args.rounds):
            shift = k % len(kinds)
            for kind in kinds[shift:] + kinds[:shift]:
                load = os.getloadavg()[0]
                rate, cpu_rate = timed(steppers[kind], args.seconds)
                rows.append({'domain': domain, 'kind': kind, 'round': k, 'batch': args.batch,
                             'steps_per_s': rate, 'steps_per_cpu_s': cpu_rate,
                             'load_avg_1min': load})
                print(f'{domain:17s} round {k} {kind:8s} {rate:9,.0f} env steps/s  '
                      f'{cpu_rate:9,.0f} per CPU s  (load {load:.2f})', flush=True)
        steal1, total1 = steal_jiffies()
        for closer in closers:
            if closer is not None:
                closer.close()
        mine = [r for r in rows if r['domain'] == domain]
        loads = [r['load_avg_1min'] for r in mine]
        steal = 100.0 * (steal1 - steal0) / max(total1 - total0, 1)
        for column in ('steps_per_s', 'steps_per_cpu_s'):
            median = {kind: statistics.median(r[column] for r in mine if r['kind'] == kind)
                      for kind in kinds}
            by = {(r['round'], r['kind']): r[column] for r in mine}
            ratio = {kind: statistics.median(by[(k, kind)] / by[(k, 'raw')]
                                             for k in range(args.rounds)) for kind in kinds}
            print(f'| {domain} B={args.batch} {column} | ' + ' | '.join(
                f'{kind} {median[kind]:,.0f} ({ratio[kind]:.2f}x raw)' for kind in kinds)
                + f' | load {min(loads):.2f}-{max(loads):.2f}, steal {steal:.0f}% |',
                flush=True)
    if args.json:
        with open(args.json, 'w', encoding='utf-8') as stream:
            json.dump(rows, stream, indent=1)
    return 0


if __name__ == '__main__':
    sys.exit(main())
