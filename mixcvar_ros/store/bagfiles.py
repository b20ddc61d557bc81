"""The parts of a rosbag2 bag directory: one MCAP file being written, and metadata.yaml.

``OpenFile`` is the file being written (MCAP writer over an unbuffered file, its channel ids
and running counts) and ``finish_file`` completes it; ``bag_metadata`` and
``write_metadata_file`` make metadata.yaml (version 9). The writer and reindex build bags
from them. This module does not need rclpy.
"""

from __future__ import annotations

import errno
import io
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import yaml
from mcap.writer import CompressionType, Writer as McapWriter, __version__ as MCAP_VERSION

from msg_schemas.qos_yaml import QosYamlError, parse_qos_yaml

from .errors import StoreConfigError, StoreError
from .mcap_format import (BAG_INFO_KEY, MESSAGE_ENCODING, PROFILE, QOS_KEY, SCHEMA_ENCODING,
                          TYPE_HASH_KEY)

METADATA_VERSION = 9
ROS_DISTRO = 'jazzy'
LIBRARY = f'mixcvar_ros.store; mcap-python/{MCAP_VERSION}'
COMPRESSIONS = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                'none': CompressionType.NONE}


def parse_offered_qos(topic: str, text: str) -> tuple[dict[str, Any], ...]:
    """Return the profiles of a topic's offered_qos_yaml; StoreConfigError if it is no list."""
    try:
        return tuple(parse_qos_yaml(text, f'offered_qos_yaml of {topic!r}'))
    except QosYamlError as err:
        raise StoreConfigError(str(err)) from None


@dataclass(frozen=True)
class TopicInfo:
    """One recorded topic: what metadata.yaml and the MCAP channel say about it."""

    name: str
    type_name: str
    offered_qos_yaml: str
    offered_qos_profiles: tuple[dict[str, Any], ...]
    type_description_hash: str
    definition: str
    serialization_format: str = MESSAGE_ENCODING


@dataclass
class BagFileInfo:
    """One closed file of the bag, as listed in metadata.yaml's ``files``."""

    path: str
    starting_time_ns: int
    duration_ns: int
    message_count: int
    size_bytes: int
    topic_counts: dict[str, int] = field(default_factory=dict)


RESERVE_FILE = '.store_reserve'
# Bytes the reserve holds besides one chunk: the summary (schemas, channels, chunk indexes,
# statistics), the footer and two copies of metadata.yaml.
RESERVE_EXTRA = 256 * 1024


class Reserve:
    """Preallocated space in a bag directory, freed when the disk fills (writer.BagWriter)."""

    def __init__(self, folder: Path, size: int) -> None:
        """Allocate `size` bytes as RESERVE_FILE (none if even that does not fit)."""
        self.path = folder / RESERVE_FILE
        self.released = False
        try:
            with open(self.path, 'wb') as out:
                os.posix_fallocate(out.fileno(), 0, size)
        except OSError:          # no room for it now: the bag goes on without one
            self.path.unlink(missing_ok=True)
            self.released = True

    def release(self) -> bool:
        """Free the space; return False if it was freed already (nothing left to give)."""
        if self.released:
            return False
        self.released = True
        self.path.unlink(missing_ok=True)
        return True

    def remove(self) -> None:
        """Delete the reserve (the bag is closed)."""
        self.path.unlink(missing_ok=True)


class _ChunkFlushingFile:
    """Unbuffered file for the MCAP writer: each record group it writes reaches the OS at once.

    The MCAP writer buffers a chunk in memory and writes it (and its message index) when it is
    full, so unbuffered writes cost a few syscalls per chunk, not per message. ``tell`` is kept
    here rather than asked of the OS. With a reserve, the write that finds the disk full is
    undone (the file truncated to its last whole record), the reserve freed and the write done
    again, so the file stays whole and can still be closed.
    """

    def __init__(self, path: Path, reserve: Reserve | None = None) -> None:
        self._file = io.FileIO(str(path), 'xb')
        self.position = 0
        self.reserve = reserve

    def write(self, data: bytes) -> int:
        try:
            self._write_all(data)
        except OSError as err:
            if err.errno != errno.ENOSPC or self.reserve is None or not self.reserve.release():
                raise
            self._file.seek(self.position)
            self._file.truncate()
            self._write_all(data)
        self.position += len(data)
        return len(data)

    def _write_all(self, data: bytes) -> None:
        view = memoryview(data)
        while view:
            written = self._file.write(view)
            if written is None:  # pragma: no cover - only for non-blocking files
                continue
            view = view[written:]

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        """Nothing is buffered here; kept for the MCAP writer's interface."""

    def fsync(self) -> None:
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()


