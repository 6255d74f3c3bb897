"""The lockstep protocol's ROS-free bookkeeping (nmr_formation.lockstep) and the scenario's clock mode."""
import struct

import pytest

from nmr_formation.cdr import header_stamp_ns
from nmr_formation.lockstep import SampleBuffer, SeqCounter, StepBarrier, period_ns, stamp_ns, step_of
from nmr_formation.scenario import ScenarioError, load_scenario, parse_scenario


def test_stamps_name_samples():
    p = period_ns(100.0)
    assert p == 10_000_000
    for k in (0, 1, 7, 2999, 10**6):
        assert step_of(stamp_ns(k, p), p) == k
    assert step_of(stamp_ns(5, p) + 1, p) == 5          # a nanosecond of rounding is tolerated
    assert step_of(stamp_ns(5, p) + 3_000_000, p) is None
    assert step_of(-p, p) is None


def test_header_stamp_of_serialized_message():
    cdr = b'\x00\x01\x00\x00' + struct.pack('<iI', 12, 340_000_000) + b'rest'
    assert header_stamp_ns(cdr) == 12_340_000_000


def test_barrier_advances_when_every_robot_acknowledged():
    b = StepBarrier(['a', 'b', 'c'], n_steps=3)
    assert b.ack('a', 0) is None and b.ack('c', 0) is None
    assert b.missing() == ['b']
    assert b.ack('a', 1) is None and b.ignored == 1      # another step's: ignored
    assert b.ack('b', 0) == 'advance' and b.k == 1
    assert b.ack('a', 1) is None and b.ack('a', 1) is None  # twice the same robot is still one
    assert b.ack('b', 1) is None and b.ack('c', 1) == 'advance'
    for r in 'abc':
        last = b.ack(r, 2)
    assert last == 'done' and b.finished
    assert b.ack('a', 3) is None


def test_sample_buffer_takes_a_complete_sample_once():
    buf = SampleBuffer(('own', 'parent'))
    buf.put('own', 0, 1.0)
    assert buf.take(0) is None
    buf.put('parent', 1, 20.0)                 # early: the next sample's
    buf.put('parent', 0, 2.0)
    assert buf.take(0) == {'own': 1.0, 'parent': 2.0}
    assert buf.take(0) is None
    buf.put('own', 1, None)                    # rejected: the last valid one stands in
    assert buf.take(1) == {'own': 1.0, 'parent': 20.0}


def test_sample_buffer_without_any_valid_value_says_so():
    buf = SampleBuffer(('own',))
    buf.put('own', 0, None)
    with pytest.raises(LookupError):
        buf.take(0)


def test_seq_counter_prefers_the_publication_sequence_number():
    c = SeqCounter()
    assert c.step({'publication_sequence_number': 1}) == 0
    assert c.step({'publication_sequence_number': 5}) == 4
    d = SeqCounter()
    assert [d.step({}), d.step(None), d.step({'publication_sequence_number': None})] == [0, 1, 2]


def test_clock_mode_in_the_scenario():
    raw = load_scenario('config/v_formation.yaml').raw
    assert load_scenario('config/v_formation.yaml').simulation.clock == 'wall'
    sim = dict(raw['simulation'], clock='lockstep')
    assert parse_scenario({**raw, 'simulation': sim}).simulation.clock == 'lockstep'
    with pytest.raises(ScenarioError, match='simulation.clock'):
        parse_scenario({**raw, 'simulation': dict(sim, clock='sim')})
    with pytest.raises(ScenarioError, match='latency'):
        parse_scenario({**raw, 'simulation': dict(sim, latency=0.01)})
    assert load_scenario('config/v_formation.yaml').with_overrides(clock='lockstep').simulation.clock == 'lockstep'
    with pytest.raises(ScenarioError, match='formation task'):
        load_scenario('config/stabilization.yaml').with_overrides(clock='lockstep')


def test_seq_counter_continues_the_count_of_a_restarted_writer():
    c = SeqCounter()
    assert [c.step({'publication_sequence_number': s}) for s in (1, 2, 3)] == [0, 1, 2]
    assert c.step({'publication_sequence_number': 1}) == 3      # a new writer: its first message is the next
    assert c.step({'publication_sequence_number': 2}) == 4
    late = SeqCounter(first=40)                                # a restarted receiver knows its next step
    assert [late.step({'publication_sequence_number': s}) for s in (41, 42)] == [40, 41]


