"""`python -m mixcvar_ros node list | info NAME`: `ros2 node` on rclpy, any graph."""

from __future__ import annotations

from mixcvar_ros.nodes.tools.common import Session, format_value


def add_arguments(sub) -> None:
    """Add the node verbs' parsers to an argparse subparsers object."""
    listing = sub.add_parser('list', help='the nodes discovery shows, one full name a line')
    listing.add_argument('-c', '--count-nodes', action='store_true',
                         help='print only how many nodes there are')
    listing.add_argument('-a', '--all', action='store_true',
                         help='also the hidden nodes (a part of the name starts with _)')
    info = sub.add_parser('info', help='a node\'s subscribers, publishers, services, actions '
                          'and parameters')
    info.add_argument('node', help='node name (relative ones are in --ns)')
    info.add_argument('--include-hidden', action='store_true',
                      help='also its hidden topics and services')


def run(args) -> int:
    """Run one node verb."""
    with Session(args.ns) as session:
        return {'list': node_list, 'info': node_info}[args.verb](session, args)


def node_list(session: Session, args) -> int:
    """Print the nodes' full names, sorted (only their count: -c)."""
    session.settle(args.timeout)
    names = session.node_names(args.all)
    print(len(names)) if args.count_nodes else print(*names, sep='\n') if names else None
    return 0


ACTION_PARTS = ('/_action/send_goal', '/_action/cancel_goal', '/_action/get_result')


def node_info(session: Session, args) -> int:
    """Print what `ros2 node info` prints, then the node's parameters and their values."""
    from mixcvar_ros.nodes.tools.param import ParameterClient
    target = session.find_node(args.node, args.timeout)
    session.settle(min(args.timeout, 2.0), quiet=0.3)       # its endpoints
    name, ns = target.rsplit('/', 1)[1], target.rsplit('/', 1)[0] or '/'
    node = session.node

    def shown(pairs):
        return sorted((n, t) for n, t in pairs if args.include_hidden
                      or not any(p.startswith('_') for p in n.split('/') if p))

    def section(title, pairs):
        print(f'  {title}:')
        for topic, types in pairs:
            print(f'    {topic}: {", ".join(types)}')

    services = node.get_service_names_and_types_by_node(name, ns)
    clients = node.get_client_names_and_types_by_node(name, ns)
    print(target)
    section('Subscribers', shown(node.get_subscriber_names_and_types_by_node(name, ns)))
    section('Publishers', shown(node.get_publisher_names_and_types_by_node(name, ns)))
    section('Service Servers', shown(services))
    section('Service Clients', shown(clients))
    section('Action Servers', _actions(services))
    section('Action Clients', _actions(clients))
    print('  Parameters:')
    client = ParameterClient(session, target)
    if not client.ready(args.timeout):
        print('    (no parameter services)')
        return 0
    values = client.values(client.names())
    for key in sorted(values):
        print(f'    {key}: {format_value(values[key])}')
    return 0


def _actions(services):
    """Return (action name, [type]) for the actions whose three services are listed."""
    names = {n for n, _ in services}
    found = []
    for service, types in services:
        if service.endswith(ACTION_PARTS[0]):
            action = service[:-len(ACTION_PARTS[0])]
            if all(action + part in names for part in ACTION_PARTS):
                found.append((action, [t.replace('_SendGoal', '') for t in types]))
    return sorted(found)
