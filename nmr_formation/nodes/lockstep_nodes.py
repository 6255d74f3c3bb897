"""The nodes' lockstep mode (parameter `lockstep: true`, with `use_sim_time: true`): docs/interfaces.md.

Each node class mixes in its part here; the node file only branches on `self.p.lockstep`.  In lockstep a
node computes once per sample k, on the inputs of that sample only (`nmr_formation.lockstep.SampleBuffer`),
with exactly the calls of the headless reference (`nmr_formation.core.step`); no timer or wall clock is in
the path.  Sample k is announced by the node clock reaching t_k = k T (a /clock jump; k = 0 is the start).

* robot_sim: at t_k publishes `odom` (stamp t_k, twist = the command applied over the last interval) and
  `pose` (the measured pose, heading not wrapped: the very floats the reference's controllers see);
  on its command for sample k publishes `cmd_vel_out` (stamp t_k: the acknowledgement the clock waits
  for) and integrates to t_{k+1}.  A command that arrives before t_k (the leader's) waits for t_k.
* leader_reference: at t_k, the clipped trajectory at t_k on `reference` (stamp t_k) and `cmd_vel`.
* hgo_observer: on own pose k, parent pose k (and, HGO-B, its own cmd_vel of sample k - 1, the input
  applied over the last interval) publishes the estimate stamped t_k.
* formation_controller: on own pose k, parent pose k and the parent's applied v, w over the last interval
  (state feedback: its `cmd_vel_out` of sample k - 1, a TwistStamped, lighter to take than odom k, which
  holds the same floats) or the estimate k (output feedback) publishes formation/error,
  formation/sliding (t_k) and cmd_vel.  Published messages are reused from sample to sample (constructing an
  Odometry costs ~80 us in Python).

A non-finite input is counted (`rejected_nonfinite`) and replaced by that input's last valid value; a
stamped input off the sample grid, or of a sample already computed, is counted (`rejected_misdated`) and
dropped: neither stalls the step.  A pose that jumps farther than the robot can move in the samples since
the last accepted one (`ShellNode.plausible`, judged by sample numbers) is counted (`rejected_jump`) and
dropped without moving the topic's sample count (`SeqCounter.restore`): the genuine sample still comes.

Respawn (docs/interfaces.md, "Respawn in lockstep"): with `lockstep_snapshots: true` every node publishes
its state on /formation/lockstep/snapshot once per step, *before* the outputs it describes (so whatever a
node published is in its last snapshot), and the output the step goes on with (a sim's pose, a commander's
cmd_vel) after its stamped outputs (so a step that went on had all of them); with `lockstep_resume: <file>`
a restarted node restores its last snapshot, waits until its endpoints are matched, then rejoins at the
stalled step (`nodes.lockstep_resume`).
"""
from __future__ import annotations

from geometry_msgs.msg import Pose2D, Twist, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry
from rclpy.clock import JumpThreshold
from rclpy.duration import Duration

from nmr_formation.core.kinematics import wrap
from nmr_formation.core.step import (controller_state, controller_step, noise_state, observer_state, observer_step,
                                     plant_step, set_controller_state, set_noise_state, set_observer_state)
from nmr_formation.lockstep import Resume, SampleBuffer, SeqCounter, last_two, period_ns, stamp_ns, step_of
from nmr_formation.nodes.health import ERROR, OK
from nmr_formation.nodes.inputs import (Input, all_finite, is_finite_pose, is_finite_twist, quaternion_from_yaw,
                                        subscribe_with_info)
from nmr_formation.nodes.lockstep_resume import LockstepResume, commander_of, drop_timer, sim_time
from nmr_formation.interfaces import (CMD_VEL_OUT, OBSERVER_DISTURBANCE, OBSERVER_PARENT_VELOCITY, POSE,
                                      SENSOR_QOS, parent_topic)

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


