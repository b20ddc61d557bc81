"""`status` (an experiment's nodes and their `~/status`) and `echo` (our records, decoded)."""

from __future__ import annotations

import json
import sys
from typing import Any

import numpy as np

from mixcvar_ros.nodes.tools.common import Session, ToolError, full_name
from mixcvar_ros.nodes.tools.messages import to_json

# The nodes every experiment has, in the order `status` lists them (others follow by name).
GRAPH_NODES = ('learner', 'sim_bridge', 'policy', 'rollout', 'iql')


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


def _call_status(session: Session, name: str, timeout: float) -> str:
    """Return one node's ~/status answer as a line of JSON (or why there is none)."""
    from std_srvs.srv import Trigger
    client = session.node.create_client(Trigger, f'{name}/status')
    try:
        if not client.wait_for_service(timeout_sec=timeout):
            return 'offers no ~/status service'
        future = client.call_async(Trigger.Request())
        session.spin_until(future.done, timeout)
        if not future.done() or future.result() is None:
            return f'no answer in {timeout:g} s'
        return json.dumps(json.loads(future.result().message))
    finally:
        session.node.destroy_client(client)


def status(args) -> int:
    """Print which nodes of the experiment are up (hosted ones too) and what each reports."""
    from msg_schemas.codec import DECODERS
    from msg_schemas.qos import TOPIC_TYPES
    from mixcvar_ros.nodes.records import subscriber_qos

    with Session(args.ns) as session:
        latest: dict[str, Any] = {}
        for topic in ('collect', 'weights/pi_neutral'):
            session.node.create_subscription(
                TOPIC_TYPES[topic], full_name(args.ns, topic),
                lambda msg, topic=topic: latest.__setitem__(topic, DECODERS[topic](msg)),
                subscriber_qos(topic))
        prefix = args.ns.rstrip('/') + '/'

        def present() -> list[str]:
            return [n[len(prefix):] for n in session.node_names()
                    if n.startswith(prefix) and '/' not in n[len(prefix):]]
        # Discovery: until every node of the graph is seen (a busy host can take seconds).
        session.settle(args.timeout, until=lambda: set(GRAPH_NODES) <= set(present()))
        found = present()
        others = sorted(set(found) - set(GRAPH_NODES))
        print(f'experiment {args.ns}: ' + ', '.join(
            [f'{name} {"up" if name in found else "MISSING"}' for name in GRAPH_NODES]
            + [f'{name} up' for name in others]))
        for name in [n for n in GRAPH_NODES if n in found] + others:
            print(f'  {name}: {_call_status(session, prefix + name, args.timeout)}')
        session.spin_for(0.2)               # the latched collect and pi_neutral
        if 'collect' in latest:
            c = latest['collect']
            print(f'  latest collect: version {c.version}, {c.episodes} episodes, epoch '
                  f'{c.epoch}, request {c.request_id}')
        if 'weights/pi_neutral' in latest:
            print(f'  pi_neutral: {to_json(describe(latest["weights/pi_neutral"]))}')
        return 0 if found else 1


def echo(args) -> int:
    """Print records of one of our graph's topics, decoded through msg_schemas, as JSON."""
    from msg_schemas.codec import DECODERS
    from msg_schemas.qos import TOPIC_TYPES, topic_key
    from mixcvar_ros.nodes.records import subscriber_qos

    try:
        key = topic_key(args.topic)
    except KeyError as exc:
        raise ToolError(f'echo: {exc.args[0]} (any topic: `topic echo`)', 2) from None
    seen = []

    def on_message(msg: Any) -> None:
        try:
            record = DECODERS[key](msg)
        except ValueError as exc:
            print(f'(malformed message: {exc})')
            return
        seen.append(record)
        print(to_json(describe(record)), flush=True)

    with Session(args.ns) as session:
        name = full_name(args.ns, args.topic)
        session.node.create_subscription(TOPIC_TYPES[key], name, on_message,
                                         subscriber_qos(key))
        session.spin_until(lambda: len(seen) >= args.count, args.timeout)
        if not seen:
            sys.stderr.write(f'echo: nothing on {name} in {args.timeout:g} s\n')
            return 1
        return 0
