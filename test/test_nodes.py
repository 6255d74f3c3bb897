"""The ROS nodes, composed in one process (one executor, a fresh context and DDS domain per test).

All waits are on events (a message, a diagnostic) with generous wall-clock timeouts; nothing asserts on
timing, so the tests pass on a loaded machine, only slower.
"""
import itertools
import math
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'   # before any rclpy context exists

import node_harness  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import Pose2D, Twist, TwistStamped, Vector3Stamped  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.time import Duration, Time  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from std_msgs.msg import Header  # noqa: E402

from nmr_formation.core.formation import Geometry, parent_term  # noqa: E402
from nmr_formation.nodes.inputs import pose_from_odom, quaternion_from_yaw  # noqa: E402
from nmr_formation.interfaces import LATCHED_QOS, SENSOR_QOS  # noqa: E402
from nmr_formation.nodes.formation_controller import FormationControllerNode  # noqa: E402
from nmr_formation.nodes.hgo_observer import HgoObserverNode  # noqa: E402
from nmr_formation.orchestrator import pick_domain_id  # noqa: E402
from nmr_formation.nodes.leader_reference import LeaderReference  # noqa: E402
from nmr_formation.nodes.robot_sim import RobotSim  # noqa: E402
from nmr_formation.nodes.stabilizer import StabilizerNode  # noqa: E402
from nmr_formation.nodes.tracker import TrackerNode  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
_domains = itertools.count()
OK, WARN, ERROR = 0, 1, 2


def unique_domain() -> int:
    return pick_domain_id(seed=os.getpid() + 7 * next(_domains))


class Harness(node_harness.Harness):
    """node_harness.Harness with recording boxes and the start message."""

    def __init__(self):
        super().__init__(unique_domain())
        self.received = {}

    def record(self, msg_type, topic, qos=SENSOR_QOS):
        """Keep every message on `topic` in self.received[topic] (as (wall time, msg))."""
        box = self.received.setdefault(topic, [])
        self.probe.create_subscription(msg_type, topic, lambda m: box.append((time.monotonic(), m)), qos)
        return box

    def start(self, run_id='test'):
        pub = self.probe.create_publisher(Header, '/formation/start', LATCHED_QOS)
        pub.publish(Header(stamp=self.probe.get_clock().now().to_msg(), frame_id=run_id))
        return pub


@pytest.fixture
def ros():
    h = Harness()
    yield h
    h.close()


def diag_of(box, name):
    """The latest DiagnosticStatus named `name` in a recorded /diagnostics box, or None."""
    for _, arr in reversed(box):
        for st in arr.status:
            if st.name == name:
                return st
    return None


def diag_values(status):
    return {kv.key: kv.value for kv in status.values}


def diag_until(ros, box, name, cond):
    """Spin until the latest status of `name` satisfies cond(status, values)."""
    def ok():
        st = diag_of(box, name)
        return st is not None and cond(st, diag_values(st))
    return ros.spin_until(ok)


def level(status):
    return status.level[0]


def twist(v, w):
    msg = Twist()
    msg.linear.x, msg.angular.z = float(v), float(w)
    return msg


# -- robot_sim ------------------------------------------------------------------------------------------

def test_sim_follows_leader_reference_with_limits(ros):
    """Pose moves along the heading; odom twist = the clipped command; frames as in the contract."""
    th0 = 0.7
    ros.add(RobotSim, 'leader', {'initial_pose': [1.0, -2.0, th0]})
    ros.add(LeaderReference, 'leader', {'trajectory': 'line', 'trajectory_params': '{"v": 1.0}',
                                        'v_max': 0.4})
    odom = ros.record(Odometry, '/leader/odom')
    poses = ros.record(Pose2D, '/leader/pose')
    refs = ros.record(TwistStamped, '/leader/reference')

    def travelled():
        x, y, _ = pose_from_odom(odom[-1][1])
        return math.hypot(x - 1.0, y + 2.0)
    assert ros.spin_until(lambda: odom and travelled() > 0.2)
    msg = odom[-1][1]
    assert msg.header.frame_id == 'world' and msg.child_frame_id == 'leader/base_link'
    assert msg.twist.twist.linear.x == pytest.approx(0.4) and msg.twist.twist.angular.z == 0.0
    x, y, th = pose_from_odom(msg)
    assert th == pytest.approx(th0, abs=1e-9)
    # a straight line along the initial heading
    assert (x - 1.0) * math.sin(th0) - (y + 2.0) * math.cos(th0) == pytest.approx(0.0, abs=1e-9)
    assert (x - 1.0) * math.cos(th0) + (y + 2.0) * math.sin(th0) > 0.2
    assert refs and refs[-1][1].twist.linear.x == pytest.approx(0.4)
    p = poses[-1][1]
    assert p.theta == pytest.approx(th0, abs=1e-9)      # no noise configured


