"""`python -m mixcvar_ros param list|get|describe|set|dump|load`: `ros2 param` on rclpy.

Through a node's parameter services, as `ros2 param` works, on any rclpy or rclcpp node. A
name the node does not declare is refused with the close ones; a value is converted to the
parameter's declared type first (`set learner lr 1` sets 1.0, `max_updates 1e3` sets 1000),
so a refusal says what is wrong with the value (its range), not with its spelling. `dump`
writes the YAML that `--params-file` takes; `load` sets what a params file changes.
"""

from __future__ import annotations

import array
from pathlib import Path
from typing import Any

import yaml

from mixcvar_ros.nodes.tools.common import Session, ToolError, did_you_mean

# rcl_interfaces/msg/ParameterType: the names `describe` prints.
TYPE_NAMES = {0: 'not set', 1: 'bool', 2: 'integer', 3: 'double', 4: 'string',
              5: 'byte array', 6: 'bool array', 7: 'integer array', 8: 'double array',
              9: 'string array'}


def add_arguments(sub) -> None:
    """Add the param verbs' parsers to an argparse subparsers object."""
    for verb, text in (('list', 'the names of a node\'s parameters'),
                       ('get', 'a parameter\'s value, as `NAME = VALUE`'),
                       ('describe', 'a parameter\'s type, description, range and whether it '
                        'is read-only'),
                       ('set', 'set a parameter (the node may refuse, saying why)'),
                       ('dump', 'every parameter of a node as a params file (YAML)'),
                       ('load', 'set the parameters a params file gives the node')):
        parser = sub.add_parser(verb, help=text)
        parser.add_argument('node', help='node name (learner, sim_bridge, ...; relative ones '
                            'are in --ns)')
        if verb in ('get', 'describe', 'set'):
            parser.add_argument('name', help='parameter name')
        if verb == 'set':
            parser.add_argument('value', help='the value, as YAML (as with -p NAME:=VALUE)')
        if verb == 'dump':
            parser.add_argument('--output', type=Path, metavar='FILE',
                                help='write the YAML to FILE instead of printing it')
        if verb == 'load':
            parser.add_argument('file', type=Path, help='a params file (config/*.yaml, a '
                                'dump): its /** section and this node\'s')


class ParameterClient:
    """A node's parameter services, called synchronously from a Session."""

    def __init__(self, session: Session, node: str):
        from rclpy.parameter_client import AsyncParameterClient
        self.session, self.node = session, node
        self.client = AsyncParameterClient(session.node, node)

    def ready(self, timeout: float) -> bool:
        """Wait for the node's parameter services; return True if they are there."""
        return self.client.wait_for_services(timeout_sec=timeout)

    def _call(self, future) -> Any:
        self.session.spin_until(future.done, 10.0)
        if not future.done() or future.result() is None:
            raise ToolError(f'{self.node} does not answer its parameter services')
        return future.result()

    def names(self) -> list[str]:
        """Return the node's parameter names, sorted."""
        return sorted(self._call(self.client.list_parameters()).result.names)

    def values(self, names: list[str]) -> dict[str, Any]:
        """Return {name: value} of declared parameters."""
        from rcl_interfaces.msg import Parameter as ParameterMsg
        from rclpy.parameter import Parameter
        if not names:
            return {}
        answer = self._call(self.client.get_parameters(names)).values
        values = {name: Parameter.from_parameter_msg(ParameterMsg(name=name, value=value)).value
                  for name, value in zip(names, answer)}
        # Arrays come as array.array (bytes as a list of bytes): plain lists, YAML's too.
        return {name: list(value) if isinstance(value, (array.array, tuple)) else value
                for name, value in values.items()}

    def descriptors(self, names: list[str]) -> list:
        """Return the ParameterDescriptors of declared parameters."""
        return list(self._call(self.client.describe_parameters(names)).descriptors)

    def set(self, values: dict[str, Any]) -> list:
        """Set parameters (one request each, as ros2 param set); return the results."""
        from rclpy.parameter import Parameter
        return [self._call(self.client.set_parameters([Parameter(name, value=value)])).results[0]
                for name, value in values.items()]


def run(args) -> int:
    """Run one param verb on a node."""
    with Session(args.ns) as session:
        target = session.find_node(args.node, args.timeout)
        client = ParameterClient(session, target)
        if not client.ready(args.timeout):
            raise ToolError(f'{target} offers no parameter services (started with '
                            f'start_parameter_services=False?)')
        return {'list': param_list, 'get': param_get, 'describe': param_describe,
                'set': param_set, 'dump': param_dump, 'load': param_load}[args.verb](
                    client, args)


def _declared(client: ParameterClient, name: str) -> None:
    names = client.names()
    if name not in names:
        raise ToolError(f'{client.node} has no parameter {name!r}'
                        + did_you_mean(name, names))


def param_list(client: ParameterClient, args) -> int:
    """Print the parameter names, one a line."""
    print(*client.names(), sep='\n')
    return 0


def param_get(client: ParameterClient, args) -> int:
    """Print `NAME = VALUE` (Python's repr of the value)."""
    _declared(client, args.name)
    print(f'{args.name} = {client.values([args.name])[args.name]!r}')
    return 0


