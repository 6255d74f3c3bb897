"""The vectorised engine (core.fleet, `sim.simulate`'s default) equals the per-robot loop (`engine='robot'`,
the readable specification) to 1e-12 -- in practice bit for bit -- and the batch runner equals running each
scenario alone."""
import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest

from nmr_formation.batch import fleet_spec, simulate_batch
from nmr_formation.core.feasibility import Follower, ideal_commands
from nmr_formation.core.fleet import remainder, run_fleet
from nmr_formation.core.formation import Geometry
from nmr_formation.core.graph import FormationGraph
from nmr_formation.core.step import held_sum
from nmr_formation.core.trajectories import make_trajectory
from nmr_formation.scenario import Robot, load_scenario
from nmr_formation.sim import simulate

ROOT = Path(__file__).resolve().parents[1]
TOL = 1e-12
FORMATION_FILES = sorted(p.name for p in (ROOT / 'config').glob('*.yaml')
                         if load_scenario(p).task == 'formation')
# (feedback, observer): state feedback uses no observer
MODES = [('state', 'extended'), ('output', 'extended'), ('output', 'parent_velocity')]


def _noisy(scn, duration=3.0, **changes):
    """`scn` with seeded measurement noise and the paper's disturbance on the followers, shortened."""
    return scn.replaced(duration=duration, noise__position_std=0.002, noise__heading_std=0.01,
                               noise__seed=7, disturbance__type='paper',
                               disturbance__robots=tuple(r.name for r in scn.followers), **changes)


def tree_scenario(n_followers=40, branching=2, seed=3, **changes):
    """A generated tree (depth 5 for 40 followers, binary) under the fleet file's leader: each child 1 m
    behind its parent and offset sideways, started near its slot with a seeded perturbation."""
    base = load_scenario(ROOT / 'config/v_formation.yaml')
    rng = np.random.default_rng(seed)
    leader, d = base.robots[0], base.robots[1].geometry.offset
    robots, parents, queue, pose = [leader], {}, [leader.name], {leader.name: leader.pose}
    while len(robots) <= n_followers:
        parent = queue.pop(0)
        for j in range(branching):
            if len(robots) > n_followers:
                break
            name = f'f{len(robots)}'
            lateral = (j - (branching - 1) / 2) * 0.8
            geom = Geometry(math.hypot(1.0, lateral), math.atan2(lateral, -1.0) % (2 * math.pi), d)
            px, py, pth = pose[parent]
            a = pth + geom.bearing
            pose[name] = (px + geom.separation * math.cos(a) - d * math.cos(pth) + rng.uniform(-0.3, 0.3),
                          py + geom.separation * math.sin(a) - d * math.sin(pth) + rng.uniform(-0.3, 0.3),
                          pth + rng.uniform(-0.6, 0.6))
            robots.append(Robot(name, pose[name], parent, geom))
            parents[name] = parent
            queue.append(name)
    return dataclasses.replace(base, robots=robots, graph=FormationGraph(leader.name, parents), **changes)


def assert_same(a, b, tol=TOL):
    assert list(a.columns) == list(b.columns)
    for name in a.columns:
        np.testing.assert_allclose(b.columns[name], a.columns[name], rtol=0, atol=tol, equal_nan=True,
                                   err_msg=name)
    assert a.summary == b.summary


def _both(scn):
    ref = simulate(scn, engine='robot')
    got = simulate(scn)
    assert_same(ref, got)
    return ref, got


@pytest.mark.parametrize('path', FORMATION_FILES)
@pytest.mark.parametrize('feedback,observer', MODES)
def test_fleet_equals_per_robot_on_config_files(path, feedback, observer):
    scn = load_scenario(ROOT / 'config' / path)
    _both(scn.replaced(duration=3.0, feedback=feedback, observer__type=observer))
    _both(_noisy(scn, feedback=feedback, observer__type=observer))


@pytest.mark.parametrize('law,observer', [('ism_world', 'parent_velocity'), ('desai', 'parent_velocity')])
@pytest.mark.parametrize('feedback', ['state', 'output'])
def test_fleet_equals_per_robot_other_laws(law, observer, feedback):
    scn = load_scenario(ROOT / 'config/v_formation.yaml')
    _both(_noisy(scn, controller__type=law, feedback=feedback, observer__type=observer))


