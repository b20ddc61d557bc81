"""Process settings of every command: torch's intra-op threads, and a quick exit.

The graph's forward passes and updates are small, and two processes that each spin two torch
threads on two cores slow each other down many times over; tearing the interpreter down with
torch loaded takes most of a second (docs/performance.md).
"""

from __future__ import annotations

import logging
import os
import sys
from typing import NoReturn

THREADS_ENV = 'MIXCVAR_TORCH_THREADS'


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
