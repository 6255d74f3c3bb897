"""The node executables' command line (--help, unknown arguments) and their live parameters.

* `--help` of every executable (run as `python -m nmr_formation.nodes.<exe>` with this checkout on
  PYTHONPATH) lists every parameter the node declares, writable or read-only, exits 0 and touches no DDS:
  it runs with ROS_DOMAIN_ID=999, on which a node cannot even be created, and the recorder writes no bag.
* A set of a writable parameter on a running node (rclpy's parameter services, what `ros2 param set`
  calls; the node spun by the executor node processes use) is accepted and changes what the node does;
  an out-of-range value, a value the law refuses and a read-only parameter are refused with a reason.
* A short `nmr-formation run` with a gain set while it runs has the set in its bag (/parameter_events).
"""
import importlib
import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'   # before any rclpy context exists

import rclpy  # noqa: E402
from node_harness import TIMEOUT, Harness  # noqa: E402
import yaml  # noqa: E402
from geometry_msgs.msg import Twist  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.parameter_client import AsyncParameterClient  # noqa: E402

from nmr_formation.nodes.process import make_executor  # noqa: E402
from nmr_formation.interfaces import SENSOR_QOS  # noqa: E402
from nmr_formation.nodes.inputs import quaternion_from_yaw  # noqa: E402
from nmr_formation.nodes.formation_controller import FormationControllerNode  # noqa: E402
from nmr_formation.nodes.hgo_observer import HgoObserverNode  # noqa: E402
from nmr_formation.nodes.leader_reference import LeaderReference  # noqa: E402
from nmr_formation.nodes.robot_sim import RobotSim  # noqa: E402
from nmr_formation.nodes.stabilizer import StabilizerNode  # noqa: E402
from nmr_formation.nodes.tracker import TrackerNode  # noqa: E402
from nmr_formation.orchestrator import pick_domain_id  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
EXECUTABLES = {'robot_sim': 'RobotSim', 'leader_reference': 'LeaderReference',
               'formation_controller': 'FormationControllerNode', 'hgo_observer': 'HgoObserverNode',
               'stabilizer': 'StabilizerNode', 'tracker': 'TrackerNode', 'recorder': 'Recorder',
               'lockstep_clock': 'LockstepClock'}


def _node_env(**extra):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get('PYTHONPATH', '')]))
    env.update(extra)
    return env


def _exe(exe, *args, cwd, timeout=60, **env):
    return subprocess.run([sys.executable, '-m', f'nmr_formation.nodes.{exe}', *args], cwd=cwd,
                          env=_node_env(**env), stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=timeout)


# -- --help ----------------------------------------------------------------------------------------------

@pytest.mark.parametrize('exe', sorted(EXECUTABLES))
def test_help_lists_every_parameter_without_dds(exe, tmp_path):
    proc = _exe(exe, '--help', cwd=tmp_path, ROS_DOMAIN_ID='999')
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert out.startswith(f'usage: {exe} ') and '--ros-args' in out
    specs = getattr(importlib.import_module(f'nmr_formation.nodes.{exe}'), EXECUTABLES[exe]).parameter_specs()
    assert specs
    lines = out.splitlines()
    for spec in specs:
        line = next((ln for ln in lines if ln.startswith(f'  {spec.name}  (')), None)
        assert line is not None, f'{exe} --help does not list {spec.name}:\n{out}'
        assert line.endswith('; writable)' if spec.dynamic else '; read-only)'), line
        assert spec.description.split()[0] in out
    assert not list(tmp_path.iterdir()), 'the recorder (or another node) wrote something'


def test_help_ignores_ros_arguments_and_a_node_needs_dds(tmp_path):
    """ROS arguments after --help are rclpy's, not the executable's; and without --help the same command
    line does start a node, which domain 999 does not allow (so the test above does check for DDS)."""
    args = ['--ros-args', '-r', '__ns:=/x', '-p', 'v_max:=1.0']
    proc = _exe('robot_sim', '-h', *args, cwd=tmp_path, ROS_DOMAIN_ID='999')
    assert proc.returncode == 0 and 'v_max' in proc.stdout, proc.stderr
    proc = _exe('robot_sim', *args, cwd=tmp_path, ROS_DOMAIN_ID='999')
    assert proc.returncode != 0 and 'domainId' in proc.stdout + proc.stderr


