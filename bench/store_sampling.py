"""Store throughput: write, index and sample 2e5 transitions, next to raw mcap on the same data.

Writes a bag of HalfCheetah-sized steps (obs_dim 18, act_dim 6, B = 16 slots per message,
1000-step episodes staggered across the slots, the writer flushed at every episode end as the
rollout node does) with ``BagWriter``, and the same messages with mcap's own ``Writer``; then
builds a ``TransitionIndex`` and times ``sample(200_000)``, next to two raw baselines that read
every message with mcap's reader into numpy arrays (decoded with mcap_ros2's DecoderFactory,
or with ``np.frombuffer`` at a fixed offset) and sample from memory. All in one run.

Run: PYTHONPATH=. .venv/bin/python bench/store_sampling.py [--transitions 200000]
(with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a ROS_DOMAIN_ID, as for anything rclpy).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from mcap_ros2.decoder import DecoderFactory
from rclpy.serialization import serialize_message

from mixcvar_ros.store import BagWriter, qos_profile_yaml
from mixcvar_ros.store.msgdefs import full_definition
from mixcvar_ros.store.transitions import TransitionIndex
from msg_schemas import codec
from msg_schemas.records import ActionBatch, INFO_FIELDS, RewardBatch, StateBatch

TYPE = 'std_msgs/msg/Float64MultiArray'
TOPICS = ('/bench/state', '/bench/action', '/bench/reward')


def make_messages(transitions: int, batch: int, obs_dim: int, act_dim: int,
                  episode_len: int, seed: int = 0) -> tuple[list[tuple[str, bytes, int]],
                                                            set[int]]:
    """Return the serialized (topic, cdr, log time) stream and the indexes to flush after."""
    rng = np.random.default_rng(seed)
    steps = -(-transitions // batch)
    offsets = (np.arange(batch) * episode_len) // batch     # stagger the episode ends
    messages: list[tuple[str, bytes, int]] = []
    flush_after: set[int] = set()
    ones = np.ones(batch, bool)
    for seq in range(steps):
        step = (seq + offsets) % episode_len
        episode = (seq + offsets) // episode_len
        obs = rng.normal(size=(batch, obs_dim))
        ends = step == episode_len - 1
        records = (
            codec.encode_state(StateBatch(seq, ones, episode, step, np.zeros(batch, int), 0,
                                          obs)),
            codec.encode_action(ActionBatch(seq, np.zeros(batch, int), 0,
                                            rng.uniform(-1, 1, size=(batch, act_dim)))),
            codec.encode_reward(RewardBatch(seq, ones, rng.normal(size=batch),
                                            ends & (episode % 2 == 0), ends & (episode % 2 == 1),
                                            rng.normal(size=(batch, obs_dim)),
                                            np.full((batch, len(INFO_FIELDS)), np.nan))))
        for topic, msg in zip(TOPICS, records):
            messages.append((topic, serialize_message(msg), 1_000_000 * seq + len(messages)))
        if ends.any():
            flush_after.add(len(messages) - 1)
    return messages, flush_after


def write_store(path: Path, messages, flush_after: set[int], compression: str) -> float:
    """Write the messages with BagWriter; return seconds."""
    start = time.perf_counter()
    with BagWriter(path, compression=compression, max_file_bytes=256 << 20) as bag:
        for topic in TOPICS:
            bag.add_topic(topic, TYPE, qos_profile_yaml(depth=100))
        for i, (topic, data, stamp) in enumerate(messages):
            bag.write(topic, data, stamp)
            if i in flush_after:
                bag.flush()
    return time.perf_counter() - start


def write_raw(path: Path, messages, flush_after: set[int], compression: str) -> float:
    """Write the same messages with mcap's Writer (one file, same chunking); return seconds."""
    kinds = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
             'none': CompressionType.NONE}
    start = time.perf_counter()
    with open(path, 'wb') as stream:
        writer = Writer(stream, chunk_size=1 << 20, compression=kinds[compression])
        writer.start(profile='ros2', library='bench')
        schema = writer.register_schema(TYPE, 'ros2msg', full_definition(TYPE).encode())
        channels = {t: writer.register_channel(t, 'cdr', schema) for t in TOPICS}
        for i, (topic, data, stamp) in enumerate(messages):
            writer.add_message(channels[topic], stamp, data, stamp, i)
            if i in flush_after:
                writer.flush()
        writer.finish()
    return time.perf_counter() - start


