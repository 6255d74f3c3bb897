"""launch_testing-style tests of the whole stack on config/v_formation.yaml (14 s of scenario time).

One stack per feedback mode (module-scoped): the active tests run while it runs, in file order; the
post-shutdown tests (at the end) stop it the way `nmr-formation run` does and look at exit codes, left-over
processes and the bag.  Timing is only checked within generous bands: the machine is shared.
"""
import math
import os
import time

import pytest
from geometry_msgs.msg import Pose2D, Twist, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry

from launch_harness import launched
from nmr_formation.bag import bag_info

SCENARIO = 'config/v_formation.yaml'
DURATION = 14.0
CONVERGED_AFTER = 11.0       # s of scenario time; headless settles to 1 cm by 6.2 s, ROS OF (f4) by ~9.5 s
RATE_FRACTION = 0.5          # measured rate must exceed this fraction of the configured one


@pytest.fixture(scope='module', params=['state', 'output'])
def stack(request, tmp_path_factory):
    out = tmp_path_factory.mktemp(f'stack_{request.param}')
    with launched(SCENARIO, out, feedback=request.param, duration=DURATION) as handle:
        yield handle


@pytest.fixture(scope='module')
def robots(stack):
    return {r.name for r in stack.scenario.robots}


def _robot_of(topic: str, robots) -> str | None:
    part = topic.split('/')[1] if topic.startswith('/') and topic.count('/') >= 2 else None
    return part if part in robots else None


# -- active tests ----------------------------------------------------------------------------------------

def test_ready_and_started(stack):
    assert stack.ready_s is not None
    assert stack.stack.start_ns is not None
    stack.check_alive()


def test_followers_listen_only_to_parent_and_self(stack, robots):
    """Every subscription of each controller / observer is its own or its parent's topic (or not a robot's)."""
    for f in stack.scenario.followers:
        nodes = [f'/{f.name}/controller'] + ([f'/{f.name}/observer'] if stack.scenario.feedback == 'output' else [])
        for fqn in nodes:
            topics = stack.subscriptions_of(fqn)
            foreign = [t for t in topics if _robot_of(t, robots) not in (None, f.name, f.parent)]
            assert not foreign, f'{fqn} subscribes to other robots\' topics: {foreign}'
            expected = set(stack.spec(fqn).subscribes)
            assert expected <= set(topics), f'{fqn}: missing subscriptions {expected - set(topics)}'


def test_followers_publish_their_topics(stack):
    for spec in stack.specs:
        if spec.executable == 'recorder':
            continue
        assert set(spec.publishes) <= set(stack.publications_of(spec.fqn)), spec.fqn


def test_no_node_uses_shared_memory_transport(stack):
    """Every node talks UDP on loopback only (nmr_formation/fastdds_loopback.xml): none maps a Fast DDS
    shared-memory port, through which a frozen or killed node stalls the whole domain.  This test process
    (whose node is one of the domain's participants) included."""
    using = {}
    for pid in stack.pids + [os.getpid()]:
        try:
            with open(f'/proc/{pid}/maps') as fh:
                ports = {line.split()[-1] for line in fh if '/dev/shm/fastrtps_port' in line}
        except FileNotFoundError:
            continue
        if ports:
            using[pid] = sorted(ports)
    example = next(iter(using.values()), [])[:3]
    assert stack.pids and not using, \
        f'{len(using)} processes map shared-memory ports, e.g. {example}: {sorted(using)}'


def test_rates(stack):
    """Sample topics of every kind flow at > 50 % of their configured rate."""
    scn = stack.scenario
    last = scn.followers[-1].name
    topics = {f'/{scn.leader.name}/pose': Pose2D, f'/{last}/odom': Odometry,
              f'/{scn.leader.name}/cmd_vel': Twist, f'/{last}/cmd_vel': Twist,
              f'/{last}/formation/error': Vector3Stamped}
    configured = {f'/{scn.leader.name}/pose': scn.simulation.publish_rate, f'/{last}/odom': scn.simulation.publish_rate}
    if scn.feedback == 'output':
        kind = 'disturbance' if scn.observer.type == 'extended' else 'parent_velocity'
        topics[f'/{last}/observer/{kind}'] = Vector3Stamped if kind == 'disturbance' else TwistStamped
    rates = stack.measure_rates(topics, window=2.0)
    for topic, rate in rates.items():
        want = configured.get(topic, scn.control_rate)
        assert rate > RATE_FRACTION * want, f'{topic}: {rate:.1f} Hz, configured {want:g} Hz ({rates})'


