"""The nodes' lockstep mode (parameter `lockstep: true`, with `use_sim_time: true`): docs/interfaces.md.

Each node class mixes in its part here; the node file only branches on `self.p.lockstep`.  In lockstep a
node computes once per sample k, on the inputs of that sample only (`nmr_formation.lockstep.SampleBuffer`),
with exactly the calls of the headless reference (`nmr_formation.core.step`); no timer or wall clock is in
the path.  Sample k is announced by the node clock reaching t_k = k T (a /clock jump; k = 0 is the start).

* robot_sim: at t_k publishes `pose` (the measured pose, heading not wrapped: the very floats the
  reference's controllers see) and `odom` (stamp t_k, twist = the command applied over the last interval);
  on its command for sample k publishes `cmd_vel_out` (stamp t_k: the acknowledgement the clock waits
  for) and integrates to t_{k+1}.  A command that arrives before t_k (the leader's) waits for t_k.
* leader_reference: at t_k, the clipped trajectory at t_k on `cmd_vel` and `reference` (stamp t_k).
* hgo_observer: on own pose k, parent pose k (and, HGO-B, its own cmd_vel of sample k - 1, the input
  applied over the last interval) publishes the estimate stamped t_k.
* formation_controller: on own pose k, parent pose k and the parent's applied v, w over the last interval
  (state feedback: its `cmd_vel_out` of sample k - 1, a TwistStamped, lighter to take than odom k, which
  holds the same floats) or the estimate k (output feedback) publishes cmd_vel, formation/error and
  formation/sliding (t_k).  Published messages are reused from sample to sample (constructing an
  Odometry costs ~80 us in Python).

A non-finite input is counted (`rejected_nonfinite`) and replaced by that input's last valid value; a
stamped input off the sample grid, or of a sample already computed, is counted (`rejected_misdated`) and
dropped: neither stalls the step.  A pose that jumps farther than the robot can move in the samples since
the last accepted one (`ShellNode.plausible`, judged by sample numbers) is counted (`rejected_jump`) and
never replaces a value of its sample (a forger's Pose2D is numbered by its own publication sequence).
"""
from __future__ import annotations

from geometry_msgs.msg import Pose2D, Twist, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.clock import ClockType, JumpThreshold
from rclpy.duration import Duration
from rclpy.time import Time

from nmr_formation.core.kinematics import wrap
from nmr_formation.core.step import controller_step, observer_step, plant_step
from nmr_formation.lockstep import SampleBuffer, SeqCounter, period_ns, stamp_ns, step_of
from nmr_formation.nodes.common import (ERROR, OK, SENSOR_QOS, Input, all_finite, is_finite_pose,
                                        is_finite_twist, quaternion_from_yaw, subscribe_with_info)

LOCKSTEP_QOS = SENSOR_QOS


def on_clock_steps(node, period: int, callback):
    """Call `callback(k)` whenever the node clock jumps forward onto a sample instant t_k (a /clock).

    The handle is kept on the node (rclpy drops a jump callback whose handle is collected)."""
    def post(jump):
        now = node.get_clock().now().nanoseconds
        k = step_of(now, period)
        if k is not None:
            callback(k)
    handle = node.get_clock().create_jump_callback(
        JumpThreshold(min_forward=Duration(nanoseconds=1), min_backward=None, on_clock_change=False),
        post_callback=post)
    node._lockstep_jump_handle = handle
    return handle


def sim_time(ns: int) -> Time:
    return Time(nanoseconds=ns, clock_type=ClockType.ROS_TIME)


def _drop_timer(node, timer) -> None:
    if timer is not None:
        timer.cancel()
        node.destroy_timer(timer)


def _lockstep_started(node, k: int) -> bool:
    """Whether sample k may be computed: after /formation/start, or (`wait_for_start: false`, e.g. `ros2 run`
    under an external /clock) from the first sample the clock announces."""
    if node.gate.start_time is None and not node.gate.wait:
        node.gate.start_time = node.get_clock().now()
    return node.gate.start_time is not None


