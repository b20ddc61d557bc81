"""Step a batch of B environments of one id together, with explicit episode boundaries.

No autoreset: a finished slot idles until ``reset([i])``, so a caller can collect batches of
one policy version. Slot ``i`` is seeded once with ``slot_seed(seed, i)``, independent of B.
Backends give the same results at different speeds (docs/environments.md): ``batched`` (the
default: one object steps all slots where the id has one, BATCHED_ENTRY_POINTS, else as
``loop``), ``loop`` (per-slot gym envs), ``gym_sync`` and ``gym_async``; ``shards`` K > 1 runs
batched or loop over K groups of slots, K - 1 in worker processes.
"""

from __future__ import annotations

import functools
import os
import pickle
import time
from typing import Any, Callable, NamedTuple, Sequence

import gymnasium
from gymnasium import spaces
import numpy as np

from sim_bridge.envs import batched_slots, check_env_id
from sim_bridge.envs.common import (InvalidActionError, InvalidParameterError, rng_state,
                                    set_rng_state, SlotBackend, SlotSteps)

BACKENDS = ('batched', 'loop', 'gym_sync', 'gym_async')
DEFAULT_BACKEND = 'batched'
IN_PROCESS_BACKENDS = ('batched', 'loop')
"""The backends that step any subset of the active slots, and can be sharded."""
# Key under which _IdleWrapper passes a slot's true step result through gymnasium's
# vector info merging (an object array keeps each slot's dict and flags untouched).
_SLOT_KEY = 'mixcvar_slot'
# Seconds each end of a shard's socket polls for the next message before it blocks: a blocked
# process's wake-up at every step is what it saves (docs/environments.md, "Shards").
SPIN_ENV = 'MIXCVAR_SHARD_SPIN_S'
DEFAULT_SPIN_S = 0.002


def shard_spin_seconds(environ: dict[str, str] | None = None) -> float:
    """Return the shard sockets' poll time from MIXCVAR_SHARD_SPIN_S (0 blocks at once)."""
    text = (os.environ if environ is None else environ).get(SPIN_ENV, '').strip()
    try:
        seconds = float(text) if text else DEFAULT_SPIN_S
    except ValueError:
        seconds = -1.0
    if not 0.0 <= seconds <= 1.0:
        raise InvalidParameterError(f'{SPIN_ENV} must be seconds in [0, 1], got {text!r}')
    return seconds


def _await(conn: Any, seconds: float) -> None:
    """Poll conn for up to seconds; return early once a message is there."""
    if seconds <= 0:
        return
    deadline = time.perf_counter() + seconds
    while not conn.poll(0) and time.perf_counter() < deadline:
        pass


class VectorStep(NamedTuple):
    """The result of one VectorEnv.step over all B slots."""

    obs: np.ndarray
    """(B, *obs_shape): next observation; a slot that just ended has its final one."""
    reward: np.ndarray
    """(B,) float64, 0 for slots that did not step."""
    terminated: np.ndarray
    """(B,) bool."""
    truncated: np.ndarray
    """(B,) bool."""
    stepped: np.ndarray
    """(B,) bool: which slots actually stepped in this call."""
    infos: list[dict[str, Any]]
    """Per-slot info of this step ({} for slots that did not step)."""


class _SlotResult(NamedTuple):
    """One slot's outcome, carried through gymnasium vector envs by _IdleWrapper."""

    stepped: bool
    terminated: bool
    truncated: bool
    info: dict[str, Any]


def slot_seed(seed: int, slot: int, stream: int = 0) -> int:
    """Return the seed of slot ``slot``'s first reset: child ``slot`` of SeedSequence(seed).

    ``stream`` k > 0 gives independent streams (child (slot, k)): a bridge restarted without
    a state to resume from draws new episodes, never repeats of the ones it already ran.
    """
    key = (slot,) if stream == 0 else (slot, stream)
    sequence = np.random.SeedSequence(seed, spawn_key=key)
    return int(sequence.generate_state(1, dtype=np.uint64)[0])


def _make_env(env_id: str, env_kwargs: dict[str, Any]) -> gymnasium.Env:
    """Create one slot's environment (no passive checker: the VectorEnv validates)."""
    # Imported for the side effect of registering the ids in a fresh worker process.
    import sim_bridge.envs  # noqa: F401

    return gymnasium.make(env_id, disable_env_checker=True, **env_kwargs)


