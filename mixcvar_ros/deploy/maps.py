"""Observation and action maps: standard ROS messages to the policy's input, its action out.

An observation map lists sources (a topic and its type) and, in the policy's order, one entry
per observation value, `<source>:<field>`, with an affine scale (value = scale * raw + offset).
Fields by type: JointState `<joint>.position|velocity|effort` (joint names, never indices);
Odometry `pose.pose.position.x`, `pose.pose.orientation.yaw`, `twist.twist.linear.x`, ...;
PoseStamped `pose.position.z`, `pose.orientation.roll`, ...; TwistStamped `twist.angular.z`, ...;
Float64MultiArray `data[i]`. Orientation also offers roll/pitch/yaw (ZYX) of its quaternion. An
action map picks the policy's actions by name, in the command's order, with scale and offset,
after clipping them to the action box. Messages are read by their fields (no rclpy import).
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from mixcvar_ros.core.errors import CoreInputError
from mixcvar_ros.deploy.policy import Layout

JOINT_STATE = 'sensor_msgs/JointState'
ODOMETRY = 'nav_msgs/Odometry'
POSE = 'geometry_msgs/PoseStamped'
TWIST_STAMPED = 'geometry_msgs/TwistStamped'
ARRAY = 'std_msgs/Float64MultiArray'
SOURCE_TYPES = (JOINT_STATE, ODOMETRY, POSE, TWIST_STAMPED, ARRAY)
TWIST = 'geometry_msgs/Twist'
COMMAND_TYPES = (ARRAY, TWIST)

JOINT_ATTRIBUTES = ('position', 'velocity', 'effort')
# The numeric paths of each type (orientation adds roll, pitch, yaw below).
_XYZ = ('x', 'y', 'z')
_PATHS = {
    ODOMETRY: ([f'pose.pose.position.{a}' for a in _XYZ]
               + [f'pose.pose.orientation.{a}' for a in 'xyzw']
               + [f'twist.twist.{p}.{a}' for p in ('linear', 'angular') for a in _XYZ]),
    POSE: ([f'pose.position.{a}' for a in _XYZ] + [f'pose.orientation.{a}' for a in 'xyzw']),
    TWIST_STAMPED: [f'twist.{p}.{a}' for p in ('linear', 'angular') for a in _XYZ],
}
TWIST_FIELDS = tuple(f'{p}.{a}' for p in ('linear', 'angular') for a in _XYZ)
EULER = ('roll', 'pitch', 'yaw')
_INDEX = re.compile(r'data\[(\d+)\]')


class MapError(CoreInputError):
    """An observation or action map that cannot work with the policy; says what is wrong."""


@dataclass(frozen=True)
class Source:
    """One observation source: a topic of one of SOURCE_TYPES."""

    name: str
    topic: str
    type: str


@dataclass(frozen=True)
class Entry:
    """One observation value: `field` of `source`, then scale * value + offset."""

    source: str
    field: str
    scale: float = 1.0
    offset: float = 0.0

    @property
    def label(self) -> str:
        """Return the entry as written in the map, `source:field`."""
        return f'{self.source}:{self.field}'


def euler(x: float, y: float, z: float, w: float) -> tuple[float, float, float]:
    """Return roll, pitch, yaw (ZYX convention) of a quaternion."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def _getter(path: str) -> Callable[[object], float]:
    """Return a function reading a dotted numeric path of a message."""
    parts = path.split('.')

    def get(msg: object) -> float:
        for part in parts:
            msg = getattr(msg, part)
        return float(msg)
    return get


def _euler_getter(path: str, angle: str) -> Callable[[object], float]:
    """Return a function reading roll/pitch/yaw of the quaternion at a dotted path."""
    parts, index = path.split('.'), EULER.index(angle)

    def get(msg: object) -> float:
        for part in parts:
            msg = getattr(msg, part)
        return euler(msg.x, msg.y, msg.z, msg.w)[index]
    return get


