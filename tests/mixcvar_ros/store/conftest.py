"""A small disk that fills up: a tmpfs of a few MiB (the build machines run tests as root)."""

from __future__ import annotations

import subprocess

import pytest


@pytest.fixture
def small_disk(tmp_path):
    """Return a folder on a 4 MiB tmpfs, unmounted at teardown."""
    disk = tmp_path / 'disk'
    disk.mkdir()
    mounted = subprocess.run(['mount', '-t', 'tmpfs', '-o', 'size=4m', 'tmpfs', str(disk)],
                             capture_output=True, text=True)
    if mounted.returncode:
        pytest.skip(f'a full disk needs a tmpfs mount (root): {mounted.stderr.strip()}')
    try:
        yield disk
    finally:
        subprocess.run(['umount', '-l', str(disk)], capture_output=True)


@pytest.fixture
def fill_disk():
    """Return fill(folder, leave=0): a filler file until the disk is full (but `leave` bytes)."""
    return fill


def fill(folder, leave: int = 0) -> int:
    """Write a filler file in folder until the disk is full (but `leave` bytes); return bytes."""
    path = folder / 'filler'
    written = 0
    with open(path, 'wb', buffering=0) as out:
        block = b'\0' * 65536
        try:
            while True:
                written += out.write(block)
        except OSError:
            pass
        if leave:
            out.truncate(max(0, written - leave))
    return written
