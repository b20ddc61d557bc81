# Size: every layout of the graph and its references in one bench, so one run compares them all.
"""Env steps/s of the node graph next to the plain script a user would write, in one run.

Every row (raw mujoco, the plain loops, the graph's layouts and lanes, recording on/off, k
graphs side by side, the targets, IQL, the store) runs in its own process; docs/performance.md
("bench/throughput.py") says what each row and column is and how to run it, e.g.::

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python bench/throughput.py --quick
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / 'bench'))

from mixcvar_ros.core.process import ros_child_environment  # noqa: E402

EXPERIMENTS = ('inverted_pendulum', 'half_cheetah')
SECTIONS = ('raw', 'plain', 'graph', 'multi', 'bridges', 'mcap', 'targets', 'iql', 'store')
# The multi-process layouts the targets compare with one process (lockstep, the default).
TARGET_LAYOUTS = ('multi', 'split')
HOSTED = ('sim_bridge', 'policy', 'rollout', 'iql')
# The rollout's shutdown line: seconds in the store writer of the seconds since its first message.
RECORDING_RE = re.compile(r'recording took ([0-9.]+) s of the ([0-9.]+) s since')
# The policy learning rate of every row unless --learning: the policy stays the initial one,
# so every row steps episodes of the same length. Learning, a faster row gets further in its
# seconds, and the pendulum's episodes (and so its per-step cost) change with what it learned.
FIXED_POLICY_LR = 1e-9


# ----------------------------------------------------------------------------- measuring

def windows(rows: list[tuple[int, float]], seconds: float) -> list[float]:
    """Return env steps/s of consecutive windows of >= seconds between update boundaries.

    rows are (env_steps, wall_time_s) at the end of each update; the first row (start-up and
    the first update) is the warm-up and only opens the first window.
    """
    rates: list[float] = []
    start = 0
    for end in range(1, len(rows)):
        dt = rows[end][1] - rows[start][1]
        if dt >= seconds:
            rates.append((rows[end][0] - rows[start][0]) / dt)
            start = end
    return rates


def cpu_seconds(pid: int) -> float:
    """Return user + system CPU seconds of a process (psutil if installed, else /proc)."""
    try:
        import psutil
        times = psutil.Process(pid).cpu_times()
        return float(times.user + times.system)
    except ImportError:
        pass
    except Exception:   # noqa: BLE001 - the process is gone
        return float('nan')
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except OSError:
        return float('nan')
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def cpu_ticks() -> tuple[int, int]:
    """Return the machine's (steal, total) CPU ticks so far from /proc/stat ((0, 0): unknown).

    Steal is time a virtual machine's CPUs were ready but the host ran something else: a
    row measured while it was high did not have the cores it seems to have had.
    """
    try:
        fields = Path('/proc/stat').read_text().splitlines()[0].split()[1:9]
    except (OSError, IndexError):
        return 0, 0
    ticks = [int(v) for v in fields]
    return (ticks[7] if len(ticks) > 7 else 0), sum(ticks)


def peak_rss_mib(pid: int | str = 'self') -> float:
    """Return the peak resident set size (VmHWM) of a process in MiB (NaN if unknown)."""
    try:
        for line in Path(f'/proc/{pid}/status').read_text().splitlines():
            if line.startswith('VmHWM:'):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    if pid == 'self':
        import resource
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return float('nan')


def rss_mib() -> float:
    """Return this process's current resident set size in MiB."""
    for line in Path('/proc/self/status').read_text().splitlines():
        if line.startswith('VmRSS:'):
            return int(line.split()[1]) / 1024
    return float('nan')


# ----------------------------------------------------------------------------- workers

def config(experiment: str, batch: int, n: int, lr: float | None = None):
    """Return the domain's ExperimentConfig with B and N set (and lr, if given)."""
    from mixcvar_ros.core.experiment import load_experiment
    overrides: dict[str, Any] = {'num_envs': batch, 'batch_size': n}
    if lr is not None:
        overrides['lr'] = lr
    return load_experiment(experiment, overrides)


def worker_raw(args: argparse.Namespace) -> dict[str, Any]:
    """Return mj_step/s of the env's model and the env-step equivalent (/ frame_skip)."""
    import mujoco
    import sim_bridge.envs
    cfg = config(args.experiment, 1, 1)
    env = sim_bridge.envs.make(cfg.env_id, **cfg.env_kwargs())
    base = getattr(env.unwrapped, 'inner', env).unwrapped
    model, data = base.model, mujoco.MjData(base.model)
    frame_skip = int(base.frame_skip)
    env.close()
    rates = []
    for _ in range(args.repeats):
        mujoco.mj_resetData(model, data)
        steps, start = 0, time.perf_counter()
        while time.perf_counter() - start < args.seconds:
            for _ in range(1000):
                mujoco.mj_step(model, data)
            steps += 1000
        rates.append(steps / (time.perf_counter() - start))
    mj = statistics.median(rates)
    return {'mj_step_per_s': mj, 'frame_skip': frame_skip, 'steps_per_s': mj / frame_skip,
            'peak_rss_mib': {'bench': peak_rss_mib()}}


