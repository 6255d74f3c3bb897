"""`ros2 run nmr_formation <exe>` for every executable, as a user starts it.

Each executable is started through the installed launcher (`<prefix>/lib/nmr_formation/<exe>`, where
`ros2 run` looks) with its default parameters plus the namespace, on a domain of its own.  It must start,
show the publishers and subscriptions of docs/interfaces.md in the ROS graph with their types, do its job
where one message shows it (robot_sim moves on a published cmd_vel; the recorder records a topic it
discovers), and stop on SIGINT within 3 s with exit status 0 and no traceback in its output.
"""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from geometry_msgs.msg import Twist
from nav_msgs.msg import Odometry
from std_msgs.msg import String

from nmr_formation.interfaces import PUBLISHER_QOS, SENSOR_QOS
from nmr_formation.orchestrator import pick_domain_id, use_fleet_transport
from node_harness import Harness

PREFIX = Path(sys.prefix)
NS = '/r1'
STOP_WITHIN = 3.0        # s from SIGINT to the exit

POSE, ODOM, TWIST = 'geometry_msgs/msg/Pose2D', 'nav_msgs/msg/Odometry', 'geometry_msgs/msg/Twist'
TWIST_ST, VEC_ST = 'geometry_msgs/msg/TwistStamped', 'geometry_msgs/msg/Vector3Stamped'
DIAG = 'diagnostic_msgs/msg/DiagnosticArray'

# (executable, extra ros args, node name, {published topic: type}, {subscribed topic: type})
EXECUTABLES = [
    ('robot_sim', [], 'sim',
     {f'{NS}/pose': POSE, f'{NS}/odom': ODOM, f'{NS}/cmd_vel_out': TWIST_ST, '/diagnostics': DIAG},
     {f'{NS}/cmd_vel': TWIST}),
    ('leader_reference', [], 'reference',
     {f'{NS}/cmd_vel': TWIST, f'{NS}/reference': TWIST_ST, '/diagnostics': DIAG}, {}),
    ('formation_controller', [], 'controller',
     {f'{NS}/cmd_vel': TWIST, f'{NS}/formation/error': VEC_ST, f'{NS}/formation/sliding': VEC_ST,
      '/diagnostics': DIAG},
     {f'{NS}/odom': ODOM, f'{NS}/parent/odom': ODOM}),
    ('formation_controller', ['-p', 'feedback:=output', '-p', 'observer_type:=parent_velocity'], 'controller',
     {f'{NS}/cmd_vel': TWIST, f'{NS}/formation/error': VEC_ST, '/diagnostics': DIAG},
     {f'{NS}/pose': POSE, f'{NS}/parent/pose': POSE, f'{NS}/observer/parent_velocity': TWIST_ST}),
    ('hgo_observer', [], 'observer',
     {f'{NS}/observer/disturbance': VEC_ST, '/diagnostics': DIAG},
     {f'{NS}/pose': POSE, f'{NS}/parent/pose': POSE, f'{NS}/cmd_vel': TWIST}),
    ('hgo_observer', ['-p', 'observer_type:=parent_velocity'], 'observer',
     {f'{NS}/observer/parent_velocity': TWIST_ST, '/diagnostics': DIAG},
     {f'{NS}/parent/pose': POSE}),
    ('stabilizer', [], 'stabilizer',
     {f'{NS}/cmd_vel': TWIST, f'{NS}/stabilizer/error': VEC_ST, '/diagnostics': DIAG}, {f'{NS}/pose': POSE}),
    ('tracker', [], 'tracker',
     {f'{NS}/cmd_vel': TWIST, f'{NS}/reference/pose': POSE, f'{NS}/tracking/error': VEC_ST,
      f'{NS}/tracking/sliding': VEC_ST, '/diagnostics': DIAG},
     {f'{NS}/pose': POSE}),
    ('recorder', [], 'recorder', {}, {}),
    ('lockstep_clock', ['-p', 'robots:=[r1]'], 'clock_source',
     {'/clock': 'rosgraph_msgs/msg/Clock', '/formation/lockstep': 'std_msgs/msg/String', '/diagnostics': DIAG},
     {f'{NS}/cmd_vel_out': TWIST_ST}),
]
IDS = [exe + ('-' + args[-1].split(':=')[1] if args else '') for exe, args, *_ in EXECUTABLES]


