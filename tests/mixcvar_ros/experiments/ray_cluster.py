"""A simulated Ray cluster for the tests and the bench: a head and workers on one host.

`SimulatedCluster` starts this file's main() in a network namespace of its own with only `lo`
up (`unshare --net`), so every Ray and DDS socket is on that namespace's loopback, and runs
commands inside it (`nsenter --net`). main() prints one JSON line, {"address", "head",
"workers": [node ids]}, then reads commands on stdin, one a line, each answered by a JSON
line: `remove <node id>` removes that worker node (its raylet and workers die, as on a lost
machine), `add` adds a worker node. At EOF it shuts the cluster down.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

OBJECT_STORE_BYTES = 80 * 2**20          # small: the archives of maze runs are well under 1 MB


def namespace_problem() -> str | None:
    """Return why this host cannot make a network namespace for Ray (None: it can)."""
    if os.geteuid() != 0:
        return 'a network namespace of its own needs root (unshare --net)'
    for tool in ('unshare', 'nsenter', 'ip'):
        if shutil.which(tool) is None:
            return f'{tool} is not installed'
    probe = subprocess.run(['unshare', '--net', '--', 'ip', 'link', 'set', 'lo', 'up'],
                           capture_output=True, text=True)
    if probe.returncode != 0:
        return f'unshare --net failed: {probe.stderr.strip()}'
    return None


class SimulatedCluster:
    """main() in a network namespace of its own; commands run inside that namespace."""

    def __init__(self, workers: int = 2, cpus: float = 1.0, env: dict | None = None):
        self.tmp = Path(tempfile.mkdtemp(prefix='mxray'))       # short: Ray's socket paths
        self.env = dict(os.environ if env is None else env)
        (self.tmp / 'tmp').mkdir()
        # Ray's session, the domain pool and the runs' scratch folders all go with the cluster.
        self.env.update(RAY_TMPDIR=str(self.tmp), RAY_AUTH_MODE='disabled',
                        ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', TMPDIR=str(self.tmp / 'tmp'),
                        MIXCVAR_ROS_DOMAIN_POOL=str(self.tmp / 'domains'))
        self.process = subprocess.Popen(
            ['unshare', '--net', '--', 'sh', '-c', 'ip link set lo up && exec "$0" "$@"',
             sys.executable, __file__, '--workers', str(workers), '--cpus', str(cpus)],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=self.env,
            stderr=open(self.tmp / 'cluster.log', 'w'))
        line = self.process.stdout.readline()
        if not line:
            self.process.wait()
            raise RuntimeError('the cluster did not start: '
                               + (self.tmp / 'cluster.log').read_text()[-2000:])
        info = json.loads(line)
        self.address, self.head, self.workers = info['address'], info['head'], info['workers']

    def inside(self, argv: list[str]) -> list[str]:
        """Return argv run inside the cluster's network namespace."""
        return ['nsenter', f'--net=/proc/{self.process.pid}/ns/net', '--', *argv]

    def send(self, command: str) -> dict:
        """Send a command to the cluster (remove <node id>, add); return its answer."""
        self.process.stdin.write(command + '\n')
        self.process.stdin.flush()
        answer = json.loads(self.process.stdout.readline())
        if 'removed' in answer:
            self.workers.remove(answer['removed'])
        if 'added' in answer:
            self.workers.append(answer['added'])
        return answer

    def close(self) -> None:
        """Shut the cluster down and remove its folder."""
        self.process.stdin.close()
        try:
            self.process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        shutil.rmtree(self.tmp, ignore_errors=True)


def main() -> int:
    """Start the cluster, serve the commands, shut it down at EOF."""
    from ray.cluster_utils import Cluster

    cli = argparse.ArgumentParser()
    cli.add_argument('--workers', type=int, default=2)
    cli.add_argument('--cpus', type=float, default=1.0, help='CPUs of each worker node')
    args = cli.parse_args()
    # The head holds no CPU: runs go to the workers, the driver's desk (0 CPUs) to the head.
    cluster = Cluster(initialize_head=True, head_node_args={
        'num_cpus': 0, 'object_store_memory': OBJECT_STORE_BYTES})
    nodes = {}
    for _ in range(args.workers):
        node = cluster.add_node(num_cpus=args.cpus, object_store_memory=OBJECT_STORE_BYTES)
        nodes[node.node_id] = node
    cluster.wait_for_nodes()
    print(json.dumps({'address': cluster.address, 'head': cluster.head_node.node_id,
                      'workers': list(nodes)}), flush=True)
    try:
        for line in sys.stdin:
            command, _, argument = line.strip().partition(' ')
            if command == 'remove' and argument in nodes:
                cluster.remove_node(nodes.pop(argument), allow_graceful=False)
                print(json.dumps({'removed': argument}), flush=True)
            elif command == 'add':
                node = cluster.add_node(num_cpus=args.cpus,
                                        object_store_memory=OBJECT_STORE_BYTES)
                nodes[node.node_id] = node
                cluster.wait_for_nodes()
                print(json.dumps({'added': node.node_id}), flush=True)
            else:
                print(json.dumps({'error': f'unknown command {line.strip()!r}'}), flush=True)
    finally:
        cluster.shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
