"""Safetensors checkpoints and weight messages of every learnable part.

A blob is a safetensors file whose metadata names the component (e.g. 'pi_adj_w',
'pi_neutral', 'iql'), its version and its architecture (JSON). Loading checks all three and
every tensor name and shape before it touches the module, so a mismatch leaves the module as it
was and raises CheckpointError. Nothing is ever pickled.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

import torch
from safetensors import SafetensorError
from safetensors.numpy import save as save_arrays
from safetensors.torch import load as load_bytes
from torch import nn

from mixcvar_ros.core.errors import CheckpointError
from mixcvar_ros.core.runs.runstate import read_checkpoint_bytes, write_atomic

FORMAT = 'mixcvar_ros/1'


class BlobInfo(NamedTuple):
    """What a weights blob says about itself."""

    component: str
    version: int
    architecture: dict
    epoch: int = 0          # the learner's incarnation (resumes) that made it; 0 in files


def architecture_of(module: nn.Module) -> dict:
    """Return the module's architecture() if it has one, else its class name."""
    method = getattr(module, 'architecture', None)
    return method() if callable(method) else {'class': type(module).__name__}


def module_tensors(module: nn.Module, skip: Iterable[str] = ()) -> dict[str, torch.Tensor]:
    """Return the module's state without keys under skip prefixes (views, not copies)."""
    skip = tuple(skip)
    return {name: tensor for name, tensor in module.state_dict().items()
            if not name.startswith(skip)}


def to_bytes(module: nn.Module, component: str, version: int = 0,
             skip: Iterable[str] = (), epoch: int = 0) -> bytes:
    """Serialise the module (minus keys under skip prefixes) as safetensors bytes."""
    metadata = {'format': FORMAT, 'component': component, 'version': str(int(version)),
                'architecture': json.dumps(architecture_of(module), sort_keys=True)}
    if epoch:
        metadata['epoch'] = str(int(epoch))
    # Through numpy: the same file as safetensors.torch.save, in half the time for a policy's
    # small tensors (the learner publishes one per update).
    return save_arrays({name: tensor.cpu().numpy()
                        for name, tensor in module_tensors(module, skip).items()},
                       metadata=metadata)


def read_info(data: bytes) -> tuple[BlobInfo, dict[str, torch.Tensor]]:
    """Parse a blob into its BlobInfo and tensors; CheckpointError if it is not one of ours."""
    try:
        tensors = load_bytes(bytes(data))
    except (SafetensorError, ValueError) as exc:
        raise CheckpointError(f'not a safetensors blob: {exc}') from None
    return blob_info(data), tensors


def blob_info(data: bytes) -> BlobInfo:
    """Return what a blob's header says about it, without reading its tensors."""
    try:
        header_len = int.from_bytes(bytes(data[:8]), 'little')
        header = json.loads(bytes(data[8:8 + header_len]))
    except (ValueError, UnicodeDecodeError) as exc:
        raise CheckpointError(f'not a safetensors blob: {exc}') from None
    meta = header.get('__metadata__') or {} if isinstance(header, dict) else {}
    if meta.get('format') != FORMAT:
        raise CheckpointError(f'not a {FORMAT} blob (format={meta.get("format")!r})')
    try:
        return BlobInfo(meta['component'], int(meta['version']),
                        json.loads(meta['architecture']), int(meta.get('epoch', 0)))
    except (KeyError, ValueError) as exc:
        raise CheckpointError(f'blob metadata is incomplete: {exc}') from None


def load_into(module: nn.Module, data: bytes, component: str,
              skip: Iterable[str] = ()) -> BlobInfo:
    """Check a blob against the module, then copy its tensors in (untouched on error)."""
    info, tensors = read_info(data)
    if info.component != component:
        raise CheckpointError(f'blob holds component {info.component!r}, expected {component!r}')
    expected_arch = architecture_of(module)
    if info.architecture != expected_arch:
        raise CheckpointError(f'architecture mismatch for {component!r}: blob has '
                              f'{info.architecture}, module is {expected_arch}')
    own = module_tensors(module, skip)
    missing, extra = sorted(set(own) - set(tensors)), sorted(set(tensors) - set(own))
    if missing or extra:
        raise CheckpointError(f'tensor names differ for {component!r}: missing {missing}, '
                              f'unexpected {extra}')
    for name, tensor in tensors.items():
        if tensor.shape != own[name].shape or tensor.dtype != own[name].dtype:
            raise CheckpointError(f'{component!r} tensor {name!r} is {tuple(tensor.shape)} '
                                  f'{tensor.dtype}, module has {tuple(own[name].shape)} '
                                  f'{own[name].dtype}')
    floats = [tensor.reshape(-1) for tensor in tensors.values() if tensor.is_floating_point()]
    if floats and not torch.isfinite(torch.cat(floats)).all():     # one check for all
        bad = next(name for name, tensor in tensors.items()
                   if tensor.is_floating_point() and not torch.isfinite(tensor).all())
        raise CheckpointError(f'{component!r} tensor {bad!r} contains NaN or inf')
    with torch.no_grad():       # into the parameters and buffers themselves (own are views)
        for name, tensor in tensors.items():
            own[name].copy_(tensor)
    return info


def save_checkpoint(path: str | os.PathLike, module: nn.Module, component: str,
                    version: int = 0, skip: Iterable[str] = ()) -> Path:
    """Write the module to path atomically (temporary file, fsync, rename)."""
    return write_atomic(path, to_bytes(module, component, version, skip))


def read_checkpoint_info(path: str | os.PathLike) -> BlobInfo:
    """Return a checkpoint file's BlobInfo (component, version); CheckpointError naming it."""
    path = Path(path)
    try:
        return read_info(read_checkpoint_bytes(path))[0]
    except CheckpointError as exc:
        message = str(exc)
        raise CheckpointError(message if message.startswith(str(path))
                              else f'{path}: {message}') from None


def load_checkpoint(path: str | os.PathLike, module: nn.Module, component: str,
                    skip: Iterable[str] = ()) -> BlobInfo:
    """Load a checkpoint file into the module, naming the file in any error."""
    path = Path(path)
    data = read_checkpoint_bytes(path)
    try:
        return load_into(module, data, component, skip)
    except CheckpointError as exc:
        raise CheckpointError(f'{path}: {exc}') from None
