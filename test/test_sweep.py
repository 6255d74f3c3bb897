"""`nmr-formation sweep`: reproducible whatever the batching (in process or on a local two-worker Dask cluster),
worst cases that reproduce their rows with `sim`, the grid figure, the bounds and the sweep: section's checks.

Small sweeps of the V formation with limits (a few seconds each)."""
import copy
import csv
import json
from pathlib import Path

import pytest
import yaml

from nmr_formation import cli

ROOT = Path(__file__).resolve().parents[1]
BASE = yaml.safe_load((ROOT / 'config' / 'v_formation.yaml').read_text())
MC = {'samples': 12, 'seed': 5, 'worst': 2,
      'perturb': {'position_spread': 0.4, 'heading_spread': [0.0, 40.0], 'k': [5.0, 10.0],
                  'noise_position_std': [0.0, 0.002]}}


def scenario(tmp_path, sweep=MC, duration=6.0, name='sweep.yaml', **changes) -> Path:
    doc = copy.deepcopy(BASE)
    doc['duration'] = duration
    doc.update(changes)
    if sweep is not None:
        doc['sweep'] = sweep
    path = tmp_path / name
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def sweep(path, out, *options):
    return cli.main(['sweep', str(path), '--out', str(out), *map(str, options)])


def rows(out) -> list[dict]:
    with open(Path(out) / 'results.csv', newline='') as fh:
        return list(csv.DictReader(fh))


def test_reproducible_whatever_the_chunking(tmp_path, capsys):
    path = scenario(tmp_path)
    assert sweep(path, tmp_path / 'a') == 0
    assert sweep(path, tmp_path / 'b', '--chunk', 5) == 0          # three batches of 5, 5 and 2 cases
    a = (tmp_path / 'a' / 'results.csv').read_text()
    assert a == (tmp_path / 'b' / 'results.csv').read_text()
    got = rows(tmp_path / 'a')
    assert len(got) == 12 and [r['case'] for r in got] == [str(i) for i in range(12)]
    assert len({r['k'] for r in got}) == 12 and all(5.0 <= float(r['k']) <= 10.0 for r in got)
    assert all(r['position_spread'] == '0.4' for r in got)
    # another seed, other draws
    assert sweep(path, tmp_path / 'c', '--seed', 6) == 0
    assert (tmp_path / 'c' / 'results.csv').read_text() != a
    summary = json.loads((tmp_path / 'a' / 'summary.json').read_text())
    assert summary['cases'] == 12 and summary['converged'] == sum(r['converged'] == 'true' for r in got)
    assert set(summary['settle_time_s']) == {'p50', 'p90', 'p99', 'max'}
    assert [w['file'] for w in summary['worst']] == ['worst_1.yaml', 'worst_2.yaml']
    out = capsys.readouterr().out
    assert 'converged' in out and 'worst_1.yaml' in out


def test_worst_case_file_reproduces_its_row(tmp_path, capsys):
    path = scenario(tmp_path)
    assert sweep(path, tmp_path / 'sw') == 0
    summary = json.loads((tmp_path / 'sw' / 'summary.json').read_text())
    worst = summary['worst'][0]
    row = next(r for r in rows(tmp_path / 'sw') if r['case'] == str(worst['case']))
    assert cli.main(['sim', str(tmp_path / 'sw' / 'worst_1.yaml'), '--out', str(tmp_path / 'sim')]) == 0
    followers = json.loads((tmp_path / 'sim' / 'summary.json').read_text())['followers']
    for name, f in followers.items():
        settle = '' if f['settle_1cm_s'] is None else repr(f['settle_1cm_s'])
        assert row[f'{name}.settle_s'] == settle
        assert row[f'{name}.final_m'] == repr(f['final_error_m'])
    # the written scenario has no sweep section and carries the case's values
    doc = yaml.safe_load((tmp_path / 'sw' / 'worst_1.yaml').read_text())
    assert 'sweep' not in doc and doc['controller']['k'] == [float(row['k'])] * 2
    assert doc['noise']['seed'] == int(row['noise_seed'])


