"""Safetensors payloads in a UInt8MultiArray: `weights/*` (checkpoint blobs) and `episodes`.

Nothing is ever pickled. Layouts: msg_schemas/README.md.
"""

from __future__ import annotations

import array
import json
import re
from typing import Any

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load as _st_load
from safetensors.numpy import save as _st_save
from std_msgs.msg import UInt8MultiArray

from msg_schemas.checks import (MAX_INT64, check_finite, dimension, float_array, int_scalar,
                                layout_dims)
from msg_schemas.errors import DTypeError, LayoutError, PayloadError, SizeMismatchError
from msg_schemas.records import EpisodeRecord

# Label of the single dim of every UInt8MultiArray (weights, episodes).
SAFETENSORS_LABEL = 'safetensors'
# safetensors metadata 'schema' of an EpisodeRecord blob.
EPISODE_SCHEMA = 'mixcvar_ros/EpisodeRecord/1'
EPISODE_TENSORS = ('observations', 'actions', 'rewards', 'final_observation')
EPISODE_SCALARS = ('slot', 'episode', 'version', 'neutral_version')
# A safetensors header longer than this is garbage, not a header (safetensors' own limit).
MAX_HEADER_BYTES = 100_000_000


def parse_safetensors_header(blob: bytes, topic: str = 'weights') -> dict:
    """Check that blob is a well-formed safetensors file; return its JSON header.

    Checks the 8-byte little-endian header length, that the header is a JSON object of
    tensor entries (dtype, shape, data_offsets) plus an optional string-valued
    '__metadata__', and that the data offsets tile the byte buffer exactly.
    """
    if len(blob) < 8:
        raise PayloadError(topic, 'data', f'{len(blob)} bytes is too short for a safetensors '
                                          f'header')
    size = int.from_bytes(blob[:8], 'little')
    if size < 2 or size > MAX_HEADER_BYTES or 8 + size > len(blob):
        raise PayloadError(topic, 'data', f'header length {size} does not fit in '
                                          f'{len(blob)} bytes (not safetensors)')
    try:
        header = json.loads(blob[8:8 + size])
    except (UnicodeDecodeError, ValueError) as exc:
        raise PayloadError(topic, 'data', f'safetensors header is not JSON: {exc}') from None
    if not isinstance(header, dict):
        raise PayloadError(topic, 'data', 'safetensors header is not a JSON object')
    meta = header.get('__metadata__', {})
    if not isinstance(meta, dict) or not all(isinstance(v, str) for v in meta.values()):
        raise PayloadError(topic, '__metadata__', 'must map strings to strings')
    buffer = len(blob) - 8 - size
    spans = []
    for name, entry in header.items():
        if name == '__metadata__':
            continue
        try:
            begin, end = entry['data_offsets']
            shape = entry['shape']
            ok = (isinstance(entry['dtype'], str) and isinstance(shape, list)
                  and all(isinstance(d, int) and d >= 0 for d in shape)
                  and isinstance(begin, int) and isinstance(end, int) and 0 <= begin <= end)
        except (KeyError, TypeError, ValueError):
            ok = False
        if not ok:
            raise PayloadError(topic, name, 'is not a safetensors tensor entry (dtype, shape, '
                                            'data_offsets)')
        spans.append((begin, end))
    spans.sort()
    covered = 0
    for begin, end in spans:
        if begin != covered:
            raise PayloadError(topic, 'data', f'tensor bytes do not tile the buffer (gap or '
                                              f'overlap at byte {begin})')
        covered = end
    if covered != buffer:
        raise PayloadError(topic, 'data', f'tensors cover {covered} bytes, the buffer has '
                                          f'{buffer} (truncated or padded)')
    return header


def _safetensors_msg(blob: bytes) -> UInt8MultiArray:
    """Wrap bytes in a UInt8MultiArray labelled 'safetensors'."""
    msg = UInt8MultiArray()
    msg.layout.dim = [dimension(SAFETENSORS_LABEL, len(blob), len(blob))]
    msg.layout.data_offset = 0
    msg.data = array.array('B', blob)
    return msg