def _lockstep_started(node, k: int) -> bool:
    """Whether sample k may be computed: after /formation/start, or (`wait_for_start: false`, e.g. `ros2 run`
    under an external /clock) from the first sample the clock announces."""
    if node.gate.start_time is None and not node.gate.wait:
        node.gate.start_time = node.get_clock().now()
    return node.gate.start_time is not None


class SimLockstep(LockstepResume):
    """robot_sim's lockstep mode."""

    def _lockstep_init(self) -> None:
        p = self.p
        drop_timer(self, self.timer)                  # the wall-clock publish tick
        self.timer = None
        self.ls_period = period_ns(p.publish_rate)
        self.ls_T = 1.0 / p.publish_rate
        self.ls_state = tuple(float(q) for q in p.initial_pose)
        self.ls_k = 0                                  # the sample the state is at
        self.ls_published = -1                         # the last sample published
        self.ls_pending = None                         # a command for sample ls_k that came before t_k
        self.ls_applied = (0.0, 0.0)                   # held over the last interval
        resume = self._resume_init(('pose_pub', 'odom_pub', 'applied_pub'))
        if resume is not None:                         # the state of its last snapshot (sample j published)
            snap = resume.own
            self.ls_k = self.ls_published = int(snap['step'])
            self.ls_state = tuple(float(q) for q in snap['state'])
            self.ls_applied = tuple(float(q) for q in snap['applied'])
            set_noise_state(self.noise, snap['noise'])
        on_clock_steps(self, self.ls_period, self._lockstep_clock)

    def _resume(self, resume: Resume) -> None:
        """Rejoin at the stalled sample c from the snapshot of sample j (pose j published, command j not
        applied): j = c: apply command c if the commander sent it (from its snapshot), else wait for it;
        j = c - 1 (command j applied, then the sim died): apply command j again (acknowledged again), and
        publish sample c now that /clock reads t_c."""
        j, c = self.ls_k, resume.step
        commander = commander_of(resume, self.get_namespace())
        if j == c:
            if self.ls_pending is None:
                cmd = resume.command(commander, c)
                if cmd is not None:
                    self._lockstep_apply(self._lockstep_clip(*cmd))
            else:
                cmd, self.ls_pending = self.ls_pending, None
                self._lockstep_apply(cmd)
        elif j == c - 1:
            cmd = resume.command(commander, j)
            if cmd is None:
                raise LookupError(f'no command of sample {j} in the snapshot of {commander}')
            self._lockstep_apply(self._lockstep_clip(*cmd))
            k = step_of(self.get_clock().now().nanoseconds, self.ls_period)
            if k == c:
                self._lockstep_clock(c)
        else:
            raise LookupError(f'the snapshot is of sample {j}, the run stalled at {c}')

    def _lockstep_clock(self, k: int) -> None:
        if self.ls_resume is not None or not _lockstep_started(self, k):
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

    def _lockstep_clip(self, v: float, w: float):
        if not all_finite(v, w):
            self.health.reject('rejected_nonfinite', 'ignored a cmd_vel with a non-finite field: the held '
                               'command stays for this sample')
            return self.ls_applied
        self.check_limits(v, w)
        return self.limits.clip(v, w)[:2]

    def _lockstep_cmd(self, msg: Twist) -> None:
        cmd = self._lockstep_clip(msg.linear.x, msg.angular.z)
        if self.ls_resume is not None or self.ls_published < self.ls_k:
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
        if self.ls_snap is not None:
            self._publish_snapshot({'step': k, 'state': list(self.ls_state), 'applied': list(self.ls_applied),
                                    'noise': noise_state(self.noise), 'pose': [float(mx), float(my), float(mth)]})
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
        # the pose last: it is what the step goes on with (ControllerLockstep._lockstep_publish)
        pose = self.__dict__.setdefault('ls_pose_msg', Pose2D())
        pose.x, pose.y, pose.theta = float(mx), float(my), float(mth)
        self.pose_pub.publish(pose)
        self.ls_published = k