@pytest.mark.parametrize('exe', ['recorder', 'stabilizer'])
def test_unknown_argument_exits_2(exe, tmp_path):
    proc = _exe(exe, '--bogus', '--ros-args', '-p', 'rate:=50.0', cwd=tmp_path, ROS_DOMAIN_ID='999')
    assert proc.returncode == 2
    assert 'unrecognized arguments: --bogus' in proc.stderr and proc.stdout == ''
    assert not list(tmp_path.iterdir())


# -- live parameters ---------------------------------------------------------------------------------------

class Ros(Harness):
    """node_harness.Harness with parameter sets through the nodes' parameter services."""

    def __init__(self):
        super().__init__(pick_domain_id(seed=os.getpid()))
        self.clients = {}

    def set(self, node_fqn, **values):
        """Set parameters through `node_fqn`'s set_parameters service; the results, one per parameter."""
        client = self.clients.get(node_fqn)
        if client is None:
            client = self.clients[node_fqn] = AsyncParameterClient(self.probe, node_fqn)
            assert self.spin_until(client.services_are_ready), f'no parameter services on {node_fqn}'
        future = client.set_parameters([Parameter(k, value=v) for k, v in values.items()])
        assert self.spin_until(future.done)
        return future.result().results


@pytest.fixture
def ros():
    h = Ros()
    yield h
    h.close()


def accepted(results):
    assert results and all(r.successful for r in results), [r.reason for r in results]
    return True


def refused(results, *words):
    assert len(results) == 1 and not results[0].successful
    reason = results[0].reason
    assert reason and all(w in reason for w in words), reason
    return True


def test_sim_v_max_set_while_running_clips_odom_twist(ros):
    sim = ros.add(RobotSim, '/r', {'v_max': 0.8})
    cmd = ros.probe.create_publisher(Twist, '/r/cmd_vel', SENSOR_QOS)
    command = Twist()
    command.linear.x = 1.0
    ros.probe.create_timer(0.02, lambda: cmd.publish(command))
    odom = []
    ros.probe.create_subscription(Odometry, '/r/odom', odom.append, SENSOR_QOS)
    assert ros.spin_until(lambda: odom and odom[-1].twist.twist.linear.x == pytest.approx(0.8))

    assert accepted(ros.set('/r/sim', v_max=0.3))
    n = len(odom)
    assert ros.spin_until(lambda: len(odom) > n and odom[-1].twist.twist.linear.x == pytest.approx(0.3))
    assert sim.get_parameter('v_max').value == 0.3
    assert accepted(ros.set('/r/sim', v_max=1))                 # an integer for a double, as at start-up
    assert sim.get_parameter('v_max').value == 1.0
    n = len(odom)
    assert ros.spin_until(lambda: len(odom) > n and odom[-1].twist.twist.linear.x == pytest.approx(1.0))

    assert refused(ros.set('/r/sim', v_max=-1.0), 'v_max', 'out of range')
    assert refused(ros.set('/r/sim', cmd_timeout=math.nan), 'cmd_timeout', 'out of range')
    assert refused(ros.set('/r/sim', publish_rate=50.0), 'read-only', 'publish_rate')
    assert refused(ros.set('/r/sim', initial_pose=[1.0, 2.0, 0.0]), 'read-only')
    assert sim.get_parameter('v_max').value == 1.0 and sim.limits.v_max == 1.0
    assert accepted(ros.set('/r/sim', cmd_timeout=2.0)) and sim.cmd_timeout == 2.0
    # what `ros2 param describe` shows
    future = ros.clients['/r/sim'].describe_parameters(['v_max', 'cmd_timeout', 'publish_rate', 'robot'])
    assert ros.spin_until(future.done)
    assert [d.read_only for d in future.result().descriptors] == [False, False, True, True]


def _odom(x, y, th, stamp):
    msg = Odometry()
    msg.header.stamp = stamp
    msg.pose.pose.position.x, msg.pose.pose.position.y = x, y
    quaternion_from_yaw(msg.pose.pose.orientation, th)
    return msg