def test_fleet_equals_per_robot_with_latency_and_no_disturbance():
    scn = load_scenario(ROOT / 'config/v_formation_paper.yaml')
    _both(_noisy(scn).replaced(simulation__latency=0.004))
    _both(scn.replaced(duration=2.0, disturbance__type='none', disturbance__robots=()))
    _both(scn.replaced(duration=2.0, disturbance__robots=tuple(r.name for r in scn.robots)))   # leader too


@pytest.mark.parametrize('feedback,observer', MODES)
def test_fleet_equals_per_robot_on_a_deep_tree(feedback, observer):
    scn = _noisy(tree_scenario(), feedback=feedback, observer__type=observer)
    assert max(scn.graph.depth(n) for n in scn.graph.order) >= 5
    _both(scn)


def test_the_deep_tree_converges():
    """The generated tree is a formation, not just numbers: every follower within 1 cm well before 20 s."""
    r = simulate(tree_scenario(duration=20.0))
    assert all(f['settle_1cm_s'] is not None and f['settle_1cm_s'] < 10.0 for f in r.summary['followers'].values())


def test_batch_equals_each_scenario_alone():
    """Mixed grids, laws, feedback modes, noise seeds, a single-robot task: each result is the one of the
    scenario run alone, in input order, also when the batch is cut into chunks."""
    v = load_scenario(ROOT / 'config/v_formation_paper.yaml')
    rng = np.random.default_rng(5)
    batch = []
    for k in range(6):
        robots = [v.robots[0]] + [dataclasses.replace(r, pose=(r.pose[0] + rng.uniform(-2, 2),
                                                                r.pose[1] + rng.uniform(-2, 2),
                                                                rng.uniform(-math.pi, math.pi)))
                                  for r in v.followers]
        batch.append(v.replaced(robots=robots, duration=2.0, noise__seed=k,
                                         noise__position_std=0.001 * (k % 2)))
    batch[1] = batch[1].replaced(controller__k=(6.0, 9.0))
    batch[2] = dataclasses.replace(batch[2], trajectory={'type': 'circle', 'v': 1.0, 'w': 0.2})
    batch[3] = batch[3].replaced(control_rate=200.0)                    # another grid
    batch[4] = dataclasses.replace(batch[4], feedback='output')
    batch.append(dataclasses.replace(tree_scenario(12), duration=2.0))
    batch.append(load_scenario(ROOT / 'config/stabilization.yaml'))
    alone = [simulate(s) for s in batch]
    for max_robots in (4096, 7):
        together = simulate_batch(batch, max_robots=max_robots)
        assert len(together) == len(batch)
        for a, b in zip(alone, together):
            assert_same(a, b, tol=0.0)


def test_fleet_columns_are_the_per_robot_layout():
    scn = dataclasses.replace(load_scenario(ROOT / 'config/v_formation.yaml'), duration=0.5, feedback='output')
    r = simulate(scn)
    assert list(r.columns)[:6] == ['t', 'leader.x', 'leader.y', 'leader.theta', 'leader.v', 'leader.w']
    assert 'f4.v_parent_hat' in r.columns and len(r.t) == 51
    with pytest.raises(ValueError, match='engine'):
        simulate(scn, engine='gpu')


def test_held_sum_is_one_sequence_for_one_robot_and_many():
    rng = np.random.default_rng(2)
    for m, n in ((21, 2), (21, 1000), (41, 7), (3, 1)):
        terms = rng.normal(size=(m, n)) * 10.0 ** rng.integers(-3, 4, size=(m, n))
        many = held_sum(terms)
        one = [held_sum(np.ascontiguousarray(terms[:, j])) for j in range(n)]
        assert np.array_equal(many, one)
        assert many.shape == (n,)


def test_remainder_is_math_remainder():
    rng = np.random.default_rng(4)
    x = np.concatenate([rng.normal(size=2000) * 20, [0.0, -0.0, 1.0, 3.0, 5.0, -3.0, -5.0, 7.0, math.pi,
                                                      3 * math.pi, -math.pi, 1e300, 5e-324]])
    for y in (2 * math.pi, 2.0):
        got = remainder(x, y)
        want = np.array([math.remainder(v, y) for v in x])
        assert np.array_equal(got, want) and np.array_equal(np.signbit(got), np.signbit(want))