def raw_read(path: Path, decode: bool) -> tuple[float, dict[str, np.ndarray]]:
    """Read every message with mcap's reader into transition arrays; return (s, arrays)."""
    start = time.perf_counter()
    parts: dict[int, dict[str, np.ndarray]] = {}
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ('obs', 'actions', 'rewards',
                                                         'next_obs', 'terminals')}
    with open(path, 'rb') as stream:
        if decode:
            reader = make_reader(stream, decoder_factories=[DecoderFactory()])
            items = ((channel.topic, np.asarray(msg.data, dtype=np.float64),
                      msg.layout.data_offset, msg.layout.dim[0].size)
                     for _, channel, _, msg in reader.iter_decoded_messages())
        else:
            reader = make_reader(stream)
            items = (raw_table(channel.topic, message.data)
                     for _, channel, message in reader.iter_messages())
        for topic, data, offset, batch in items:
            seq = int(data[0])
            table = data[offset:].reshape(batch, -1)
            got = parts.setdefault(seq, {})
            got[topic.rsplit('/', 1)[1]] = table
            if len(got) == 3:
                del parts[seq]
                state, action, reward = got['state'], got['action'], got['reward']
                stepped = reward[:, 0] == 1.0
                obs_dim = state.shape[1] - 4
                rows['obs'].append(state[stepped, 4:])
                rows['actions'].append(action[stepped, 1:])
                rows['rewards'].append(reward[stepped, 3])
                rows['next_obs'].append(reward[stepped, 4:4 + obs_dim])
                rows['terminals'].append(reward[stepped, 1] == 1.0)
    arrays = {k: np.concatenate(v).astype(np.float32 if k != 'terminals' else bool)
              for k, v in rows.items()}
    return time.perf_counter() - start, arrays


def raw_table(topic: str, cdr: bytes) -> tuple[str, np.ndarray, int, int]:
    """Parse the Float64MultiArray the fixed-offset way (labels skipped by their lengths)."""
    pos = 8                                    # encapsulation + dim count
    batch = 0
    for dim in range(2):
        size = int.from_bytes(cdr[pos:pos + 4], 'little')
        pos += 4 + size
        pos += (-(pos - 4)) % 4
        if dim == 0:
            batch = int.from_bytes(cdr[pos:pos + 4], 'little')
        pos += 8
    offset = int.from_bytes(cdr[pos:pos + 4], 'little')
    count = int.from_bytes(cdr[pos + 4:pos + 8], 'little')
    pos += 8
    pos += (-(pos - 4)) % 8
    return topic, np.frombuffer(cdr, '<f8', count, pos), offset, batch


