"""Fleets as data: `fleet:` shapes (core/shapes.py) and their expansion in the scenario.

The generator alone: each shape's slots, parents and counts; the derived separations and bearings put an
unperturbed follower exactly on its desired offset point; the seeded perturbation is reproducible.  In the
scenario: a shape expands into the explicit list (one code path after it), `check` prints the generated
graph (compactly for a big fleet), a tree five deep is feasible under the fleet's limits and converges
headless, and bad shape inputs are refused with one line naming the field.
"""
from __future__ import annotations

import copy
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from nmr_formation import cli
from nmr_formation.core.formation import Geometry, offset_point_error
from nmr_formation.core.shapes import SHAPES, ShapeError, generate, layout, tree_count, tree_parents
from nmr_formation.scenario import FOLLOWER_YAML_NODES, load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
TREE = yaml.safe_load((ROOT / 'config' / 'tree_fleet.yaml').read_text())
D = 0.6                                    # controller.offset of the shipped files


def members(shape, count, spacing=1.0, pose=(0.0, 0.0, 0.0), **kw):
    return generate(shape, count, spacing, leader='leader', leader_pose=pose, offset=D,
                    names=[f'f{k}' for k in range(1, count + 1)], **kw)


# -- the generator alone -------------------------------------------------------------------------------------

def test_column_is_single_file():
    parents, slots = layout('column', 4, 1.5)
    assert parents == [0, 1, 2, 3]
    assert np.allclose(slots, [[0, 0], [-1.5, 0], [-3.0, 0], [-4.5, 0], [-6.0, 0]])
    for m in members('column', 4, 1.5):
        assert m.separation == pytest.approx(1.5 - D) and m.bearing == pytest.approx(math.pi)


def test_line_is_abreast_alternating_right_left():
    parents, slots = layout('line', 5, 2.0)
    assert parents == [0, 0, 1, 2, 3]
    assert np.allclose(slots[1:], [[0, -2], [0, 2], [0, -4], [0, 4], [0, -6]])
    m = members('line', 2, 2.0)
    assert m[0].separation == pytest.approx(math.hypot(D, 2.0))
    assert m[0].bearing == pytest.approx(2 * math.pi - math.atan2(2.0, D))     # right: psi in (180, 360)
    assert m[1].bearing == pytest.approx(math.atan2(2.0, D))                   # left: psi in (0, 180)


def test_v_and_wedge_are_two_arms_at_the_angle():
    angle = math.radians(60.0)
    parents, slots = layout('V', 6, 1.0, angle=angle)
    assert parents == [0, 0, 1, 2, 3, 4]
    for k in range(1, 7):
        rank, side = (k + 1) // 2, (-1 if k % 2 else 1)
        assert np.allclose(slots[k], [-rank * math.cos(angle), side * rank * math.sin(angle)])
    assert layout('wedge', 6, 1.0, angle=angle)[1].tolist() == slots.tolist()
    # every robot on an arm one spacing from the one ahead of it
    for k, p in enumerate(parents, start=1):
        assert np.hypot(*(slots[k] - slots[p])) == pytest.approx(1.0)


