"""robot_sim: one simulated unicycle (node `sim` in the robot's namespace).

Subscribes `cmd_vel` (geometry_msgs/Twist); publishes `pose` (geometry_msgs/Pose2D, with measurement
noise if any) and `odom` (nav_msgs/Odometry: ground truth, frame_id `world`, child_frame_id
`<robot>/base_link`, twist = the applied, clipped v, w in the body frame) at `publish_rate`.

The plant is `nmr_formation.core.kinematics.integrate_held` with fixed steps of `plant_dt`: on every
publish tick and on every cmd_vel the state advances to the current time in whole plant steps with the
held command, then the command switches.  The slip disturbance, if any, is evaluated on scenario time
(seconds since the start).  Watchdog: without a cmd_vel for `cmd_timeout` the robot holds v = w = 0 (it
stops, as a real base does) from exactly that instant, with WARN diagnostics, until the next cmd_vel.
A cmd_vel with a non-finite field is ignored and counted.
"""
from __future__ import annotations

import math

import numpy as np
from geometry_msgs.msg import Pose2D, Twist
from nav_msgs.msg import Odometry
from rclpy.time import Duration, Time

from nmr_formation.core.kinematics import DISTURBANCES, MeasurementNoise, integrate_held, wrap
from nmr_formation.nodes.common import (COMMAND_QOS, OK, SENSOR_QOS, WARN, Param, ShellNode,
                                        is_finite_twist, limit_params, limits_from, quaternion_from_yaw,
                                        run_node)

MAX_STEPS_PER_CALL = 20000   # plant steps integrated per integrate_held call (bounds memory after a pause)

PARAMS = [
    Param('initial_pose', [0.0, 0.0, 0.0], 'initial pose [x m, y m, theta rad]', length=3),
    Param('plant_dt', 0.001, 'plant integration step [s] (RK4)', min=1e-6, max=1.0),
    Param('publish_rate', 100.0, 'rate of pose and odom [Hz]', min=0.1, max=10000.0),
    *limit_params(),
    Param('disturbance', 'none', 'slip disturbance acting on this robot', choices=tuple(DISTURBANCES)),
    Param('noise_position_std', 0.0, 'std of the noise on the published pose position [m]', min=0.0),
    Param('noise_heading_std', 0.0, 'std of the noise on the published pose heading [rad]', min=0.0),
    Param('noise_seed', 0, 'seed of the measurement noise', min=0, max=2**31 - 1),
    Param('cmd_timeout', 0.5, 'stop (hold v = w = 0) when no cmd_vel arrives within this [s]',
          min=1e-3),
]


class RobotSim(ShellNode):
    DEFAULT_NAME = 'sim'

    def __init__(self, node_name: str = DEFAULT_NAME, **kwargs):
        super().__init__(node_name, PARAMS, **kwargs)
        p = self.p
        self.plant_dt = p.plant_dt
        self.limits = limits_from(p.v_max, p.w_max)
        self.disturbance = None if p.disturbance == 'none' else DISTURBANCES[p.disturbance]
        self.noise = MeasurementNoise(p.noise_position_std, p.noise_heading_std, p.noise_seed)
        self.cmd_timeout = p.cmd_timeout
        self.state = np.array([p.initial_pose], dtype=float)     # (1, 3), theta unwrapped
        self.steps = 0                                           # plant steps since the start
        self.cmd = (0.0, 0.0)                                    # applied (clipped) v, w
        self.last_cmd_time: Time | None = None
        self.timed_out = False
        self.pose_pub = self.create_publisher(Pose2D, 'pose', SENSOR_QOS)
        self.odom_pub = self.create_publisher(Odometry, 'odom', SENSOR_QOS)
        self.create_subscription(Twist, 'cmd_vel', self._on_cmd, COMMAND_QOS)
        self.timer = self.create_timer(1.0 / p.publish_rate, self._tick)
        self.get_logger().info(
            f'robot {self.robot!r} at ({p.initial_pose[0]:.3f}, {p.initial_pose[1]:.3f}, '
            f'{p.initial_pose[2]:.3f}), plant_dt {self.plant_dt:g} s, disturbance {p.disturbance}')

    # -- plant ------------------------------------------------------------------------------------------
    def _advance_to(self, t: float) -> None:
        """Integrate with the held command up to the last whole plant step at or before scenario time t."""
        target = int(math.floor(t / self.plant_dt + 1e-9))
        disturbed = np.array([True])
        v, w = np.array([self.cmd[0]]), np.array([self.cmd[1]])
        while self.steps < target:
            n = min(target - self.steps, MAX_STEPS_PER_CALL)
            self.state = integrate_held(self.state, v, w, self.steps * self.plant_dt, n * self.plant_dt,
                                        self.plant_dt, self.disturbance, disturbed)
            self.steps += n

    def _watchdog(self, now: Time) -> None:
        """Switch to v = w = 0 at the instant cmd_timeout expires (advancing the plant to it first)."""
        if self.timed_out:
            return
        ref = self.gate.start_time
        if self.last_cmd_time is not None and self.last_cmd_time > ref:
            ref = self.last_cmd_time
        deadline = ref + Duration(nanoseconds=int(self.cmd_timeout * 1e9))
        if now <= deadline:
            return
        self._advance_to(self.gate.elapsed(deadline))
        self.cmd = (0.0, 0.0)
        self.timed_out = True
        self.health.count('timeouts')
        what = 'no cmd_vel received' if self.last_cmd_time is None else 'no cmd_vel'
        self.health.set(WARN, 'cmd_timeout',
                        f'{what} for {self.cmd_timeout:g} s: holding v = w = 0')

    def _on_cmd(self, msg: Twist) -> None:
        if not is_finite_twist(msg):
            self.health.reject('rejected_nonfinite', 'ignored a cmd_vel with a non-finite field')
            return
        now = self.now()
        if self.gate.started(now):
            self._watchdog(now)
            self._advance_to(self.gate.elapsed(now))
        self.cmd = self.limits.clip(msg.linear.x, msg.angular.z)[:2]
        self.last_cmd_time = now
        if self.timed_out:
            self.timed_out = False
            self.health.set(OK, 'running', 'cmd_vel resumed')

    def _tick(self) -> None:
        now = self.now()
        if self.gate.started(now):
            if self.health.state == 'waiting_for_start' or self.health.state == 'starting':
                self.health.set(OK, 'running')
            self._watchdog(now)
            self._advance_to(self.gate.elapsed(now))
        self._publish(now)

    # -- output ---------------------------------------------------------------------------------------
    def _publish(self, now: Time) -> None:
        x, y, th = self.state[0]
        stamp = now.to_msg()
        mx, my, mth = self.noise.apply((x, y, th))
        self.pose_pub.publish(Pose2D(x=float(mx), y=float(my), theta=float(wrap(mth))))
        odom = Odometry()
        odom.header.stamp = stamp
        odom.header.frame_id = 'world'
        odom.child_frame_id = self.base_frame
        odom.pose.pose.position.x = float(x)
        odom.pose.pose.position.y = float(y)
        quaternion_from_yaw(odom.pose.pose.orientation, float(wrap(th)))
        odom.twist.twist.linear.x = float(self.cmd[0])
        odom.twist.twist.angular.z = float(self.cmd[1])
        self.odom_pub.publish(odom)


def main(args=None):
    run_node(RobotSim, args)


if __name__ == '__main__':
    main()