def test_grid_writes_the_region_of_attraction(tmp_path, capsys):
    grid = {'grid': ['heading_spread', 'rate'], 'steps': [3, 2], 'worst': 1,
            'perturb': {'heading_spread': [0.0, 90.0], 'rate': [50.0, 100.0], 'position_spread': 0.5}}
    path = scenario(tmp_path, grid, duration=3.0)
    assert sweep(path, tmp_path / 'g') == 0
    png = tmp_path / 'g' / 'region_of_attraction.png'
    assert png.stat().st_size > 10_000
    got = rows(tmp_path / 'g')
    assert [(float(r['heading_spread']), float(r['rate'])) for r in got] == [
        (h, r) for h in (0.0, 45.0, 90.0) for r in (50.0, 100.0)]
    summary = json.loads((tmp_path / 'g' / 'summary.json').read_text())
    assert summary['mode'] == 'grid' and summary['cases'] == 6


def test_rate_is_snapped_to_whole_plant_steps(tmp_path, capsys):
    path = scenario(tmp_path, {'samples': 3, 'perturb': {'rate': [60.0, 140.0]}}, duration=2.0)
    assert sweep(path, tmp_path / 'r') == 0
    for r in rows(tmp_path / 'r'):
        steps = 1.0 / (float(r['rate']) * 0.001)
        assert abs(steps - round(steps)) < 1e-9


def oneline_exit2(capsys, code, *needles):
    err = capsys.readouterr().err.strip()
    assert code == 2, err
    assert len(err.splitlines()) == 1, err
    for needle in needles:
        assert needle in err, err


def test_bounds_refuse_an_oversized_sweep(tmp_path, capsys, monkeypatch):
    path = scenario(tmp_path, {'samples': 1_000_000, 'perturb': {'k': [5, 10]}})
    oneline_exit2(capsys, sweep(path, tmp_path / 'big'), 'max_sweep_cases', 'NMR_FORMATION_MAX_SWEEP_CASES')
    assert not (tmp_path / 'big').exists()
    monkeypatch.setenv('NMR_FORMATION_MAX_SWEEP_PLANT_STEPS', '100000')
    path = scenario(tmp_path, name='steps.yaml')
    oneline_exit2(capsys, sweep(path, tmp_path / 'steps'), 'max_sweep_plant_steps', '12 cases')
    assert not (tmp_path / 'steps').exists()