def test_tree_parents_breadth_first():
    assert tree_parents(6, 2) == [0, 0, 1, 1, 2, 2]
    assert tree_parents(7, 3) == [0, 0, 0, 1, 1, 1, 2]
    assert tree_parents(5, [1, 2, 1]) == [0, 1, 1, 2, 3]        # leader -> f1 -> {f2, f3}, f2 -> f4, f3 -> f5
    assert tree_parents(4, [1, 1, 2]) == [0, 1, 2, 2]
    for b in (2, 3):                                            # the heap rule: parent of k is (k - 1) // b
        assert tree_parents(40, b) == [(k - 1) // b for k in range(1, 41)]
    assert tree_count(2, 5) == 62 and tree_count([1, 2, 1], 3) == 5
    with pytest.raises(ShapeError) as err:
        tree_parents(3, [2, 0])
    assert err.value.field == 'branching'


@pytest.mark.parametrize('count,branching', [(31, 2), (62, 2), (40, 3), (20, [1, 3, 1]), (9, [2, 1])])
def test_tree_is_drawn_tidy(count, branching):
    """Depth k is k spacings behind; robots of one depth at least a spacing apart; parents centred over their
    children; no two edges cross (children keep their parents' order)."""
    parents, slots = layout('tree', count, 1.0, branching=branching)
    depth = [0]
    for p in parents:
        depth.append(depth[p] + 1)
    depth = np.array(depth)
    assert np.allclose(slots[:, 0], -depth)
    for d in set(depth.tolist()):
        y = np.sort(slots[depth == d, 1])
        assert np.all(np.diff(y) >= 1.0 - 1e-12)
    kids = {}
    for k, p in enumerate(parents, start=1):
        kids.setdefault(p, []).append(k)
    for p, ks in kids.items():
        assert slots[p, 1] == pytest.approx(0.5 * (slots[ks[0], 1] + slots[ks[-1], 1]))
        assert np.all(np.diff(slots[ks, 1]) > 0)               # the first child on the right (smallest y)
    for d in set(depth.tolist()) - {0}:                         # parents' order = their children's order
        rows = [k for k in range(1, count + 1) if depth[k] == d]
        order = sorted(rows, key=lambda k: slots[k, 1])
        assert [slots[parents[k - 1], 1] for k in order] == sorted(slots[parents[k - 1], 1] for k in order)


@pytest.mark.parametrize('shape', SHAPES)
def test_unperturbed_followers_start_in_formation(shape):
    """The derived (L, psi) are exact: every follower started on its slot has zero formation error, with the
    leader anywhere, heading anywhere."""
    pose = (3.0, -2.0, math.radians(130.0))
    ms = members(shape, 13, 1.3, pose=pose, position=0.0, heading=0.0)
    assert len(ms) == 13 and len({m.name for m in ms}) == 13
    poses = {'leader': pose, **{m.name: m.pose for m in ms}}
    for m in ms:
        ex, ey, eth = offset_point_error(m.pose, poses[m.parent], Geometry(m.separation, m.bearing, D))
        assert abs(ex) < 1e-12 and abs(ey) < 1e-12 and abs(eth) < 1e-12, m
        assert 0.0 <= m.bearing < 2 * math.pi


def test_perturbation_is_seeded_bounded_and_prefix_stable():
    a = members('V', 10, position=0.5, heading=math.radians(30.0), seed=7)
    b = members('V', 10, position=0.5, heading=math.radians(30.0), seed=7)
    c = members('V', 10, position=0.5, heading=math.radians(30.0), seed=8)
    longer = members('V', 25, position=0.5, heading=math.radians(30.0), seed=7)
    exact = members('V', 10, position=0.0, heading=0.0)
    assert [m.pose for m in a] == [m.pose for m in b]                     # reproducible
    assert [m.pose for m in a] != [m.pose for m in c]                     # the seed matters
    assert [m.pose for m in longer[:10]] == [m.pose for m in a]          # more robots leave the first alone
    d = np.array([m.pose for m in a]) - np.array([m.pose for m in exact])
    assert np.all(np.abs(d[:, :2]) <= 0.5) and np.all(np.abs(d[:, 2]) <= math.radians(30.0))
    assert np.abs(d).min() > 0
    assert [(m.separation, m.bearing) for m in a] == [(m.separation, m.bearing) for m in exact]


def test_spacing_equal_to_the_offset_is_refused_by_the_generator():
    with pytest.raises(ShapeError) as err:
        members('column', 3, D)
    assert err.value.field == 'spacing'


# -- in the scenario -----------------------------------------------------------------------------------------

def scenario(fleet=None, **top):
    doc = copy.deepcopy(TREE)
    if fleet is not None:
        doc['fleet'] = fleet
    doc.update(top)
    return doc


def test_the_shipped_tree_is_three_deep_in_fifteen_processes():
    from nmr_formation.preflight import plan_specs
    scn = load_scenario(ROOT / 'config' / 'tree_fleet.yaml')
    assert scn.fleet['depth'] >= 3 and scn.graph.depth('f4') == 3
    assert [(r.parent, r.name) for r in scn.followers] == [('leader', 'f1'), ('f1', 'f2'), ('f1', 'f3'),
                                                           ('f2', 'f4')]
    assert len(plan_specs(scn.with_overrides(feedback='output'))[1]) <= 15
    assert scn.infeasible() is None


def test_a_shape_expands_into_the_explicit_list():
    """One code path after the expansion: the list written out gives the same scenario."""
    from nmr_formation.scenario import _fleet, Robot
    doc = scenario({'shape': 'tree', 'count': 9, 'branching': 2, 'spacing': 1.2,
                    'perturbation': {'position': 0.4, 'heading': 20.0, 'seed': 3}})
    shaped = parse_scenario(doc)
    leader = Robot(doc['leader']['name'], shaped.leader.pose)
    _, listed = _fleet(doc["fleet"], leader, D)
    explicit = copy.deepcopy(doc)
    del explicit['fleet']
    explicit['followers'] = listed
    written = parse_scenario(yaml.safe_load(yaml.safe_dump(explicit)))
    assert written.fleet is None and shaped.fleet['count'] == 9
    assert [(r.name, r.parent) for r in written.robots] == [(r.name, r.parent) for r in shaped.robots]
    for a, b in zip(written.followers, shaped.followers):
        assert a.geometry == b.geometry and a.pose == b.pose
    # overrides re-expand the same fleet
    assert shaped.with_overrides(feedback='output').robots == shaped.robots


def test_depth_five_tree_is_feasible_and_converges_headless():
    """A full binary tree five deep (62 followers, 31 m wide) behind a leader circling at 1 m/s, 0.02 rad/s,
    under the fleet's limits (|v| <= 1.5, |w| <= 3): the ideal formation holds (the outermost robots need
    1 + 15.5 x 0.02 = 1.31 m/s), and every follower settles within 1 cm in the headless reference."""
    from nmr_formation.sim import simulate
    doc = scenario({'shape': 'tree', 'count': tree_count(2, 5), 'branching': 2}, duration=8.0)
    doc['leader']['trajectory'] = {'type': 'circle', 'v': 1.0, 'w': 0.02}
    scn = parse_scenario(doc)
    assert scn.fleet['depth'] == 5 and len(scn.followers) == 62
    assert scn.infeasible() is None
    result = simulate(scn)
    rows = result.summary['followers']
    assert len(rows) == 62
    assert all(r['settle_1cm_s'] is not None and r['final_error_m'] < 1e-3 for r in rows.values()), \
        {n: (r['settle_1cm_s'], r['final_error_m']) for n, r in rows.items() if r['settle_1cm_s'] is None}
    print('depth-5 tree, 62 followers: worst 1 cm settle',
          max(r['settle_1cm_s'] for r in rows.values()), 's')


def test_a_deep_narrow_tree_holds_under_the_fleet_leader():
    """The fleet file's own leader (paper_sine, v up to 1.1 m/s, w up to 0.1 rad/s): a tree six deep that is
    two robots wide is feasible and converges."""
    from nmr_formation.sim import simulate
    scn = parse_scenario(scenario({'shape': 'tree', 'count': 11, 'branching': [2, 1]}, duration=10.0))
    assert scn.fleet['depth'] == 6 and scn.infeasible() is None
    rows = simulate(scn).summary['followers']
    assert all(r['settle_1cm_s'] is not None for r in rows.values())


def run_cli(argv, capsys):
    code = cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_check_prints_the_generated_graph(capsys):
    code, out, err = run_cli(['check', ROOT / 'config' / 'tree_fleet.yaml'], capsys)
    assert code == 0 and not err, err
    lines = out.splitlines()
    assert 'generated: fleet tree of 4' in lines[1] and '3 deep' in lines[1]
    assert lines[2].split() == ['leader', '->', 'f1', 'L', '=', '0.400', 'm', 'psi', '=', '180.00', 'deg',
                                'depth', '1']
    assert [ln.split()[:3] for ln in lines[2:]] == [['leader', '->', 'f1'], ['f1', '->', 'f2'],
                                                    ['f1', '->', 'f3'], ['f2', '->', 'f4']]


def test_check_prints_a_big_fleet_compactly(tmp_path, capsys):
    path = tmp_path / 'big.yaml'
    doc = scenario({'shape': 'column', 'count': 500}, duration=1.0)
    path.write_text(yaml.safe_dump(doc))
    code, out, err = run_cli(['check', path, '--compose', 'fleet'], capsys)
    assert code == 0, err
    lines = out.splitlines()
    assert len(lines) <= cli.GRAPH_LINES + 3
    assert '500 followers, 500 deep' in lines[1] and '... 476 more' in out
    assert lines[-1].split()[:3] == ['f499', '->', 'f500']


# bad shape inputs: (the fleet section or a change of the document, the field named, a phrase of the fix)
BAD = {
    'unknown_shape': ({'shape': 'circle', 'count': 4}, 'fleet.shape', 'line, column, V, wedge, tree'),
    'missing_shape': ({'count': 4}, 'fleet.shape', 'missing'),
    'missing_count': ({'shape': 'V'}, 'fleet.count', 'missing'),
    'zero_count': ({'shape': 'V', 'count': 0}, 'fleet.count', 'at least 1'),
    'float_count': ({'shape': 'V', 'count': 4.5}, 'fleet.count', 'integer'),
    'count_beyond_the_yaml_bound': ({'shape': 'line', 'count': 10 ** 9}, 'fleet.count', 'max_yaml_nodes'),
    'negative_spacing': ({'shape': 'column', 'count': 3, 'spacing': -1.0}, 'fleet.spacing', '> 0'),
    'spacing_on_the_offset': ({'shape': 'column', 'count': 3, 'spacing': 0.6}, 'fleet.spacing',
                              'other than 0.6'),
    'tiny_spacing': ({'shape': 'column', 'count': 3, 'spacing': 0.6000000001}, 'fleet.spacing', 'separation'),
    'typo_key': ({'shape': 'V', 'count': 4, 'spacng': 1.0}, 'fleet.spacng', "did you mean 'spacing'"),
    'angle_on_a_tree': ({'shape': 'tree', 'count': 4, 'angle': 30}, 'fleet.angle', 'belongs to shape V'),
    'branching_on_a_V': ({'shape': 'V', 'count': 4, 'branching': 2}, 'fleet.branching', 'shape tree'),
    'zero_angle': ({'shape': 'V', 'count': 4, 'angle': 0}, 'fleet.angle', 'between 0 and 180'),
    'zero_branching': ({'shape': 'tree', 'count': 4, 'branching': 0}, 'fleet.branching', 'at least 1'),
    'zero_in_branching_list': ({'shape': 'tree', 'count': 4, 'branching': [2, 0]}, 'fleet.branching[1]',
                               'at least 1'),
    'empty_branching_list': ({'shape': 'tree', 'count': 4, 'branching': []}, 'fleet.branching', 'non-empty'),
    'bad_name_prefix': ({'shape': 'V', 'count': 4, 'name': '9f'}, 'fleet.name', 'not a valid ROS name'),
    'name_of_the_leader': ({'shape': 'V', 'count': 4, 'name': 'leader'}, None, None),   # leader1.. : fine
    'follower_named_as_the_leader': ({'shape': 'V', 'count': 12, 'name': 'r'}, 'fleet.name', "leader's name"),
    'negative_seed': ({'shape': 'V', 'count': 4, 'perturbation': {'seed': -1}}, 'fleet.perturbation.seed', '>= 0'),
    'negative_heading_perturbation': ({'shape': 'V', 'count': 4, 'perturbation': {'heading': -5}},
                                      'fleet.perturbation.heading', '>= 0'),
    'unknown_perturbation_key': ({'shape': 'V', 'count': 4, 'perturbation': {'angle': 5}},
                                 'fleet.perturbation.angle', 'unknown key'),
    'fleet_not_a_mapping': (['V', 4], 'fleet', 'mapping'),
}


@pytest.mark.parametrize('case', sorted(BAD))
def test_bad_shape_is_refused(case, tmp_path, capsys):
    fleet, field, phrase = BAD[case]
    doc = scenario(fleet)
    if case == 'follower_named_as_the_leader':
        doc['leader']['name'] = 'r7'
    path = tmp_path / f'{case}.yaml'
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    for argv in (['check', path], ['sim', path, '--out', tmp_path / 'out']):
        code, out, err = run_cli(argv, capsys)
        if field is None:                   # a valid variant next to the refused ones
            assert code == 0, err
            break
        assert code == 2, (case, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1, err
        assert lines[0].startswith(f'error: {path}: {field}:'), lines[0]
        assert phrase in lines[0], lines[0]
        assert not (tmp_path / 'out').exists()


def test_fleet_and_followers_together_are_refused(tmp_path, capsys):
    doc = scenario()
    doc['followers'] = yaml.safe_load((ROOT / 'config' / 'v_formation.yaml').read_text())['followers']
    path = tmp_path / 'both.yaml'
    path.write_text(yaml.safe_dump(doc))
    code, _, err = run_cli(['check', path], capsys)
    assert code == 2 and f'error: {path}: fleet: give the followers either' in err


def test_fleet_on_a_single_robot_task_is_refused(tmp_path, capsys):
    path = tmp_path / 'stab.yaml'
    path.write_text('task: stabilization\nduration: 5.0\nrobot: {name: r, pose: [1, 1, 10]}\n'
                    'fleet: {shape: V, count: 3}\n')
    code, _, err = run_cli(['check', path], capsys)
    assert code == 2 and 'fleet: a stabilization scenario drives one robot' in err


def test_the_count_bound_is_the_yaml_one(tmp_path):
    """N is bounded by max_yaml_nodes (the list written out), raised with its own variable; refused in a
    fresh process at once, nothing generated."""
    import os
    limit = 1000 // FOLLOWER_YAML_NODES
    path = tmp_path / 'n.yaml'
    path.write_text(yaml.safe_dump(scenario({'shape': 'column', 'count': limit + 1}, duration=1.0)))
    env = dict(os.environ, NMR_FORMATION_MAX_YAML_NODES='1000')
    res = subprocess.run([sys.executable, '-m', 'nmr_formation.cli', 'check', str(path), '--compose', 'fleet'],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and 'Traceback' not in res.stderr
    assert 'fleet.count' in res.stderr and 'NMR_FORMATION_MAX_YAML_NODES' in res.stderr
    path.write_text(yaml.safe_dump(scenario({'shape': 'column', 'count': limit}, duration=1.0)))
    res = subprocess.run([sys.executable, '-m', 'nmr_formation.cli', 'check', str(path), '--compose', 'fleet'],
                         cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr


def test_a_recording_of_a_generated_fleet_is_read_back(tmp_path):
    """analyze and replay read a recording whose /formation/scenario has a `fleet:` instead of a list: both
    expand it to the same robots and edges as the run did."""
    import bagfactory
    from nmr_formation.analysis import load_run
    from nmr_formation.bag import bag_info
    from nmr_formation.replay import _digraph
    made = bagfactory.write_bag(tmp_path / 'tree', scenario=ROOT / 'config' / 'tree_fleet.yaml', duration=1.0)
    edges = [(r.parent, r.name) for r in made.scenario.followers]
    robots, got = _digraph(made.path, bag_info(made.path))
    assert robots == ['leader', 'f1', 'f2', 'f3', 'f4'] and got == edges
    run = load_run(made.path)
    assert run.parents == {name: parent for parent, name in edges}
