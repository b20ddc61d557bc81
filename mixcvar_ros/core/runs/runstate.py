"""Resume state of a run: nested Python state as safetensors files, written atomically.

A state is a tree of dicts, lists, tuples, numbers, strings, None, numpy arrays and torch
tensors. `save_state` stores the arrays as safetensors tensors and the rest of the tree as JSON
metadata (no pickle); `load_state` gives the same tree back. Files are written to a temporary
name, fsynced and renamed, so a crash leaves the old file or the new one, never a torn one.
The run directory's layout of these files: docs/reliability.md.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.numpy import load as load_arrays, save as save_arrays

from mixcvar_ros.core.errors import CheckpointError

FORMAT = 'mixcvar_ros/state/1'
STATE_DIR = Path('checkpoints') / 'run'
_UPDATE_DIR = re.compile(r'u(\d{8})$')


def pack(tree: Any) -> tuple[dict[str, np.ndarray], Any]:
    """Return (arrays, JSON-able skeleton) of a state tree; arrays are referenced by key."""
    arrays: dict[str, np.ndarray] = {}

    def walk(value: Any) -> Any:
        if isinstance(value, torch.Tensor):
            key = f't{len(arrays)}'
            arrays[key] = value.detach().cpu().contiguous().numpy()
            return {'__torch__': key}
        if isinstance(value, np.ndarray):
            key = f'a{len(arrays)}'
            arrays[key] = np.ascontiguousarray(value)
            return {'__numpy__': key}
        if isinstance(value, (bool, str)) or value is None:
            return value
        if isinstance(value, (int, np.integer)):
            return int(value)
        if isinstance(value, (float, np.floating)):
            return float(value)
        if isinstance(value, tuple):
            return {'__tuple__': [walk(v) for v in value]}
        if isinstance(value, list):
            return [walk(v) for v in value]
        if isinstance(value, dict):
            if all(isinstance(k, str) for k in value):
                return {'__dict__': {k: walk(v) for k, v in value.items()}}
            # Optimizer states are keyed by parameter index: keep the keys' types.
            return {'__items__': [[walk(k), walk(v)] for k, v in value.items()]}
        raise CheckpointError(f'cannot store a {type(value).__name__} in a run state')

    return arrays, walk(tree)


def unpack(arrays: dict[str, np.ndarray], skeleton: Any) -> Any:
    """Return the tree that pack() split into (arrays, skeleton)."""
    def walk(value: Any) -> Any:
        if isinstance(value, list):
            return [walk(v) for v in value]
        if not isinstance(value, dict):
            return value
        if '__torch__' in value:
            return torch.from_numpy(arrays[value['__torch__']].copy())
        if '__numpy__' in value:
            return arrays[value['__numpy__']].copy()
        if '__tuple__' in value:
            return tuple(walk(v) for v in value['__tuple__'])
        if '__dict__' in value:
            return {k: walk(v) for k, v in value['__dict__'].items()}
        if '__items__' in value:
            return {walk(k): walk(v) for k, v in value['__items__']}
        raise CheckpointError(f'unknown node in a run state: {sorted(value)}')

    try:
        return walk(skeleton)
    except KeyError as exc:
        raise CheckpointError(f'run state refers to a missing tensor {exc}') from None


def write_atomic(path: str | os.PathLike, data: bytes) -> Path:
    """Write bytes to path through a temporary file, fsync and rename (and fsync the folder)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f'.{path.name}.tmp')
    try:
        with open(tmp, 'wb') as out:
            out.write(data)
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
    except OSError:
        tmp.unlink(missing_ok=True)     # a full disk: give its space back, keep the old file
        raise
    folder = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(folder)
    finally:
        os.close(folder)
    return path


def save_state(path: str | os.PathLike, component: str, tree: Any) -> Path:
    """Write a component's state tree to path atomically (safetensors + JSON metadata)."""
    arrays, skeleton = pack(tree)
    metadata = {'format': FORMAT, 'component': component,
                'state': json.dumps(skeleton, allow_nan=True)}
    return write_atomic(path, save_arrays(arrays, metadata=metadata))


def read_checkpoint_bytes(path: Path) -> bytes:
    """Return a checkpoint file's bytes; CheckpointError naming the file if unreadable."""
    try:
        return path.read_bytes()
    except OSError as exc:
        raise CheckpointError(f'{path}: cannot read ({exc.strerror})') from None


def load_state(path: str | os.PathLike, component: str) -> Any:
    """Return the state tree a save_state file holds; CheckpointError naming the file."""
    path = Path(path)
    data = read_checkpoint_bytes(path)
    try:
        arrays = load_arrays(data)
        header_len = int.from_bytes(data[:8], 'little')
        meta = json.loads(data[8:8 + header_len]).get('__metadata__') or {}
    except (SafetensorError, ValueError, UnicodeDecodeError) as exc:
        raise CheckpointError(f'{path}: not a run-state file ({exc})') from None
    if meta.get('format') != FORMAT:
        raise CheckpointError(f'{path}: not a {FORMAT} file (format={meta.get("format")!r})')
    if meta.get('component') != component:
        raise CheckpointError(f'{path}: holds {meta.get("component")!r}, expected {component!r}')
    try:
        skeleton = json.loads(meta['state'])
    except (KeyError, ValueError) as exc:
        raise CheckpointError(f'{path}: state metadata unreadable ({exc})') from None
    return unpack(arrays, skeleton)


