"""`python -m mixcvar_ros topic list | info | hz | echo`: `ros2 topic` on rclpy, any graph."""

from __future__ import annotations

import math
import time
from typing import Any

from mixcvar_ros.nodes.tools.common import Session, ToolError
from mixcvar_ros.nodes.tools.messages import message_class, to_data, to_json, to_yaml


def add_arguments(sub) -> None:
    """Add the topic verbs' parsers to an argparse subparsers object."""
    listing = sub.add_parser('list', help='the topics discovery shows, one a line')
    listing.add_argument('-t', '--show-types', action='store_true',
                         help='also each topic\'s type, as `/topic [pkg/msg/Type]`')
    listing.add_argument('-c', '--count-topics', action='store_true',
                         help='print only how many topics there are')
    listing.add_argument('-a', '--include-hidden-topics', action='store_true',
                         help='also the hidden topics (a part of the name starts with _)')
    info = sub.add_parser('info', help='a topic\'s type and its publisher and subscription '
                          'counts')
    info.add_argument('topic', help='topic name (relative ones are in --ns)')
    info.add_argument('-v', '--verbose', action='store_true',
                      help='also each endpoint: node, GID and QoS profile')
    hz = sub.add_parser('hz', help='the rate a topic is published at, once a second')
    hz.add_argument('topic', help='topic name (relative ones are in --ns)')
    hz.add_argument('-w', '--window', type=int, default=10000,
                    help='messages the statistics are over (default 10000)')
    hz.add_argument('--duration', type=float, default=None, metavar='S',
                    help='stop after S seconds (default: at Ctrl-C)')
    echo = sub.add_parser('echo', help='print a topic\'s messages: one JSON object a line '
                          '(NaN and infinities as null), or --yaml as ros2 does')
    echo.add_argument('topic', help='topic name (relative ones are in --ns)')
    echo.add_argument('--yaml', action='store_true',
                      help='YAML as `ros2 topic echo` prints it, each message ended by ---')
    echo.add_argument('--once', action='store_true', help='print one message and exit')
    echo.add_argument('--count', type=int, default=0, metavar='N',
                      help='print N messages and exit (default: until Ctrl-C)')
    echo.add_argument('-f', '--full-length', action='store_true',
                      help='print whole arrays and strings (default: the first 128 items)')
    echo.add_argument('--no-arr', action='store_true', help='leave the array fields out')
    echo.add_argument('--no-str', action='store_true', help='leave the string fields out')


def run(args) -> int:
    """Run one topic verb."""
    with Session(args.ns) as session:
        return {'list': topic_list, 'info': topic_info, 'hz': topic_hz,
                'echo': topic_echo}[args.verb](session, args)


def topic_list(session: Session, args) -> int:
    """Print the topics, sorted (with their types: -t; only their count: -c)."""
    session.settle(args.timeout)
    topics = session.topic_types(args.include_hidden_topics)
    if args.count_topics:
        print(len(topics))
        return 0
    for name in sorted(topics):
        types = topics[name]
        shown = types[0] if len(types) == 1 else ', '.join(types)
        print(f'{name} [{shown}]' if args.show_types else name)
    return 0


def topic_info(session: Session, args) -> int:
    """Print `Type:`, `Publisher count:`, `Subscription count:` (-v: every endpoint)."""
    name, types = session.find_topic(args.topic, args.timeout)
    node = session.node
    end = '\n\n' if args.verbose else '\n'
    print(f'Type: {types[0] if len(types) == 1 else types}', end=end)
    print(f'Publisher count: {node.count_publishers(name)}', end=end)
    if args.verbose:
        for info in node.get_publishers_info_by_topic(name):
            print(info, end=end)
    print(f'Subscription count: {node.count_subscribers(name)}', end=end)
    if args.verbose:
        for info in node.get_subscriptions_info_by_topic(name):
            print(info, end=end)
    return 0


def matching_qos(session: Session, name: str):
    """Return a reader QoS that every publisher of the topic can serve (as ros2 chooses it).

    Reliable when all publishers are, transient-local when all are (a latched topic's last
    message then arrives too); otherwise best effort / volatile, which every writer serves.
    """
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    infos = session.node.get_publishers_info_by_topic(name)
    reliable = bool(infos) and all(i.qos_profile.reliability == ReliabilityPolicy.RELIABLE
                                   for i in infos)
    latched = bool(infos) and all(
        i.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL for i in infos)
    return QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE if reliable
                      else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched
                      else DurabilityPolicy.VOLATILE)


def _subscribe(session: Session, args, callback, raw: bool = False) -> str:
    name, types = session.find_topic(args.topic, args.timeout)
    try:
        cls = message_class(types[0])
    except ValueError as exc:
        raise ToolError(f'{name}: {exc}') from None
    session.settle(min(args.timeout, 2.0), quiet=0.2)      # its publishers' QoS
    session.node.create_subscription(cls, name, callback, matching_qos(session, name),
                                     raw=raw)
    return name


def hz_statistics(times: list[float]) -> tuple[float, float, float, float, int]:
    """Return (rate, min, max, std dev of the intervals, window) of arrival times."""
    intervals = [b - a for a, b in zip(times, times[1:])]
    mean = sum(intervals) / len(intervals)
    std = math.sqrt(sum((d - mean) ** 2 for d in intervals) / len(intervals))
    return 1.0 / mean if mean > 0 else math.inf, min(intervals), max(intervals), std, len(
        intervals)


def topic_hz(session: Session, args) -> int:
    """Print `average rate: R` and the interval statistics once a second."""
    if args.window < 2:
        raise ToolError('--window must be >= 2', 2)
    times: list[float] = []

    def arrived(_msg: Any) -> None:
        times.append(time.monotonic())
        del times[:-args.window - 1]
    name = _subscribe(session, args, arrived, raw=True)
    print(f'Subscribed to [{name}]', flush=True)
    stop = time.monotonic() + (args.duration if args.duration is not None else math.inf)
    shown = 0.0
    while time.monotonic() < stop:
        session.spin_for(min(1.0, max(stop - time.monotonic(), 0.0)))
        if len(times) < 2 or times[-1] == shown:
            print('no new messages', flush=True)
            continue
        shown = times[-1]
        rate, low, high, std, window = hz_statistics(times)
        print(f'average rate: {rate:.3f}\n\tmin: {low:.3f}s max: {high:.3f}s std dev: '
              f'{std:.5f}s window: {window}', flush=True)
    return 0


def topic_echo(session: Session, args) -> int:
    """Print each message as a JSON line (or ros2's YAML) until --count / --once / Ctrl-C."""
    count = 1 if args.once else args.count
    printed = [0]

    def show(msg: Any) -> None:
        if count and printed[0] >= count:
            return
        data = to_data(msg, None if args.full_length else 128, not args.no_arr,
                       not args.no_str)
        print(to_yaml(data) if args.yaml else to_json(data), flush=True)
        printed[0] += 1
    _subscribe(session, args, show)
    while not count or printed[0] < count:
        session.spin_for(0.2)
    return 0