class SimLockstep:
    """robot_sim's lockstep mode."""

    def _lockstep_init(self) -> None:
        p = self.p
        _drop_timer(self, self.timer)                  # the wall-clock publish tick
        self.timer = None
        self.ls_period = period_ns(p.publish_rate)
        self.ls_T = 1.0 / p.publish_rate
        self.ls_state = tuple(float(q) for q in p.initial_pose)
        self.ls_k = 0                                  # the sample the state is at
        self.ls_published = -1                         # the last sample published
        self.ls_pending = None                         # a command for sample ls_k that came before t_k
        self.ls_applied = (0.0, 0.0)                   # held over the last interval
        on_clock_steps(self, self.ls_period, self._lockstep_clock)

    def _lockstep_clock(self, k: int) -> None:
        if not _lockstep_started(self, k):
            return
        if self.ls_published < 0 and self.ls_k == 0 and k > 0 and not self.gate.wait:
            self.ls_k = k                      # external /clock, no start: the initial pose is sample k
        if k != self.ls_k or self.ls_published >= k:
            return
        if self.health.state != 'running':
            self.health.set(OK, 'running')
        self._lockstep_publish_sample()
        if self.ls_pending is not None:
            cmd, self.ls_pending = self.ls_pending, None
            self._lockstep_apply(cmd)

    def _lockstep_cmd(self, msg: Twist) -> None:
        if not is_finite_twist(msg):
            self.health.reject('rejected_nonfinite', 'ignored a cmd_vel with a non-finite field: the held '
                               'command stays for this sample')
            cmd = self.ls_applied
        else:
            self.check_limits(msg.linear.x, msg.angular.z)
            cmd = self.limits.clip(msg.linear.x, msg.angular.z)[:2]
        if self.ls_published < self.ls_k:
            self.ls_pending = cmd
            return
        self._lockstep_apply(cmd)

    def _lockstep_apply(self, cmd) -> None:
        k = self.ls_k
        self.cmd = cmd
        self._publish_applied(sim_time(stamp_ns(k, self.ls_period)))
        self.ls_state = plant_step(self.ls_state, self.ls_applied, cmd, k * self.ls_T, self.ls_T, self.plant_dt,
                                   0.0, self.disturbance, self.disturbance is not None)
        self.ls_applied = cmd
        self.ls_k = k + 1

    def _lockstep_publish_sample(self) -> None:
        k = self.ls_k
        x, y, th = self.ls_state
        mx, my, mth = self.noise.apply(self.ls_state)
        pose = self.__dict__.setdefault('ls_pose_msg', Pose2D())
        pose.x, pose.y, pose.theta = float(mx), float(my), float(mth)
        self.pose_pub.publish(pose)
        odom = self.__dict__.get('ls_odom_msg')
        if odom is None:
            odom = self.ls_odom_msg = Odometry()
            odom.header.frame_id = 'world'
            odom.child_frame_id = self.base_frame
        odom.header.stamp.sec, odom.header.stamp.nanosec = divmod(stamp_ns(k, self.ls_period), 1_000_000_000)
        odom.pose.pose.position.x = float(x)
        odom.pose.pose.position.y = float(y)
        quaternion_from_yaw(odom.pose.pose.orientation, float(wrap(th)))
        odom.twist.twist.linear.x = float(self.ls_applied[0])
        odom.twist.twist.angular.z = float(self.ls_applied[1])
        self.odom_pub.publish(odom)
        self.ls_published = k


class ReferenceLockstep:
    """leader_reference's lockstep mode."""

    def _lockstep_init(self) -> None:
        _drop_timer(self, self.timer)
        self.timer = None
        self.ls_period = period_ns(self.p.rate)
        self.ls_T = 1.0 / self.p.rate
        self.ls_last = -1
        on_clock_steps(self, self.ls_period, self._lockstep_clock)

    def on_start(self) -> None:
        if self.p.lockstep:
            self._lockstep_clock(0)

    def _lockstep_clock(self, k: int) -> None:
        if not _lockstep_started(self, k) or k <= self.ls_last:
            return
        self.ls_last = k
        if self.health.state != 'running':
            self.health.set(OK, 'running')
        ref = self.trajectory(k * self.ls_T)
        v, w, _ = self.limits.clip(ref.v, ref.w)
        cmd = Twist()
        cmd.linear.x, cmd.angular.z = float(v), float(w)
        self.cmd_pub.publish(cmd)
        msg = TwistStamped()
        msg.header.stamp = sim_time(stamp_ns(k, self.ls_period)).to_msg()
        msg.header.frame_id = self.base_frame
        msg.twist = cmd
        self.ref_pub.publish(msg)


