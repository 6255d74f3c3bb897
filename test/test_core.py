"""Unit tests of the functional core (no ROS): models, laws, observers, digraph, and the paper's claims."""
import dataclasses
import math

import numpy as np
import pytest

from nmr_formation.core import formation as fm
from nmr_formation.core.graph import FormationGraph, GraphError
from nmr_formation.core.kinematics import (Limits, integrate_held, paper_disturbance, rk4_step, unicycle_rhs,
                                           wrap)
from nmr_formation.core.metrics import settle_time
from nmr_formation.core.observer import DiscreteHGO, ParentVelocityObserver
from nmr_formation.core.stabilization import ChainedFormSMC, StabilizerGains, chained_form
from nmr_formation.core.tracking import tracking_error
from nmr_formation.core.trajectories import FigureEight, PaperSine
from nmr_formation.scenario import load_scenario
from nmr_formation.sim import simulate

V = 'config/v_formation_paper.yaml'
RNG = np.random.default_rng(7)


def test_wrap_maps_to_half_open_interval():
    a = np.linspace(-20, 20, 1001)
    w = wrap(a)
    assert np.all(w >= -math.pi) and np.all(w < math.pi)
    assert np.allclose(np.cos(w), np.cos(a)) and np.allclose(np.sin(w), np.sin(a))
    assert wrap(math.pi) == -math.pi


def test_integrate_held_is_rk4_with_slip():
    """The vectorised Simpson form equals classical RK4 steps of x' = v h(th) - R(th) eta(t), th' = w."""
    states = RNG.normal(size=(4, 3))
    v, w = RNG.normal(size=4), RNG.normal(size=4) * 2
    dt, T = 0.001, 0.01
    got = integrate_held(states, v, w, 3.0, T, dt, paper_disturbance, np.array([True, False, True, True]))
    for i in range(4):
        x = states[i].copy()
        dist = i != 1
        for k in range(10):
            f = (lambda t, s, i=i: unicycle_rhs(s, v[i], w[i], tuple(paper_disturbance(t)) if dist else (0, 0)))
            x = rk4_step(f, 3.0 + k * dt, x, dt)
        assert np.allclose(got[i], x, atol=1e-12)


def _exact_motion(pose, v, w, h):
    x, y, th = pose
    if abs(w) < 1e-12:
        return np.array([x + v * h * math.cos(th), y + v * h * math.sin(th), th])
    return np.array([x + v / w * (math.sin(th + w * h) - math.sin(th)),
                     y - v / w * (math.cos(th + w * h) - math.cos(th)), th + w * h])


def test_chained_form_model_eq4():
    for _ in range(50):
        pose, v, w = RNG.normal(size=3) * 2, RNG.normal(), RNG.normal()
        h = 1e-6
        d = (np.array(chained_form(*_exact_motion(pose, v, w, h))) - np.array(chained_form(*_exact_motion(pose, v, w, -h)))) / (2 * h)
        x0, x1, x2 = chained_form(*pose)
        assert np.allclose(d, [w, x2 * w, v - x1 * w], atol=1e-6)


def test_tracking_error_model_eq23():
    for _ in range(50):
        pose, ref = RNG.normal(size=3), RNG.normal(size=3)
        v, w, vr, wr = RNG.normal(size=4)
        h = 1e-6
        ep = np.array(tracking_error(_exact_motion(pose, v, w, h), _exact_motion(ref, vr, wr, h)))
        em = np.array(tracking_error(_exact_motion(pose, v, w, -h), _exact_motion(ref, vr, wr, -h)))
        ex, ey, eth = tracking_error(pose, ref)
        assert np.allclose((ep - em) / (2 * h), [w * ey + v - vr * math.cos(eth), -w * ex + vr * math.sin(eth), w - wr],
                           atol=1e-6)


def test_formation_error_model_eq33():
    """e' = F(v_i, w_i, eth) + G(e) u, with eth' = w_i - w_j (the paper's Eq. 33 with its errata)."""
    for _ in range(100):
        geom = fm.Geometry(RNG.uniform(0.5, 3), RNG.uniform(-math.pi, math.pi), RNG.uniform(0.1, 1))
        pj, pi_ = RNG.normal(size=3) * 2, RNG.normal(size=3) * 2
        vj, wj, vi, wi = RNG.normal(size=4)
        h = 1e-6
        ep = np.array(fm.offset_point_error(_exact_motion(pj, vj, wj, h), _exact_motion(pi_, vi, wi, h), geom))
        em = np.array(fm.offset_point_error(_exact_motion(pj, vj, wj, -h), _exact_motion(pi_, vi, wi, -h), geom))
        e = fm.offset_point_error(pj, pi_, geom)
        F = fm.parent_term(vi, wi, e[2], geom)
        Gu = fm.input_term(e, vj, wj, geom)
        assert np.allclose((ep - em) / (2 * h), [F[0] + Gu[0], F[1] + Gu[1], wi - wj], atol=1e-5)


