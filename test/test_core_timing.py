"""The nodes' watchdog policy and time-alignment maths (core.watchdog, core.alignment), without rclpy."""
import math
import subprocess
import sys

import pytest

from nmr_formation.core.alignment import (MISDATED_FLOOR, CommandHistory, advance_pose, measurement_ns, misdated,
                                          sample_period_ns, yaw_of, yaw_quaternion)
from nmr_formation.core.watchdog import RESET_AFTER_STOP, RUN, STOP, WAIT, Watchdog, fresh

MS = 1_000_000     # ns


def test_core_timing_imports_no_ros():
    code = ('import sys, nmr_formation.core.watchdog, nmr_formation.core.alignment; '
            'print(sorted(m for m in sys.modules if m.split(".")[0] in ("rclpy", "rcl_interfaces")))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == '[]'


# -- watchdog ------------------------------------------------------------------------------------------------

def test_fresh_is_at_most_timeout_old():
    assert fresh(0.35, 0.35) and not fresh(0.3501, 0.35) and not fresh(None, 0.35)


def test_watchdog_waits_for_the_first_inputs_only_within_the_timeout():
    dog = Watchdog(0.3)
    d = dog.check(100.0, 0.1, [None, 0.01])
    assert d.action == WAIT and d.stale == (0,) and not dog.stopped
    d = dog.check(100.3, 0.31, [None, 0.01])          # the first message is late: stop
    assert d.action == STOP and d.stale == (0,) and d.new_stop and dog.stopped


def test_watchdog_a_stale_input_after_one_was_received_stops_at_once():
    dog = Watchdog(0.3)
    d = dog.check(100.0, 0.05, [0.31, None])          # one stale, one never received: no waiting
    assert d.action == STOP and d.stale == (0, 1) and d.new_stop


def test_watchdog_counts_a_stop_once_and_resumes_when_fresh():
    dog = Watchdog(0.3)
    assert dog.check(10.0, 5.0, [0.01]).action == RUN
    first = dog.check(10.5, 5.5, [0.4])
    again = dog.check(10.6, 5.6, [0.5])
    assert first.action == again.action == STOP and first.new_stop and not again.new_stop
    d = dog.check(11.0, 6.0, [0.0])                  # stopped 0.5 s: resume without reset
    assert d.action == RUN and d.resumed_after == pytest.approx(0.5) and not d.reset and not dog.stopped
    assert dog.check(11.01, 6.01, [0.01]) == type(d)(RUN)      # running on: nothing to resume


def test_watchdog_resets_after_a_long_stop_only():
    dog = Watchdog(0.3)
    dog.check(10.0, 5.0, [0.5])
    d = dog.check(10.0 + RESET_AFTER_STOP + 0.1, 6.2, [0.0])
    assert d.action == RUN and d.reset
    assert RESET_AFTER_STOP == 1.0


def test_watchdog_with_reset_after_none_resets_after_every_stop():
    dog = Watchdog(0.3, reset_after=None)
    dog.check(10.0, 5.0, [0.5])
    assert dog.check(10.02, 5.02, [0.0]).reset


def test_watchdog_stop_for_the_nodes_own_reason_then_resume():
    dog = Watchdog(0.3)
    assert dog.stop(10.0) and not dog.stop(10.1)       # a non-finite output: one stop
    d = dog.check(11.5, 6.0, [0.0])
    assert d.action == RUN and d.reset and d.resumed_after == pytest.approx(1.5)


def test_watchdog_timeout_change_applies_at_the_next_look():
    dog = Watchdog(0.3)
    assert dog.check(10.0, 5.0, [0.5]).action == STOP
    dog.timeout = 1.0
    assert dog.check(10.1, 5.1, [0.6]).action == RUN


# -- alignment -----------------------------------------------------------------------------------------------

def test_advance_pose_forward_and_back():
    assert advance_pose((1.0, 2.0, 0.5), 1.0, 0.0, 0.1) == pytest.approx((1.0 + 0.1 * math.cos(0.5),
                                                                           2.0 + 0.1 * math.sin(0.5), 0.5))
    assert advance_pose((0.0, 0.0, 0.0), 0.0, 2.0, 0.1)[2] == pytest.approx(0.2)
    there = advance_pose((0.0, 0.0, 0.0), 0.4, 0.7, 0.25)
    assert advance_pose(there, 0.4, 0.7, -0.25) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    assert advance_pose((1.0, 2.0, 3.0), 5.0, 5.0, 0.0) == (1.0, 2.0, 3.0)


def test_command_history_moves_a_pose_with_the_commands_in_force():
    h = CommandHistory()
    t = 5_000 * MS
    h.record(t - 100 * MS, 1.0, 0.0)                   # 1 m/s straight from t - 0.1 s
    h.record(t - 50 * MS, 0.0, 1.0)                    # then turning at 1 rad/s
    assert h.command_at(t - 75 * MS) == (1.0, 0.0) and h.command_at(t) == (0.0, 1.0)
    assert h.command_at(t - 200 * MS) == (0.0, 0.0)      # before any command: standing
    assert h.advance((0.0, 0.0, 0.0), t - 100 * MS, t) == pytest.approx((0.05, 0.0, 0.05))
    assert h.advance((0.05, 0.0, 0.05), t, t - 100 * MS) == pytest.approx((0.0, 0.0, 0.0), abs=1e-12)
    assert h.speed_spread(t - 120 * MS, t) == 1.0 and h.speed_spread(t - 40 * MS, t) == 0.0


def test_command_history_keeps_the_command_in_force_at_its_horizon():
    h = CommandHistory(keep=1.0)
    for i in range(30):
        h.record(i * 100 * MS, float(i), 0.0)
    assert h.command_at(2_950 * MS) == (29.0, 0.0)
    assert h.command_at(1_950 * MS) == (19.0, 0.0)      # within keep of the last record (2.9 s): kept
    assert h.command_at(1_850 * MS) == (18.0, 0.0)      # the one in force at the horizon (1.9 s) is kept
    assert h.command_at(1_750 * MS) == (0.0, 0.0)       # older ones are gone


def test_measurement_ns_takes_a_plausible_source_timestamp_else_the_arrival():
    now = 10_000 * MS
    assert measurement_ns(now, 0.35, now - 20 * MS) == now - 20 * MS
    assert measurement_ns(now, 0.35, None) == now
    assert measurement_ns(now, 0.35, 0) == now
    assert measurement_ns(now, 0.35, now + 1) == now                 # from the future
    assert measurement_ns(now, 0.35, now - 351 * MS) == now          # older than the timeout


def test_measurement_ns_snaps_down_to_the_sample_grid():
    start, period = 1_000 * MS + 3, sample_period_ns(100.0)
    assert period == 10 * MS and sample_period_ns(30.0) == 33_333_333
    now = start + 57 * MS
    assert measurement_ns(now, 0.35, start + 52 * MS, start, period) == start + 50 * MS
    assert measurement_ns(now, 0.35, start + 50 * MS, start, period) == start + 50 * MS
    assert measurement_ns(now, 0.35, start - 5 * MS, start, period) == start - 5 * MS   # before the start


def test_misdated_is_beyond_half_a_period_of_motion_plus_the_floor():
    period, speed = 0.01, 1.0
    bound = 0.5 * speed * period + MISDATED_FLOOR
    assert not misdated((bound - 1e-6, 0.0), (0.0, 0.0), speed, period)
    assert misdated((bound + 1e-6, 0.0), (0.0, 0.0), speed, period)
    assert not misdated((bound + 1e-6, 0.0), (0.0, 0.0), -speed, period, slack=1e-5)


@pytest.mark.parametrize('yaw', [0.0, 0.3, -2.5, math.pi - 1e-9])
def test_yaw_quaternion_round_trip(yaw):
    x, y, z, w = yaw_quaternion(yaw)
    assert (x, y) == (0.0, 0.0) and math.hypot(z, w) == pytest.approx(1.0)
    assert yaw_of(x, y, z, w) == pytest.approx(yaw)
