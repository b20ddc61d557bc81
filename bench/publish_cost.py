"""What a record crossing two processes costs: the publish, and the reader's CPU per message.

The publisher sends --messages records every --gap seconds to a reader process driven by the
EventsExecutor, on the record topic's QoS (msg_schemas.qos), and times each
`Publisher.publish` call. The reader reports its process CPU time per message received (all
its threads: Fast DDS's too).

- `--topic state` (default): a raw (serialized) Float64MultiArray of --values doubles, as the
  step topics carry; the reader only counts it.
- `--topic episodes`: an 8-step InvertedPendulum-sized episode record, which the reader decodes
  and checks (`codec.decode_episode`) as the learner and iql nodes do, unless --no-decode.

Between publishes the publisher busy-waits (--work spin: warm caches) or runs memory-heavy
numpy work (--work numpy: cold caches, as in a step loop). --local-reader adds a subscription
in the publishing process (what a topic delivered in-process and shared with another process
has: the local readers' DDS copy); --busy-reader keeps the reader's process busy. Used for
docs/performance.md (fifth round).

    .venv/bin/python bench/publish_cost.py --work numpy --domain 141
    .venv/bin/python bench/publish_cost.py --topic episodes --gap 0.0025 --domain 141
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))       # this tree's msg_schemas, not an installed one

from mixcvar_ros.core.process import ros_child_environment  # noqa: E402

WORK_ELEMENTS = 1 << 19          # 4 MiB of float64: more than this machine's L2 per core
WARM_UP = 100                    # messages left out of both measurements (DDS's warm-up)


def make_node(name: str):
    """Return (node, executor): an rclpy node spun by the EventsExecutor."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    rclpy.init()
    node = rclpy.create_node(name)
    executor = EventsExecutor()
    executor.add_node(node)
    return node, executor


def message_of(args: argparse.Namespace) -> tuple[type, Any]:
    """Return the topic's message type and what the publisher sends."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray, UInt8MultiArray

    from msg_schemas.codec import encode_episode
    from msg_schemas.records import EpisodeRecord
    rng = np.random.default_rng(1)
    if args.topic == 'state':
        message = Float64MultiArray()
        message.data = rng.random(args.values).tolist()
        return Float64MultiArray, serialize_message(message)
    steps = 8
    record = EpisodeRecord(slot=3, episode=17, version=5, neutral_version=0,
                           observations=rng.random((steps, 4)), actions=rng.random((steps, 1)),
                           rewards=np.ones(steps), final_observation=rng.random(4),
                           terminated=True, info={'x_position': 0.1})
    return UInt8MultiArray, encode_episode(record)


def reader(args: argparse.Namespace) -> None:
    """Take the messages until --seconds have passed; print the count and CPU per message."""
    from msg_schemas.codec import decode_episode
    from msg_schemas.qos import qos_for
    msg_type, _ = message_of(args)
    node, executor = make_node('publish_cost_reader')
    received = [0]
    decode = args.topic == 'episodes' and not args.no_decode

    def on_message(msg: Any) -> None:
        received[0] += 1
        if decode:
            decode_episode(msg)

    node.create_subscription(msg_type, args.topic, on_message, qos_for(args.topic),
                             raw=args.topic == 'state')
    work = np.random.default_rng(0).random(WORK_ELEMENTS)
    # (wall, cpu, count) when the warm-up was over, and at the latest message since
    start = last = None
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        before = received[0]
        if args.busy_reader:
            executor.spin_once(timeout_sec=0)
            work.sum()
        else:
            executor.spin_once(timeout_sec=0.1)
        if received[0] != before and received[0] >= WARM_UP:
            last = (time.monotonic(), time.process_time(), received[0])
            start = start or last
    if start is None or last is start:
        print(f'reader: only {received[0]} messages', flush=True)
    else:
        count = last[2] - start[2]
        cpu = last[1] - start[1]
        wall = last[0] - start[0]
        print(f'reader: {received[0]} messages; after the first {WARM_UP}, '
              f'{1e6 * cpu / max(count, 1):.0f} us CPU per message '
              f'({100 * cpu / wall:.1f}% of a core over {wall:.1f} s)', flush=True)
    node.destroy_node()
    node.context.shutdown()


def publisher(args: argparse.Namespace) -> dict[str, float]:
    """Publish --messages records and return the publish times' percentiles in us."""
    from msg_schemas.qos import qos_for
    msg_type, message = message_of(args)
    node, executor = make_node('publish_cost_writer')
    pub = node.create_publisher(msg_type, args.topic, qos_for(args.topic))
    if args.local_reader:
        node.create_subscription(msg_type, args.topic, lambda msg: None, qos_for(args.topic),
                                 raw=True)
    deadline = time.monotonic() + 20.0
    while pub.get_subscription_count() < 1 + args.local_reader:
        if time.monotonic() > deadline:
            raise RuntimeError('the reader process was not matched within 20 s')
        executor.spin_once(timeout_sec=0.05)
    time.sleep(0.5)
    work = np.random.default_rng(2).random(WORK_ELEMENTS)
    costs = []
    for _ in range(args.messages):
        until = time.perf_counter() + args.gap
        while time.perf_counter() < until:
            if args.work == 'numpy':
                work.sum()
                work[::7] * 2.0
        start = time.perf_counter()
        pub.publish(message)
        costs.append(time.perf_counter() - start)
        if args.local_reader:
            executor.spin_once(timeout_sec=0)
    node.destroy_node()
    node.context.shutdown()
    us = np.array(costs[WARM_UP:]) * 1e6
    return {'median': float(np.median(us)), 'p25': float(np.percentile(us, 25)),
            'p75': float(np.percentile(us, 75)), 'mean': float(us.mean())}