def test_ism_law_cancels_the_model_exactly():
    """u = -G^-1 rho gives e' = -K e - a sat(s/eps) - q s away from the singular line (delta -> 0)."""
    gains = fm.FormationGains(damping=0.0)
    geom = fm.Geometry(1.0, math.radians(240), 0.6)
    ctl = fm.FormationController(geom, gains)
    pj, pi_ = np.array([0.3, -0.2, 0.4]), np.array([1.0, 1.0, 0.1])
    vi, wi = 1.0, 0.2
    out = ctl.update(pj, pi_, 0.01, parent_velocity=(vi, wi))
    e = out.error
    F = fm.parent_term(vi, wi, e[2], geom)
    Gu = fm.input_term(e, out.v, out.w, geom)
    s = out.sliding
    assert s == pytest.approx((0.0, 0.0), abs=1e-12)          # ISM initialisation
    for k in range(2):
        expected = -gains.k[k] * e[k] - gains.a * max(-1, min(1, s[k] / gains.boundary_layer)) - gains.reaching * s[k]
        assert F[k] + Gu[k] == pytest.approx(expected, abs=1e-9)


def test_world_frame_law_is_nonsingular():
    geom = fm.Geometry(1.0, math.radians(240), 0.6)
    ctl = fm.FormationController(geom, law='ism_world')
    # put the follower exactly on ex = -d, where the body-frame G is singular
    pi_ = (0.0, 0.0, 0.0)
    pdx, pdy = math.cos(geom.bearing), math.sin(geom.bearing)
    pj = (pdx + 0.5 - 0.6 + 0.6, pdy, 0.0)     # offset point 0.5 m ahead of P^d along x: ex = -0.5
    out = ctl.update(pj, pi_, 0.01, parent_velocity=(1.0, 0.0))
    assert math.isfinite(out.v) and math.isfinite(out.w)


def test_limits_and_antiwindup_flag():
    geom = fm.Geometry(1.0, math.radians(240), 0.6)
    ctl = fm.FormationController(geom, limits=Limits(1.5, 3.0))
    out = ctl.update((5.0, 5.0, 0.0), (0.0, 0.0, 0.0), 0.01, parent_velocity=(1.0, 0.0))
    assert out.saturated and abs(out.v) <= 1.5 and abs(out.w) <= 3.0


def test_discrete_hgo_is_stable_at_any_rate_and_matches_fine_integration():
    for T in (0.001, 0.01, 0.1, 1.0):          # T / eps from 0.1 to 100
        o = DiscreteHGO(0.01)
        o.reset(1.0)
        for _ in range(200):
            q, p = o.update(0.0, T)           # a step from 1 to 0
        assert abs(q) < 1e-6 and abs(p) < 1e-3
    # against forward Euler at a tiny step with the measurement held
    eps, T = 0.02, 0.01
    o = DiscreteHGO(eps)
    o.reset(0.0)
    q_ref, p_ref, y_prev = 0.0, 0.0, 0.0
    for k in range(50):
        y = math.sin(5.0 * (k + 1) * T)
        q, p = o.update(y, T, known_input=0.3)
        h = T / 2000
        for m in range(2000):                          # first-order hold between the samples
            ym = y_prev + (y - y_prev) * (m + 0.5) / 2000
            dq = p_ref + 0.3 + 2 / eps * (ym - q_ref)
            dp = 1 / eps ** 2 * (ym - q_ref)
            q_ref, p_ref = q_ref + h * dq, p_ref + h * dp
        y_prev = y
        assert q == pytest.approx(q_ref, abs=1e-4) and p == pytest.approx(p_ref, rel=1e-3, abs=1e-3)


def test_parent_velocity_observer_estimates_a_circle():
    obs = ParentVelocityObserver(0.02)
    v, w, T = 1.0, 0.5, 0.01
    pose = np.array([0.0, 0.0, 3.0])
    for k in range(300):
        est = obs.update(tuple(pose), T)
        pose = _exact_motion(pose, v, w, T)
    assert est[0] == pytest.approx(v, abs=0.02) and est[1] == pytest.approx(w, abs=0.02)


def test_trajectories_give_consistent_derivatives():
    for traj in (PaperSine(), FigureEight()):
        for t in (0.0, 3.3, 17.0):
            h = 1e-5
            r, rp, rm = traj(t), traj(t + h), traj(t - h)
            assert r.v_dot == pytest.approx((rp.v - rm.v) / (2 * h), abs=1e-4)
            assert r.w_dot == pytest.approx((rp.w - rm.w) / (2 * h), abs=1e-4)
    assert all(FigureEight()(t).v > 0 for t in np.linspace(0, 60, 500))