class OpenFile:
    """The file being written: its MCAP writer, channel ids and running statistics."""

    def __init__(self, path: Path, compression: CompressionType, chunk_size: int,
                 reserve: Reserve | None = None) -> None:
        """Create the file (it must not exist) and write the MCAP header."""
        self.path = path
        self.stream = _ChunkFlushingFile(path, reserve)
        self.mcap = McapWriter(self.stream, chunk_size=chunk_size, compression=compression)
        self.mcap.start(profile=PROFILE, library=LIBRARY)
        self.schema_ids: dict[str, int] = {}
        self.channel_ids: dict[str, int] = {}
        self.topic_names: dict[int, str] = {}
        self.counts: dict[int, int] = {}
        self.add_message = self.mcap.add_message
        self.message_count = 0
        self.start_ns = 0
        self.end_ns = 0

    def add_topic(self, topic: TopicInfo) -> None:
        """Register the topic's channel (and its type's schema, once per type)."""
        schema_id = self.schema_ids.get(topic.type_name)
        if schema_id is None:
            schema_id = self.mcap.register_schema(
                name=topic.type_name, encoding=SCHEMA_ENCODING,
                data=topic.definition.encode('utf-8'))
            self.schema_ids[topic.type_name] = schema_id
        channel_id = self.mcap.register_channel(
            topic=topic.name, message_encoding=topic.serialization_format, schema_id=schema_id,
            metadata={QOS_KEY: topic.offered_qos_yaml, TYPE_HASH_KEY: topic.type_description_hash})
        self.channel_ids[topic.name] = channel_id
        self.topic_names[channel_id] = topic.name
        self.counts[channel_id] = 0


def bag_metadata(files: Sequence[BagFileInfo], topics: Iterable[TopicInfo],
                 custom_data: Mapping[str, str] | None = None) -> dict[str, Any]:
    """Build the version-9 BagMetadata of the given files, laid out as rosbag2 does."""
    start = min((f.starting_time_ns for f in files if f.message_count), default=0)
    end = max((f.starting_time_ns + f.duration_ns for f in files if f.message_count),
              default=0)
    listed = []
    for topic in topics:
        listed.append({
            'topic_metadata': {
                'name': topic.name, 'type': topic.type_name,
                'serialization_format': topic.serialization_format,
                'offered_qos_profiles': [dict(p) for p in topic.offered_qos_profiles],
                'type_description_hash': topic.type_description_hash,
            },
            'message_count': sum(f.topic_counts.get(topic.name, 0) for f in files),
        })
    return {
        'version': METADATA_VERSION,
        'storage_identifier': 'mcap',
        'duration': {'nanoseconds': end - start},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': sum(f.message_count for f in files),
        'topics_with_message_count': listed,
        # MCAP chunk compression is internal to the file: for rosbag2 the bag itself is
        # uncompressed (no file or message compression).
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [f.path for f in files],
        'files': [{'path': f.path,
                   'starting_time': {'nanoseconds_since_epoch': f.starting_time_ns},
                   'duration': {'nanoseconds': f.duration_ns},
                   'message_count': f.message_count} for f in files],
        'custom_data': dict(custom_data) if custom_data else None,
        'ros_distro': ROS_DISTRO,
    }


def finish_file(current: OpenFile, topics: Iterable[TopicInfo], fsync: bool) -> BagFileInfo:
    """Complete an open file (its rosbag2 metadata record, summary, footer); return its info."""
    info = BagFileInfo(
        path=current.path.name, starting_time_ns=current.start_ns,
        duration_ns=current.end_ns - current.start_ns,
        message_count=current.message_count, size_bytes=0,
        topic_counts={current.topic_names[k]: v for k, v in current.counts.items()})
    # rosbag2 stores the bag's metadata inside each file it closes (ros2 bag info on a bare
    # .mcap reads it); ours describes this file alone, so its size does not grow with the
    # number of files.
    serialized = yaml.safe_dump(bag_metadata([info], topics), sort_keys=False)
    current.mcap.add_metadata('rosbag2', {'serialized_metadata': serialized})
    current.mcap.finish()
    if fsync:
        current.stream.fsync()
    current.stream.close()
    info.size_bytes = current.stream.position
    return info


def write_metadata_file(target: Path, metadata: dict[str, Any], fsync: bool = True) -> None:
    """Write a bag's metadata.yaml atomically: temp file, fsync, rename, fsync the folder."""
    text = yaml.safe_dump({BAG_INFO_KEY: metadata},
                          sort_keys=False, default_flow_style=False)
    temp = target.with_name(f'.{target.name}.tmp')
    try:
        with open(temp, 'w', encoding='utf-8') as out:
            out.write(text)
            out.flush()
            if fsync:
                os.fsync(out.fileno())
        os.replace(temp, target)
        if fsync:  # make the rename itself durable
            directory = os.open(target.parent, os.O_RDONLY)
            try:
                os.fsync(directory)
            finally:
                os.close(directory)
    except OSError as err:
        temp.unlink(missing_ok=True)        # a full disk: give its space back
        raise StoreError(str(target), f'cannot write metadata: {err}') from err
