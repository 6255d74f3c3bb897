"""leader_reference: drives the leader open-loop along a reference trajectory (node `reference`).

At `rate` it evaluates `make_trajectory` at the scenario time t (seconds since the start), clips (v, w)
by the limits and publishes it on `cmd_vel` (geometry_msgs/Twist) and `reference`
(geometry_msgs/TwistStamped, header stamp = now).  Before the start it publishes nothing.
Writable while running: `v_max`, `w_max`.
"""
from __future__ import annotations

import json

from geometry_msgs.msg import Twist, TwistStamped

from nmr_formation.core.trajectories import make_trajectory
from nmr_formation.nodes.common import ShellNode
from nmr_formation.nodes.health import OK
from nmr_formation.nodes.params import ConfigError, limits_from
from nmr_formation.interfaces import CMD_VEL, PUBLISHER_QOS, REFERENCE
from nmr_formation.nodes.lockstep_nodes import ReferenceLockstep
from nmr_formation.nodes.process import run_node

from nmr_formation.node_params import LEADER_REFERENCE as PARAMS  # ROS-free, read by nmr-formation check too


def build_trajectory(kind: str, params_json: str):
    """make_trajectory from the `trajectory` and `trajectory_params` parameters; ConfigError if bad."""
    try:
        params = json.loads(params_json) if params_json.strip() else {}
    except json.JSONDecodeError as exc:
        raise ConfigError(f'parameter trajectory_params: not valid JSON ({exc})') from None
    if not isinstance(params, dict):
        raise ConfigError(f'parameter trajectory_params: must be a JSON object, got {params_json!r}')
    try:
        traj = make_trajectory({**params, 'type': kind})
        traj(0.0)
    except (TypeError, ValueError, KeyError, ZeroDivisionError) as exc:
        raise ConfigError(f'parameters trajectory={kind!r}, trajectory_params={params_json!r}: {exc}') from None
    return traj


class LeaderReference(ReferenceLockstep, ShellNode, name='reference', params=PARAMS):
    def __init__(self, node_name=None, **kwargs):
        super().__init__(node_name, **kwargs)
        p = self.p
        self.trajectory = build_trajectory(p.trajectory, p.trajectory_params)
        self.limits = limits_from(p.v_max, p.w_max)
        self.cmd_pub = self.create_publisher(Twist, CMD_VEL, PUBLISHER_QOS)
        self.ref_pub = self.create_publisher(TwistStamped, REFERENCE, PUBLISHER_QOS)
        self.timer = self.create_timer(1.0 / p.rate, self._tick)
        if p.lockstep:
            self._lockstep_init()
        self.get_logger().info(f'trajectory {p.trajectory} {p.trajectory_params} at {p.rate:g} Hz')

    def prepare_parameters(self, p, changed):
        base = super().prepare_parameters(p, changed)
        limits = limits_from(p.v_max, p.w_max)

        def commit():
            base()
            self.limits = limits
        return commit

    def _tick(self) -> None:
        now = self.now()
        if not self.gate.started(now):
            return
        if self.health.state != 'running':
            self.health.set(OK, 'running')
        ref = self.trajectory(self.gate.elapsed(now))
        v, w, _ = self.limits.clip(ref.v, ref.w)
        cmd = Twist()
        cmd.linear.x, cmd.angular.z = float(v), float(w)
        self.cmd_pub.publish(cmd)
        msg = TwistStamped()
        msg.header.stamp = now.to_msg()
        msg.header.frame_id = self.base_frame
        msg.twist = cmd
        self.ref_pub.publish(msg)


def main(args=None):
    run_node(LeaderReference, args)


if __name__ == '__main__':
    main()
