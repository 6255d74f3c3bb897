"""`--compose node|robot|fleet|fleet:K`: the layouts of launch_plan.processes (no ROS: the plan only), the
checks of K before anything starts, and the CLI's refusal.  The runs: test_faults.py (a dead worker of
fleet:2) and test_lockstep_run.py (fleet:2 equals the reference)."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from nmr_formation.launch_plan import (ComposeError, check_compose, composed_robots, node_specs, parse_compose,
                                       processes)
from nmr_formation.scenario import load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
V = ROOT / 'config' / 'v_formation.yaml'


def plan_of(scn):
    specs = node_specs(scn, 'out')
    for s in specs:
        s.cmd = ['python', '-m', s.module, '--ros-args']
    return specs


def layout(scn, compose):
    return [composed_robots(p) for p in processes(plan_of(scn), compose) if p.members]


def tree(count, branching=2, tmp=None):
    raw = yaml.safe_load(V.read_text())
    raw.pop('followers')
    raw['fleet'] = {'shape': 'tree', 'count': count, 'branching': branching}
    return parse_scenario(raw, str(tmp or 'tree.yaml'))


@pytest.mark.parametrize('text, want', [('node', ('node', None)), ('robot', ('robot', None)),
                                        ('fleet', ('fleet', 1)), ('fleet:1', ('fleet', 1)),
                                        ('fleet:3', ('fleet', 3))])
def test_parse(text, want):
    assert parse_compose(text) == want


@pytest.mark.parametrize('text', ['fleet:0', 'fleet:-1', 'fleet:x', 'fleet:', 'fleet:2.5', 'robot:2', 'nodes', ''])
def test_parse_refuses(text):
    with pytest.raises(ComposeError) as exc:
        parse_compose(text)
    assert '\n' not in str(exc.value) and '--compose' in str(exc.value)


def test_k_above_robots_refused():
    assert check_compose('fleet:5', 5) == ('fleet', 5)
    with pytest.raises(ComposeError, match=r'6 processes for 5 robots; K must be 1\.\.5'):
        check_compose('fleet:6', 5)


def test_v_in_two_keeps_subtrees():
    """Depth first: leader, f1, f3 | f2, f4: only the leader -> f2 edge crosses the processes."""
    scn = load_scenario(V)
    assert layout(scn, 'fleet:2') == [['leader', 'f1', 'f3'], ['f2', 'f4']]
    assert layout(scn, 'fleet:1') == layout(scn, 'fleet') == [['leader', 'f1', 'f2', 'f3', 'f4']]
    assert layout(scn, 'fleet:5') == [['leader'], ['f1'], ['f3'], ['f2'], ['f4']]
    assert len(layout(scn, 'robot')) == 5


@pytest.mark.parametrize('count, k', [(14, 2), (30, 3), (62, 4), (9, 4)])
def test_tree_groups_balanced_few_cut_edges(count, k):
    """Every robot in exactly one process, sizes within one, every node of a robot with it, and (binary tree)
    few parent-child edges across processes: a cut of the depth-first order separates at most one branch per
    level (binary tree) from the run before it, so at most (k - 1) (depth + 1) edges, not one per robot."""
    scn = tree(count)
    specs = plan_of(scn)
    procs = [p for p in processes(specs, f'fleet:{k}') if p.members]
    groups = [composed_robots(p) for p in procs]
    robots = [r.name for r in scn.robots]
    assert sorted(r for g in groups for r in g) == sorted(robots)
    assert max(map(len, groups)) - min(map(len, groups)) <= 1 and len(groups) == k
    where = {r: i for i, g in enumerate(groups) for r in g}
    for p in procs:
        assert {m.robot for m in p.members} == set(composed_robots(p))
    assert {m.fqn for p in procs for m in p.members} == {s.fqn for s in specs if s.robot}
    depth = {scn.leader.name: 0}
    for f in scn.followers:
        depth[f.name] = depth[f.parent] + 1
    cut = sum(where[f.name] != where[f.parent] for f in scn.followers)
    assert cut <= (k - 1) * (max(depth.values()) + 1), (cut, groups)


def cli(*args):
    return subprocess.run([sys.executable, '-m', 'nmr_formation.cli', *args], cwd=ROOT, capture_output=True,
                          text=True, timeout=120)


@pytest.mark.parametrize('value, mentions', [('fleet:6', 'K must be 1..5'), ('fleet:0', 'whole number'),
                                             ('fleets', 'node, robot, fleet or fleet:K')])
@pytest.mark.parametrize('command', ['check', 'run'])
def test_cli_refuses_bad_compose_in_one_line(tmp_path, command, value, mentions):
    extra = ['--out', str(tmp_path / 'out')] if command == 'run' else []
    proc = cli(command, str(V), '--compose', value, *extra)
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and mentions in lines[0] and '--compose' in lines[0], proc.stderr
    assert not (tmp_path / 'out').exists() or not any((tmp_path / 'out').iterdir())


def test_check_accepts_fleet_k():
    assert cli('check', str(V), '--compose', 'fleet:3').returncode == 0