class ReferenceLockstep(LockstepResume):
    """leader_reference's lockstep mode."""

    def _lockstep_init(self) -> None:
        drop_timer(self, self.timer)
        self.timer = None
        self.ls_period = period_ns(self.p.rate)
        self.ls_T = 1.0 / self.p.rate
        self.ls_last = -1
        self.ls_cmds = {}
        resume = self._resume_init(('cmd_pub', 'ref_pub'))
        if resume is not None:
            self.ls_last = int(resume.own['step'])
            self.ls_cmds = dict(resume.own['cmd'])
        on_clock_steps(self, self.ls_period, self._lockstep_clock)

    def _resume(self, resume: Resume) -> None:
        """Stateless: send the command of the stalled sample c unless the leader's sim acknowledged it."""
        c = resume.step
        self.ls_last = c - 1 if self.robot in resume.missing else c
        if step_of(self.get_clock().now().nanoseconds, self.ls_period) == c:
            self._lockstep_clock(c)

    def on_start(self) -> None:
        if self.p.lockstep:
            self._lockstep_clock(0)

    def _lockstep_clock(self, k: int) -> None:
        if self.ls_resume is not None or not _lockstep_started(self, k) or k <= self.ls_last:
            return
        self.ls_last = k
        if self.health.state != 'running':
            self.health.set(OK, 'running')
        ref = self.trajectory(k * self.ls_T)
        v, w, _ = self.limits.clip(ref.v, ref.w)
        if self.ls_snap is not None:
            self.ls_cmds = last_two(self.ls_cmds, k, (v, w))
            self._publish_snapshot({'step': k, 'cmd': self.ls_cmds})
        cmd = Twist()
        cmd.linear.x, cmd.angular.z = float(v), float(w)
        msg = TwistStamped()                   # the stamped output first, cmd_vel last (ControllerLockstep)
        msg.header.stamp = sim_time(stamp_ns(k, self.ls_period)).to_msg()
        msg.header.frame_id = self.base_frame
        msg.twist = cmd
        self.ref_pub.publish(msg)
        self.cmd_pub.publish(cmd)


