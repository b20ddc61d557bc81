"""`python -m mixcvar_ros <executable> [args]`: what `ros2 run mixcvar_ros <executable>` runs.

The same entry points (mixcvar_ros.executables) with the same argv, so `--ros-args` handling
is identical; for machines that have the ROS wheels but no ros2 CLI.
"""

from __future__ import annotations

import importlib
import sys

from mixcvar_ros.core.process import exit_now
from mixcvar_ros.executables import EXECUTABLES, TOOLS


HELP = '''usage: python -m mixcvar_ros <executable> [args]   (<executable> --help: its own)

executables (what `ros2 run mixcvar_ros <executable>` runs): {executables}
tools (without a ROS install: the ros2 topic/node/param verbs on any graph, status, ONNX
export, a Foxglove live view): {tools}

The paper's experiments, many seeded runs in parallel with aggregate tables and figures:
  python -m mixcvar_ros.experiments <domain> --methods mix cvar_pg --seeds 3   (--help)
'''


def main() -> int:
    """Dispatch to the executable (or tool) named by the first argument."""
    known = {**EXECUTABLES, **TOOLS}
    if len(sys.argv) < 2 or sys.argv[1] in ('-h', '--help'):
        sys.stdout.write(HELP.format(executables=', '.join(EXECUTABLES),
                                     tools=', '.join(TOOLS)))
        return 0 if len(sys.argv) >= 2 else 2
    name = sys.argv[1]
    if name not in known:
        sys.stderr.write(f'python -m mixcvar_ros: no executable {name!r}; '
                         f'executables: {", ".join(known)}\n')
        return 2
    module_name, function = known[name].split(':')
    # ros2 run starts the console script with argv[0] = the executable's path.
    sys.argv = [name, *sys.argv[2:]]
    try:
        return getattr(importlib.import_module(module_name), function)() or 0
    except KeyboardInterrupt:       # Ctrl-C in a command without handlers: no traceback
        sys.stderr.write(f'{name}: interrupted\n')
        return 130


if __name__ == '__main__':
    exit_now(main())      # the teardown with torch loaded costs ~1 s