def test_snapshots_restore_noise_controller_and_observer_state_exactly():
    import json
    from nmr_formation.core.formation import FormationController, Geometry
    from nmr_formation.core.kinematics import MeasurementNoise
    from nmr_formation.core.observer import ExtendedErrorObserver, ParentVelocityObserver
    from nmr_formation.core.step import (controller_state, noise_state, observer_state, set_controller_state,
                                         set_noise_state, set_observer_state)
    from nmr_formation.lockstep import parse_snapshot, snapshot_text

    def trip(state):
        node, back = parse_snapshot(snapshot_text('/f1/x', state))
        assert node == '/f1/x'
        return json.loads(json.dumps(back))

    noise = MeasurementNoise(0.01, 0.1, 3)
    noise.apply((0.0, 0.0, 0.0))
    twin = MeasurementNoise(0.01, 0.1, 3)
    set_noise_state(twin, trip(noise_state(noise)))
    assert noise.apply((1.0, 2.0, 3.0)) == twin.apply((1.0, 2.0, 3.0))
    geo = Geometry(1.0, 2.0, 0.5)
    a, b = FormationController(geo), FormationController(geo)
    a.update((0.1, 0.2, 0.3), (1.0, 1.0, 0.0), 0.01, parent_velocity=(1.0, 0.1))
    set_controller_state(b, trip(controller_state(a)))
    args = ((0.15, 0.22, 0.31), (1.01, 1.0, 0.001), 0.01)
    assert a.update(*args, parent_velocity=(1.0, 0.1)) == b.update(*args, parent_velocity=(1.0, 0.1))
    for make, inputs in ((lambda: ExtendedErrorObserver(0.01), lambda k: ((0.1 * k, 0.2 / (k + 1), 0.0), (0.3, k))),
                         (lambda: ParentVelocityObserver(0.01), lambda k: ((0.1 * k, 0.01 * k * k, 3.1 + k),))):
        o, p = make(), make()
        for k in range(3):
            o.update(*inputs(k), 0.01)
        set_observer_state(p, trip(observer_state(o)))
        assert o.update(*inputs(3), 0.01) == p.update(*inputs(3), 0.01)


def test_a_stall_on_another_hosts_robot_is_judged_by_the_graph():
    """Across hosts (`run --host`) the nodes a stalled step waits on may run elsewhere: in the graph they
    count as alive (the run waits them out as a slow step), gone from it as lost."""
    from types import SimpleNamespace

    from nmr_formation import lockstep_watch
    specs = [SimpleNamespace(fqn='/f2/sim', robot='f2', executable='robot_sim', members=[]),
             SimpleNamespace(fqn='/f2/controller', robot='f2', executable='formation_controller', members=[]),
             SimpleNamespace(fqn='/f1/sim', robot='f1', executable='robot_sim', members=[])]
    graph = {'/f2/sim', '/f2/controller', '/f1/sim'}
    stack = SimpleNamespace(children=[], slow_steps=[], resume_started=None, host='base', specs=specs,
                            host_of={'/f2/sim': 'branch2', '/f2/controller': 'branch2', '/f1/sim': 'base'},
                            graph_nodes=lambda: graph, node=SimpleNamespace(create_subscription=lambda *a, **k: None))
    watch = lockstep_watch.LockstepWatch(stack)
    assert watch.suspects(['f2']) == ([], ['/f2/sim', '/f2/controller'])
    graph.discard('/f2/controller')
    assert watch.suspects(['f2']) == (['/f2/controller (gone from the graph)'], ['/f2/sim'])


def test_a_stall_on_live_nodes_is_waited_out_and_a_frozen_one_is_not(monkeypatch):
    """The orchestrator's view of a stall report (lockstep_watch.LockstepWatch.slow_stall): while the nodes
    the step waits on are alive and running the run waits (a loaded machine), up to SLOW_STALL_LIMIT s;
    once one of them is stopped (SIGSTOP) it fails at the next recheck; a completed step records the wait."""
    import json
    import signal
    import subprocess
    import time
    from types import SimpleNamespace

    from nmr_formation import lockstep_watch

    proc = subprocess.Popen(['sleep', '60'])
    try:
        child = SimpleNamespace(name='/recorder', popen=proc, poll=proc.poll,
                                spec=SimpleNamespace(executable='recorder', members=[], robot=None))
        stack = SimpleNamespace(children=[child], slow_steps=[], resume_started=None, host=None,
                                node=SimpleNamespace(create_subscription=lambda *a, **k: None))
        watch = lockstep_watch.LockstepWatch(stack)
        said = []

        def report(state, **kw):
            watch._on_status(SimpleNamespace(data=json.dumps({'state': state, 'step': 300, 't': 3.0, **kw})))

        report('stalled', missing=['recorder'], idle_s=1.03)
        assert watch.slow_stall(said.append) and len(said) == 1
        assert 'alive and running' in said[0] and 'no answer from /recorder' in said[0]
        assert watch.slow_stall(said.append) and len(said) == 1          # said once
        report('resumed')
        assert watch.stalled is None and stack.slow_steps[0]['step'] == 300
        assert stack.slow_steps[0]['waited_s'] >= 1.03

        report('stalled', missing=['recorder'], idle_s=1.0)
        assert watch.slow_stall(said.append)
        proc.send_signal(signal.SIGSTOP)
        time.sleep(0.1)
        watch._slow_checked -= 1.0                                        # the recheck is due
        assert not watch.slow_stall(said.append)
        assert '(frozen: stopped)' in watch.describe_stall()
        proc.send_signal(signal.SIGCONT)

        report('stalled', missing=['recorder'], idle_s=1.0)
        monkeypatch.setattr(lockstep_watch, 'SLOW_STALL_LIMIT', 0.05)
        assert watch.slow_stall(said.append)
        time.sleep(0.1)
        assert not watch.slow_stall(said.append)                        # waited long enough: a failure
    finally:
        proc.kill()
        proc.wait()