def test_controller_gain_set_while_running_takes_effect(ros):
    """desai law (no integral state), both robots still: the command is linear in desai_k, so a quarter of
    the gains gives a quarter of the command; other gains reach the law, a gain it refuses does not."""
    ctl = ros.add(FormationControllerNode, '/f', {'law': 'desai', 'separation': 1.0, 'bearing': math.pi,
                                                  'offset': 0.5}, remap={'parent/odom': '/p/odom'})
    own = ros.probe.create_publisher(Odometry, '/f/odom', SENSOR_QOS)
    parent = ros.probe.create_publisher(Odometry, '/p/odom', SENSOR_QOS)

    def publish():
        stamp = ros.probe.get_clock().now().to_msg()
        parent.publish(_odom(0.0, 0.0, 0.0, stamp))
        own.publish(_odom(-2.0, 0.3, 0.0, stamp))       # 0.5 m too far behind, 0.3 m to the side
    ros.probe.create_timer(0.02, publish)
    cmds = []
    ros.probe.create_subscription(Twist, '/f/cmd_vel', cmds.append, SENSOR_QOS)
    assert ros.spin_until(lambda: len(cmds) > 5 and abs(cmds[-1].linear.x) > 0.1)
    before = (cmds[-1].linear.x, cmds[-1].angular.z)

    assert accepted(ros.set('/f/controller', desai_k=[2.0, 2.0]))
    assert ctl.controller.g.desai_k == (2.0, 2.0)
    n = len(cmds)
    assert ros.spin_until(lambda: len(cmds) > n + 3)
    after = (cmds[-1].linear.x, cmds[-1].angular.z)
    # the own pose is moved by the commands sent over a few ms, hence the tolerance
    assert after[0] == pytest.approx(0.25 * before[0], rel=0.05, abs=1e-3)
    assert after[1] == pytest.approx(0.25 * before[1], rel=0.05, abs=1e-3)

    assert accepted(ros.set('/f/controller', reaching_gain=10.0))
    assert ctl.controller.g.reaching == 10.0 and ctl.p.reaching_gain == 10.0
    assert accepted(ros.set('/f/controller', v_max=0.05))
    n = len(cmds)
    assert ros.spin_until(lambda: len(cmds) > n + 3)
    assert abs(cmds[-1].linear.x) <= 0.05 + 1e-12
    assert accepted(ros.set('/f/controller', parent_timeout=1.0)) and ctl.timeout == 1.0

    assert refused(ros.set('/f/controller', k=[0.0, 8.0]), 'must be > 0')       # the law refuses it
    assert refused(ros.set('/f/controller', k=[1.0]), 'exactly 2 values')
    assert refused(ros.set('/f/controller', reaching_gain=-1.0), 'reaching_gain', 'out of range')
    assert refused(ros.set('/f/controller', law='ism'), 'read-only')
    assert refused(ros.set('/f/controller', separation=2.0), 'read-only')
    assert ctl.controller.g.k == (8.0, 8.0) and list(ctl.get_parameter('k').value) == [8.0, 8.0]


def test_ism_gain_change_keeps_the_sliding_variable():
    """A new K rescales the integral so that s = e + K z is unchanged (core; no ROS)."""
    from nmr_formation.core.formation import FormationController, FormationGains, Geometry
    ctl = FormationController(Geometry(1.0, math.radians(240.0), 0.6))
    for _ in range(20):
        out = ctl.update((-1.0, 0.2, 0.1), (0.0, 0.0, 0.0), 0.01, parent_velocity=(1.0, 0.0))
    e = out.error
    s_before = [e[0] + 8.0 * ctl.z[0], e[1] + 8.0 * ctl.z[1]]
    ctl.set_gains(FormationGains(k=(2.0, 4.0)))
    assert [e[0] + 2.0 * ctl.z[0], e[1] + 4.0 * ctl.z[1]] == pytest.approx(s_before)
    with pytest.raises(ValueError):
        ctl.set_gains(FormationGains(k=(0.0, 4.0)))
    assert ctl.g.k == (2.0, 4.0)