class _IdleWrapper(gymnasium.Wrapper):
    """Make a finished env a no-op inside gymnasium's vector envs.

    gymnasium steps every sub-env on every call and, with autoreset disabled, asserts
    that none is stepped after it ended. This wrapper reports terminated/truncated as
    False to gymnasium, passes the true flags in ``info[_SLOT_KEY]``, and ignores steps
    (returning its last observation and reward 0) while its episode is over.
    """

    def __init__(self, env: gymnasium.Env) -> None:
        """Wrap ``env``; it starts idle until its first reset."""
        super().__init__(env)
        self._idle = True
        self._last_obs: Any = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        """Reset the env and become active."""
        obs, info = self.env.reset(**kwargs)
        self._idle = False
        self._last_obs = obs
        return obs, {_SLOT_KEY: _SlotResult(False, False, False, info)}

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Step the env, or do nothing if its episode is over."""
        if self._idle:
            obs = self._last_obs
            if obs is None:
                obs = self.observation_space.sample() * 0
            return obs, 0.0, False, False, {_SLOT_KEY: _SlotResult(False, False, False, {})}
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._last_obs = obs
        self._idle = bool(terminated or truncated)
        result = _SlotResult(True, bool(terminated), bool(truncated), info)
        return obs, float(reward), False, False, {_SLOT_KEY: result}


def _wrapped_env(env_id: str, env_kwargs: dict[str, Any]) -> gymnasium.Env:
    """Create one slot's env wrapped for gymnasium's vector envs (picklable factory)."""
    return _IdleWrapper(_make_env(env_id, env_kwargs))


def _slot_arrays(space: spaces.Space, count: int) -> SlotSteps:
    """Return a SlotSteps of ``count`` slots that did not step (zeros, no infos)."""
    return SlotSteps(np.zeros((count, *space.shape), dtype=space.dtype), np.zeros(count),
                     np.zeros(count, dtype=bool), np.zeros(count, dtype=bool),
                     [{} for _ in range(count)])


class _LoopBackend:
    """The slots' envs in this process, only the active ones stepped."""

    def __init__(self, env_id: str, num_envs: int, env_kwargs: dict[str, Any]) -> None:
        """Create ``num_envs`` envs."""
        self.envs = [_make_env(env_id, env_kwargs) for _ in range(num_envs)]
        first = self.envs[0]
        self.observation_space = first.observation_space
        self.action_space = first.action_space
        self.dt = _control_period(first)

    def reset(self, slots: Sequence[int], seeds: Sequence[int | None],
              options: Sequence[dict[str, Any] | None] | None = None
              ) -> list[tuple[Any, dict[str, Any]]]:
        """Reset the given slots (each with its reset options); return their (obs, info)."""
        options = options if options is not None else [None] * len(slots)
        return [self.envs[i].reset(seed=s, options=o) for i, s, o in zip(slots, seeds, options)]

    def step(self, actions: np.ndarray, active: np.ndarray) -> SlotSteps:
        """Step the active slots, each env on its own."""
        out = _slot_arrays(self.observation_space, len(self.envs))
        for i in np.flatnonzero(active).tolist():
            obs, out.reward[i], out.terminated[i], out.truncated[i], out.infos[i] = \
                self.envs[i].step(actions[i])
            out.obs[i] = obs
        return out

    def rng_states(self) -> list[dict[str, Any]]:
        """Return every env's rng_state()."""
        return [rng_state(env) for env in self.envs]

    def set_rng_states(self, states: Sequence[dict[str, Any]]) -> None:
        """Put every env's generators back (restore)."""
        for env, state in zip(self.envs, states):
            set_rng_state(env, state)

    def close(self) -> None:
        """Close every env."""
        for env in self.envs:
            env.close()


def _control_period(env: gymnasium.Env) -> float:
    """Return an env's seconds per step (MuJoCo: frame_skip * timestep), 0 if it has none."""
    return float(getattr(env.unwrapped, 'dt', 0.0) or 0.0)