class _Stepper(LockstepResume):
    """The per-sample input handling the observer and the controller share."""

    def _lockstep_drop_watchdog(self) -> None:
        drop_timer(self, getattr(self, 'timer', None))  # the wall-clock watchdog
        self.timer = None

    def _lockstep_setup(self, names, publishers) -> Resume | None:
        self._lockstep_drop_watchdog()
        self.ls_period = period_ns(self.p.rate)
        self.ls_buffer = SampleBuffer(tuple(names))
        self.ls_next = 0                               # the next sample to compute
        self.ls_seq = {}
        self.ls_first_pose = None                      # a restarted node: the step of the next pose to come
        resume = self._resume_init(publishers)
        if resume is not None:
            snap = resume.own
            self.ls_next = int(snap['step']) + 1
            self.ls_buffer.last = {name: tuple(v) for name, v in snap['last'].items()}
            # the sims published sample c before the stall: the next pose of each is that of c + 1
            self.ls_first_pose = resume.step + 1
        return resume

    def _resume_stepper(self, resume: Resume, inputs, republish) -> None:
        """Rejoin at the stalled sample c: not yet computed (next = c): its inputs from the snapshots of their
        publishers (the samples were delivered before this process existed); computed (next = c + 1): its
        outputs again if the own robot still misses its acknowledgement (they never arrived)."""
        c = resume.step
        if self.ls_next == c:
            values = {name: self._resumed_input(resume, node, what, k) for name, (node, what, k) in inputs.items()}
            for name, value in values.items():
                self._lockstep_put(name, c, value)
        elif self.ls_next == c + 1:
            if self.robot in resume.missing:
                republish()
        else:
            raise LookupError(f'the snapshot is of sample {self.ls_next - 1}, the run stalled at {c}')
        self._lockstep_put(None, self.ls_next, None)  # compute what the buffer holds (inputs of the wait)

    def _lockstep_pose(self, name: str, msg, info) -> None:
        counter = self.ls_seq.setdefault(name, SeqCounter(self.ls_first_pose))
        before = counter.state()
        k = counter.step(info)
        if not is_finite_pose(msg):
            self.health.reject('rejected_nonfinite', f'ignored a non-finite {name} pose: its last valid one '
                               'stands in')
            value = None
        else:
            value = (msg.x, msg.y, msg.theta)
            inp = self.__dict__.setdefault('ls_inputs', {}).get(name)
            if inp is None:
                topic = self.resolve_topic_name(POSE if name == 'own' else parent_topic(POSE))
                inp = self.ls_inputs[name] = Input(f'{name} pose', topic)
            if not self.plausible(inp, value, sim_time(stamp_ns(k, self.ls_period)), None, self.timeout):
                # a jump (a forged sample, a second writer on the topic): dropped, and its sequence number
                # does not move the genuine writer's count, so the genuine sample of that step still comes
                # (a placeholder here let a forger whose numbering met the current step stand in for it)
                counter.restore(before)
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

    def _lockstep_put(self, name: str | None, k: int, value) -> None:
        if k < self.ls_next:
            return
        if name is not None:
            self.ls_buffer.put(name, k, value)
        if self.ls_resume is not None:
            return                   # restarted, not resumed yet: only collect (`_resume_stepper`)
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
        resume = self._lockstep_setup(names, ('pub',))
        self.ls_T = 1.0 / self.p.rate
        self.ls_cmd = SeqCounter()
        if resume is None and self.extended:
            self.ls_buffer.put('cmd', 0, (0.0, 0.0))   # nothing was applied before the start
        if resume is not None:
            snap = resume.own
            set_observer_state(self.observer, snap['observer'])
            self.samples = int(snap['samples'])
            self.estimate = tuple(snap['estimate'])
            self.ls_cmd = SeqCounter(resume.step)    # the controller's next command is that of sample c

    def _resume(self, resume: Resume) -> None:
        ns, c = self.get_namespace(), resume.step
        parent = f'/{self.p.parent}/sim'
        inputs = {'parent': (parent, POSE, c)}
        if self.extended:
            inputs['own'] = (f'{ns}/sim', POSE, c)
            if c > 0 and self.ls_next == c:
                cmd = resume.command(f'{ns}/controller', c - 1)
                if cmd is None:
                    raise LookupError(f'no command of sample {c - 1} in the snapshot of {ns}/controller')
                self._lockstep_put('cmd', c, cmd)
            elif self.ls_next == c:
                self._lockstep_put('cmd', 0, (0.0, 0.0))
        self._resume_stepper(resume, inputs, lambda: self._publish(sim_time(stamp_ns(c, self.ls_period))))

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
        if self.ls_snap is not None:
            self._publish_snapshot({'step': k, 'observer': observer_state(self.observer), 'samples': self.samples,
                                    'estimate': [float(q) for q in self.estimate],
                                    'last': {n: list(v) for n, v in self.ls_buffer.last.items()}})
        self._publish(sim_time(stamp_ns(k, self.ls_period)))