class _Logger:
    """Logs every step of a plain loop to a BagWriter, as the rollout node records the graph."""

    def __init__(self, path: Path, batch: int):
        from mixcvar_ros.store import BagWriter
        from msg_schemas import codec
        from msg_schemas.qos import offered_qos_yaml, qos_for, type_name
        self.codec = codec
        self.writer = BagWriter(path, compression='zstd')
        for name in ('state', 'action', 'reward'):
            self.writer.add_topic(f'/{name}', type_name(name), offered_qos_yaml(qos_for(name)))
        self.batch = batch
        self.seq = 0

    def log(self, obs, active, episode, step, actions, stepped, reward, term, trunc, next_obs,
            info) -> None:
        """Encode (to CDR, as the nodes publish) and write one step's three messages."""
        import numpy as np

        from msg_schemas.records import ActionBatch, RewardBatch, StateBatch
        c, b, now = self.codec, self.batch, time.time_ns()
        version = np.zeros(b, np.int64)
        for topic, data in (
                ('/state', c.encode_state_cdr(StateBatch(self.seq, active, episode, step,
                                                         version, -1, obs))),
                ('/action', c.encode_action_cdr(ActionBatch(self.seq, version, -1, actions))),
                ('/reward', c.encode_reward_cdr(RewardBatch(self.seq, stepped, reward, term,
                                                            trunc, next_obs, info)))):
            self.writer.write(topic, data, now)
        self.seq += 1

    def close(self) -> None:
        """Close the bag."""
        self.writer.close()


def worker_plain(args: argparse.Namespace) -> dict[str, Any]:
    """Run the hand-written loop: B gymnasium envs, the mixture policy, CVaR-PG per N episodes.

    Exactly on-policy like the graph: N episodes of one policy version per update, no more
    than N started; the policy acts on the active slots in one forward pass per step.
    """
    import numpy as np
    import torch

    import sim_bridge.envs
    from mixcvar_ros.core.data.episodes import Episode
    from mixcvar_ros.core.algorithms.pg import EpisodicPGLearner
    from mixcvar_ros.core.runs.build import build_policy
    from mixcvar_ros.core.process import limit_torch_threads
    from msg_schemas.records import INFO_FIELDS

    limit_torch_threads()
    b, n = args.batch, args.n
    cfg = config(args.experiment, b, n, args.lr)
    torch.manual_seed(cfg.seed)
    envs = [sim_bridge.envs.make(cfg.env_id, **cfg.env_kwargs()) for _ in range(b)]
    space = envs[0].action_space
    low, high = space.low, space.high
    policy, _ = build_policy(cfg, envs[0].observation_space, space)
    learner = EpisodicPGLearner(policy, cfg.pg_config())
    generator = torch.Generator().manual_seed(cfg.seed + 1)
    obs_dim = int(np.prod(envs[0].observation_space.shape))
    act_dim = int(np.prod(space.shape))
    logger = _Logger(Path(args.work) / 'bag', b) if args.mcap else None
    obs = np.zeros((b, obs_dim))
    episode_index = np.full(b, -1, np.int64)
    episode_step = np.zeros(b, np.int64)
    seed_of = [cfg.seed * 1000 + i for i in range(b)]
    rows: list[tuple[int, float]] = []
    steps, started_at = 0, time.perf_counter()
    cpu0 = None
    deadline = started_at + args.timeout
    while len(windows(rows, args.seconds)) < args.repeats and time.perf_counter() < deadline:
        active = np.zeros(b, bool)
        traces: list[list[list]] = [[[], [], []] for _ in range(b)]
        done: list[Episode] = []
        started = 0
        for i in range(min(b, n)):
            obs[i] = envs[i].reset(seed=seed_of[i])[0]
            seed_of[i] = None
            active[i], started = True, started + 1
            episode_index[i] += 1
            episode_step[i] = 0
        while len(done) < n:
            idx = np.flatnonzero(active)
            with torch.inference_mode():
                sampled = policy.sample(policy.obs_tensor(obs[idx].astype(np.float32)),
                                        generator).numpy().reshape(len(idx), act_dim)
            if logger is not None:
                acted_on, was_active = obs.copy(), active.copy()
                all_actions = np.zeros((b, act_dim))
                all_actions[idx] = sampled
                reward, next_all = np.zeros(b), obs.copy()
                term, trunc = np.zeros(b, bool), np.zeros(b, bool)
                info = np.full((b, len(INFO_FIELDS)), np.nan)
                step_before, episode_before = episode_step.copy(), episode_index.copy()
            for k, i in enumerate(idx):
                next_obs, r, terminated, truncated, _info = envs[i].step(
                    np.clip(sampled[k], low, high))
                trace = traces[i]
                trace[0].append(obs[i].copy())
                trace[1].append(sampled[k])
                trace[2].append(r)
                obs[i] = next_obs
                episode_step[i] += 1
                if logger is not None:
                    reward[i], term[i], trunc[i] = r, terminated, truncated
                    next_all[i] = next_obs
                if terminated or truncated:
                    done.append(Episode(np.asarray(trace[0]), np.asarray(trace[1]),
                                        np.asarray(trace[2], np.float64), next_obs.copy(),
                                        bool(terminated)))
                    traces[i] = [[], [], []]
                    if started < n:
                        obs[i] = envs[i].reset()[0]
                        started += 1
                        episode_index[i] += 1
                        episode_step[i] = 0
                    else:
                        active[i] = False
            if logger is not None:
                logger.log(acted_on, was_active, episode_before, step_before, all_actions,
                           was_active, reward, term, trunc, next_all, info)
            steps += len(idx)
        learner.update(done)
        if logger is not None:
            logger.writer.flush()
        rows.append((steps, time.perf_counter() - started_at))
        if cpu0 is None:
            cpu0, wall0 = time.process_time(), time.perf_counter()
    cpu = (time.process_time() - cpu0) / max(time.perf_counter() - wall0, 1e-9) if cpu0 else 0
    if logger is not None:
        logger.close()
    for env in envs:
        env.close()
    rates = windows(rows, args.seconds)
    return {'steps_per_s': statistics.median(rates) if rates else float('nan'),
            'windows': rates, 'updates': len(rows), 'episode_len': steps / (len(rows) * n),
            'cpu_percent': {'loop': 100 * cpu}, 'peak_rss_mib': {'loop': peak_rss_mib()}}


