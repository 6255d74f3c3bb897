"""The configuration sections (core/config.py `setting`): one definition per field, from the YAML to a node.

(a) A section field's YAML key path is its attribute path on the Scenario, and a value written there reaches
the node parameter the field declares, unchanged (no hand mapping in launch_plan).  (b) The nodes' parameter
specs are the fields' own default, description, range and writability.  (c) A node process imports neither
the simulator nor the scenario loader.  No ROS processes are started.
"""
import copy
import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from nmr_formation.core.config import ros_name, ros_value
from nmr_formation.launch_plan import node_specs
from nmr_formation.node_params import check_parameters, specs
from nmr_formation.scenario import SECTIONS, ScenarioError, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
BASE = {'stabilizer': 'stabilization', 'tracker': 'tracking_circle'}     # section -> the config/ file it runs in
CHANGED = {'controller.type': 'ism_world', 'observer.type': 'parent_velocity', 'controller.rate': 50.0,
           'noise.seed': 5, 'stabilizer.lam': 7.0, 'simulation.publish_rate': 200.0}   # valid with the rest


# section -> the nodes it configures
NODES = {'controller': ['formation_controller'], 'observer': ['formation_controller', 'hgo_observer'],
         'stabilizer': ['stabilizer'], 'tracker': ['tracker'], 'simulation': ['robot_sim'], 'noise': ['robot_sim'],
         'watchdog': ['robot_sim', 'formation_controller', 'hgo_observer'], 'disturbance': ['robot_sim']}


def _doc(stem: str) -> dict:
    return yaml.safe_load((ROOT / 'config' / f'{stem}.yaml').read_text())


def _ros_fields():
    return [(name, f) for name, cls in SECTIONS.items() for f in dataclasses.fields(cls)
            if ros_name(f) is not None]


def _new_value(key, f):
    if key in CHANGED:
        return CHANGED[key]
    if isinstance(f.default, tuple):
        return [3.0, 4.0]
    return 0.5 * f.default if f.default else 0.1


@pytest.mark.parametrize('section,f', _ros_fields(), ids=lambda x: getattr(x, 'name', x))
def test_a_section_field_reaches_its_node_parameter(section, f):
    key = f'{section}.{f.name}'
    doc = _doc(BASE.get(section, 'v_formation'))
    if section in ('observer', 'watchdog') or key == 'controller.rate':
        doc['feedback'] = 'output'
    value = _new_value(key, f)
    doc.setdefault(section, {})[f.name] = value
    scn = parse_scenario(doc, key)
    typed = getattr(getattr(scn, section), f.name)            # the YAML key path is the attribute path
    expected = math.radians(value) if f.metadata['degrees'] else (tuple(value) if isinstance(value, list) else value)
    assert typed == pytest.approx(expected) and typed != f.default, (key, typed)
    got = [s for s in node_specs(scn, 'out/x') if ros_name(f) in s.parameters]
    assert got, f'{key}: no node gets {ros_name(f)}'
    for s in got:
        want = ros_value(expected)
        if ros_name(f) == 'noise_seed':
            want = value + [r.name for r in scn.robots].index(s.robot)
        assert s.parameters[ros_name(f)] == pytest.approx(want), (key, s.fqn, s.parameters[ros_name(f)])
        assert check_parameters(s.executable, s.parameters) == []


def test_node_parameters_are_the_section_fields():
    """Every section field with a ROS name is declared, by some node, with the field's own metadata."""
    for section, f in _ros_fields():
        ps = [p for e in NODES[section] for p in specs(e) if p.name == ros_name(f)]
        assert ps, f'{section}.{f.name}: no node declares {ros_name(f)}'
        m = f.metadata
        for p in ps:
            if p.name == 'rate':
                assert (p.default, p.min, p.max) == (f.default, m['min'], m['max'])
                continue
            assert p.default == ros_value(f.default), (p.name, p.default)
            assert (p.min, p.max, tuple(p.choices), p.dynamic) == (m['min'], m['max'], m['choices'], m['dynamic'])
            assert p.description == m['what'] or p.name in ('observer_type', 'parent_timeout'), p.name


def test_defaults_are_the_sections_defaults():
    """A file without sections runs on the dataclasses' defaults (nowhere else to find them)."""
    doc = _doc('v_formation')
    for name in SECTIONS:
        doc.pop(name, None)
    scn = parse_scenario(doc)
    for name, cls in SECTIONS.items():
        assert getattr(scn, name) == dataclasses.replace(cls(), **({'robots': scn.disturbance.robots}
                                                                   if name == 'disturbance' else {})), name
    assert scn.disturbance.robots == tuple(r.name for r in scn.followers)


