"""Bringing measurements to one instant: the time-alignment maths of the nodes, without ROS.

A node's inputs describe different instants (each sim publishes on its own timer; a Pose2D is dated by its
publication).  The laws want both robots at one instant, as the headless reference gives them, so the
nodes move a measured pose in time (`advance_pose`, `CommandHistory.advance`), date a stampless sample on
the sims' common grid (`measurement_ns`) and refuse one dated more than a period off (`misdated`).

Times are integer nanoseconds of the node clock (as `rclpy.time.Time.nanoseconds`), durations seconds.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

from .kinematics import integrate_held

ALIGN_STEP = 0.001        # s, RK4 step when moving a pose in time (the plant's default step)
MAX_MISDATED = 3          # misdated poses refused in a row; the next is taken (the robot really jumped)
MISDATED_FRACTION = 0.5   # of the motion over one sample period (see `misdated`)
MISDATED_FLOOR = 0.002    # m


def yaw_of(x: float, y: float, z: float, w: float) -> float:
    """The yaw (rotation about z) of the unit quaternion (x, y, z, w)."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w) of a rotation of `yaw` about z."""
    return 0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)


def advance_pose(pose, v: float, w: float, dt: float, step: float = ALIGN_STEP) -> tuple[float, float, float]:
    """The pose `dt` seconds later (earlier, if dt < 0) with (v, w) held: `integrate_held` with RK4 steps."""
    if dt == 0.0:
        return tuple(pose)
    state = integrate_held(np.array([pose], dtype=float), np.array([float(v)]), np.array([float(w)]),
                           0.0, dt, math.copysign(step, dt))
    return tuple(float(q) for q in state[0])


class CommandHistory:
    """The (v, w) commands a node published, with when (ns); moves its robot's measured pose in time.

    A measured pose is a few ms old when the law runs (the sim publishes on its own timer, and more on a
    loaded machine); some laws do not tolerate that delay (the chained-form stabiliser fails from about
    8 ms).  `advance(pose, from_ns, to_ns)` moves the pose from its measurement instant to another with the
    commands that were in force in between (each from its publication on; delivery is ~1 ms).
    """

    def __init__(self, keep: float = 2.0):
        self._items: list[tuple[int, float, float]] = []     # (ns, v, w), oldest first
        self._keep_ns = int(keep * 1e9)

    def record(self, ns: int, v: float, w: float) -> None:
        self._items.append((ns, float(v), float(w)))
        # drop what is older than `keep`, but keep the command in force at that horizon
        while len(self._items) > 1 and self._items[1][0] < ns - self._keep_ns:
            self._items.pop(0)

    def speed_spread(self, a_ns: int, b_ns: int) -> float:
        """max - min of the commanded v in force at some instant of [a, b]."""
        vs = [self.command_at(a_ns)[0]] + [v for t, v, _ in self._items if a_ns < t <= b_ns]
        return max(vs) - min(vs)

    def command_at(self, ns: int) -> tuple[float, float]:
        for t, v, w in reversed(self._items):
            if t <= ns:
                return v, w
        return 0.0, 0.0

    def advance(self, pose, a: int, b: int, step: float = ALIGN_STEP):
        """`pose` at instant `a` moved to instant `b` (ns; b < a goes back) with the commands in force."""
        if a == b:
            return tuple(pose)
        lo, hi = min(a, b), max(a, b)
        points = [lo] + sorted({t for t, _, _ in self._items if lo < t < hi}) + [hi]
        segments = list(zip(points[:-1], points[1:]))
        if b < a:                                        # backwards in time: last segment first
            segments.reverse()
        for start, end in segments:
            v, w = self.command_at(start)
            dt = (end - start) * 1e-9
            pose = advance_pose(pose, v, w, dt if b > a else -dt, step)
        return tuple(pose)


def sample_period_ns(rate: float) -> int:
    """The sample period 1/rate in whole ns (the grid of `measurement_ns`)."""
    return int(round(1e9 / rate))


def measurement_ns(now: int, timeout: float, source: Optional[int] = None, grid_start: Optional[int] = None,
                   period: Optional[int] = None) -> int:
    """When a stampless sample (Pose2D) was measured [ns]: its publication instant `source` (the DDS source
    timestamp; None or 0: unknown) when that is plausible (not after `now`, at most `timeout` s old), else
    its arrival `now`.

    With the sample grid t_k = grid_start + k period the sims measure on (`robot_sim`: the pose published
    after t_k is the pose at t_k), the instant is snapped down to the grid, so a publication delayed by less
    than a period (a preempted process) is still dated exactly.
    """
    sent = source if source else now
    if not (sent <= now and (now - sent) * 1e-9 <= timeout):
        sent = now
    if grid_start is None or period is None or sent < grid_start:
        return sent
    return grid_start + (sent - grid_start) // period * period


def misdated(pose, predicted, speed: float, period: float, slack: float = 0.0) -> bool:
    """True if a Pose2D is implausibly far from where the robot was predicted at its date.

    A pose published by a sim preempted for more than a period between measuring and publishing is
    dated (by `measurement_ns`) j >= 1 periods after its true instant, so it lies about j * speed *
    period behind the prediction; a correctly dated one lies within the prediction's own error (a few
    tenths of a mm at 100 Hz).  The test is |pose - predicted| > MISDATED_FRACTION * speed * period +
    MISDATED_FLOOR + slack: the floor keeps it quiet at low speed, where a misdating is harmless anyway, and
    `slack` is what the predictor knows it may be off by (e.g. a command that took effect a little later).
    """
    d = math.hypot(pose[0] - predicted[0], pose[1] - predicted[1])
    return d > MISDATED_FRACTION * abs(speed) * period + MISDATED_FLOOR + slack
