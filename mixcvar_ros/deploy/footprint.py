"""What an install pulls in: the closure of some requirements over the installed distributions.

`closure` follows the requirements (extras and markers included) through this environment's
distributions' metadata, as pip would resolve them here; `install_size` adds up their files;
`link_venv` makes a venv holding exactly those distributions, as links to this environment's
files: a venv without torch in a second, with no download. `checkout_requirements` reads a
checkout's requirements per extra from its setup.py (what pip would install).
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Iterable
from importlib import metadata
from pathlib import Path

from packaging.requirements import Requirement
from packaging.utils import canonicalize_name


def closure(requirements: Iterable[str]) -> dict[str, metadata.Distribution]:
    """Return {name: distribution} of the requirements and everything they require."""
    found: dict[str, metadata.Distribution] = {}
    pending = [(Requirement(r), ()) for r in requirements]
    done: set[tuple[str, tuple[str, ...]]] = set()
    while pending:
        req, _ = pending.pop()
        name = canonicalize_name(req.name)
        key = (name, tuple(sorted(req.extras)))
        if key in done:
            continue
        done.add(key)
        try:
            dist = found.get(name) or metadata.distribution(req.name)
        except metadata.PackageNotFoundError:
            raise LookupError(f'{req.name} is required but not installed here') from None
        found[name] = dist
        for text in dist.requires or []:
            child = Requirement(text)
            environments = [{'extra': e} for e in req.extras] or [{'extra': ''}]
            if child.marker is None or any(child.marker.evaluate(env) for env in environments):
                pending.append((child, ()))
    return found


def dist_files(dist: metadata.Distribution) -> list[Path]:
    """Return the absolute paths of a distribution's files that exist."""
    return [p for p in (Path(dist.locate_file(f)) for f in dist.files or []) if p.is_file()]


def install_size(dists: Iterable[metadata.Distribution]) -> int:
    """Return the bytes of the distributions' installed files."""
    return sum(p.stat().st_size for d in dists for p in dist_files(d))


def link_venv(dists: Iterable[metadata.Distribution], target: Path) -> Path:
    """Make a venv at target holding exactly these distributions (links); return its python.

    Files under this environment's prefix (site-packages, lib/, share/) are linked at the same
    place under the new prefix.
    """
    target = Path(target)
    base = getattr(sys, '_base_executable', sys.executable)
    subprocess.run([base, '-m', 'venv', '--without-pip', str(target)], check=True)
    prefix = Path(sys.prefix).resolve()
    for dist in dists:
        for path in dist_files(dist):
            try:
                relative = path.resolve().relative_to(prefix)
            except ValueError:
                continue             # outside the prefix (an editable install's source)
            dest = target / relative
            dest.parent.mkdir(parents=True, exist_ok=True)
            if not dest.exists():
                os.symlink(path.resolve(), dest)
    return target / 'bin' / 'python'


def checkout_requirements(repo: Path, tmp: Path) -> dict[str, list[str]]:
    """Return a checkout's requirements by extra ('' for the base), from setup.py egg_info."""
    subprocess.run([sys.executable, 'setup.py', '-q', 'egg_info', '--egg-base', str(tmp)],
                   cwd=repo, check=True, capture_output=True, timeout=300)
    sections: dict[str, list[str]] = {'': []}
    current = ''
    for line in (Path(tmp) / 'mixcvar_ros.egg-info' / 'requires.txt').read_text().splitlines():
        if line.startswith('['):
            current = line.strip('[]')
            sections[current] = []
        elif line.strip():
            sections[current].append(line.strip())
    return sections


def checkout_venv(repo: Path, dists: Iterable[metadata.Distribution], target: Path) -> Path:
    """Return the python of a linked venv of the distributions that imports repo's code."""
    python = link_venv(dists, target)
    site = next((Path(target) / 'lib').glob('python3*')) / 'site-packages'
    (site / 'mixcvar_checkout.pth').write_text(f'{Path(repo).resolve()}\n')
    return python


def child_environment() -> dict[str, str]:
    """Return os.environ less what ties a child process to this venv's libraries."""
    drop = ('LD_LIBRARY_PATH', '_ROS_WHEELS_BOOTSTRAP_COMPLETE', 'PYTHONPATH', 'VIRTUAL_ENV',
            'AMENT_PREFIX_PATH')
    return {k: v for k, v in os.environ.items() if k not in drop}
