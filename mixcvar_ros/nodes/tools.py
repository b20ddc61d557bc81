"""`python -m mixcvar_ros status | param | echo`: what `ros2 node/param/topic` give, on rclpy.

The pip route has no ros2 CLI. `status` shows which of the graph's nodes are up and each one's
`~/status`; `param list|get|describe|set NODE [NAME [VALUE]]` uses the parameter services as
`ros2 param` does; `echo TOPIC` prints the graph's topics decoded through msg_schemas. Each
takes `--ns /exp1` and `--timeout S`; DDS stays on the environment's loopback range and domain.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import numpy as np

GRAPH_NODES = ('learner', 'sim_bridge', 'policy', 'rollout', 'iql')


def _start(ns: str):
    """Start rclpy and a helper node in the namespace; return (node, executor)."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init(args=['mixcvar_tool', '--ros-args', '-r', f'__ns:={ns}'])
    node = rclpy.create_node(f'mixcvar_tool_{os.getpid()}')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    return node, executor


def _stop(node) -> None:
    import rclpy
    node.destroy_node()
    if rclpy.ok():
        rclpy.shutdown()


def _spin_until(executor, done, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not done() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.05)
    return done()


def _full(ns: str, name: str) -> str:
    return name if name.startswith('/') else f'{ns.rstrip("/")}/{name}'


def describe(value: Any) -> Any:
    """Return a printable summary of a decoded record: arrays by shape and first values."""
    if isinstance(value, np.ndarray):
        head = value.reshape(-1)[:6].tolist()
        return f'array{list(value.shape)} {head}{" ..." if value.size > 6 else ""}'
    if isinstance(value, bytes):
        from mixcvar_ros.core.runs.checkpoint import read_info
        try:
            info, tensors = read_info(value)
            return {'component': info.component, 'version': info.version,
                    'tensors': len(tensors), 'bytes': len(value)}
        except Exception:
            return f'{len(value)} bytes'
    if hasattr(value, '_asdict'):
        return {k: describe(v) for k, v in value._asdict().items()}
    if isinstance(value, dict):
        return {k: describe(v) for k, v in value.items()}
    return value


def status(args) -> int:
    """Print which nodes of the experiment are up and what each reports."""
    from std_srvs.srv import Trigger

    from msg_schemas.codec import DECODERS
    from msg_schemas.qos import TOPIC_TYPES
    from mixcvar_ros.nodes.records import subscriber_qos

    node, executor = _start(args.ns)
    latest: dict[str, Any] = {}
    try:
        for topic in ('collect', 'weights/pi_neutral'):
            node.create_subscription(
                TOPIC_TYPES[topic], topic,
                lambda msg, topic=topic: latest.__setitem__(topic, DECODERS[topic](msg)),
                subscriber_qos(topic))

        def found() -> set[str]:
            return {name for name, ns in node.get_node_names_and_namespaces()
                    if ns == args.ns.rstrip('/') or (ns == '/' and args.ns in ('', '/'))}
        # Discovery: until every node of the graph is seen (a busy host can take seconds).
        _spin_until(executor, lambda: set(GRAPH_NODES) <= found(), args.timeout)
        present = found()
        print(f'experiment {args.ns}: ' + ', '.join(
            f'{name} {"up" if name in present else "MISSING"}' for name in GRAPH_NODES))
        for name in GRAPH_NODES:
            if name not in present:
                continue
            client = node.create_client(Trigger, _full(args.ns, f'{name}/status'))
            if not client.wait_for_service(timeout_sec=args.timeout):
                print(f'  {name}: no ~/status service')
                continue
            future = client.call_async(Trigger.Request())
            _spin_until(executor, future.done, args.timeout)
            if future.done() and future.result() is not None:
                print(f'  {name}: {json.dumps(json.loads(future.result().message))}')
            else:
                print(f'  {name}: no answer in {args.timeout:g} s')
        if 'collect' in latest:
            c = latest['collect']
            print(f'  latest collect: version {c.version}, {c.episodes} episodes, epoch '
                  f'{c.epoch}, request {c.request_id}')
        if 'weights/pi_neutral' in latest:
            print(f'  pi_neutral: {describe(latest["weights/pi_neutral"])}')
        return 0 if present else 1
    finally:
        _stop(node)


