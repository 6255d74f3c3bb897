"""`nmr-formation run` end to end, in a subprocess, and its agreement with the headless reference.

Each feedback mode is run once (10 s of scenario time, module-scoped cache) and used by every test.
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from launch_harness import node_processes_of, starvation, summary_of_run
from nmr_formation.bag import METADATA_FILE, bag_info, storage_path
from nmr_formation.launch_plan import bag_path
from nmr_formation.scenario import load_scenario
from nmr_formation.sim import simulate

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / 'config' / 'v_formation.yaml'
DURATION = 10.0
SETTLE_TOLERANCE = 0.20      # run's settle_1cm_s within 20 % of the headless one


def _cli(*args, timeout=240):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get('PYTHONPATH', '')]))
    env.pop('ROS_DOMAIN_ID', None)           # the orchestrator picks a free one
    return subprocess.run([sys.executable, '-m', 'nmr_formation.cli', *args], cwd=ROOT, env=env,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope='module')
def cli_run(tmp_path_factory):
    cache = {}

    def get(feedback):
        if feedback not in cache:
            cache[feedback] = _run(feedback, tmp_path_factory.mktemp(f'run_{feedback}'))
        return cache[feedback][:2]
    get.busy = lambda feedback: cache[feedback][2]
    return get


def _run(feedback, out):
    """(the completed `nmr-formation run`, its out dir, the cores' busy fraction over its motion)."""
    proc = _cli('run', str(SCENARIO), '--feedback', feedback, '--duration', str(DURATION), '--out', str(out),
                '--no-progress')
    info = out / 'run.json'
    return proc, out, json.loads(info.read_text()).get('cpu_busy') if info.exists() else None


def test_bad_scenario_exits_2_before_anything_starts(tmp_path):
    bad = tmp_path / 'bad.yaml'
    bad.write_text('duration: -1\nleader: {name: leader, pose: [0, 0, 0], trajectory: {type: line}}\n')
    out = tmp_path / 'out'
    proc = _cli('run', str(bad), '--out', str(out), timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert 'duration' in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_run_state_end_to_end(cli_run):
    proc, out = cli_run('state')
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert 'ROS_DOMAIN_ID=' in proc.stdout
    assert 'ready:' in proc.stdout
    bag = bag_path(load_scenario(SCENARIO), out)            # the rosbag2 bag directory OUT/v_formation
    assert sorted(os.listdir(bag)) == sorted([METADATA_FILE, os.path.basename(storage_path(bag))])
    info = bag_info(bag)
    assert info['/formation/start']['count'] == 1
    assert info['/f4/cmd_vel']['count'] > 0
    summary = json.loads((out / 'summary.json').read_text())
    assert set(summary['followers']) == {'f1', 'f2', 'f3', 'f4'}
    assert summary['claims'] and (out / 'report.html').is_file()    # the analysis, from the same reading
    run = json.loads((out / 'run.json').read_text())
    assert run['ok'] and all(rc == 0 for rc in run['exit_codes'].values()), run
    assert 0.0 < run['cpu_busy'] <= 1.0, run['cpu_busy']       # the cores over the motion (nmr_formation.cpu)
    assert ('note: the cores were' in proc.stdout) == (run['cpu_busy'] >= 0.9)
    assert run['bag'] == str(bag.resolve()) and f'bag: {bag.resolve()}' in proc.stdout
    assert sorted(p.name for p in (out / 'logs').iterdir()) == sorted(
        f'{k}.log' for k in ['recorder', 'leader_sim', 'leader_reference']
        + [f'f{i}_{n}' for i in range(1, 5) for n in ('sim', 'controller')])
    assert not node_processes_of(os.getpid())


def _agreement(cli_run, feedback, out=None):
    """(headless followers, run's followers, why the machine starved the run or None)."""
    if out is None:
        proc, out = cli_run(feedback)
        busy = cli_run.busy(feedback)
    else:                                     # a fresh run into `out`
        proc, out, busy = _run(feedback, out)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    scn = load_scenario(SCENARIO).with_overrides(feedback=feedback, duration=DURATION)
    reference = simulate(scn).summary['followers']
    summary, source = summary_of_run(bag_path(scn, out), scn)
    why = starvation(busy, bag_path(scn, out), scn)
    print(f'{feedback} feedback, run vs headless ({source}; {why or "not starved"}):')
    for name, ref in reference.items():
        got = summary['followers'][name]
        print(f"  {name}: t5% {got['settle_5pct_s']} vs {ref['settle_5pct_s']:.3f} s, t1cm {got['settle_1cm_s']} vs "
              f"{ref['settle_1cm_s']:.3f} s, final {got['final_error_m']:.2e} m")
    return reference, summary['followers'], why


def _within(t_run, t_ref, tolerance=SETTLE_TOLERANCE):
    return t_run is not None and abs(t_run - t_ref) <= tolerance * t_ref


def _agreement_problems(reference, got):
    problems = [f"{n}: settle_1cm {got[n]['settle_1cm_s']} s vs headless {ref['settle_1cm_s']:.3f} s"
                for n, ref in reference.items() if not _within(got[n]['settle_1cm_s'], ref['settle_1cm_s'])]
    return problems + [f"{n}: final error {got[n]['final_error_m']:.3g} m" for n in reference
                       if not got[n]['final_error_m'] < 0.01]


ATTEMPTS = 3                 # runs before an agreement test fails (see the docstrings)


def _agrees(cli_run, feedback, tmp_path):
    """Up to ATTEMPTS runs until one agrees.  If every run disagreed and the machine starved each of them
    (launch_harness.starvation), the agreement cannot be judged here: skipped, saying so (the stack's
    computation itself is checked against the headless reference in lockstep, test_lockstep_run.py)."""
    reference, got, why = _agreement(cli_run, feedback)
    problems, starved = _agreement_problems(reference, got), [why]
    for attempt in range(2, ATTEMPTS + 1):
        if not problems:
            break
        print(f'run {attempt - 1} disagrees (' + '; '.join(problems) + f'): run {attempt} of {ATTEMPTS}')
        reference, got, why = _agreement(cli_run, feedback, out=tmp_path / f'retry{attempt}')
        problems = _agreement_problems(reference, got)
        starved.append(why)
    if problems and all(starved):
        pytest.skip(f'the machine starved all {ATTEMPTS} wall-clock runs ({"; ".join(starved)}): '
                    + '; '.join(problems))
    assert not problems, '; '.join(problems) + f' ({starved})'



def test_run_agrees_with_sim_state_feedback(cli_run, tmp_path):
    """Every follower's settle_1cm_s within 20 % of the headless reference's, final error < 1 cm.

    Typically within 10 %.  On this shared 2-core VM, which now and then stalls every process for tens
    of ms (bench/bench_timing.py), a stall during the transient can delay one follower by more (seen: f4 +31 % in one of
    five runs), so a disagreeing run is repeated, up to ATTEMPTS runs; every run is printed."""
    _agrees(cli_run, 'state', tmp_path)


def test_run_agrees_with_sim_output_feedback(cli_run, tmp_path):
    """Output feedback (parent-velocity HGO, poses only), the same criterion as state feedback: every
    follower's settle_1cm_s within 20 % of the headless reference's, final error < 1 cm, up to ATTEMPTS runs.

    f4, the end of a chain of two and saturated for most of its transient, is the one that varies: +0.7 %,
    +3.0 % and +15.3 % in three runs of bench/bench_agreement.py, f1-f3 within 6.1 % (README)."""
    _agrees(cli_run, 'output', tmp_path)
