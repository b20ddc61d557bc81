"""msg_schemas.qos_yaml: rosbag2's offered_qos_profiles YAML both ways, without rclpy."""

from __future__ import annotations

import subprocess
import sys
from types import SimpleNamespace

import pytest
import yaml

from msg_schemas.qos_yaml import (INFINITE, QosYamlError, parse_qos_yaml, profile_dict,
                                  qos_profile_dict, qos_profile_yaml, qos_profiles_yaml)


def test_keyword_profiles_and_their_yaml():
    profile = qos_profile_dict(depth=3, durability='transient_local', deadline=1_500_000_000,
                               lifespan={'sec': 2, 'nsec': 7})
    assert profile == {'history': 'keep_last', 'depth': 3, 'reliability': 'reliable',
                       'durability': 'transient_local', 'deadline': {'sec': 1, 'nsec': 500000000},
                       'lifespan': {'sec': 2, 'nsec': 7}, 'liveliness': 'automatic',
                       'liveliness_lease_duration': INFINITE,
                       'avoid_ros_namespace_conventions': False}
    text = qos_profile_yaml(depth=3)
    assert text.startswith('- history: keep_last\n  depth: 3\n') and not text.endswith('\n')
    assert parse_qos_yaml(text) == [qos_profile_dict(depth=3)]
    two = qos_profiles_yaml([qos_profile_dict(depth=1), qos_profile_dict(depth=2)])
    assert [p['depth'] for p in parse_qos_yaml(two)] == [1, 2]


def test_a_duck_typed_profile_is_reported_as_the_dds_layer_offers_it():
    def enum(name):
        return SimpleNamespace(name=name)

    def duration(nanoseconds):
        return SimpleNamespace(nanoseconds=nanoseconds)

    profile = SimpleNamespace(
        history=enum('SYSTEM_DEFAULT'), depth=4, reliability=enum('BEST_EFFORT'),
        durability=enum('SYSTEM_DEFAULT'), deadline=duration(0), lifespan=duration(2 ** 63 - 1),
        liveliness=enum('MANUAL_BY_TOPIC'), liveliness_lease_duration=duration(250),
        avoid_ros_namespace_conventions=True)
    assert profile_dict(profile) == qos_profile_dict(
        history='keep_last', depth=4, reliability='best_effort', durability='volatile',
        liveliness='manual_by_topic', liveliness_lease_duration=250,
        avoid_ros_namespace_conventions=True)


def test_parse_refuses_what_is_no_list_of_profiles_naming_it():
    assert parse_qos_yaml('') == [] and parse_qos_yaml('  \n') == []
    legacy = yaml.safe_dump(qos_profile_yaml(depth=9))       # metadata before version 9
    assert parse_qos_yaml(legacy) == [qos_profile_dict(depth=9)]
    with pytest.raises(QosYamlError, match="the offer must be a YAML list of QoS mappings"):
        parse_qos_yaml('just a string', 'the offer')
    with pytest.raises(QosYamlError, match='YAML list'):
        parse_qos_yaml('- 1\n- 2')
    with pytest.raises(ValueError, match='offered_qos_profiles is not YAML'):
        parse_qos_yaml('- [unclosed')


def test_imports_without_ros():
    code = ('import sys\n'
            'class Block:\n'
            '    def find_spec(self, name, path=None, target=None):\n'
            "        if name.split('.')[0] in ('rclpy', 'std_msgs'):\n"
            "            raise ImportError('blocked ' + name)\n"
            'sys.meta_path.insert(0, Block())\n'
            'import msg_schemas.qos_yaml, msg_schemas.cdr, msg_schemas.errors\n'
            "print('rclpy' in sys.modules)\n")
    run = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=60)
    assert run.returncode == 0, run.stderr
    assert run.stdout.strip() == 'False'
