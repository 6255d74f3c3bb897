"""ROS 2 message types by name: their ``.msg`` dependency text, type hashes and generated classes.

:func:`message_definition` builds the "full dependency text" ``rosbag2_storage_mcap`` stores as an MCAP
schema: the type's ``.msg`` followed, for each nested type, recursively and once each, by a line of 80
``=``, a line ``MSG: pkg/Type`` and that type's ``.msg``.  :func:`type_description_hash` reads the
``RIHS01_...`` hash from the generated type description (.json).  Both read the ament share directories
and need no rclpy; :func:`load_message_class` imports the generated Python class.
"""
from __future__ import annotations

import importlib
import json
import os
import re
import sys
from typing import Any, List, Optional, Tuple

from .bag_format import BagError

SEPARATOR = '=' * 80 + '\n'
MAX_DEPENDENCY_DEPTH = 50

_TYPE_NAME_RE = re.compile(r'^([A-Za-z][A-Za-z0-9_]*)/(?:(msg|srv)/)?([A-Za-z][A-Za-z0-9_]*)$')
_MSG_FIELD_TYPE_RE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_PRIMITIVE_TYPES = frozenset({
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'})


def _share_dirs() -> List[str]:
    """Share directories of the ament prefixes, AMENT_PREFIX_PATH first, then sys.prefix."""
    prefixes = [p for p in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    dirs = []
    for prefix in prefixes:
        share = os.path.join(prefix, 'share')
        if share not in dirs:
            dirs.append(share)
    return dirs


def _split_type_name(type_name: str) -> Tuple[str, str, str]:
    """``pkg/Type`` or ``pkg/msg/Type`` -> (pkg, 'msg', Type)."""
    match = _TYPE_NAME_RE.match(type_name)
    if not match:
        raise BagError(f'message type name {type_name!r} is not of the form pkg/msg/Type')
    return match.group(1), match.group(2) or 'msg', match.group(3)


def _interface_file(type_name: str, extension: str) -> Optional[str]:
    package, namespace, name = _split_type_name(type_name)
    for share in _share_dirs():
        path = os.path.join(share, package, namespace, name + extension)
        if os.path.isfile(path):
            return path
    return None


def _msg_dependencies(text: str, package: str) -> List[str]:
    """Nested type names used by the fields of a .msg text, sorted like rosbag2 does."""
    deps = set()
    for match in _MSG_FIELD_TYPE_RE.finditer(text):
        field_type = match.group(1)
        if field_type in _PRIMITIVE_TYPES:
            continue
        deps.add(field_type if '/' in field_type else f'{package}/{field_type}')
    return sorted(deps)


def _read_msg_file(type_name: str) -> str:
    path = _interface_file(type_name, '.msg')
    if path is None:
        raise BagError(f'no .msg definition found for {type_name} under {", ".join(_share_dirs())}')
    with open(path, encoding='utf-8') as f:
        return f.read()


def message_definition(type_name: str) -> str:
    """Full ros2msg dependency text of a message type, as rosbag2_storage_mcap builds it."""
    seen = set()

    def expand(name: str, depth: int) -> str:
        if depth <= 0:
            raise BagError(f'nested type depth exceeds {MAX_DEPENDENCY_DEPTH} in {type_name}')
        text = _read_msg_file(name)
        result = text
        for dep in _msg_dependencies(text, _split_type_name(name)[0]):
            if dep not in seen:
                seen.add(dep)
                result += '\n' + SEPARATOR + 'MSG: ' + dep + '\n' + expand(dep, depth - 1)
        return result

    return expand(type_name, MAX_DEPENDENCY_DEPTH)


def type_description_hash(type_name: str) -> str:
    """``RIHS01_...`` hash of a type from its generated type description (.json), or ''."""
    try:
        path = _interface_file(type_name, '.json')
        package, namespace, name = _split_type_name(type_name)
    except BagError:
        return ''
    if path is None:
        return ''
    try:
        with open(path, encoding='utf-8') as f:
            hashes = json.load(f).get('type_hashes', [])
    except (OSError, ValueError, AttributeError):
        return ''
    full_name = f'{package}/{namespace}/{name}'
    for entry in hashes:
        if isinstance(entry, dict) and entry.get('type_name') == full_name:
            return str(entry.get('hash_string', ''))
    return ''


def full_type_name(type_name: str) -> str:
    """``pkg/Type`` or ``pkg/msg/Type`` -> ``pkg/msg/Type`` (BagError for another form)."""
    package, namespace, name = _split_type_name(type_name)
    return f'{package}/{namespace}/{name}'


def load_message_class(type_name: str) -> Any:
    """``geometry_msgs/msg/Pose2D`` -> the generated Python class (BagError if missing)."""
    package, namespace, name = _split_type_name(type_name)
    try:
        return getattr(importlib.import_module(f'{package}.{namespace}'), name)
    except (ImportError, AttributeError) as err:
        raise BagError(f'cannot load message type {type_name}: {err}') from None
