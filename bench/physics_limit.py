"""The env layer next to the physics: raw mj_step, per-slot gym VectorEnv, batched VectorEnv.

Rounds of the measurements in rotating order, in one process pinned to one core; --training
adds the in-process loop and the graph on the same core. docs/performance.md ("HalfCheetah and
Ant against raw mj_step") says what each row is and has the results. With
ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST set::

    .venv/bin/python bench/physics_limit.py --rounds 3 --seconds 3 --training --json physics.json
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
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
TRAINING = ('local', 'graph')
# Updates per training row: enough rows after the first for a rate, IQL never due.
TRAINING_UPDATES = {'half_cheetah': 6, 'ant': 3, 'inverted_pendulum': 60}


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


def training_stepper(domain: str, batch: int, seed: int, engine: str, domain_id: int
                     ) -> Callable[[float], tuple[float, float]]:
    """Return a measurement of one training run: (env steps/s, per CPU s) of its rows.

    The child inherits this process's core; the rate is the rows' env steps over their wall
    time after the first row (start-up and the first batch left out).
    """
    from mixcvar_ros.core.process import ros_child_environment

    params = {'experiment': domain, 'algorithm': 'mix', 'seed': str(seed),
              'num_envs': str(batch), 'batch_size': str(batch), 'iql_every': '1000000',
              'max_updates': str(TRAINING_UPDATES[domain]), 'tensorboard': 'false'}

    def measure(_seconds: float) -> tuple[float, float]:
        with tempfile.TemporaryDirectory() as folder:
            run_dir = Path(folder) / 'run'
            values = {**params, 'run_dir': str(run_dir)}
            command = ([sys.executable, '-m', 'mixcvar_ros.experiments.local',
                        *(f'{k}:={v}' for k, v in values.items())] if engine == 'local' else
                       [sys.executable, '-m', 'mixcvar_ros', 'learner', '--ros-args',
                        *(a for k, v in values.items() for a in ('-p', f'{k}:={v}'))])
            before = os.times()
            subprocess.run(command, env=ros_child_environment(domain_id), check=True,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            after = os.times()
            with open(run_dir / 'metrics.csv', newline='') as fh:
                rows = list(csv.DictReader(fh))
        steps = float(rows[-1]['env_steps']) - float(rows[0]['env_steps'])
        wall = float(rows[-1]['wall_time_s']) - float(rows[0]['wall_time_s'])
        total = float(rows[-1]['wall_time_s'])
        cpu = (after.children_user + after.children_system
               - before.children_user - before.children_system)
        # CPU seconds of the rows' span: the children's CPU time scaled to that span.
        return steps / wall, steps / (cpu * wall / max(total, 1e-9))
    return measure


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
    parser.add_argument('--training', action='store_true',
                        help='also time the in-process loop and the graph (MIX, N = B)')
    parser.add_argument('--domain-id', type=int, default=171,
                        help='ROS_DOMAIN_ID of the graph rows (loopback only)')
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
            ('rollout1', 'rollout2') if args.rollout else ()) + (
            TRAINING if args.training else ())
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
        measures = {engine: training_stepper(domain, args.batch, args.seed, engine,
                                             args.domain_id)
                    for engine in (TRAINING if args.training else ())}
        steal0, total0 = steal_jiffies()
        for k in range(args.rounds):
            shift = k % len(kinds)
            for kind in kinds[shift:] + kinds[:shift]:
                load = os.getloadavg()[0]
                rate, cpu_rate = (measures[kind](args.seconds) if kind in measures
                                  else timed(steppers[kind], args.seconds))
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
