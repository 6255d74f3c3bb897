"""Input guards (issue 15, class 7: forged data is taken as truth).

* the ROS-free check (`core.plausibility`): jumps beyond the speed limits, slow drift, forged stamps, the
  re-initialisation rule, over-limit commands, the analysis's filter;
* the nodes (node_harness, the production executor): a forged parent odom / Pose2D 100 m away, a slow drift
  within the limits, a foreign publisher with plausible data, an over-limit command, a forged pose in
  lockstep, a genuine re-initialisation;
* `nmr-formation run` with an intruder publishing the leader 100 m away (test/test_faults.py style): in
  lockstep the followers' recorded errors equal the headless reference, and diagnostics, logs and run.json
  say what happened.
"""
from __future__ import annotations

import json
import math
import os
import time
from pathlib import Path

import pytest

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'   # before any rclpy context exists

from nmr_formation.core.plausibility import (ACCEPT, REINIT, REINIT_SAMPLES, REJECT,  # noqa: E402
                                             JumpGuard, allowed_dt, jump, jump_bounds, over_limit,
                                             refused_samples, scenario_bounds)

ROOT = Path(__file__).resolve().parents[1]
OK, WARN, ERROR = 0, 1, 2
FLEET = jump_bounds(1.5, 3.0)                      # config/v_formation.yaml's limits, no noise


# -- the core check ------------------------------------------------------------------------------------------

def test_jump_of_100_m_refused_and_motion_within_limits_accepted():
    assert jump((0.0, 0.0, 0.0), (100.0, 0.0, 0.0), 0.01, FLEET) is not None
    assert jump((0.0, 0.0, 0.0), (0.015, 0.0, 0.0), 0.01, FLEET) is None        # 1.5 m/s for 10 ms
    assert jump((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), 0.01, FLEET) is not None      # 0.5 m in 10 ms
    assert jump((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), 0.4, FLEET) is None           # ... in 0.4 s
    # heading: 3 rad/s, across the wrap
    assert jump((0.0, 0.0, math.pi - 0.01), (0.0, 0.0, -math.pi + 0.01), 0.01, FLEET) is None
    assert 'turned' in jump((0.0, 0.0, 0.0), (0.0, 0.0, 1.0), 0.01, FLEET)


def test_unlimited_robots_are_not_checked():
    b = jump_bounds(math.inf, math.inf)
    assert not b.active and jump_bounds(0.0, 0.0) == b
    guard = JumpGuard(b, 0.35)
    assert guard.check((0, 0, 0), 0.0) == ACCEPT and guard.check((1e3, 0, 0), 0.01) == ACCEPT


def test_slack_follows_noise_and_slip():
    b = jump_bounds(1.5, 3.0, slip=0.0112, position_std=0.01, heading_std=0.05)
    assert b.speed == pytest.approx(1.5112) and b.slack == pytest.approx(0.02 + 0.08)
    assert b.heading_slack == pytest.approx(0.02 + 0.4)


def test_a_forged_stamp_does_not_widen_the_bound():
    """A forger sets the stamp (odom) 100 s ahead: the interval counts only up to the sample's arrival."""
    assert allowed_dt(110.0, 10.0, arrival=10.005) == pytest.approx(0.005)
    assert allowed_dt(7.0, 10.0, arrival=10.01) == 0.0           # a stamp in the past: no time at all
    assert allowed_dt(10.01, 10.0, arrival=10.0101, period=0.01) == pytest.approx(0.02)   # a burst
    guard = JumpGuard(FLEET, 0.35)
    assert guard.check((0.0, 0.0, 0.0), 10.0, 10.0) == ACCEPT
    assert guard.check((100.0, 0.0, 0.0), 110.0, 10.005) == REJECT
    assert '100.000 m' in guard.reason


