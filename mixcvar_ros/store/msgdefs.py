"""Full ``ros2msg`` schema text of a message type, built the way rosbag2's MCAP plugin does.

rosbag2 stores, for each type, the type's ``.msg`` text followed by every type it depends on
(depth-first, each once, dependencies of one file in sorted order), each preceded by a line of
80 ``=`` and ``MSG: pkg/Type``. The ``.msg`` files are looked up in ``<prefix>/share/<pkg>/msg``
for each prefix of ``AMENT_PREFIX_PATH`` and then the running Python's prefix (where the ROS
wheels put them). No rclpy needed.
"""

from __future__ import annotations

import json
import os
import re
import sys
from functools import lru_cache
from pathlib import Path
from typing import Sequence

from .errors import DefinitionNotFoundError

SEPARATOR = '=' * 80 + '\n'

# Same patterns as rosbag2_storage_mcap's message_definition_cache.
_TYPE_NAME = re.compile(r'^([a-zA-Z][a-zA-Z0-9_]*)/((?:msg|srv)/)?([a-zA-Z][a-zA-Z0-9_]*)$')
_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_PRIMITIVES = frozenset((
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'))


def split_type_name(type_name: str) -> tuple[str, str, str]:
    """Split ``pkg/msg/Type`` or ``pkg/Type`` into (package, namespace, type)."""
    match = _TYPE_NAME.match(type_name)
    if match is None:
        raise DefinitionNotFoundError(
            type_name, 'not a message type name (expected pkg/msg/Type or pkg/Type)')
    return match.group(1), (match.group(2) or 'msg/').rstrip('/'), match.group(3)


def normalize_type_name(type_name: str) -> str:
    """Return the ``pkg/msg/Type`` spelling of a type name."""
    package, namespace, name = split_type_name(type_name)
    return f'{package}/{namespace}/{name}'


def search_prefixes() -> list[Path]:
    """Install prefixes searched for ``share/<pkg>``: AMENT_PREFIX_PATH, then sys.prefix."""
    prefixes = [Path(p) for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    for extra in (sys.prefix, sys.base_prefix):
        if Path(extra) not in prefixes:
            prefixes.append(Path(extra))
    return prefixes


def _find_file(type_name: str, suffix: str, prefixes: Sequence[Path] | None) -> Path | None:
    package, namespace, name = split_type_name(type_name)
    for prefix in (search_prefixes() if prefixes is None else prefixes):
        candidate = Path(prefix) / 'share' / package / namespace / f'{name}{suffix}'
        if candidate.is_file():
            return candidate
    return None


def find_msg_file(type_name: str, prefixes: Sequence[Path] | None = None) -> Path:
    """Path of a type's ``.msg`` file; DefinitionNotFoundError names where it looked."""
    found = _find_file(type_name, '.msg', prefixes)
    if found is None:
        package, namespace, name = split_type_name(type_name)
        where = ', '.join(str(p) for p in (search_prefixes() if prefixes is None else prefixes))
        raise DefinitionNotFoundError(
            type_name, f'no share/{package}/{namespace}/{name}.msg under any of: {where} '
            '(install the package, or set AMENT_PREFIX_PATH)')
    return found


def msg_dependencies(text: str, package: str) -> list[str]:
    """Non-primitive field types of one ``.msg`` text, sorted, as rosbag2 spells them."""
    found: set[str] = set()
    for match in _FIELD_TYPE.finditer(text):
        field_type = match.group(1)
        if field_type in _PRIMITIVES:
            continue
        found.add(field_type if '/' in field_type else f'{package}/{field_type}')
    return sorted(found)


def _full_definition(type_name: str, prefixes: Sequence[Path] | None) -> str:
    seen: set[str] = set()

    def append(name: str, depth: int) -> str:
        if depth <= 0:
            raise DefinitionNotFoundError(type_name, 'dependency chain deeper than 50 types')
        text = find_msg_file(name, prefixes).read_text(encoding='utf-8')
        result = text
        for dep in msg_dependencies(text, split_type_name(name)[0]):
            if dep not in seen:
                seen.add(dep)
                try:
                    body = append(dep, depth - 1)
                except DefinitionNotFoundError as err:
                    raise DefinitionNotFoundError(
                        type_name, f'dependency {dep}: {err.problem}') from None
                result += '\n' + SEPARATOR + f'MSG: {dep}\n' + body
        return result

    return append(type_name, 50)


@lru_cache(maxsize=256)
def _cached_definition(type_name: str) -> str:
    return _full_definition(type_name, None)


def full_definition(type_name: str, prefixes: Sequence[Path] | None = None) -> str:
    """Return the concatenated ``ros2msg`` definition rosbag2 writes into an MCAP schema."""
    if prefixes is None:
        return _cached_definition(type_name)
    return _full_definition(type_name, prefixes)


def type_description_hash(type_name: str, prefixes: Sequence[Path] | None = None) -> str:
    """Return the type's RIHS01 hash from its rosidl-generated ``.json`` ('' if none).

    rosbag2 (Iron and later) records it as ``type_description_hash`` in metadata.yaml and
    ``topic_type_hash`` in the channel metadata.
    """
    found = _find_file(type_name, '.json', prefixes)
    if found is None:
        return ''
    try:
        hashes = json.loads(found.read_text(encoding='utf-8')).get('type_hashes', [])
    except (OSError, ValueError):
        return ''
    wanted = normalize_type_name(type_name)
    for entry in hashes:
        if entry.get('type_name') == wanted:
            return str(entry.get('hash_string', ''))
    return ''
