"""Index the transitions of a bag across all its files and sample them uniformly from disk.

A transition is one slot's step at a seq whose ``state``, ``action`` and ``reward`` are all
stored: (obs, action, reward, next_obs, terminal = terminated) plus slot, seq, episode and
policy version. ``TransitionIndex`` keeps only where each one is (chunk and byte offset), so
observations stay on disk; ``sample`` reads each needed chunk once; ``refresh`` indexes what was
added since, including a file still being written. Messages are checked with msg_schemas.codec
and what is refused is recorded in ``problems``. Layout and costs: docs/store.md.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from .errors import StoreClosedError, StoreError, StoreWarning
from .mcap_format import BAG_INFO_KEY, METADATA_FILE, CorruptRecordError, read_unit, split_key
from .transition_steps import ROLES, IndexedFile, StepIndexer
from .transition_table import TransitionTable, UnreadableChunk


class TransitionIndexError(StoreError):
    """The transition index cannot be built or used; the message names the bag and why."""


class BagNotFoundError(TransitionIndexError):
    """The bag path does not exist, or is a directory that holds no bag."""


class NoTransitionTopicsError(TransitionIndexError):
    """The bag has no readable state, action and reward topics to build transitions from."""


class EmptyIndexError(TransitionIndexError):
    """``sample`` was called on an index that holds no transitions (yet)."""


class TransitionIndex:
    """An index of every transition in a bag, sampled uniformly with the data left on disk.

    ``bag_path``: a bag directory (split files, one still being written included) or one
    ``.mcap`` file. ``obs_dim`` / ``act_dim`` fix the widths (default: the first message's);
    ``namespace`` picks the experiment; ``live=True`` expects a bag still being written;
    ``warn`` also warns each problem. ``refresh`` adds what was written since (and drops
    files that disappeared). Not thread-safe. Details: docs/store.md, "Transition index".
    """

    def __init__(self, bag_path: str | os.PathLike[str], *, obs_dim: int | None = None,
                 act_dim: int | None = None, namespace: str | None = None,
                 live: bool = False, warn: bool = True) -> None:
        """Open the bag and index it; raise a TransitionIndexError naming the path if unusable."""
        self.path = Path(bag_path)
        self.problems: list[StoreWarning] = []
        self.dropped_files: list[str] = []
        self._live = live
        self._warn = warn
        self._files: dict[str, IndexedFile] = {}
        self._by_id: dict[int, IndexedFile] = {}
        self._next_file_id = 0
        self._reported: set[tuple[str, str]] = set()
        self._meta_key: tuple[int, int, int] | None = None
        self._meta_names: list[str] | None = None
        self._closed = False
        self._table = TransitionTable()
        self._steps = StepIndexer(self.path, self._table, self._problem,
                                  namespace=None if namespace is None else namespace.rstrip('/'),
                                  obs_dim=obs_dim, act_dim=act_dim)
        if self.path.is_dir():
            self._single = False
            if not self._live and not (self.path / METADATA_FILE).exists() and not any(
                    self.path.glob('*.mcap')):
                raise BagNotFoundError(str(self.path), 'not a bag: no metadata.yaml and no '
                                       '.mcap files')
        elif self.path.is_file():
            self._single = True
        else:
            raise BagNotFoundError(str(self.path), 'no such bag directory or .mcap file')
        try:
            self.refresh()
        except BaseException:
            self.close()
            raise
        missing = [ROLES[r] for r in range(3) if r not in self._steps.roles_seen]
        if missing and not self._live:
            self.close()
            found = ', '.join(sorted(self._steps.topics)) or 'none'
            details = '; '.join(f'{Path(w.file).name}: {w.problem}' for w in self.problems)
            raise NoTransitionTopicsError(
                str(self.path), f'no readable {"/".join(missing)} topic (std_msgs/msg/'
                f'Float64MultiArray) to build transitions from; topics found: {found}'
                + (f' ({details})' if details else ''))

    # -- results ---------------------------------------------------------------------------

    def __len__(self) -> int:
        """Return the number of indexed transitions."""
        return len(self._table)

    @property
    def epoch(self) -> int:
        """Return the newest learner epoch whose collect request is indexed."""
        return self._steps.epoch

    @property
    def episodes_ended(self) -> int:
        """Return how many episode ends (terminated or truncated) the indexed steps hold."""
        return self._table.episodes_ended

    @property
    def steps(self) -> int:
        """Return how many complete steps are indexed: seqs with state, action and reward."""
        return self._table.steps

    @property
    def discarded_steps(self) -> int:
        """Return the incomplete steps pushed out of the pending table (over MAX_PENDING)."""
        return self._steps.discarded_steps

    @property
    def superseded_steps(self) -> int:
        """Return the steps a resumed run re-did (kept on disk, not indexed)."""
        return self._steps.superseded_steps

    @property
    def obs_dim(self) -> int | None:
        """Return the observation width (given, or that of the first message; None before)."""
        return self._steps.obs_dim

    @property
    def act_dim(self) -> int | None:
        """Return the action width (given, or that of the first message; None before)."""
        return self._steps.act_dim

    @property
    def chunks(self) -> int:
        """Return how many units (chunks or runs of records) of the bag the index has read."""
        return self._table.chunks

    @property
    def index_bytes(self) -> int:
        """Return the bytes of the index arrays (per transition, per step, per chunk).

        Not counted: the bounded table of steps still missing a part (at most MAX_PENDING)
        and the per-file bookkeeping.
        """
        return self._table.nbytes

    def sample(self, k: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
        """Draw k transitions uniformly with replacement, reading them from the bag.

        Returns 'obs' (k, obs_dim), 'actions' (k, act_dim), 'rewards' (k,), 'next_obs'
        (k, obs_dim) as float32 and 'terminals' (k,) bool.
        """
        self._check_open()
        if not isinstance(k, (int, np.integer)) or isinstance(k, bool) or k < 0:
            raise ValueError(f'sample: k must be an int >= 0, got {k!r}')
        if len(self) == 0:
            raise EmptyIndexError(str(self.path), 'sample: no transitions indexed (yet)')
        chosen = rng.integers(0, len(self), size=int(k))
        return self._read(chosen, full=False)

    def all(self) -> dict[str, np.ndarray]:
        """Return every indexed transition in store order.

        The keys of ``sample`` plus 'slot', 'seq', 'episode' and 'version' (int64).
        """
        self._check_open()
        return self._read(np.arange(len(self)), full=True)

    def close(self) -> None:
        """Release the files; the index can no longer be refreshed or sampled."""
        for indexed in self._files.values():
            indexed.handle.close()
        self._files.clear()
        self._by_id.clear()
        self._closed = True

    def __enter__(self) -> TransitionIndex:
        """Use as a context manager."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Close the index."""
        self.close()

    # -- refreshing ------------------------------------------------------------------------

    def refresh(self) -> int:
        """Index the complete data added since the last call; return how many transitions.

        Picks up new files, new complete chunks of files being written (a chunk is decoded
        once, when first found) and steps whose last part arrived; drops files that were
        deleted.
        """
        self._check_open()
        before = len(self)
        dropped = 0
        names, listed = self._discover()
        gone = [f for name, f in self._files.items()
                if name not in names or not self._same_file(f)]
        if gone:
            dropped = self._drop(gone)
        for name in names:
            if name not in self._files:
                self._open_file(name)
        newest = max(names, key=lambda n: split_key(Path(n))) if names else None
        try:
            for name in names:
                indexed = self._files.get(name)
                if indexed is None:
                    continue
                indexed.listed = listed is not None and name in listed
                if listed is not None and not indexed.listed and not (
                        self._live and name == newest):
                    self._problem(str(indexed.path), 'unlisted', 'not listed in metadata.yaml '
                                  '(its writer did not close it); indexed anyway',
                                  indexed.messages)
                if not indexed.done:
                    self._steps.walk(indexed, expected_open=(
                        self._live and name == newest and not indexed.listed))
        finally:
            self._table.commit()
        return len(self) - before + dropped

    def _discover(self) -> tuple[list[str], set[str] | None]:
        """Return the .mcap names to index, in store order, and those metadata.yaml lists."""
        if self._single:
            return [self.path.name], None
        present = sorted(self.path.glob('*.mcap'), key=split_key)
        present_names = [p.name for p in present]
        meta = self._metadata()
        if meta is None:
            if present and not self._live:
                self._problem(str(self.path / METADATA_FILE), 'metadata', 'missing: indexing '
                              'the .mcap files present in split order', None)
            return present_names, None
        listed = set(meta)
        for name in meta:
            if name not in present_names and name not in self._files:
                self._problem(str(self.path / name), 'missing', 'listed in metadata.yaml but '
                              'missing', 0)
        known = [n for n in present_names if n in self._files]
        new_listed = [n for n in meta if n in present_names and n not in self._files]
        new_other = [n for n in present_names if n not in self._files and n not in listed]
        order = {n: i for i, n in enumerate(present_names)}
        return sorted(known, key=order.get) + new_listed + new_other, listed

    def _metadata(self) -> list[str] | None:
        """File names metadata.yaml lists (re-read only when it changed); None without one."""
        path = self.path / METADATA_FILE
        try:
            stat = path.stat()
        except FileNotFoundError:
            return None
        key = (stat.st_mtime_ns, stat.st_size, stat.st_ino)
        if key == self._meta_key:
            return self._meta_names
        self._meta_key = key
        try:
            loaded = yaml.safe_load(path.read_text(encoding='utf-8'))
            names = [str(n) for n in loaded[BAG_INFO_KEY]
                     ['relative_file_paths']]
        except (OSError, ValueError, yaml.YAMLError, KeyError, TypeError) as err:
            self._problem(str(path), 'metadata', f'unreadable metadata.yaml '
                          f'({type(err).__name__}: {err}); indexing the .mcap files present '
                          'in split order', None)
            names = None
        self._meta_names = names
        return names

    def _open_file(self, name: str) -> None:
        path = self.path if self._single else self.path / name
        try:
            handle = open(path, 'rb', buffering=0)
            stat = os.fstat(handle.fileno())
        except OSError as err:
            self._problem(str(path), 'open', f'cannot read: {err}', 0)
            return
        indexed = IndexedFile(path, self._next_file_id, handle, (stat.st_dev, stat.st_ino))
        self._files[name] = self._by_id[indexed.id] = indexed
        self._next_file_id += 1

    def _same_file(self, indexed: IndexedFile) -> bool:
        try:
            stat = indexed.path.stat()
        except OSError:
            return False
        return (stat.st_dev, stat.st_ino) == indexed.inode

    def _drop(self, gone: list[IndexedFile]) -> int:
        """Remove deleted files and every step with a part in them; return transitions lost."""
        before = len(self)
        self._steps.forget_chunks(self._table.drop_files([f.id for f in gone]))
        for indexed in gone:
            indexed.handle.close()
            del self._files[indexed.path.name]
            del self._by_id[indexed.id]
            self.dropped_files.append(str(indexed.path))
        return before - len(self)

    # -- reading ---------------------------------------------------------------------------

    def _read(self, chosen: np.ndarray, full: bool) -> dict[str, np.ndarray]:
        """Read the transitions at the given index positions from the bag."""
        steps = self._steps
        try:
            return self._table.read(chosen, full, steps.obs_dim or 0, steps.act_dim or 0,
                                    steps.geometry, self._read_chunk)
        except UnreadableChunk as err:
            file_id, _, offset, _ = self._table.chunk(err.chunk)
            indexed = self._by_id.get(file_id)
            where = str(indexed.path) if indexed is not None else str(self.path)
            raise StoreError(where, f'the chunk at byte {offset} was indexed but cannot be '
                             f'read back: {err.why}') from None

    def _read_chunk(self, chunk: int) -> Any:
        """Read and decompress one indexed chunk from its file."""
        file_id, kind, offset, length = self._table.chunk(chunk)
        indexed = self._by_id.get(file_id)
        if indexed is None:
            raise UnreadableChunk(chunk, 'its file is no longer open')
        try:
            raw = os.pread(indexed.handle.fileno(), length, offset)
        except OSError as err:
            raise UnreadableChunk(chunk, f'cannot read: {err}') from None
        if len(raw) != length:
            raise UnreadableChunk(chunk, f'the file is shorter now ({len(raw)} of {length} '
                                  'bytes read)')
        try:
            return read_unit(raw, kind, 0, length)
        except CorruptRecordError as err:
            raise UnreadableChunk(chunk, str(err)) from None

    # -- helpers ---------------------------------------------------------------------------

    def _problem(self, file: str, key: str, problem: str, kept: int | None) -> None:
        """Record a problem once per (file, key)."""
        if (file, key) in self._reported:
            return
        self._reported.add((file, key))
        found = StoreWarning(file, problem, kept)
        self.problems.append(found)
        if self._warn:
            warnings.warn(found, stacklevel=3)

    def _check_open(self) -> None:
        if self._closed:
            raise StoreClosedError(str(self.path), 'the transition index is closed')
