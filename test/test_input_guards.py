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
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'   # before any rclpy context exists

from nmr_formation.core.kinematics import Limits  # noqa: E402
from nmr_formation.core.plausibility import (ACCEPT, REINIT, REINIT_SAMPLES, REJECT, JumpBounds,  # noqa: E402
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
    """A forger sets the stamp (odom) 100 s ahead: the interval counts only up to arrival + margin."""
    assert allowed_dt(100.0, 0.005, 0.35) == pytest.approx(0.355)
    assert allowed_dt(-3.0, 0.01, 0.35) == 0.0                  # a stamp in the past: no time at all
    assert allowed_dt(0.01, 0.0001, 0.35, period=0.01) == pytest.approx(0.02)   # a burst after a hiccup
    guard = JumpGuard(FLEET, 0.35)
    assert guard.check((0.0, 0.0, 0.0), 10.0, 10.0) == ACCEPT
    assert guard.check((100.0, 0.0, 0.0), 110.0, 10.005) == REJECT
    assert '100.000 m' in guard.reason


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
