"""Make a crashed bag a normal bag again: what `ros2 bag reindex` does, for our MCAP stores.

A writer killed mid-file leaves that file without its summary and footer, and the bag without
the metadata.yaml entry of it (or without metadata.yaml at all): our reader keeps what is
readable, but rosbags and mcap's seeking reader need the summary. `repair_file` rewrites such a
file with every message of its complete chunks, in file order, and a full summary; `reindex`
repairs every file of a bag directory and writes metadata.yaml listing them all. Complete files
are left as they are. A rewrite goes to a temporary file that replaces the original only once
it is complete and fsynced, so an interrupted reindex loses nothing; the command keeps the
original as `<name>.orig` (unless --no-backup), and a rewrite that does not fit on the disk is
removed again, leaving the bag as it was.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

from .bagfiles import (COMPRESSIONS, RESERVE_FILE, BagFileInfo, OpenFile, TopicInfo,
                       bag_metadata, finish_file, parse_offered_qos, write_metadata_file)
from .errors import StoreError, StoreWarning
from .mcap_format import METADATA_FILE, QOS_KEY, TYPE_HASH_KEY, split_key
from .reader import McapFile


def reindex_hint(bag: str | os.PathLike, problems: list[StoreWarning]) -> str:
    """Return the advice to run reindex when problems show a crash, else ''."""
    crashed = any(key in p.problem for p in problems
                  for key in ('truncated', 'no valid summary', 'not listed', 'metadata.yaml',
                              'missing'))
    if not crashed:
        return ''
    return (f'the bag looks left by a crash; `python -m mixcvar_ros reindex {bag}` makes it a '
            f'normal bag for every reader (nothing readable is lost)')


class RepairedFile(NamedTuple):
    """One file of a bag after reindexing: its listing, topics, and what was done."""

    path: Path
    info: BagFileInfo
    topics: list[TopicInfo]
    rewritten: bool                 # False: it was complete already
    problems: list[StoreWarning]    # what the reader found in it before


class ReindexReport(NamedTuple):
    """What reindex did to a bag directory."""

    bag: Path
    files: list[RepairedFile]
    skipped: list[StoreWarning]     # files with nothing readable (left as they are, unlisted)

    @property
    def messages(self) -> int:
        """Return the messages the listed files hold."""
        return sum(f.info.message_count for f in self.files)


def _topics(source: McapFile) -> dict[int, TopicInfo]:
    """Return the usable channels of a file as TopicInfo, keyed by channel id."""
    topics = {}
    for channel_id, (topic, type_name) in source.usable.items():
        channel = source.channels[channel_id]
        schema = source.schemas[channel.schema_id]
        qos = channel.metadata.get(QOS_KEY, '')
        topics[channel_id] = TopicInfo(
            name=topic, type_name=type_name, offered_qos_yaml=qos,
            offered_qos_profiles=parse_offered_qos(topic, qos),
            type_description_hash=channel.metadata.get(TYPE_HASH_KEY, ''),
            definition=schema.data.decode('utf-8', errors='replace'))
    return topics


def _complete_info(path: Path, source: McapFile, topics: dict[int, TopicInfo]) -> BagFileInfo:
    """Return the listing of a complete file from what the reader counted in it."""
    units = [u for u in source.units if not u.bad and u.messages]
    counts: dict[str, int] = {}
    for unit in source.units:
        if unit.bad:
            continue
        for channel_id, n in unit.counts.items():
            if channel_id in topics:
                name = topics[channel_id].name
                counts[name] = counts.get(name, 0) + n
    start = min((u.start_ns for u in units), default=0)
    end = max((u.end_ns for u in units), default=0)
    return BagFileInfo(path.name, start, end - start, sum(counts.values()),
                       path.stat().st_size, counts)


def repair_file(path: str | os.PathLike, compression: str = 'zstd',
                chunk_size: int = 1024 * 1024, fsync: bool = True,
                backup: bool = False) -> RepairedFile:
    """Give an incomplete .mcap its summary by rewriting its readable messages (else no-op).

    With backup=True the original is kept as `<name>.orig`. Raises StoreError if nothing in
    the file is readable, OSError if the rewrite cannot be written (a full disk): then the
    partial rewrite is removed and the original is as it was.
    """
    path = Path(path)
    source = McapFile(path)
    tmp = path.with_name(f'.{path.name}.reindex')
    try:
        problems = list(source.report.problems)
        if not source.report.opened:
            raise StoreError(str(path), '; '.join(p.problem for p in problems) or 'unreadable')
        topics = _topics(source)
        if source.report.complete:
            return RepairedFile(path, _complete_info(path, source, topics),
                                list(topics.values()), False, problems)
        tmp.unlink(missing_ok=True)
        out = None
        try:
            out = OpenFile(tmp, COMPRESSIONS[compression], chunk_size)
            by_name = {t.name: t for t in topics.values()}
            for topic in by_name.values():
                out.add_topic(topic)
            for message in source.messages():
                channel_id = out.channel_ids[message.topic]
                out.add_message(channel_id, message.log_time_ns, message.data,
                                message.log_time_ns, out.message_count & 0xFFFFFFFF)
                out.counts[channel_id] += 1
                if out.message_count == 0:
                    out.start_ns = out.end_ns = message.log_time_ns
                out.start_ns = min(out.start_ns, message.log_time_ns)
                out.end_ns = max(out.end_ns, message.log_time_ns)
                out.message_count += 1
            info = finish_file(out, by_name.values(), fsync)
        except BaseException:
            if out is not None:
                out.stream.close()
            tmp.unlink(missing_ok=True)      # its space back; the original is untouched
            raise
        info.path = path.name
    finally:
        source.close()
    if backup:
        os.replace(path, path.with_name(path.name + '.orig'))
    os.replace(tmp, path)
    if fsync:
        folder = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(folder)
        finally:
            os.close(folder)
    return RepairedFile(path, info, list(by_name.values()), True, problems)


def adopt_files(bag: Path, compression: str = 'zstd', fsync: bool = True,
                backup: bool = False) -> ReindexReport:
    """Repair every .mcap of a bag directory, in split order; return what each holds."""
    files, skipped = [], []
    for path in sorted(bag.glob('*.mcap'), key=split_key):
        try:
            files.append(repair_file(path, compression, fsync=fsync, backup=backup))
        except StoreError as err:
            skipped.append(StoreWarning(str(path), err.problem, 0))
    return ReindexReport(bag, files, skipped)


def reindex(bag: str | os.PathLike, compression: str = 'zstd', fsync: bool = True,
            backup: bool = True) -> ReindexReport:
    """Repair every file of a bag directory and (re)write its metadata.yaml listing them.

    Each rewritten file's original is kept as `<name>.orig` unless backup=False. The space
    reserve a crashed writer left (bagfiles.RESERVE_FILE) is removed first.
    """
    bag = Path(bag)
    if not bag.is_dir():
        raise StoreError(str(bag), 'not a bag directory')
    (bag / RESERVE_FILE).unlink(missing_ok=True)
    report = adopt_files(bag, compression, fsync, backup)
    if not report.files:
        raise StoreError(str(bag), 'no readable .mcap file to index'
                         + ''.join(f'; {Path(w.file).name}: {w.problem}' for w in report.skipped))
    topics: dict[str, TopicInfo] = {}
    for repaired in report.files:
        for topic in repaired.topics:
            topics.setdefault(topic.name, topic)
    write_metadata_file(bag / METADATA_FILE,
                        bag_metadata([f.info for f in report.files], topics.values()), fsync)
    return report


USAGE = '''usage: python -m mixcvar_ros reindex BAG [--compression zstd|lz4|none] [--no-backup]

Make a bag left by a crash (a killed rollout, a full disk) readable by every tool: each .mcap
without its summary is rewritten with every message of its complete chunks and a full summary,
and metadata.yaml is written listing every file (what `ros2 bag reindex` does). Files that are
complete already are left as they are; the original of a rewritten file is kept as
<name>.orig (--no-backup: replaced), and only once its rewrite is complete. A rewrite that
does not fit on the disk is removed and the bag left as it was (exit 1).
'''


def main(argv: list[str] | None = None) -> int:
    """Reindex the bag named on the command line; 2 on bad arguments or an unusable bag."""
    import sys

    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in ('-h', '--help'):
        sys.stdout.write(USAGE)
        return 0 if args else 2
    compression = 'zstd'
    if '--compression' in args:
        at = args.index('--compression')
        if at + 1 >= len(args) or args[at + 1] not in COMPRESSIONS:
            sys.stderr.write(f'reindex: --compression takes one of {sorted(COMPRESSIONS)}\n')
            return 2
        compression = args[at + 1]
        del args[at:at + 2]
    backup = '--no-backup' not in args
    args = [a for a in args if a != '--no-backup']
    if len(args) != 1:
        sys.stderr.write(USAGE)
        return 2
    try:
        report = reindex(args[0], compression, backup=backup)
    except OSError as exc:      # a full disk: the partial rewrite is gone, the bag unchanged
        where = f'{exc.filename}: ' if exc.filename else ''
        sys.stderr.write(f'reindex: {args[0]}: {where}{exc.strerror or exc}; nothing was '
                         f'changed (free some space and run it again)\n')
        return 1
    except StoreError as exc:
        sys.stderr.write(f'reindex: {exc}\n')
        return 1 if isinstance(exc.__cause__, OSError) else 2     # metadata.yaml unwritable
    for repaired in report.files:
        what = 'repaired' if repaired.rewritten else 'complete'
        kept = (f' (the original kept as {repaired.path.name}.orig)'
                if repaired.rewritten and backup else '')
        sys.stdout.write(f'{repaired.path.name}: {what}, {repaired.info.message_count} '
                         f'messages{kept}\n')
        if repaired.rewritten:
            for problem in repaired.problems:
                sys.stdout.write(f'    was: {problem.problem}\n')
    for skipped in report.skipped:
        sys.stdout.write(f'{Path(skipped.file).name}: unreadable, left out ({skipped.problem})\n')
    sys.stdout.write(f'{report.bag / METADATA_FILE}: written, {len(report.files)} files, '
                     f'{report.messages} messages\n')
    return 0
