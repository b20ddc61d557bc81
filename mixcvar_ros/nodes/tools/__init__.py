"""`python -m mixcvar_ros topic | node | param | status | echo`: the ros2 CLI's verbs on rclpy.

The pip route has no ros2 CLI. These work on any ROS 2 graph in the environment's
ROS_DOMAIN_ID and discovery range, ours or not, with the output shapes of `ros2 topic`,
`ros2 node` and `ros2 param`:

  topic list [-t] | info NAME [-v] | hz NAME | echo NAME [--yaml] [--once] [--count N]
  node list | info NAME              (info: also the node's parameters and their values)
  param list|get|describe|set|dump|load NODE ...   (dump: YAML that --params-file takes)
  status        which nodes of an experiment are up, and each one's ~/status
  echo TOPIC    one of our graph's topics, decoded through msg_schemas

Names are relative to `--ns` (default /); an unknown topic, node or parameter is refused with
the close matches. `topic echo` prints one JSON object a line (NaN and infinities as null), or
with --yaml what `ros2 topic echo` prints.
"""

from __future__ import annotations

import argparse
import os
import sys

from mixcvar_ros.nodes.tools.common import ToolError

VERBS = ('topic', 'node', 'param')


def parser(tool: str) -> argparse.ArgumentParser:
    """Return the argument parser of one tool."""
    p = argparse.ArgumentParser(prog=f'python -m mixcvar_ros {tool}',
                                description=__doc__.split('\n\n')[0])
    p.add_argument('--ns', default='/', help='the namespace relative names are in, the '
                   'experiment\'s (default /)')
    p.add_argument('--timeout', type=float, default=10.0, help='seconds to wait for a node or '
                   'topic to be discovered, and for answers (default 10)')
    if tool in VERBS:
        from mixcvar_ros.nodes.tools import node, param, topic
        sub = p.add_subparsers(dest='verb', required=True, metavar='VERB')
        {'topic': topic, 'node': node, 'param': param}[tool].add_arguments(sub)
        for verb_parser in sub.choices.values():      # --ns and --timeout after the verb too
            verb_parser.add_argument('--ns', default=argparse.SUPPRESS,
                                     help=argparse.SUPPRESS)
            verb_parser.add_argument('--timeout', type=float, default=argparse.SUPPRESS,
                                     help=argparse.SUPPRESS)
    elif tool == 'echo':
        p.add_argument('topic', help='state, action, reward, collect, episodes, weights/policy, '
                       '...')
        p.add_argument('--count', type=int, default=1, help='records to print (default 1)')
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the tool that argv[0] names (status, echo, topic, node or param)."""
    argv = list(sys.argv if argv is None else argv)
    tool = os.path.basename(argv[0])
    args = parser(tool).parse_args(argv[1:])
    if not args.ns.startswith('/'):
        args.ns = '/' + args.ns
    from mixcvar_ros.nodes.tools import node, param, status, topic
    run = {'topic': topic.run, 'node': node.run, 'param': param.run,
           'status': status.status, 'echo': status.echo}[tool]
    try:
        return run(args)
    except ToolError as exc:
        sys.stderr.write(f'{tool}: {exc}\n')
        return exc.code
    except KeyboardInterrupt:
        return 0


if __name__ == '__main__':
    sys.exit(main())