def worker_iql(args: argparse.Namespace) -> dict[str, Any]:
    """Return gradient steps/s of core.algorithms.iql.IQL and bench/iql_reference.py in turns."""
    import numpy as np
    import torch

    import iql_reference
    import sim_bridge.envs
    from mixcvar_ros.core.algorithms.iql import TransitionBatch
    from mixcvar_ros.core.runs.build import make_neutral_learner
    from mixcvar_ros.core.process import limit_torch_threads

    limit_torch_threads()
    cfg = config(args.experiment, 1, 1)
    env = sim_bridge.envs.make(cfg.env_id, **cfg.env_kwargs())
    obs_space, act_space = env.observation_space, env.action_space
    env.close()
    ours = make_neutral_learner(cfg, obs_space, act_space)
    obs_dim, act_dim = int(np.prod(obs_space.shape)), int(np.prod(act_space.shape))
    size = cfg.iql_batch_size
    reference = iql_reference.ReferenceIQL(obs_dim, act_dim, list(cfg.hidden_sizes),
                                           lr=cfg.iql_lr, gamma=cfg.gamma,
                                           expectile=cfg.iql_expectile, beta=cfg.iql_beta)
    data = iql_reference.random_batch(20 * size, obs_dim, act_dim)
    batch = TransitionBatch(*data)

    def ours_rate(seconds: float) -> float:
        count, start = 0, time.perf_counter()
        while True:
            lo = (count * size) % (len(data[0]) - size)
            ours.gradient_step(TransitionBatch(*[t[lo:lo + size] for t in batch]))
            count += 1
            if time.perf_counter() - start >= seconds:
                return count / (time.perf_counter() - start)

    ours_rate(0.3)
    iql_reference.steps_per_second(reference, data, size, 0.3)
    mine, theirs = [], []
    for _ in range(args.repeats):
        mine.append(ours_rate(args.seconds / 2))
        theirs.append(iql_reference.steps_per_second(reference, data, size, args.seconds / 2))
    return {'ours': statistics.median(mine), 'reference': statistics.median(theirs),
            'hidden': list(cfg.hidden_sizes), 'batch': size,
            'threads': torch.get_num_threads(), 'peak_rss_mib': {'bench': peak_rss_mib()}}


def worker_store_write(args: argparse.Namespace) -> dict[str, Any]:
    """Write a bag of args.transitions HalfCheetah-sized transitions (store_sampling's data)."""
    from store_sampling import make_messages, write_store
    messages, flush_after = make_messages(args.transitions, 16, 18, 6, args.episode_len)
    seconds = write_store(Path(args.work) / 'bag', messages, flush_after, 'zstd')
    return {'write_s': seconds}


def worker_store_sample(args: argparse.Namespace) -> dict[str, Any]:
    """Return index and sampling memory of a TransitionIndex over the bag in args.work."""
    import numpy as np

    from mixcvar_ros.store.transitions import TransitionIndex
    bag = Path(args.work) / 'bag'
    before = rss_mib()
    index = TransitionIndex(bag)
    after_index = rss_mib()
    rng = np.random.default_rng(0)
    index.sample(256, rng)
    base = rss_mib()
    try:                                    # reset VmHWM to the current RSS (Linux)
        Path('/proc/self/clear_refs').write_text('5')
    except OSError:
        pass
    start = time.perf_counter()
    for _ in range(args.repeats * 50):
        index.sample(256, rng)
    per_batch = (time.perf_counter() - start) / (args.repeats * 50)
    peak = peak_rss_mib()
    big = index.sample(min(len(index), 100_000), rng)
    result = {'transitions': len(index), 'episodes': len(index) // args.episode_len,
              'store_mib': sum(f.stat().st_size for f in bag.glob('*.mcap')) / 2**20,
              'index_mib': index.index_bytes / 2**20, 'rss_index_mib': after_index - before,
              'rss_sampling_mib': max(0.0, peak - base), 'sample256_ms': 1e3 * per_batch,
              'sample100k_mib': sum(a.nbytes for a in big.values()) / 2**20}
    index.close()
    return result


WORKERS = {'raw': worker_raw, 'plain': worker_plain, 'iql': worker_iql,
           'store-write': worker_store_write, 'store-sample': worker_store_sample}


# ----------------------------------------------------------------------------- orchestration

def ros_env(domain: int, root: Path) -> dict[str, str]:
    """Return the environment of a child: localhost-only DDS, its own domain, the source root."""
    path = os.pathsep.join([str(root), os.environ.get('PYTHONPATH', '')]).rstrip(os.pathsep)
    return ros_child_environment(domain, PYTHONPATH=path, PYTHONUNBUFFERED='1')


def run_worker(kind: str, opts: argparse.Namespace, work: Path, **extra: Any) -> dict[str, Any]:
    """Run one worker in a fresh process and return its JSON result."""
    work.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, __file__, '--worker', kind, '--work', str(work),
            '--seconds', str(opts.seconds), '--repeats', str(opts.repeats),
            '--timeout', str(opts.timeout)] + ([] if opts.lr is None else ['--lr', str(opts.lr)])
    for key, value in extra.items():
        flag = '--' + key.replace('_', '-')
        if value is True:
            argv.append(flag)
        elif value not in (None, False):
            argv += [flag, str(value)]
    out = subprocess.run(argv, env=ros_env(opts.domain, REPO), capture_output=True, text=True,
                         timeout=opts.timeout + 120)
    if out.returncode != 0:
        raise RuntimeError(f'worker {kind} {extra} failed:\n{out.stderr[-3000:]}')
    return json.loads(out.stdout.strip().splitlines()[-1])


