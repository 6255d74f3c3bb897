"""robot_sim: one simulated unicycle (node `sim` in the robot's namespace).

Subscribes `cmd_vel` (geometry_msgs/Twist); publishes `pose` (geometry_msgs/Pose2D, with measurement
noise if any) and `odom` (nav_msgs/Odometry: ground truth, frame_id `world`, child_frame_id
`<robot>/base_link`, twist = the applied, clipped v, w in the body frame) at `publish_rate`; and, on every
change of the applied command, `cmd_vel_out` (geometry_msgs/TwistStamped, as ros2_control's
diff_drive_controller publishes its limited velocity): the clipped v, w and the instant the plant switched
to them (a cmd_vel's arrival, or the watchdog's deadline), so a recording shows when each command acted.

The plant is `nmr_formation.core.kinematics.integrate_held` with fixed steps of `plant_dt`: on every
publish tick and on every cmd_vel the state advances to the current time in whole plant steps with the
held command, then the command switches.

Sampling: from the start the sim measures on a common grid t_k = t_start + k / publish_rate (a whole
number of plant steps), as the headless reference samples every robot at the same t_k: the state at each
t_k is kept as the integration passes it, and the publish timer, re-phased at the start to fire just after
each t_k, publishes that sample: `odom` stamped t_k, and `pose` (Pose2D has no stamp) right away, so its
DDS source timestamp falls within [t_k, t_k + period) and receivers snap it down to t_k (their
`pose_rate` parameter; `nodes.inputs.measurement_time`).  A sim preempted between measuring and
publishing (tens of ms on a loaded VM) thus still sends a correctly dated sample unless the delay exceeds
a period; dating it by its publication time instead would make the pose older than its date, which a
high-gain observer or the controller's time alignment turns into a velocity spike or a false error.
A timer whose ticks keep coming more than a quarter period after t_k (its first call was late, as at a
busy start) is re-phased.  Right before publishing, the clock is read again: if half a period has passed
since t_k (the process was held up), the latest sample is taken instead; a pose still sent a period or
more after its t_k (preempted inside the publish call) is counted as `late_samples` in the diagnostics.
Before the start it publishes the initial pose, stamped now, at `publish_rate`.

Watchdog: without a cmd_vel for `cmd_timeout` the robot holds v = w = 0 (it
stops, as a real base does) from exactly that instant, with WARN diagnostics, until the next cmd_vel.
A cmd_vel with a non-finite field is ignored and counted.  A cmd_vel beyond the limits (by more than 1 %:
no sender of the plan sends one) is clipped and counted (`over_limit_commands`, WARN, a log line at most
every 5 s).

Writable while running: `v_max`, `w_max` (the held command is clipped by the new limits at once) and
`cmd_timeout`; the rest is read-only.
"""
from __future__ import annotations

import math

import numpy as np
from geometry_msgs.msg import Pose2D, Twist, TwistStamped
from nav_msgs.msg import Odometry
from rclpy.time import Duration, Time

from nmr_formation.core.plausibility import over_limit
from nmr_formation.core.kinematics import (MeasurementNoise, integrate_held, make_disturbance, steps_per_period,
                                           wrap)
from nmr_formation.core.alignment import sample_period_ns
from nmr_formation.core.watchdog import CMD_TIMEOUT
from nmr_formation.nodes.common import OVER_LIMIT_COUNTER, ShellNode
from nmr_formation.nodes.health import OK, WARN
from nmr_formation.nodes.inputs import is_finite_twist, quaternion_from_yaw
from nmr_formation.nodes.params import ConfigError, limits_from
from nmr_formation.interfaces import CMD_VEL, CMD_VEL_OUT, COMMAND_QOS, ODOM, POSE, PUBLISHER_QOS
from nmr_formation.nodes.lockstep_nodes import SimLockstep
from nmr_formation.nodes.process import run_node

MAX_STEPS_PER_CALL = 20000  # plant steps integrated per integrate_held call (bounds memory after a pause)
PHASE_TOLERANCE = 0.25     # of a period: a publish tick later than this after its t_k is late ...
PHASE_PATIENCE = 10        # ... and this many late ticks in a row re-align the timer

from nmr_formation.node_params import ROBOT_SIM as PARAMS  # ROS-free, read by nmr-formation check too


