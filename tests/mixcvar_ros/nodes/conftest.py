"""Run the node graph in this process: a learner hosting the other nodes on one executor."""

import time

import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor

from mixcvar_ros.nodes.bus import disable_local_delivery
from mixcvar_ros.nodes.launch import make_executor
from mixcvar_ros.nodes.learner import LearnerNode, host


class Graph:
    """A learner and its hosted nodes in one rclpy context, stepped by spin_once."""

    def __init__(self, args, extra_nodes=(), executor='single'):
        self.context = rclpy.Context()
        rclpy.init(args=['learner', '--ros-args', *args], context=self.context)
        self.learner = LearnerNode(context=self.context)
        self.hosted = host(self.learner.hosted, self.learner.run_dir, context=self.context)
        self.executor = (SingleThreadedExecutor(context=self.context) if executor == 'single'
                         else make_executor(executor, context=self.context))
        for node in (self.learner, *self.hosted, *extra_nodes):
            self.executor.add_node(node)
        self.learner.start()

    def node(self, name):
        """Return a hosted node by name."""
        return next(n for n in self.hosted if n.get_name() == name)

    def spin_until(self, predicate, timeout=120.0):
        """Spin until predicate() or fail after timeout seconds."""
        deadline = time.monotonic() + timeout
        while not predicate():
            assert time.monotonic() < deadline, 'graph made no progress before the timeout'
            self.executor.spin_once(timeout_sec=0.05)

    def run(self, timeout=120.0):
        """Spin until the learner's budget is spent, then write its run directory."""
        self.spin_until(lambda: self.learner.finished, timeout)
        return self.learner.run.finish()

    def close(self):
        """Destroy every node (the rollout closes the store) and shut the context down."""
        if not self.context.ok():
            return
        if not isinstance(self.executor, SingleThreadedExecutor):
            self.executor.shutdown()
        for node in (*reversed(self.hosted), self.learner):
            node.destroy_node()
        disable_local_delivery(self.context)
        rclpy.shutdown(context=self.context)


@pytest.fixture
def graph():
    """Return a factory of in-process graphs, all closed at teardown."""
    made = []

    def make(*args, extra_nodes=(), executor='single'):
        made.append(Graph(list(args), extra_nodes, executor))
        return made[-1]
    yield make
    for g in made:
        g.close()