def test_settle_time():
    t = np.arange(6.0)
    assert settle_time(t, [5, 3, 0.5, 2, 0.5, 0.1], 1.0) == 4.0
    assert settle_time(t, [0.1] * 6, 1.0) == 0.0
    assert settle_time(t, [0.1, 0.1, 0.1, 0.1, 0.1, 2.0], 1.0) is None


def test_graph_order_adjacency_and_rules():
    g = FormationGraph('L', {'f1': 'L', 'f2': 'L', 'f3': 'f1', 'f4': 'f2'})
    assert g.order == ['f1', 'f2', 'f3', 'f4'] and g.depth('f4') == 2
    a = g.adjacency()
    assert a.sum() == 4 and a[g.robots.index('f3'), g.robots.index('f1')] == 1
    assert np.all(g.laplacian().sum(axis=1) == 0)
    with pytest.raises(GraphError, match='cycle'):
        FormationGraph('L', {'a': 'b', 'b': 'a'})
    with pytest.raises(GraphError, match='unknown parent'):
        FormationGraph('L', {'a': 'zz'})
    with pytest.raises(GraphError, match='own parent'):
        FormationGraph('L', {'a': 'a'})


# -- section 3: single-robot problems -------------------------------------------------------------------------

def test_stabilization_from_2_1_1_reaches_origin_with_bounded_w():
    r = simulate(load_scenario('config/stabilization.yaml'))
    s = r.summary['robots']['robot']
    assert s['final_error_m'] < 1e-3 and s['settle_1cm_s'] is not None
    assert s['peak_w'] <= 5.0 * 0.5 + 1e-9                     # |w| <= k0 eps0
    assert abs(r.columns['robot.theta'][-1]) < 1e-2


def test_stabilization_guards():
    with pytest.raises(ValueError, match='must exceed'):
        ChainedFormSMC(StabilizerGains(lam=1.0))            # the paper's slope 1 < k0 diverges
    law = ChainedFormSMC()
    v, w, _ = law(2.0, 1.0, 0.0)                            # heading 0: kick rotation first
    assert v == 0.0 and w > 0


def test_tracking_circle_converges():
    s = simulate(load_scenario('config/tracking_circle.yaml')).summary['robots']['robot']
    assert s['settle_1cm_s'] is not None and s['settle_1cm_s'] < 10.0 and s['final_error_m'] < 1e-4


# -- section 4/5: the V formation -----------------------------------------------------------------------------

@pytest.fixture(scope='module')
def v_sf():
    return simulate(load_scenario(V))


def test_v_formation_state_feedback_meets_the_paper_claim(v_sf):
    for name, f in v_sf.summary['followers'].items():
        assert f['settle_1cm_s'] is not None and f['settle_1cm_s'] < 2.0, name
        t = v_sf.t
        tail = t >= t[-1] - 5.0
        err = np.hypot(v_sf.columns[f'{name}.e_x'], v_sf.columns[f'{name}.e_y'])
        assert err[tail].max() < 1e-5, name


def test_v_formation_output_feedback_settles_for_both_observers():
    base = load_scenario(V)
    for obs in ('extended', 'parent_velocity'):
        r = simulate(base.replaced(feedback='output', observer__type=obs))
        for name, f in r.summary['followers'].items():
            assert f['settle_1cm_s'] is not None and f['final_error_m'] < 1e-3, (obs, name)


@pytest.mark.parametrize('obs', ['extended', 'parent_velocity'])
def test_output_feedback_approaches_state_feedback_as_gain_rises(obs):
    """HGO recovery: the OF error trajectory tends to the SF one as eps -> 0 (sampled fast: 1 kHz)."""
    base = load_scenario(V).replaced(control_rate=1000.0, duration=6.0)
    sf = simulate(base)

    def distance(r):
        return max(np.sqrt(np.mean((np.hypot(r.columns[f'{n}.e_x'], r.columns[f'{n}.e_y'])
                                    - np.hypot(sf.columns[f'{n}.e_x'], sf.columns[f'{n}.e_y'])) ** 2))
                   for n in sf.summary['followers'])
    d = [distance(simulate(base.replaced(feedback='output', observer__type=obs, observer__epsilon=eps)))
         for eps in (0.04, 0.01, 0.0025)]
    assert d[0] > d[1] > d[2] and d[2] < 0.5 * d[0], d


def test_desai_baseline_runs_on_the_same_scenario():
    r = simulate(load_scenario(V).replaced(controller__type='desai'))
    for name, f in r.summary['followers'].items():
        assert f['settle_1cm_s'] is not None and f['final_error_m'] < 5e-3, name   # no integral action: ~1 mm