def _slot_backend(env_id: str, num_envs: int, env_kwargs: dict[str, Any],
                  batched: bool) -> SlotBackend:
    """Return the in-process backend of ``num_envs`` slots: batched where the id has one."""
    cls = batched_slots(env_id) if batched else None
    if cls is not None:
        return cls(num_envs, env_kwargs)
    return _LoopBackend(env_id, num_envs, env_kwargs)


def _shard_worker(conn: Any) -> None:
    """Run one shard's envs in a worker process: answer each command on the connection.

    Steps travel as raw array bytes (b'S', dtype, active flags, actions; the answer b'O' +
    rewards, flags and observations, then the info dicts): pickling arrays costs more than
    a cheap env step. Other commands are pickled tuples from the parent that started us.
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)    # Ctrl-C is the parent's; it closes us
    env_id, count, env_kwargs, batched, spin_s = pickle.loads(conn.recv_bytes())
    backend = _slot_backend(env_id, count, env_kwargs, batched)
    space = backend.action_space
    obs_dtype = backend.observation_space.dtype
    try:
        while True:
            _await(conn, spin_s)
            message = conn.recv_bytes()
            try:
                if message[:1] == b'S':             # b'S', the actions' dtype char, ...
                    active = np.frombuffer(message, bool, count, 2)
                    actions = np.frombuffer(message, np.dtype(chr(message[1])),
                                            offset=2 + count).reshape((count,) + space.shape)
                    out = backend.step(actions, active) if active.any() else None
                    rows = np.flatnonzero(active)
                    if out is None:
                        conn.send_bytes(b'O')
                        conn.send([])
                        continue
                    conn.send_bytes(b'O' + out.reward[rows].astype(np.float64).tobytes()
                                    + out.terminated[rows].astype(bool).tobytes()
                                    + out.truncated[rows].astype(bool).tobytes()
                                    + out.obs[rows].astype(obs_dtype).tobytes())
                    conn.send([out.infos[i] for i in rows.tolist()])
                    continue
                command, args = pickle.loads(message)
                if command == 'close':
                    break
                if command == 'reset':
                    answer = backend.reset(*args)
                elif command == 'rng_get':
                    answer = backend.rng_states()
                else:                               # 'rng_set'
                    backend.set_rng_states(args[0])
                    answer = None
            except Exception as exc:                # the parent raises it as its own
                conn.send_bytes(b'E' + pickle.dumps(exc))
                continue
            conn.send_bytes(b'O' + pickle.dumps(answer))
    except (EOFError, KeyboardInterrupt):
        pass                                        # the parent went away or was stopped
    finally:
        backend.close()
        conn.close()


class _ShardedBackend:
    """The slots split into K contiguous shards: shard 0 here, the others in worker processes.

    A step sends each busy worker its shard's actions, steps shard 0 meanwhile, then collects
    the workers' results, so K shards use K cores. Each shard is a batched or loop backend of
    its slots, with the other backends' seeds: the results are the same, only where the
    slots step differs.
    """

    def __init__(self, env_id: str, num_envs: int, env_kwargs: dict[str, Any],
                 shards: int, batched: bool) -> None:
        """Start shards - 1 worker processes (spawned: no state of this process is copied)."""
        import socket
        import subprocess
        import sys
        from multiprocessing.connection import Connection

        if not 2 <= shards <= num_envs:
            raise InvalidParameterError(f'shards must be in [2, num_envs={num_envs}], got '
                                        f'{shards}')
        self.spin_s = shard_spin_seconds()
        bounds = np.linspace(0, num_envs, shards + 1).round().astype(int)
        self.ranges = [range(a, b) for a, b in zip(bounds[:-1], bounds[1:])]
        self.local = _slot_backend(env_id, len(self.ranges[0]), env_kwargs, batched)
        self.observation_space = space = self.local.observation_space
        self.action_space = self.local.action_space
        self.dt = self.local.dt
        self.num_envs = num_envs
        self.obs_dtype, self.obs_shape = space.dtype, space.shape
        # Plain subprocesses (python -m sim_bridge.vector FD), not multiprocessing: nothing
        # of the caller's main module is imported again, whatever started it.
        self.pipes: list[Connection] = []
        self.workers: list[subprocess.Popen] = []
        for shard in self.ranges[1:]:
            ours, theirs = socket.socketpair()
            worker = subprocess.Popen([sys.executable, '-m', 'sim_bridge.vector',
                                       str(theirs.fileno())], pass_fds=(theirs.fileno(),))
            theirs.close()
            pipe = Connection(ours.detach())
            pipe.send_bytes(pickle.dumps((env_id, len(shard), env_kwargs, batched,
                                          self.spin_s)))
            self.pipes.append(pipe)
            self.workers.append(worker)

    def _ask(self, requests: dict[int, tuple[str, tuple]]) -> dict[int, Any]:
        """Send each worker (by shard index >= 1) its command; return the answers."""
        for k, request in requests.items():
            self.pipes[k - 1].send_bytes(pickle.dumps(request))
        return {k: pickle.loads(self._answer(k)) for k in requests}

    def _answer(self, k: int) -> bytes:
        """Return worker k's next answer (without its b'O'); raise the error it sent."""
        try:
            _await(self.pipes[k - 1], self.spin_s)
            message = self.pipes[k - 1].recv_bytes()
        except EOFError:
            raise RuntimeError(f'sim_bridge shard {k} (pid {self.workers[k - 1].pid}) '
                               f'exited with {self.workers[k - 1].poll()}') from None
        if message[:1] == b'E':
            raise pickle.loads(message[1:])
        return message[1:]

    def _split(self, slots: Sequence[int]) -> dict[int, list[int]]:
        """Return each shard's local indices of the given slots."""
        out: dict[int, list[int]] = {}
        for i in slots:
            k = next(k for k, r in enumerate(self.ranges) if i in r)
            out.setdefault(k, []).append(i - self.ranges[k].start)
        return out

    def reset(self, slots: Sequence[int], seeds: Sequence[int | None],
              options: Sequence[dict[str, Any] | None] | None = None
              ) -> list[tuple[Any, dict[str, Any]]]:
        """Reset the given slots in their shards; return their (obs, info) in order."""
        seed_of = dict(zip(slots, seeds))
        option_of = dict(zip(slots, options if options is not None else [None] * len(slots)))
        by_shard = self._split(slots)

        def args(k: int, local: list[int]) -> tuple:
            where = [self.ranges[k].start + i for i in local]
            return local, [seed_of[i] for i in where], [option_of[i] for i in where]

        requests = {k: ('reset', args(k, local)) for k, local in by_shard.items() if k}
        for k, request in requests.items():
            self.pipes[k - 1].send_bytes(pickle.dumps(request))
        results: dict[int, Any] = {}
        if 0 in by_shard:
            results[0] = self.local.reset(*args(0, by_shard[0]))
        results.update({k: pickle.loads(self._answer(k)) for k in requests})
        where = {self.ranges[k].start + i: (k, n) for k, local in by_shard.items()
                 for n, i in enumerate(local)}
        return [results[where[i][0]][where[i][1]] for i in slots]

    def step(self, actions: np.ndarray, active: np.ndarray) -> SlotSteps:
        """Step the active slots of every shard at once."""
        busy = [k for k, r in enumerate(self.ranges) if k and active[r.start:r.stop].any()]
        head = b'S' + actions.dtype.char.encode()
        for k in busy:
            r = self.ranges[k]
            self.pipes[k - 1].send_bytes(head + active[r.start:r.stop].tobytes()
                                         + np.ascontiguousarray(actions[r.start:r.stop])
                                         .tobytes())
        out = _slot_arrays(self.observation_space, self.num_envs)
        first = self.ranges[0]
        if active[first.start:first.stop].any():
            local = self.local.step(actions[first.start:first.stop],
                                    active[first.start:first.stop])
            for whole, part in zip(out[:4], local[:4]):
                whole[first.start:first.stop] = part
            out.infos[first.start:first.stop] = local.infos
        for k in busy:
            r = self.ranges[k]
            self._fill(out, self._answer(k), r.start + np.flatnonzero(active[r.start:r.stop]),
                       self.pipes[k - 1].recv())
        return out

    def _fill(self, out: SlotSteps, data: bytes, rows: np.ndarray, infos: list) -> None:
        """Put a worker's step answer (its stepped slots, in order) into ``out``'s rows."""
        n = len(infos)
        out.reward[rows] = np.frombuffer(data, np.float64, n)
        flags = np.frombuffer(data, bool, 2 * n, 8 * n).reshape(2, n)
        out.terminated[rows], out.truncated[rows] = flags
        out.obs[rows] = np.frombuffer(data, self.obs_dtype, offset=10 * n).reshape(
            (n,) + self.obs_shape)
        for i, info in zip(rows.tolist(), infos):
            out.infos[i] = info

    def rng_states(self) -> list[dict[str, Any]]:
        """Return every slot's generator state (for snapshots)."""
        answers = self._ask({k: ('rng_get', ()) for k in range(1, len(self.ranges))})
        return self.local.rng_states() + [
            state for k in range(1, len(self.ranges)) for state in answers[k]]

    def set_rng_states(self, states: Sequence[dict[str, Any]]) -> None:
        """Put every slot's generators back (restore)."""
        self.local.set_rng_states(states[:len(self.ranges[0])])
        self._ask({k: ('rng_set', (list(states[r.start:r.stop]),))
                   for k, r in enumerate(self.ranges) if k})

    def close(self) -> None:
        """Stop the workers (they close their envs), then close shard 0."""
        import subprocess

        for pipe in self.pipes:
            try:
                pipe.send_bytes(pickle.dumps(('close', ())))
            except (BrokenPipeError, OSError):
                pass                            # already gone
        for worker in self.workers:
            try:
                worker.wait(timeout=5)
            except subprocess.TimeoutExpired:
                worker.kill()
                worker.wait()
        for pipe in self.pipes:
            pipe.close()
        self.local.close()