def test_sim_time(ros):
    """With use_sim_time every node runs on /clock: stamps, the start and the integration."""
    sim_time = {'ns': 10 * 10**9}
    clock = ros.probe.create_publisher(Clock, '/clock', SENSOR_QOS)

    def advance():
        if sim_time['ns'] < 12 * 10**9:
            sim_time['ns'] += 10**7                       # 10 ms of sim time per 5 ms of wall time
        clock.publish(Clock(clock=Time(nanoseconds=sim_time['ns']).to_msg()))
    ros.probe.create_timer(0.005, advance)
    sim_params = {'use_sim_time': True, 'initial_pose': [0.0, 0.0, 0.0]}
    ros.add(RobotSim, 'leader', sim_params)
    ros.add(LeaderReference, 'leader', {'use_sim_time': True, 'trajectory': 'line',
                                        'trajectory_params': '{"v": 0.5}'})
    odom = ros.record(Odometry, '/leader/odom')

    def stamp(msg):
        return msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
    assert ros.spin_until(lambda: odom and stamp(odom[-1][1]) >= 11.99)
    assert all(10.0 <= stamp(m) <= 12.0 for _, m in odom)
    msg = odom[-1][1]
    x, y, _ = pose_from_odom(msg)
    # started at the first /clock (~10.0 s, not at time 0): x = v (t - t_start)
    assert x == pytest.approx(0.5 * (stamp(msg) - 10.0), abs=0.05) and y == 0.0
    assert msg.twist.twist.linear.x == 0.5


def test_sim_watchdog_stops_and_resumes(ros):
    ros.add(RobotSim, 'r1', {'cmd_timeout': 0.3})
    odom = ros.record(Odometry, '/r1/odom')
    diags = ros.record(DiagnosticArray, '/diagnostics')
    cmd = ros.probe.create_publisher(Twist, '/r1/cmd_vel', SENSOR_QOS)
    sending = {'on': True}
    ros.probe.create_timer(0.05, lambda: sending['on'] and cmd.publish(twist(0.5, 0.2)))
    assert ros.spin_until(lambda: odom and odom[-1][1].twist.twist.linear.x == 0.5)
    assert diag_until(ros, diags, '/r1/sim', lambda st, v: level(st) == OK and v['state'] == 'running')
    sending['on'] = False
    assert ros.spin_until(lambda: odom[-1][1].twist.twist.linear.x == 0.0)
    assert odom[-1][1].twist.twist.angular.z == 0.0
    assert diag_until(ros, diags, '/r1/sim', lambda st, v: level(st) == WARN and v['state'] == 'cmd_timeout'
                      and int(v['timeouts']) >= 1)
    st = diag_of(diags, '/r1/sim')
    assert st.hardware_id == 'r1' and 'cmd_vel' in st.message
    # stopped: the pose no longer changes
    n = len(odom)
    assert ros.spin_until(lambda: len(odom) > n + 10)
    assert pose_from_odom(odom[-1][1]) == pose_from_odom(odom[n][1])
    sending['on'] = True
    assert ros.spin_until(lambda: odom[-1][1].twist.twist.linear.x == 0.5)
    assert diag_until(ros, diags, '/r1/sim', lambda st, v: level(st) == OK and v['state'] == 'running')


