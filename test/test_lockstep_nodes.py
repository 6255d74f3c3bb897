"""Lockstep nodes under an external /clock (as with `ros2 run`, no orchestrator, no /formation/start)."""
from geometry_msgs.msg import Pose2D, TwistStamped
from nav_msgs.msg import Odometry
from rclpy.time import Time
from rosgraph_msgs.msg import Clock

from test_nodes import Harness, SENSOR_QOS  # noqa: F401  (the probe harness of the node tests)
from nmr_formation.core.step import plant_step
from nmr_formation.nodes.leader_reference import LeaderReference
from nmr_formation.nodes.robot_sim import RobotSim

import pytest


@pytest.fixture
def ros():
    h = Harness()
    yield h
    h.close()


def test_sim_and_reference_step_on_an_external_clock(ros):
    """The clock jumps to t_k only after the sim acknowledged sample k - 1 (cmd_vel_out stamped t_{k-1});
    each sample's odom is stamped t_k and is plant_step of the previous one, bit for bit."""
    T = 0.01
    clock = ros.probe.create_publisher(Clock, '/clock', SENSOR_QOS)
    params = {'use_sim_time': True, 'lockstep': True}
    ros.add(RobotSim, 'leader', {**params, 'initial_pose': [0.0, 0.0, 0.0], 'publish_rate': 100.0})
    ros.add(LeaderReference, 'leader', {**params, 'trajectory': 'line', 'trajectory_params': '{"v": 0.5}',
                                        'rate': 100.0})
    odom = ros.record(Odometry, '/leader/odom')
    acks = ros.record(TwistStamped, '/leader/cmd_vel_out')
    poses = ros.record(Pose2D, '/leader/pose')
    ros.spin_for(1.5)                                 # discovery
    assert not odom                                   # nothing before the clock

    def ns(stamp):
        return stamp.sec * 1_000_000_000 + stamp.nanosec
    for k in range(1, 21):
        clock.publish(Clock(clock=Time(nanoseconds=k * 10_000_000).to_msg()))
        assert ros.spin_until(lambda: acks and ns(acks[-1][1].header.stamp) == k * 10_000_000, 10.0), k
    assert ros.spin_until(lambda: len(odom) >= 20)
    assert [ns(m.header.stamp) for _, m in odom] == [k * 10_000_000 for k in range(1, 21)]
    state = (0.0, 0.0, 0.0)
    for (_, pose), (_, ack), k in zip(poses, acks, range(1, 21)):
        assert (pose.x, pose.y, pose.theta) == state  # the measured pose (no noise) is the state, exactly
        assert (ack.twist.linear.x, ack.twist.angular.z) == (0.5, 0.0)
        applied = (0.0, 0.0) if k == 1 else (0.5, 0.0)
        state = plant_step(state, applied, (0.5, 0.0), k * T, T, 0.001)
