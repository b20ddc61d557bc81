"""Topic names, message types and QoS profiles of the node graph; QoS <-> rosbag2's QoS YAML.

All names are relative, so one experiment = one namespace. Step topics (state, action,
reward) keep up to 100 messages so a lockstep loop never drops one; requests and weights are
latched (transient-local, depth 1) so a late or restarted node gets the latest; completed
episodes keep 256 so a busy learner does not lose any.
"""

from __future__ import annotations

from typing import Any

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float64MultiArray, Int64MultiArray, String, UInt8MultiArray

from msg_schemas.qos_yaml import QosYamlError, parse_qos_yaml, profile_dict, qos_profiles_yaml

# Record name -> relative topic name.
TOPICS: dict[str, str] = {
    'StateBatch': 'state',
    'ActionBatch': 'action',
    'RewardBatch': 'reward',
    'CollectRequest': 'collect',
    'EpisodeRecord': 'episodes',
    'IQLRequest': 'iql_request',
    'PolicyWeights': 'weights/policy',
    'NeutralWeights': 'weights/pi_neutral',
    'ShutdownNotice': 'shutdown',
    'MetricsRecord': 'metrics',
}

# Relative topic name -> std_msgs message class.
TOPIC_TYPES: dict[str, type] = {
    'state': Float64MultiArray,
    'action': Float64MultiArray,
    'reward': Float64MultiArray,
    'collect': Int64MultiArray,
    'episodes': UInt8MultiArray,
    'iql_request': Int64MultiArray,
    'weights/policy': UInt8MultiArray,
    'weights/pi_neutral': UInt8MultiArray,
    'shutdown': String,
    'metrics': DiagnosticArray,
}

# Transient-local on the step and episode streams too: DDS discovery is not atomic, so a
# subscriber can be matched a few milliseconds after the first messages went out (short
# pendulum episodes end before that); the writer's history then still reaches it.
STEP_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# The last 100 rows stay for a plot started during the run (PlotJuggler, Foxglove).
METRICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
EPISODES_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=256,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)

_QOS: dict[str, QoSProfile] = {
    'state': STEP_QOS, 'action': STEP_QOS, 'reward': STEP_QOS,
    'collect': LATCHED_QOS, 'iql_request': LATCHED_QOS,
    'weights/policy': LATCHED_QOS, 'weights/pi_neutral': LATCHED_QOS,
    'episodes': EPISODES_QOS, 'shutdown': LATCHED_QOS, 'metrics': METRICS_QOS,
}


def topic_key(topic: str) -> str:
    """Return the relative topic name for a record name, relative or namespaced topic name.

    'StateBatch', 'state', '/exp1/state' and 'exp1/state' all give 'state'; an unknown
    name raises KeyError listing the known ones.
    """
    if topic in TOPICS:
        return TOPICS[topic]
    name = topic.strip('/')
    if name in _QOS:
        return name
    # Namespaced: the longest known topic that ends the name at a '/' boundary.
    for known in sorted(_QOS, key=len, reverse=True):
        if name.endswith('/' + known):
            return known
    raise KeyError(f'unknown topic {topic!r}; known: {sorted(_QOS)} or {sorted(TOPICS)}')


def qos_for(topic: str) -> QoSProfile:
    """Return the QoS profile of a topic (record name, relative or namespaced topic name)."""
    return _QOS[topic_key(topic)]


def type_name(topic: str) -> str:
    """Return the ROS type name of a topic's messages, e.g. 'std_msgs/msg/Float64MultiArray'."""
    cls = TOPIC_TYPES[topic_key(topic)]
    return f'{cls.__module__.split(".")[0]}/msg/{cls.__name__}'


def offered_qos_yaml(profile: QoSProfile | str) -> str:
    """Return rosbag2 Jazzy's offered_qos_profiles YAML for one publisher with this profile.

    This is the string rosbag2 (metadata version 9) stores in metadata.yaml and in the MCAP
    channel metadata 'offered_qos_profiles' (see msg_schemas.qos_yaml). A topic name may be
    given instead of a profile.
    """
    if isinstance(profile, str):
        profile = qos_for(profile)
    return qos_profiles_yaml([profile_dict(profile)])


_POLICIES = {
    'history': {'keep_last': HistoryPolicy.KEEP_LAST, 'keep_all': HistoryPolicy.KEEP_ALL},
    'reliability': {'reliable': ReliabilityPolicy.RELIABLE,
                    'best_effort': ReliabilityPolicy.BEST_EFFORT},
    'durability': {'volatile': DurabilityPolicy.VOLATILE,
                   'transient_local': DurabilityPolicy.TRANSIENT_LOCAL},
}


def offered_qos(text: str) -> QoSProfile | None:
    """Return the QoS that matches a bag topic's offered_qos_profiles YAML (None: no offer).

    As rosbag2 adapts several recorded offers: reliable only if every offer was, transient-
    local only if every offer was, keep-all if any offer was, else the largest depth. Raises
    QosYamlError (a ValueError) on YAML that is not a list of profiles of known policies.
    """
    profiles = parse_qos_yaml(text)
    if not profiles:
        return None

    def policies(kind: str) -> list[Any]:
        table = _POLICIES[kind]
        found = []
        for profile in profiles:
            value = str(profile.get(kind, '')).lower()
            if value not in table:
                raise QosYamlError(f'offered_qos_profiles: unknown {kind} {value!r}')
            found.append(table[value])
        return found

    history = policies('history')
    reliability = policies('reliability')
    durability = policies('durability')
    depth = max(int(p.get('depth', 0) or 0) for p in profiles)
    keep_all = HistoryPolicy.KEEP_ALL in history
    return QoSProfile(
        history=HistoryPolicy.KEEP_ALL if keep_all else HistoryPolicy.KEEP_LAST,
        depth=max(depth, 1),
        reliability=(ReliabilityPolicy.RELIABLE
                     if all(r == ReliabilityPolicy.RELIABLE for r in reliability)
                     else ReliabilityPolicy.BEST_EFFORT),
        durability=(DurabilityPolicy.TRANSIENT_LOCAL
                    if all(d == DurabilityPolicy.TRANSIENT_LOCAL for d in durability)
                    else DurabilityPolicy.VOLATILE))
