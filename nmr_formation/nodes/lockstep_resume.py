"""Respawn in lockstep (docs/interfaces.md, "Respawn in lockstep"), shared by every lockstep node.

With `lockstep_snapshots: true` every node publishes its state on /formation/lockstep/snapshot once per
step, *before* the outputs it describes (so whatever a node published is in its last snapshot); with
`lockstep_resume: <file>` a restarted node restores its last snapshot, waits until its endpoints are
matched, then rejoins at the stalled step (`LockstepResume`; each node's `_resume` says how).
"""
from __future__ import annotations

from rclpy.clock import ClockType
from rclpy.time import Time

from nmr_formation.interfaces import SNAPSHOT_TOPIC
from nmr_formation.lockstep import Resume, snapshot_text
from nmr_formation.nodes.health import ERROR, OK
from nmr_formation.nodes.inputs import steady_clock
from nmr_formation.interfaces import SENSOR_QOS

RESUME_GRACE = 1.0        # s (wall) a restarted node waits once its endpoints are matched before it acts: the
                          # peers' side of the discovery (their writers learning of its readers) is not visible


def sim_time(ns: int) -> Time:
    return Time(nanoseconds=ns, clock_type=ClockType.ROS_TIME)


def drop_timer(node, timer) -> None:
    if timer is not None:
        timer.cancel()
        node.destroy_timer(timer)


class LockstepResume:
    """Snapshots and the restart of a node in lockstep (shared by every lockstep node)."""

    def _resume_init(self, publishers=()) -> Resume | None:
        """Snapshot publisher (`lockstep_snapshots`) and, for a restarted node (`lockstep_resume`), its resume
        file: the gate counts as started (the run did), and `_resume_check` runs until the node acts."""
        self.ls_fqn = self.get_fully_qualified_name()
        self.ls_snap = None
        if self.p.lockstep_snapshots:
            from std_msgs.msg import String
            self.ls_snap = self.create_publisher(String, SNAPSHOT_TOPIC, SENSOR_QOS)
            self.ls_snap_msg = String()
        self.ls_resume = None
        if not self.p.lockstep_resume:
            return None
        self.ls_resume = Resume.load(self.p.lockstep_resume)
        if self.ls_resume.node != self.ls_fqn or self.ls_fqn not in self.ls_resume.snapshots:
            raise RuntimeError(f'parameter lockstep_resume: {self.p.lockstep_resume} holds no snapshot of '
                               f'{self.ls_fqn}')
        self.gate.start_time = sim_time(0)
        self.gate.run_id = self.ls_resume.run_id
        self.ls_matched_since = None
        self.ls_resume_publishers = publishers
        self.ls_resume_timer = self.create_timer(0.05, self._resume_check, clock=steady_clock())
        self.health.set(OK, 'resuming', f'restarted: rejoins at sample {self.ls_resume.step}')
        return self.ls_resume

    def _publish_snapshot(self, state: dict) -> None:
        if self.ls_snap is not None:
            self.ls_snap_msg.data = snapshot_text(self.ls_fqn, state)
            self.ls_snap.publish(self.ls_snap_msg)

    def _resume_check(self) -> None:
        import time
        r = self.ls_resume
        pubs = [getattr(self, name) for name in self.ls_resume_publishers]
        unmatched = ([sub.topic_name for sub in self.subscriptions
                      if sub.get_publisher_count() < max(1, r.writers.get(sub.topic_name, 0))]
                     + [pub.topic_name for pub in pubs
                        if pub.get_subscription_count() < max(1, r.readers.get(pub.topic_name, 0))])
        now = time.monotonic()
        if unmatched:
            if self.ls_matched_since is not None or not hasattr(self, 'ls_unmatched_logged'):
                self.ls_unmatched_logged = True
                self.get_logger().info(f'resuming: waiting for {", ".join(unmatched)}')
            self.ls_matched_since = None
            return
        if self.ls_matched_since is None:
            self.ls_matched_since = now
        if now - self.ls_matched_since < RESUME_GRACE:
            return
        drop_timer(self, self.ls_resume_timer)
        resume, self.ls_resume = self.ls_resume, None
        self.get_logger().info(f'resuming at sample {resume.step} from the snapshot of sample '
                               f'{resume.own["step"]}')
        try:
            self._resume(resume)
        except LookupError as exc:
            self.health.set(ERROR, 'resume_failed', str(exc))
            self.get_logger().error(f'cannot resume: {exc}')

    def _resumed_input(self, resume: Resume, node: str, what: str, k: int):
        value = resume.output(node, what, k)
        if value is None:
            raise LookupError(f'no {what} of sample {k} in the snapshot of {node}')
        return tuple(float(q) for q in value)


def commander_of(resume: Resume, ns: str) -> str:
    """The node that sends a robot's cmd_vel: its controller (a follower) or its leader_reference."""
    return f'{ns}/controller' if f'{ns}/controller' in resume.snapshots else f'{ns}/reference'

