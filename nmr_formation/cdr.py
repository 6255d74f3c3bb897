"""A few fields of serialized messages, read in place instead of building the message.

The recorder's view, the live view, the lockstep clock and the analysis read a handful of numbers out of
every odometry sample, command and error they see; rclpy's `deserialize_message` builds the whole message
(covariances, strings) for that, ~30-60 us a message against ~2 us here.  The messages are plain CDR
(XCDR1, what rmw_fastrtps writes): a 4-byte encapsulation header, then the data, each primitive aligned to
its own size counted from the start of the data, a string as a uint32 length (with its NUL) and its bytes.
`std_msgs/Header` is stamp (int32 sec, uint32 nanosec) then frame_id.

`read(type_name, cdr)` gives `(stamp_ns or None, values)` for the fixed-layout types in `READERS` (the same
values, bit for bit, as the analysis extracts from a deserialized message: test/test_cdr.py), or None when
the encapsulation is not plain CDR, for the caller to deserialize.  A buffer shorter than what it declares
raises struct.error.  No ROS import.
"""
from __future__ import annotations

import struct

from .core.alignment import yaw_of
from .interfaces import T_ODOM, T_POSE2D, T_TWIST, T_TWIST_ST, T_VEC

PLAIN_CDR = {b'\x00\x00': '>', b'\x00\x01': '<'}     # encapsulation id -> struct byte order


def header_stamp_ns(cdr: bytes) -> int:
    """The header stamp [ns] of a serialized Header-first message (TwistStamped, Odometry, ...)."""
    little = cdr[1] == 1
    sec, nsec = struct.unpack_from('<iI' if little else '>iI', cdr, 4)
    return sec * 1_000_000_000 + nsec


def _align(at: int, size: int) -> int:
    return (at + size - 1) // size * size


def _header(o: str, cdr: bytes) -> tuple[int, int]:
    """(stamp_ns, offset in the data just after the Header)."""
    sec, nsec, n = struct.unpack_from(o + 'iII', cdr, 4)
    return sec * 1_000_000_000 + nsec, 12 + n


def odometry(o: str, cdr: bytes):
    """nav_msgs/Odometry -> (stamp, (x, y, heading, v, w)): pose.pose and twist.twist's linear.x, angular.z."""
    stamp, at = _header(o, cdr)
    at = _align(at, 4)                                   # child_frame_id
    (n,) = struct.unpack_from(o + 'I', cdr, 4 + at)
    at = _align(at + 4 + n, 8)                           # pose.pose.position, .orientation
    x, y, _z, qx, qy, qz, qw = struct.unpack_from(o + '7d', cdr, 4 + at)
    v, _vy, _vz, _wx, _wy, w = struct.unpack_from(o + '6d', cdr, 4 + at + 56 + 36 * 8)   # after the covariance
    return stamp, (x, y, yaw_of(qx, qy, qz, qw), v, w)


def twist_stamped(o: str, cdr: bytes):
    stamp, at = _header(o, cdr)
    v, _vy, _vz, _wx, _wy, w = struct.unpack_from(o + '6d', cdr, 4 + _align(at, 8))
    return stamp, (v, w)


def vector3_stamped(o: str, cdr: bytes):
    stamp, at = _header(o, cdr)
    return stamp, struct.unpack_from(o + '3d', cdr, 4 + _align(at, 8))


def pose2d(o: str, cdr: bytes):
    return None, struct.unpack_from(o + '3d', cdr, 4)


def twist(o: str, cdr: bytes):
    v, _vy, _vz, _wx, _wy, w = struct.unpack_from(o + '6d', cdr, 4)
    return None, (v, w)


READERS = {T_ODOM: odometry, T_TWIST_ST: twist_stamped, T_VEC: vector3_stamped, T_POSE2D: pose2d, T_TWIST: twist}


def read(type_name: str, cdr: bytes):
    """(stamp_ns or None, values) of a message of a type in READERS; None if it is not plain CDR."""
    o = PLAIN_CDR.get(bytes(cdr[:2]))
    return None if o is None else READERS[type_name](o, cdr)