class Probe(Harness):
    """node_harness.Harness on the executable's domain, with the graph as the probe sees it."""

    def endpoints(self, name: str, namespace: str):
        try:
            pubs = self.probe.get_publisher_names_and_types_by_node(name, namespace)
            subs = self.probe.get_subscriber_names_and_types_by_node(name, namespace)
        except Exception:                 # the node is not in the graph yet
            return {}, {}
        return ({t: types[0] for t, types in pubs}, {t: types[0] for t, types in subs})


def _env(domain: int) -> dict:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               AMENT_PREFIX_PATH=str(PREFIX), PYTHONUNBUFFERED='1')
    env.pop('ROS_LOCALHOST_ONLY', None)
    env.pop('PYTHONPATH', None)            # the launcher runs the package installed in the prefix
    use_fleet_transport(env)
    return env


def _stop(proc) -> tuple[int, float, str]:
    t0 = time.monotonic()
    proc.send_signal(signal.SIGINT)
    try:
        out, _ = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    return proc.returncode, time.monotonic() - t0, out


@pytest.mark.parametrize('exe, args, name, publishes, subscribes', EXECUTABLES, ids=IDS)
def test_ros2_run_executable(exe, args, name, publishes, subscribes, tmp_path):
    launcher = PREFIX / 'lib' / 'nmr_formation' / exe
    assert launcher.is_file() and os.access(launcher, os.X_OK), f'no ros2 run launcher {launcher}'
    domain = pick_domain_id()
    probe = Probe(domain)
    ros_args = ['--ros-args', '-r', f'__ns:={NS}', *args]
    proc = subprocess.Popen([str(launcher), *ros_args], cwd=tmp_path, env=_env(domain),
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        def shown():
            pubs, subs = probe.endpoints(name, NS)
            return (all(pubs.get(t) == ty for t, ty in publishes.items())
                    and all(subs.get(t) == ty for t, ty in subscribes.items()) and (pubs or subs or not publishes))
        assert probe.spin_until(shown), f'{exe}: endpoints {probe.endpoints(name, NS)}, expected ' \
                                        f'{publishes} / {subscribes}'
        if exe == 'robot_sim':
            _robot_sim_moves(probe)
        if exe == 'recorder':
            _recorder_records(probe, name)
    finally:
        code, took, out = _stop(proc)
        probe.close()
    assert code == 0, out[-3000:]
    assert took <= STOP_WITHIN, f'{exe} took {took:.2f} s to stop'
    assert 'Traceback' not in out, out[-3000:]
    if exe == 'recorder':
        from nmr_formation.bag import locate_bag
        dirs = [p for p in tmp_path.iterdir() if p.is_dir()]
        assert len(dirs) == 1 and (dirs[0] / 'metadata.yaml').is_file(), \
            f'the recorder wrote {list(tmp_path.rglob("*"))} in its working directory, not one bag directory'
        bags = [locate_bag(str(dirs[0])).file]
        from mcap.reader import make_reader
        with open(bags[0], 'rb') as fh:
            topics = [channel.topic for _, channel, _ in make_reader(fh).iter_messages()]
        assert topics.count('/probe/chatter') >= 5, f'{bags[0]}: {len(topics)} messages'



def _robot_sim_moves(probe: Probe) -> None:
    odom = []
    probe.probe.create_subscription(Odometry, f'{NS}/odom', odom.append, SENSOR_QOS)
    pub = probe.probe.create_publisher(Twist, f'{NS}/cmd_vel', PUBLISHER_QOS)
    cmd = Twist()
    cmd.linear.x = 0.5
    probe.probe.create_timer(0.05, lambda: pub.publish(cmd))
    assert probe.spin_until(lambda: odom and odom[-1].pose.pose.position.x > 0.1), \
        f'robot_sim did not move on cmd_vel (last odom x = {odom[-1].pose.pose.position.x if odom else None})'
    assert odom[-1].twist.twist.linear.x == pytest.approx(0.5)


def _recorder_records(probe: Probe, name: str) -> None:
    pub = probe.probe.create_publisher(String, '/probe/chatter', PUBLISHER_QOS)
    probe.probe.create_timer(0.05, lambda: pub.publish(String(data='hello')))
    assert probe.spin_until(lambda: probe.endpoints(name, NS)[1].get('/probe/chatter') == 'std_msgs/msg/String'), \
        f'the recorder did not subscribe to a discovered topic: {probe.endpoints(name, NS)}'
    probe.spin_until(lambda: False, 1.0)   # some messages reach it