def test_sim_ignores_and_counts_nonfinite_cmd(ros):
    ros.add(RobotSim, 'r1', {'cmd_timeout': 1.0})
    odom = ros.record(Odometry, '/r1/odom')
    diags = ros.record(DiagnosticArray, '/diagnostics')
    cmd = ros.probe.create_publisher(Twist, '/r1/cmd_vel', SENSOR_QOS)
    ros.probe.create_timer(0.05, lambda: cmd.publish(twist(0.2, -0.1)))
    assert ros.spin_until(lambda: odom and odom[-1][1].twist.twist.linear.x == 0.2)
    for bad in (twist(math.nan, 0.0), twist(0.0, math.inf)):
        cmd.publish(bad)
    assert diag_until(ros, diags, '/r1/sim', lambda st, v: int(v['rejected_nonfinite']) == 2
                      and level(st) == WARN)
    n = len(odom)
    assert ros.spin_until(lambda: len(odom) > n + 5)
    assert all(math.isfinite(q) for q in pose_from_odom(odom[-1][1]))
    assert odom[-1][1].twist.twist.linear.x == 0.2 and odom[-1][1].twist.twist.angular.z == -0.1


# -- formation_controller -------------------------------------------------------------------------------

F1 = {'parent': 'leader', 'separation': 1.0, 'bearing': math.radians(240.0), 'offset': 0.6}


def test_formation_converges_after_start(ros):
    """leader + f1 sims, leader_reference and f1's controller (state feedback) behind the start gate."""
    start = {'wait_for_start': True}
    ros.add(RobotSim, 'leader', {**start, 'initial_pose': [0.0, 0.0, 0.0]})
    ros.add(LeaderReference, 'leader', {**start, 'trajectory': 'circle',
                                        'trajectory_params': '{"v": 0.3, "w": 0.2}'})
    ros.add(RobotSim, 'f1', {**start, 'initial_pose': [-1.3, -0.6, 0.2], 'disturbance': 'paper'})
    ros.add(FormationControllerNode, 'f1', {**start, **F1}, remap={'parent/odom': '/leader/odom'})
    leader_odom = ros.record(Odometry, '/leader/odom')
    f1_cmd = ros.record(Twist, '/f1/cmd_vel')
    errors = ros.record(Vector3Stamped, '/f1/formation/error')
    sliding = ros.record(Vector3Stamped, '/f1/formation/sliding')
    # before the start: poses are published, nobody moves, no commands
    assert ros.spin_until(lambda: len(leader_odom) > 20)
    assert pose_from_odom(leader_odom[-1][1]) == pytest.approx((0.0, 0.0, 0.0))
    assert not f1_cmd and not errors
    ros.start()
    assert ros.spin_until(lambda: errors and sliding)
    e0 = math.hypot(errors[0][1].vector.x, errors[0][1].vector.y)
    assert e0 > 0.1
    assert abs(sliding[0][1].vector.x) < 1e-9 and abs(sliding[0][1].vector.y) < 1e-9   # ISM: s(0) = 0

    def converged():
        tail = errors[-20:]
        return len(errors) > 50 and all(math.hypot(m.vector.x, m.vector.y) < 0.01 for _, m in tail)
    assert ros.spin_until(converged), \
        f'|e| = {math.hypot(errors[-1][1].vector.x, errors[-1][1].vector.y):.4f} m'
    assert pose_from_odom(leader_odom[-1][1])[:2] != pytest.approx((0.0, 0.0))


