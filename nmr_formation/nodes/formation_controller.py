"""formation_controller: one follower's L-psi formation law (node `controller` in the follower's namespace).

On every new measurement of its own robot (`odom` or `pose`, which its sim publishes at the control rate)
it calls `FormationController.update(own_pose, parent_pose, 1/rate, ...)` on the latest inputs and
publishes `cmd_vel` (the clipped command), `formation/error` (x = e_x, y = e_y, z = e_theta) and
`formation/sliding` (x = s_x, y = s_y); both are stamped with the instant of the own measurement the update
used, as ROS stamps derived data (so a recording shows exactly which measurement each command answers).
Updating on arrival, not on a free-running timer, keeps the sampling wait (up to one period) out of the
pose -> cmd_vel latency.
Own measurements faster than `rate` are thinned by their measurement stamps: an update takes the first
measurement at least 1/rate - T/2 after the one last used, T the own measurement period (a running
estimate), so a sim publishing at k x rate gives updates at rate, and the jitter of the sim's timer or a
burst of late arrivals does not add or drop updates.  The law integrates with 1/rate, so the sim must
publish at least at the control rate (the scenario validation requires it).
A timer every WATCHDOG_PERIOD (20 ms) stays as the watchdog: while the own input is stale (the own robot
silent) it runs the update, which stops the robot.

* `feedback: state`: own pose from `odom`, parent pose and velocity from `parent/odom` (the parent's odom
  twist is its applied velocity, as in the headless reference `nmr_formation.sim`).
* `feedback: output`: poses from `pose`, `parent/pose`, and the observer's estimate from
  `observer/parent_velocity` (observer_type parent_velocity) or `observer/disturbance` (extended).

Both poses are taken at one instant, as every follower sees the poses at t_k in the reference: in state
feedback both odom poses are moved from their header stamps to now (the parent's with its odom twist, the
own with the commands this node sent since, `integrate_held`); in output feedback with the parent_velocity
observer likewise, the parent's pose (Pose2D has no stamp: from its DDS source timestamp) moved with the
estimated v, w; with the extended observer, whose estimate is a term of the error dynamics, the own pose
is moved to the instant the parent's pose was published instead.  Without it
the skew between the sims' publish phases, which jitters on a loaded machine, is formation error.

Watchdog: an input not received within `parent_timeout` (or never) is stale; a non-finite message is
ignored and counted, and so is a stamped message whose stamp is older than `parent_timeout`, and a pose
(own or parent, odom or Pose2D) farther from the last accepted one than the robot can move
(`ShellNode.plausible`, `rejected_jump`: a forged sample).  While any
input is stale the node publishes v = w = 0 (ERROR diagnostics naming the stale input, logged once) and
resumes when all are fresh again, re-initialising the ISM (s = 0) if it was stopped more than 1 s.  Before
the start it publishes nothing; right after it, it waits up to `parent_timeout` for the first inputs.

Writable while running: the gains (`k`, `switching_gain`, `boundary_layer`, `reaching_gain`, `damping`,
`anti_windup_tau`, `desai_k`; a new K rescales the ISM's integral z so that s = e + K z stays put), the
limits `v_max`, `w_max` and `parent_timeout`.  Geometry, law, feedback, observer type and rates are
read-only.
"""
from __future__ import annotations

import math

from geometry_msgs.msg import Pose2D, Twist, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.time import Time

from nmr_formation.core.alignment import CommandHistory, advance_pose
from nmr_formation.core.formation import FormationController, FormationGains, Geometry, check_gains
from nmr_formation.core.watchdog import STOP, WAIT, WATCHDOG_PERIOD, Watchdog
from nmr_formation.nodes.common import ShellNode
from nmr_formation.nodes.health import OK
from nmr_formation.nodes.inputs import (Input, all_finite, is_finite_odom, pose_from_odom, seconds,
                                        subscribe_with_info, twist_predictor)
from nmr_formation.nodes.params import ConfigError, limits_from
from nmr_formation.interfaces import (CMD_VEL, FORMATION_ERROR, FORMATION_SLIDING, OBSERVER_DISTURBANCE,
                                      OBSERVER_PARENT_VELOCITY, ODOM, POSE, PUBLISHER_QOS, SENSOR_QOS,
                                      parent_topic)
from nmr_formation.nodes.lockstep_nodes import ControllerLockstep
from nmr_formation.nodes.process import run_node

MISDATED_WARMUP = 1.0     # s after the start before parent poses are checked against the estimate


from nmr_formation.node_params import FORMATION_CONTROLLER as PARAMS  # noqa: E402  ROS-free, read by check


def gains_from(p) -> FormationGains:
    return FormationGains(k=tuple(p.k), a=p.switching_gain, boundary_layer=p.boundary_layer,
                          reaching=p.reaching_gain, damping=p.damping, anti_windup_tau=p.anti_windup_tau,
                          desai_k=tuple(p.desai_k))