class ControllerLockstep(_Stepper):
    """formation_controller's lockstep mode."""

    def _lockstep_inputs(self) -> None:
        third = 'estimate' if self.output else 'parent_applied'
        resume = self._lockstep_setup(('own', 'parent', third), ('cmd_pub', 'error_pub', 'sliding_pub'))
        self.ls_cmds = {}
        if resume is not None:
            set_controller_state(self.controller, resume.own['ism'])
            self.ls_cmds = dict(resume.own['cmd'])
        self.own = self.parent = self.estimate = None
        self.inputs = []
        subscribe_with_info(self, Pose2D, POSE, lambda m, i: self._lockstep_pose('own', m, i), LOCKSTEP_QOS)
        subscribe_with_info(self, Pose2D, parent_topic(POSE), lambda m, i: self._lockstep_pose('parent', m, i),
                            LOCKSTEP_QOS)
        if not self.output:
            if resume is None:
                self.ls_buffer.put('parent_applied', 0, (0.0, 0.0))     # nothing was applied before the start
            self.create_subscription(TwistStamped, parent_topic(CMD_VEL_OUT), self._lockstep_parent_applied,
                                     LOCKSTEP_QOS)
        elif self.extended:
            self.create_subscription(Vector3Stamped, OBSERVER_DISTURBANCE, lambda m: self._lockstep_stamped(
                'estimate', m.header.stamp, (m.vector.x, m.vector.y)), LOCKSTEP_QOS)
        else:
            self.create_subscription(TwistStamped, OBSERVER_PARENT_VELOCITY, lambda m: self._lockstep_stamped(
                'estimate', m.header.stamp, (m.twist.linear.x, m.twist.angular.z)), LOCKSTEP_QOS)

    def _resume(self, resume: Resume) -> None:
        ns, c = self.get_namespace(), resume.step
        parent = f'/{self.p.parent}/sim'
        inputs = {'own': (f'{ns}/sim', POSE, c), 'parent': (parent, POSE, c)}
        if self.output:
            inputs['estimate'] = (f'{ns}/observer', 'estimate', c)
        else:
            inputs['parent_applied'] = (parent, 'applied', c)       # held over [t_c-1, t_c]

        def republish():
            own = resume.own
            self._lockstep_publish(c, self.ls_cmds[str(c)], own['error'], own['sliding'])
        self._resume_stepper(resume, inputs, republish)
        # the parent's acknowledgement of c (its applied v, w over [t_c, t_c+1], an input of c + 1) may have
        # been sent before this process existed: the clock kept it
        applied = None if self.output else resume.applied(self.p.parent, c)
        if applied is not None:
            self._lockstep_put('parent_applied', c + 1, applied)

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
        error, sliding = [float(q) for q in out.error], [float(q) for q in out.sliding]
        if self.ls_snap is not None:             # before the outputs it records (module doc)
            self.ls_cmds = last_two(self.ls_cmds, k, (v, w))
            self._publish_snapshot({'step': k, 'ism': controller_state(self.controller), 'cmd': self.ls_cmds,
                                    'error': error, 'sliding': sliding,
                                    'last': {n: list(q) for n, q in self.ls_buffer.last.items()}})
        self._lockstep_publish(k, (v, w), error, sliding)

    def _lockstep_publish(self, k: int, cmd_vw, error, sliding) -> None:
        """The outputs of sample k: the stamped ones first, cmd_vel last.  cmd_vel is what completes the
        step (the sim applies it and acknowledges), so a step that completed had every output of this node
        published; a node killed between them has its robot's acknowledgement missing and, restarted,
        publishes all of them again (module doc)."""
        if getattr(self, 'ls_msgs', None) is None:          # reused from sample to sample
            self.ls_msgs = (Twist(), Vector3Stamped(), Vector3Stamped())
            for m in self.ls_msgs[1:]:
                m.header.frame_id = self.base_frame
        cmd, err, sl = self.ls_msgs
        sec, nsec = divmod(stamp_ns(k, self.ls_period), 1_000_000_000)
        err.header.stamp.sec, err.header.stamp.nanosec = sec, nsec
        err.vector.x, err.vector.y, err.vector.z = error
        self.error_pub.publish(err)
        sl.header.stamp.sec, sl.header.stamp.nanosec = sec, nsec
        sl.vector.x, sl.vector.y = sliding
        self.sliding_pub.publish(sl)
        cmd.linear.x, cmd.angular.z = float(cmd_vw[0]), float(cmd_vw[1])
        self.cmd_pub.publish(cmd)