def test_actuator_limits_with_antiwindup():
    r = simulate(load_scenario('config/v_formation.yaml'))
    for name, f in r.summary['followers'].items():
        assert f['peak_v'] <= 1.5 + 1e-9 and f['peak_w'] <= 3.0 + 1e-9
        assert f['settle_1cm_s'] is not None and f['settle_1cm_s'] <= 6.5, name


def test_predict_pose_is_the_exact_arc():
    from nmr_formation.core.kinematics import predict_pose
    for _ in range(20):
        pose, (v, w), dt = RNG.normal(size=3), RNG.normal(size=2), RNG.uniform(0, 0.1)
        assert np.allclose(predict_pose(pose, v, w, dt), _exact_motion(pose, v, w, dt), atol=1e-12)
    assert np.allclose(predict_pose((1.0, 2.0, 0.3), 2.0, 0.0, 0.5), (1 + math.cos(0.3), 2 + math.sin(0.3), 0.3))


# -- feasibility under the limits (core.feasibility) ----------------------------------------------------------

def _follower(bearing_deg, separation=1.0, offset=0.6, name='f1', parent='leader'):
    from nmr_formation.core.feasibility import Follower
    return Follower(name, parent, separation, math.radians(bearing_deg), offset)


@pytest.mark.parametrize('bearing, slot_speed', [(90.0, 0.5), (270.0, 1.5), (180.0, 0.5 * math.sqrt(5.0))])
def test_ideal_formation_commands_on_a_circle(bearing, slot_speed):
    """Leader on a circle of radius 2 (v = 1, w = 0.5): a slot L = 1 to its left moves at w (R - L) = 0.5, to
    its right at w (R + L) = 1.5, behind it at w sqrt(R^2 + L^2); the ideal follower turns with the leader,
    its offset point (d = 0.6) on the slot, so its axle moves at sqrt(|u|^2 - (w d)^2)."""
    from nmr_formation.core.feasibility import ideal_commands
    from nmr_formation.core.trajectories import Circle
    t, cmds = ideal_commands((0.0, 0.0, 0.0), Circle(1.0, 0.5), [_follower(bearing)], Limits(), 20.0)
    v, w = cmds['f1']
    assert np.allclose(v, math.sqrt(slot_speed ** 2 - 0.3 ** 2), atol=1e-3) and np.allclose(w, 0.5, atol=1e-3)


def test_first_infeasible_names_the_robot_instant_and_limit():
    from nmr_formation.core.feasibility import first_infeasible
    from nmr_formation.core.trajectories import Circle
    followers = [_follower(90.0), _follower(270.0, name='f2')]
    assert first_infeasible((0, 0, 0), Circle(1.0, 0.5), followers, Limits(1.6, 3.0), 30.0) is None
    assert first_infeasible((0, 0, 0), Circle(1.0, 0.5), followers, Limits(), 30.0) is None
    bad = first_infeasible((0, 0, 0), Circle(1.0, 0.5), followers, Limits(1.4, 3.0), 30.0)
    assert bad is not None and bad.robot == 'f2' and bad.which == 'v_max' and bad.t < 0.1
    assert abs(bad.v) > 1.4 and 'f2' in bad.describe() and 'v_max = 1.4' in bad.describe()
    # the limits apply to the leader too: a w_max below its 0.5 rad/s clips it, and the V turns slower
    assert first_infeasible((0, 0, 0), Circle(1.0, 0.5), followers, Limits(3.0, 0.4), 30.0) is None
    # on a figure eight (leader |w| <= 0.66 rad/s) a slot 2 m to the right needs up to 1.46 rad/s
    eight = first_infeasible((0, 0, 0), FigureEight(3.0, 30.0), [_follower(270.0, 2.0)], Limits(10.0, 1.0), 30.0)
    assert eight is not None and eight.which == 'w_max' and abs(eight.w) > 1.0


def test_shipped_fleet_file_is_feasible_for_any_duration_and_the_paper_swing_is_not():
    """config/v_formation.yaml holds under |v| <= 1.5 over a whole period of its leader (400 s, checked to the
    horizon); with the paper's speed swing the same V breaks at t ~ 21.6 s."""
    from nmr_formation.core.feasibility import HORIZON
    scn = load_scenario('config/v_formation.yaml')
    assert HORIZON >= 400.0
    assert scn.with_overrides(duration=HORIZON).infeasible() is None
    paper_swing = dataclasses.replace(scn, trajectory={'type': 'paper_sine'}, duration=60.0)
    bad = paper_swing.infeasible()
    assert bad is not None and 21.0 < bad.t < 22.5 and bad.which == 'v_max'
    assert scn.feasibility() == {'feasible': True, 'checked_until': scn.duration}
    assert load_scenario(V).infeasible() is None          # unlimited