def _safetensors_bytes(msg: Any, topic: str) -> bytes:
    """Check a UInt8MultiArray's layout; return its bytes (header not yet checked)."""
    dims, offset = layout_dims(msg, UInt8MultiArray, topic)
    if len(dims) != 1:
        raise LayoutError(topic, 'layout.dim', f'has {len(dims)} dims, expected 1 '
                                               f'({SAFETENSORS_LABEL!r})')
    if dims[0].label != SAFETENSORS_LABEL:
        raise LayoutError(topic, 'dim[0].label', f'{dims[0].label!r}, expected '
                                                 f'{SAFETENSORS_LABEL!r}')
    if offset != 0:
        raise LayoutError(topic, 'layout.data_offset', f'{offset}, expected 0')
    data = msg.data
    if isinstance(data, array.array) and data.typecode != 'B':
        raise DTypeError(topic, 'data', f"array typecode {data.typecode!r}, expected 'B'")
    if isinstance(data, np.ndarray) and data.dtype != np.uint8:
        raise DTypeError(topic, 'data', f'dtype {data.dtype}, expected uint8')
    try:
        blob = bytes(data)
    except (TypeError, ValueError) as exc:
        raise DTypeError(topic, 'data', f'is not bytes: {exc}') from None
    if int(dims[0].size) != len(blob) or int(dims[0].stride) != len(blob):
        raise SizeMismatchError(topic, 'dim[0].size', f'size {dims[0].size} stride '
                                                      f'{dims[0].stride}, data has {len(blob)}'
                                                      f' bytes')
    return blob


def encode_weights(blob: bytes) -> UInt8MultiArray:
    """Wrap a safetensors weights blob in a UInt8MultiArray (checked to parse as safetensors)."""
    if not isinstance(blob, (bytes, bytearray, memoryview)):
        raise DTypeError('weights', 'blob', f'must be bytes, got {type(blob).__name__}')
    blob = bytes(blob)
    parse_safetensors_header(blob, 'weights')
    return _safetensors_msg(blob)


def decode_weights(msg: Any) -> bytes:
    """Return the safetensors bytes of a weights message (label, size and header checked)."""
    blob = _safetensors_bytes(msg, 'weights')
    parse_safetensors_header(blob, 'weights')
    return blob


def _json_default(value: Any) -> Any:
    """Let numpy scalars and small arrays into the info JSON."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f'{type(value).__name__} is not JSON-serialisable')


def _check_episode(scalars: list[int], arrays: dict[str, np.ndarray]) -> None:
    """Check an episode's scalar ranges, array shapes and finiteness."""
    topic = 'episodes'
    for value, name, low in zip(scalars, EPISODE_SCALARS, (0, 0, -1, -1)):
        int_scalar(value, topic, name, low, MAX_INT64)
    obs, act, rew, final = (arrays[name] for name in EPISODE_TENSORS)
    for name, value, ndim in zip(EPISODE_TENSORS, (obs, act, rew, final), (2, 2, 1, 1)):
        if value.ndim != ndim:
            raise SizeMismatchError(topic, name, f'must have {ndim} dimension(s), got shape '
                                                 f'{value.shape}')
    steps = obs.shape[0]
    if steps < 1:
        raise SizeMismatchError(topic, 'observations', f'T = {steps}, an episode needs >= 1 '
                                                       f'step')
    if obs.shape[1] < 1 or act.shape[1] < 1:
        raise SizeMismatchError(topic, 'observations/actions', f'shapes {obs.shape} and '
                                                               f'{act.shape}: obs_dim and '
                                                               f'act_dim must be >= 1')
    if act.shape[0] != steps:
        raise SizeMismatchError(topic, 'actions', f'shape {act.shape} does not match T = {steps} '
                                                  f'of observations {obs.shape}')
    if rew.shape != (steps,):
        raise SizeMismatchError(topic, 'rewards', f'shape {rew.shape}, expected ({steps},) = (T,)')
    if final.shape != (obs.shape[1],):
        raise SizeMismatchError(topic, 'final_observation', f'shape {final.shape}, expected '
                                                            f'({obs.shape[1]},) = (obs_dim,)')
    for name, value in zip(EPISODE_TENSORS, (obs, act, rew, final)):
        check_finite(value, name, topic)


