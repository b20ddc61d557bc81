"""Where the training networks live: the `device` parameter (cpu | cuda) and batch moves.

The learners that train (SAC, DRL, IQL, DQN) build their networks on the CPU, as before, and
then move them, so a seed gives the same initial weights on every device; their random draws
stay on CPU generators (states that resume on any device). A minibatch crosses to the device
once per update, whole; weights leave it only as CPU tensors (blobs, checkpoints, states).
"""

from __future__ import annotations

from typing import TypeVar

import torch

from mixcvar_ros.core.errors import CoreInputError

DEVICES = ('cpu', 'cuda')
CPU = torch.device('cpu')

Batch = TypeVar('Batch', bound=tuple)


def resolve_device(name: str | torch.device) -> torch.device:
    """Return the torch device for `device`; CoreInputError naming why cuda cannot be used."""
    device = torch.device(name)
    if device.type == 'cuda' and not torch.cuda.is_available():
        raise CoreInputError(
            f'device is {str(name)!r} but torch.cuda.is_available() is False on this machine '
            f'(no CUDA GPU or driver, or a CPU-only torch build; this is torch '
            f'{torch.__version__}): use device:=cpu')
    return device


def batch_to(batch: Batch, device: torch.device) -> Batch:
    """Return a NamedTuple batch of tensors on device (the batch itself when already there)."""
    if all(t.device == device for t in batch):
        return batch
    return type(batch)(*(t.to(device, non_blocking=True) for t in batch))
