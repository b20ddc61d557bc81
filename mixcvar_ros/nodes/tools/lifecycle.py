"""`lifecycle NODE [TRANSITION]`: what `ros2 lifecycle get/set` does, for the pip route."""

from __future__ import annotations

import sys
import time

import rclpy
from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.executors import SingleThreadedExecutor


LIFECYCLE_USAGE = '''usage: python -m mixcvar_ros lifecycle NODE [get | configure | activate |
                                                   deactivate | cleanup | shutdown]

Get or change a lifecycle node's state (what `ros2 lifecycle get/set` does), for the pip route
that has no ros2 CLI. NODE is its name or full name (/controller).
'''


def lifecycle_main(args: list[str] | None = None) -> int:
    """`python -m mixcvar_ros lifecycle NODE [TRANSITION]`: 0 done, 1 refused, 2 no node."""
    argv = list(sys.argv if args is None else args)
    plain = [a for a in argv[1:] if not a.startswith('-')]
    if any(a in ('-h', '--help') for a in argv[1:]) or not 1 <= len(plain) <= 2:
        sys.stdout.write(LIFECYCLE_USAGE)
        return 0 if len(plain) else 2
    target = '/' + plain[0].lstrip('/')
    transition = plain[1] if len(plain) == 2 else 'get'
    rclpy.init(args=['lifecycle'])
    node = rclpy.create_node('mixcvar_lifecycle_tool')
    try:
        if transition == 'get':
            client = node.create_client(GetState, f'{target}/get_state')
            request = GetState.Request()
        else:

            client = node.create_client(ChangeState, f'{target}/change_state')
            request = ChangeState.Request(transition=Transition(label=transition))
        if not client.wait_for_service(timeout_sec=5.0):
            sys.stderr.write(f'lifecycle: no lifecycle node {target} answered in 5 s\n')
            return 2
        future = client.call_async(request)
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        deadline = time.monotonic() + 10.0
        while not future.done() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        if not future.done():
            sys.stderr.write(f'lifecycle: {target} did not answer\n')
            return 2
        result = future.result()
        if transition == 'get':
            print(f'{target}: {result.current_state.label}')
            return 0
        print(f'{target}: {transition} {"done" if result.success else "refused or failed"}')
        return 0 if result.success else 1
    finally:
        node.destroy_node()
        rclpy.shutdown()
