"""What one rclpy publish of a step record costs, with its reader in another process.

The publisher sends a raw (serialized) Float64MultiArray of --values doubles on the step
topics' QoS (msg_schemas.qos.STEP_QOS) every --gap seconds, to a subscriber process driven by
the EventsExecutor, and times each `Publisher.publish` call. Between publishes it either
busy-waits (--work spin: warm caches) or runs memory-heavy numpy work (--work numpy: cold
caches, as in a step loop). --local-reader adds a subscription to the topic in the publishing
process (what a topic delivered in-process and shared with another process has: the local
readers' DDS copy); --busy-reader keeps the subscriber's process busy between messages.
Used for docs/performance.md (fifth round).

    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST .venv/bin/python bench/publish_cost.py \
        --work numpy --domain 141
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))       # this tree's msg_schemas, not an installed one
WORK_ELEMENTS = 1 << 19          # 4 MiB of float64: more than this machine's L2 per core


def make_node(name: str):
    """Return (node, executor): an rclpy node spun by the EventsExecutor."""
    import rclpy
    from rclpy.experimental import EventsExecutor
    rclpy.init()
    node = rclpy.create_node(name)
    executor = EventsExecutor()
    executor.add_node(node)
    return node, executor


def subscriber(args: argparse.Namespace) -> None:
    """Count the messages until --seconds have passed; print the count."""
    from std_msgs.msg import Float64MultiArray

    from msg_schemas.qos import qos_for
    node, executor = make_node('publish_cost_reader')
    received = [0]

    def on_message(msg: bytes) -> None:
        received[0] += 1

    node.create_subscription(Float64MultiArray, 'state', on_message, qos_for('state'), raw=True)
    work = np.random.default_rng(0).random(WORK_ELEMENTS)
    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        if args.busy_reader:
            executor.spin_once(timeout_sec=0)
            work.sum()
        else:
            executor.spin_once(timeout_sec=0.1)
    print(f'reader: {received[0]} messages', flush=True)
    node.destroy_node()
    node.context.shutdown()


def publisher(args: argparse.Namespace) -> dict[str, float]:
    """Publish --messages records and return the publish times' percentiles in us."""
    from rclpy.serialization import serialize_message
    from std_msgs.msg import Float64MultiArray

    from msg_schemas.qos import qos_for
    node, executor = make_node('publish_cost_writer')
    pub = node.create_publisher(Float64MultiArray, 'state', qos_for('state'))
    echoes = [0]
    if args.local_reader:
        def on_echo(msg: bytes) -> None:
            echoes[0] += 1

        node.create_subscription(Float64MultiArray, 'state', on_echo, qos_for('state'),
                                 raw=True)
    message = Float64MultiArray()
    message.data = np.random.default_rng(1).random(args.values).tolist()
    data = serialize_message(message)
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
        pub.publish(data)
        costs.append(time.perf_counter() - start)
        if args.local_reader:
            executor.spin_once(timeout_sec=0)
    node.destroy_node()
    node.context.shutdown()
    us = np.array(costs[100:]) * 1e6        # the first ones include DDS's warm-up
    return {'median': float(np.median(us)), 'p25': float(np.percentile(us, 25)),
            'p75': float(np.percentile(us, 75)), 'mean': float(us.mean()),
            'local_deliveries': float(echoes[0])}


def main(argv: list[str] | None = None) -> int:
    """Run the reader as a child process, then publish and print the costs."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--messages', type=int, default=3000, help='publishes timed')
    p.add_argument('--gap', type=float, default=1e-3, help='seconds between publishes')
    p.add_argument('--values', type=int, default=240, help='doubles per message')
    p.add_argument('--work', choices=('spin', 'numpy'), default='numpy',
                   help='what the publisher does between publishes')
    p.add_argument('--local-reader', action='store_true',
                   help='also subscribe in the publishing process')
    p.add_argument('--busy-reader', action='store_true',
                   help="keep the reader's process busy")
    p.add_argument('--domain', type=int, default=141, help='ROS_DOMAIN_ID for both processes')
    p.add_argument('--role', choices=('pub', 'sub'), default='pub', help=argparse.SUPPRESS)
    p.add_argument('--seconds', type=float, default=0.0, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.role == 'sub':
        subscriber(args)
        return 0
    # DDS on loopback, in a domain of its own, for the reader and for this process alike.
    os.environ.update(ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', ROS_DOMAIN_ID=str(args.domain))
    env = dict(os.environ)
    seconds = 10.0 + args.messages * (args.gap + 2e-4)
    reader = subprocess.Popen([sys.executable, __file__, '--role', 'sub', '--seconds',
                               str(seconds)] + (['--busy-reader'] if args.busy_reader else []),
                              env=env)
    try:
        result = publisher(args)
    finally:
        reader.wait(timeout=seconds + 30)
    print(f'publish: median {result["median"]:.1f} us, p25 {result["p25"]:.1f}, '
          f'p75 {result["p75"]:.1f}, mean {result["mean"]:.1f} (work {args.work}, '
          f'local reader {args.local_reader}, busy reader {args.busy_reader}, '
          f'{args.values} doubles)', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
