"""hgo_observer: a follower's high-gain observer for output feedback (node `observer`).

On every new parent pose, from the latest measured `pose` and `parent/pose` (geometry_msgs/Pose2D):

* `observer_type: parent_velocity` (HGO-A): `ParentVelocityObserver.update(parent_pose, T)`, published
  on `observer/parent_velocity` (TwistStamped, linear.x = v_i^, angular.z = w_i^);
* `observer_type: extended` (HGO-B): `ExtendedErrorObserver.update(e, input_term(e, v_j, w_j, geometry),
  T)` with e = `offset_point_error` of the measured poses and (v_j, w_j) the follower's own latest
  `cmd_vel` (the input applied over the last interval), published on `observer/disturbance`
  (Vector3Stamped, x = sigma_x^, y = sigma_y^).

Sampling: the observer steps on the arrival of each new parent pose, at the instant that pose was
published (its DDS source timestamp; the arrival time with use_sim_time), with T = the time since the
previous step, and publishes the estimate at once, stamped with that instant (the measurement it
describes).  For HGO-B the own pose is first moved to that instant with the own commands
(`integrate_held`), so e is the error at one instant, and the known input is the own command in force over
the interval.  (The sims publish on their own timers; a fixed T = 1/rate would see some poses twice and
skip others, and the high-gain differentiator turns that into large estimate errors; a timer-driven step
would add up to one period of delay.)  A timer every WATCHDOG_PERIOD (20 ms) is the watchdog.

Inputs older than `parent_timeout` are stale: the node stops publishing estimates (so the controller
times out too; ERROR diagnostics) and re-initialises the observer when they come back.  Non-finite
messages are ignored and counted, and so are poses that jump farther than the robot can move
(`ShellNode.plausible`, `rejected_jump`).  An own cmd_vel older than `parent_timeout` counts as v = w = 0, which
is what the robot's sim holds after its cmd_timeout.

Writable while running: `epsilon` (the estimate is kept, the discretisation redone), `v_bound`,
`w_bound`, `sigma_bound`, `parent_timeout`; observer type, geometry and rates are read-only.
"""
from __future__ import annotations


from geometry_msgs.msg import Pose2D, Twist, TwistStamped, Vector3Stamped
from rclpy.time import Duration

from nmr_formation.core.formation import Geometry, input_term, offset_point_error
from nmr_formation.core.observer import ExtendedErrorObserver, ParentVelocityObserver
from nmr_formation.core.alignment import CommandHistory
from nmr_formation.core.watchdog import STOP, WAIT, WATCHDOG_PERIOD, Watchdog
from nmr_formation.nodes.common import ShellNode
from nmr_formation.nodes.health import OK
from nmr_formation.nodes.inputs import (Input, is_finite_twist, measurement_time, seconds, subscribe_with_info,
                                        twist_predictor)
from nmr_formation.interfaces import (CMD_VEL, COMMAND_QOS, OBSERVER_DISTURBANCE, OBSERVER_PARENT_VELOCITY,
                                      POSE, PUBLISHER_QOS, SENSOR_QOS, parent_topic)
from nmr_formation.nodes.lockstep_nodes import ObserverLockstep
from nmr_formation.nodes.process import run_node

WARMUP_SAMPLES = 100     # parent poses before the misdating check (about 1 s: the estimate has converged)

from nmr_formation.node_params import HGO_OBSERVER as PARAMS  # noqa: E402  ROS-free, read by check too


