"""Where every indexed transition is in a bag, and reading transitions back from its chunks.

A ``TransitionTable`` holds numpy arrays only: per transition its step and slot; per step its
seq, the episode ends and policy version it holds, and for each of its three messages
(state, action, reward) the chunk and the byte offset of its values in the decompressed chunk;
per chunk its file, kind, offset and length. ``read`` gathers rows from the chunks it needs,
each read once. ``transitions.TransitionIndex`` fills it; sizes: docs/store.md.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from msg_schemas.tables import ACTION_SPEC, REWARD_SPEC, STATE_SPEC

# Columns of the per-slot rows that are read back (the codec checks every label).
STATE_EPISODE, STATE_OBS = STATE_SPEC.column('episode'), STATE_SPEC.column('obs')
ACTION_VERSION, ACTION_VALUES = ACTION_SPEC.column('version'), ACTION_SPEC.column('actions')
REWARD_TERMINATED, REWARD_REWARD, REWARD_NEXT_OBS = (
    REWARD_SPEC.column('terminated'), REWARD_SPEC.column('reward'),
    REWARD_SPEC.column('next_obs'))
CHUNK_KINDS = ('chunk', 'plain')
MAX_POSITION = 2 ** 32 - 1     # byte offsets in a chunk are kept as uint32


class UnreadableChunk(Exception):
    """An indexed chunk's rows cannot be read back (the index says which file and why)."""

    def __init__(self, chunk: int, why: str) -> None:
        """Keep the chunk id and the reason."""
        super().__init__(why)
        self.chunk = chunk
        self.why = why


def _grow(old: np.ndarray, parts: list[Any], dtype: Any, shape: tuple[int, ...] = ()
          ) -> np.ndarray:
    if len(parts) == 0:
        return old
    new = np.asarray(parts, dtype=dtype).reshape((-1,) + shape)
    return np.concatenate([old, new]) if len(old) else new


