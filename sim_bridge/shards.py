"""Sharded stepping: the slots in K contiguous groups, K - 1 of them in worker processes.

The bridge starts each worker as `python -m sim_bridge.shards FD` (a socket it holds); both
ends poll for the next message for MIXCVAR_SHARD_SPIN_S before blocking.
"""

from __future__ import annotations

import os
import pickle
import time
from typing import Any, Sequence

import numpy as np

from sim_bridge.backends import slot_arrays, slot_backend
from sim_bridge.envs.common import InvalidParameterError, SlotSteps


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


def await_message(conn: Any, seconds: float) -> None:
    """Poll conn for up to seconds; return early once a message is there."""
    if seconds <= 0:
        return
    deadline = time.perf_counter() + seconds
    while not conn.poll(0) and time.perf_counter() < deadline:
        pass


def shard_worker(conn: Any) -> None:
    """Run one shard's envs in a worker process: answer each command on the connection.

    Steps travel as raw array bytes (b'S', dtype, active flags, actions; the answer b'O' +
    rewards, flags and observations, then the info dicts): pickling arrays costs more than
    a cheap env step. Other commands are pickled tuples from the parent that started us.
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)    # Ctrl-C is the parent's; it closes us
    env_id, count, env_kwargs, batched, spin_s = pickle.loads(conn.recv_bytes())
    backend = slot_backend(env_id, count, env_kwargs, batched)
    space = backend.action_space
    obs_dtype = backend.observation_space.dtype
    try:
        while True:
            await_message(conn, spin_s)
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


class ShardedBackend:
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
        self.local = slot_backend(env_id, len(self.ranges[0]), env_kwargs, batched)
        self.observation_space = space = self.local.observation_space
        self.action_space = self.local.action_space
        self.dt = self.local.dt
        self.num_envs = num_envs
        self.obs_dtype, self.obs_shape = space.dtype, space.shape
        # Plain subprocesses (python -m sim_bridge.shards FD), not multiprocessing: nothing
        # of the caller's main module is imported again, whatever started it.
        self.pipes: list[Connection] = []
        self.workers: list[subprocess.Popen] = []
        for shard in self.ranges[1:]:
            ours, theirs = socket.socketpair()
            worker = subprocess.Popen([sys.executable, '-m', 'sim_bridge.shards',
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
            await_message(self.pipes[k - 1], self.spin_s)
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
        out = slot_arrays(self.observation_space, self.num_envs)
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


if __name__ == '__main__':      # a shard's worker process (ShardedBackend): FD of its socket
    import sys
    from multiprocessing.connection import Connection
    shard_worker(Connection(int(sys.argv[1])))