BAD = [
    ({'sample': 3, 'perturb': {'k': [5, 10]}}, (), "sweep.sample: unknown key 'sample'; did you mean 'samples'"),
    ({'samples': 0, 'perturb': {'k': [5, 10]}}, (), 'sweep.samples: must be >= 1'),
    ({'samples': 3, 'perturb': {'heading': 10}}, (), "sweep.perturb.heading: unknown key 'heading'; did you mean"),
    ({'samples': 3, 'perturb': {'k': [10, 5]}}, (), 'sweep.perturb.k: the range [10, 5] runs backwards'),
    ({'samples': 3, 'perturb': {'heading_spread': -5}}, (), 'sweep.perturb.heading_spread: must be >= 0'),
    ({'samples': 3, 'perturb': {'k': 0}}, (), 'sweep.perturb.k: must be > 0'),
    ({'samples': 3}, (), 'sweep.perturb: missing'),
    ({'grid': ['k', 'rate'], 'perturb': {'k': [5, 10]}}, (), 'sweep.grid[1]: rate is not in sweep.perturb'),
    ({'grid': ['k', 'rate'], 'steps': 1, 'perturb': {'k': [5, 10], 'rate': [50, 100]}}, (),
     'sweep.steps: each grid axis needs at least 2 values'),
    ({'grid': ['k', 'rate'], 'perturb': {'k': 5, 'rate': [50, 100]}}, (),
     'sweep.perturb.k: is a grid axis: give a range'),
    ({'samples': 3, 'steps': 4, 'perturb': {'k': [5, 10]}}, (), 'sweep.steps: belongs to grid mode'),
    ({'samples': 3, 'perturb': {'k': [5, 10]}}, ('--grid', 'k', 'k'), '--grid: must name two different'),
    ({'samples': 3, 'perturb': {'k': [5, 10]}}, ('--samples', '-1'), '--samples: must be >= 1'),
    ({'samples': 3, 'perturb': {'latency': [0.0, 0.01]}}, (), 'sweep.perturb.latency: case 0',
     {'simulation': {'plant_dt': 0.001, 'publish_rate': 100.0, 'clock': 'lockstep'}}),
    ({'samples': 3, 'perturb': {'disturbance_amplitude': -1}}, (), 'sweep.perturb.disturbance_amplitude: must be >= 0'),
    ({'samples': 3, 'perturb': {'disturbance_amplitude': [0, 'x']}}, (),
     'sweep.perturb.disturbance_amplitude[1]: must be a number'),
    ({'samples': 3, 'perturb': {'disturbance_amplitude': [0, 1, 2]}}, (),
     'sweep.perturb.disturbance_amplitude: must be a number or a range [lo, hi] (dimensionless)'),
    (None, ('--perturb', 'disturbance_amplitude=-2:3'), '--perturb disturbance_amplitude: must be >= 0'),
    ({'samples': 3, 'perturb': {'disturbance_amplitude': [0, 4]}}, (),
     'sweep.perturb.disturbance_amplitude: scales the slip disturbance, but disturbance.type is none',
     {'disturbance': {'type': 'none'}}),
    ({'samples': 3, 'perturb': {'disturbance_amplitude': [0, 4]}}, (),
     'sweep.perturb.disturbance_amplitude: scales the slip disturbance, but no robot is disturbed',
     {'disturbance': {'type': 'paper', 'robots': 'none'}}),
    (None, (), 'sweep: missing; add a sweep: section'),
    (None, ('--perturb', 'k=abc'), "--perturb: 'k=abc': write NAME=VALUE or NAME=LO:HI"),
    (None, ('--perturb', 'kk=4:12'), "--perturb kk: unknown key 'kk'; did you mean 'k'"),
    (None, ('--perturb', 'k=4:12', '--steps', '3'), '--steps: belongs to grid mode'),
    ('all', (), 'sweep: must be a mapping'),
]


@pytest.mark.parametrize('sweep_section, options, message, changes', [(*b, {})[:4] for b in BAD],
                         ids=[b[2].split(':')[0] + f'-{i}' for i, b in enumerate(BAD)])
def test_bad_sweep_fields_are_refused(tmp_path, capsys, sweep_section, options, message, changes):
    path = scenario(tmp_path, sweep_section, **changes)
    oneline_exit2(capsys, sweep(path, tmp_path / 'out', *options), message)
    assert not (tmp_path / 'out').exists()


def test_check_refuses_a_bad_sweep_section(tmp_path, capsys):
    """The section is part of the scenario: `check` (and sim, run) refuse a bad one too."""
    path = scenario(tmp_path, {'samples': 3, 'perturb': {'k': [10, 5]}})
    oneline_exit2(capsys, cli.main(['check', str(path)]), 'sweep.perturb.k')