class _Stepper:
    """The per-sample input handling the observer and the controller share."""

    def _lockstep_drop_watchdog(self) -> None:
        _drop_timer(self, getattr(self, 'timer', None))  # the wall-clock watchdog
        self.timer = None

    def _lockstep_setup(self, names) -> None:
        self._lockstep_drop_watchdog()
        self.ls_period = period_ns(self.p.rate)
        self.ls_buffer = SampleBuffer(tuple(names))
        self.ls_next = 0                               # the next sample to compute
        self.ls_seq = {}

    def _lockstep_pose(self, name: str, msg, info) -> None:
        k = self.ls_seq.setdefault(name, SeqCounter()).step(info)
        if not is_finite_pose(msg):
            self.health.reject('rejected_nonfinite', f'ignored a non-finite {name} pose: its last valid one '
                               'stands in')
            value = None
        else:
            value = (msg.x, msg.y, msg.theta)
            inp = self.__dict__.setdefault('ls_inputs', {}).get(name)
            if inp is None:
                topic = self.resolve_topic_name('pose' if name == 'own' else 'parent/pose')
                inp = self.ls_inputs[name] = Input(f'{name} pose', topic)
            if not self.plausible(inp, value, sim_time(stamp_ns(k, self.ls_period)), None, self.timeout):
                # a jump (a forged sample): never in place of a value of that sample; as a placeholder its
                # last valid one stands in, unless the sample's own value comes after it
                if name not in self.ls_buffer.samples.get(k, {}):
                    self._lockstep_put(name, k, None)
                return
        self._lockstep_put(name, k, value)

    def _lockstep_stamped(self, name: str, stamp, value) -> None:
        k = step_of(stamp.sec * 1_000_000_000 + stamp.nanosec, self.ls_period)
        if k is None or k < self.ls_next:
            self.health.reject('rejected_misdated', f'ignored a {name} message stamped off the sample grid or '
                               'for a sample already computed')
            return
        if value is not None and not all_finite(*value):
            self.health.reject('rejected_nonfinite', f'ignored a non-finite {name}: its last valid one stands in')
            value = None
        self._lockstep_put(name, k, value)

    def _lockstep_put(self, name: str, k: int, value) -> None:
        if k < self.ls_next:
            return
        self.ls_buffer.put(name, k, value)
        while True:                  # (samples exist only after the start, even if its message is late here)
            try:
                got = self.ls_buffer.take(self.ls_next)
            except LookupError as exc:
                self.health.set(ERROR, 'no_valid_input', str(exc))
                got = None
            if got is None:
                return
            k = self.ls_next
            self.ls_next += 1
            self._lockstep_compute(k, got)


class ObserverLockstep(_Stepper):
    """hgo_observer's lockstep mode."""

    def _lockstep_init(self) -> None:
        names = ('own', 'parent', 'cmd') if self.extended else ('parent',)
        self._lockstep_setup(names)
        self.ls_T = 1.0 / self.p.rate
        self.ls_cmd = SeqCounter()
        if self.extended:
            self.ls_buffer.put('cmd', 0, (0.0, 0.0))   # nothing was applied before the start

    def _lockstep_on_pose(self, inp, msg, info) -> None:
        self._lockstep_pose('own' if inp is self.own else 'parent', msg, info)

    def _lockstep_on_cmd(self, msg, info) -> None:
        k = self.ls_cmd.step(info) + 1                 # the command of sample j acts over [t_j, t_j+1]
        value = (msg.linear.x, msg.angular.z) if is_finite_twist(msg) else None
        if value is None:
            self.health.reject('rejected_nonfinite', 'ignored a non-finite own cmd_vel: the sim holds the '
                               'previous command, and so does this estimate')
        self._lockstep_put('cmd', k, value)

    def _lockstep_compute(self, k: int, got) -> None:
        if self.health.state != 'running':
            self.health.set(OK, 'running')
        own = got.get('own')
        self.estimate = observer_step(self.observer, self.extended, own, got['parent'], got.get('cmd'),
                                      self.geometry, self.ls_T)
        self.samples += 1
        self._publish(sim_time(stamp_ns(k, self.ls_period)))


