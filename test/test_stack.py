"""launch_testing-style tests of the whole stack on config/v_formation.yaml (14 s of scenario time).

One stack per feedback mode (module-scoped): the active tests run while it runs, in file order; the
post-shutdown tests (at the end) stop it the way `nmr-formation run` does and look at exit codes, left-over
processes and the bag.  Timing is only checked within generous bands: the machine is shared.

Rates and errors of a wall-clock run depend on the cycles the machine gives it.  The stack (11 or 15
processes at 100 Hz) alone can keep both cores of this machine busy; then every node runs below its
configured rate for that reason alone.  The tests measure the machine (`launch_harness.CpuMeter`).  In a
run that got its cycles they judge against the configured rates and the 1 cm claim.  In a starved one
(cores saturated and some node below 90 % of its rate: `launch_harness.starved`; for the errors, the
leader's sim) every topic's floor is SATURATED_FRACTION of its rate, the errors are judged in the wider
STARVED_BAND, and the test prints which case it judged.  A node that blocks or dies fails either way.
"""
import math
import os
import time

import pytest
from geometry_msgs.msg import Pose2D, Twist, TwistStamped, Vector3Stamped
from nav_msgs.msg import Odometry

from launch_harness import FORMATION_BAND, STARVED_BAND, CpuMeter, lagging, launched, starved
from nmr_formation.bag import bag_info

SCENARIO = 'config/v_formation.yaml'
DURATION = 14.0
CONVERGED_AFTER = 11.0       # s of scenario time; headless settles to 1 cm by 6.2 s, ROS OF (f4) by ~9.5 s
RATE_FRACTION = 0.5          # measured rate must exceed this fraction of the configured one
SATURATED_FRACTION = 0.1     # ... of each topic's configured rate, in a starved run (CI: /f4/cmd_vel at 19 Hz)


def rate_floors(topics, configured: dict, control_rate: float, starved_run: bool) -> dict:
    """topic -> the rate [Hz] (or count per second) it must exceed: RATE_FRACTION of its configured rate
    (`configured`, else the control rate), SATURATED_FRACTION of it in a starved run (`starved_run`: module
    doc).  A node that blocks or dies fails either way."""
    fraction = SATURATED_FRACTION if starved_run else RATE_FRACTION
    return {topic: fraction * configured.get(topic, control_rate) for topic in topics}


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
    meter = CpuMeter()
    rates = stack.measure_rates(topics, window=2.0)
    busy = meter.busy()
    slowest, ratio = lagging(rates, configured, scn.control_rate)
    starve = starved(busy, ratio, 1.0)
    floors = rate_floors(rates, configured, scn.control_rate, starve)
    print(f'cores {100 * busy:.0f} % busy, slowest {slowest} at {100 * ratio:.0f} % of its rate'
          + (' (starved)' if starve else '')
          + ''.join(f'\n  {t}: {r:.1f} Hz > {floors[t]:.1f}' for t, r in rates.items()))
    for topic, rate in rates.items():
        assert rate > floors[topic], \
            f'{topic}: {rate:.1f} Hz, floor {floors[topic]:.1f} Hz; cores {100 * busy:.0f} % busy ({rates})'


def test_formation_converges(stack):
    """After CONVERGED_AFTER s the followers' error topics are below 1 cm.

    Judged on 1 s of messages per follower: at least 90 % of them below 1 cm and the median below 5 mm.
    Not the maximum: on a shared 2-core machine every process now and then stalls for tens of ms, and with
    the leader at ~1 m/s a 20 ms stall alone is a 2 cm transient; the headless reference is below 1 mm here.
    A window that misses the bound while the whole domain stalled (the leader's odometry, which nothing
    here disturbs, below half its rate: the open DDS defect of README "Faults") or the run was starved
    is measured once more; a starved last window is judged in the STARVED_BAND (module doc), and one that
    misses even that is skipped, saying why: the claim needs the cycles (lockstep runs judge the stack's
    computation without them, test_lockstep_run.py).
    """
    stack.wait_until(CONVERGED_AFTER, timeout=60.0)
    n = int(stack.scenario.control_rate)           # ~1 s of messages
    for window in (1, 2):
        meter = CpuMeter()
        boxes = {f.name: stack.subscribe(f'/{f.name}/formation/error', Vector3Stamped, depth=2 * n)
                 for f in stack.scenario.followers}
        leader = stack.subscribe(f'/{stack.scenario.leader.name}/odom', Odometry, depth=10 * n, raw=True)
        t0 = time.monotonic()
        try:
            for name, box in boxes.items():
                assert box.wait(n, timeout=30.0), f'{name}: only {len(box.items)} error messages in 30 s'
            span = time.monotonic() - t0
            busy = meter.busy()
            stalled = len(leader.items) < 0.5 * stack.scenario.simulation.publish_rate * span
            starve = starved(busy, len(leader.items) / span, stack.scenario.simulation.publish_rate)
            p90_max, median_max = STARVED_BAND if starve else FORMATION_BAND
            misses = []
            for name, box in boxes.items():
                err = sorted(math.hypot(m.vector.x, m.vector.y) for m in box.messages)
                p90, median = err[int(0.9 * (len(err) - 1))], err[len(err) // 2]
                if not (p90 < p90_max and median < median_max):
                    misses.append(f'{name}: |e| median {median:.4f} m, p90 {p90:.4f} m, max {err[-1]:.4f} m')
            print(f'window {window}: {len(leader.items)} leader odom in {span:.2f} s, cores {100 * busy:.0f} % busy, '
                  f'bound p90 < {p90_max} m, median < {median_max} m; misses: {misses or "none"}')
            if misses and window == 1 and (stalled or starve):
                continue
            if misses and starve:
                # seen on this 2-core machine: the leader's sim at 26-42 % of its rate, errors 0.3-1.1 m
                pytest.skip(f'the machine starved the run ({len(leader.items)} leader odom in {span:.2f} s, '
                            f'cores {100 * busy:.0f} % busy): the 1 cm claim cannot be judged; {"; ".join(misses)}')
            assert not misses, (f'{"; ".join(misses)} at t > {CONVERGED_AFTER} s (cores {100 * busy:.0f} % busy, '
                                f'{len(leader.items)} leader odom in {span:.2f} s)')
            break
        finally:
            stack.unsubscribe_all()


def test_runs_to_duration(stack):
    stack.wait_until(DURATION, timeout=60.0)
    stack.check_alive()


# -- post-shutdown tests ---------------------------------------------------------------------------------

@pytest.fixture(scope='module')
def stopped(stack):
    stack.busy = stack.cpu.busy()          # over the run, measured before the shutdown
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
    periodic = [t for t in rec.subscribes if not (t.startswith('/formation/') or t == '/diagnostics')]
    sim_topics = [t for t in periodic if t.endswith(('/pose', '/odom'))]
    configured = {t: scn.simulation.publish_rate for t in sim_topics}
    per_s = {t: info[t]['count'] / DURATION for t in periodic}
    slowest, ratio = lagging(per_s, configured, scn.control_rate)
    starve = starved(stopped.busy, ratio, 1.0)
    floors = rate_floors(periodic, configured, scn.control_rate, starve)
    print(f'cores {100 * stopped.busy:.0f} % busy over the run, slowest {slowest} at {100 * ratio:.0f} % of its '
          f'rate' + (' (starved)' if starve else ''))
    low = {t: (info[t]['count'], round(floors[t] * DURATION)) for t in periodic if per_s[t] <= floors[t]}
    assert not low, f'topic: (count, floor) {low}; cores {100 * stopped.busy:.0f} % busy over the run'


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
