"""tracker: sliding-mode trajectory tracking of one robot (paper section 3.2; node `tracker`).

The node integrates the reference unicycle itself: from `reference_pose` at the start it is driven by
`make_trajectory(trajectory, trajectory_params)` (v_r(t), w_r(t), held between ticks, integrated with
`integrate_held`) and published on `reference/pose` (Pose2D).  At `rate` it calls `SlidingModeTracker`
with the latest `pose`, the reference pose and (v_r, v_r', w_r), clips (v, w) by the limits and
publishes `cmd_vel`, `tracking/error` (Vector3Stamped: e_x, e_y, e_theta) and `tracking/sliding`
(s1, s2, 0).  Before the start it publishes only the (still) reference pose; while the pose is stale
(older than `pose_timeout`) it publishes v = w = 0 and the reference keeps moving.
Writable while running: the gains `k1`, `k2`, `phi`, `d_min`, `v_max`, `w_max`, `pose_timeout`.
"""
from __future__ import annotations

import numpy as np
from geometry_msgs.msg import Pose2D, Vector3Stamped

from nmr_formation.core.kinematics import integrate_held, wrap
from nmr_formation.core.tracking import SlidingModeTracker, TrackerGains
from nmr_formation.nodes.common import SingleRobotNode
from nmr_formation.nodes.inputs import all_finite
from nmr_formation.nodes.params import limits_from
from nmr_formation.interfaces import PUBLISHER_QOS, REFERENCE_POSE, TRACKING_ERROR, TRACKING_SLIDING
from nmr_formation.nodes.process import run_node
from nmr_formation.nodes.leader_reference import build_trajectory

REFERENCE_DT = 0.001      # s, RK4 step of the reference unicycle (the plant's default step)

from nmr_formation.node_params import TRACKER as PARAMS  # ROS-free, read by nmr-formation check too



def gains_from(p) -> TrackerGains:
    return TrackerGains(k1=p.k1, k2=p.k2, phi=p.phi, d_min=p.d_min)


class TrackerNode(SingleRobotNode, name='tracker', params=PARAMS):
    def __init__(self, node_name=None, **kwargs):
        super().__init__(node_name, **kwargs)
        p = self.p
        self.law = SlidingModeTracker(gains_from(p))
        self.trajectory = build_trajectory(p.trajectory, p.trajectory_params)
        self.limits = limits_from(p.v_max, p.w_max)
        self.ref_state = np.array([p.reference_pose], dtype=float)    # (1, 3), theta unwrapped
        self.ref_t = 0.0                                               # scenario time of ref_state
        ref0 = self.trajectory(0.0)
        self.ref_cmd = (ref0.v, ref0.w)                                # (v_r, w_r) held since ref_t
        self.ref_pub = self.create_publisher(Pose2D, REFERENCE_POSE, PUBLISHER_QOS)
        self.error_pub = self.create_publisher(Vector3Stamped, TRACKING_ERROR, PUBLISHER_QOS)
        self.sliding_pub = self.create_publisher(Vector3Stamped, TRACKING_SLIDING, PUBLISHER_QOS)
        self.timer = self.create_timer(1.0 / p.rate, self._tick)
        self.get_logger().info(f'sliding-mode tracker of a {p.trajectory} reference at {p.rate:g} Hz')

    def prepare_parameters(self, p, changed):
        base = super().prepare_parameters(p, changed)
        law = SlidingModeTracker(gains_from(p))      # the law has no state: a new one
        limits = limits_from(p.v_max, p.w_max)

        def commit():
            base()
            self.law, self.limits = law, limits
        return commit

    def _advance_reference(self, t: float):
        """Move the reference unicycle to scenario time t with the held (v_r, w_r); return traj(t)."""
        if t > self.ref_t:
            v, w = self.ref_cmd
            self.ref_state = integrate_held(self.ref_state, np.array([v]), np.array([w]), self.ref_t,
                                            t - self.ref_t, REFERENCE_DT)
        self.ref_t = max(t, self.ref_t)
        ref = self.trajectory(self.ref_t)
        self.ref_cmd = (ref.v, ref.w)
        return ref

    def _tick(self) -> None:
        now = self.now()
        ref = self._advance_reference(self.gate.elapsed(now)) if self.gate.started(now) else None
        x, y, th = self.ref_state[0]
        self.ref_pub.publish(Pose2D(x=float(x), y=float(y), theta=float(wrap(th))))
        pose = self.control_tick(now)
        if pose is None or ref is None:
            return
        v, w, s, e = self.law(pose, (x, y, th), ref.v, ref.v_dot, ref.w)
        if not all_finite(v, w):
            self.stop(now, 'nonfinite_output', 'the law returned a non-finite command -> v = w = 0')
            return
        v, w, _ = self.limits.clip(v, w)
        self.publish_cmd(v, w)
        stamp = now.to_msg()
        err = Vector3Stamped()
        err.header.stamp = stamp
        err.header.frame_id = self.base_frame
        err.vector.x, err.vector.y, err.vector.z = (float(q) for q in e)
        self.error_pub.publish(err)
        sl = Vector3Stamped()
        sl.header.stamp = stamp
        sl.header.frame_id = self.base_frame
        sl.vector.x, sl.vector.y = float(s[0]), float(s[1])
        self.sliding_pub.publish(sl)


def main(args=None):
    run_node(TrackerNode, args)


if __name__ == '__main__':
    main()