def param_describe(client: ParameterClient, args) -> int:
    """Print the description, type, read-only flag and range."""
    _declared(client, args.name)
    (d,) = client.descriptors([args.name])
    ranges = [f'[{r.from_value}, {r.to_value}]' for r in
              (*d.integer_range, *d.floating_point_range)]
    print(f'{args.name}: {d.description}\n  type: {TYPE_NAMES.get(d.type, d.type)}\n'
          f'  read-only: {d.read_only}' + (f'\n  range: {ranges[0]}' if ranges else ''))
    return 0


def as_declared(value: Any, kind: int, text: str | None = None) -> Any:
    """Return a value converted to a declared parameter type where that loses nothing.

    An integer for a double (1 -> 1.0), a whole float or '1e3' for an integer (1000), numbers
    of a double array as floats, the text itself for a string. Anything else is left as it
    is, for the node to refuse with its reason.
    """
    if kind == 3 and isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    if kind == 3 and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if kind == 2 and isinstance(value, str):
        try:
            value = float(value)
        except ValueError:
            return value
    if kind == 2 and isinstance(value, float) and value.is_integer():
        return int(value)
    if kind == 8 and isinstance(value, list) and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        return [float(v) for v in value]
    if kind == 4 and not isinstance(value, str) and text is not None:
        return text
    return value


def param_set(client: ParameterClient, args) -> int:
    """Set one parameter; print `set`, or `refused: <the node's reason>`."""
    _declared(client, args.name)
    (d,) = client.descriptors([args.name])
    try:
        value = yaml.safe_load(args.value)
    except yaml.YAMLError:
        value = args.value
    (result,) = client.set({args.name: as_declared(value, d.type, args.value)})
    print('set' if result.successful else f'refused: {result.reason}')
    return 0 if result.successful else 1


def nested(flat: dict[str, Any]) -> dict[str, Any]:
    """Return {a.b.c: v} as {a: {b: {c: v}}}: how ros2 param dump writes dotted names."""
    out: dict[str, Any] = {}
    for name, value in flat.items():
        where = out
        *parents, last = name.split('.')
        for part in parents:
            where = where.setdefault(part, {})
        where[last] = value
    return out


def param_dump(client: ParameterClient, args) -> int:
    """Print (or write) `{node: {ros__parameters: ...}}`, which --params-file takes back."""
    values = client.values(client.names())
    text = yaml.safe_dump({client.node: {'ros__parameters': nested(values)}},
                          default_flow_style=False, width=10**6)
    if args.output is not None:
        args.output.write_text(text)
        print(f'wrote {args.output}')
    else:
        print(text, end='')
    return 0


def flat(tree: dict[str, Any], prefix: str = '') -> dict[str, Any]:
    """Return nested sections as dotted names (the inverse of nested())."""
    out = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            out.update(flat(value, f'{prefix}{key}.'))
        else:
            out[f'{prefix}{key}'] = value
    return out


def file_values(path: Path, node: str) -> dict[str, Any]:
    """Return what a params file gives a node: its /** (or /*) section, then the node's own."""
    try:
        document = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise ToolError(f'cannot read the params file {path}: {exc}', 2) from None
    if not isinstance(document, dict):
        raise ToolError(f'{path} is not a params file (node sections of ros__parameters)', 2)
    base = node.rsplit('/', 1)[-1]
    values: dict[str, Any] = {}
    for section in ('/**', '**', '/*', '*', base, node.lstrip('/'), node):
        body = document.get(section)
        if isinstance(body, dict) and isinstance(body.get('ros__parameters'), dict):
            values.update(flat(body['ros__parameters']))
    if not values:
        raise ToolError(f'{path} has no section for {node} (nor /**); its sections: '
                        f'{", ".join(map(str, document))}', 2)
    return values


def param_load(client: ParameterClient, args) -> int:
    """Set what the file changes; print `Set parameter NAME successful|failed: why` each.

    Parameters the file gives their current value are left alone (a read-only one would
    refuse even that); names the node does not declare are refused with the close ones.
    """
    wanted = file_values(args.file, client.node)
    names = client.names()
    unknown = [n for n in wanted if n not in names]
    for name in unknown:
        print(f'Set parameter {name} failed: {client.node} has no parameter {name!r}'
              + did_you_mean(name, names))
    known = [n for n in wanted if n in names]
    current = client.values(known)
    kinds = {n: d.type for n, d in zip(known, client.descriptors(known))}
    changed = {n: as_declared(wanted[n], kinds[n]) for n in known
               if as_declared(wanted[n], kinds[n]) != current[n]}
    failed = len(unknown)
    for name, result in zip(changed, client.set(changed)):
        print(f'Set parameter {name} ' + ('successful' if result.successful
                                          else f'failed: {result.reason}'))
        failed += not result.successful
    same = len(known) - len(changed)
    if same:
        print(f'{same} parameter{"s" if same != 1 else ""} unchanged '
              f'(already {"that value" if same == 1 else "those values"})')
    return 1 if failed else 0