class RobotSim(SimLockstep, ShellNode, name='sim', params=PARAMS):
    def __init__(self, node_name=None, **kwargs):
        super().__init__(node_name, **kwargs)
        p = self.p
        self.plant_dt = p.plant_dt
        self.limits = limits_from(p.v_max, p.w_max)
        self.disturbance = make_disturbance(p.disturbance, p.disturbance_amplitude)   # None: undisturbed
        self.noise = MeasurementNoise(p.noise_position_std, p.noise_heading_std, p.noise_seed)
        self.cmd_timeout = p.cmd_timeout
        self.state = np.array([p.initial_pose], dtype=float)     # (1, 3), theta unwrapped
        self.steps = 0                                           # plant steps since the start
        self.cmd = (0.0, 0.0)                                    # applied (clipped) v, w
        self.raw_cmd = None                                      # the latest cmd_vel's (v, w), unclipped
        self.last_cmd_time: Time | None = None
        self.timed_out = False
        self.period_ns = sample_period_ns(p.publish_rate)
        self.steps_per_sample = steps_per_period(self.period_ns * 1e-9, self.plant_dt)
        if self.steps_per_sample is None:
            raise ConfigError(f'parameters publish_rate = {p.publish_rate:g} Hz, plant_dt = {self.plant_dt:g} s: '
                              'the sample period must be a whole number of plant steps')
        self.sample = None                  # (k, state (3,), (v, w) held up to t_k) at the latest t_k passed
        self.health.count('late_samples', 0)                    # listed in the diagnostics from the start
        self.health.count(OVER_LIMIT_COUNTER, 0)
        self.last_published_k = None
        self.late_ticks = 0
        self.align_timer = None
        self.pose_pub = self.create_publisher(Pose2D, POSE, PUBLISHER_QOS)
        self.odom_pub = self.create_publisher(Odometry, ODOM, PUBLISHER_QOS)
        self.applied_pub = self.create_publisher(TwistStamped, CMD_VEL_OUT, PUBLISHER_QOS)
        self.create_subscription(Twist, CMD_VEL, self._on_cmd, COMMAND_QOS)
        self.timer = self.create_timer(1.0 / p.publish_rate, self._tick)
        if p.lockstep:
            self._lockstep_init()
        self.get_logger().info(
            f'robot {self.robot!r} at ({p.initial_pose[0]:.3f}, {p.initial_pose[1]:.3f}, '
            f'{p.initial_pose[2]:.3f}), plant_dt {self.plant_dt:g} s, disturbance {p.disturbance} '
            f'x {p.disturbance_amplitude:g}')

    # -- plant ------------------------------------------------------------------------------------------
    def _advance_to(self, t: float) -> None:
        """Integrate with the held command up to the last whole plant step at or before scenario time t,
        keeping the state at the last sample instant t_k passed."""
        if self.sample is None:
            self.sample = (0, self.state[0].copy(), self.cmd)   # t_0 = the start
        target = int(math.floor(t / self.plant_dt + 1e-9))
        disturbed = np.array([True])
        v, w = np.array([self.cmd[0]]), np.array([self.cmd[1]])
        while self.steps < target:
            next_sample = (self.steps // self.steps_per_sample + 1) * self.steps_per_sample
            n = min(target, next_sample, self.steps + MAX_STEPS_PER_CALL) - self.steps
            self.state = integrate_held(self.state, v, w, self.steps * self.plant_dt, n * self.plant_dt,
                                        self.plant_dt, self.disturbance, disturbed)
            self.steps += n
            if self.steps % self.steps_per_sample == 0:
                self.sample = (self.steps // self.steps_per_sample, self.state[0].copy(), self.cmd)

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
        self._publish_applied(deadline)
        self.timed_out = True
        self.health.count('timeouts')
        what = 'no cmd_vel received' if self.last_cmd_time is None else 'no cmd_vel'
        self.health.set(WARN, CMD_TIMEOUT,
                        f'{what} for {self.cmd_timeout:g} s: holding v = w = 0')

    def _on_cmd(self, msg: Twist) -> None:
        if self.p.lockstep:
            return self._lockstep_cmd(msg)
        if not is_finite_twist(msg):
            self.health.reject('rejected_nonfinite', 'ignored a cmd_vel with a non-finite field')
            return
        now = self.now()
        if self.gate.started(now):
            self._watchdog(now)
            self._advance_to(self.gate.elapsed(now))
        self.raw_cmd = (msg.linear.x, msg.angular.z)
        self.check_limits(*self.raw_cmd)
        self.cmd = self.limits.clip(*self.raw_cmd)[:2]
        self._publish_applied(now)
        self.last_cmd_time = now
        if self.timed_out:
            self.timed_out = False
            self.health.set(OK, 'running', 'cmd_vel resumed')

    def check_limits(self, v: float, w: float) -> None:
        """Count (over_limit_commands), WARN and log (rate-limited) a command beyond the limits: it is
        clipped, as a real base does, but no sender of the plan sends one (`core.plausibility.over_limit`)."""
        what = over_limit(v, w, self.limits.v_max, self.limits.w_max)
        if what is not None:
            self.health.reject(OVER_LIMIT_COUNTER, f'clipped a cmd_vel beyond the limits ({what})', repeat_log=True)

    def prepare_parameters(self, p, changed):
        base = super().prepare_parameters(p, changed)
        limits = limits_from(p.v_max, p.w_max)

        def commit():
            base()
            self.cmd_timeout = p.cmd_timeout
            if limits != self.limits:
                self._set_limits(limits)
        return commit

    def _set_limits(self, limits) -> None:
        """New limits act at once: the plant advances to now with the held command, which is then the
        latest cmd_vel clipped by the new limits (unless the watchdog holds v = w = 0)."""
        now = self.now()
        if self.gate.started(now):
            self._watchdog(now)
            self._advance_to(self.gate.elapsed(now))
        self.limits = limits
        if self.raw_cmd is not None and not self.timed_out:
            self.cmd = self.limits.clip(*self.raw_cmd)[:2]
            self._publish_applied(now)

    def on_start(self) -> None:
        if self.p.lockstep:
            return self._lockstep_clock(0)
        self._align_timer()

    def _align_timer(self) -> None:
        """Re-phase the publish timer to fire just after each sample instant t_k (see the module doc): a
        one-shot timer at the next t_k replaces it then; until then the old one keeps publishing (before
        the start: the initial pose, which the other nodes' watchdogs expect)."""
        self.late_ticks = 0
        if self.align_timer is not None:
            return                                              # already on its way
        now = self.now()
        start = self.gate.start_time
        k = max(0, -(-(now.nanoseconds - start.nanoseconds) // self.period_ns))    # ceil
        delay = (start.nanoseconds + k * self.period_ns - now.nanoseconds) * 1e-9
        self.align_timer = self.create_timer(max(delay, 1e-4), self._first_sample)

    def _first_sample(self) -> None:
        for t in (self.align_timer, self.timer):
            t.cancel()
            self.destroy_timer(t)
        self.align_timer = None
        self.timer = self.create_timer(self.period_ns * 1e-9, self._tick)
        self._tick()

    def _tick(self) -> None:
        now = self.now()
        if not self.gate.started(now):
            self._publish(self.state[0], self.cmd, now)         # before the start: the initial pose
            return
        if self.health.state == 'waiting_for_start' or self.health.state == 'starting':
            self.health.set(OK, 'running')
        # the timer keeps the phase of its first call: if that was late (a busy start), align it again
        phase = (now.nanoseconds - self.gate.start_time.nanoseconds) % self.period_ns
        self.late_ticks = self.late_ticks + 1 if phase > self.period_ns * PHASE_TOLERANCE else 0
        if self.late_ticks >= PHASE_PATIENCE:
            self._align_timer()
        for _ in range(2):
            self._watchdog(now)
            self._advance_to(self.gate.elapsed(now))
            k, state, cmd = self.sample
            if k == self.last_published_k:
                return                                          # a second tick in one period
            t_k = self.gate.start_time.nanoseconds + k * self.period_ns
            check = self.now()
            if check.nanoseconds - t_k < self.period_ns // 2:
                break                                           # published now, it is dated right
            now = check                   # held up since the clock was read: take the latest sample
        self.last_published_k = k
        self._publish(state, cmd, Time(nanoseconds=t_k, clock_type=now.clock_type))
        if self.now().nanoseconds - t_k >= self.period_ns:
            # preempted while publishing: receivers may date this pose a period (or more) late
            self.health.count('late_samples')

    # -- output ---------------------------------------------------------------------------------------
    def _publish_applied(self, when: Time) -> None:
        out = TwistStamped()
        out.header.stamp = when.to_msg()
        out.header.frame_id = self.base_frame
        out.twist.linear.x, out.twist.angular.z = float(self.cmd[0]), float(self.cmd[1])
        self.applied_pub.publish(out)

    def _publish(self, state, cmd, when: Time) -> None:
        """pose and odom of `state`, the pose at instant `when`; odom's twist is `cmd`, the command held up to
        `when` (not one that arrived between the sample instant and this call)."""
        x, y, th = state
        stamp = when.to_msg()
        mx, my, mth = self.noise.apply((x, y, th))
        self.pose_pub.publish(Pose2D(x=float(mx), y=float(my), theta=float(wrap(mth))))
        odom = Odometry()
        odom.header.stamp = stamp
        odom.header.frame_id = 'world'
        odom.child_frame_id = self.base_frame
        odom.pose.pose.position.x = float(x)
        odom.pose.pose.position.y = float(y)
        quaternion_from_yaw(odom.pose.pose.orientation, float(wrap(th)))
        odom.twist.twist.linear.x = float(cmd[0])
        odom.twist.twist.angular.z = float(cmd[1])
        self.odom_pub.publish(odom)


def main(args=None):
    run_node(RobotSim, args)


if __name__ == '__main__':
    main()