def state_dir(run_dir: str | os.PathLike) -> Path:
    """Return the run's resume-state folder, run_dir/checkpoints/run."""
    return Path(run_dir) / STATE_DIR


def update_dir(run_dir: str | os.PathLike, update: int) -> Path:
    """Return the folder of the nodes' states at a checkpoint boundary (update count)."""
    return state_dir(run_dir) / f'u{int(update):08d}'


def checkpoint_updates(run_dir: str | os.PathLike) -> list[int]:
    """Return the update counts that have a state folder, oldest first."""
    folder = state_dir(run_dir)
    if not folder.is_dir():
        return []
    found = (_UPDATE_DIR.fullmatch(p.name) for p in folder.iterdir() if p.is_dir())
    return sorted(int(m.group(1)) for m in found if m)


def node_state_path(run_dir: str | os.PathLike, update: int, node: str) -> Path:
    """Return where a node keeps its state for the checkpoint at an update count."""
    return update_dir(run_dir, update) / f'{node}.safetensors'


def read_json(path: str | os.PathLike, default: Any) -> Any:
    """Return a small JSON file's content, default if it is missing or unreadable."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return default


def write_json(path: str | os.PathLike, value: Any) -> Path:
    """Write a small JSON file atomically."""
    return write_atomic(path, json.dumps(value, indent=1).encode())


def generator_state(rng: np.random.Generator) -> dict:
    """Return a numpy Generator's bit-generator state (a JSON-able dict)."""
    return rng.bit_generator.state


def restore_generator(rng: np.random.Generator, state: dict) -> None:
    """Put a numpy Generator back into a state from generator_state()."""
    kind = type(rng.bit_generator).__name__
    if state.get('bit_generator') != kind:
        raise CheckpointError(f'generator state is of {state.get("bit_generator")}, '
                              f'the generator is {kind}')
    rng.bit_generator.state = state


class RunDirError(CheckpointError):
    """A run directory that cannot be used as asked (it holds a run, or nothing to resume)."""


# What a run directory holds once a run has started in it (run.json and logs do not count:
# the experiment runner writes them before it starts the learner).
RUN_MARKERS = ('metrics.csv', 'metrics.jsonl', 'bag', 'checkpoints')


def run_contents(run_dir: str | os.PathLike) -> list[str]:
    """Return the names of what a started run left in run_dir (empty: a new run may start)."""
    folder = Path(run_dir)
    found = []
    for name in RUN_MARKERS:
        path = folder / name
        if path.is_file() or (path.is_dir() and any(path.iterdir())):
            found.append(name)
    return found


# What a start-up writes besides RUN_MARKERS; set aside with them when a run starts afresh.
STARTUP_OUTPUTS = (*RUN_MARKERS, 'tb', 'plots', 'eval.csv')


def metrics_rows(run_dir: str | os.PathLike) -> int:
    """Return how many metrics rows run_dir/metrics.csv holds (0 without one)."""
    try:
        with (Path(run_dir) / 'metrics.csv').open() as fh:
            return max(0, sum(1 for line in fh if line.strip()) - 1)
    except OSError:
        return 0


def never_started(run_dir: str | os.PathLike) -> bool:
    """Return True if run_dir holds only what a start-up wrote: no metrics row at all.

    Such a run (killed before its first update, say) has nothing to resume or to lose; a
    resume starts it afresh (set_aside_attempt keeps what it left).
    """
    return bool(run_contents(run_dir)) and metrics_rows(run_dir) == 0


def set_aside_attempt(run_dir: str | os.PathLike) -> list[Path]:
    """Rename what a run left in run_dir to `<name>.attempt<k>` (one k for all); return them."""
    folder = Path(run_dir)
    present = [folder / name for name in STARTUP_OUTPUTS if (folder / name).exists()]
    k = 1
    while any(p.with_name(f'{p.name}.attempt{k}').exists() for p in present):
        k += 1
    kept = []
    for path in present:
        kept.append(path.rename(path.with_name(f'{path.name}.attempt{k}')))
    return kept


def check_new_run_dir(run_dir: str | os.PathLike, resume: bool) -> None:
    """Refuse a run_dir that holds a run unless resuming, before anything in it is written."""
    folder = Path(run_dir)
    if folder.exists() and not folder.is_dir():
        raise RunDirError(f'run_dir {folder} is a file, not a directory')
    held = run_contents(folder)
    if held and not resume and never_started(folder):
        raise RunDirError(f'run_dir {folder} holds a run that never wrote a metrics row '
                          f'({", ".join(held)}): -p resume:=true starts it afresh, keeping '
                          f'what is there as <name>.attempt<k>; or choose a new run_dir')
    if held and not resume:
        raise RunDirError(f'run_dir {folder} already holds a run ({", ".join(held)}); '
                          f'continue it with -p resume:=true or choose a new run_dir')
    parent = folder if folder.exists() else next(
        (p for p in folder.absolute().parents if p.exists()), Path('/'))
    if not parent.is_dir():
        raise RunDirError(f'run_dir {folder}: {parent} is not a directory')
    try:
        folder.mkdir(parents=True, exist_ok=True)
        probe = folder / f'.write-test-{os.getpid()}'
        probe.touch()
        probe.unlink()
    except OSError as exc:
        raise RunDirError(f'run_dir {folder} is not writable: {exc.strerror}') from None