def test_controller_sees_both_robots_at_one_instant(ros):
    """The parent's odom pose is moved from its stamp to now with its twist, the own one with the commands
    the controller sent (both with integrate_held)."""
    node = ros.add(FormationControllerNode, 'f1', F1)
    now = node.get_clock().now()
    stamp = now - Duration(seconds=0.1)
    x, y, th = node._parent_now(((1.0, 2.0, 0.5), (1.0, 0.0), stamp), now)
    assert (x, y, th) == pytest.approx((1.0 + 0.1 * math.cos(0.5), 2.0 + 0.1 * math.sin(0.5), 0.5))
    assert node._parent_now(((0.0, 0.0, 0.0), (0.0, 2.0), stamp), now)[2] == pytest.approx(0.2)
    old = now - Duration(seconds=5.0)                                            # beyond parent_timeout
    assert node._parent_now(((1.0, 2.0, 0.5), (1.0, 0.0), old), now) == (1.0, 2.0, 0.5)
    # own: 1 m/s straight from t - 0.1 s, then turning at 1 rad/s from t - 0.05 s
    node.commands.record((now - Duration(seconds=0.1)).nanoseconds, 1.0, 0.0)
    node.commands.record((now - Duration(seconds=0.05)).nanoseconds, 0.0, 1.0)
    assert node._own_at((0.0, 0.0, 0.0), stamp, now) == pytest.approx((0.05, 0.0, 0.05))
    assert node._own_at((0.05, 0.0, 0.05), now, stamp) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)


def test_controller_stops_when_parent_silent_and_resumes(ros):
    ros.add(RobotSim, 'f1', {'initial_pose': [-1.3, -0.6, 0.0], 'cmd_timeout': 0.5})
    ros.add(FormationControllerNode, 'f1', {**F1, 'parent_timeout': 0.3},
            remap={'parent/odom': '/leader/odom'})
    cmds = ros.record(Twist, '/f1/cmd_vel')
    sliding = ros.record(Vector3Stamped, '/f1/formation/sliding')
    diags = ros.record(DiagnosticArray, '/diagnostics')
    parent = ros.probe.create_publisher(Odometry, '/leader/odom', SENSOR_QOS)
    talking = {'on': True, 'nan': False}

    def publish_parent():
        if not talking['on']:
            return
        msg = Odometry()
        msg.header.stamp = ros.probe.get_clock().now().to_msg()
        msg.header.frame_id = 'world'
        quaternion_from_yaw(msg.pose.pose.orientation, 0.0)
        msg.pose.pose.position.x = math.nan if talking['nan'] else 0.0
        msg.twist.twist.linear.x = 0.3
        parent.publish(msg)
    ros.probe.create_timer(0.02, publish_parent)

    def moving():
        return cmds and (cmds[-1][1].linear.x != 0.0 or cmds[-1][1].angular.z != 0.0)
    assert ros.spin_until(moving)
    name = '/f1/controller'
    assert diag_until(ros, diags, name, lambda st, v: level(st) == OK and v['state'] == 'running')
    talking['on'] = False
    assert ros.spin_until(lambda: cmds[-1][1].linear.x == 0.0 and cmds[-1][1].angular.z == 0.0)
    assert diag_until(ros, diags, name, lambda st, v: level(st) == ERROR and v['state'] == 'stopped'
                      and int(v['timeouts']) == 1)
    msg = diag_of(diags, name).message
    assert 'parent leader' in msg and '/leader/odom' in msg
    n = len(cmds)
    assert ros.spin_until(lambda: len(cmds) > n + 10)          # it keeps commanding the stop
    assert all(m.linear.x == 0.0 and m.angular.z == 0.0 for _, m in cmds[n:])
    # a non-finite parent does not count as fresh: still stopped, and counted
    talking.update(on=True, nan=True)
    assert diag_until(ros, diags, name, lambda st, v: int(v['rejected_nonfinite']) >= 3
                      and level(st) == ERROR)
    ros.spin_for(1.2)                                         # stopped > 1 s: the ISM re-initialises
    n_sliding = len(sliding)
    talking['nan'] = False
    assert ros.spin_until(moving)
    assert diag_until(ros, diags, name, lambda st, v: level(st) in (OK, WARN) and v['state'] == 'running')
    assert ros.spin_until(lambda: len(sliding) > n_sliding)
    s = sliding[n_sliding][1].vector
    assert abs(s.x) < 1e-9 and abs(s.y) < 1e-9


# -- hgo_observer ----------------------------------------------------------------------------------------

