"""Topic names, message types and QoS profiles of the node graph, and rosbag2's QoS YAML.

All names are relative, so one experiment = one namespace. Step topics (state, action,
reward) keep up to 100 messages so a lockstep loop never drops one; requests and weights are
latched (transient-local, depth 1) so a late or restarted node gets the latest; completed
episodes keep 1000 so a busy learner does not lose any.
"""

from __future__ import annotations

from rclpy.duration import Duration
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile,
                       ReliabilityPolicy)
from diagnostic_msgs.msg import DiagnosticArray
from std_msgs.msg import Float64MultiArray, Int64MultiArray, String, UInt8MultiArray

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


# rmw's RMW_DURATION_INFINITE, which is how rmw_fastrtps reports an unspecified duration.
_INFINITE_SEC, _INFINITE_NSEC = 9223372036, 854775807
# What rmw_fastrtps resolves SYSTEM_DEFAULT to (how the offer is reported to rosbag2).
_SYSTEM_DEFAULTS = {'history': 'keep_last', 'reliability': 'reliable',
                    'durability': 'volatile', 'liveliness': 'automatic'}


def _policy(kind: str, value: object, enum: type) -> str:
    """Return the rmw string of a policy value ('keep_last', 'reliable', ...)."""
    name = enum(value).name.lower()
    return _SYSTEM_DEFAULTS[kind] if name == 'system_default' else name


def _duration(value: Duration) -> tuple[int, int]:
    """Return (sec, nsec) as rosbag2 writes it; unspecified (0) and Infinite are infinite."""
    nanoseconds = value.nanoseconds
    if nanoseconds <= 0 or nanoseconds >= _INFINITE_SEC * 10 ** 9 + _INFINITE_NSEC:
        return _INFINITE_SEC, _INFINITE_NSEC
    return nanoseconds // 10 ** 9, nanoseconds % 10 ** 9


def offered_qos_yaml(profile: QoSProfile | str) -> str:
    """Return rosbag2 Jazzy's offered_qos_profiles YAML for one publisher with this profile.

    This is the string rosbag2 (metadata version 9) stores in metadata.yaml and in the MCAP
    channel metadata 'offered_qos_profiles': a YAML list of one profile, enums as rmw strings,
    durations as sec/nsec, in yaml-cpp's layout (no trailing newline). A topic name may be
    given instead of a profile.
    """
    if isinstance(profile, str):
        profile = qos_for(profile)
    lines = [
        f'- history: {_policy("history", profile.history, HistoryPolicy)}',
        f'  depth: {int(profile.depth)}',
        f'  reliability: {_policy("reliability", profile.reliability, ReliabilityPolicy)}',
        f'  durability: {_policy("durability", profile.durability, DurabilityPolicy)}',
    ]
    for name, value in (('deadline', profile.deadline), ('lifespan', profile.lifespan)):
        sec, nsec = _duration(value)
        lines += [f'  {name}:', f'    sec: {sec}', f'    nsec: {nsec}']
    lines.append(f'  liveliness: {_policy("liveliness", profile.liveliness, LivelinessPolicy)}')
    sec, nsec = _duration(profile.liveliness_lease_duration)
    lines += ['  liveliness_lease_duration:', f'    sec: {sec}', f'    nsec: {nsec}']
    avoid = 'true' if profile.avoid_ros_namespace_conventions else 'false'
    lines.append(f'  avoid_ros_namespace_conventions: {avoid}')
    return '\n'.join(lines)
