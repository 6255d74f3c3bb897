"""lockstep_clock: the simulation clock of a lockstep run (node `/clock_source`; docs/interfaces.md).

Publishes /clock (rosgraph_msgs/Clock).  Sample 0 is the start (/formation/start); afterwards it publishes
t_{k+1} = (k + 1) T as soon as every robot's sim has acknowledged sample k, i.e. published its
`cmd_vel_out` stamped t_k (the command of sample k applied), and stops after the last sample, `steps` - 1.
The acknowledgements are read raw: only their header stamp is decoded (`cdr.header_stamp_ns`).

With `recorder_lag` > 0 the clock also holds t_{k+1} while the recorder's last report on
/formation/recorded (nodes/recorder.py, every 20 samples) is more than `recorder_lag` samples behind, and
reports `done` only once it is within 20 samples of the end: the recorder is off the critical path, but a
fleet faster than its recorder would otherwise overflow the recorder's queues (without the lag bound a
20-robot recording at load average 35 lacks 136 samples of every topic).

Reports on /formation/lockstep (std_msgs/String, JSON; not recorded): `running` every 100 samples,
`done` (with the wall time from the start and the real-time factor), and `stalled` when no sample has
completed for `stall_timeout` s of wall time, naming the step and the robots whose acknowledgement is
missing, and `resumed` when a sample completes after a stall.  With `lockstep_snapshots` (`run --respawn`)
it keeps the last snapshot of every node (/formation/lockstep/snapshot, read raw: only the node name is
decoded) and puts them all in the `stalled` report, from which the orchestrator resumes a restarted node
(docs/interfaces.md, "Respawn in lockstep").  The wall clock only watches (a steady timer): while a step is pending for `resend` s it
publishes the current /clock again (rclpy's TimeSource subscribes best effort: a lost /clock would
otherwise stall the run), which no node takes as a new sample (no time jump).
"""
from __future__ import annotations

import json
import time

from rosgraph_msgs.msg import Clock
from std_msgs.msg import String

from nmr_formation.interfaces import (CLOCK_QOS, CLOCK_TOPIC, RECORDED_TOPIC, SNAPSHOT_READER_QOS, SNAPSHOT_TOPIC, STATUS_QOS,
                                      STATUS_TOPIC)
from nmr_formation.cdr import header_stamp_ns
from nmr_formation.lockstep import StepBarrier, parse_snapshot, period_ns, snapshot_key, stamp_ns, step_of
from nmr_formation.nodes.common import ShellNode
from nmr_formation.nodes.health import ERROR, OK
from nmr_formation.nodes.inputs import steady_clock
from nmr_formation.interfaces import CMD_VEL_OUT, SENSOR_QOS, robot_topic
from nmr_formation.nodes.process import run_node

PROGRESS_EVERY = 100           # samples between `running` reports
RECORDER_SLACK = 20            # `done` once the recorder reported within this many samples of the end
                               # (it reports every nodes.recorder.PROGRESS_EVERY /clock messages)

from nmr_formation.node_params import LOCKSTEP_CLOCK as PARAMS  # ROS-free, read by nmr-formation check too



