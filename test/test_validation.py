"""Every malformed scenario is refused before anything runs: exit code 2, one line naming the field, no output.

Each case mutates the valid config/v_formation.yaml (or writes raw text) and states the field the message
must name.
"""
import copy
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from nmr_formation import cli

ROOT = Path(__file__).resolve().parents[1]
BASE = yaml.safe_load((ROOT / 'config' / 'v_formation.yaml').read_text())


def mutate(fn):
    def build():
        doc = copy.deepcopy(BASE)
        fn(doc)
        return yaml.safe_dump(doc, sort_keys=False)
    return build


def setf(i, key, value):
    return mutate(lambda d: d['followers'][i].__setitem__(key, value))


def delf(i, key):
    return mutate(lambda d: d['followers'][i].pop(key))


def top(key, value):
    return mutate(lambda d: d.__setitem__(key, value))


def section(name, key, value):
    return mutate(lambda d: d.setdefault(name, {}).__setitem__(key, value))


def raw(text):
    return lambda: text


CASES = {
    'cycle': (mutate(lambda d: (d['followers'][0].__setitem__('parent', 'f3'))), 'followers[', 'cycle'),
    'self_parent': (setf(0, 'parent', 'f1'), 'followers[0].parent', 'own parent'),
    'two_parents': (setf(0, 'parent', ['leader', 'f2']), 'followers[0].parent', 'not a valid ROS name'),
    'unknown_parent': (setf(2, 'parent', 'f9'), 'followers[2].parent', "unknown parent 'f9'"),
    'missing_parent': (delf(1, 'parent'), 'followers[1].parent', 'missing'),
    'null_parent_second_leader': (setf(1, 'parent', None), 'followers[1].parent', 'only the leader'),
    'no_leader': (mutate(lambda d: d.pop('leader')), 'leader', 'exactly one leader'),
    'two_leaders': (mutate(lambda d: d.__setitem__('leader', [d['leader'], dict(d['leader'], name='l2')])),
                    'leader', 'exactly one leader'),
    'duplicate_names': (setf(3, 'name', 'f1'), 'followers[3].name', 'duplicate'),
    'follower_named_as_leader': (setf(0, 'name', 'leader'), 'followers[0].name', 'duplicate'),
    'invalid_ros_name_dash': (setf(0, 'name', 'f-1'), 'followers[0].name', 'not a valid ROS name'),
    'invalid_ros_name_digit': (setf(0, 'name', '1f'), 'followers[0].name', 'not a valid ROS name'),
    'invalid_ros_name_double_underscore': (mutate(lambda d: d['leader'].__setitem__('name', 'lead__er')),
                                           'leader.name', 'not a valid ROS name'),
    'wrong_type_duration': (top('duration', 'thirty'), 'duration', 'must be a number'),
    'wrong_type_bool_as_number': (setf(0, 'separation', True), 'followers[0].separation', 'must be a number'),
    'wrong_type_pose_length': (setf(0, 'pose', [1.0, 2.0]), 'followers[0].pose', '[x_m, y_m, heading_deg]'),
    'wrong_type_followers': (top('followers', {'name': 'f1'}), 'followers', 'non-empty list'),
    'wrong_type_section': (top('controller', [1, 2]), 'controller', 'mapping'),
    'nan_pose': (setf(0, 'pose', [float('nan'), 0.0, 0.0]), 'followers[0].pose[0]', 'finite'),
    'inf_separation': (setf(1, 'separation', float('inf')), 'followers[1].separation', 'finite'),
    'nan_gain': (section('controller', 'switching_gain', float('nan')), 'controller.switching_gain', 'finite'),
    'zero_offset': (section('controller', 'offset', 0.0), 'controller.offset', '> 0'),
    'negative_offset': (section('controller', 'offset', -0.6), 'controller.offset', '> 0'),
    'zero_rate': (section('controller', 'rate', 0), 'controller.rate', '> 0'),
    'negative_publish_rate': (section('simulation', 'publish_rate', -5.0), 'simulation.publish_rate', '> 0'),
    'publish_period_not_whole_steps': (section('simulation', 'publish_rate', 300.0), 'simulation.publish_rate',
                                       'whole number of plant steps'),
    'publish_below_control_rate': (section('simulation', 'publish_rate', 50.0), 'simulation.publish_rate',
                                   'at least at the control rate'),
    'zero_duration': (top('duration', 0.0), 'duration', '> 0'),
    'negative_duration': (top('duration', -1.0), 'duration', '> 0'),
    'zero_separation': (setf(0, 'separation', 0.0), 'followers[0].separation', '> 0'),
    'negative_separation': (setf(0, 'separation', -1.0), 'followers[0].separation', '> 0'),
    'unknown_top_key': (top('durations', 3.0), 'durations', "did you mean 'duration'"),
    'unknown_follower_key': (setf(0, 'seperation', 1.0), 'followers[0].seperation', "did you mean 'separation'"),
    'unknown_controller_key': (section('controller', 'reaching', 5.0), 'controller.reaching',
                               "did you mean 'reaching_gain'"),
    'unknown_feedback': (top('feedback', 'observer'), 'feedback', 'state, output'),
    'unknown_trajectory': (mutate(lambda d: d['leader'].__setitem__('trajectory', {'type': 'spiral'})),
                           'leader.trajectory.type', 'paper_sine'),
    'unknown_trajectory_param': (mutate(lambda d: d['leader'].__setitem__('trajectory', {'type': 'circle', 'r': 2})),
                                 'leader.trajectory.r', 'unknown key'),
    'unknown_controller_type': (section('controller', 'type', 'pid'), 'controller.type', 'ism'),
    'extended_observer_with_desai': (mutate(lambda d: (d.__setitem__('feedback', 'output'),
                                                       d['observer'].__setitem__('type', 'extended'),
                                                       d['controller'].__setitem__('type', 'desai'))),
                                     'observer.type', 'parent_velocity'),
    'plant_step_longer_than_control': (section('simulation', 'plant_dt', 0.5), 'simulation.plant_dt', 'control period'),
    'negative_noise': (section('noise', 'position_std', -0.1), 'noise.position_std', '>= 0'),
    'bad_disturbance_robot': (section('disturbance', 'robots', ['f7']), 'disturbance.robots[0]', 'unknown robot'),
    'negative_disturbance_amplitude': (section('disturbance', 'amplitude', -0.5), 'disturbance.amplitude', '>= 0'),
    'infinite_disturbance_amplitude': (section('disturbance', 'amplitude', float('inf')), 'disturbance.amplitude',
                                       'finite'),
    'duplicate_yaml_key': (raw('duration: 3.0\nduration: 4.0\n'), 'duration', 'appears twice'),
    'yaml_syntax_error': (raw('duration: [3.0\nleader: {\n'), '', 'YAML syntax error at line'),
    'empty_file': (raw(''), '', 'empty'),
    'top_level_list': (raw('- 1\n- 2\n'), '(top level)', 'mapping'),
    'stabilization_with_leader': (raw('task: stabilization\nduration: 5.0\nleader: {name: a, pose: [0, 0, 0]}\n'),
                                  'leader', 'robot'),
    'tracking_without_reference': (raw('task: tracking\nduration: 5.0\nrobot: {name: r, pose: [0, 0, 0]}\n'),
                                   'reference', 'missing'),
    'stabilizer_slope_too_small': (raw('task: stabilization\nduration: 5.0\nrobot: {name: r, pose: [1, 1, 10]}\n'
                                       'stabilizer: {k0: 5.0, lam: 1.0}\n'), 'stabilizer.lam', 'must exceed'),
}


