"""Unit tests of core.step, the per-robot computation the headless reference and the lockstep nodes share."""

import numpy as np

import math

import pytest

from nmr_formation.core.kinematics import (DISTURBANCE_SPEED, DISTURBANCES, ScaledDisturbance, disturbance_speed,
                                           integrate_held, make_disturbance, paper_disturbance)
from nmr_formation.core.step import integrate_one, plant_step, robot_noise
from nmr_formation.scenario import load_scenario
from nmr_formation.sim import simulate

RNG = np.random.default_rng(11)


def test_integrate_one_is_integrate_held_for_one_robot():
    """Same RK4 (Simpson) steps as the vectorised integrator, to rounding; with and without slip."""
    for _ in range(20):
        pose = tuple(RNG.normal(size=3) * 2)
        v, w, t0 = RNG.normal(), RNG.normal() * 2, abs(RNG.normal()) * 10
        for dist in (None, paper_disturbance):
            got = integrate_one(pose, v, w, t0, 0.01, 0.001, dist, True)
            ref = integrate_held(np.array([pose]), np.array([v]), np.array([w]), t0, 0.01, 0.001, dist,
                                 np.array([True]))[0]
            assert np.allclose(got, ref, rtol=0, atol=1e-14)
            assert all(isinstance(q, float) for q in got)


def test_plant_step_latency_splits_the_interval():
    pose, old, new = (0.1, -0.2, 0.3), (1.0, 0.5), (0.2, -1.0)
    got = plant_step(pose, old, new, 2.0, 0.01, 0.001, latency=0.004)
    mid = integrate_one(pose, *old, 2.0, 0.004, 0.001)
    assert got == integrate_one(mid, *new, 2.004, 0.006, 0.001)
    assert plant_step(pose, old, new, 2.0, 0.01, 0.001) == integrate_one(pose, *new, 2.0, 0.01, 0.001)


def test_plant_step_is_a_pure_function():
    """Called again with the same inputs it returns the same bits (the caches hold inputs only)."""
    pose = (0.3, 0.5, 1.7)
    a = [plant_step(pose, (0, 0), (1.0, 0.2), k * 0.01, 0.01, 0.001, 0.0, paper_disturbance, True) for k in range(80)]
    b = [plant_step(pose, (0, 0), (1.0, 0.2), k * 0.01, 0.01, 0.001, 0.0, paper_disturbance, True) for k in range(80)]
    assert a == b


def test_noise_is_one_stream_per_robot():
    """Robot i draws from its own generator seeded seed + i, whatever the other robots draw."""
    a = robot_noise(0.01, 0.02, 5, 3)
    b = robot_noise(0.01, 0.02, 8, 0)
    for _ in range(5):
        assert a.apply((1.0, 2.0, 3.0)) == b.apply((1.0, 2.0, 3.0))


def test_headless_noise_uses_the_per_robot_streams():
    scn = load_scenario('config/v_formation.yaml').replaced(duration=0.05, noise__position_std=0.01,
                              noise__heading_std=0.01, noise__seed=4)
    r = simulate(scn)
    leader = scn.robots[0]
    first = robot_noise(0.01, 0.01, 4, 0).apply(leader.pose)
    # f1's error at t = 0 uses the leader's first measurement, which depends on stream 0 only
    import math
    from nmr_formation.core.formation import offset_point_error
    f1 = scn.robots[1]
    own = robot_noise(0.01, 0.01, 4, 1).apply(f1.pose)
    e = offset_point_error(own, first, f1.geometry)
    assert math.isclose(r.columns['f1.e_x'][0], e[0], abs_tol=0) and math.isclose(r.columns['f1.e_y'][0], e[1],
                                                                                 abs_tol=0)


def test_make_disturbance_is_the_amplitude_times_eta():
    """The factor's one definition: amplitude 1 is DISTURBANCES[kind] itself (today's runs, bit for bit), 0 or
    kind none is no disturbance, anything else amplitude x eta(t) to the bit, in integrate_held and in
    core.step (the sims' and the lockstep nodes' plant) alike; a bad amplitude is refused."""
    assert make_disturbance('paper') is make_disturbance('paper', 1.0) is DISTURBANCES['paper']
    assert make_disturbance('paper', 0.0) is None and make_disturbance('none', 3.0) is None
    eta = make_disturbance('paper', 2.5)
    assert eta == ScaledDisturbance('paper', 2.5) and hash(eta) == hash(ScaledDisturbance('paper', 2.5))
    t = np.linspace(0.0, 30.0, 301)
    assert np.array_equal(eta(t), 2.5 * paper_disturbance(t))
    hand = (lambda tt: 2.5 * paper_disturbance(tt))
    pose = (0.3, -0.4, 0.7)
    for t0 in (0.0, 1.23):
        held = integrate_held(np.array([pose]), np.array([0.8]), np.array([-0.3]), t0, 0.01, 0.001, eta,
                              np.array([True]))
        assert np.array_equal(held, integrate_held(np.array([pose]), np.array([0.8]), np.array([-0.3]), t0, 0.01,
                                                   0.001, hand, np.array([True])))
        assert plant_step(pose, (0, 0), (0.8, -0.3), t0, 0.01, 0.001, 0.0, eta, True) == \
            integrate_one(pose, 0.8, -0.3, t0, 0.01, 0.001, hand, True)
    assert disturbance_speed('paper', 2.5) == 2.5 * DISTURBANCE_SPEED['paper']
    for bad in (-0.1, math.inf, math.nan):
        with pytest.raises(ValueError, match='amplitude'):
            make_disturbance('paper', bad)
    with pytest.raises(ValueError, match='windy'):
        make_disturbance('windy', 1.0)
