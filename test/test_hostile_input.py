"""Hostile but honest scenario files, run as a user runs them: `python -m nmr_formation.cli check|sim|run ...` in a
subprocess.  Each bad one must be refused with exit 2 and one line (no traceback) naming the field or the bound,
within 10 s and 500 MB; what passes `check` must start (issue 15, classes 2, 3 and the numeric half of 4).
"""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from nmr_formation.orchestrator import pick_domain_id

ROOT = Path(__file__).resolve().parents[1]
FLEET = ROOT / 'config' / 'v_formation.yaml'
PAPER = ROOT / 'config' / 'v_formation_paper.yaml'
STAB = ROOT / 'config' / 'stabilization.yaml'
TRACK = ROOT / 'config' / 'tracking_circle.yaml'
TIME_S, MEMORY_MB = 10.0, 500.0


def cli(*args, env=None, timeout=TIME_S * 3):
    """(exit code, stdout, stderr, wall s) of the CLI in a child process."""
    full_env = {**os.environ, 'PYTHONPATH': str(ROOT), **(env or {})}
    start = time.monotonic()
    proc = subprocess.Popen([sys.executable, '-m', 'nmr_formation.cli', *map(str, args)], cwd=ROOT, env=full_env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, err = proc.communicate()
        pytest.fail(f'{args} still running after {timeout} s')
    return proc.returncode, out, err, time.monotonic() - start


def peak_mb(*args, env=None) -> float:
    """Peak RSS [MB] of the CLI child (os.wait4 on it)."""
    full_env = {**os.environ, 'PYTHONPATH': str(ROOT), **(env or {})}
    proc = subprocess.Popen([sys.executable, '-m', 'nmr_formation.cli', *map(str, args)], cwd=ROOT, env=full_env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _, _, usage = os.wait4(proc.pid, 0)
    proc.returncode = 0
    return usage.ru_maxrss / 1024.0


def refused(*args, mentions=(), env=None):
    """Assert one clean refusal: exit 2, one 'error:' line without a traceback, within the time bound."""
    code, out, err, wall = cli(*args, env=env)
    lines = err.strip().splitlines()
    assert code == 2, (args, code, out, err[-2000:])
    assert len(lines) == 1 and lines[0].startswith('error: '), err[-2000:]
    assert 'Traceback' not in err and len(lines[0]) < 1100, lines[0][:2000]
    for word in mentions:
        assert word in lines[0], (word, lines[0])
    assert wall < TIME_S, (args, wall)
    return lines[0]


def write(tmp_path, name, base, change=None, text=None) -> Path:
    path = tmp_path / name
    if text is not None:
        path.write_text(text)
        return path
    doc = yaml.safe_load(Path(base).read_text())
    if change:
        change(doc)
    path.write_text(yaml.safe_dump(doc))
    return path


def rename_follower(doc, old, new):
    for f in doc['followers']:
        if f['name'] == old:
            f['name'] = new
        if f['parent'] == old:
            f['parent'] = new


def fleet(n, compose_chain=True):
    def change(doc):
        doc['followers'] = [{'name': f'f{i}', 'parent': 'leader' if i <= 2 else f'f{i - 2}', 'separation': 1.0,
                             'bearing': 240.0 if i % 2 else 120.0, 'pose': [-float(i), (-1.0) ** i * i, 90.0]}
                            for i in range(1, n + 1)]
    return change


# -- class 2: what `check` passes, `sim` and `run` start ------------------------------------------------------

CLASS2 = {
    # the sims get seed + robot index: the last robot's is beyond the nodes' 31-bit range
    'seed_plus_index_overflows': (FLEET, lambda d: d.update(noise={'seed': 2**31 - 2}), ['noise.seed']),
    'seed_beyond_64_bits': (FLEET, lambda d: d.update(noise={'seed': 10**30}), ['noise.seed']),
    'parent_timeout_below_node_range': (FLEET, lambda d: d.update(watchdog={'parent_timeout': 0.0002}),
                                        ['watchdog.parent_timeout', '0.001']),
    'epsilon_below_observer_range': (FLEET, lambda d: d.update(feedback='output', observer={'epsilon': 1e-8}),
                                     ['observer.epsilon']),
    'name_too_long_for_ros': (FLEET, lambda d: rename_follower(d, 'f3', 'f' * 230), ['followers[2].name', '247']),
    'single_robot_name_too_long': (STAB, lambda d: d['robot'].update(name='r' * 240), ['robot.name']),
    'rate_above_node_range': (FLEET, lambda d: (d['controller'].update(rate=20000.0),
                                                d.update(simulation={'plant_dt': 0.00005, 'publish_rate': 20000.0})),
                              ['simulation.publish_rate', '10000']),
    'integer_of_5000_digits': (FLEET, None, ['line', 'digits']),
}


@pytest.mark.parametrize('case', sorted(CLASS2))
def test_check_refuses_what_the_nodes_refuse(tmp_path, case):
    base, change, mentions = CLASS2[case]
    if case == 'integer_of_5000_digits':
        path = write(tmp_path, f'{case}.yaml', base, text=Path(base).read_text().replace(
            'bearing: 240.0, pose: [2.5666', 'bearing: ' + '9' * 5000 + ', pose: [2.5666'))
    else:
        path = write(tmp_path, f'{case}.yaml', base, change)
    for command in ('check', 'sim', 'run'):
        args = [command, path] + (['--out', tmp_path / f'out_{command}'] if command != 'check' else [])
        refused(*args, mentions=mentions)
    assert not (tmp_path / 'out_run').exists() and not (tmp_path / 'out_sim').exists()


@pytest.mark.parametrize('command', ['check', 'sim', 'run'])
@pytest.mark.parametrize('duration', ['0.001', '0.015'])
def test_too_short_a_duration_is_refused_before_anything_starts(tmp_path, command, duration):
    out = tmp_path / 'out'
    refused(command, FLEET, '--duration', duration, *(['--out', out] if command != 'check' else []),
            mentions=['--duration', 'control periods'])
    assert not out.exists()


def test_an_option_is_validated_with_the_file(tmp_path):
    """--feedback output with a desai law and the default extended observer: refused, naming the option."""
    path = write(tmp_path, 'desai.yaml', FLEET, lambda d: (d['controller'].update(type='desai'),
                                                           d.update(observer={'type': 'extended'})))
    assert cli('check', path)[0] == 0
    refused('sim', path, '--feedback', 'output', '--out', tmp_path / 'o', mentions=['observer.type', '--feedback'])
    refused('check', path, '--feedback', 'output', mentions=['observer.type'])


def test_a_scenario_name_too_long_for_its_bag_file(tmp_path):
    path = tmp_path / ('s' * 249 + '.yaml')          # the bag's <stem>_0.mcap is 256 bytes
    path.write_text(FLEET.read_text())
    refused('check', path, mentions=['NAME_MAX'])


def test_what_passes_check_starts_cleanly(tmp_path):
    """The edge of every range at once (a 209-character name: its longest ROS name is 247; the largest seed
    the five sims accept) passes check and runs: one short real run."""
    def change(doc):
        rename_follower(doc, 'f1', 'f' + 'x' * 208)
        doc['noise'] = {'position_std': 0.001, 'heading_std': 0.1, 'seed': 2**31 - 1 - 4}
        doc['watchdog'] = {'cmd_timeout': 0.05, 'parent_timeout': 0.05}
    path = write(tmp_path, 'edge.yaml', FLEET, change)
    code, out, err, _ = cli('check', path)
    assert code == 0, err
    env = {'ROS_DOMAIN_ID': str(pick_domain_id()), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    code, out, err, _ = cli('run', path, '--duration', '1', '--out', tmp_path / 'run', '--no-progress', env=env,
                            timeout=180)
    assert code == 0, (out[-2000:], err[-3000:])
    assert 'Traceback' not in err
    assert (tmp_path / 'run' / 'summary.json').exists()


# -- class 3: small inputs, bounded cost -----------------------------------------------------------------------

def _bomb(depth: int, under: str) -> str:
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, depth):
        lines.append(f'a{i}: &a{i} [' + ', '.join([f'*a{i - 1}'] * 9) + ']')
    return '\n'.join(lines) + f'\n{under}: [' + ', '.join([f'*a{depth - 1}'] * 9) + ']\n'


BOUNDED = {
    'alias_bomb_under_followers': (lambda p: p.write_text(_bomb(9, 'followers')), ['max_yaml_nodes']),
    'alias_bomb_one_level_deeper': (lambda p: p.write_text(_bomb(10, 'duration')), ['max_yaml_nodes']),
    'recursive_alias': (lambda p: p.write_text('duration: &d [1.0, *d]\n'), ['recursive alias']),
    'two_megabytes_of_comments': (lambda p: p.write_text(FLEET.read_text() + ('# ' + 'x' * 98 + '\n') * 20000),
                                  ['max_scenario_bytes', 'NMR_FORMATION_MAX_SCENARIO_BYTES']),
    'deep_nesting': (lambda p: p.write_text('duration: ' + '[' * 20000 + ']' * 20000 + '\n'), []),
    'a_500_kb_robot_name': (lambda p: p.write_text(FLEET.read_text().replace('name: leader', 'name: ' + 'L' * 300_000)
                                                   .replace('parent: leader', 'parent: ' + 'L' * 300_000)),
                            ['leader.name']),
}


@pytest.mark.parametrize('case', sorted(BOUNDED))
def test_small_inputs_have_bounded_cost(tmp_path, case):
    make, mentions = BOUNDED[case]
    path = tmp_path / f'{case}.yaml'
    make(path)
    refused('check', path, mentions=mentions)
    assert peak_mb('check', path) < MEMORY_MB


def test_a_character_device_is_read_only_up_to_the_bound():
    refused('check', '/dev/zero', mentions=['max_scenario_bytes'])


SIM_BOUNDS = {
    'a_day_of_simulation': (FLEET, lambda d: d.update(duration=86400.0), ['max_sim_samples',
                                                                          'NMR_FORMATION_MAX_SIM_SAMPLES']),
    'a_microsecond_plant_step': (FLEET, lambda d: d.update(duration=600.0, simulation={'plant_dt': 1e-6,
                                                                                       'publish_rate': 100.0}),
                                 ['max_sim_plant_steps']),
    'a_thousand_followers_for_a_minute': (FLEET, lambda d: (fleet(1000)(d), d.update(duration=60.0)),
                                          ['max_sim_samples']),
}


@pytest.mark.parametrize('case', sorted(SIM_BOUNDS))
def test_sim_refuses_beyond_its_bounds_before_allocating(tmp_path, case):
    base, change, mentions = SIM_BOUNDS[case]
    path = write(tmp_path, f'{case}.yaml', base, change)
    refused('sim', path, '--out', tmp_path / 'o', mentions=mentions)
    refused('check', path, '--compose', 'fleet', mentions=mentions)
    assert peak_mb('sim', path, '--out', tmp_path / 'o') < MEMORY_MB
    assert not (tmp_path / 'o').exists()


def test_the_number_of_processes_is_bounded_and_the_bound_can_be_raised(tmp_path):
    path = write(tmp_path, 'fleet100.yaml', FLEET, fleet(100))
    line = refused('check', path, mentions=['max_processes', 'NMR_FORMATION_MAX_PROCESSES', '--compose'])
    assert '203 processes' in line
    refused('check', path, '--compose', 'robot', mentions=['102 processes'])
    refused('run', path, '--out', tmp_path / 'run', mentions=['max_processes'])
    assert not (tmp_path / 'run').exists()
    assert cli('check', path, '--compose', 'fleet')[0] == 0
    assert cli('check', path, env={'NMR_FORMATION_MAX_PROCESSES': '300'})[0] == 0
    refused('check', path, env={'NMR_FORMATION_MAX_PROCESSES': 'lots'}, mentions=['NMR_FORMATION_MAX_PROCESSES'])


def test_a_2000_follower_chain_is_refused_quickly(tmp_path):
    path = write(tmp_path, 'fleet2000.yaml', FLEET, fleet(2000))
    refused('check', path, mentions=['4,003 processes'])
    refused('check', path, '--compose', 'fleet', mentions=['max_sim_samples'])


# -- class 4, numeric: gains that overflow the numbers ------------------------------------------------------

NUMERIC = {
    'reaching_gain_1e6': (PAPER, lambda d: d['controller'].update(reaching_gain=1e6), 'controller'),
    'switching_over_boundary_layer': (PAPER, lambda d: d['controller'].update(switching_gain=1e3,
                                                                              boundary_layer=1e-6), 'controller'),
    'k_30_at_100_hz': (PAPER, lambda d: d['controller'].update(k=[30.0, 30.0]), 'controller'),
    'desai_gains_1e6': (PAPER, lambda d: d['controller'].update(type='desai', desai_k=[1e6, 1e6]), 'controller'),
    'ism_world_k_1e9': (PAPER, lambda d: d['controller'].update(type='ism_world', k=[1e9, 1e9]), 'controller'),
    'stabilizer_gains': (STAB, lambda d: d.update(stabilizer={'k0': 1e6, 'lam': 1e7, 'a': 1e9}), 'stabilizer'),
    'tracker_gains': (TRACK, lambda d: d.update(tracker={'k1': 1e9, 'k2': 1e9}), 'tracker'),
}


@pytest.mark.parametrize('case', sorted(NUMERIC))
def test_gains_that_diverge_without_limits_are_refused(tmp_path, case):
    base, change, field = NUMERIC[case]
    path = write(tmp_path, f'{case}.yaml', base, change)
    for command in ('check', 'sim', 'run'):
        args = [command, path] + (['--out', tmp_path / f'o_{command}'] if command != 'check' else [])
        refused(*args, mentions=[f'{field}: the closed loop diverges', 'limits.v_max'])
    assert not (tmp_path / 'o_sim').exists() and not (tmp_path / 'o_run').exists()


def test_the_same_gains_with_limits_stay_finite(tmp_path):
    """With both actuator limits the commands are clipped: huge gains chatter, the numbers stay finite."""
    def change(doc):
        doc['controller']['k'] = [1e12, 1e12]
        doc['limits'] = {'v_max': 1.5, 'w_max': 3.0}
        doc['duration'] = 5.0
    path = write(tmp_path, 'limited.yaml', PAPER, change)
    assert cli('check', path)[0] == 0
    code, out, err, _ = cli('sim', path, '--out', tmp_path / 'o')
    assert code == 0 and 'Traceback' not in err, err
    assert 'nan' not in (tmp_path / 'o' / 'timeseries.csv').read_text()


def test_config_files_pass_unchanged():
    for path in sorted((ROOT / 'config').glob('*.yaml')):
        code, out, err, _ = cli('check', path)
        assert code == 0, (path, err)