class _GymVectorBackend:
    """gymnasium's SyncVectorEnv or AsyncVectorEnv with autoreset disabled."""

    def __init__(self, env_id: str, num_envs: int, env_kwargs: dict[str, Any],
                 asynchronous: bool) -> None:
        """Create the gymnasium vector env of ``num_envs`` wrapped envs."""
        # A probe env in this process fails fast, with our own exception types, on bad
        # kwargs (a worker process would report them as a generic error).
        probe = _make_env(env_id, env_kwargs)
        probe.close()
        self.observation_space = probe.observation_space
        self.action_space = probe.action_space
        self.dt = _control_period(probe)
        self.asynchronous = asynchronous
        fns: list[Callable[[], gymnasium.Env]] = [
            functools.partial(_wrapped_env, env_id, env_kwargs) for _ in range(num_envs)]
        mode = gymnasium.vector.AutoresetMode.DISABLED
        self.num_envs = num_envs
        self.vec: gymnasium.vector.VectorEnv
        if asynchronous:
            self.vec = gymnasium.vector.AsyncVectorEnv(fns, autoreset_mode=mode)
        else:
            self.vec = gymnasium.vector.SyncVectorEnv(fns, autoreset_mode=mode)

    def reset(self, slots: Sequence[int], seeds: Sequence[int | None],
              options: Sequence[dict[str, Any] | None] | None = None
              ) -> list[tuple[Any, dict[str, Any]]]:
        """Reset the given slots through reset_mask; return their (obs, info)."""
        if options is not None and any(o for o in options):
            raise InvalidParameterError('per-slot reset options need the batched or loop '
                                        'backend: gymnasium\'s vector envs take one options '
                                        'dict')
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[list(slots)] = True
        seed_list: list[int | None] = [None] * self.num_envs
        for i, s in zip(slots, seeds):
            seed_list[i] = s
        obs, infos = self.vec.reset(seed=seed_list, options={'reset_mask': mask})
        return [(obs[i], infos[_SLOT_KEY][i].info) for i in slots]

    def step(self, actions: np.ndarray, active: np.ndarray) -> SlotSteps:
        """Step all slots (idle ones are no-ops inside _IdleWrapper)."""
        obs, reward, _, _, infos = self.vec.step(actions)
        out = _slot_arrays(self.observation_space, self.num_envs)
        for i in range(self.num_envs):
            slot: _SlotResult = infos[_SLOT_KEY][i]
            if slot.stepped:
                out.obs[i], out.reward[i] = obs[i], reward[i]
                out.terminated[i], out.truncated[i], out.infos[i] = (
                    slot.terminated, slot.truncated, slot.info)
        return out

    def rng_states(self) -> list[dict[str, Any]]:
        """Return every env's rng_state() (gym_sync: the envs are in this process)."""
        return [rng_state(env) for env in self._envs()]

    def set_rng_states(self, states: Sequence[dict[str, Any]]) -> None:
        """Put every env's generators back (restore)."""
        for env, state in zip(self._envs(), states):
            set_rng_state(env, state)

    def _envs(self) -> list[gymnasium.Env]:
        """Return the envs of a SyncVectorEnv; AsyncVectorEnv's run in workers."""
        if self.asynchronous:
            raise InvalidParameterError('snapshots need the envs in this process; the '
                                        "'gym_async' backend runs them in workers")
        return list(self.vec.envs)

    def close(self) -> None:
        """Close the gymnasium vector env (and its workers)."""
        self.vec.close()


