"""The lockstep protocol's ROS-free bookkeeping (nmr_formation.lockstep) and the scenario's clock mode."""
import struct

import pytest

from nmr_formation.lockstep import SampleBuffer, SeqCounter, StepBarrier, header_stamp_ns, period_ns, stamp_ns, step_of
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
    assert load_scenario('config/v_formation.yaml').clock == 'wall'
    sim = dict(raw['simulation'], clock='lockstep')
    assert parse_scenario({**raw, 'simulation': sim}).clock == 'lockstep'
    with pytest.raises(ScenarioError, match='simulation.clock'):
        parse_scenario({**raw, 'simulation': dict(sim, clock='sim')})
    with pytest.raises(ScenarioError, match='latency'):
        parse_scenario({**raw, 'simulation': dict(sim, latency=0.01)})
    assert load_scenario('config/v_formation.yaml').with_overrides(clock='lockstep').clock == 'lockstep'
    with pytest.raises(ScenarioError, match='formation task'):
        load_scenario('config/stabilization.yaml').with_overrides(clock='lockstep')