def test_a_sweep_on_a_local_dask_cluster_equals_the_in_process_one(tmp_path, capsys):
    pytest.importorskip('distributed', reason="Dask's distributed: the [test] extra")
    path = scenario(tmp_path)
    assert sweep(path, tmp_path / 'here') == 0
    assert sweep(path, tmp_path / 'dask', '--scheduler', 'local', '--workers', 2, '--chunk', 3) == 0
    assert (tmp_path / 'here' / 'results.csv').read_text() == (tmp_path / 'dask' / 'results.csv').read_text()
    a, b = (json.loads((tmp_path / d / 'summary.json').read_text()) for d in ('here', 'dask'))
    for s in (a, b):
        s.pop('wall_s'), s.pop('scheduler')
    assert a == b
    for k in (1, 2):
        assert (tmp_path / 'here' / f'worst_{k}.yaml').read_text() == (tmp_path / 'dask' / f'worst_{k}.yaml').read_text()
    assert 'local Dask cluster of 2 workers' in capsys.readouterr().out


def test_options_alone_make_a_sweep(tmp_path, capsys):
    """Without a sweep: section, --perturb (and --samples, --grid, ...) say everything; they override a
    section's entries one by one."""
    path = scenario(tmp_path, None, duration=2.0)
    assert sweep(path, tmp_path / 'o', '--samples', 3, '--perturb', 'k=4:12', '--perturb', 'heading_spread=20') == 0
    got = rows(tmp_path / 'o')
    assert len(got) == 3 and all(r['heading_spread'] == '20.0' and 4 <= float(r['k']) <= 12 for r in got)
    path = scenario(tmp_path, MC, duration=2.0, name='mc.yaml')
    assert sweep(path, tmp_path / 'g', '--grid', 'k', 'heading_spread', '--steps', 2) == 0
    assert len(rows(tmp_path / 'g')) == 4 and (tmp_path / 'g' / 'region_of_attraction.png').exists()


def test_disturbance_amplitude_is_a_perturbation(tmp_path, capsys):
    """Monte-Carlo over the factor on eta(t): each case's document carries its amplitude, and its row is what
    `sim` gives for that document; in grid mode it is an axis of the region of attraction, and a larger
    amplitude leaves a larger error."""
    path = scenario(tmp_path, {'samples': 4, 'seed': 3, 'worst': 1,
                               'perturb': {'disturbance_amplitude': [0.0, 3.0]}}, duration=3.0)
    assert sweep(path, tmp_path / 'mc') == 0
    got = rows(tmp_path / 'mc')
    amps = [float(r['disturbance_amplitude']) for r in got]
    assert len(set(amps)) == 4 and all(0.0 <= a <= 3.0 for a in amps)
    doc = yaml.safe_load((tmp_path / 'mc' / 'worst_1.yaml').read_text())
    worst = json.loads((tmp_path / 'mc' / 'summary.json').read_text())['worst'][0]
    assert doc['disturbance']['amplitude'] == worst['disturbance_amplitude']
    assert cli.main(['sim', str(tmp_path / 'mc' / 'worst_1.yaml'), '--out', str(tmp_path / 'sim')]) == 0
    followers = json.loads((tmp_path / 'sim' / 'summary.json').read_text())['followers']
    row = next(r for r in got if r['case'] == str(worst['case']))
    for name, f in followers.items():
        assert row[f'{name}.final_m'] == repr(f['final_error_m'])
    grid = {'grid': ['disturbance_amplitude', 'switching_gain'], 'steps': [2, 2], 'worst': 0,
            'perturb': {'disturbance_amplitude': [0.0, 40.0], 'switching_gain': [0.05, 0.11]}}
    path = scenario(tmp_path, grid, duration=3.0, name='grid.yaml')
    assert sweep(path, tmp_path / 'g') == 0
    assert (tmp_path / 'g' / 'region_of_attraction.png').stat().st_size > 10_000
    got = rows(tmp_path / 'g')
    assert [(float(r['disturbance_amplitude']), float(r['switching_gain'])) for r in got] == [
        (a, g) for a in (0.0, 40.0) for g in (0.05, 0.11)]
    finals = {(float(r['disturbance_amplitude']), float(r['switching_gain'])): float(r['final_m']) for r in got}
    for g in (0.05, 0.11):
        assert finals[(40.0, g)] > 1.5 * finals[(0.0, g)], finals
