"""QoS profiles as rosbag2 Jazzy stores them: the ``offered_qos_profiles`` YAML, written and read.

The policy names are rclpy's own (``rclpy.qos.ReliabilityPolicy.BEST_EFFORT`` -> ``best_effort``, as rmw
spells them), so no table of names is kept here.  Writing profiles given with string policies needs no
rclpy (:data:`DEFAULT_QOS_PROFILES` is built at import: :mod:`nmr_formation.bag` and the analysis import
this module without rclpy); policies given as ints or enums, and :func:`qos_from_yaml`, import rclpy.
"""
from __future__ import annotations

import enum
from typing import Any, Iterable, List, Optional

import yaml

from .bag_format import INFINITE_NS


def _policy_name(value: Any, kind: str) -> str:
    """rmw's string for a QoS policy given as a name, an rclpy enum or an int; ``unknown`` for another int.

    ``kind`` names the rclpy enum: ``HistoryPolicy``, ``ReliabilityPolicy``, ...
    """
    if isinstance(value, str):
        return value.lower()
    if not isinstance(value, enum.Enum):
        import rclpy.qos
        try:
            value = getattr(rclpy.qos, kind)(int(value))
        except ValueError:
            return 'unknown'
    return value.name.lower()


def _policy_value(value: Any, kind: str) -> Optional[int]:
    """The int of a policy read from the YAML (a name, or an int as older distributions wrote); None when it
    is missing, unknown or not a policy."""
    if isinstance(value, bool):
        return None
    if isinstance(value, int):
        return value
    if isinstance(value, str):
        import rclpy.qos
        member = getattr(rclpy.qos, kind).__members__.get(value.strip().upper())
        return None if member is None or member.name == 'UNKNOWN' else int(member)
    return None


def _duration_lines(key: str, value: Any) -> List[str]:
    """YAML lines for a duration given in ns (int) or as an object with ``nanoseconds``."""
    ns = getattr(value, 'nanoseconds', value)
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return [f'  {key}:', f'    sec: {sec}', f'    nsec: {nsec}']


def _profile_field(profile: Any, name: str, default: Any) -> Any:
    if isinstance(profile, dict):
        return profile.get(name, default)
    return getattr(profile, name, default)


def qos_profiles_yaml(profiles: Iterable[Any]) -> str:
    """Serialise QoS profiles the way rosbag2 Jazzy stores ``offered_qos_profiles``.

    Each profile is an ``rclpy.qos.QoSProfile`` or a dict with the same field names
    (policies as rmw names, ints or enums; durations as ns or ``Duration``).  The text
    matches yaml-cpp's output for rosbag2's vector of QoS (metadata version 9).
    """
    blocks = []
    for p in profiles:
        field = lambda name, default: _profile_field(p, name, default)  # noqa: E731
        lines = [
            f'- history: {_policy_name(field("history", "keep_last"), "HistoryPolicy")}',
            f'  depth: {int(field("depth", 10))}',
            f'  reliability: {_policy_name(field("reliability", "reliable"), "ReliabilityPolicy")}',
            f'  durability: {_policy_name(field("durability", "volatile"), "DurabilityPolicy")}',
            *_duration_lines('deadline', field('deadline', INFINITE_NS)),
            *_duration_lines('lifespan', field('lifespan', INFINITE_NS)),
            f'  liveliness: {_policy_name(field("liveliness", "automatic"), "LivelinessPolicy")}',
            *_duration_lines('liveliness_lease_duration',
                             field('liveliness_lease_duration', INFINITE_NS)),
            '  avoid_ros_namespace_conventions: '
            + ('true' if field('avoid_ros_namespace_conventions', False) else 'false'),
        ]
        blocks.append('\n'.join(lines))
    return '\n'.join(blocks) if blocks else '[]'


DEFAULT_QOS_PROFILES = qos_profiles_yaml([{
    'history': 'keep_last', 'depth': 10, 'reliability': 'reliable', 'durability': 'volatile'}])


def qos_from_yaml(text: str):
    """An rclpy QoSProfile from rosbag2's offered_qos_profiles YAML (merged over all publishers)."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    default = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
    try:
        profiles = yaml.safe_load(text) if text else None
    except yaml.YAMLError:
        return default
    if not isinstance(profiles, list) or not profiles or not all(isinstance(p, dict) for p in profiles):
        return default
    reliability = [_policy_value(p.get('reliability'), 'ReliabilityPolicy') for p in profiles]
    durability = [_policy_value(p.get('durability'), 'DurabilityPolicy') for p in profiles]
    history = [_policy_value(p.get('history'), 'HistoryPolicy') for p in profiles]
    depths = [p.get('depth') for p in profiles
              if isinstance(p.get('depth'), int) and not isinstance(p.get('depth'), bool)]
    # A reliable / transient_local publisher matches every subscriber a weaker one would.
    reliable = (ReliabilityPolicy.RELIABLE, ReliabilityPolicy.SYSTEM_DEFAULT, ReliabilityPolicy.BEST_AVAILABLE,
                None)
    rel = ReliabilityPolicy.RELIABLE if any(r in reliable for r in reliability) else ReliabilityPolicy.BEST_EFFORT
    dur = (DurabilityPolicy.TRANSIENT_LOCAL if any(d == DurabilityPolicy.TRANSIENT_LOCAL for d in durability)
           else DurabilityPolicy.VOLATILE)
    history_policy = (HistoryPolicy.KEEP_ALL if all(h == HistoryPolicy.KEEP_ALL for h in history)
                      else HistoryPolicy.KEEP_LAST)
    depth = max([d for d in depths if d > 0] or [10])
    return QoSProfile(history=history_policy, depth=depth, reliability=rel, durability=dur)


__all__ = ['DEFAULT_QOS_PROFILES', 'qos_from_yaml', 'qos_profiles_yaml']