class VectorEnv:
    """B environments of one id, stepped together, each slot idle until told to reset."""

    def __init__(self, env_id: str, num_envs: int, seed: int,
                 env_kwargs: dict[str, Any] | None = None,
                 backend: str = DEFAULT_BACKEND, stream: int = 0, shards: int = 1) -> None:
        """Create ``num_envs`` environments of ``env_id`` (kwargs ``env_kwargs``).

        ``stream`` selects independent seed streams for the slots (slot_seed); 0 is the
        default, which every earlier result used. ``shards`` > 1 (batched or loop backend)
        steps the slots in that many processes, the same envs and results.
        """
        check_env_id(env_id)
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) \
                or num_envs < 1:
            raise InvalidParameterError(f'num_envs must be a positive integer, got {num_envs!r}')
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise InvalidParameterError(f'seed must be a non-negative integer, got {seed!r}')
        if backend not in BACKENDS:
            raise InvalidParameterError(f'backend must be one of {BACKENDS}, got {backend!r}')
        if isinstance(shards, bool) or not isinstance(shards, (int, np.integer)) or not (
                1 <= shards <= num_envs) or (shards > 1 and backend not in IN_PROCESS_BACKENDS):
            raise InvalidParameterError(f'shards must be an integer in [1, num_envs={num_envs}] '
                                        f'(more than 1 with the batched or loop backend), got '
                                        f'{shards!r}')
        self.shards = int(shards)
        self.env_id = env_id
        self.num_envs = int(num_envs)
        self.seed = int(seed)
        self.stream = int(stream)
        self.backend = backend
        self.env_kwargs = dict(env_kwargs or {})
        self.batched = backend == 'batched' and batched_slots(env_id) is not None
        """Whether one object steps the slots (of each shard), not one gym env per slot."""
        self._backend: SlotBackend
        if self.shards > 1:
            self._backend = _ShardedBackend(env_id, self.num_envs, self.env_kwargs, self.shards,
                                            self.batched)
        elif backend in IN_PROCESS_BACKENDS:
            self._backend = _slot_backend(env_id, self.num_envs, self.env_kwargs, self.batched)
        else:
            self._backend = _GymVectorBackend(env_id, self.num_envs, self.env_kwargs,
                                              asynchronous=backend == 'gym_async')
        self.single_observation_space: spaces.Space = self._backend.observation_space
        self.single_action_space: spaces.Space = self._backend.action_space
        # Control period in seconds (MuJoCo: frame_skip * timestep); 0 where the env has none.
        self.dt = float(self._backend.dt)
        if not isinstance(self.single_action_space, (spaces.Discrete, spaces.Box)):
            self._backend.close()
            raise InvalidParameterError(
                f'{env_id}: only Discrete and Box action spaces are supported, '
                f'got {self.single_action_space}')
        if isinstance(self.single_action_space, spaces.Box):
            self._low = self.single_action_space.low.reshape(-1).astype(np.float64)
            self._high = self.single_action_space.high.reshape(-1).astype(np.float64)
            self._bounded = bool(np.isfinite(self._low).all() and np.isfinite(self._high).all())
        obs_space = self.single_observation_space
        self._obs = np.zeros((self.num_envs, *obs_space.shape), dtype=obs_space.dtype)
        self.active = np.zeros(self.num_envs, dtype=bool)
        self.episode_index = np.full(self.num_envs, -1, dtype=np.int64)
        """Index of each slot's current (or last) episode, -1 before its first reset."""
        self.episode_steps = np.zeros(self.num_envs, dtype=np.int64)
        """Steps taken in each slot's current (or last) episode."""
        self.reset_infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        """Each slot's info from its latest reset."""
        self._seeded = np.zeros(self.num_envs, dtype=bool)
        self._closed = False

    def reset(self, slots: Sequence[int] | None = None,
              options: Sequence[dict[str, Any] | None] | None = None) -> np.ndarray:
        """Start a new episode in ``slots`` (all if None); return the obs of ALL slots.

        ``options``: one reset-options dict (or None) per chosen slot, e.g. the Driving Game's
        context. Resetting a slot that is inside an episode abandons that episode.
        """
        self._check_open()
        chosen = list(range(self.num_envs)) if slots is None else self._check_slots(slots)
        if not chosen:
            return self._obs.copy()
        if options is not None and len(options) != len(chosen):
            raise InvalidParameterError(f'options must hold one entry per slot reset '
                                        f'({len(chosen)}), got {len(options)}')
        seeds: list[int | None] = []
        for i in chosen:
            seeds.append(None if self._seeded[i] else slot_seed(self.seed, i, self.stream))
            self._seeded[i] = True
        for i, (obs, info) in zip(chosen, self._backend.reset(chosen, seeds, options)):
            self._obs[i] = obs
            self.reset_infos[i] = info
            self.active[i] = True
            self.episode_index[i] += 1
            self.episode_steps[i] = 0
        return self._obs.copy()

    def step(self, actions: np.ndarray, mask: np.ndarray | None = None) -> VectorStep:
        """Step every active slot (only those in ``mask`` if given) with its action.

        The actions of idle slots and of slots outside ``mask`` are ignored: those slots keep
        their state, so a caller can step groups of slots at different times.
        """
        self._check_open()
        active = self.active.copy()
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape != (self.num_envs,) or mask.dtype != bool:
                raise InvalidParameterError(f'mask must be a bool array of shape '
                                            f'({self.num_envs},), got {mask.dtype} {mask.shape}')
            if self.backend not in IN_PROCESS_BACKENDS and np.any(active & ~mask):
                raise InvalidParameterError(f'the {self.backend!r} backend steps every active '
                                            f'slot; stepping some of them needs \'loop\' or '
                                            f'\'batched\'')
            active &= mask
        batch = self._check_actions(actions, active)
        count = np.count_nonzero(active)        # (ndarray.any/all cost a Python call more)
        if count == 0:
            out = _slot_arrays(self.single_observation_space, self.num_envs)
            return VectorStep(self._obs.copy(), out.reward, out.terminated, out.truncated,
                              active, out.infos)
        out = self._backend.step(batch, active)
        # Every backend steps exactly the active slots; rows of the others are not results.
        if count == self.num_envs:
            self._obs[:] = out.obs
            reward = np.asarray(out.reward, dtype=np.float64)
            terminated = np.asarray(out.terminated, dtype=bool)
            truncated = np.asarray(out.truncated, dtype=bool)
            self.episode_steps += 1
        else:
            self._obs[active] = out.obs[active]
            reward = np.where(active, out.reward, 0.0)
            terminated, truncated = out.terminated & active, out.truncated & active
            self.episode_steps[active] += 1
        self.active[terminated | truncated] = False
        return VectorStep(self._obs.copy(), reward, terminated, truncated, active, out.infos)

    def snapshot(self) -> dict[str, Any]:
        """Return the state that the next episodes depend on; every slot must be idle.

        Between episodes a slot is its generators and counters (a reset rebuilds the rest),
        so ``restore`` of a snapshot makes the following episodes repeat exactly.
        """
        self._check_open()
        if self.active.any():
            busy = np.flatnonzero(self.active).tolist()
            raise InvalidParameterError(f'snapshot needs every slot idle; slots {busy} are in '
                                        f'an episode')
        return {'env_id': self.env_id, 'num_envs': self.num_envs, 'seed': self.seed,
                'stream': self.stream, 'seeded': self._seeded.copy(),
                'episode_index': self.episode_index.copy(),
                'episode_steps': self.episode_steps.copy(), 'obs': self._obs.copy(),
                'slots': self._backend.rng_states()}

    def restore(self, state: dict[str, Any]) -> None:
        """Return to a snapshot() of a VectorEnv of the same id, size and seed."""
        self._check_open()
        for key in ('env_id', 'num_envs', 'seed'):
            if state[key] != getattr(self, key):
                raise InvalidParameterError(f'snapshot of {key} {state[key]!r} does not fit '
                                            f'this VectorEnv ({getattr(self, key)!r})')
        self._backend.set_rng_states(state['slots'])
        self.stream = int(state['stream'])
        self._seeded[:] = state['seeded']
        self.episode_index[:] = state['episode_index']
        self.episode_steps[:] = state['episode_steps']
        self._obs[:] = state['obs']
        self.active[:] = False

    @property
    def observations(self) -> np.ndarray:
        """Return a copy of every slot's current observation, shape (B, *obs_shape)."""
        return self._obs.copy()

    def close(self) -> None:
        """Close every environment (and worker processes); further calls raise."""
        if not self._closed:
            self._closed = True
            self.active[:] = False
            self._backend.close()

    def __enter__(self) -> VectorEnv:
        """Return self (use as a context manager to close on exit)."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Close the environments."""
        self.close()

    def _check_open(self) -> None:
        """Raise if close() was called."""
        if self._closed:
            raise RuntimeError('VectorEnv is closed')

    def _check_slots(self, slots: Sequence[int]) -> list[int]:
        """Return ``slots`` as a list of distinct valid slot indices, else raise."""
        chosen: list[int] = []
        for slot in slots:
            if isinstance(slot, (bool, np.bool_)) or not isinstance(slot, (int, np.integer)) \
                    or not 0 <= slot < self.num_envs:
                raise InvalidParameterError(
                    f'slot {slot!r} is not an index in 0..{self.num_envs - 1}')
            if int(slot) in chosen:
                raise InvalidParameterError(f'slot {slot} is listed twice')
            chosen.append(int(slot))
        return chosen

    def _check_actions(self, actions: Any, active: np.ndarray) -> np.ndarray:
        """Validate the batch of actions; bounds are checked for the slots to step only."""
        if not isinstance(actions, np.ndarray):
            raise InvalidActionError(
                f'actions must be a numpy array, got {type(actions).__name__}')
        space = self.single_action_space
        expected = (self.num_envs, *space.shape)
        if actions.shape != expected:
            raise InvalidActionError(
                f'actions must have shape {expected} (num_envs, *action_shape), '
                f'got {actions.shape}')
        if isinstance(space, spaces.Discrete):
            if actions.dtype.kind not in 'iu':
                raise InvalidActionError(
                    f'actions for {space} must have an integer dtype, got {actions.dtype}')
            low, high = space.start, space.start + space.n - 1
            bad = active & ((actions < low) | (actions > high))
            if bad.any():
                slots = np.flatnonzero(bad).tolist()
                raise InvalidActionError(
                    f'actions {actions[bad].tolist()} of slots {slots} are outside {space} '
                    f'(valid: {low}..{high})')
            return actions
        assert isinstance(space, spaces.Box)
        if actions.dtype.kind != 'f':
            raise InvalidActionError(
                f'actions for {space} must have a floating dtype, got {actions.dtype}')
        flat = actions.reshape(self.num_envs, -1)
        # NaN fails both comparisons; infinities need their own test only for open bounds.
        inside = (flat >= self._low) & (flat <= self._high)
        if not self._bounded:
            inside &= np.isfinite(flat)
        if np.count_nonzero(inside) == inside.size:     # the common case: every action fits
            return actions
        bad = active & ~inside.all(axis=1)
        if np.count_nonzero(bad):
            slots = np.flatnonzero(bad).tolist()
            raise InvalidActionError(
                f'actions of slots {slots} are non-finite or outside the bounds '
                f'[{space.low.tolist()}, {space.high.tolist()}]: {actions[bad].tolist()}')
        return actions


if __name__ == '__main__':      # a shard's worker process (_ShardedBackend): FD of its socket
    import sys
    from multiprocessing.connection import Connection
    _shard_worker(Connection(int(sys.argv[1])))