def param(args) -> int:
    """List, get, describe or set a node's parameters through its parameter services."""
    import yaml
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient

    node, executor = _start(args.ns)
    try:
        target = _full(args.ns, args.node)
        client = AsyncParameterClient(node, target)
        if not client.wait_for_services(timeout_sec=args.timeout):
            print(f'param: no node {target} answers (is it running, in this namespace and '
                  f'ROS_DOMAIN_ID?)', file=sys.stderr)
            return 1

        def call(future):
            _spin_until(executor, future.done, args.timeout)
            return future.result()

        if args.action == 'list':
            for name in sorted(call(client.list_parameters()).result.names):
                print(name)
            return 0
        if not args.name:
            print(f'param {args.action}: give a parameter name', file=sys.stderr)
            return 2
        if args.action == 'get':
            (value,) = call(client.get_parameters([args.name])).values
            print(f'{args.name} = {Parameter.from_parameter_msg(_msg(args.name, value)).value!r}')
            return 0
        if args.action == 'describe':
            (d,) = call(client.describe_parameters([args.name])).descriptors
            ranges = [f'[{r.from_value}, {r.to_value}]' for r in
                      (*d.integer_range, *d.floating_point_range)]
            print(f'{args.name}: {d.description}\n  read-only: {d.read_only}'
                  + (f'\n  range: {ranges[0]}' if ranges else ''))
            return 0
        if args.value is None:
            print('param set: give a value', file=sys.stderr)
            return 2
        (result,) = call(client.set_parameters(
            [Parameter(args.name, value=yaml.safe_load(args.value))])).results
        print('set' if result.successful else f'refused: {result.reason}')
        return 0 if result.successful else 1
    finally:
        _stop(node)


def _msg(name: str, value: Any):
    from rcl_interfaces.msg import Parameter as ParameterMsg
    return ParameterMsg(name=name, value=value)


def echo(args) -> int:
    """Print messages of a graph topic, decoded through msg_schemas."""
    from msg_schemas.codec import DECODERS
    from msg_schemas.qos import TOPIC_TYPES, topic_key
    from mixcvar_ros.nodes.records import subscriber_qos

    try:
        key = topic_key(args.topic)
    except KeyError as exc:
        print(f'echo: {exc.args[0]}', file=sys.stderr)
        return 2
    node, executor = _start(args.ns)
    seen = []

    def on_message(msg: Any) -> None:
        try:
            record = DECODERS[key](msg)
        except ValueError as exc:
            print(f'(malformed message: {exc})')
            return
        seen.append(record)
        print(json.dumps(describe(record), default=str))

    try:
        node.create_subscription(TOPIC_TYPES[key], args.topic, on_message,
                                 subscriber_qos(key))
        _spin_until(executor, lambda: len(seen) >= args.count, args.timeout)
        if not seen:
            print(f'echo: nothing on {_full(args.ns, args.topic)} in {args.timeout:g} s',
                  file=sys.stderr)
            return 1
        return 0
    finally:
        _stop(node)


def main(argv: list[str] | None = None) -> int:
    """Dispatch `status`, `param` or `echo` (sys.argv[0] names which)."""
    argv = list(sys.argv if argv is None else argv)
    tool = os.path.basename(argv[0])
    parser = argparse.ArgumentParser(prog=f'python -m mixcvar_ros {tool}',
                                     description=__doc__.split('\n\n')[0])
    parser.add_argument('--ns', default='/', help='the experiment\'s namespace (default /)')
    parser.add_argument('--timeout', type=float, default=5.0)
    if tool == 'param':
        parser.add_argument('action', choices=('list', 'get', 'describe', 'set'))
        parser.add_argument('node', help='node name (learner, sim_bridge, ...)')
        parser.add_argument('name', nargs='?')
        parser.add_argument('value', nargs='?', help='YAML, as with -p NAME:=VALUE')
    elif tool == 'echo':
        parser.add_argument('topic', help='state, action, reward, collect, episodes, ...')
        parser.add_argument('--count', type=int, default=1)
    args = parser.parse_args(argv[1:])
    if not args.ns.startswith('/'):
        args.ns = '/' + args.ns
    return {'status': status, 'param': param, 'echo': echo}[tool](args)


if __name__ == '__main__':
    sys.exit(main())