@pytest.mark.parametrize('observer_type', ['parent_velocity', 'extended'])
def test_observer_estimates_leader_on_circle(ros, observer_type):
    v, w = 0.5, 0.4
    ros.add(RobotSim, 'leader', {'initial_pose': [0.0, 0.0, 0.0]})
    ros.add(LeaderReference, 'leader', {'trajectory': 'circle',
                                        'trajectory_params': f'{{"v": {v}, "w": {w}}}'})
    ros.add(RobotSim, 'f1', {'initial_pose': [-1.5, -1.0, 0.3]})     # stands still (no cmd_vel)
    ros.add(HgoObserverNode, 'f1', {**F1, 'observer_type': observer_type, 'epsilon': 0.03},
            remap={'parent/pose': '/leader/pose'})
    leader = ros.record(Pose2D, '/leader/pose')
    if observer_type == 'parent_velocity':
        est = ros.record(TwistStamped, '/f1/observer/parent_velocity')
    else:
        est = ros.record(Vector3Stamped, '/f1/observer/disturbance')
    assert ros.spin_until(lambda: len(est) > 300)
    tail = est[-100:]
    # medians: robust to the odd scheduling hiccup of a loaded machine (the poses carry no stamps, so the
    # observer times its samples by their arrival)
    if observer_type == 'parent_velocity':
        v_err = statistics.median(abs(m.twist.linear.x - v) for _, m in tail)
        w_err = statistics.median(abs(m.twist.angular.z - w) for _, m in tail)
        assert v_err < 0.05 and w_err < 0.05, (v_err, w_err)
    else:
        # the robot stands still, so sigma = F(v_i, w_i, e_theta) with the leader's true v, w
        geom = Geometry(F1['separation'], F1['bearing'], F1['offset'])
        th_j = 0.3
        errs = []
        for t_msg, m in tail:
            th_i = min(leader, key=lambda item: abs(item[0] - t_msg))[1].theta
            fx, fy = parent_term(v, w, math.remainder(th_i - th_j, 2 * math.pi), geom)
            errs.append(math.hypot(m.vector.x - fx, m.vector.y - fy))
        assert statistics.median(errs) < 0.05, statistics.median(errs)


# -- section 3: stabilizer, tracker ---------------------------------------------------------------------

def test_stabilizer_drives_robot_to_origin(ros):
    ros.add(RobotSim, 'robot', {'initial_pose': [0.6, 0.4, 1.0]})
    ros.add(StabilizerNode, 'robot', {})
    odom = ros.record(Odometry, '/robot/odom')
    errors = ros.record(Vector3Stamped, '/robot/stabilizer/error')

    def arrived():
        if not odom:
            return False
        x, y, th = pose_from_odom(odom[-1][1])
        return math.hypot(x, y) < 0.02 and abs(th) < 0.05
    assert ros.spin_until(arrived), pose_from_odom(odom[-1][1])
    assert errors and all(math.isfinite(q) for _, m in errors for q in (m.vector.x, m.vector.y, m.vector.z))


def test_tracker_follows_reference_unicycle(ros):
    # behind the reference and nearly on its path (e_y decays only at about v_r^2 per second)
    ros.add(RobotSim, 'robot', {'initial_pose': [-0.3, 0.05, 0.1]})
    ros.add(TrackerNode, 'robot', {'reference_pose': [0.0, 0.0, 0.0], 'trajectory': 'circle',
                                   'trajectory_params': '{"v": 1.0, "w": 0.5}'})
    ref = ros.record(Pose2D, '/robot/reference/pose')
    errors = ros.record(Vector3Stamped, '/robot/tracking/error')
    sliding = ros.record(Vector3Stamped, '/robot/tracking/sliding')

    def tracking():
        tail = errors[-20:]
        return len(errors) > 50 and all(math.hypot(m.vector.x, m.vector.y) < 0.02 for _, m in tail)
    assert ros.spin_until(tracking)
    assert sliding
    r = ref[-1][1]
    assert math.hypot(r.x, r.y - 2.0) == pytest.approx(2.0, abs=1e-6)      # the circle of radius v/w


