"""Process settings: torch's thread limit and the environment of a child that runs ROS."""

import os
import subprocess
import sys

import pytest

from mixcvar_ros.core.process import (limit_torch_threads, ROS_BOOTSTRAP_MARK,
                                      ros_child_environment)

CHILD = """
import os
import rclpy
rclpy.init()
print(os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'], rclpy.get_default_context().get_domain_id())
rclpy.shutdown()
"""


def test_limit_torch_threads():
    import torch
    before = torch.get_num_threads()
    try:
        assert limit_torch_threads({}) == 1
        assert limit_torch_threads({'MIXCVAR_TORCH_THREADS': '2'}) == 2
        assert limit_torch_threads({'MIXCVAR_TORCH_THREADS': '0'}) == 2   # 0: leave as is
        with pytest.raises(ValueError, match='>= 0'):
            limit_torch_threads({'MIXCVAR_TORCH_THREADS': '-1'})
    finally:
        torch.set_num_threads(before)


def test_ros_child_environment_sets_loopback_discovery_and_the_domain():
    base = {'PATH': '/bin', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET', 'ROS_DOMAIN_ID': '7',
            'LD_LIBRARY_PATH': '/opt/lib', ROS_BOOTSTRAP_MARK: '1'}
    env = ros_child_environment(31, base, OMP_NUM_THREADS='1')
    assert env == {**base, 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'ROS_DOMAIN_ID': '31',
                   'OMP_NUM_THREADS': '1'}
    assert base['ROS_DOMAIN_ID'] == '7'                 # a copy: the base is left alone
    # The bootstrap mark without the library path would keep the child from importing rclpy.
    assert ROS_BOOTSTRAP_MARK not in ros_child_environment(31, {ROS_BOOTSTRAP_MARK: '1'})
    for bad in (-1, 233, '5', True, 2.0):
        with pytest.raises(ValueError, match='ROS_DOMAIN_ID must be a whole number'):
            ros_child_environment(bad, base)


def test_a_child_without_the_library_path_still_starts_ros():
    """A parent that lost LD_LIBRARY_PATH (but kept the mark) still gets a working child."""
    domain = int(os.environ['ROS_DOMAIN_ID'])
    base = {k: v for k, v in os.environ.items() if k != 'LD_LIBRARY_PATH'}
    base[ROS_BOOTSTRAP_MARK] = '1'
    run = subprocess.run([sys.executable, '-c', CHILD], env=ros_child_environment(domain, base),
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.split() == ['LOCALHOST', str(domain)]
