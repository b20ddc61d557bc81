"""An online iql node fed by replay sees exactly the transitions offline mode reads."""

import time

import numpy as np
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter

from mixcvar_ros.nodes.iql import IQLNode
from mixcvar_ros.nodes.bag_player import BagPlayerNode
from mixcvar_ros.nodes.rollout import RolloutNode
from mixcvar_ros.store.transitions import TransitionIndex

SMALL = ['-p', 'experiment:=inverted_pendulum', '-p', 'hidden_sizes:=[32, 32]',
         '-p', 'iql_batch_size:=32', '-p', 'iql_transitions:=256']


def test_replayed_bag_gives_the_online_iql_the_offline_transitions(graph, tmp_path):
    g = graph(*SMALL, '-p', 'max_updates:=3', '-p', 'batch_size:=6', '-p', 'num_envs:=3',
              '-p', 'iql_every:=100', '-p', f'run_dir:={tmp_path / "recorded"}')
    g.run()
    episodes = g.node('rollout').episodes_published
    g.close()
    offline = TransitionIndex(tmp_path / 'recorded' / 'bag')
    offline.refresh()
    expected = offline.all()

    context = rclpy.Context()
    rclpy.init(args=['replay', '--ros-args', *SMALL, '-r', '__ns:=/again',
                     '-p', f'run_dir:={tmp_path / "replayed"}'], context=context)
    rollout = RolloutNode(context=context)
    iql = IQLNode(context=context)
    replay = BagPlayerNode(context=context, parameter_overrides=[
        Parameter('bag', value=str(tmp_path / 'recorded' / 'bag')), Parameter('rate', value=0.0)])
    executor = SingleThreadedExecutor(context=context)
    nodes = (replay, rollout, iql)
    for node in nodes:
        executor.add_node(node)
    try:
        deadline = time.monotonic() + 120
        while not (replay.finished and rollout.episodes_published == episodes):
            assert time.monotonic() < deadline, 'replay did not finish'
            executor.spin_once(timeout_sec=0.05)
        online = iql.refresh_index()
        seen = iql.index.all()
    finally:
        for node in nodes:
            executor.remove_node(node)
            node.destroy_node()
        rclpy.shutdown(context=context)
    assert online == len(offline) > 0
    for key in ('obs', 'actions', 'rewards', 'next_obs', 'terminals', 'slot', 'episode',
                'version'):
        np.testing.assert_array_equal(seen[key], expected[key], err_msg=key)
