"""nmr_formation.cdr reads the same numbers in place as deserializing and extracting does, bit for bit."""
from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from nmr_formation import cdr
from nmr_formation.analysis import records
from nmr_formation.interfaces import T_ODOM, T_POSE2D, T_TWIST, T_TWIST_ST, T_VEC

pytest.importorskip('rclpy')
from geometry_msgs.msg import Pose2D, Twist, TwistStamped, Vector3Stamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402

RNG = np.random.default_rng(3)


def _numbers(n):
    return [float(v) for v in RNG.normal(size=n) * 50]


def _stamp(msg):
    msg.header.stamp.sec, msg.header.stamp.nanosec = int(RNG.integers(-2**31, 2**31)), int(RNG.integers(0, 10**9))


def _odom(frame, child):
    m = Odometry()
    m.header.frame_id, m.child_frame_id = frame, child
    _stamp(m)
    p, q = m.pose.pose.position, m.pose.pose.orientation
    p.x, p.y, p.z = _numbers(3)
    yaw = float(RNG.uniform(-math.pi, math.pi))
    q.z, q.w = math.sin(yaw / 2), math.cos(yaw / 2)
    m.pose.covariance = _numbers(36)
    m.twist.covariance = _numbers(36)
    t = m.twist.twist
    t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z = _numbers(6)
    return m


def _twist_st(frame, _):
    m = TwistStamped()
    m.header.frame_id = frame
    _stamp(m)
    t = m.twist
    t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z = _numbers(6)
    return m


def _vec(frame, _):
    m = Vector3Stamped()
    m.header.frame_id = frame
    _stamp(m)
    m.vector.x, m.vector.y, m.vector.z = _numbers(3)
    return m


def _pose2d(*_):
    x, y, th = _numbers(3)
    return Pose2D(x=x, y=y, theta=th)


def _twist(*_):
    m = Twist()
    m.linear.x, m.linear.y, m.linear.z, m.angular.x, m.angular.y, m.angular.z = _numbers(6)
    return m


MAKERS = {T_ODOM: _odom, T_TWIST_ST: _twist_st, T_VEC: _vec, T_POSE2D: _pose2d, T_TWIST: _twist}


@pytest.mark.parametrize('type_name', sorted(MAKERS))
def test_read_in_place_equals_deserialize_and_extract(type_name):
    """Frame ids of every length modulo the 4- and 8-byte alignments, random values (NaN included)."""
    from rclpy.serialization import deserialize_message
    assert set(MAKERS) == set(cdr.READERS)
    extract = records.EXTRACTORS[type_name]
    for n in range(9):
        for m in range(9 if type_name == T_ODOM else 1):
            msg = MAKERS[type_name]('f' * n, 'c' * m)
            data = serialize_message(msg)
            got = cdr.read(type_name, data)
            want = extract(deserialize_message(data, type(msg)))
            assert got[0] == want[0] and tuple(got[1]) == tuple(want[1]), (n, m)
            if want[0] is not None:
                assert cdr.header_stamp_ns(data) == want[0]
    nan = _pose2d()
    nan.x = math.nan
    assert math.isnan(cdr.read(T_POSE2D, serialize_message(nan))[1][0])


def test_big_endian_and_other_encapsulations():
    """Plain CDR in either byte order is read; another encapsulation (XCDR2) is left to the caller."""
    data = b'\x00\x00\x00\x00' + struct.pack('>3d', 1.5, -2.0, 0.25)
    assert cdr.read(T_POSE2D, data) == (None, (1.5, -2.0, 0.25))
    assert cdr.read(T_POSE2D, b'\x00\x07\x00\x00' + struct.pack('<3d', 1.5, -2.0, 0.25)) is None


def test_short_buffer_raises():
    data = serialize_message(_odom('world', 'f1/base_link'))
    with pytest.raises(struct.error):
        cdr.read(T_ODOM, data[:100])