class SourceReader:
    """Reads the map's fields of one source from its messages: values, or why it cannot.

    `read(msg)` returns (values in the entries' order, None) or (None, the fault); a fault names
    the source and what was wrong (a wrong-length JointState, an unknown or missing joint, a
    missing array index, a non-finite value).
    """

    def __init__(self, source: Source, fields: Sequence[str]):
        self.source = source
        self.fields = list(fields)
        self.width = len(self.fields)
        if source.type == JOINT_STATE:
            self.joints: list[tuple[str, str]] = []
            for field in self.fields:
                joint, _, attribute = field.rpartition('.')
                if not joint or attribute not in JOINT_ATTRIBUTES:
                    raise MapError(f'{source.name}:{field}: a JointState field is '
                                   f'<joint name>.position|velocity|effort')
                self.joints.append((joint, attribute))
            self.wanted = set(j for j, _ in self.joints)
            self._names: tuple[str, ...] | None = None   # the last message's names...
            self._index: list[int] = []                  # ...and where each entry's joint is
        elif source.type == ARRAY:
            self.indices = []
            for field in self.fields:
                match = _INDEX.fullmatch(field)
                if not match:
                    raise MapError(f'{source.name}:{field}: a Float64MultiArray field is '
                                   f'data[<index>]')
                self.indices.append(int(match.group(1)))
            self.need = max(self.indices, default=-1) + 1
        else:
            self.getters = [self._path_getter(field) for field in self.fields]

    def _path_getter(self, field: str) -> Callable[[object], float]:
        paths = _PATHS[self.source.type]
        if field in paths:
            return _getter(field)
        head, _, angle = field.rpartition('.')
        if angle in EULER and f'{head}.w' in paths:
            return _euler_getter(head, angle)
        orientation = [p.rpartition('.')[0] for p in paths if p.endswith('orientation.w')]
        extra = [f'{o}.{a}' for o in orientation for a in EULER]
        raise MapError(f'{self.source.name}:{field}: {self.source.type} has no field {field!r} '
                       f'(it has {", ".join(paths + extra)})')

    def read(self, msg: object) -> tuple[np.ndarray | None, str | None]:
        """Return (values, None) for a usable message, (None, fault) for one that is not."""
        name = self.source.name
        try:
            if self.source.type == JOINT_STATE:
                values, fault = self._read_joints(msg)
            elif self.source.type == ARRAY:
                data = np.frombuffer(msg.data, dtype=np.float64) if msg.data else np.zeros(0)
                if len(data) < self.need:
                    return None, (f'{name}: Float64MultiArray has {len(data)} values, the map '
                                  f'reads data[{self.need - 1}]')
                values, fault = data[self.indices].astype(np.float64), None
            else:
                values, fault = np.array([get(msg) for get in self.getters]), None
        except (AttributeError, TypeError, ValueError) as exc:   # a message not as typed
            return None, f'{name}: unreadable message ({exc})'
        if fault is not None:
            return None, fault
        bad = np.flatnonzero(~np.isfinite(values))
        if bad.size:
            return None, f'{name}: non-finite value of {name}:{self.fields[int(bad[0])]}'
        return values, None

    def _read_joints(self, msg: object) -> tuple[np.ndarray | None, str | None]:
        name = self.source.name
        names = tuple(msg.name)
        arrays = {a: getattr(msg, a) for a in JOINT_ATTRIBUTES}
        for attribute, array in arrays.items():
            if len(array) not in (0, len(names)):
                return None, (f'{name}: wrong-length JointState ({attribute} has {len(array)} '
                              f'values for {len(names)} names)')
        if names != self._names:
            index = {joint: i for i, joint in enumerate(names)}
            if len(index) != len(names):
                return None, f'{name}: JointState names a joint twice ({", ".join(names)})'
            missing = [j for j in sorted(self.wanted) if j not in index]
            if missing:
                unknown = [j for j in names if j not in self.wanted]
                if unknown:
                    return None, (f'{name}: unknown joint {unknown[0]!r} in the JointState '
                                  f'(missing joints: {", ".join(missing)})')
                return None, f'{name}: JointState is missing joints {", ".join(missing)}'
            self._names, self._index = names, [index[j] for j, _ in self.joints]
        values = np.empty(self.width)
        for i, ((joint, attribute), row) in enumerate(zip(self.joints, self._index)):
            array = arrays[attribute]
            if not len(array):
                return None, f'{name}: JointState has no {attribute} values ({joint})'
            values[i] = array[row]
        return values, None


