"""Write a rosbag2 bag directory of split, chunked MCAP files from already-serialized CDR.

A bag is what ``ros2 bag record -s mcap`` leaves: ``metadata.yaml`` (BagMetadata version 9) and
``<bagname>_<k>.mcap`` files of profile ``ros2`` with zstd, lz4 or uncompressed chunks. What a
crash or a full disk leaves is docs/store.md's "Crash safety". This module does not need rclpy.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable, Mapping, NamedTuple, Sequence

import yaml

from .bagfiles import (COMPRESSIONS, RESERVE_EXTRA, BagFileInfo, OpenFile, Reserve, TopicInfo,
                       bag_metadata, finish_file, parse_offered_qos, write_metadata_file)
from .errors import (
    BagExistsError,
    StoreClosedError,
    StoreConfigError,
    StoreError,
    StoreFullError,
    UnknownTopicError,
)
from .mcap_format import BAG_INFO_KEY, METADATA_FILE, split_key
from .msgdefs import full_definition, normalize_type_name, type_description_hash
from .reindex import adopt_files


class DroppedFile(NamedTuple):
    """A closed file the disk cap deleted (oldest first)."""

    path: str
    message_count: int
    size_bytes: int
    total_bytes_after: int


class BagWriter:
    """Write a rosbag2-compatible bag directory of split MCAP files.

    ``path`` is the bag directory (created; it must not already hold a bag). Files are split
    when the current one reaches ``max_file_bytes`` bytes on disk (checked as chunks are
    written, so a file can pass it by up to one chunk) or ``max_file_messages`` messages, or
    when ``split()`` is called. ``max_total_bytes > 0`` caps the bag: each time a file closes,
    the oldest closed files are deleted (never the newest) until the bag fits, each reported
    in ``dropped_files`` and to ``on_drop``. ``on_file_closed`` is called with each file's
    ``BagFileInfo`` once it is complete and listed in metadata.yaml. Not thread-safe.
    """

    def __init__(self, path: str | os.PathLike[str], *, compression: str = 'zstd',
                 chunk_size: int = 1024 * 1024, max_file_bytes: int = 0,
                 max_file_messages: int = 0, max_total_bytes: int = 0,
                 on_drop: Callable[[DroppedFile], None] | None = None,
                 on_file_closed: Callable[[BagFileInfo], None] | None = None,
                 fsync: bool = True, custom_data: Mapping[str, str] | None = None,
                 msg_prefixes: Sequence[Path] | None = None, append: bool = False,
                 on_repair: Callable[[Any], None] | None = None) -> None:
        """Create the bag directory (or continue a bag); the first file opens at the first write.

        With ``append=True`` an existing bag is continued in new files: its files are kept and
        listed (an incomplete one, left by a crash, is repaired first: see reindex, and each
        repair is passed to ``on_repair``), their topics stay declared, and its custom_data is
        kept under the given one.
        """
        if compression not in COMPRESSIONS:
            raise StoreConfigError(
                f'compression must be one of {sorted(COMPRESSIONS)}, got {compression!r}')
        for name, value in (('chunk_size', chunk_size), ('max_file_bytes', max_file_bytes),
                            ('max_file_messages', max_file_messages),
                            ('max_total_bytes', max_total_bytes)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise StoreConfigError(f'{name} must be an int >= 0, got {value!r}')
        if max_total_bytes and not (max_file_bytes or max_file_messages):
            raise StoreConfigError(
                'max_total_bytes needs max_file_bytes or max_file_messages: the cap drops '
                'whole closed files, so the bag must be split into several')
        self.path = Path(path)
        existing = (self.path / METADATA_FILE).exists() or any(self.path.glob('*.mcap'))
        if existing and not append:
            raise BagExistsError(str(self.path), 'already holds a bag (metadata.yaml or .mcap '
                                 'files); choose a new directory')
        self.path.mkdir(parents=True, exist_ok=True)
        self.compression = compression
        self.chunk_size = chunk_size
        self.max_file_bytes = max_file_bytes
        self.max_file_messages = max_file_messages
        self.max_total_bytes = max_total_bytes
        self.on_drop = on_drop
        self.on_file_closed = on_file_closed
        self.fsync = fsync
        self.custom_data = dict(custom_data) if custom_data else None
        self.msg_prefixes = msg_prefixes
        self.topics: dict[str, TopicInfo] = {}
        self.files: list[BagFileInfo] = []
        self.dropped_files: list[DroppedFile] = []
        self._next_index = 0
        self._open: OpenFile | None = None
        self._closed = False
        self._reserve = Reserve(self.path, chunk_size + RESERVE_EXTRA)
        if existing:
            self._adopt(on_repair)
        else:
            self._write_metadata()     # a bag directory always has one (a full disk later)

    def _adopt(self, on_repair: Callable[[Any], None] | None) -> None:
        """Take over an existing bag's files (repairing crashed ones) and continue after them."""
        try:
            old = yaml.safe_load((self.path / METADATA_FILE).read_text(encoding='utf-8'))
            kept = dict(old[BAG_INFO_KEY].get('custom_data') or {})
        except (OSError, ValueError, yaml.YAMLError, KeyError, TypeError, AttributeError):
            kept = {}
        self.custom_data = {**kept, **(self.custom_data or {})} or None
        report = adopt_files(self.path, self.compression, self.fsync)
        for repaired in report.files:
            self.files.append(repaired.info)
            for topic in repaired.topics:
                self.topics.setdefault(topic.name, topic)
            if repaired.rewritten and on_repair is not None:
                on_repair(repaired)
        indices = [split_key(p)[0] for p in self.path.glob('*.mcap')]
        self._next_index = max(indices, default=-1) + 1
        self._write_metadata()

    # -- topics and messages ---------------------------------------------------------------

    def add_topic(self, name: str, type_name: str, offered_qos_yaml: str = '') -> TopicInfo:
        """Declare a topic before writing to it; re-adding it with the same type is a no-op."""
        self._check_open()
        type_name = normalize_type_name(type_name)
        known = self.topics.get(name)
        if known is not None:
            if known.type_name != type_name:
                raise StoreConfigError(
                    f'topic {name!r} was added as {known.type_name}, not {type_name}')
            return known
        topic = TopicInfo(
            name=name, type_name=type_name, offered_qos_yaml=offered_qos_yaml.strip(),
            offered_qos_profiles=parse_offered_qos(name, offered_qos_yaml),
            type_description_hash=type_description_hash(type_name, self.msg_prefixes),
            definition=full_definition(type_name, self.msg_prefixes))
        self.topics[name] = topic
        if self._open is not None:
            self._open.add_topic(topic)
        return topic

    def write(self, topic: str, serialized_cdr: bytes, log_time_ns: int,
              publish_time_ns: int | None = None) -> None:
        """Append one serialized message (rclpy.serialization bytes) to the bag."""
        current = self._open
        if current is None:
            self._check_open()
            if topic not in self.topics:
                raise UnknownTopicError(str(self.path), f'topic {topic!r} was not added with '
                                        'add_topic()')
            current = self._open_next()
        channel_id = current.channel_ids.get(topic)
        if channel_id is None:
            raise UnknownTopicError(str(self.path), f'topic {topic!r} was not added with '
                                    'add_topic()')
        count = current.message_count
        # sequence: the message's index in its file, as rosbag2 numbers them per file
        current.add_message(channel_id, log_time_ns, serialized_cdr,
                            log_time_ns if publish_time_ns is None else publish_time_ns,
                            count & 0xFFFFFFFF)
        current.counts[channel_id] += 1
        if count == 0:
            current.start_ns = current.end_ns = log_time_ns
        elif log_time_ns > current.end_ns:
            current.end_ns = log_time_ns
        elif log_time_ns < current.start_ns:
            current.start_ns = log_time_ns
        current.message_count = count = count + 1
        if self._reserve.released and current.stream.reserve is not None:
            current.stream.reserve = None        # what is left is for closing the bag
            raise StoreFullError(str(current.path), 'the disk is full: the bag keeps the '
                                 f'{self.message_count} messages written and closes in its '
                                 'reserve; no more are taken')
        if ((self.max_file_messages and count >= self.max_file_messages)
                or (self.max_file_bytes and current.stream.position >= self.max_file_bytes)):
            self._close_current()

    def flush(self) -> None:
        """Write the chunk in progress now (a smaller chunk, but nothing buffered to lose)."""
        if self._open is not None:
            self._open.mcap.flush()

    def split(self) -> None:
        """Close the current file now; the next write starts a new one (e.g. per N episodes)."""
        self._check_open()
        if self._open is not None:
            self._close_current()

    def close(self) -> None:
        """Finish the open file and write the final metadata.yaml; idempotent.

        If the open file cannot be finished (a full disk), it stays as a crash leaves it
        (its complete chunks readable; reindex repairs it), metadata.yaml still lists the
        closed files, and the error is raised.
        """
        if self._closed:
            return
        self._closed = True
        try:
            self._close()
        finally:
            self._reserve.remove()

    def _close(self) -> None:
        if self._open is None and not self.files and not self.dropped_files:
            self._open_next()  # a bag always has a file, as rosbag2 writes one
        if self._open is None:
            self._write_metadata()
            return
        try:
            self._close_current()
        except OSError:
            broken, self._open = self._open, None
            if broken is not None:
                try:
                    broken.stream.close()
                except OSError:
                    pass
            try:
                self._write_metadata()
            except StoreError:
                pass
            raise

    def __enter__(self) -> BagWriter:
        """Use as a context manager; the bag is closed on exit."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Close the bag (also after an exception: what was written is kept)."""
        self.close()

    # -- state -----------------------------------------------------------------------------

    @property
    def next_file_name(self) -> str:
        """Name of the file the next write opens (when none is open)."""
        return f'{self.path.name}_{self._next_index}.mcap'

    @property
    def current_file(self) -> Path | None:
        """Path of the file being written, if one is open."""
        return None if self._open is None else self._open.path

    @property
    def message_count(self) -> int:
        """Messages in the listed (closed, not dropped) files and the open file."""
        return (sum(f.message_count for f in self.files)
                + (self._open.message_count if self._open is not None else 0))

    @property
    def total_bytes(self) -> int:
        """Bytes on disk of the listed files and the open file."""
        return (sum(f.size_bytes for f in self.files)
                + (self._open.stream.position if self._open is not None else 0))

    # -- internals -------------------------------------------------------------------------

    def _check_open(self) -> None:
        if self._closed:
            raise StoreClosedError(str(self.path), 'the writer is closed')

    def _open_next(self) -> OpenFile:
        name = f'{self.path.name}_{self._next_index}.mcap'
        self._next_index += 1
        try:
            current = OpenFile(self.path / name, COMPRESSIONS[self.compression],
                               self.chunk_size, None if self._reserve.released
                               else self._reserve)
        except FileExistsError:
            raise BagExistsError(str(self.path / name), 'exists already; another writer '
                                 'uses this bag directory') from None
        for topic in self.topics.values():
            current.add_topic(topic)
        self._open = current
        return current

    def _close_current(self) -> None:
        current = self._open
        assert current is not None
        info = finish_file(current, self.topics.values(), self.fsync)
        self._open = None
        self.files.append(info)
        self._write_metadata()
        if self.on_file_closed is not None:
            self.on_file_closed(info)
        if self.max_total_bytes:
            self._apply_cap()

    def _apply_cap(self) -> None:
        while len(self.files) > 1 and self.total_bytes > self.max_total_bytes:
            oldest = self.files.pop(0)
            # metadata first: a crash in between leaves an unlisted file, never a listed
            # file that is missing (which rosbag2 and rosbags refuse).
            self._write_metadata()
            try:
                (self.path / oldest.path).unlink()
            except FileNotFoundError:
                pass
            dropped = DroppedFile(oldest.path, oldest.message_count, oldest.size_bytes,
                                  self.total_bytes)
            self.dropped_files.append(dropped)
            if self.on_drop is not None:
                self.on_drop(dropped)

    def _metadata(self, files: list[BagFileInfo]) -> dict[str, Any]:
        return bag_metadata(files, self.topics.values(), self.custom_data)

    def _write_metadata(self) -> None:
        write_metadata_file(self.path / METADATA_FILE, self._metadata(self.files), self.fsync)