def test_a_sample_late_at_a_preempted_receiver_does_not_get_the_next_refused():
    """Samples measured 0.5 s apart (the receiver preempted: the first reached it late, the next on time)
    arrive almost together: the robot could move 0.5 s worth between them, so the next is accepted.  (The
    earlier rule, arrival interval + timeout, refused it and every one after: a follower stopped in CI.)"""
    guard = JumpGuard(FLEET, 0.35, period=0.01)
    assert guard.check((0.0, 0.0, 0.0), 10.0, 10.5) == ACCEPT       # measured at 10.0, arrived 0.5 s late
    assert guard.check((0.7, 0.0, 0.0), 10.5, 10.5001) == ACCEPT    # 1.4 m/s for 0.5 s, on time
    assert guard.check((100.0, 0.0, 0.0), 10.51, 10.51) == REJECT   # a forger is still refused


def test_lockstep_guard_never_takes_a_new_place():
    """reinit_samples=None (lockstep): however many agreeing samples from elsewhere, however late."""
    guard = JumpGuard(FLEET, 0.35, period=0.01, reinit_samples=None)
    assert guard.check((0.0, 0.0, 0.0), 0.0) == ACCEPT
    assert all(guard.check((100.0, 0.0, 0.0), 5.0 + 0.01 * k) == REJECT for k in range(50))
    assert guard.check((0.01, 0.0, 0.0), 0.01) == ACCEPT


def test_slow_drift_within_the_limits_is_accepted():
    guard = JumpGuard(FLEET, 0.35, period=0.01)
    x = 0.0
    for k in range(500):                  # 1.45 m/s (just under v_max) for 5 s, in 10 ms samples
        x += 1.45 * 0.01
        assert guard.check((x, 0.0, 0.0), k * 0.01, k * 0.01 + 0.003) == ACCEPT


def test_a_forger_among_genuine_samples_never_takes_over():
    """A forger publishing the leader 100 m away, 1000 samples among the genuine ones: all refused, and
    however consistent, its place never replaces the genuine one while that one keeps coming."""
    guard = JumpGuard(FLEET, 0.35, period=0.01)
    verdicts = []
    for k in range(1000):
        t = k * 0.01
        assert guard.check((0.01 * k, 0.0, 0.0), t, t) == ACCEPT
        for j in range(3):                               # the forger is faster than the robot
            verdicts.append(guard.check((100.0, 0.0, 0.0), t + 0.001 * j, t + 0.001 * j))
    assert set(verdicts) == {REJECT}


def test_a_genuine_new_place_is_accepted_once_the_old_one_is_silent():
    guard = JumpGuard(FLEET, 0.35, period=0.01)
    assert guard.check((0.0, 0.0, 0.0), 0.0, 0.0) == ACCEPT
    verdicts = [guard.check((5.0, 5.0, 0.0), 0.01 * k, 0.01 * k) for k in range(1, 60)]
    first = verdicts.index(REINIT)
    # silent for > 0.35 s (and >= REINIT_SAMPLES agreeing samples): the sample at t = 0.35 s or the next
    assert set(verdicts[:first]) == {REJECT} and first + 1 >= REINIT_SAMPLES
    assert 0.35 <= 0.01 * (first + 1) <= 0.36 + 1e-9
    assert set(verdicts[first + 1:]) == {ACCEPT}
    # a new place whose samples do not agree with each other is never taken
    guard = JumpGuard(FLEET, 0.35, period=0.01)
    guard.check((0.0, 0.0, 0.0), 0.0, 0.0)
    assert {guard.check((10.0 * (k % 2) + 5.0, 5.0, 0.0), 0.01 * k, 0.01 * k) for k in range(1, 200)} == {REJECT}


def test_over_limit_commands():
    assert over_limit(1.5, 3.0, 1.5, 3.0) is None
    assert over_limit(1.51, -3.02, 1.5, 3.0) is None             # within 1 %
    assert 'v_max' in over_limit(100.0, 0.0, 1.5, 3.0)
    assert 'w_max' in over_limit(0.0, -10.0, 1.5, 3.0)
    assert over_limit(1e6, 1e6, math.inf, math.inf) is None


