"""What a node does with one input message, in ROS terms: checks, conversions, dating, `Input`.

The maths behind it (moving a pose in time, the sample grid, misdating, quaternion and yaw) is
`nmr_formation.core.alignment`; the freshness rule is `nmr_formation.core.watchdog`.  Here are only the
conversions between those plain numbers and the messages, `Time`s and message infos of rclpy.

* `Input`: the latest value of one input with its receive time (freshness watchdogs) and its measurement
  time (header stamp, or for stampless Pose2D the DDS publish time: `measurement_time`).
* `subscribe_with_info`: a subscription whose callback gets the message info too, with any executor.
"""
from __future__ import annotations

import math

from typing import Callable, Optional

from rclpy.node import Node
from rclpy.time import Duration, Time

from nmr_formation.core.alignment import advance_pose, measurement_ns, yaw_of, yaw_quaternion
from nmr_formation.core.plausibility import JumpGuard
from nmr_formation.core.watchdog import fresh


def all_finite(*values) -> bool:
    return all(math.isfinite(v) for v in values)


def is_finite_pose(pose) -> bool:
    """True if a Pose2D message or an (x, y, theta) sequence has only finite values."""
    if hasattr(pose, 'theta'):
        return all_finite(pose.x, pose.y, pose.theta)
    return all_finite(*pose)


def is_finite_twist(twist) -> bool:
    return all_finite(twist.linear.x, twist.linear.y, twist.linear.z,
                      twist.angular.x, twist.angular.y, twist.angular.z)


def is_finite_odom(msg) -> bool:
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    return all_finite(p.x, p.y, p.z, q.x, q.y, q.z, q.w) and is_finite_twist(msg.twist.twist)


def yaw_from_quaternion(q) -> float:
    """The yaw of a geometry_msgs/Quaternion."""
    return yaw_of(q.x, q.y, q.z, q.w)


def quaternion_from_yaw(q, yaw: float):
    """Fill geometry_msgs/Quaternion `q` with a rotation of `yaw` about z; returns q."""
    q.x, q.y, q.z, q.w = yaw_quaternion(yaw)
    return q


def pose_from_odom(msg) -> tuple[float, float, float]:
    p = msg.pose.pose.position
    return p.x, p.y, yaw_from_quaternion(msg.pose.pose.orientation)


def seconds(duration: Duration) -> float:
    return duration.nanoseconds * 1e-9


def stamp_age(now: Time, stamp) -> Optional[float]:
    """Age [s] of a header stamp by the node clock `now`; None for a zero (unset) stamp."""
    if stamp.sec == 0 and stamp.nanosec == 0:
        return None
    return seconds(now - Time.from_msg(stamp, clock_type=now.clock_type))


def measurement_time(node: Node, info, now: Time, timeout: float, grid=None) -> Time:
    """When a stampless message (Pose2D) was measured (`core.alignment.measurement_ns`): from its DDS source
    timestamp when the node runs on system time (it is a system-clock instant), else its arrival; with
    `grid` = (start Time, period ns) snapped down to the sims' sample grid."""
    source = None
    if info is not None and not node.get_clock().ros_time_is_active:
        source = info.get('source_timestamp') if isinstance(info, dict) else getattr(info, 'source_timestamp', None)
    start, period = (None, None) if grid is None or grid[0] is None else (grid[0].nanoseconds, grid[1])
    ns = measurement_ns(now.nanoseconds, timeout, int(source) if source else None, start, period)
    return Time(nanoseconds=ns, clock_type=now.clock_type)


def twist_predictor(inp: 'Input', v: float, w: float):
    """`predict` for `ShellNode.accept_pose`: the robot moved on from its previous sample with (v, w) held."""
    pose, measured = inp.value, inp.measured
    return lambda t: (advance_pose(pose, v, w, seconds(t - measured)), v)


class Input:
    """The latest accepted value of one input, when it was received and when it was measured (node clock).

    `received` drives the freshness watchdog; `measured` (the header stamp or the publish time, else the
    arrival) is the instant the value describes.
    """

    def __init__(self, label: str, topic: str):
        self.label, self.topic = label, topic
        self.value = None
        self.received: Optional[Time] = None
        self.measured: Optional[Time] = None
        self.misdated_in_row = 0
        self.guard: Optional[JumpGuard] = None      # the jump check of a measured pose (`ShellNode.plausible`)

    def put(self, value, now: Time, measured: Optional[Time] = None) -> None:
        self.value, self.received = value, now
        self.measured = now if measured is None else measured

    def age(self, now: Time) -> Optional[float]:
        return None if self.received is None else seconds(now - self.received)

    def fresh(self, now: Time, timeout: float) -> bool:
        return fresh(self.age(now), timeout)

    def describe_stale(self, now: Time, timeout: float) -> str:
        age = self.age(now)
        what = 'no message yet' if age is None else f'no message for > {timeout:g} s'
        return f'{self.label} ({self.topic}): {what}'


def steady_clock():
    """A steady clock for timers that must run in wall time whatever use_sim_time says."""
    from rclpy.clock import Clock, ClockType
    return Clock(clock_type=ClockType.STEADY_TIME)


WITH_INFO_MARK = '_nmr_with_info'       # set on `subscribe_with_info`'s wrapper (`ShellNode.create_subscription`)


def subscribe_with_info(node: Node, msg_type, topic: str, callback: Callable, qos, **kwargs):
    """create_subscription for `callback(msg, info)` (info: the rmw message info, with the DDS source
    timestamp) that works with every executor.

    rclpy 7.1's EventsExecutor calls a with-info subscription callback with one argument, the tuple
    (msg, info), where the other executors pass two; `deliver` takes either.  Its signature binds one
    argument, so rclpy would classify it as message-only: the subscription's callback type is set
    explicitly (rclpy's own attribute, read by both executors).
    """
    from rclpy.subscription import Subscription

    def deliver(*args):
        msg, info = args if len(args) == 2 else args[0]
        callback(msg, info)
    setattr(deliver, WITH_INFO_MARK, True)
    sub = node.create_subscription(msg_type, topic, deliver, qos, **kwargs)
    # private, no public setter: rclpy infers the type from the signature only (`Subscription.callback`)
    sub._callback_type = Subscription.CallbackType.WithMessageInfo
    return sub