def read_rows(metrics: Path) -> list[tuple[int, float]]:
    """Return (env_steps, wall_time_s) of every complete row of a metrics.csv so far."""
    try:
        lines = metrics.read_text().splitlines()
    except OSError:
        return []
    if not lines:
        return []
    header = lines[0].split(',')
    steps, wall = header.index('env_steps'), header.index('wall_time_s')
    rows = []
    for line in lines[1:]:
        cells = line.split(',')
        if len(cells) == len(header):
            try:
                rows.append((int(cells[steps]), float(cells[wall])))
            except ValueError:
                continue
    return rows


def stop(procs: list[subprocess.Popen]) -> None:
    """SIGINT every process we started, then SIGKILL what is left after 20 s."""
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGINT)
    deadline = time.monotonic() + 20
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def graph_params(experiment: str, batch: int, n: int, run_dir: Path,
                 executor: str, lr: float | None = None) -> list[str]:
    """Return the --ros-args every node of a benchmark graph gets."""
    params = {'experiment': experiment, 'num_envs': batch, 'batch_size': n,
              'max_updates': 10**9, 'iql_every': 10**6, 'checkpoint_every': 10**9,
              'run_dir': run_dir, 'executor': executor}
    if lr is not None:
        params['lr'] = lr
    argv = ['--ros-args']
    for key, value in params.items():
        argv += ['-p', f'{key}:={value}']
    return argv


def run_graphs(opts: argparse.Namespace, experiment: str, batch: int, n: int, layout: str,
               work: Path, root: Path = REPO, executor: str | None = None,
               graphs: int = 1, params: Sequence[str] = ()) -> dict[str, Any]:
    """Run `graphs` graphs side by side (one ROS domain each) and measure them.

    layout: 'one' (learner hosts every node), 'multi' (five processes), 'split' (learner
    hosting sim_bridge and policy + rollout and iql processes: the recording off the step
    loop's core) or 'bridge' (learner hosting policy, rollout and iql + a sim_bridge process).
    """
    executor = executor or opts.executor
    work.mkdir(parents=True, exist_ok=True)
    procs: list[tuple[str, subprocess.Popen]] = []
    run_dirs: list[Path] = []
    logs = []
    try:
        for g in range(graphs):
            run_dir = work / f'{experiment}-{layout}-B{batch}-g{g}'
            run_dirs.append(run_dir)
            env = ros_env(opts.domain + 1 + g, root)
            args = graph_params(experiment, batch, n, run_dir, executor, opts.lr) + list(params)
            names = {'one': ['learner'], 'multi': ['learner', *HOSTED],
                     'split': ['learner', 'rollout', 'iql'],
                     'bridge': ['learner', 'sim_bridge']}[layout]
            for name in names:
                extra = []
                if name == 'learner' and layout == 'multi':
                    extra = ['-p', 'nodes:=[]']
                elif name == 'learner' and layout == 'bridge':
                    extra = ['-p', 'nodes:=[policy,rollout,iql]']
                elif name == 'learner' and layout == 'split':
                    extra = ['-p', 'nodes:=[sim_bridge,policy]']
                log = open(work / f'{run_dir.name}-{name}.log', 'w')
                logs.append(log)
                procs.append((name, subprocess.Popen(
                    [sys.executable, '-m', 'mixcvar_ros', name, *args, *extra],
                    env=env, cwd=work, stdout=log, stderr=subprocess.STDOUT)))
        deadline = time.monotonic() + opts.timeout
        cpu0: dict[int, float] = {}
        wall0 = 0.0
        while time.monotonic() < deadline:
            time.sleep(0.2)
            if any(p.poll() is not None for _, p in procs):
                raise RuntimeError(f'a node exited early; logs in {work}')
            rows = [read_rows(d / 'metrics.csv') for d in run_dirs]
            if not cpu0 and all(rows):
                cpu0 = {p.pid: cpu_seconds(p.pid) for _, p in procs}
                wall0 = time.monotonic()
            if all(len(windows(r, opts.seconds)) >= opts.repeats for r in rows):
                break
        wall = time.monotonic() - wall0
        cpu = {f'{name}[{p.pid}]': 100 * (cpu_seconds(p.pid) - cpu0.get(p.pid, 0.0)) / wall
               for name, p in procs} if cpu0 else {}
        rss = {f'{name}[{p.pid}]': peak_rss_mib(p.pid) for name, p in procs}
    finally:
        stop([p for _, p in procs])
        for log in logs:
            log.close()
    per_graph, lengths = [], []
    for d in run_dirs:
        rows = read_rows(d / 'metrics.csv')
        rates = windows(rows, opts.seconds)
        per_graph.append(statistics.median(rates) if rates else float('nan'))
        lengths.append(rows[-1][0] / (len(rows) * n) if rows else float('nan'))
    result = {'steps_per_s': sum(per_graph), 'per_graph': per_graph, 'cpu_percent': cpu,
              'peak_rss_mib': rss, 'episode_len': statistics.mean(lengths)}
    # The rollout logs at shutdown how much of its time since the first message was spent
    # in the store's writer: a share measured inside one run, immune to the machine's drift.
    for log in logs:
        found = RECORDING_RE.findall(Path(log.name).read_text(errors='replace'))
        if found:
            spent, elapsed = (float(v) for v in found[-1])
            result['recording_share'] = spent / elapsed
    return result