class LockstepClock(ShellNode, name='clock_source', params=PARAMS):
    def __init__(self, node_name=None, **kwargs):
        super().__init__(node_name, **kwargs)
        p = self.p
        robots = [r for r in p.robots if r]
        self.period = period_ns(p.rate)
        self.barrier = StepBarrier(robots, int(p.steps))
        self.clock_pub = self.create_publisher(Clock, CLOCK_TOPIC, CLOCK_QOS)
        self.status_pub = self.create_publisher(String, STATUS_TOPIC, STATUS_QOS)
        from geometry_msgs.msg import TwistStamped
        for robot in robots:
            self.create_subscription(TwistStamped, robot_topic(robot, CMD_VEL_OUT),
                                     lambda data, r=robot: self._on_ack(r, data), SENSOR_QOS, raw=True)
        self.lag = int(p.recorder_lag)
        self.recorded_k = 0            # the last sample the recorder reported written
        self.held = False              # t_{k} not published yet: waiting for the recorder
        if self.lag:
            from std_msgs.msg import Header
            self.create_subscription(Header, RECORDED_TOPIC, self._on_recorded, 10)
        self.snapshots = {}            # node name (bytes) -> its last snapshot, serialized
        self.acks = {}                 # robot -> its last acknowledgement, serialized (kept with snapshots)
        if p.lockstep_snapshots:
            self.create_subscription(String, SNAPSHOT_TOPIC, self._on_snapshot, SNAPSHOT_READER_QOS, raw=True)
        self.t0 = None                 # wall time of the start
        self.last_progress = None      # wall time of the last completed sample
        self.last_resend = None
        self.stalled = False
        self.watch = self.create_timer(0.05, self._watch, clock=steady_clock())
        self.get_logger().info(f'lockstep clock: {len(robots)} robots, {p.steps} samples at {p.rate:g} Hz')

    def on_start(self) -> None:
        if self.t0 is None:
            self.t0 = self.last_progress = time.monotonic()
        self.health.set(OK, 'running')
        self._publish_clock(0)

    def _publish_clock(self, k: int) -> None:
        msg = Clock()
        msg.clock.sec, msg.clock.nanosec = divmod(stamp_ns(k, self.period), 1_000_000_000)
        self.clock_pub.publish(msg)

    def _status(self, state: str, **extra) -> None:
        k = self.barrier.k
        self.status_pub.publish(String(data=json.dumps({'state': state, 'step': k, 't': k * self.period * 1e-9,
                                                        **extra})))

    def _on_ack(self, robot: str, data: bytes) -> None:
        k = step_of(header_stamp_ns(data), self.period)
        if k is None:
            return
        if self.p.lockstep_snapshots:
            self.acks[robot] = data
        if self.t0 is None:                # a sim saw the start before this node did
            self.t0 = self.last_progress = time.monotonic()
        action = self.barrier.ack(robot, k)
        if action is None:
            return
        now = time.monotonic()
        self.last_progress = now
        if action == 'done':
            if self.lag and (self.barrier.n_steps - 1) - self.recorded_k > RECORDER_SLACK:
                self.held = True       # done once the recorder has (nearly) caught up: _on_recorded
                return
            self._done(now)
            return
        if self.lag and self.barrier.k - self.recorded_k > self.lag:
            self.held = True           # the recorder is behind: wait for it (_on_recorded)
            return
        self._publish_clock(self.barrier.k)
        self._progressed(now)

    def _on_snapshot(self, data: bytes) -> None:
        self.snapshots[snapshot_key(data)] = data

    def _snapshot_report(self) -> dict:
        from rclpy.serialization import deserialize_message
        out = {}
        for data in self.snapshots.values():
            node, state = parse_snapshot(deserialize_message(data, String).data)
            out[node] = state
        return out

    def _ack_report(self) -> dict:
        from geometry_msgs.msg import TwistStamped
        from rclpy.serialization import deserialize_message
        out = {}
        for robot, data in self.acks.items():
            msg = deserialize_message(data, TwistStamped)
            st = msg.header.stamp
            out[robot] = {'step': step_of(st.sec * 1_000_000_000 + st.nanosec, self.period),
                          'cmd': [msg.twist.linear.x, msg.twist.angular.z]}
        return out

    def _done(self, now: float) -> None:
        wall = now - self.t0
        sim = (self.barrier.n_steps - 1) * self.period * 1e-9
        self.health.set(OK, 'done')
        self._status('done', wall_s=wall, sim_s=sim, steps=self.barrier.n_steps,
                     real_time_factor=sim / wall if wall > 0 else None)
        self.get_logger().info(f'done: {self.barrier.n_steps} samples, {sim:g} s of simulation time in '
                               f'{wall:.2f} s (real-time factor {sim / wall:.2f})')

    def _on_recorded(self, msg) -> None:
        k = step_of(msg.stamp.sec * 1_000_000_000 + msg.stamp.nanosec, self.period)
        if k is None or k <= self.recorded_k:
            return
        self.recorded_k = k
        if self.held and self.barrier.finished:
            if (self.barrier.n_steps - 1) - self.recorded_k <= RECORDER_SLACK:
                self.held = False
                self._done(time.monotonic())
            return
        if self.held and self.barrier.k - self.recorded_k <= self.lag:
            self.held = False
            now = time.monotonic()
            self.last_progress = now
            self._publish_clock(self.barrier.k)
            self._progressed(now)

    def _progressed(self, now: float) -> None:
        if self.stalled:
            self.stalled = False
            self.health.set(OK, 'running', 'resumed')
            self._status('resumed', wall_s=now - self.t0)
        if self.barrier.k % PROGRESS_EVERY == 0:
            self._status('running', wall_s=now - self.t0)

    def _watch(self) -> None:
        if self.t0 is None or (self.barrier.finished and not self.held):
            return
        now = time.monotonic()
        idle = now - self.last_progress
        if (not self.held and idle >= self.p.resend
                and (self.last_resend is None or now - self.last_resend >= self.p.resend)):
            self.last_resend = now
            self._publish_clock(self.barrier.k)
        if idle >= self.p.stall_timeout and not self.stalled:
            self.stalled = True
            missing = ['recorder'] if self.held else self.barrier.missing()
            self.health.set(ERROR, 'stalled', f'sample {self.barrier.k} not acknowledged by '
                            f'{", ".join(missing)} for {idle:.2f} s')
            extra = ({'snapshots': self._snapshot_report(), 'acks': self._ack_report()}
                     if self.p.lockstep_snapshots else {})
            self._status('stalled', missing=missing, idle_s=idle, **extra)


def main(args=None):
    run_node(LockstepClock, args)


if __name__ == '__main__':
    main()