def test_feasibility_depth_levels_give_the_per_follower_values():
    """ideal_commands goes depth by depth; one follower at a time (a chain) gives the same bits."""
    scn = tree_scenario(20, branching=3)
    followers = [Follower(r.name, r.parent, r.geometry.separation, r.geometry.bearing, r.geometry.offset)
                 for r in scn.followers]
    traj = make_trajectory(scn.trajectory)
    _, together = ideal_commands(scn.robots[0].pose, traj, followers, scn.limits, 5.0)
    for f in followers:      # the path from the leader to f alone: one follower per depth
        chain, name = [], f.name
        while name != scn.robots[0].name:
            link = next(g for g in followers if g.name == name)
            chain.insert(0, link)
            name = link.parent
        _, alone = ideal_commands(scn.robots[0].pose, traj, chain, scn.limits, 5.0)
        assert np.array_equal(alone[f.name][0], together[f.name][0])
        assert np.array_equal(alone[f.name][1], together[f.name][1])


def test_guard_sees_every_sample_and_can_stop_the_run():
    scn = dataclasses.replace(load_scenario(ROOT / 'config/v_formation.yaml'), duration=1.0)
    spec = fleet_spec([scn])
    seen = []

    def guard(k, ex, ey):
        seen.append((k, float(np.hypot(ex, ey).max())))
        if k == 10:
            raise ArithmeticError('stop')
    with pytest.raises(ArithmeticError):
        run_fleet(spec, guard=guard)
    assert [k for k, _ in seen] == list(range(11))
    ref = simulate(scn, engine='robot')
    e0 = max(math.hypot(ref.columns[f'{f.name}.e_x'][0], ref.columns[f'{f.name}.e_y'][0]) for f in scn.followers)
    assert seen[0][1] == e0
    assert spec.recorded_floats() == 101 * (5 * 5 + 5 * 4)


@pytest.mark.parametrize('amplitude', [0.37, 2.5, 40.0])
@pytest.mark.parametrize('feedback,observer', MODES)
def test_fleet_equals_per_robot_with_a_disturbance_amplitude(amplitude, feedback, observer):
    """disturbance.amplitude != 1: the vectorised engine (one amplitude per robot row) is the per-robot loop
    (kinematics.ScaledDisturbance), and the amplitude changes the run."""
    scn = _noisy(load_scenario(ROOT / 'config/v_formation_paper.yaml'), feedback=feedback, observer__type=observer)
    ref, _ = _both(scn.replaced(disturbance__amplitude=amplitude))
    one = simulate(scn)
    assert np.abs(ref.columns['f1.x'] - one.columns['f1.x']).max() > 1e-6


@pytest.mark.parametrize('path', ['v_formation_paper.yaml', 'stabilization.yaml', 'tracking_circle.yaml'])
def test_amplitude_zero_is_an_undisturbed_run(path):
    """The same bits as disturbance.type none, on both engines and in the single-robot tasks."""
    scn = load_scenario(ROOT / 'config' / path)
    scn = scn.replaced(duration=2.0, disturbance__type='paper', disturbance__robots=tuple(r.name for r in scn.robots))
    none = scn.replaced(disturbance__type='none', disturbance__robots=())
    engines = ('fleet', 'robot') if scn.task == 'formation' else ('fleet',)
    for engine in engines:
        ref = simulate(none, engine=engine)
        assert_same(ref, simulate(scn.replaced(disturbance__amplitude=0.0), engine=engine), tol=0.0)
        disturbed = simulate(scn, engine=engine)
        assert max(np.abs(disturbed.columns[c] - ref.columns[c]).max() for c in ref.columns if c != 't') > 1e-6


def test_a_batch_of_amplitudes_is_one_population_equal_to_each_alone():
    """A sweep over the amplitude stays one vectorised run (the amplitude is per robot, not in grid_key);
    each result is the scenario run alone, to the bit."""
    from nmr_formation.batch import grid_key
    v = _noisy(load_scenario(ROOT / 'config/v_formation.yaml'), duration=2.0)
    batch = [v.replaced(disturbance__amplitude=a, noise__seed=k) for k, a in enumerate((1.0, 0.5, 3.0, 12.0))]
    batch.append(v.replaced(disturbance__amplitude=0.0))               # undisturbed: the no-disturbance group
    assert len({grid_key(s) for s in batch[:4]}) == 1
    spec = fleet_spec(batch[:4])
    assert spec.amplitude.tolist() == [1.0, 0.5, 3.0, 12.0] + [1.0] * 4 + [0.5] * 4 + [3.0] * 4 + [12.0] * 4
    for a, b in zip(batch, simulate_batch(batch)):
        assert_same(simulate(a, engine='robot'), b, tol=0.0)
