"""rosbag2's offered_qos_profiles YAML, both ways, without rclpy (the store writes and reads it).

rosbag2 Jazzy (metadata version 9) keeps each topic's offered QoS as a YAML list of profiles:
enums as rmw strings (`keep_last`, `reliable`, `transient_local`, ...), durations as
`{sec, nsec}`, in yaml-cpp's layout (no trailing newline). `msg_schemas.qos` turns rclpy
profiles into this text (`offered_qos_yaml`) and the text back into one (`offered_qos`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import yaml

# rmw's RMW_DURATION_INFINITE, which is how rmw_fastrtps reports an unspecified duration.
INFINITE = {'sec': 9223372036, 'nsec': 854775807}
_INFINITE_NS = INFINITE['sec'] * 10 ** 9 + INFINITE['nsec']
# What rmw_fastrtps resolves SYSTEM_DEFAULT to (how the offer is reported to rosbag2).
SYSTEM_DEFAULTS = {'history': 'keep_last', 'reliability': 'reliable',
                   'durability': 'volatile', 'liveliness': 'automatic'}


class QosYamlError(ValueError):
    """Text that is not an offered_qos_profiles YAML list of QoS mappings (the text says why)."""


def _duration(value: Any) -> dict[str, int]:
    """Convert a QoS duration (mapping, nanoseconds, or None = infinite) to ``{sec, nsec}``."""
    if value is None:
        return dict(INFINITE)
    if isinstance(value, Mapping):
        return {'sec': int(value['sec']), 'nsec': int(value['nsec'])}
    nanoseconds = int(value)
    return {'sec': nanoseconds // 1_000_000_000, 'nsec': nanoseconds % 1_000_000_000}


def qos_profile_dict(*, history: str = 'keep_last', depth: int = 10,
                     reliability: str = 'reliable', durability: str = 'volatile',
                     deadline: Any = None, lifespan: Any = None, liveliness: str = 'automatic',
                     liveliness_lease_duration: Any = None,
                     avoid_ros_namespace_conventions: bool = False) -> dict[str, Any]:
    """One offered QoS profile in rosbag2's version-9 form (policy names, ``{sec, nsec}``)."""
    return {
        'history': history, 'depth': int(depth), 'reliability': reliability,
        'durability': durability, 'deadline': _duration(deadline),
        'lifespan': _duration(lifespan), 'liveliness': liveliness,
        'liveliness_lease_duration': _duration(liveliness_lease_duration),
        'avoid_ros_namespace_conventions': bool(avoid_ros_namespace_conventions),
    }


def profile_dict(profile: Any) -> dict[str, Any]:
    """Return the offered-profile mapping of an ``rclpy.qos.QoSProfile`` (duck-typed).

    As the DDS layer reports an offer (what rosbag2 records): unspecified (0) and infinite
    durations as infinite, ``system_default`` policies as rmw_fastrtps's defaults.
    """
    def policy(kind: str, value: Any) -> str:
        name = str(value.name).lower()
        return SYSTEM_DEFAULTS[kind] if name == 'system_default' else name

    def nanoseconds(duration: Any) -> int | None:
        value = int(duration.nanoseconds)
        return None if value <= 0 or value >= _INFINITE_NS else value

    return qos_profile_dict(
        history=policy('history', profile.history), depth=profile.depth,
        reliability=policy('reliability', profile.reliability),
        durability=policy('durability', profile.durability),
        deadline=nanoseconds(profile.deadline), lifespan=nanoseconds(profile.lifespan),
        liveliness=policy('liveliness', profile.liveliness),
        liveliness_lease_duration=nanoseconds(profile.liveliness_lease_duration),
        avoid_ros_namespace_conventions=profile.avoid_ros_namespace_conventions)


def qos_profiles_yaml(profiles: Sequence[Mapping[str, Any]]) -> str:
    """Dump a list of profile dicts as an ``offered_qos_profiles`` YAML string."""
    return yaml.safe_dump([dict(p) for p in profiles], sort_keys=False,
                          default_flow_style=False).strip()


def qos_profile_yaml(**policies: Any) -> str:
    """``offered_qos_profiles`` YAML for one publisher; keywords as in ``qos_profile_dict``."""
    return qos_profiles_yaml([qos_profile_dict(**policies)])


def parse_qos_yaml(text: str, what: str = 'offered_qos_profiles') -> list[dict[str, Any]]:
    """Return the profiles of an offered_qos_profiles YAML text ([] for an empty text).

    rosbag2 before metadata version 9 stored the list as a YAML string inside the YAML; that
    is unwrapped once. ``what`` names the text in the ``QosYamlError`` raised otherwise.
    """
    if not text.strip():
        return []
    try:
        loaded = yaml.safe_load(text)
        if isinstance(loaded, str):
            loaded = yaml.safe_load(loaded)
    except yaml.YAMLError as err:
        raise QosYamlError(f'{what} is not YAML: {err}') from None
    if not isinstance(loaded, list) or not all(isinstance(p, dict) for p in loaded):
        raise QosYamlError(f'{what} must be a YAML list of QoS mappings, got {text!r}')
    return loaded
