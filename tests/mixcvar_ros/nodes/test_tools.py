"""The pip route's ros2 CLI: topic, node, param, status and echo against running graphs."""

from __future__ import annotations

import json
import math
import os
import shlex
import subprocess
import sys
import time
from pathlib import Path

import rclpy
import yaml
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.msg import FloatingPointRange, ParameterDescriptor
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool

REPO = Path(__file__).resolve().parents[3]


def run_tools(spin, commands, cwd=REPO, timeout=180.0, at_once=6):
    """Run `python -m mixcvar_ros <args>` for each command while spin() runs the graph.

    The graph lives in this process, so it must be spun while the tools ask it; running a
    few side by side keeps the test short (each waits on discovery more than it computes).
    """
    def start(args):
        return subprocess.Popen([sys.executable, '-m', 'mixcvar_ros', *args], cwd=cwd,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env={**os.environ, 'PYTHONPATH': str(REPO)})
    started = [start(args) for args in commands[:at_once]]
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        running = sum(p.poll() is None for p in started)
        if not running and len(started) == len(commands):
            break
        if running < at_once and len(started) < len(commands):
            started.append(start(commands[len(started)]))
        spin()
    started += [start(args) for args in commands[len(started):]]     # reported as late
    late = [(args, p.kill(), p.communicate()[1]) for args, p in zip(commands, started)
            if p.poll() is None]
    assert not late, f'tools still running after {timeout:g} s: {late}'
    results = []
    for args, process in zip(commands, started):
        out, err = process.communicate()
        results.append(subprocess.CompletedProcess(args, process.returncode, without_dds_log(
            out), err))
    return results


def without_dds_log(text: str) -> str:
    """Return a tool's stdout without Fast DDS's own log lines (it logs to stdout).

    A loaded host shows e.g. `[RTPS_TRANSPORT_SHM Error] Failed init_port ...` when many
    participants start at once; the tool then goes on over UDP on loopback.
    """
    return ''.join(line for line in text.splitlines(keepends=True)
                   if not (line.startswith('\x1b[') and 'RTPS_' in line))


def readme_tool_commands() -> list[list[str]]:
    """Return the README's block of tool commands, as argument lists after `-m mixcvar_ros`."""
    text = (REPO / 'README.md').read_text()
    block = text.split('```bash\npython -m mixcvar_ros node list\n', 1)[1].split('```', 1)[0]
    lines = ['python -m mixcvar_ros node list', *block.strip().splitlines()]
    assert all(line.startswith('python -m mixcvar_ros ') for line in lines), lines
    return [shlex.split(line)[3:] for line in lines]


