"""The per-host pool of ROS domain ids: real processes holding and losing real file locks."""

import os
import signal
import subprocess
import sys

import pytest

from mixcvar_ros.experiments import domains

HOLD = """
import sys, time
from pathlib import Path
from mixcvar_ros.experiments import domains
lease = domains.try_acquire(40, 42, 'child', Path(sys.argv[1]))
print(lease.domain_id, flush=True)
time.sleep(60)
"""


def holder(tmp_path):
    child = subprocess.Popen([sys.executable, '-c', HOLD, str(tmp_path)],
                             stdout=subprocess.PIPE, text=True)
    return child, int(child.stdout.readline())


def test_ids_are_exclusive_lowest_first_and_come_back(tmp_path):
    a = domains.try_acquire(40, 42, 'a', tmp_path)
    b = domains.try_acquire(40, 42, 'b', tmp_path)
    c = domains.try_acquire(40, 42, 'c', tmp_path)
    assert (a.domain_id, b.domain_id, c.domain_id) == (40, 41, 42)
    assert domains.try_acquire(40, 42, 'd', tmp_path) is None       # all taken
    assert domains.held_ids(40, 42, tmp_path) == [40, 41, 42]
    b.release()
    assert domains.held_ids(40, 42, tmp_path) == [40, 42]
    with domains.try_acquire(40, 42, 'e', tmp_path) as again:
        assert again.domain_id == 41
        assert (tmp_path / '41.lock').read_text() == f'{os.getpid()} e\n'
    a.release()
    c.release()
    assert domains.held_ids(40, 42, tmp_path) == []


def test_a_killed_holder_frees_its_id(tmp_path):
    child, taken = holder(tmp_path)
    try:
        assert taken == 40 and domains.held_ids(40, 42, tmp_path) == [40]
        assert domains.try_acquire(40, 40, 'here', tmp_path) is None
        child.send_signal(signal.SIGKILL)
        child.wait()
        lease = domains.acquire(40, 40, 'here', tmp_path, timeout_s=5)   # the kernel freed it
        assert lease.domain_id == 40
        lease.release()
    finally:
        child.kill()
        child.wait()


def test_a_learner_given_the_lease_keeps_the_id_until_it_exits(tmp_path):
    lease = domains.try_acquire(40, 42, 'task', tmp_path)
    child = subprocess.Popen(['sleep', '30'], pass_fds=[lease.fd])
    try:
        lease.release()                       # the task is gone; the learner still runs
        assert domains.held_ids(40, 42, tmp_path) == [40]
        child.terminate()
        child.wait()
        assert domains.held_ids(40, 42, tmp_path) == []
    finally:
        child.kill()
        child.wait()


def test_a_full_pool_waits_then_says_so(tmp_path):
    lease = domains.try_acquire(40, 40, 'a', tmp_path)
    waits = []
    with pytest.raises(domains.DomainPoolError, match=r'every ROS domain id in 40..40 stayed'):
        domains.acquire(40, 40, 'b', tmp_path, timeout_s=0.6, on_wait=lambda: waits.append(1))
    assert waits
    lease.release()
    for first, last in ((-1, 3), (5, 4), (200, 233)):
        with pytest.raises(domains.DomainPoolError, match='outside 0..232'):
            domains.try_acquire(first, last, 'x', tmp_path)