# -- executable ------------------------------------------------------------------------------------------

@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_robot_sim_executable(ros, sig):
    env = dict(os.environ, ROS_DOMAIN_ID=str(ros.domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get('PYTHONPATH', ''))
    poses = ros.record(Pose2D, '/r1/pose')
    odom = ros.record(Odometry, '/r1/odom')
    proc = subprocess.Popen(
        [sys.executable, '-m', 'nmr_formation.nodes.robot_sim', '--ros-args', '-r', '__ns:=/r1',
         '-p', 'initial_pose:=[1.0,2.0,0.5]'],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        assert ros.spin_until(lambda: poses and odom, timeout=60.0)
        p = poses[-1][1]
        assert (p.x, p.y, p.theta) == pytest.approx((1.0, 2.0, 0.5), abs=1e-9)
        assert odom[-1][1].child_frame_id == 'r1/base_link'
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=30.0)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out.decode(errors='replace')
    assert b'Traceback' not in out, out.decode(errors='replace')


def test_shell_node_refuses_a_with_info_callback_of_create_subscription(ros):
    """A (msg, info) callback on plain create_subscription is refused when the node is built, whatever the
    executor: the EventsExecutor would call it with one tuple (the stabilizer's crash at its first pose).
    `subscribe_with_info` is the one way, and it delivers (msg, info) under the production executor."""
    from nmr_formation.nodes.common import ShellNode
    from nmr_formation.nodes.inputs import subscribe_with_info
    node = ros.add_node(ShellNode('probe_shell', [], context=ros.context, namespace='/shell'))
    with pytest.raises(TypeError, match='subscribe_with_info'):
        node.create_subscription(Pose2D, 'pose', lambda msg, info: None, SENSOR_QOS)
    got = []
    subscribe_with_info(node, Pose2D, 'pose', lambda msg, info: got.append((msg.x, info)), SENSOR_QOS)
    pub = ros.probe.create_publisher(Pose2D, '/shell/pose', SENSOR_QOS)
    assert ros.spin_until(lambda: pub.get_subscription_count() > 0)
    pub.publish(Pose2D(x=1.5))
    assert ros.spin_until(lambda: got)
    assert got[0][0] == 1.5 and got[0][1]['source_timestamp'] > 0


def test_matched_report_reaches_a_late_listener_before_a_sim_time_start(ros):
    """A node's `unmatched_inputs: 0` report reaches a /diagnostics reader that matched only after the node
    had published it, under use_sim_time with no /clock yet (lockstep before its start): the report is
    repeated on steady time until the start.  Without that, the orchestrator waited 90 s for it."""
    from rclpy.parameter import Parameter

    from nmr_formation.nodes.common import UNMATCHED_KEY, UNMATCHED_TOPICS_KEY, ShellNode
    ros.probe.create_publisher(Clock, '/clock', SENSOR_QOS)             # matched, but never publish
    ros.probe.create_publisher(Header, '/formation/start', LATCHED_QOS)
    pub = ros.probe.create_publisher(Pose2D, '/shell/pose', SENSOR_QOS)
    node = ros.add_node(ShellNode('shell', [], context=ros.context, namespace='/shell',
                                  parameter_overrides=[Parameter('use_sim_time', value=True),
                                                       Parameter('wait_for_start', value=True)]))
    node.create_subscription(Pose2D, 'pose', lambda msg: None, SENSOR_QOS)
    assert ros.spin_until(lambda: node.health.values.get(UNMATCHED_KEY) == '0'), node.health.values
    assert node.health.values.get(UNMATCHED_TOPICS_KEY) == ''
    assert pub.get_subscription_count() == 1
    reports = []

    def on_diagnostics(msg):
        reports.extend({kv.key: kv.value for kv in s.values} for s in msg.status if s.name == '/shell/shell')
    ros.probe.create_subscription(DiagnosticArray, '/diagnostics', on_diagnostics, 10)
    assert ros.spin_until(lambda: any(r.get(UNMATCHED_KEY) == '0' for r in reports)), reports


def test_a_node_reports_the_readers_its_publishers_have_matched(ros):
    """`matched_outputs` counts, per published topic, the readers its DDS writer has matched: 0 before a
    reader exists, 1 and 2 as readers come.  The orchestrator waits on it (readiness.outputs_short): a reader
    that matched the writer is not yet one the writer sends to."""
    from nmr_formation.interfaces import MATCHED_OUTPUTS_KEY, parse_matched
    from nmr_formation.nodes.common import ShellNode
    node = ros.add_node(ShellNode('shell', [], context=ros.context, namespace='/shell'))
    node.create_publisher(Pose2D, 'pose', SENSOR_QOS)

    def matched():
        return parse_matched(node.health.values.get(MATCHED_OUTPUTS_KEY, ''))
    assert ros.spin_until(lambda: matched().get('/shell/pose') == 0), node.health.values
    assert '/diagnostics' not in matched() and '/parameter_events' not in matched()
    ros.probe.create_subscription(Pose2D, '/shell/pose', lambda msg: None, SENSOR_QOS)
    assert ros.spin_until(lambda: matched().get('/shell/pose') == 1), node.health.values
    ros.probe.create_subscription(Pose2D, '/shell/pose', lambda msg: None, SENSOR_QOS)
    assert ros.spin_until(lambda: matched().get('/shell/pose') == 2), node.health.values


# -- lockstep: the order of a sample's outputs, and their republication on a resume ---------------------

def _log_publications(node, names, log):
    """Wrap `node.<name>.publish` for each name so that every publication appends (name, msg) to `log`."""
    for name in names:
        pub = getattr(node, name)
        original = pub.publish
        pub.publish = lambda msg, name=name, original=original: (log.append((name, msg)), original(msg))


def _lockstep(**params):
    return {'use_sim_time': True, 'lockstep': True, 'lockstep_snapshots': True, **params}


def test_lockstep_controller_publishes_cmd_vel_last_and_republishes_every_output(ros):
    """In lockstep the controller's snapshot comes first and cmd_vel (the output the step goes on with) last,
    after formation/error and formation/sliding: a step that completed had every output published.  A
    restarted controller whose robot still misses its acknowledgement publishes all three again, equal to
    the first, from its snapshot (a kill between cmd_vel and formation/error lost an error sample in CI)."""
    from nmr_formation.lockstep import Resume, parse_snapshot
    node = ros.add(FormationControllerNode, '/f1', _lockstep(parent='leader'))
    log = []
    _log_publications(node, ('ls_snap', 'error_pub', 'sliding_pub', 'cmd_pub'), log)
    node.ls_next = 8
    node._lockstep_compute(7, {'own': (-1.0, 0.5, 0.1), 'parent': (0.0, 0.0, 0.0), 'parent_applied': (0.5, 0.2)})
    assert [name for name, _ in log] == ['ls_snap', 'error_pub', 'sliding_pub', 'cmd_pub']
    first = [(name, repr(msg)) for name, msg in log[1:]]
    fqn, state = parse_snapshot(log[0][1].data)
    assert state['step'] == 7 and len(state['error']) == 3 and len(state['sliding']) == 2
    log.clear()
    node._resume(Resume(fqn, 7, ['f1'], 'test', {fqn: state}))
    assert [(name, repr(msg)) for name, msg in log] == first
    log.clear()
    node._resume(Resume(fqn, 7, ['f2'], 'test', {fqn: state}))     # its robot acknowledged: nothing again
    assert log == []


def test_lockstep_sim_publishes_its_pose_last(ros):
    """The sim's snapshot, then odom (recorded), then pose (what the controllers go on with)."""
    node = ros.add(RobotSim, '/f1', _lockstep())
    log = []
    _log_publications(node, ('ls_snap', 'odom_pub', 'pose_pub'), log)
    node._lockstep_publish_sample()
    assert [name for name, _ in log] == ['ls_snap', 'odom_pub', 'pose_pub']