@pytest.mark.parametrize('stem,executable', [('stabilization', 'stabilizer'), ('tracking_circle', 'tracker')])
def test_single_robot_nodes_get_the_limits_and_the_input_timeout(stem, executable):
    doc = _doc(stem)
    doc['limits'] = {'v_max': 0.5, 'w_max': 1.5}
    doc['watchdog'] = {'parent_timeout': 0.8}
    scn = parse_scenario(doc)
    node = next(s for s in node_specs(scn, 'out/x') if s.executable == executable)
    assert (node.parameters['v_max'], node.parameters['w_max'], node.parameters['pose_timeout']) == (0.5, 1.5, 0.8)
    assert check_parameters(executable, node.parameters) == []


def test_a_bad_section_value_names_the_field():
    doc = _doc('v_formation')
    for section, key, value, words in [('observer', 'epsilon', 0.0, 'must be > 0'),
                                       ('controller', 'damping', -1.0, 'must be >= 0'),
                                       ('noise', 'seed', 1.5, 'must be an integer'),
                                       ('recording', 'enabled', 'yes', 'must be true or false'),
                                       ('simulation', 'clock', 'fast', 'must be one of wall, lockstep')]:
        bad = copy.deepcopy(doc)
        bad.setdefault(section, {})[key] = value
        with pytest.raises(ScenarioError) as err:
            parse_scenario(bad)
        assert err.value.field == f'{section}.{key}' and words in err.value.message, str(err.value)


def test_a_node_process_imports_neither_the_simulator_nor_the_loader():
    """Nor the bag reader (mcap and its parsers: about 1 s of start-up per process on this machine)."""
    code = ('import sys, nmr_formation.node_params, nmr_formation.core.observer, nmr_formation.nodes.robot_sim, '
            'nmr_formation.nodes.formation_controller, nmr_formation.nodes.hgo_observer; '
            "print(sorted(m for m in sys.modules if m in ('nmr_formation.sim', 'nmr_formation.scenario', "
            "'nmr_formation.bag', 'nmr_formation.bag_read', 'mcap')))")
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, cwd=ROOT, timeout=60,
                         check=True).stdout
    assert out.strip() == '[]', out


def test_replaced_changes_a_section_field_and_leaves_the_original():
    scn = parse_scenario(_doc('v_formation'))
    before = (scn.noise, scn.controller, scn.duration)
    r = scn.replaced(noise__seed=9, control_rate=50.0, controller__k=(6.0, 9.0), duration=2.0)
    assert (r.noise.seed, r.controller.rate, r.control_rate, r.controller.gains.k, r.duration) == \
        (9, 50.0, 50.0, (6.0, 9.0), 2.0)
    assert r.noise.position_std == scn.noise.position_std and (scn.noise, scn.controller, scn.duration) == before
    with pytest.raises(TypeError):
        scn.replaced(noise__sead=3)


def test_the_sims_get_the_disturbance_amplitude_and_the_jump_check_allows_for_it():
    """disturbance.amplitude reaches every robot_sim as disturbance_amplitude (the disturbed ones apply it,
    kinematics.make_disturbance), and the nodes' jump check widens by the scaled slip speed."""
    from nmr_formation.core.kinematics import DISTURBANCE_SPEED
    doc = _doc('v_formation')
    speeds = []
    for amplitude in (1.0, 3.0, 0.0):
        doc['disturbance'] = {'type': 'paper', 'robots': ['f2'], 'amplitude': amplitude}
        specs_ = node_specs(parse_scenario(doc), 'out/x')
        sims = {s.robot: s.parameters for s in specs_ if s.executable == 'robot_sim'}
        assert {r: (p['disturbance'], p['disturbance_amplitude']) for r, p in sims.items()} == {
            r: ('paper' if r == 'f2' else 'none', amplitude) for r in ('leader', 'f1', 'f2', 'f3', 'f4')}
        assert all(check_parameters('robot_sim', p) == [] for p in sims.values())
        speeds.append(next(s.parameters['jump_speed'] for s in specs_ if s.executable == 'formation_controller'))
    assert speeds[1] - speeds[2] == pytest.approx(3.0 * DISTURBANCE_SPEED['paper'], abs=1e-12)
    assert speeds[0] - speeds[2] == pytest.approx(DISTURBANCE_SPEED['paper'], abs=1e-12)
    assert check_parameters('robot_sim', {'disturbance_amplitude': -1.0}) == [('disturbance_amplitude',
                                                                               'must be >= 0')]