def test_formation_converges(stack):
    """After CONVERGED_AFTER s the followers' error topics are below 1 cm.

    Judged on 1 s of messages per follower: at least 90 % of them below 1 cm and the median below 5 mm.
    Not the maximum: on a shared 2-core machine every process now and then stalls for tens of ms, and with
    the leader at ~1 m/s a 20 ms stall alone is a 2 cm transient; the headless reference is below 1 mm here.
    """
    stack.wait_until(CONVERGED_AFTER, timeout=60.0)
    n = int(stack.scenario.control_rate)           # ~1 s of messages
    for window in (1, 2):
        # A window in which the whole domain stalled (the leader's odometry, which nothing here disturbs,
        # below half its rate: the open DDS defect of README "Faults") is measured once more, later.
        boxes = {f.name: stack.subscribe(f'/{f.name}/formation/error', Vector3Stamped, depth=2 * n)
                 for f in stack.scenario.followers}
        leader = stack.subscribe(f'/{stack.scenario.leader.name}/odom', Odometry, depth=10 * n)
        t0 = time.monotonic()
        try:
            for name, box in boxes.items():
                assert box.wait(n, timeout=30.0), f'{name}: only {len(box.items)} error messages in 30 s'
            span = time.monotonic() - t0
            stalled = len(leader.messages) < 0.5 * stack.scenario.simulation.publish_rate * span
            if stalled and window == 1:
                print(f'domain stall in the first window ({len(leader.messages)} leader odom in {span:.2f} s): '
                      'measuring again')
                continue
            for name, box in boxes.items():
                err = sorted(math.hypot(m.vector.x, m.vector.y) for m in box.messages)
                p90, median = err[int(0.9 * (len(err) - 1))], err[len(err) // 2]
                assert p90 < 0.01 and median < 0.005, \
                    f'{name}: |e| median {median:.4f} m, p90 {p90:.4f} m, max {err[-1]:.4f} m at t > {CONVERGED_AFTER} s'
            break
        finally:
            stack.unsubscribe_all()


def test_runs_to_duration(stack):
    stack.wait_until(DURATION, timeout=60.0)
    stack.check_alive()


# -- post-shutdown tests ---------------------------------------------------------------------------------

@pytest.fixture(scope='module')
def stopped(stack):
    stack.shutdown()
    return stack


def test_exit_codes(stopped):
    codes = stopped.exit_codes
    assert codes and all(rc == 0 for rc in codes.values()), codes


def test_no_process_left(stopped):
    assert stopped.pids
    assert not stopped.leftover_pids()


def test_bag_has_every_topic_at_rate(stopped):
    """The recorder got every published topic, the periodic ones at > 50 % of their rate over the run."""
    info = bag_info(stopped.bag)
    rec = stopped.spec('/recorder')
    missing = set(rec.subscribes) - set(info)
    assert not missing, f'not recorded: {missing}'
    assert info['/formation/start']['count'] == 1 and info['/formation/scenario']['count'] == 1
    scn = stopped.scenario
    for topic in rec.subscribes:
        if topic.startswith('/formation/') or topic == '/diagnostics':
            continue
        rate = scn.simulation.publish_rate if topic.endswith(('/pose', '/odom')) else scn.control_rate
        assert info[topic]['count'] > RATE_FRACTION * rate * DURATION, (topic, info[topic]['count'])


def test_followers_have_their_inputs_at_the_start(stopped):
    """No follower node starts without its inputs: each got them before the start, as in the headless
    reference, where every robot acts at t = 0.  The node that reads only inputs published before the start
    is the state-feedback controller (own and parent odometry) and the observer (poses); neither may ever
    have been in the health state `waiting_for_inputs` (an input never received).  Guards the
    orchestrator's DDS-level readiness check: with the ROS graph's view alone an observer now and then got
    its parent's poses only 0.3 s after the start (4 of 10 runs), its robot idle meanwhile."""
    executable = 'hgo_observer' if stopped.scenario.feedback == 'output' else 'formation_controller'
    waited = [s.fqn for s in stopped.specs if s.executable == executable
              and 'waiting_for_inputs' in stopped.log(s.fqn)]
    assert [s for s in stopped.specs if s.executable == executable]
    assert not waited, f'started without all their inputs: {waited}'