def test_the_tools_see_our_graph(graph, tmp_path):
    """The README's commands as written (in /exp1), then what each verb must get right."""
    g = graph('-p', 'max_updates:=100000', '-p', 'batch_size:=10', '-p', 'num_envs:=4',
              '-p', 'live_view:=true', '-p', 'port:=0',
              '-p', f'run_dir:={tmp_path}', '-r', '__ns:=/exp1')
    g.spin_until(lambda: g.learner.run.updates >= 2)

    def spin():
        g.executor.spin_once(timeout_sec=0.02)

    readme = readme_tool_commands()
    # The dump after every set (what it writes is then the node's now), the load after it.
    load = [c for c in readme if c[:2] in (['param', 'dump'], ['param', 'load'])]
    ns = ('--ns', '/exp1')
    results = run_tools(spin, [c for c in readme if c not in load] + [
        ('param', 'get', 'learner', 'alpah', *ns),
        ('param', 'describe', 'learner', 'alpha', *ns), ('param', 'list', 'learner', *ns),
        ('param', 'set', 'learner', 'alpha', '2', *ns),
        ('param', 'set', 'learner', 'max_updates', '2e5', *ns),
        ('param', 'set', 'learner', 'alpah', '0.2', *ns),
        ('param', 'describe', 'lerner', 'alpha', *ns), ('echo', 'nonsense', *ns),
        ('topic', 'info', 'state', *ns)], cwd=tmp_path)
    extras = results[len(readme) - len(load):]
    for command in load:                                 # one after the other
        results += run_tools(spin, [command], cwd=tmp_path)
    failed = [(r.args, r.stderr) for r in results[:len(readme) - len(load)] + results[-2:]
              if r.returncode != 0]
    assert not failed, failed                          # every README command as written
    by_verb = {tuple(r.args[:2]): r for r in results[:len(readme) - len(load)] + results[-2:]}
    status, got, echoed, nodes, info, topics, hz, dumped, loaded = (
        by_verb[('status', '--ns')], by_verb[('param', 'get')], by_verb[('echo', 'state')],
        by_verb[('node', 'list')], by_verb[('node', 'info')], by_verb[('topic', 'list')],
        by_verb[('topic', 'hz')], by_verb[('param', 'dump')], by_verb[('param', 'load')])
    (typo, describe, listed, refused, whole, unknown, near, nonsense,
     topic_info) = extras

    # status: every node of the experiment, the hosted live view too, one line each.
    assert status.returncode == 0, status.stderr
    assert ('experiment /exp1: learner up, sim_bridge up, policy up, rollout up, iql up, '
            'live_view up') in status.stdout
    learner = json.loads(status.stdout.split('  learner: ', 1)[1].splitlines()[0])
    assert learner['update'] >= 2 and learner['epoch'] == 0 and learner['dropped'] == {}
    iql = json.loads(status.stdout.split('  iql: ', 1)[1].splitlines()[0])
    assert iql['idle'] == "pi_neutral comes from 'maze_precomputed' for mix"  # the maze's
    assert 'url' in json.loads(status.stdout.split('  live_view: ', 1)[1].splitlines()[0])
    assert 'no ~/status' not in status.stdout and 'latest collect: version' in status.stdout

    # param: names the node does not have are refused with the close ones; values are
    # converted to the declared type, so a refusal is about the range.
    assert got.returncode == 0 and got.stdout.strip() == 'alpha = 0.1'
    assert typo.returncode == 1 and typo.stderr.strip() == (
        "param: /exp1/learner has no parameter 'alpah'; did you mean alpha or ce_alpha?")
    assert 'range: [1e-06, 1.0]' in describe.stdout and '  type: double' in describe.stdout
    assert 'batch_size' in listed.stdout.split()
    assert refused.returncode == 1 and refused.stdout.strip() == (
        'refused: Parameter alpha out of range Min: 1e-06, Max: 1.0, value: 2.0')
    assert whole.stdout.strip() == 'set'                    # 2e5 for an integer: 200000
    g.spin_until(lambda: g.learner.run.cfg.max_updates == 200000)   # from the next update
    assert g.learner.run.learner.config.lr == 0.05          # the README's set
    assert unknown.returncode == 1 and "no parameter 'alpah'; did you mean alpha" in \
        unknown.stderr
    assert near.returncode == 1 and 'no node /exp1/lerner' in near.stderr and \
        'did you mean /exp1/learner' in near.stderr

    # echo: our records decoded, as strict JSON.
    assert echoed.returncode == 0, echoed.stderr
    assert len(echoed.stdout.splitlines()) == 3
    state = json.loads(echoed.stdout.splitlines()[0])
    assert set(state) == {'seq', 'active', 'episode', 'step', 'version', 'neutral_version',
                          'obs'} and state['obs'].startswith('array[4, 1]')
    assert nonsense.returncode == 2

    # node / topic: ros2's output shapes.
    assert {'/exp1/learner', '/exp1/sim_bridge', '/exp1/live_view'} <= set(
        nodes.stdout.split())
    assert not any(name.startswith('/_') for name in nodes.stdout.split())   # hidden: ours
    lines = info.stdout.splitlines()
    assert lines[0] == '/exp1/learner' and '  Subscribers:' in lines
    assert '    /exp1/episodes: std_msgs/msg/UInt8MultiArray' in lines
    assert '    /exp1/learner/status: std_srvs/srv/Trigger' in lines
    assert lines.index('  Publishers:') < lines.index('    /exp1/collect: '
                                                      'std_msgs/msg/Int64MultiArray')
    assert '    alpha: 0.1' in lines and '    hidden_sizes: [128, 128]' in lines
    assert '/exp1/state [std_msgs/msg/Float64MultiArray]' in topics.stdout.splitlines()
    kind, publishers, readers = topic_info.stdout.splitlines()     # other tools read too
    assert (kind, publishers) == ('Type: std_msgs/msg/Float64MultiArray', 'Publisher count: 1')
    assert readers.startswith('Subscription count: ') and int(readers.split()[-1]) >= 3
    rates = [float(line.split()[-1]) for line in hz.stdout.splitlines()
             if line.startswith('average rate:')]
    assert hz.stdout.startswith('Subscribed to [/exp1/state]') and rates and min(rates) > 1
    row = yaml.safe_load(by_verb[('topic', 'echo')].stdout.split('---')[0])    # --yaml
    assert row['status'][0]['name'] == 'mixcvar_ros/metrics' and row['status'][0]['level'] == 0

    # param dump writes what --params-file takes back (for the learner of that namespace);
    # loaded back into the node it came from, it changes nothing.
    assert dumped.stdout.strip() == 'wrote exp1_learner.yaml'
    document = yaml.safe_load((tmp_path / 'exp1_learner.yaml').read_text())
    values = document['/exp1/learner']['ros__parameters']
    assert values['alpha'] == 0.1 and values['hidden_sizes'] == [128, 128]
    assert values['max_updates'] == 200000 and values['lr'] == 0.05     # after the sets
    from mixcvar_ros.nodes.cli import check_command_line
    check_command_line('learner', ['learner', '--ros-args', '-r', '__ns:=/exp1',
                                   '--params-file', str(tmp_path / 'exp1_learner.yaml')])
    assert loaded.stdout.strip().endswith('parameters unchanged (already those values)')
    assert 'failed' not in loaded.stdout