def main(argv: list[str] | None = None) -> int:
    """Run the reader as a child process, then publish and print the costs."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--topic', choices=('state', 'episodes'), default='state',
                   help='what is sent (see above)')
    p.add_argument('--messages', type=int, default=3000, help='publishes timed')
    p.add_argument('--gap', type=float, default=1e-3, help='seconds between publishes')
    p.add_argument('--values', type=int, default=240, help='doubles per state message')
    p.add_argument('--work', choices=('spin', 'numpy'), default='numpy',
                   help='what the publisher does between publishes')
    p.add_argument('--local-reader', action='store_true',
                   help='also subscribe in the publishing process')
    p.add_argument('--busy-reader', action='store_true',
                   help="keep the reader's process busy")
    p.add_argument('--no-decode', action='store_true',
                   help='episodes: the reader only counts them')
    p.add_argument('--domain', type=int, default=141, help='ROS_DOMAIN_ID for both processes')
    p.add_argument('--role', choices=('pub', 'sub'), default='pub', help=argparse.SUPPRESS)
    p.add_argument('--seconds', type=float, default=0.0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.role == 'sub':
        reader(args)
        return 0
    # DDS on loopback, in a domain of its own, for the reader and for this process alike.
    os.environ.update(ros_child_environment(args.domain))
    seconds = 10.0 + args.messages * (args.gap + 2e-4)
    child = [sys.executable, __file__, '--role', 'sub', '--seconds', str(seconds),
             '--topic', args.topic] + [flag for flag, on in (
                 ('--busy-reader', args.busy_reader), ('--no-decode', args.no_decode)) if on]
    reader_process = subprocess.Popen(child, env=dict(os.environ))
    try:
        result = publisher(args)
    finally:
        reader_process.wait(timeout=seconds + 30)
    print(f'publish: median {result["median"]:.1f} us, p25 {result["p25"]:.1f}, '
          f'p75 {result["p75"]:.1f}, mean {result["mean"]:.1f} (topic {args.topic}, work '
          f'{args.work}, local reader {args.local_reader}, busy reader {args.busy_reader})',
          flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
