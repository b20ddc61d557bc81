"""msg_schemas.qos: topic names, profiles, and rosbag2's offered_qos_profiles YAML."""

from __future__ import annotations

import pytest
import yaml
from rclpy.duration import Duration
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                       ReliabilityPolicy)
from rosbags.rosbag2.metadata import parse_qos

from msg_schemas.qos import (EPISODES_QOS, LATCHED_QOS, STEP_QOS, TOPIC_TYPES, TOPICS,
                             offered_qos, offered_qos_yaml, qos_for, topic_key, type_name)
from msg_schemas.qos_yaml import QosYamlError, qos_profile_yaml

STATE_YAML = """- history: keep_last
  depth: 100
  reliability: reliable
  durability: transient_local
  deadline:
    sec: 9223372036
    nsec: 854775807
  lifespan:
    sec: 9223372036
    nsec: 854775807
  liveliness: automatic
  liveliness_lease_duration:
    sec: 9223372036
    nsec: 854775807
  avoid_ros_namespace_conventions: false"""


def test_topic_names():
    assert TOPICS == {
        'StateBatch': 'state', 'ActionBatch': 'action', 'RewardBatch': 'reward',
        'CollectRequest': 'collect', 'EpisodeRecord': 'episodes', 'IQLRequest': 'iql_request',
        'PolicyWeights': 'weights/policy', 'NeutralWeights': 'weights/pi_neutral',
        'ShutdownNotice': 'shutdown', 'MetricsRecord': 'metrics'}
    assert set(TOPIC_TYPES) == set(TOPICS.values())
    assert type_name('state') == 'std_msgs/msg/Float64MultiArray'
    assert type_name('/exp/weights/pi_neutral') == 'std_msgs/msg/UInt8MultiArray'
    assert type_name('CollectRequest') == 'std_msgs/msg/Int64MultiArray'
    assert type_name('/exp/metrics') == 'diagnostic_msgs/msg/DiagnosticArray'


@pytest.mark.parametrize('topic, depth, durability', [
    ('state', 100, DurabilityPolicy.TRANSIENT_LOCAL),
    ('action', 100, DurabilityPolicy.TRANSIENT_LOCAL),
    ('reward', 100, DurabilityPolicy.TRANSIENT_LOCAL),
    ('episodes', 256, DurabilityPolicy.TRANSIENT_LOCAL),
    ('collect', 1, DurabilityPolicy.TRANSIENT_LOCAL),
    ('iql_request', 1, DurabilityPolicy.TRANSIENT_LOCAL),
    ('weights/policy', 1, DurabilityPolicy.TRANSIENT_LOCAL),
    ('weights/pi_neutral', 1, DurabilityPolicy.TRANSIENT_LOCAL),
    ('shutdown', 1, DurabilityPolicy.TRANSIENT_LOCAL),
    ('metrics', 100, DurabilityPolicy.TRANSIENT_LOCAL),
])
def test_profiles(topic, depth, durability):
    profile = qos_for(topic)
    assert profile.history == HistoryPolicy.KEEP_LAST and profile.depth == depth
    assert profile.reliability == ReliabilityPolicy.RELIABLE
    assert profile.durability == durability


def test_lookup_by_record_and_namespaced_names():
    assert qos_for('StateBatch') is STEP_QOS
    assert qos_for('/exp1/episodes') is EPISODES_QOS
    assert qos_for('exp1/sub/weights/policy') is LATCHED_QOS
    assert topic_key('/weights/pi_neutral') == 'weights/pi_neutral'
    with pytest.raises(KeyError, match='nope'):
        qos_for('nope')
    with pytest.raises(KeyError):
        qos_for('/exp1/mystate')


def test_offered_qos_yaml_matches_rosbag2_jazzy_layout():
    assert offered_qos_yaml(STEP_QOS) == STATE_YAML
    assert offered_qos_yaml('state') == STATE_YAML
    latched = yaml.safe_load(offered_qos_yaml('weights/policy'))
    assert latched[0]['durability'] == 'transient_local' and latched[0]['depth'] == 1
    assert list(latched[0]) == ['history', 'depth', 'reliability', 'durability', 'deadline',
                                'lifespan', 'liveliness', 'liveliness_lease_duration',
                                'avoid_ros_namespace_conventions']


@pytest.mark.parametrize('topic', sorted(TOPIC_TYPES))
def test_offered_qos_yaml_parses_back(topic):
    profile = qos_for(topic)
    (qos,) = parse_qos(offered_qos_yaml(topic))
    assert qos.history.name == 'KEEP_LAST' and qos.depth == profile.depth
    assert qos.reliability.name == 'RELIABLE'
    assert qos.durability.name == profile.durability.name
    assert qos.liveliness.name == 'AUTOMATIC'
    assert (qos.deadline.sec, qos.deadline.nsec) == (9223372036, 854775807)


def test_offered_qos_yaml_of_explicit_values():
    profile = QoSProfile(history=HistoryPolicy.KEEP_ALL, depth=0,
                         reliability=ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.VOLATILE,
                         deadline=Duration(seconds=1, nanoseconds=5),
                         lifespan=Duration(seconds=10),
                         liveliness=LivelinessPolicy.MANUAL_BY_TOPIC,
                         liveliness_lease_duration=Duration(nanoseconds=250),
                         avoid_ros_namespace_conventions=True)
    (item,) = yaml.safe_load(offered_qos_yaml(profile))
    assert item == {'history': 'keep_all', 'depth': 0, 'reliability': 'best_effort',
                    'durability': 'volatile', 'deadline': {'sec': 1, 'nsec': 5},
                    'lifespan': {'sec': 10, 'nsec': 0}, 'liveliness': 'manual_by_topic',
                    'liveliness_lease_duration': {'sec': 0, 'nsec': 250},
                    'avoid_ros_namespace_conventions': True}


def test_offered_qos_yaml_of_an_rclpy_profile_is_the_keyword_form():
    profile = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    loaded = yaml.safe_load(offered_qos_yaml(profile))
    assert loaded == yaml.safe_load(qos_profile_yaml(depth=1, durability='transient_local'))
    assert offered_qos_yaml(profile) == qos_profile_yaml(depth=1, durability='transient_local')


def test_offered_qos_adapts_the_recorded_offers_as_rosbag2_does():
    merged = offered_qos(offered_qos_yaml('collect') + '\n' + offered_qos_yaml('state'))
    assert merged.depth == 100 and merged.durability == DurabilityPolicy.TRANSIENT_LOCAL
    mixed = offered_qos(qos_profile_yaml(depth=5, reliability='best_effort') + '\n'
                        + qos_profile_yaml(depth=7, history='keep_all'))
    assert mixed.reliability == ReliabilityPolicy.BEST_EFFORT
    assert mixed.durability == DurabilityPolicy.VOLATILE
    assert mixed.history == HistoryPolicy.KEEP_ALL
    # rosbag2 before metadata version 9 wrote the list as a YAML string.
    legacy = offered_qos(yaml.safe_dump(offered_qos_yaml('collect')))
    assert legacy.depth == 1 and legacy.durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert offered_qos('') is None and offered_qos('[]') is None
    with pytest.raises(QosYamlError, match='unknown history'):
        offered_qos('- history: sometimes')
    with pytest.raises(QosYamlError, match='YAML list'):
        offered_qos('just a string')
    with pytest.raises(ValueError, match='not YAML'):
        offered_qos('- [unclosed')
