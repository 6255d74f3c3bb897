"""stabilizer: point stabilisation of one robot to the origin (paper section 3.1; node `stabilizer`).

At `rate` it calls `ChainedFormSMC` on the latest `pose` (geometry_msgs/Pose2D), clips (v, w) by the
limits and publishes `cmd_vel` and `stabilizer/error` (Vector3Stamped: x, y, x0 = wrapped heading).
Before the start it publishes nothing; while the pose is stale (older than `pose_timeout`) it publishes
v = w = 0 and, after a stop longer than 1 s, restarts the law (its kick logic) on the next fresh pose.
Writable while running: the gains `k0`, `eps0`, `lam`, `a`, `phi` (lam > k0, as at start-up), `v_max`,
`w_max`, `pose_timeout`.
"""
from __future__ import annotations

from geometry_msgs.msg import Vector3Stamped

from nmr_formation.core.kinematics import wrap
from nmr_formation.core.stabilization import ChainedFormSMC, StabilizerGains, check_gains
from nmr_formation.nodes.common import SingleRobotNode
from nmr_formation.nodes.inputs import all_finite
from nmr_formation.nodes.params import ConfigError, limits_from
from nmr_formation.interfaces import PUBLISHER_QOS, STABILIZER_ERROR
from nmr_formation.nodes.process import run_node


from nmr_formation.node_params import STABILIZER as PARAMS  # ROS-free, read by nmr-formation check too



def gains_from(p) -> StabilizerGains:
    return StabilizerGains(k0=p.k0, eps0=p.eps0, lam=p.lam, a=p.a, phi=p.phi)


class StabilizerNode(SingleRobotNode, name='stabilizer', params=PARAMS):
    def __init__(self, node_name=None, **kwargs):
        super().__init__(node_name, **kwargs)
        p = self.p
        try:
            self.law = ChainedFormSMC(gains_from(p))
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        self.limits = limits_from(p.v_max, p.w_max)
        self.error_pub = self.create_publisher(Vector3Stamped, STABILIZER_ERROR, PUBLISHER_QOS)
        self.timer = self.create_timer(1.0 / p.rate, self._tick)
        self.get_logger().info(f'chained-form SMC to the origin at {p.rate:g} Hz')

    def prepare_parameters(self, p, changed):
        base = super().prepare_parameters(p, changed)
        gains = gains_from(p)
        check_gains(gains)                   # what the law refuses (lam > k0) is refused here
        limits = limits_from(p.v_max, p.w_max)

        def commit():
            base()
            self.law.set_gains(gains)
            self.limits = limits
        return commit

    def on_reset(self) -> None:
        self.law.reset()

    def _tick(self) -> None:
        now = self.now()
        pose = self.control_tick(now)
        if pose is None:
            return
        v, w, _s = self.law(*pose)
        if not all_finite(v, w):
            self.law.reset()
            self.stop(now, 'nonfinite_output', 'the law returned a non-finite command -> v = w = 0')
            return
        v, w, _ = self.limits.clip(v, w)
        self.publish_cmd(v, w)
        msg = Vector3Stamped()
        msg.header.stamp = now.to_msg()
        msg.header.frame_id = 'world'
        msg.vector.x, msg.vector.y, msg.vector.z = float(pose[0]), float(pose[1]), float(wrap(pose[2]))
        self.error_pub.publish(msg)


def main(args=None):
    run_node(StabilizerNode, args)


if __name__ == '__main__':
    main()