def domain_n(experiment: str) -> int:
    """Return the domain's N (batch_size of its params YAML)."""
    from mixcvar_ros.core.experiment import load_experiment
    return load_experiment(experiment).batch_size


def batch_n(experiment: str, batch: int) -> int:
    """Return N for a row: the domain's N, or B where B is larger."""
    return max(domain_n(experiment), batch)


def fmt(value: float) -> str:
    """Format a rate."""
    return f'{value:,.0f}' if value == value else 'n/a'


def summary(proc_stats: dict[str, Any]) -> str:
    """Format peak RSS and CPU% per process as one cell."""
    cells = []
    if proc_stats.get('episode_len') is not None:
        # Steps per episode over the run: rates of rows that learned differently (or whose
        # episodes differ in length) are not like for like.
        cells.append(f'episode {proc_stats["episode_len"]:.0f} steps')
    if proc_stats.get('steal_percent', 0.0) >= 1.0:
        cells.append(f'host steal {proc_stats["steal_percent"]:.0f}%')
    for name, rss in proc_stats.get('peak_rss_mib', {}).items():
        cpu = proc_stats.get('cpu_percent', {}).get(name)
        short = name.split('[')[0]
        cells.append(f'{short} {rss:.0f} MiB' + (f' {cpu:.0f}%' if cpu is not None else ''))
    total = sum(proc_stats.get('cpu_percent', {}).values())
    return '; '.join(cells) + (f' (CPU {total:.0f}% of {100 * os.cpu_count()}%)'
                               if proc_stats.get('cpu_percent') else '')


def target_rounds(opts: argparse.Namespace, experiment: str, work: Path) -> dict[str, Any]:
    """Run the rows the targets compare, all in turn, --target-rounds times.

    This machine's speed drifts by more than some of the margins between rows run minutes
    apart, so each ratio is taken inside one round (between rows run one after the other)
    and the verdict is the median over the rounds.
    """
    dom_n = domain_n(experiment)
    multi_batches = [b for b in opts.batches if b >= 16]
    pairs: dict[str, tuple[str, str, float]] = {
        f'graph 1 proc B={dom_n} / plain B=1': (f'graph 1 proc B={dom_n}', 'plain B=1', 1.0),
        f'graph 1 proc B={dom_n} / plain vec B={dom_n}': (
            f'graph 1 proc B={dom_n}', f'plain vec B={dom_n}', 0.7)}
    for batch in multi_batches:
        for layout in TARGET_LAYOUTS:
            name = f'{multi_name(layout, 1)} B={batch}'
            pairs[f'{name} / graph 1 proc B={batch}'] = (name, f'graph 1 proc B={batch}', 1.0)
    rounds: list[dict[str, float]] = []
    lengths: list[dict[str, float]] = []
    for k in range(opts.target_rounds):
        folder = work / f'targets-{experiment}-{k}'
        runs = {'plain B=1': run_worker('plain', opts, folder / 'plain-1', experiment=experiment,
                                        batch=1, n=dom_n),
                f'plain vec B={dom_n}': run_worker(
                    'plain', opts, folder / f'plain-{dom_n}', experiment=experiment,
                    batch=dom_n, n=dom_n),
                f'graph 1 proc B={dom_n}': run_graphs(opts, experiment, dom_n, dom_n, 'one',
                                                      folder)}
        for batch in multi_batches:
            n = batch_n(experiment, batch)
            if batch != dom_n:        # (B = N ran above, into the same run directory)
                runs[f'graph 1 proc B={batch}'] = run_graphs(opts, experiment, batch, n, 'one',
                                                             folder)
            for layout in TARGET_LAYOUTS:
                runs[f'{multi_name(layout, 1)} B={batch}'] = run_graphs(
                    opts, experiment, batch, n, layout, folder)
        rates = {name: r['steps_per_s'] for name, r in runs.items()}
        rounds.append(rates)
        lengths.append({name: r['episode_len'] for name, r in runs.items()})
        print(f'  {experiment:18s} targets, round {k + 1}: '
              + '; '.join(f'{name} {fmt(r["steps_per_s"])} ({r["episode_len"]:.1f} steps/ep)'
                          for name, r in runs.items()), flush=True)
    ratios = {}
    for label, (top, bottom, target) in pairs.items():
        per_round = [r[top] / r[bottom] for r in rounds]
        ratios[label] = {'per_round': per_round, 'median': statistics.median(per_round),
                         'target': target}
    return {'rounds': rounds, 'episode_len': lengths, 'ratios': ratios}


