"""Process settings of every command: torch's threads, a quick exit, a ROS child's environment.

The graph's forward passes and updates are small, and two processes that each spin two torch
threads on two cores slow each other down many times over; tearing the interpreter down with
torch loaded takes most of a second (docs/performance.md). Every process that starts ROS
children gives them `ros_child_environment` (DDS on loopback, a domain of their own).
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Mapping
from typing import NoReturn

THREADS_ENV = 'MIXCVAR_TORCH_THREADS'
# The ROS wheels' .pth re-executes Python once with LD_LIBRARY_PATH set and this mark; a child
# that has the mark but not the path skips that and cannot import rclpy.
ROS_BOOTSTRAP_MARK = '_ROS_WHEELS_BOOTSTRAP_COMPLETE'
MAX_DOMAIN_ID = 232             # the largest ROS_DOMAIN_ID whose DDS ports exist


def limit_torch_threads(environ: dict[str, str] | None = None) -> int:
    """Set torch's intra-op threads from MIXCVAR_TORCH_THREADS (default 1; 0 keeps torch's).

    Return the number of threads torch uses afterwards.
    """
    import torch

    value = (os.environ if environ is None else environ).get(THREADS_ENV, '1').strip() or '1'
    try:
        threads = int(value)
    except ValueError:
        raise ValueError(f'{THREADS_ENV} must be a whole number, got {value!r}') from None
    if threads < 0:
        raise ValueError(f'{THREADS_ENV} must be >= 0, got {threads}')
    if threads:
        torch.set_num_threads(threads)
    return torch.get_num_threads()


def exit_now(code: int) -> NoReturn:
    """End a command whose files are closed: flush stdio and logging, skip the teardown.

    Under coverage (COVERAGE_PROCESS_START) it exits normally, so the data is written.
    """
    if os.environ.get('COVERAGE_PROCESS_START'):
        sys.exit(code)
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def ros_child_environment(domain_id: int, base: Mapping[str, str] | None = None,
                          **extra: str) -> dict[str, str]:
    """Return the environment of a child process that runs ROS, from base (default os.environ).

    DDS discovery stays on loopback (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) in domain
    `domain_id`; `extra` sets further variables. The wheels' bootstrap mark is kept only
    with LD_LIBRARY_PATH, so the child bootstraps again where the path is missing.
    """
    if isinstance(domain_id, bool) or not isinstance(domain_id, int) or not (
            0 <= domain_id <= MAX_DOMAIN_ID):
        raise ValueError(f'ROS_DOMAIN_ID must be a whole number in [0, {MAX_DOMAIN_ID}], '
                         f'got {domain_id!r}')
    env = dict(os.environ if base is None else base)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['ROS_DOMAIN_ID'] = str(domain_id)
    if not env.get('LD_LIBRARY_PATH'):
        env.pop(ROS_BOOTSTRAP_MARK, None)
    env.update(extra)
    return env