class ObservationMap:
    """The observation map of a params file: sources and, in the policy's order, entries."""

    def __init__(self, sources: Sequence[Source], entries: Sequence[Entry]):
        self.sources = {s.name: s for s in sources}
        if len(self.sources) != len(sources):
            raise MapError('observation.sources names a source twice')
        if not entries:
            raise MapError('observation.fields is empty: list the policy\'s inputs as '
                           '<source>:<field>')
        for s in sources:
            if s.type not in SOURCE_TYPES:
                raise MapError(f'observation.{s.name}.type is {s.type!r}; it must be one of '
                               f'{", ".join(SOURCE_TYPES)}')
            if not s.topic:
                raise MapError(f'observation.{s.name}.topic is empty')
        self.entries = list(entries)
        for e in self.entries:
            if e.source not in self.sources:
                raise MapError(f'observation entry {e.label!r}: no source {e.source!r} (the '
                               f'sources are {", ".join(self.sources) or "none"})')
            if not (math.isfinite(e.scale) and math.isfinite(e.offset)):
                raise MapError(f'observation entry {e.label!r}: scale and offset must be finite')
        unused = [n for n in self.sources if not any(e.source == n for e in self.entries)]
        if unused:
            raise MapError(f'observation source {unused[0]!r} has no entry in '
                           f'observation.fields')
        self.readers = {n: SourceReader(s, [e.field for e in self.entries if e.source == n])
                        for n, s in self.sources.items()}
        self.positions = {n: np.array([i for i, e in enumerate(self.entries) if e.source == n])
                          for n in self.sources}
        self.scale = np.array([e.scale for e in self.entries])
        self.offset = np.array([e.offset for e in self.entries])

    @classmethod
    def from_params(cls, sources: Mapping[str, tuple[str, str]], fields: Sequence[str],
                    scale: Sequence[float] = (), offset: Sequence[float] = ()) -> ObservationMap:
        """Build the map from parameter values: {name: (topic, type)} and the entry lists."""
        for name, values in (('scale', scale), ('offset', offset)):
            if len(values) not in (0, len(fields)):
                raise MapError(f'observation.{name} has {len(values)} values for '
                               f'{len(fields)} fields (give one per field, or none)')
        entries = []
        for i, text in enumerate(fields):
            source, sep, field = text.partition(':')
            if not sep or not source or not field:
                raise MapError(f'observation.fields[{i}] is {text!r}; write <source>:<field>')
            entries.append(Entry(source, field, float(scale[i]) if len(scale) else 1.0,
                                 float(offset[i]) if len(offset) else 0.0))
        return cls([Source(n, t, ty) for n, (t, ty) in sources.items()], entries)

    @property
    def size(self) -> int:
        """Return the number of observation values the map produces."""
        return len(self.entries)

    def check(self, layout: Layout) -> list[str]:
        """Refuse a map whose size is not the policy's; return notes on differing names.

        The error lists both sides, entry by entry, so the missing or extra one shows.
        """
        if self.size != layout.obs_size:
            rows = [f'  {i}: {layout.observation[i] if i < layout.obs_size else "(none)"} <- '
                    f'{self.entries[i].label if i < self.size else "(none)"}'
                    for i in range(max(self.size, layout.obs_size))]
            raise MapError(f'the observation map gives {self.size} values, the policy takes '
                           f'{layout.obs_size} (policy entry <- map entry):\n' + '\n'.join(rows))
        return [f'observation {i}: the policy was trained on {want!r}, the map reads '
                f'{e.label!r}' for i, (want, e) in enumerate(zip(layout.observation,
                                                                 self.entries))
                if not want.startswith('obs[') and e.field != want]

    def assemble(self, values: Mapping[str, np.ndarray]) -> np.ndarray:
        """Return the observation (float64, the policy's order) from every source's values."""
        obs = np.empty(self.size)
        for name, where in self.positions.items():
            obs[where] = values[name]
        return obs * self.scale + self.offset


class ActionMap:
    """The command a policy action becomes: chosen entries, scaled, clipped to the action box.

    A discrete policy's command is its action index, one value.
    """

    def __init__(self, layout: Layout, type: str = ARRAY, order: Sequence[str] = (),
                 scale: Sequence[float] = (), offset: Sequence[float] = (),
                 fields: Sequence[str] = ()):
        if type not in COMMAND_TYPES:
            raise MapError(f'command.type is {type!r}; it must be one of '
                           f'{", ".join(COMMAND_TYPES)}')
        self.type, self.layout = type, layout
        names = list(layout.action)
        order = list(order) or names
        self.index = []
        for entry in order:
            if entry in names:
                self.index.append(names.index(entry))
            elif entry.isdigit() and int(entry) < len(names):
                self.index.append(int(entry))
            else:
                raise MapError(f'command.order names {entry!r}; the policy\'s actions are '
                               f'{", ".join(names)} (or their indices 0..{len(names) - 1})')
        for name, values in (('scale', scale), ('offset', offset)):
            if len(values) not in (0, len(order)):
                raise MapError(f'command.{name} has {len(values)} values for {len(order)} '
                               f'command entries (give one per entry, or none)')
        self.scale = np.array(scale, dtype=np.float64) if len(scale) else np.ones(len(order))
        self.offset = (np.array(offset, dtype=np.float64) if len(offset)
                       else np.zeros(len(order)))
        if not (np.all(np.isfinite(self.scale)) and np.all(np.isfinite(self.offset))):
            raise MapError('command.scale and command.offset must be finite')
        self.fields = list(fields)
        if type == TWIST:
            if len(self.fields) != len(order):
                raise MapError(f'command.fields must name a Twist field for each of the '
                               f'{len(order)} command entries ({", ".join(TWIST_FIELDS)})')
            bad = [f for f in self.fields if f not in TWIST_FIELDS]
            if bad or len(set(self.fields)) != len(self.fields):
                raise MapError(f'command.fields {self.fields}: each must be one of '
                               f'{", ".join(TWIST_FIELDS)}, once')
        self.low = None if layout.low is None else np.array(layout.low)
        self.high = None if layout.high is None else np.array(layout.high)

    @property
    def size(self) -> int:
        """Return the number of command values."""
        return len(self.index)

    def clip(self, action: np.ndarray) -> np.ndarray:
        """Return a policy action inside the action box (a discrete index inside 0..n-1)."""
        action = np.asarray(action, dtype=np.float64).reshape(self.layout.act_size)
        if self.layout.n_actions:
            return np.clip(np.rint(action), 0, self.layout.n_actions - 1)
        return action if self.low is None else np.clip(action, self.low, self.high)

    def command(self, action: np.ndarray) -> np.ndarray:
        """Return the command values of a policy action: clipped, reordered, scaled."""
        return self.clip(action)[self.index] * self.scale + self.offset

    def zero(self) -> np.ndarray:
        """Return the zero action in the box (clipped when 0 lies outside it)."""
        return self.clip(np.zeros(self.layout.act_size))