def orchestrate(opts: argparse.Namespace) -> dict[str, Any]:
    """Run every selected section; print the tables; return all results."""
    work = Path(opts.work or tempfile.mkdtemp(prefix='mixcvar-throughput-'))
    results: dict[str, Any] = {'opts': {k: v for k, v in vars(opts).items()},
                               'cpu_count': os.cpu_count(), 'envs': {}}
    loadavg = os.getloadavg()
    started = time.monotonic()
    ticks = list(cpu_ticks())
    first_ticks = tuple(ticks)
    policy = ('learning as in training' if opts.lr is None
              else f'fixed (lr {opts.lr:g}: every row steps the initial policy)')
    print(f'# throughput: {opts.seconds:g} s windows x {opts.repeats}, executor '
          f'{opts.executor}, policy {policy}, load average at start {loadavg[0]:.1f} on '
          f'{os.cpu_count()} cores; work dir {work}', flush=True)
    sections = set(opts.sections)
    for experiment in opts.envs:
        res: dict[str, Any] = {'rows': []}
        results['envs'][experiment] = res
        dom_n = domain_n(experiment)

        def row(name: str, batch: int, n: int, data: dict[str, Any]) -> None:
            steal, total = cpu_ticks()     # since the previous row ended: this row's run
            data['steal_percent'] = 100 * (steal - ticks[0]) / max(total - ticks[1], 1)
            ticks[:] = [steal, total]
            res['rows'].append({'name': name, 'B': batch, 'N': n, **data})
            print(f'  {experiment:18s} {name:26s} B={batch:<3d} N={n:<3d} '
                  f'{fmt(data["steps_per_s"]):>9s} steps/s   {summary(data)}', flush=True)

        if 'raw' in sections:
            raw = run_worker('raw', opts, work / 'raw', experiment=experiment)
            row('raw mujoco (per env step)', 1, 1, raw)
        if 'plain' in sections:
            row('plain B=1', 1, dom_n, run_worker(
                'plain', opts, work / f'{experiment}-plain-1', experiment=experiment, batch=1,
                n=dom_n))
        # B = the domain's N is added for the plain vec and 1-process rows (the targets).
        for batch in sorted(set(opts.batches) | {dom_n}):
            n = batch_n(experiment, batch)
            extra_row = batch not in opts.batches
            if 'plain' in sections and batch > 1:
                row('plain vec', batch, n, run_worker(
                    'plain', opts, work / f'{experiment}-plain-{batch}', experiment=experiment,
                    batch=batch, n=n))
            if 'graph' in sections:
                row('graph 1 proc', batch, n, run_graphs(opts, experiment, batch, n, 'one',
                                                         work))
                if opts.before:
                    row('graph 1 proc (before)', batch, n, run_graphs(
                        opts, experiment, batch, n, 'one', work / 'before',
                        root=Path(opts.before), executor=opts.before_executor))
            if 'multi' in sections and not extra_row:
                for lanes in opts.lanes:
                    lane_params = ['-p', f'lanes:={lanes}']
                    for layout in ('multi', 'split', 'bridge'):
                        if layout != 'multi' and batch < 16:
                            continue
                        row(multi_name(layout, lanes), batch, n, run_graphs(
                            opts, experiment, batch, n, layout, work / f'lanes{lanes}',
                            params=lane_params))
                if opts.before:
                    row('graph 5 procs (before)', batch, n, run_graphs(
                        opts, experiment, batch, n, 'multi', work / 'before',
                        root=Path(opts.before), executor=opts.before_executor))
        if 'mcap' in sections:
            n = dom_n
            # What recording costs the graph: the rollout with record:=false writes nothing.
            # Both rows run CVaR-PG: MIX trains IQL on the store, so the rollout refuses to
            # run it unrecorded (its policy's forward pass is cheaper, so the cost share shown
            # is, if anything, larger than MIX's) ...
            # The two are run in turn, --mcap-rounds times each, and each row is the median
            # round: this machine's speed drifts by more than the cost being measured.
            rounds: dict[bool, list[dict[str, Any]]] = {False: [], True: []}
            for k in range(opts.mcap_rounds):
                for logged in (False, True):
                    rounds[logged].append(run_graphs(
                        opts, experiment, n, n, 'one', work / f'mcap-graph-{logged}-{k}',
                        params=['-p', f'record:={str(logged).lower()}',
                                '-p', 'algorithm:=cvar_pg']))
            for logged in (False, True):
                ranked = sorted(rounds[logged], key=lambda r: r['steps_per_s'])
                middle = dict(ranked[len(ranked) // 2])
                middle['rounds'] = [r['steps_per_s'] for r in rounds[logged]]
                middle['round_shares'] = [r['recording_share'] for r in rounds[logged]
                                          if 'recording_share' in r]
                row('graph 1 proc, recording' if logged else 'graph 1 proc, no recording', n, n,
                    middle)
            # ... and what logging the same three records costs a hand-written loop.
            for logged in (False, True):
                row('plain vec + MCAP' if logged else 'plain vec (no MCAP)', n, n, run_worker(
                    'plain', opts, work / f'{experiment}-mcap-{logged}', experiment=experiment,
                    batch=n, n=n, mcap=logged))
        if 'bridges' in sections:
            batch = opts.bridge_batch
            n = batch_n(experiment, batch)
            for k in (1, 2):
                row(f'{k} graph(s) x (learner + sim_bridge)', batch, n,
                    run_graphs(opts, experiment, batch, n, 'bridge', work / f'bridges{k}',
                               graphs=k))
        if 'targets' in sections:
            res['targets'] = target_rounds(opts, experiment, work)
        if 'iql' in sections:
            res['iql'] = run_worker('iql', opts, work / 'iql', experiment=experiment)
            i = res['iql']
            print(f'  {experiment:18s} IQL gradient steps/s: ours {fmt(i["ours"])}, reference '
                  f'{fmt(i["reference"])} (x{i["ours"] / i["reference"]:.2f}; hidden '
                  f'{i["hidden"]}, batch {i["batch"]}, {i["threads"]} thread(s))', flush=True)
    if 'store' in sections:
        results['store'] = []
        for transitions in opts.store_sizes:
            folder = work / f'store-{transitions}'
            run_worker('store-write', opts, folder, transitions=transitions,
                       episode_len=opts.episode_len)
            s = run_worker('store-sample', opts, folder, episode_len=opts.episode_len)
            results['store'].append(s)
            print(f'  store {s["episodes"]:6d} episodes ({s["store_mib"]:.1f} MiB): index '
                  f'{s["index_mib"]:.2f} MiB, RSS +{s["rss_index_mib"]:.1f} MiB after indexing,'
                  f' +{s["rss_sampling_mib"]:.1f} MiB while sampling 256-batches '
                  f'({s["sample256_ms"]:.2f} ms each)', flush=True)
    results['load_average_end'] = os.getloadavg()
    steal, total = cpu_ticks()
    results['steal_percent'] = 100 * (steal - first_ticks[0]) / max(total - first_ticks[1], 1)
    results['elapsed_s'] = time.monotonic() - started
    print_report(results, opts)
    return results


MULTI_LAYOUTS = {'multi': 'graph 5 procs', 'split': 'graph 3 procs (split)',
                 'bridge': 'graph 2 procs (bridge)'}


def multi_name(layout: str, lanes: int) -> str:
    """Return the row name of a multi-process layout run with `lanes` bridge lanes."""
    return MULTI_LAYOUTS[layout] + ('' if lanes == 1 else f', {lanes} lanes')


def lookup(res: dict[str, Any], name: str, batch: int) -> float:
    """Return the steps/s of a row by name and B (NaN if it was not run)."""
    for r in res['rows']:
        if r['name'] == name and r['B'] == batch:
            return r['steps_per_s']
    return float('nan')


def rounds_text(res: dict[str, Any], batch: int) -> str:
    """Return the steps/s of every recording-off and -on round, as 'a, b, c / d, e, f'."""
    cells = []
    for name in ('graph 1 proc, no recording', 'graph 1 proc, recording'):
        rates = next((r.get('rounds', [r['steps_per_s']]) for r in res['rows']
                      if r['name'] == name and r['B'] == batch), [])
        cells.append(', '.join(fmt(v) for v in rates))
    return ' / '.join(cells)


def ratio(a: float, b: float) -> str:
    """Format a / b."""
    return f'{a / b:.2f}x' if a == a and b == b and b else 'n/a'


def verdict(value: float, target: float) -> str:
    """Return 'met' / 'MISSED' for a ratio against its target."""
    if value != value:
        return 'not run'
    return 'met' if value >= target else 'MISSED'


def print_report(results: dict[str, Any], opts: argparse.Namespace) -> None:
    """Print the Markdown tables: steps/s vs B with ratios, then the targets."""
    print('\n## env steps/s (median of windows) and ratios\n')
    for experiment, res in results['envs'].items():
        n = domain_n(experiment)
        plain1 = lookup(res, 'plain B=1', 1)
        print(f'### {experiment} (domain N = {n}; plain B=1 = {fmt(plain1)} steps/s)\n')
        multis = [multi_name(layout, lanes) for lanes in opts.lanes for layout in MULTI_LAYOUTS]
        print('| B | plain vec | graph 1 proc | 1 proc / plain B=1 | 1 proc / plain vec | '
              + ''.join(f'{name} (/ 1 proc) | ' for name in multis)
              + (' 1 proc before |' if opts.before else ''))
        print('|---|---|---|---|---|' + '---|' * len(multis) + ('---|' if opts.before else ''))
        for batch in sorted(set(opts.batches) | {n}):
            vec = plain1 if batch == 1 else lookup(res, 'plain vec', batch)
            one = lookup(res, 'graph 1 proc', batch)
            line = (f'| {batch} | {fmt(vec)} | {fmt(one)} | {ratio(one, plain1)} | '
                    f'{ratio(one, vec)} | ')
            for name in multis:
                multi = lookup(res, name, batch)
                line += f'{fmt(multi)} ({ratio(multi, one)}) | '
            if opts.before:
                before = lookup(res, 'graph 1 proc (before)', batch)
                line += f' {fmt(before)} (now {ratio(one, before)}) |'
            print(line)
        print()
    print('## targets\n')
    for experiment, res in results['envs'].items():
        if 'targets' in res:
            count = len(res['targets']['rounds'])
            for label, r in res['targets']['ratios'].items():
                print(f'- {experiment}: {label} = {r["median"]:.2f}, median of {count} rounds '
                      f'run in turn ({", ".join(f"{v:.2f}" for v in r["per_round"])}; '
                      f'>= {r["target"]:.1f}: {verdict(r["median"], r["target"])})')
        n = domain_n(experiment)
        plain1 = lookup(res, 'plain B=1', 1)
        one_n = lookup(res, 'graph 1 proc', n)
        vec_n = lookup(res, 'plain vec', n)
        r1, r2 = one_n / plain1, one_n / vec_n
        if r1 == r1 or r2 == r2:
            print(f'- {experiment}: graph 1 proc at B=N={n} / plain B=1 = {r1:.2f} (>= 1.0: '
                  f'{verdict(r1, 1.0)}); / plain vec B={n} = {r2:.2f} (>= 0.7: '
                  f'{verdict(r2, 0.7)})')
        for batch in opts.batches:
            if batch >= 16:
                for name in [multi_name(layout, lanes) for lanes in opts.lanes
                             for layout in MULTI_LAYOUTS]:
                    r = lookup(res, name, batch) / lookup(res, 'graph 1 proc', batch)
                    if r == r:
                        print(f'- {experiment}: {name} / 1 proc at B={batch} = {r:.2f} '
                              f'(>= 1.0: {verdict(r, 1.0)})')
        cost = 1 - (lookup(res, 'graph 1 proc, recording', n)
                    / lookup(res, 'graph 1 proc, no recording', n))
        if cost == cost:
            print(f'- {experiment}: MCAP recording costs {100 * cost:.1f}% of the graph\'s '
                  f'throughput at B=N={n} (< 10%: {"met" if cost < 0.10 else "MISSED"}; '
                  f'rounds off / on: {rounds_text(res, n)})')
        shares = next((r.get('round_shares') for r in res['rows']
                       if r['name'] == 'graph 1 proc, recording' and r['B'] == n), None)
        if shares:
            print(f'- {experiment}: time inside the store writer, measured by the rollout in '
                  f'the same runs: {", ".join(f"{100 * v:.1f}%" for v in shares)} of the '
                  f'one-process graph\'s time (< 10%: '
                  f'{"met" if max(shares) < 0.10 else "MISSED"})')
        cost = 1 - lookup(res, 'plain vec + MCAP', n) / lookup(res, 'plain vec (no MCAP)', n)
        if cost == cost:
            print(f'- {experiment}: logging to MCAP (encode + write) costs {100 * cost:.1f}% '
                  f'of the plain vec loop (for reference: a hand-written loop pays the '
                  f'encoding the graph already does)')
        if 'iql' in res:
            r = res['iql']['ours'] / res['iql']['reference']
            print(f'- {experiment}: IQL gradient steps/s ours / reference = {r:.2f} '
                  f'(>= 1.0: {verdict(r, 1.0)})')
    if results.get('store'):
        print('\n## memory vs store size (store on disk)\n')
        print('| episodes | transitions | store MiB | index MiB | RSS after index | '
              'RSS growth while sampling | sample(256) |')
        print('|---|---|---|---|---|---|---|')
        for s in results['store']:
            print(f'| {s["episodes"]} | {s["transitions"]} | {s["store_mib"]:.1f} | '
                  f'{s["index_mib"]:.2f} | +{s["rss_index_mib"]:.1f} MiB | '
                  f'+{s["rss_sampling_mib"]:.1f} MiB | {s["sample256_ms"]:.2f} ms |')
    la = results['load_average_end']
    print(f'\n(load average at the end {la[0]:.1f}; {results["cpu_count"]} cores; '
          f'{results["elapsed_s"]:.0f} s in all; CPU time stolen by the host '
          f'{results["steal_percent"]:.0f}%; numbers from this one run)')


def main() -> None:
    """Parse arguments; run a worker or the whole benchmark."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--envs', nargs='+', default=list(EXPERIMENTS), choices=EXPERIMENTS)
    parser.add_argument('--batches', type=int, nargs='+', default=[1, 4, 16, 64])
    parser.add_argument('--sections', nargs='+', default=list(SECTIONS), choices=SECTIONS)
    parser.add_argument('--seconds', type=float, default=4.0,
                        help='minimum length of one measurement window')
    parser.add_argument('--repeats', type=int, default=3, help='windows per row (median)')
    parser.add_argument('--timeout', type=float, default=90.0, help='seconds per row at most')
    parser.add_argument('--quick', action='store_true',
                        help='1.5 s windows x 3, two store sizes')
    parser.add_argument('--executor', default='events', choices=('single', 'events'),
                        help='executor of the graph processes')
    parser.add_argument('--lanes', type=int, nargs='+', default=[1, 2],
                        help='sim_bridge lanes (states in flight) of the multi-process rows')
    parser.add_argument('--mcap-rounds', type=int, default=3,
                        help='graph runs with recording off and on, in turn (median round)')
    parser.add_argument('--learning', action='store_true',
                        help='let the policies learn during the rows (default: a fixed policy, '
                        f'lr {FIXED_POLICY_LR:g}, so every row steps episodes of one length)')
    parser.add_argument('--target-rounds', type=int, default=3,
                        help='rounds of the rows the targets compare, run in turn (median)')
    parser.add_argument('--bridge-batch', type=int, default=16)
    parser.add_argument('--store-sizes', type=int, nargs='+',
                        default=[50_000, 200_000, 800_000])
    parser.add_argument('--episode-len', type=int, default=200)
    parser.add_argument('--before', default=None,
                        help='another source tree: also run the graph rows from it')
    parser.add_argument('--before-executor', default='events', choices=('single', 'events'),
                        help='executor of the --before rows (single for trees without the '
                        'executor parameter)')
    parser.add_argument('--domain', type=int, default=int(os.environ.get('ROS_DOMAIN_ID',
                                                                         '160') or 160),
                        help='first ROS domain id (up to 3 more are used)')
    parser.add_argument('--work', default=None, help='work directory (default: a temp dir)')
    parser.add_argument('--out', default=None, help='also write every result as JSON here')
    parser.add_argument('--worker', default=None, choices=tuple(WORKERS), help=argparse.SUPPRESS)
    parser.add_argument('--experiment', default='half_cheetah', help=argparse.SUPPRESS)
    parser.add_argument('--batch', type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument('--n', type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument('--mcap', action='store_true', help=argparse.SUPPRESS)
    parser.add_argument('--lr', type=float, default=None, help=argparse.SUPPRESS)
    parser.add_argument('--transitions', type=int, default=0, help=argparse.SUPPRESS)
    opts = parser.parse_args()
    # Clean up the children on SIGTERM, and on SIGINT also when started in the background.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    if opts.worker:
        print(json.dumps(WORKERS[opts.worker](opts)))
        return
    opts.lr = None if opts.learning else FIXED_POLICY_LR
    if opts.quick:
        opts.seconds, opts.repeats = 1.5, 3
        opts.store_sizes = [50_000, 200_000]
    results = orchestrate(opts)
    if opts.out:
        Path(opts.out).write_text(json.dumps(results, indent=1, default=str))


if __name__ == '__main__':
    main()
