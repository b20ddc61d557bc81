"""A run directory as one compressed archive (tar + zstd), checked file by file on unpacking.

What `--no-shared-fs` sends back to the driver: the archive holds the run's files and a
manifest (relative path -> size, sha256); `unpack_run` extracts into a new folder beside the
destination with tarfile's `data` filter (no links out, no absolute paths, no devices), checks
every file against the manifest, and only then swaps it in, so the destination always holds
one whole state of the run, the previous one or the new one.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import tarfile
import uuid
from dataclasses import dataclass
from pathlib import Path

import zstandard

from mixcvar_ros.core.errors import CoreInputError

MANIFEST = '.manifest.json'
BAG_DIR = 'bag'


class ArchiveError(CoreInputError):
    """An archive that is not a whole, valid run directory."""


@dataclass(frozen=True)
class ArchiveInfo:
    """What unpack_run checked."""

    files: int
    bytes: int                 # the files' total size, uncompressed
    archive_bytes: int         # the compressed archive's size


def sha256(path: Path) -> str:
    """Return a file's sha256 hex digest."""
    digest = hashlib.sha256()
    with path.open('rb') as fh:
        for block in iter(lambda: fh.read(1 << 20), b''):
            digest.update(block)
    return digest.hexdigest()


def run_files(run_dir: Path, include_bag: bool) -> list[Path]:
    """Return the run's regular files (relative paths), the bag's only if include_bag."""
    out = []
    for path in sorted(run_dir.rglob('*')):
        rel = path.relative_to(run_dir)
        if not include_bag and rel.parts[0] == BAG_DIR:
            continue
        if path.is_file() and not path.is_symlink() and rel.name != MANIFEST:
            out.append(rel)
    return out


def pack_run(run_dir: Path, include_bag: bool, level: int = 3) -> bytes:
    """Return the run directory as a tar.zst archive with its manifest first.

    Each file is read once and archived and hashed from those bytes, so a file that the
    learner is still writing is archived as one consistent snapshot of itself.
    """
    contents: dict[str, tuple[bytes, float]] = {}
    for rel in run_files(run_dir, include_bag):
        try:
            mtime = (run_dir / rel).stat().st_mtime
            contents[str(rel)] = ((run_dir / rel).read_bytes(), mtime)
        except FileNotFoundError:
            continue                    # an old checkpoint pruned while we listed
    manifest = {rel: [len(data), hashlib.sha256(data).hexdigest()]
                for rel, (data, _) in contents.items()}
    raw = io.BytesIO()
    with tarfile.open(fileobj=raw, mode='w', format=tarfile.PAX_FORMAT) as tar:
        listing = json.dumps(manifest, indent=0).encode()
        for name, (data, mtime) in [(MANIFEST, (listing, 0.0)), *contents.items()]:
            info = tarfile.TarInfo(name)
            info.size, info.mode, info.mtime = len(data), 0o644, mtime
            tar.addfile(info, io.BytesIO(data))
    return zstandard.ZstdCompressor(level=level).compress(raw.getvalue())


def unpack_run(data: bytes, dest: Path) -> ArchiveInfo:
    """Replace dest with the archive's run directory, after checking every file."""
    stream = zstandard.ZstdDecompressor().decompressobj()
    try:
        raw = stream.decompress(data)
    except zstandard.ZstdError as exc:
        raise ArchiveError(f'{dest.name}: not a zstd archive ({exc})') from None
    if not stream.eof:
        raise ArchiveError(f'{dest.name}: not a zstd archive (it ends before its last frame)')
    staging = dest.with_name(f'.{dest.name}.incoming-{uuid.uuid4().hex[:8]}')
    staging.mkdir(parents=True)
    try:
        try:
            with tarfile.open(fileobj=io.BytesIO(raw), mode='r') as tar:
                tar.extractall(staging, filter='data')
        except (tarfile.TarError, OSError) as exc:
            raise ArchiveError(f'{dest.name}: cannot unpack the archive ({exc})') from None
        try:
            manifest = json.loads((staging / MANIFEST).read_text())
        except (OSError, ValueError) as exc:
            raise ArchiveError(f'{dest.name}: the archive has no manifest ({exc})') from None
        present = {str(p.relative_to(staging)) for p in staging.rglob('*')
                   if p.is_file() and p.name != MANIFEST}
        if present != set(manifest):
            missing, extra = set(manifest) - present, present - set(manifest)
            raise ArchiveError(f'{dest.name}: the archive does not match its manifest '
                               f'(missing {sorted(missing)[:3]}, extra {sorted(extra)[:3]})')
        total = 0
        for rel, (size, digest) in manifest.items():
            path = staging / rel
            if path.stat().st_size != size or sha256(path) != digest:
                raise ArchiveError(f'{dest.name}: {rel} differs from the manifest '
                                   '(a torn or altered archive)')
            total += size
        (staging / MANIFEST).unlink()
        old = dest.with_name(f'.{dest.name}.old-{uuid.uuid4().hex[:8]}')
        if dest.exists():
            os.replace(dest, old)
        os.replace(staging, dest)
        shutil.rmtree(old, ignore_errors=True)
        return ArchiveInfo(len(manifest), total, len(data))
    finally:
        shutil.rmtree(staging, ignore_errors=True)