def run_cli(argv, capsys):
    code = cli.main(argv)
    captured = capsys.readouterr()
    return code, captured.out, captured.err


@pytest.mark.parametrize('case', sorted(CASES))
def test_bad_scenario_is_refused(case, tmp_path, capsys):
    build, field, phrase = CASES[case]
    path = tmp_path / f'{case}.yaml'
    path.write_text(build())
    out_dir = tmp_path / 'out'
    for argv in (['check', str(path)], ['sim', str(path), '--out', str(out_dir)]):
        code, out, err = run_cli(argv, capsys)
        assert code == 2, (case, out, err)
        lines = err.strip().splitlines()
        assert len(lines) == 1, err
        assert lines[0].startswith(f'error: {path}: {field}'), lines[0]
        assert phrase in lines[0], lines[0]
        assert not out_dir.exists()


def test_at_least_thirty_distinct_cases():
    assert len(CASES) >= 30


def test_missing_file(tmp_path, capsys):
    code, _, err = run_cli(['check', str(tmp_path / 'nope.yaml')], capsys)
    assert code == 2 and 'no such file' in err and len(err.strip().splitlines()) == 1


def test_valid_configs_pass(capsys):
    for name in ('v_formation', 'v_formation_paper', 'stabilization', 'tracking_circle'):
        code, out, _ = run_cli(['check', str(ROOT / 'config' / f'{name}.yaml')], capsys)
        assert code == 0 and 'ok' in out


@pytest.mark.parametrize('command', ['sim', 'run'])
def test_refused_in_a_fresh_process_starts_nothing(command, tmp_path):
    """As a user runs it: exit 2, one line on stderr, no traceback, no output directory."""
    path = tmp_path / 'bad.yaml'
    path.write_text(setf(2, 'parent', 'f9')())
    out_dir = tmp_path / 'out'
    res = subprocess.run([sys.executable, '-m', 'nmr_formation.cli', command, str(path), '--out', str(out_dir)],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.strip().count('\n') == 0 and 'Traceback' not in res.stderr
    assert 'followers[2].parent' in res.stderr
    assert not out_dir.exists()


def test_check_warns_when_the_formation_cannot_be_held(tmp_path, capsys):
    """A valid file whose V cannot be held under its limits for its duration: `check` passes (exit 0) and
    warns with the instant, the robot and the limit."""
    doc = copy.deepcopy(BASE)
    doc['leader']['trajectory'] = {'type': 'paper_sine'}
    doc['duration'] = 40.0
    path = tmp_path / 'fast_leader.yaml'
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    assert cli.main(['check', str(path)]) == 0
    err = capsys.readouterr().err
    assert 'warning:' in err and 'from t = 21.' in err and 'f3' in err and 'v_max = 1.5' in err
    assert cli.main(['check', str(path), '--duration', '20']) == 0
    assert 'warning' not in capsys.readouterr().err