def _episode_parts(record: EpisodeRecord) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """Validate an EpisodeRecord; return its tensors and safetensors metadata."""
    topic = 'episodes'
    scalars = [int_scalar(getattr(record, name), topic, name, low, MAX_INT64)
               for name, low in zip(EPISODE_SCALARS, (0, 0, -1, -1))]
    arrays = {name: np.ascontiguousarray(float_array(getattr(record, name), topic, name,
                                                     2 if name in EPISODE_TENSORS[:2] else 1))
              for name in EPISODE_TENSORS}
    _check_episode(scalars, arrays)
    if not isinstance(record.terminated, (bool, np.bool_)):
        raise DTypeError(topic, 'terminated', f'must be bool, got '
                                              f'{type(record.terminated).__name__}')
    if not isinstance(record.info, dict):
        raise DTypeError(topic, 'info', f'must be a dict, got {type(record.info).__name__}')
    try:
        info = json.dumps(record.info, sort_keys=True, allow_nan=False, default=_json_default)
    except (TypeError, ValueError) as exc:
        raise PayloadError(topic, 'info', f'is not JSON-serialisable (no NaN/inf): '
                                          f'{exc}') from None
    epoch = int_scalar(record.epoch, topic, 'epoch', 0, MAX_INT64)
    metadata = {'schema': EPISODE_SCHEMA, 'terminated': 'true' if record.terminated else 'false',
                'info': info, 'epoch': str(epoch)}
    metadata.update({name: str(value) for name, value in zip(EPISODE_SCALARS, scalars)})
    return arrays, metadata


def encode_episode(record: EpisodeRecord) -> UInt8MultiArray:
    """Encode an EpisodeRecord as safetensors bytes in the 'episodes' UInt8MultiArray."""
    arrays, metadata = _episode_parts(record)
    return _safetensors_msg(_st_save(arrays, metadata=metadata))


_INT_TEXT = re.compile(r'-?[0-9]{1,19}')


def decode_episode(msg: Any) -> EpisodeRecord:
    """Decode and validate an 'episodes' UInt8MultiArray (safetensors, never pickle)."""
    topic = 'episodes'
    blob = _safetensors_bytes(msg, topic)
    header = parse_safetensors_header(blob, topic)
    meta = header.get('__metadata__', {})
    if meta.get('schema') != EPISODE_SCHEMA:
        raise PayloadError(topic, '__metadata__.schema', f'{meta.get("schema")!r}, expected '
                                                         f'{EPISODE_SCHEMA!r}')
    names = sorted(k for k in header if k != '__metadata__')
    if names != sorted(EPISODE_TENSORS):
        raise LayoutError(topic, 'tensors', f'{names}, expected {sorted(EPISODE_TENSORS)}')
    for name in EPISODE_TENSORS:
        if header[name]['dtype'] != 'F64':
            raise DTypeError(topic, name, f'dtype {header[name]["dtype"]}, expected F64')
    scalars = []
    for name in EPISODE_SCALARS:
        text = meta.get(name)
        if text is None or not _INT_TEXT.fullmatch(text):
            raise PayloadError(topic, f'__metadata__.{name}', f'{text!r} is not an integer')
        scalars.append(int(text))
    epoch = meta.get('epoch', '0')       # episodes recorded before epochs existed: 0
    if not _INT_TEXT.fullmatch(epoch) or int(epoch) < 0:
        raise PayloadError(topic, '__metadata__.epoch', f'{epoch!r} is not an integer >= 0')
    terminated = meta.get('terminated')
    if terminated not in ('true', 'false'):
        raise PayloadError(topic, '__metadata__.terminated', f'{terminated!r}, expected '
                                                             f'"true" or "false"')
    try:
        info = json.loads(meta.get('info', ''))
    except ValueError as exc:
        raise PayloadError(topic, '__metadata__.info', f'is not JSON: {exc}') from None
    if not isinstance(info, dict):
        raise PayloadError(topic, '__metadata__.info', 'is not a JSON object')
    try:
        arrays = _st_load(blob)
    except (SafetensorError, ValueError) as exc:
        raise PayloadError(topic, 'data', f'safetensors refused the bytes: {exc}') from None
    _check_episode(scalars, arrays)
    slot, episode, version, neutral = scalars
    return EpisodeRecord(slot=slot, episode=episode, version=version, neutral_version=neutral,
                         observations=arrays['observations'], actions=arrays['actions'],
                         rewards=arrays['rewards'],
                         final_observation=arrays['final_observation'],
                         terminated=terminated == 'true', info=info, epoch=int(epoch))
