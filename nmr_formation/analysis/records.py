"""Reading a recording: one pass over the bag into per-topic records of what the analysis uses.

`read_topics(path, notes)` goes through `nmr_formation.bag.open_bag` and keeps, per topic, the message count, the first and last log time, and for the types in EXTRACTORS each
message's log time, header stamp (None for unstamped types) and extracted row; for every stamped type also
the latency (log time - header stamp).  The fixed-layout types (`nmr_formation.cdr.READERS`: odometry, poses,
commands, errors) and the header stamps are read in place from the CDR bytes; the rest (diagnostics, strings)
is deserialized by rclpy.  Anything unreadable raises `AnalysisError` with one line.
"""
from __future__ import annotations

import struct
from typing import Any, Dict, List, Optional

from ..bag import BagError, load_message_class, open_bag
from ..cdr import PLAIN_CDR, READERS as RAW_READERS, header_stamp_ns, read as read_cdr

from ..interfaces import T_DIAG, T_HEADER, T_ODOM, T_POSE2D, T_STRING, T_TWIST, T_TWIST_ST, T_VEC  # noqa: F401
from ..interfaces import REFERENCE_POSE
from ..core.alignment import yaw_of


class AnalysisError(Exception):
    """A recording cannot be analysed (or replayed); str() is one human-readable line."""


# ------------------------------------------------------------------------------------------- reading

def stamp_ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _yaw(q) -> float:
    return yaw_of(q.x, q.y, q.z, q.w)


def _x_odom(m):
    p, tw = m.pose.pose, m.twist.twist
    return stamp_ns(m.header.stamp), (p.position.x, p.position.y, _yaw(p.orientation), tw.linear.x, tw.angular.z)


def _x_pose2d(m):
    return None, (m.x, m.y, m.theta)


def _x_twist(m):
    return None, (m.linear.x, m.angular.z)


def _x_twist_st(m):
    return stamp_ns(m.header.stamp), (m.twist.linear.x, m.twist.angular.z)


def _x_vec(m):
    return stamp_ns(m.header.stamp), (m.vector.x, m.vector.y, m.vector.z)


def _level(value) -> int:
    if isinstance(value, (bytes, bytearray)):
        return value[0] if value else 0
    return int(value)


def _x_diag(m):
    statuses = [{'name': s.name, 'hardware_id': s.hardware_id, 'level': _level(s.level), 'message': s.message,
                 'values': {kv.key: kv.value for kv in s.values}} for s in m.status]
    return stamp_ns(m.header.stamp), statuses


def _x_string(m):
    return None, m.data


def _x_header(m):
    return None, (stamp_ns(m.stamp), m.frame_id)


EXTRACTORS = {T_ODOM: _x_odom, T_POSE2D: _x_pose2d, T_TWIST: _x_twist, T_TWIST_ST: _x_twist_st,
              T_VEC: _x_vec, T_DIAG: _x_diag, T_STRING: _x_string, T_HEADER: _x_header}


class TopicRecord:
    """What one pass over the bag collected for a topic."""

    def __init__(self, type_name: str):
        self.type = type_name
        self.count = 0
        self.first_log: Optional[int] = None
        self.last_log: Optional[int] = None
        self.log: List[int] = []           # log time of each extracted row
        self.stamp: List[Optional[int]] = []
        self.rows: List[Any] = []
        self.latency_ns: List[int] = []


def first_line(err: Exception) -> str:
    return str(err).splitlines()[0] if str(err) else type(err).__name__


def read_topics(path: str, notes: List[str]):
    """One pass over the bag: read what the analysis uses (and every stamped type's stamp, for latency).
    Returns ({topic: TopicRecord}, the bag's BagStatus)."""
    from rclpy.serialization import deserialize_message
    topics: Dict[str, TopicRecord] = {}
    classes: Dict[str, Any] = {}
    wanted: Dict[str, bool] = {}
    header_first: Dict[str, bool] = {}     # type -> its first field is a std_msgs/Header (stamp read in place)

    def plan(topic: str, type_name: str) -> bool:
        """Load the class; deserialize when there is an extractor or a header (latency)."""
        if type_name not in classes:
            try:
                classes[type_name] = load_message_class(type_name)
            except BagError:
                classes[type_name] = None
                notes.append(f'message type {type_name} is not installed: {topic} only counted')
        cls = classes[type_name]
        if cls is None:
            return False
        if type_name == T_POSE2D:               # measured poses: odom has the ground truth
            return topic.endswith('/' + REFERENCE_POSE)
        if type_name in EXTRACTORS:
            return True
        try:
            fields = cls.get_fields_and_field_types()
        except Exception:  # noqa: BLE001 - a generated class without the usual API
            return False
        header_first[type_name] = next(iter(fields.items()), None) == ('header', 'std_msgs/Header')
        return 'header' in fields

    try:
        bag = open_bag(path)
        for m in bag.messages(raw=True):
            tp = topics.get(m.topic)
            if tp is None:
                tp = topics[m.topic] = TopicRecord(m.type_name)
                wanted[m.topic] = plan(m.topic, m.type_name)
            tp.count += 1
            tp.first_log = m.log_time_ns if tp.first_log is None else tp.first_log
            tp.last_log = m.log_time_ns
            if not wanted[m.topic]:
                continue
            extract = EXTRACTORS.get(m.type_name)
            try:
                got = read_cdr(m.type_name, m.msg) if m.type_name in RAW_READERS else None
                if got is not None:
                    stamp, row = got
                elif extract is None and header_first[m.type_name] and bytes(m.msg[:2]) in PLAIN_CDR:
                    stamp, row = header_stamp_ns(m.msg), None
                else:
                    msg = deserialize_message(m.msg, classes[m.type_name])
                    stamp, row = extract(msg) if extract is not None else (stamp_ns(msg.header.stamp), None)
            except Exception as err:  # noqa: BLE001 - rclpy raises several types, a short buffer struct.error
                raise AnalysisError(f'{path}: cannot deserialize a {m.type_name} message on {m.topic} '
                                    f'({first_line(err)})') from None
            if stamp is not None:
                tp.latency_ns.append(m.log_time_ns - stamp)
            if extract is not None:
                tp.log.append(m.log_time_ns)
                tp.stamp.append(stamp)
                tp.rows.append(row)
    except BagError as err:
        raise AnalysisError(first_line(err)) from None
    except (OSError, ValueError, struct.error, EOFError) as err:
        raise AnalysisError(f'{path}: cannot read the bag ({first_line(err)})') from None
    if not topics:
        cut = '' if bag.status.intact else ': ' + '; '.join(bag.status.problems)
        raise AnalysisError(f'{path}: no messages in the bag (empty, or truncated before the first complete '
                            f'chunk){cut}')
    return topics, bag.status