def test_sets_on_the_other_nodes(ros):
    stab = ros.add(StabilizerNode, '/s')
    assert refused(ros.set('/s/stabilizer', lam=4.0), 'must exceed k0')           # lam <= k0 = 5
    assert stab.law.g.lam == 6.0 and stab.get_parameter('lam').value == 6.0
    assert accepted(ros.set('/s/stabilizer', lam=7.0)) and stab.law.g.lam == 7.0
    assert accepted(ros.set('/s/stabilizer', pose_timeout=1.0)) and stab.pose_timeout == 1.0
    assert refused(ros.set('/s/stabilizer', rate=10.0), 'read-only')

    obs = ros.add(HgoObserverNode, '/o', {'observer_type': 'parent_velocity'})
    assert accepted(ros.set('/o/observer', epsilon=0.05))
    assert all(ch.eps == 0.05 for ch in obs.observer.channels)
    assert accepted(ros.set('/o/observer', v_bound=3.0)) and obs.observer.v_bound == 3.0
    assert refused(ros.set('/o/observer', epsilon=0.0), 'out of range')
    assert refused(ros.set('/o/observer', observer_type='extended'), 'read-only')

    tracker = ros.add(TrackerNode, '/t')
    assert accepted(ros.set('/t/tracker', k1=3.0, w_max=1.0))
    assert tracker.law.g.k1 == 3.0 and tracker.limits.w_max == 1.0
    assert refused(ros.set('/t/tracker', trajectory='line'), 'read-only')
    reference = ros.add(LeaderReference, '/l')
    assert accepted(ros.set('/l/reference', v_max=0.5)) and reference.limits.v_max == 0.5
    assert refused(ros.set('/l/reference', trajectory_params='{"v": 2.0}'), 'read-only')


# -- a set in a recorded run ---------------------------------------------------------------------------------

SCENARIO = {
    'duration': 4.0, 'feedback': 'state',
    'leader': {'name': 'leader', 'pose': [0.0, 0.0, 0.0], 'trajectory': {'type': 'line', 'v': 0.5}},
    'followers': [{'name': 'f1', 'parent': 'leader', 'separation': 1.0, 'bearing': 240.0,
                   'pose': [-0.8, -0.6, 0.0]}],
}


def test_parameter_set_during_run_is_in_the_bag(tmp_path):
    from nmr_formation.bag import read_bag
    from nmr_formation.replay import load_plan
    scenario = tmp_path / 'short.yaml'
    scenario.write_text(yaml.safe_dump(SCENARIO))
    out = tmp_path / 'out'
    domain = pick_domain_id(seed=os.getpid() + 1)
    env = _node_env()
    env.pop('ROS_DOMAIN_ID', None)
    proc = subprocess.Popen([sys.executable, '-m', 'nmr_formation.cli', 'run', str(scenario), '--out', str(out),
                             '--domain-id', str(domain), '--no-progress'], cwd=tmp_path, env=env,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines = []
    reader = threading.Thread(target=lambda: lines.extend(proc.stdout), daemon=True)   # line by line
    reader.start()
    try:
        deadline = time.monotonic() + 120.0
        while not any(ln.startswith('ready:') for ln in lines):
            assert proc.poll() is None and time.monotonic() < deadline, ''.join(lines)
            time.sleep(0.05)
        context = Context()
        rclpy.init(context=context, domain_id=domain)
        try:
            node = Node('tuner', context=context)
            executor = make_executor(context)
            executor.add_node(node)
            client = AsyncParameterClient(node, '/f1/controller')
            deadline = time.monotonic() + TIMEOUT
            while not client.services_are_ready() and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            future = client.set_parameters([Parameter('reaching_gain', value=10.0)])
            while not future.done() and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
            assert future.done() and future.result().results[0].successful, future.result()
            set_at = node.get_clock().now().nanoseconds
            executor.shutdown(timeout_sec=1.0)
            node.destroy_node()
        finally:
            rclpy.try_shutdown(context=context)
        proc.wait(timeout=180)
        reader.join(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = ''.join(lines)
    assert proc.returncode == 0, text                      # the analysis of the bag included
    bag = out / scenario.stem                              # the run's bag directory (launch_plan.bag_path)
    events = [m for m in read_bag(bag, topics=['/parameter_events']) if m.msg.node == '/f1/controller']
    changes = [(m, p) for m in events for p in m.msg.changed_parameters if p.name == 'reaching_gain']
    assert len(changes) == 1, [m.msg for m in events]
    m, p = changes[0]
    assert p.value.double_value == 10.0 and m.type_name == 'rcl_interfaces/msg/ParameterEvent'
    stamp = m.msg.stamp.sec * 10**9 + m.msg.stamp.nanosec
    assert abs(stamp - set_at) < 5 * 10**9
    assert '/parameter_events' in load_plan(bag).topics          # `nmr-formation replay` reads it too