class FormationControllerNode(ControllerLockstep, ShellNode, name='controller', params=PARAMS):
    def __init__(self, node_name=None, **kwargs):
        super().__init__(node_name, **kwargs)
        p = self.p
        self.output = p.feedback == 'output'
        self.extended = self.output and p.observer_type == 'extended'
        if self.extended and p.law != 'ism':
            raise ConfigError(f"the extended observer estimates the body-frame term of the 'ism' law; "
                              f"with law {p.law} use observer_type parent_velocity")
        self.geometry = Geometry(p.separation, p.bearing, p.offset)
        try:
            self.controller = FormationController(self.geometry, gains_from(p), p.law,
                                                  limits_from(p.v_max, p.w_max))
        except ValueError as exc:
            raise ConfigError(f'parameters: {exc}') from None
        self.dt = 1.0 / p.rate
        self.watchdog = Watchdog(p.parent_timeout)
        parent = f'parent {p.parent}' if p.parent else 'parent'

        if p.lockstep:
            self._lockstep_inputs()
        elif self.output:
            self.own = self._input('own pose', Pose2D, POSE, self._on_pose, with_info=True)
            self.parent = self._input(f'{parent} pose', Pose2D, parent_topic(POSE), self._on_pose, with_info=True)
            if self.extended:
                self.estimate = self._input('observer estimate', Vector3Stamped, OBSERVER_DISTURBANCE,
                                            self._on_disturbance)
            else:
                self.estimate = self._input('observer estimate', TwistStamped, OBSERVER_PARENT_VELOCITY,
                                            self._on_parent_velocity)
            self.inputs = [self.own, self.parent, self.estimate]
        else:
            self.own = self._input('own odom', Odometry, ODOM, self._on_odom)
            self.parent = self._input(f'{parent} odom', Odometry, parent_topic(ODOM), self._on_odom)
            self.estimate = None
            self.inputs = [self.own, self.parent]

        self.cmd_pub = self.create_publisher(Twist, CMD_VEL, PUBLISHER_QOS)
        self.error_pub = self.create_publisher(Vector3Stamped, FORMATION_ERROR, PUBLISHER_QOS)
        self.sliding_pub = self.create_publisher(Vector3Stamped, FORMATION_SLIDING, PUBLISHER_QOS)
        self.commands = CommandHistory()     # what this node sent its robot, to move its own pose in time
        self.last_used = None                # measurement stamp of the own input the last update used
        self.last_own = None                 # measurement stamp of the previous own input
        self.own_period = self.dt            # running estimate of the own measurement period [s]
        self.timer = self.create_timer(WATCHDOG_PERIOD, self._tick)
        if p.lockstep:
            self._lockstep_drop_watchdog()
        self.get_logger().info(
            f"{p.law} law, {p.feedback} feedback"
            f"{' (' + p.observer_type + ' observer)' if self.output else ''}, L = {p.separation:g} m, "
            f"psi = {math.degrees(p.bearing):g} deg, d = {p.offset:g} m, {p.rate:g} Hz")

    def prepare_parameters(self, p, changed):
        base = super().prepare_parameters(p, changed)
        gains = gains_from(p)
        check_gains(gains)                   # what the law refuses (k, desai_k > 0) is refused here
        limits = limits_from(p.v_max, p.w_max)

        def commit():
            base()
            self.controller.set_gains(gains)     # keeps the ISM's integral state (s does not jump)
            self.controller.limits = limits
            self.watchdog.timeout = p.parent_timeout
        return commit

    # -- inputs ---------------------------------------------------------------------------------------
    def _input(self, label, msg_type, topic, callback, with_info=False) -> Input:
        inp = Input(label, self.resolve_topic_name(topic))
        if with_info:
            subscribe_with_info(self, msg_type, topic, lambda msg, info, i=inp: callback(i, msg, info), SENSOR_QOS)
        else:
            self.create_subscription(msg_type, topic, lambda msg, i=inp: callback(i, msg), SENSOR_QOS)
        return inp

    def _on_odom(self, inp: Input, msg: Odometry) -> None:
        if not is_finite_odom(msg):
            self.health.reject('rejected_nonfinite', f'ignored a non-finite {inp.label} message')
            return
        now = self.now()
        if self.accept_stamp(msg.header.stamp, now, self.timeout, inp.label):
            stamp = Time.from_msg(msg.header.stamp, clock_type=now.clock_type)
            pose = pose_from_odom(msg)
            if not self.plausible(inp, pose, stamp, now, self.timeout):
                return
            inp.put((pose, (msg.twist.twist.linear.x, msg.twist.twist.angular.z), stamp), now,
                    stamp)
            self._triggered(inp, now)

    def _on_pose(self, inp: Input, msg: Pose2D, info=None) -> None:
        if self.accept_pose(inp, msg, info, self.timeout, self._predictor(inp)):
            self._triggered(inp, self.own.received)

    def _predictor(self, inp: Input):
        """t -> (pose at t, speed[, slack]) from the previous sample, to refuse a misdated Pose2D
        (`ShellNode.accept_pose`): the own robot with the commands sent, the parent with the estimated
        v, w (parent_velocity observer; none with the extended one)."""
        if inp.value is None or not self.gate.started(self.now()):
            return None
        if inp is self.own:
            # the sim applies a command some ms after it was sent: a change of v within the interval
            # (and the period before it) may shift the pose by up to |dv| * period
            measured = inp.measured.nanoseconds
            v = self.commands.command_at(measured)[0]
            period = self.pose_period_ns

            def own_at(t):
                spread = self.commands.speed_spread(measured - period, t.nanoseconds)
                return self.commands.advance(inp.value, measured, t.nanoseconds), v, spread * period * 1e-9
            return own_at
        if self.extended or self.estimate.value is None or self.gate.elapsed(self.now()) < MISDATED_WARMUP:
            return None                      # (the estimate is still converging in the first second)
        return twist_predictor(inp, *self.estimate.value)

    def _triggered(self, inp: Input, now: Time) -> None:
        """A new own measurement: update now if it is due (see the module doc)."""
        if inp is not self.own:
            return
        if self.last_own is not None:
            gap = seconds(inp.measured - self.last_own)
            if 0.0 < gap < 2.0 * self.dt:
                self.own_period += 0.05 * (gap - self.own_period)
        self.last_own = inp.measured
        if self.last_used is None or (seconds(inp.measured - self.last_used)
                                      >= self.dt - 0.5 * min(self.own_period, self.dt)):
            self._update(now)

    def _on_parent_velocity(self, inp: Input, msg: TwistStamped) -> None:
        self._on_estimate(inp, msg.header.stamp, (msg.twist.linear.x, msg.twist.angular.z))

    def _on_disturbance(self, inp: Input, msg: Vector3Stamped) -> None:
        self._on_estimate(inp, msg.header.stamp, (msg.vector.x, msg.vector.y))

    def _on_estimate(self, inp: Input, stamp, value) -> None:
        if not all_finite(*value):
            self.health.reject('rejected_nonfinite', f'ignored a non-finite {inp.label}')
            return
        now = self.now()
        if self.accept_stamp(stamp, now, self.timeout, inp.label):
            inp.put(value, now, Time.from_msg(stamp, clock_type=now.clock_type))

    def _parent_now(self, value, now):
        """The parent's odom pose advanced from its stamp to `now` with its twist (see the module doc)."""
        pose, velocity, stamp = value
        age = seconds(now - stamp)
        if not 0.0 < age <= self.timeout:
            return pose
        return advance_pose(pose, velocity[0], velocity[1], age)

    def _own_at(self, pose, measured, t):
        """The own pose moved from its measurement instant to t with the commands this node sent."""
        if abs(seconds(t - measured)) > self.timeout:
            return pose
        return self.commands.advance(pose, measured.nanoseconds, t.nanoseconds)

    def _tick(self) -> None:
        """Watchdog timer: while the own input is stale no measurement triggers an update, so run it here."""
        now = self.now()
        if not self.own.fresh(now, self.timeout):
            self._update(now)

    def _update(self, now: Time) -> None:
        decision = self.watch(now, self.inputs, 'v = w = 0')
        if decision is None or decision.action == WAIT:
            return
        if decision.action == STOP:
            self.publish_cmd(0.0, 0.0)
            return
        if decision.reset:                   # stopped longer than RESET_AFTER_STOP: the ISM starts afresh
            self.controller.reset()
        if not self.output:                  # both robots now (see the module doc)
            own_pose = self._own_at(self.own.value[0], self.own.measured, now)
            parent_pose = self._parent_now(self.parent.value, now)
            out = self.controller.update(own_pose, parent_pose, self.dt, parent_velocity=self.parent.value[1])
        elif self.extended:                  # both robots when the parent's pose was published
            own_pose = self._own_at(self.own.value, self.own.measured, self.parent.measured)
            out = self.controller.update(own_pose, self.parent.value, self.dt, lumped=self.estimate.value)
        else:                                # both robots now, the parent moved with the estimated v, w
            own_pose = self._own_at(self.own.value, self.own.measured, now)
            velocity = self.estimate.value
            parent_pose = self._parent_now((self.parent.value, velocity, self.parent.measured), now)
            out = self.controller.update(own_pose, parent_pose, self.dt, parent_velocity=velocity)
        if not all_finite(out.v, out.w):
            self.controller.reset()
            self.halt(now, 'nonfinite_output', 'the law returned a non-finite command -> v = w = 0; '
                      'integral state reset')
            self.publish_cmd(0.0, 0.0)
            return
        self.health.set(OK, 'running')
        self.last_used = self.own.measured
        self.publish_cmd(out.v, out.w)
        stamp = self.own.measured.to_msg()          # the measurement this command answers
        err = Vector3Stamped()
        err.header.stamp = stamp
        err.header.frame_id = self.base_frame
        err.vector.x, err.vector.y, err.vector.z = (float(v) for v in out.error)
        self.error_pub.publish(err)
        sl = Vector3Stamped()
        sl.header.stamp = stamp
        sl.header.frame_id = self.base_frame
        sl.vector.x, sl.vector.y = (float(v) for v in out.sliding)
        self.sliding_pub.publish(sl)


def main(args=None):
    run_node(FormationControllerNode, args)


if __name__ == '__main__':
    main()