class Talker(rclpy.node.Node):
    """Not ours: standard messages, a service and parameters, as any ROS 2 node has them."""

    def __init__(self, context):
        super().__init__('talker', namespace='/foreign', context=context)
        self.declare_parameter('gain', 0.5, ParameterDescriptor(
            description='a gain', floating_point_range=[FloatingPointRange(
                from_value=0.0, to_value=1.0, step=0.0)]))
        self.declare_parameter('frame', 'base')
        self.pose = self.create_publisher(PoseStamped, 'pose', 10)
        self.joints = self.create_publisher(JointState, 'joints', QoSProfile(
            depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        self.create_service(SetBool, 'enable', lambda request, response: response)
        self.create_timer(0.05, self.tick)
        self.joints.publish(JointState(name=['hip', 'knee'], position=[math.nan, math.inf],
                                       velocity=[1.0, 2.0]))
        self.sent = 0

    def tick(self):
        msg = PoseStamped()
        msg.header.frame_id = 'map'
        msg.pose.position.x = float(self.sent)
        msg.pose.orientation.w = 1.0
        self.pose.publish(msg)
        self.sent += 1


def test_the_tools_work_on_any_graph(tmp_path):
    context = rclpy.Context()
    rclpy.init(context=context)
    talker = Talker(context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(talker)
    load = tmp_path / 'gain.yaml'
    load.write_text('/**:\n  ros__parameters:\n    gain: 0.25\n    gian: 1.0\n'
                    'talker:\n  ros__parameters:\n    frame: base\n')
    spin = lambda: executor.spin_once(timeout_sec=0.02)      # noqa: E731
    try:
        (topics, info, pose, joints, joints_yaml, hz, unknown, nodes, node_info,
         dump) = run_tools(spin, [
            ('topic', 'list', '-t'), ('topic', 'info', '/foreign/pose', '-v'),
            ('topic', 'echo', 'pose', '--ns', '/foreign', '--count', '2'),
            ('topic', 'echo', '/foreign/joints', '--once'),
            ('topic', 'echo', '/foreign/joints', '--once', '--yaml'),
            ('topic', 'hz', '/foreign/pose', '--duration', '2.5'),
            ('topic', 'echo', '/foreign/joint', '--once', '--timeout', '3'),
            ('node', 'list'), ('node', 'info', '/foreign/talker'),
            ('param', 'dump', '/foreign/talker')])
        loaded, out_of_range = run_tools(spin, [
            ('param', 'load', 'talker', str(load), '--ns', '/foreign'),
            ('param', 'set', '/foreign/talker', 'gain', '3')])
    finally:
        executor.remove_node(talker)
        talker.destroy_node()
        rclpy.shutdown(context=context)
    assert '/foreign/pose [geometry_msgs/msg/PoseStamped]' in topics.stdout.splitlines()
    assert info.stdout.startswith('Type: geometry_msgs/msg/PoseStamped\n\nPublisher count: 1'
                                  '\n\nNode name: talker\nNode namespace: /foreign\n')
    assert '  Reliability: RELIABLE' in info.stdout
    first, second = (json.loads(line) for line in pose.stdout.splitlines())
    assert first['header']['frame_id'] == 'map' and first['pose']['orientation']['w'] == 1.0
    assert second['pose']['position']['x'] == first['pose']['position']['x'] + 1
    # NaN and infinity are null in JSON; --yaml writes them as YAML does, as ros2 does.
    latched = json.loads(joints.stdout)        # transient-local: the one message it sent
    assert latched['name'] == ['hip', 'knee'] and latched['position'] == [None, None]
    assert joints_yaml.stdout.endswith('---\n')
    as_yaml = yaml.safe_load(joints_yaml.stdout.split('---')[0])
    assert math.isnan(as_yaml['position'][0]) and as_yaml['position'][1] == math.inf
    rates = [float(line.split()[-1]) for line in hz.stdout.splitlines()
             if line.startswith('average rate:')]
    assert rates and all(5 < r < 40 for r in rates), hz.stdout     # a 20 Hz timer
    assert unknown.returncode == 1 and 'did you mean /foreign/joints' in unknown.stderr
    assert '/foreign/talker' in nodes.stdout.split()
    assert '    /foreign/enable: std_srvs/srv/SetBool' in node_info.stdout.splitlines()
    assert '    gain: 0.5' in node_info.stdout.splitlines()
    assert yaml.safe_load(dump.stdout)['/foreign/talker']['ros__parameters']['gain'] == 0.5
    assert loaded.returncode == 1 and loaded.stdout.splitlines() == [
        "Set parameter gian failed: /foreign/talker has no parameter 'gian'; did you mean "
        "gain?", 'Set parameter gain successful', '1 parameter unchanged (already that value)']
    assert out_of_range.stdout.startswith('refused: Parameter gain out of range')
