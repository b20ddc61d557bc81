"""A per-host pool of ROS domain ids, one per running learner, held by file locks.

DDS with loopback discovery is isolated per network stack, so the pool belongs to the host
(every Ray node on it), not to a Ray node: two simulated nodes on one machine share a loopback
and must not share an id. Id k is held by an exclusive `flock` on `<pool>/<k>.lock`; the
kernel drops the lock when the last process holding the file closes it, so an id comes free on
every exit path, SIGKILL and a dead node's processes included. The lease's file descriptor is
passed to the learner, so the id stays taken until the learner itself has exited.
"""

from __future__ import annotations

import fcntl
import os
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from mixcvar_ros.core.errors import CoreInputError

POOL_ENV = 'MIXCVAR_ROS_DOMAIN_POOL'     # the pool's folder on this host, if not the default
LAST_DOMAIN_ID = 232                     # the highest id DDS maps to ports (ROS 2 docs)


class DomainPoolError(CoreInputError):
    """The pool cannot give an id: a bad range, or every id taken for too long."""


def pool_dir() -> Path:
    """Return this host's pool folder: $MIXCVAR_ROS_DOMAIN_POOL, else one under the temp dir."""
    return Path(os.environ.get(POOL_ENV) or Path(tempfile.gettempdir()) / 'mixcvar_ros-domains')


class DomainLease:
    """One ROS domain id taken from the pool; `release()` (or the process's end) frees it."""

    def __init__(self, domain_id: int, fd: int, holder: str):
        self.domain_id = domain_id
        self.fd = fd                     # pass to the child (pass_fds) to keep the id taken
        self.holder = holder

    def release(self) -> None:
        """Give the id back (other processes that inherited the descriptor still hold it)."""
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    def __enter__(self) -> DomainLease:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def try_acquire(first: int, last: int, holder: str, directory: Path | None = None
                ) -> DomainLease | None:
    """Take the lowest free id in first..last; None if all are taken right now."""
    if not 0 <= first <= last <= LAST_DOMAIN_ID:
        raise DomainPoolError(f'domain ids {first}..{last} are outside 0..{LAST_DOMAIN_ID}')
    folder = directory or pool_dir()
    folder.mkdir(parents=True, exist_ok=True)
    for domain_id in range(first, last + 1):
        fd = os.open(folder / f'{domain_id}.lock', os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            continue
        # Who holds it, for a person looking at the pool; the lock, not this text, is the truth.
        os.ftruncate(fd, 0)
        os.pwrite(fd, f'{os.getpid()} {holder}\n'.encode(), 0)
        return DomainLease(domain_id, fd, holder)
    return None


def acquire(first: int, last: int, holder: str, directory: Path | None = None,
            timeout_s: float = 3600.0, on_wait: Callable[[], None] | None = None
            ) -> DomainLease:
    """Take the lowest free id in first..last, waiting while every one is taken."""
    deadline = time.monotonic() + timeout_s
    while (lease := try_acquire(first, last, holder, directory)) is None:
        if time.monotonic() > deadline:
            raise DomainPoolError(f'every ROS domain id in {first}..{last} stayed taken for '
                                  f'{timeout_s:.0f} s on this host ({directory or pool_dir()})')
        if on_wait is not None:
            on_wait()
        time.sleep(0.5)
    return lease


def held_ids(first: int, last: int, directory: Path | None = None) -> list[int]:
    """Return the ids in first..last that some process holds now."""
    folder = directory or pool_dir()
    taken = []
    for domain_id in range(first, last + 1):
        path = folder / f'{domain_id}.lock'
        if not path.exists():
            continue
        fd = os.open(path, os.O_RDWR)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            taken.append(domain_id)
        finally:
            os.close(fd)
    return taken