class TransitionTable:
    """The index arrays of a bag's transitions; what is added shows after ``commit``."""

    def __init__(self) -> None:
        """Start empty."""
        self._trans_step = np.empty(0, np.int32)
        self._trans_slot = np.empty(0, np.int32)
        self._step_seq = np.empty(0, np.int64)
        self._step_ends = np.empty(0, np.int32)
        self._step_version = np.empty(0, np.int64)
        self._step_chunk = np.empty((0, 3), np.int32)
        self._step_pos = np.empty((0, 3), np.uint32)
        self._chunk_file = np.empty(0, np.int32)
        self._chunk_kind = np.empty(0, np.uint8)
        self._chunk_offset = np.empty(0, np.int64)
        self._chunk_length = np.empty(0, np.int64)
        self._new: dict[str, list[Any]] = {}

    def __len__(self) -> int:
        """Return the number of committed transitions."""
        return len(self._trans_step)

    @property
    def steps(self) -> int:
        """Return the number of committed steps."""
        return len(self._step_seq)

    @property
    def chunks(self) -> int:
        """Return the number of units (chunks or runs of records) added."""
        return len(self._chunk_file) + len(self._new.get('chunks', ()))

    @property
    def episodes_ended(self) -> int:
        """Return how many episode ends (terminated or truncated) the committed steps hold."""
        return int(self._step_ends.sum())

    @property
    def nbytes(self) -> int:
        """Return the bytes of the arrays (per transition, per step, per chunk)."""
        arrays = (self._trans_step, self._trans_slot, self._step_seq, self._step_chunk,
                  self._step_pos, self._chunk_file, self._chunk_kind, self._chunk_offset,
                  self._chunk_length)
        return sum(a.nbytes for a in arrays)

    def chunk(self, chunk: int) -> tuple[int, str, int, int]:
        """Return a committed chunk's (file id, kind, byte offset, length)."""
        return (int(self._chunk_file[chunk]), CHUNK_KINDS[self._chunk_kind[chunk]],
                int(self._chunk_offset[chunk]), int(self._chunk_length[chunk]))

    # -- adding ----------------------------------------------------------------------------

    def add_chunk(self, file_id: int, kind: str, offset: int, length: int) -> int:
        """Add a unit of a file; return its chunk id."""
        chunk = self.chunks
        self._new.setdefault('chunks', []).append((file_id, CHUNK_KINDS.index(kind), offset,
                                                   length))
        return chunk

    def add_step(self, seq: int, chunks: tuple[int, int, int], positions: tuple[int, int, int],
                 slots: np.ndarray, ends: int, version: int) -> None:
        """Add a complete step: its three messages' chunks and value offsets, its slots."""
        new = self._new
        new.setdefault('seq', []).append(seq)
        new.setdefault('chunk', []).append(chunks)
        new.setdefault('pos', []).append(positions)
        new.setdefault('slots', []).append(slots)
        new.setdefault('ends', []).append(ends)
        new.setdefault('version', []).append(version)

    def commit(self) -> None:
        """Append what was added since the last commit to the arrays."""
        new, self._new = self._new, {}
        self._chunk_file = _grow(self._chunk_file, [c[0] for c in new.get('chunks', [])],
                                 np.int32)
        self._chunk_kind = _grow(self._chunk_kind, [c[1] for c in new.get('chunks', [])],
                                 np.uint8)
        self._chunk_offset = _grow(self._chunk_offset, [c[2] for c in new.get('chunks', [])],
                                   np.int64)
        self._chunk_length = _grow(self._chunk_length, [c[3] for c in new.get('chunks', [])],
                                   np.int64)
        if not new.get('seq'):
            return
        first = len(self._step_seq)
        slots = new['slots']
        counts = np.fromiter((len(s) for s in slots), np.int64, len(slots))
        steps = np.repeat(np.arange(first, first + len(slots), dtype=np.int32), counts)
        self._trans_step = _grow(self._trans_step, steps, np.int32)
        self._trans_slot = _grow(self._trans_slot, np.concatenate(slots), np.int32)
        self._step_seq = _grow(self._step_seq, new['seq'], np.int64)
        self._step_ends = _grow(self._step_ends, new['ends'], np.int32)
        self._step_version = _grow(self._step_version, new['version'], np.int64)
        self._step_chunk = _grow(self._step_chunk, new['chunk'], np.int32, (3,))
        self._step_pos = _grow(self._step_pos, new['pos'], np.uint32, (3,))

    # -- removing --------------------------------------------------------------------------

    def supersede(self, below_seq: int, from_version: int) -> int:
        """Remove the steps of seq < below_seq and version >= from_version; return how many."""
        self.commit()
        void = (self._step_seq < below_seq) & (self._step_version >= from_version)
        self._keep_steps(~void)
        return int(np.count_nonzero(void))

    def drop_files(self, file_ids: list[int]) -> np.ndarray:
        """Remove every step with a part in these files; return the chunks they held (mask)."""
        chunk_gone = np.isin(self._chunk_file, file_ids)
        self._keep_steps(~chunk_gone[self._step_chunk].any(axis=1))
        return chunk_gone

    def _keep_steps(self, keep: np.ndarray) -> None:
        """Keep only the steps where keep is True (and their transitions), in order."""
        if keep.all():
            return
        new_ids = (np.cumsum(keep) - 1).astype(np.int32)
        kept = keep[self._trans_step]
        self._trans_step = new_ids[self._trans_step[kept]]
        self._trans_slot = self._trans_slot[kept]
        self._step_seq = self._step_seq[keep]
        self._step_ends = self._step_ends[keep]
        self._step_version = self._step_version[keep]
        self._step_chunk = self._step_chunk[keep]
        self._step_pos = self._step_pos[keep]

    # -- reading ---------------------------------------------------------------------------

    def read(self, chosen: np.ndarray, full: bool, obs_dim: int, act_dim: int,
             geometry: list[tuple[int, int] | None], read_chunk: Callable[[int], Any]
             ) -> dict[str, np.ndarray]:
        """Read the transitions at the given positions (see ``TransitionIndex.sample``/``all``).

        ``geometry`` holds each role's (header values, row width); ``read_chunk(chunk)``
        returns a chunk's decompressed records. Raises ``UnreadableChunk``.
        """
        steps = self._trans_step[chosen]
        slots = self._trans_slot[chosen].astype(np.int64)
        spans = ((STATE_EPISODE if full else STATE_OBS, STATE_OBS + obs_dim),
                 (ACTION_VERSION if full else ACTION_VALUES, ACTION_VALUES + act_dim),
                 (REWARD_TERMINATED, REWARD_NEXT_OBS + obs_dim))
        state, action, reward = self._gather(steps, slots, spans, geometry, read_chunk)
        out = {
            'obs': state[:, -obs_dim:].astype(np.float32) if obs_dim else
            np.zeros((len(chosen), 0), np.float32),
            'actions': action[:, -act_dim:].astype(np.float32) if act_dim else
            np.zeros((len(chosen), 0), np.float32),
            'rewards': reward[:, REWARD_REWARD - REWARD_TERMINATED].astype(np.float32),
            'next_obs': reward[:, REWARD_NEXT_OBS - REWARD_TERMINATED:].astype(np.float32),
            'terminals': reward[:, 0] == 1.0,
        }
        if full:
            out['slot'] = slots
            out['seq'] = self._step_seq[steps]
            out['episode'] = state[:, 0].astype(np.int64)
            out['version'] = action[:, 0].astype(np.int64)
        return out

    def _gather(self, steps: np.ndarray, slots: np.ndarray,
                spans: tuple[tuple[int, int], ...], geometry: list[tuple[int, int] | None],
                read_chunk: Callable[[int], Any]) -> list[np.ndarray]:
        """Rows[columns] of the three messages of each (step, slot), reading each chunk once."""
        count = len(steps)
        outs = [np.empty((count, stop - start)) for start, stop in spans]
        if count == 0:
            return outs
        chunks, positions, orders, sorted_chunks = [], [], [], []
        for role, (start, _) in enumerate(spans):
            header, width = geometry[role] or (0, 0)
            role_chunks = self._step_chunk[steps, role]
            positions.append(self._step_pos[steps, role].astype(np.int64)
                             + (header + slots * width + start) * 8)
            order = np.argsort(role_chunks, kind='stable')
            chunks.append(role_chunks)
            orders.append(order)
            sorted_chunks.append(role_chunks[order])
        needed = np.unique(np.concatenate(chunks))
        bounds = [(np.searchsorted(s, needed, 'left'), np.searchsorted(s, needed, 'right'))
                  for s in sorted_chunks]
        for j, chunk in enumerate(needed.tolist()):
            data = read_chunk(chunk)
            for role, (lefts, rights) in enumerate(bounds):
                low, high = lefts[j], rights[j]
                if low == high:
                    continue
                selected = orders[role][low:high]
                try:
                    outs[role][selected] = _take(data, positions[role][selected],
                                                 outs[role].shape[1])
                except (IndexError, ValueError) as err:
                    raise UnreadableChunk(chunk, f'rows out of range ({err})') from None
        return outs


def _take(data: Any, positions: np.ndarray, columns: int) -> np.ndarray:
    """Gather ``columns`` float64 values at each byte position of ``data`` (any alignment)."""
    offsets = np.arange(columns)
    residues = positions & 7
    distinct = np.unique(residues).tolist()
    if len(distinct) == 1:   # one view of the chunk's bytes holds them all
        view = np.frombuffer(data, dtype='<f8', count=(len(data) - distinct[0]) // 8,
                             offset=distinct[0])
        return view[((positions - distinct[0]) >> 3)[:, None] + offsets]
    out = np.empty((len(positions), columns))
    for residue in distinct:
        view = np.frombuffer(data, dtype='<f8', count=(len(data) - residue) // 8,
                             offset=residue)
        mask = residues == residue
        out[mask] = view[((positions[mask] - residue) >> 3)[:, None] + offsets]
    return out