class HgoObserverNode(ObserverLockstep, ShellNode, name='observer', params=PARAMS):
    def __init__(self, node_name=None, **kwargs):
        super().__init__(node_name, **kwargs)
        p = self.p
        self.extended = p.observer_type == 'extended'
        self.geometry = Geometry(p.separation, p.bearing, p.offset)
        self.dt = 1.0 / p.rate
        self.watchdog = Watchdog(p.parent_timeout, reset_after=None)   # the estimate is out of date after any stop
        self.observer = self._make_observer()
        parent = f'parent {p.parent}' if p.parent else 'parent'
        self.own = self._pose_input('own pose', POSE)
        self.parent = self._pose_input(f'{parent} pose', parent_topic(POSE))
        # HGO-A needs only the parent's pose; HGO-B the error, i.e. both poses
        self.inputs = [self.own, self.parent] if self.extended else [self.parent]
        self.cmd = Input('own cmd_vel', self.resolve_topic_name(CMD_VEL))
        self.commands = CommandHistory()       # the own cmd_vel, by publication time
        if self.extended:
            subscribe_with_info(self, Twist, CMD_VEL, self._on_cmd, COMMAND_QOS)
            self.pub = self.create_publisher(Vector3Stamped, OBSERVER_DISTURBANCE, PUBLISHER_QOS)
        else:
            self.pub = self.create_publisher(TwistStamped, OBSERVER_PARENT_VELOCITY, PUBLISHER_QOS)
        self.last_sample = None                # publish instant of the parent pose of the last update
        self.samples = 0                       # steps since the observer was (re)started
        self.estimate = (0.0, 0.0)
        self.timer = self.create_timer(WATCHDOG_PERIOD, self._tick)
        if p.lockstep:
            self._lockstep_init()
        self.get_logger().info(f'{p.observer_type} observer, eps = {p.epsilon:g} s, {p.rate:g} Hz')

    def _make_observer(self, p=None):
        p = p or self.p
        if self.extended:
            return ExtendedErrorObserver(p.epsilon, p.sigma_bound)
        return ParentVelocityObserver(p.epsilon, p.v_bound, p.w_bound)

    def prepare_parameters(self, p, changed):
        base = super().prepare_parameters(p, changed)
        self._make_observer(p)               # what the observer refuses is refused here

        def commit():
            base()
            self.observer.set_epsilon(p.epsilon)     # the running estimate is kept
            if self.extended:
                self.observer.bound = p.sigma_bound
            else:
                self.observer.v_bound, self.observer.w_bound = p.v_bound, p.w_bound
            self.watchdog.timeout = p.parent_timeout
        return commit

    def _pose_input(self, label: str, topic: str) -> Input:
        inp = Input(label, self.resolve_topic_name(topic))
        subscribe_with_info(self, Pose2D, topic, lambda msg, info, i=inp: self._on_pose(i, msg, info), SENSOR_QOS)
        return inp

    def _on_pose(self, inp: Input, msg: Pose2D, info=None) -> None:
        if self.p.lockstep:
            return self._lockstep_on_pose(inp, msg, info)
        if self.accept_pose(inp, msg, info, self.timeout, self._predictor(inp)) and inp is self.parent:
            self._step(inp.received)

    def _predictor(self, inp: Input):
        """t -> (parent pose at t, speed) from the estimate, once it has converged (WARMUP_SAMPLES), to
        refuse a misdated parent pose (`ShellNode.accept_pose`); none for the extended observer."""
        if inp is not self.parent or self.extended or self.samples < WARMUP_SAMPLES or inp.value is None:
            return None
        return twist_predictor(inp, *self.estimate)

    def _on_cmd(self, msg: Twist, info) -> None:
        if self.p.lockstep:
            return self._lockstep_on_cmd(msg, info)
        if not is_finite_twist(msg):
            self.health.reject('rejected_nonfinite', 'ignored a non-finite own cmd_vel')
            return
        now = self.now()
        sent = measurement_time(self, info, now, self.timeout)
        self.cmd.put((msg.linear.x, msg.angular.z), now, sent)
        self.commands.record(sent.nanoseconds, msg.linear.x, msg.angular.z)

    def _tick(self) -> None:
        """Watchdog: while an input is stale no parent pose triggers a step, so look here."""
        now = self.now()
        if not all(inp.fresh(now, self.timeout) for inp in self.inputs):
            self._step(now)

    def _step(self, now) -> None:
        decision = self.watch(now, self.inputs, 'no estimates')
        if decision is None or decision.action in (WAIT, STOP):
            return
        if decision.reset:                     # the observer's state is out of date: start it afresh
            self.observer = self._make_observer()
            self.last_sample = None
            self.samples = 0
        self.health.set(OK, 'running')
        # One observer step per new parent pose, at the instant it was published (see the module doc).
        sample = self.parent.measured
        if self.last_sample is not None and sample <= self.last_sample:
            return                             # not a new parent pose (the watchdog's look)
        T = self.dt if self.last_sample is None else seconds(sample - self.last_sample)
        self.last_sample = sample
        self.samples += 1
        if self.extended:
            self.estimate = self._extended_step(now, sample, T)
        else:
            self.estimate = self.observer.update(self.parent.value, T)
        self._publish(sample)

    def _extended_step(self, now, sample, T):
        """HGO-B step at the parent's sample instant: e there, and the own input over the interval."""
        own = self.own.value
        if not self.cmd.fresh(now, self.timeout):
            v_j, w_j = 0.0, 0.0                # no command for a while: the sim holds v = w = 0
        else:
            # e at that instant: the own pose moved there with the own commands (the known input)
            if abs(seconds(sample - self.own.measured)) <= self.timeout:
                own = self.commands.advance(own, self.own.measured.nanoseconds, sample.nanoseconds)
            # the command in force over the interval (held at its middle)
            mid = sample - Duration(nanoseconds=int(T * 0.5e9))
            v_j, w_j = self.commands.command_at(mid.nanoseconds)
        e = offset_point_error(own, self.parent.value, self.geometry)
        return self.observer.update(e, input_term(e, v_j, w_j, self.geometry), T)

    def _publish(self, sample) -> None:
        a, b = (float(q) for q in self.estimate)
        if self.extended:
            msg = Vector3Stamped()
            msg.vector.x, msg.vector.y = a, b
        else:
            msg = TwistStamped()
            msg.twist.linear.x, msg.twist.angular.z = a, b
        msg.header.stamp = sample.to_msg()    # the instant of the parent pose the estimate is for
        msg.header.frame_id = self.base_frame
        self.pub.publish(msg)

def main(args=None):
    run_node(HgoObserverNode, args)


if __name__ == '__main__':
    main()