def test_analysis_filter_and_scenario_bounds():
    from nmr_formation.scenario import load_scenario
    scn = load_scenario(ROOT / 'config/v_formation.yaml')
    b = scenario_bounds(scn)
    assert b.speed == pytest.approx(1.5 + math.hypot(0.005, 0.01)) and b.turn_rate == 3.0
    assert not scenario_bounds(load_scenario(ROOT / 'config/v_formation_paper.yaml')).active
    poses = [(0.01 * k, 0.0, 0.0) for k in range(10)]
    poses[4] = (100.0, 0.0, 0.0)
    t = [0.01 * k for k in range(10)]
    assert refused_samples(poses, t, t, b, 0.35, 0.01) == [k == 4 for k in range(10)]


# -- the nodes ------------------------------------------------------------------------------------------------

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from geometry_msgs.msg import Pose2D, Twist  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from test_nodes import Harness, diag_of, diag_until, level, twist  # noqa: E402

from nmr_formation.interfaces import SENSOR_QOS  # noqa: E402
from nmr_formation.nodes.inputs import quaternion_from_yaw  # noqa: E402
from nmr_formation.nodes.formation_controller import FormationControllerNode  # noqa: E402
from nmr_formation.nodes.hgo_observer import HgoObserverNode  # noqa: E402
from nmr_formation.nodes.robot_sim import RobotSim  # noqa: E402

F1 = {'parent': 'leader', 'separation': 1.0, 'bearing': math.radians(240.0), 'offset': 0.6}
GUARD = {'jump_speed': 1.5, 'jump_turn_rate': 3.0}       # launch_plan.jump_parameters of the fleet file
PARENT_V = 0.5                                           # m/s, the genuine parent's speed


@pytest.fixture
def ros():
    h = Harness()
    yield h
    h.close()


def odom_msg(node, x, y=0.0, v=PARENT_V):
    msg = Odometry()
    msg.header.stamp = node.get_clock().now().to_msg()
    msg.header.frame_id = 'world'
    quaternion_from_yaw(msg.pose.pose.orientation, 0.0)
    msg.pose.pose.position.x, msg.pose.pose.position.y = float(x), float(y)
    msg.twist.twist.linear.x = float(v)
    return msg


class Parent:
    """A genuine parent on /leader/odom (or /leader/pose): moving along x at `speed`, from the probe node."""

    def __init__(self, ros, pose2d=False, speed=PARENT_V, period=0.02):
        self.ros, self.pose2d, self.speed, self.t0 = ros, pose2d, speed, time.monotonic()
        self.pub = ros.probe.create_publisher(Pose2D if pose2d else Odometry,
                                              '/leader/pose' if pose2d else '/leader/odom', SENSOR_QOS)
        self.on = True
        ros.probe.create_timer(period, self.publish)

    def x(self):
        return self.speed * (time.monotonic() - self.t0)

    def publish(self):
        if not self.on:
            return
        self.pub.publish(Pose2D(x=self.x(), y=0.0, theta=0.0) if self.pose2d else odom_msg(self.ros.probe, self.x()))


def controller_with_own_sim(ros, params=None, output=False):
    ros.add(RobotSim, 'f1', {'initial_pose': [-1.3, -0.6, 0.0], 'cmd_timeout': 1.0})
    remap = {'parent/pose': '/leader/pose'} if output else {'parent/odom': '/leader/odom'}
    return ros.add(FormationControllerNode, 'f1', {**F1, **GUARD, **(params or {})}, remap=remap)


def counter(ros, box, name, key):
    st = diag_of(box, name)
    return None if st is None else int({kv.key: kv.value for kv in st.values}.get(key, -1))