class ControllerLockstep(_Stepper):
    """formation_controller's lockstep mode."""

    def _lockstep_inputs(self) -> None:
        third = 'estimate' if self.output else 'parent_applied'
        self._lockstep_setup(('own', 'parent', third))
        self.own = self.parent = self.estimate = None
        self.inputs = []
        subscribe_with_info(self, Pose2D, 'pose', lambda m, i: self._lockstep_pose('own', m, i), LOCKSTEP_QOS)
        subscribe_with_info(self, Pose2D, 'parent/pose', lambda m, i: self._lockstep_pose('parent', m, i),
                            LOCKSTEP_QOS)
        if not self.output:
            self.ls_buffer.put('parent_applied', 0, (0.0, 0.0))     # nothing was applied before the start
            self.create_subscription(TwistStamped, 'parent/cmd_vel_out', self._lockstep_parent_applied,
                                     LOCKSTEP_QOS)
        elif self.extended:
            self.create_subscription(Vector3Stamped, 'observer/disturbance', lambda m: self._lockstep_stamped(
                'estimate', m.header.stamp, (m.vector.x, m.vector.y)), LOCKSTEP_QOS)
        else:
            self.create_subscription(TwistStamped, 'observer/parent_velocity', lambda m: self._lockstep_stamped(
                'estimate', m.header.stamp, (m.twist.linear.x, m.twist.angular.z)), LOCKSTEP_QOS)

    def _lockstep_parent_applied(self, msg: TwistStamped) -> None:
        # applied over [t_j, t_j+1]: the parent's velocity as its odom of sample j + 1 reports it
        st = msg.header.stamp
        k = step_of(st.sec * 1_000_000_000 + st.nanosec, self.ls_period)
        if k is None:
            self.health.reject('rejected_misdated', 'ignored a parent cmd_vel_out stamped off the sample grid')
            return
        stamp = sim_time(stamp_ns(k + 1, self.ls_period)).to_msg()
        self._lockstep_stamped('parent_applied', stamp, (msg.twist.linear.x, msg.twist.angular.z))

    def _lockstep_compute(self, k: int, got) -> None:
        out = controller_step(self.controller, self.output, self.extended, got['own'], got['parent'],
                              got.get('parent_applied'), got.get('estimate'), self.dt)
        if not all_finite(out.v, out.w):
            self.controller.reset()
            self.health.set(ERROR, 'nonfinite_output', 'the law returned a non-finite command -> v = w = 0; '
                            'integral state reset')
            v, w = 0.0, 0.0
        else:
            if self.health.state != 'running':
                self.health.set(OK, 'running')
            v, w = out.v, out.w
        if getattr(self, 'ls_msgs', None) is None:          # reused from sample to sample
            self.ls_msgs = (Twist(), Vector3Stamped(), Vector3Stamped())
            for m in self.ls_msgs[1:]:
                m.header.frame_id = self.base_frame
        cmd, err, sl = self.ls_msgs
        cmd.linear.x, cmd.angular.z = float(v), float(w)
        self.cmd_pub.publish(cmd)
        sec, nsec = divmod(stamp_ns(k, self.ls_period), 1_000_000_000)
        err.header.stamp.sec, err.header.stamp.nanosec = sec, nsec
        err.vector.x, err.vector.y, err.vector.z = (float(q) for q in out.error)
        self.error_pub.publish(err)
        sl.header.stamp.sec, sl.header.stamp.nanosec = sec, nsec
        sl.vector.x, sl.vector.y = (float(q) for q in out.sliding)
        self.sliding_pub.publish(sl)
