"""status, param and echo against a running graph (the pip route's ros2 node/param/topic)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]


def test_the_tools_see_the_graph(graph, tmp_path):
    g = graph('-p', 'max_updates:=100000', '-p', 'batch_size:=10', '-p', 'num_envs:=4',
              '-p', f'run_dir:={tmp_path}', '-r', '__ns:=/tools')
    g.spin_until(lambda: g.learner.run.updates >= 2)

    def tool(*args: str) -> subprocess.CompletedProcess:
        process = subprocess.Popen([sys.executable, '-m', 'mixcvar_ros', *args, '--ns', '/tools'],
                                   cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                   text=True, env=dict(os.environ))
        g.spin_until(lambda: process.poll() is not None, timeout=60)   # the graph answers
        out, err = process.communicate()
        return subprocess.CompletedProcess(args, process.returncode, out, err)

    status = tool('status')
    assert status.returncode == 0, status.stderr
    assert ('learner up, sim_bridge up, policy up, rollout up, iql up') in status.stdout
    learner = json.loads(status.stdout.split('  learner: ', 1)[1].splitlines()[0])
    assert learner['update'] >= 2 and learner['epoch'] == 0 and learner['dropped'] == {}
    assert 'latest collect: version' in status.stdout

    got = tool('param', 'get', 'learner', 'alpha')
    assert got.returncode == 0 and got.stdout.strip() == 'alpha = 0.1'
    assert 'range: [1e-06, 1.0]' in tool('param', 'describe', 'learner', 'alpha').stdout
    assert 'batch_size' in tool('param', 'list', 'learner').stdout.split()
    refused = tool('param', 'set', 'learner', 'alpha', '1.5')
    assert refused.returncode == 1 and 'refused: Parameter alpha out of range' in refused.stdout
    assert tool('param', 'set', 'learner', 'lr', '0.05').stdout.strip() == 'set'
    g.spin_until(lambda: g.learner.run.learner.config.lr == 0.05)     # from the next update

    echoed = tool('echo', 'state')
    assert echoed.returncode == 0, echoed.stderr
    state = json.loads(echoed.stdout.splitlines()[0])
    assert set(state) == {'seq', 'active', 'episode', 'step', 'version', 'neutral_version',
                          'obs'} and state['obs'].startswith('array[4, 1]')
    weights = json.loads(tool('echo', 'weights/policy').stdout.splitlines()[0])
    assert weights['component'] == 'pi_adj_w' and weights['version'] >= 2
    assert tool('echo', 'nonsense').returncode == 2