def test_controller_refuses_a_forged_parent_odom_100_m_away(ros):
    """A second publisher (another node) on /leader/odom sends the leader 100 m away among the genuine
    samples: every forged sample is refused and counted, the controller keeps the genuine parent, the
    diagnostics WARN naming both publishers, one log line (not one per sample)."""
    node = controller_with_own_sim(ros)
    parent = Parent(ros)
    diags = ros.record(DiagnosticArray, '/diagnostics')
    forger_node = ros.add_node(__import__('rclpy').node.Node('intruder', context=ros.context))
    forger = forger_node.create_publisher(Odometry, '/leader/odom', SENSOR_QOS)
    assert ros.spin_until(lambda: node.parent.value is not None and forger.get_subscription_count() >= 1)
    sent = 0
    for _ in range(50):
        forger.publish(odom_msg(forger_node, parent.x() + 100.0, 100.0))
        sent += 1
        ros.spin_for(0.01)
        assert abs(node.parent.value[0][0] - parent.x()) < 0.5          # the genuine parent, always
    # every forged sample that arrived is refused (the assertion above); a reliable depth-10 reader drops
    # some when the executor lags (CI on a saturated machine: fewer than 50 counted), so at least half
    assert diag_until(ros, diags, '/f1/controller', lambda st, v: sent // 2 <= int(v['rejected_jump']) <= sent)
    assert diag_until(ros, diags, '/f1/controller', lambda st, v: level(st) >= WARN
                      and '/intruder' in st.message and '/probe' in st.message and v['extra_publishers'] == '1')
    # genuine samples keep being accepted (the parent is fresh, the robot is driven)
    n = node.parent.received
    assert ros.spin_until(lambda: node.parent.received != n)


def test_controller_accepts_a_parent_drifting_within_the_limits(ros):
    """A parent moving at 1.4 m/s (just under v_max = 1.5) is never refused."""
    node = controller_with_own_sim(ros)
    Parent(ros, speed=1.4, period=0.01)
    diags = ros.record(DiagnosticArray, '/diagnostics')
    assert ros.spin_until(lambda: node.parent.value is not None and node.parent.value[0][0] > 2.0)
    assert counter(ros, diags, '/f1/controller', 'rejected_jump') in (0, None)
    assert node.health.counters['rejected_jump'] == 0


def test_foreign_publisher_with_plausible_data_is_reported(ros):
    """A second node publishing the very same (plausible) parent pose: nothing to refuse, but the
    controller's diagnostics name the extra publisher for as long as it is there."""
    import rclpy.node
    node = controller_with_own_sim(ros)
    parent = Parent(ros)
    diags = ros.record(DiagnosticArray, '/diagnostics')
    other = ros.add_node(rclpy.node.Node('echo_leader', namespace='/tools', context=ros.context))
    pub = other.create_publisher(Odometry, '/leader/odom', SENSOR_QOS)
    timer = other.create_timer(0.02, lambda: pub.publish(odom_msg(other, parent.x())))
    assert diag_until(ros, diags, '/f1/controller', lambda st, v: level(st) == WARN
                      and v['extra_publishers'] == '1' and '/tools/echo_leader' in st.message)
    assert node.health.counters['rejected_jump'] == 0
    timer.cancel()
    other.destroy_publisher(pub)
    assert diag_until(ros, diags, '/f1/controller', lambda st, v: v['extra_publishers'] == '0'
                      and 'echo_leader' not in st.message)


def test_observer_refuses_a_forged_parent_pose(ros):
    """Output feedback: a forged /leader/pose 100 m away is refused by the observer and the controller."""
    ros.add(RobotSim, 'f1', {'initial_pose': [-1.3, -0.6, 0.0], 'cmd_timeout': 1.0})
    obs = ros.add(HgoObserverNode, 'f1', {**F1, **GUARD, 'observer_type': 'parent_velocity'},
                  remap={'parent/pose': '/leader/pose'})
    ctl = ros.add(FormationControllerNode, 'f1', {**F1, **GUARD, 'feedback': 'output',
                                                 'observer_type': 'parent_velocity'},
                  remap={'parent/pose': '/leader/pose'})
    parent = Parent(ros, pose2d=True)
    forger = ros.probe.create_publisher(Pose2D, '/leader/pose', SENSOR_QOS)   # the same node, a second writer
    assert ros.spin_until(lambda: obs.parent.value is not None and ctl.parent.value is not None)
    for _ in range(30):
        forger.publish(Pose2D(x=parent.x(), y=-100.0, theta=0.0))
        ros.spin_for(0.01)
        assert abs(obs.parent.value[1]) < 0.1 and abs(ctl.parent.value[1]) < 0.1
    assert ros.spin_until(lambda: obs.health.counters['rejected_jump'] == 30
                          and ctl.health.counters['rejected_jump'] == 30)
    assert all(math.isfinite(q) for q in obs.estimate)


def test_sim_counts_and_diagnoses_an_over_limit_command(ros):
    """cmd_vel of 50 m/s to a sim with v_max = 1: clipped (as before), and now counted, WARN, logged."""
    ros.add(RobotSim, 'r1', {'v_max': 1.0, 'w_max': 2.0, 'cmd_timeout': 1.0})
    odom = ros.record(Odometry, '/r1/odom')
    diags = ros.record(DiagnosticArray, '/diagnostics')
    cmd = ros.probe.create_publisher(Twist, '/r1/cmd_vel', SENSOR_QOS)
    timer = ros.probe.create_timer(0.05, lambda: cmd.publish(twist(0.5, 0.0)))
    assert ros.spin_until(lambda: odom and odom[-1][1].twist.twist.linear.x == 0.5)
    assert counter(ros, diags, '/r1/sim', 'over_limit_commands') in (0, None)
    timer.cancel()
    cmd.publish(twist(50.0, -9.0))
    assert diag_until(ros, diags, '/r1/sim', lambda st, v: int(v['over_limit_commands']) == 1
                      and level(st) == WARN and 'beyond the limits' in st.message and '50' in st.message)
    assert ros.spin_until(lambda: odom[-1][1].twist.twist.linear.x == 1.0 and odom[-1][1].twist.twist.angular.z == -2.0)


def test_controller_takes_a_genuine_new_place_once_the_old_one_is_silent(ros):
    """The parent's sim restarted elsewhere (the old place silent): after the timeout and 10 agreeing
    samples the new place is the parent's (jump_reinit), and the controller runs on it."""
    node = controller_with_own_sim(ros, {'parent_timeout': 0.3})
    parent = Parent(ros)
    assert ros.spin_until(lambda: node.parent.value is not None)
    parent.on = False
    new = ros.probe.create_publisher(Odometry, '/leader/odom', SENSOR_QOS)
    ros.probe.create_timer(0.02, lambda: new.publish(odom_msg(ros.probe, 20.0, 20.0, 0.0)))
    assert ros.spin_until(lambda: node.health.counters.get('jump_reinit', 0) == 1)
    assert node.parent.value[0][:2] == pytest.approx((20.0, 20.0))
    assert 10 <= node.health.counters['rejected_jump'] <= 40


# -- distributed runs with an intruder ---------------------------------------------------------------------

class Intruder:
    """A foreign ROS node on a run's domain (as the issue's second publisher): publishes `msg()` on `topic`
    at `rate` for `seconds` once at least `subscribers` subscriptions are matched."""

    def __init__(self, domain_id: int, topic: str, msg_type):
        import rclpy
        from rclpy.context import Context

        from nmr_formation.interfaces import PUBLISHER_QOS
        from nmr_formation.orchestrator import use_fleet_transport
        use_fleet_transport(os.environ)
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node('intruder', context=self.context)
        self.pub = self.node.create_publisher(msg_type, topic, PUBLISHER_QOS)
        self.sent = 0

    def burst(self, msg, seconds: float = 1.0, rate: float = 100.0, subscribers: int = 2) -> None:
        deadline = time.monotonic() + 30.0
        while self.pub.get_subscription_count() < subscribers and time.monotonic() < deadline:
            time.sleep(0.02)
        assert self.pub.get_subscription_count() >= subscribers, self.pub.get_subscription_count()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.pub.publish(msg(self.node))
            self.sent += 1
            time.sleep(1.0 / rate)

    def close(self) -> None:
        import rclpy
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


FORGED_OFFSET = 100.0        # m: where the forger puts the leader (in x and in y)


def _forged_pose(node):
    return Pose2D(x=FORGED_OFFSET, y=FORGED_OFFSET, theta=0.0)


def _forged_odom(node):
    return odom_msg(node, FORGED_OFFSET, FORGED_OFFSET)


def _guards_reported(out: Path, topic: str, nodes) -> dict:
    """run.json, the logs and the recorded diagnostics all say what the intruder did; run.json's guards."""
    from test_faults import Recording
    info = json.loads((out / 'run.json').read_text())
    guards = info['input_guards']
    assert {'topic': topic, 'node': '/intruder'} in [
        {k: f[k] for k in ('topic', 'node')} for f in guards['foreign_publishers']], guards
    for name in nodes:
        assert guards['refused'][name]['rejected_jump'] > 0, guards
        assert guards['extra_publishers'][name] >= 1, guards
        log = (out / 'logs' / f"{name.strip('/').replace('/', '_')}.log").read_text()
        lines = [ln for ln in log.splitlines() if 'refused a' in ln and topic in ln]
        assert 1 <= len(lines) <= 5, lines               # logged, rate-limited
    rec = Recording(next(p for p in out.iterdir() if p.is_dir() and (p / 'metadata.yaml').exists()))
    for name in nodes:
        warned = [st for _, st, v in rec.statuses(name) if st.level[0] == WARN and int(v['rejected_jump']) > 0]
        assert warned and any('intruder' in st.message for st in warned), name
    return guards


def test_lockstep_run_with_a_forged_leader_pose_equals_the_reference(tmp_path):
    """The issue's case in lockstep: a second publisher on /leader/pose sends the leader 100 m away for 1 s.
    f1's and f2's controllers (the leader's children) refuse every forged sample: the recorded poses,
    commands and errors of every follower still equal the headless reference (the requirement: within
    1 cm), and diagnostics, logs and run.json name the intruder."""
    from test_faults import CliRun

    from nmr_formation.equality import compare_with_reference
    from nmr_formation.scenario import load_scenario
    from nmr_formation.sim import simulate
    path, duration = ROOT / 'config/v_formation.yaml', 10.0
    run = CliRun(path, tmp_path, duration, '--clock', 'lockstep', '--feedback', 'state')
    intruder = None
    try:
        domain = run.domain_id
        run.wait_line('ready:')
        intruder = Intruder(domain, '/leader/pose', Pose2D)
        intruder.burst(_forged_pose, subscribers=3)          # f1's and f2's controllers, the recorder
        assert run.wait() == 0, run.text
    finally:
        if intruder is not None:
            intruder.close()
        run.close()
    print(run.text[-1500:])
    assert 'foreign publisher /intruder on /leader/pose' in run.text
    assert 'input guards: rejected_jump' in run.text
    scn = load_scenario(path).with_overrides(feedback='state', duration=duration, clock='lockstep')
    got = compare_with_reference(run.bag, scn, simulate(scn))
    print(f'forged /leader/pose, {intruder.sent} samples: max |recorded - reference| {got}')
    assert not got['missing'], got['missing']
    assert got['error'] <= 0.01 and got['pose'] <= 0.01, got
    guards = _guards_reported(tmp_path, '/leader/pose', ['/f1/controller', '/f2/controller'])
    assert guards['totals']['rejected_jump'] >= 2 * 50, guards


def _errors_by_time(bag) -> dict:
    """follower -> [(t since the start, |e|)] of its recorded formation/error."""
    from test_faults import Recording
    rec = Recording(bag)
    out = {}
    for topic, msgs in rec.topics.items():
        if topic.endswith('/formation/error'):
            out[topic.split('/')[1]] = sorted((rec.t(m.msg.header.stamp.sec * 10**9 + m.msg.header.stamp.nanosec),
                                               math.hypot(m.msg.vector.x, m.msg.vector.y)) for m in msgs)
    return out


WALL_SETTLE = 0.5            # s: the start-up transient, where two wall-clock runs differ by themselves
STARVED_MAX = 0.01 * FORGED_OFFSET   # m: the forged run's error bound when the machine starved a run


def test_wall_run_with_a_forged_leader_odom_changes_no_error_by_1_cm(tmp_path):
    """Wall-clock time, state feedback, the followers starting in their slots (test_faults' scenario): the
    same run twice, the second with a second publisher on /leader/odom sending the leader 100 m away for
    1 s (stamped now, as a forger would).  Every follower's recorded error differs from the clean run's by
    less than 1 cm after the first 0.5 s (99th percentile: a machine's load alone makes single cm outliers
    between two wall runs; STARVED_MAX if the machine starved either run), and the analysis (which drops the forged odometry) agrees.  (In the first half second two wall-clock runs differ by up to 1.4 cm anyway, with or
    without a forger: the nodes' start spread, measured here; the burst comes at t = 2-3 s.)"""
    import numpy as np
    from launch_harness import starvation
    from test_faults import CliRun, v_formation, write_scenario

    from nmr_formation.analysis import summary_from_bag
    from nmr_formation.scenario import load_scenario
    path = write_scenario(tmp_path / 'scn', v_formation())
    duration, runs, starved = 8.0, {}, {}
    scn = load_scenario(path).with_overrides(feedback='state', duration=duration)
    for name in ('clean', 'forged'):
        out = tmp_path / name
        run = CliRun(path, out, duration, '--feedback', 'state')
        intruder = None
        try:
            domain = run.domain_id
            run.wait_line('ready:')
            if name == 'forged':
                intruder = Intruder(domain, '/leader/odom', Odometry)
                time.sleep(2.0)
                intruder.burst(_forged_odom, subscribers=3)   # f1's and f2's controllers, the recorder
            assert run.wait() == 0, run.text
        finally:
            if intruder is not None:
                intruder.close()
            run.close()
        busy = json.loads((out / 'run.json').read_text()).get('cpu_busy')
        runs[name], starved[name] = run, starvation(busy, run.bag, scn)
    clean, forged = _errors_by_time(runs['clean'].bag), _errors_by_time(runs['forged'].bag)
    worst = {}
    for f, series in clean.items():
        t0, e0 = np.array(series).T
        t1, e1 = np.array(forged[f]).T
        keep = (t1 >= max(t0[0], WALL_SETTLE)) & (t1 <= min(t0[-1], duration))
        diff = np.abs(e1[keep] - np.interp(t1[keep], t0, e0))
        worst[f] = (float(np.percentile(diff, 99)), float(np.max(diff)), float(np.max(e1[keep])))
    print(f'wall, forged /leader/odom ({intruder.sent} samples): per follower (p99, max) of |e_forged - e_clean| '
          f'and max |e_forged| [m]: {worst}')
    # p99, not the max: on a loaded machine a 20 ms stall of any process is a 2 cm transient at 1 m/s in
    # either run (seen: 3.7 cm between the runs at load average 13); chasing the forger would be metres.
    # In a run the machine starved (launch_harness.starvation) a follower whose parent's samples came late
    # is off by tens of cm for a moment with or without a forger (seen: 0.36 m, no watchdog stop), so the
    # comparison can only show that nobody chased the forger: within STARVED_MAX (a hundredth of its offset);
    # that every forged sample was refused is shown below by the counts, which no load changes.
    bound = STARVED_MAX if any(starved.values()) else 0.01
    print(f'runs: {starved}; p99 bound {bound} m')
    assert max(p99 for p99, _, _ in worst.values()) < bound, (worst, starved)
    assert max(e for _, _, e in worst.values()) < (STARVED_MAX if any(starved.values()) else 0.05), worst
    guards = _guards_reported(tmp_path / 'forged', '/leader/odom', ['/f1/controller', '/f2/controller'])
    summary = summary_from_bag(str(runs['forged'].bag))
    assert summary['refused_samples']['/leader/odom'] >= intruder.sent // 2, summary.get('refused_samples')
    assert all(r['final_error_m'] < 0.01 for r in summary['followers'].values()), summary['followers']
    print('run.json input_guards:', guards)