def timed(fn, repeat: int) -> float:
    """Median seconds of fn() over repeat runs."""
    times = []
    for _ in range(repeat):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def main() -> None:
    """Write, index, sample; print one table."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--transitions', type=int, default=200_000)
    parser.add_argument('--samples', type=int, default=200_000)
    parser.add_argument('--batch', type=int, default=16)
    parser.add_argument('--obs-dim', type=int, default=18)
    parser.add_argument('--act-dim', type=int, default=6)
    parser.add_argument('--episode-len', type=int, default=1000)
    parser.add_argument('--compression', default='zstd', choices=('zstd', 'lz4', 'none'))
    parser.add_argument('--repeat', type=int, default=3)
    parser.add_argument('--dir', default=None, help='work directory (default: a temp dir)')
    args = parser.parse_args()
    work = Path(args.dir or tempfile.mkdtemp(prefix='store_sampling_'))
    work.mkdir(parents=True, exist_ok=True)
    try:
        run(args, work)
    finally:
        if args.dir is None:
            shutil.rmtree(work, ignore_errors=True)


def run(args: argparse.Namespace, work: Path) -> None:
    """Run every measurement in the work directory and print the table."""
    messages, flush_after = make_messages(args.transitions, args.batch, args.obs_dim,
                                          args.act_dim, args.episode_len)
    steps = len(messages) // 3
    n = steps * args.batch
    print(f'{n} transitions = {steps} steps x B={args.batch}, obs_dim {args.obs_dim}, '
          f'act_dim {args.act_dim}, {len(messages)} messages, {args.compression}, '
          f'{len(flush_after)} flushes', flush=True)
    bag = work / 'bag'
    t_write = write_store(bag, messages, flush_after, args.compression)
    t_raw_write = write_raw(work / 'raw.mcap', messages, flush_after, args.compression)
    size = sum(f.stat().st_size for f in bag.glob('*.mcap'))
    del messages

    start = time.perf_counter()
    index = TransitionIndex(bag)
    t_index = time.perf_counter() - start
    assert len(index) == n and not index.problems, (len(index), index.problems)
    rng = np.random.default_rng(0)
    t_sample = timed(lambda: index.sample(args.samples, rng), args.repeat)
    t_small = timed(lambda: index.sample(256, rng), args.repeat)
    t_all = timed(index.all, 1)
    index_bytes = index.index_bytes
    chunks = index.chunks

    t_decoded, arrays = raw_read(work / 'raw.mcap', decode=True)
    t_frombuffer, arrays_fast = raw_read(work / 'raw.mcap', decode=False)
    assert len(arrays['obs']) == n and np.array_equal(arrays['obs'], arrays_fast['obs'])
    mine = index.all()
    assert np.array_equal(mine['obs'], arrays['obs'])
    assert np.array_equal(mine['next_obs'], arrays['next_obs'])
    assert np.array_equal(mine['actions'], arrays['actions'])
    memory = sum(a.nbytes for a in arrays.values())
    t_mem_sample = timed(lambda: {k: v[rng.integers(0, n, args.samples)]
                                  for k, v in arrays.items()}, args.repeat)
    index.close()

    def rate(seconds: float, count: int = n) -> str:
        return f'{count / seconds / 1e3:,.0f}k/s'

    print(f'\nstore: {size / 2**20:.1f} MiB in {len(list(bag.glob("*.mcap")))} file(s), '
          f'{chunks} chunks; index {index_bytes / 2**20:.2f} MiB = '
          f'{index_bytes / n:.1f} B/transition (raw arrays in memory: '
          f'{memory / 2**20:.1f} MiB)\n')
    print('| step | time | transitions/s |')
    print('|---|---|---|')
    print(f'| write, BagWriter ({args.compression}, flush per episode) | {t_write:.2f} s | '
          f'{rate(t_write)} |')
    print(f'| write, raw mcap Writer (same chunks) | {t_raw_write:.2f} s | '
          f'{rate(t_raw_write)} |')
    print(f'| TransitionIndex build (decode + check every message) | {t_index:.2f} s | '
          f'{rate(t_index)} |')
    print(f'| sample({args.samples:,}) from the index (median of {args.repeat}) | '
          f'{t_sample:.3f} s | {rate(t_sample, args.samples)} |')
    print(f'| sample(256) from the index | {t_small * 1e3:.1f} ms | {rate(t_small, 256)} |')
    print(f'| all() from the index | {t_all:.2f} s | {rate(t_all)} |')
    print(f'| raw read: mcap reader + mcap_ros2 decode into numpy | {t_decoded:.2f} s | '
          f'{rate(t_decoded)} |')
    print(f'| raw read: mcap reader + np.frombuffer into numpy | {t_frombuffer:.2f} s | '
          f'{rate(t_frombuffer)} |')
    print(f'| sample({args.samples:,}) from those in-memory arrays | {t_mem_sample:.3f} s | '
          f'{rate(t_mem_sample, args.samples)} |')
    print(f'\n(cpu count {os.cpu_count()}; all numbers from this one run)')


if __name__ == '__main__':
    main()
