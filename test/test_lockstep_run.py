"""Lockstep runs (`nmr-formation run --clock lockstep`) equal the headless reference, sample by sample.

Each case runs the distributed stack in a subprocess for a few seconds of simulation time and compares the
recorded poses (odom), applied commands (cmd_vel_out) and formation errors with `sim.simulate` at every
sample (<= 1e-9; in practice 0, and <= 4.5e-16 rad on headings, the odom quaternion's round trip).
"""
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from nmr_formation.equality import compare_with_reference, message_digests
from nmr_formation.scenario import load_scenario
from nmr_formation.sim import simulate

ROOT = Path(__file__).resolve().parents[1]
TOL = 1e-9
DURATION = 3.0


def _cli(*args, timeout=300):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get('PYTHONPATH', '')]))
    env.pop('ROS_DOMAIN_ID', None)
    return subprocess.run([sys.executable, '-m', 'nmr_formation.cli', *args], cwd=ROOT, env=env,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout)


def _run(path, out, feedback, duration=DURATION):
    proc = _cli('run', str(path), '--clock', 'lockstep', '--feedback', feedback, '--duration', str(duration),
                '--out', str(out), '--no-progress')
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc, out / Path(path).stem                 # the run's bag directory


def _assert_equal(bag, scn):
    got = compare_with_reference(bag, scn, simulate(scn))
    assert not got['missing'], got['missing']
    for quantity in ('pose', 'command', 'error'):
        assert got[quantity] <= TOL, (quantity, got)
    return got


CASES = [('config/v_formation_paper.yaml', 'state'), ('config/v_formation_paper.yaml', 'output'),
         ('config/v_formation.yaml', 'state'), ('config/v_formation.yaml', 'output')]


@pytest.mark.parametrize('path,feedback', CASES)
def test_lockstep_run_equals_reference(tmp_path, path, feedback):
    proc, bag = _run(ROOT / path, tmp_path, feedback)
    scn = load_scenario(ROOT / path).with_overrides(feedback=feedback, duration=DURATION, clock='lockstep')
    _assert_equal(bag, scn)
    assert 'real-time factor' in proc.stdout
    info = json.loads((tmp_path / 'run.json').read_text())
    assert info['clock'] == 'lockstep' and info['real_time_factor'] > 0


def _variant(tmp_path, name, text):
    path = tmp_path / f'{name}.yaml'
    path.write_text(text)
    return path


def test_noise_deep_tree_figure_eight_equal_reference(tmp_path):
    """Seeded noise, the disturbance, a tree three deep (leader -> f1 -> f2 -> f3, plus f4 on the leader) and a
    figure-eight leader, output feedback with the extended HGO at eps = 0.01 s."""
    import yaml
    raw = yaml.safe_load((ROOT / 'config/v_formation_paper.yaml').read_text())
    raw['leader']['trajectory'] = {'type': 'figure_eight', 'a': 3.0, 'period': 20.0}
    raw['followers'][2]['parent'] = 'f1'
    raw['followers'][1]['parent'] = 'f1'
    raw['followers'][3]['parent'] = 'f3'
    raw['noise'] = {'position_std': 0.002, 'heading_std': 0.1, 'seed': 7}
    path = _variant(tmp_path, 'deep_eight', yaml.safe_dump(raw))
    scn = load_scenario(path).with_overrides(feedback='output', duration=DURATION, clock='lockstep')
    assert max(scn.graph.depth(n) for n in scn.graph.order) >= 3
    _, bag = _run(path, tmp_path / 'out', 'output')
    _assert_equal(bag, scn)


def test_two_lockstep_runs_record_identical_message_data(tmp_path):
    path = ROOT / 'config/v_formation.yaml'
    _, a = _run(path, tmp_path / 'a', 'output', duration=2.0)
    _, b = _run(path, tmp_path / 'b', 'output', duration=2.0)
    da, db = message_digests(a), message_digests(b)
    assert '/clock' in da and '/f4/cmd_vel' in da and '/leader/odom' in da
    assert da == db


@pytest.mark.parametrize('compose', ['robot', 'fleet', 'fleet:2'])
def test_composed_lockstep_run_equals_reference(tmp_path, compose):
    """--compose robot|fleet|fleet:2 (several nodes per process, one TimeSource each; fleet:2 with parent and
    child in different processes) changes no number."""
    path = ROOT / 'config/v_formation_paper.yaml'
    proc = _cli('run', str(path), '--clock', 'lockstep', '--feedback', 'output', '--duration', '2',
                '--compose', compose, '--out', str(tmp_path), '--no-progress')
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    scn = load_scenario(path).with_overrides(feedback='output', duration=2.0, clock='lockstep')
    _assert_equal(tmp_path / 'v_formation_paper', scn)
    assert json.loads((tmp_path / 'run.json').read_text())['compose'] == compose


def _node_pid(out: Path, namespace: str, module: str) -> int | None:
    for pid in os.listdir('/proc'):
        if not pid.isdigit():
            continue
        try:
            cmd = (Path('/proc') / pid / 'cmdline').read_bytes().split(b'\0')
        except OSError:
            continue
        text = [c.decode(errors='replace') for c in cmd]
        if f'nmr_formation.nodes.{module}' in text and f'__ns:={namespace}' in text and \
                any(str(out) in c for c in text):
            return int(pid)
    return None


def _start_long_lockstep_run(out, path=ROOT / 'config/v_formation_paper.yaml', duration=60.0, *args):
    """`nmr-formation run` of `path` (the paper's V) in lockstep for `duration` s of simulation time (60: to be
    interrupted) with further `args`, its output on a pipe."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get('PYTHONPATH', '')]))
    env.pop('ROS_DOMAIN_ID', None)
    return subprocess.Popen([sys.executable, '-m', 'nmr_formation.cli', 'run', str(path), '--clock', 'lockstep',
                             '--duration', str(duration), '--out', str(out), '--no-progress', *args], cwd=ROOT,
                            env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def _release(proc, pid) -> None:
    """After a test that stopped node `pid` (or None): let it go on, and kill the run if it is still running."""
    import signal
    if pid is not None:
        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass
    if proc.poll() is None:
        proc.kill()


def _until_ready(proc) -> list:
    """The run's output lines up to its `ready:` line."""
    lines = []
    for line in proc.stdout:
        lines.append(line)
        if line.startswith('ready:'):
            break
    return lines


@pytest.mark.parametrize('how', ['SIGSTOP', 'SIGKILL'])
def test_frozen_or_dead_node_stalls_the_step_and_is_named(tmp_path, how):
    """SIGSTOP (frozen) or SIGKILL (dead) of a controller mid-run: the orchestrator names it and the step
    within 2 s, stops, finalizes the bag, writes the summary and exits 1."""
    import signal
    import time
    proc = _start_long_lockstep_run(tmp_path)
    pid = None
    try:
        lines = _until_ready(proc)
        time.sleep(2.0)
        pid = _node_pid(tmp_path, '/f4', 'formation_controller')
        assert pid is not None
        os.kill(pid, getattr(signal, how))
        frozen_at = time.monotonic()
        for line in proc.stdout:
            lines.append(line)
            if 'lockstep stalled' in line:
                noticed = time.monotonic() - frozen_at
                print(f'{how}: stall reported {noticed:.2f} s after the signal: {line.strip()}')
                break
        else:
            raise AssertionError(''.join(lines))
        rest = proc.stdout.read()
        proc.wait(timeout=60)
    finally:
        _release(proc, pid)
    text = ''.join(lines) + rest
    assert noticed <= 2.0, (noticed, text)
    stall = next(ln for ln in lines if 'lockstep stalled' in ln)
    what = '(frozen: stopped)' if how == 'SIGSTOP' else '(dead)'
    assert 'at step ' in stall and f'/f4/controller {what}' in stall, stall
    assert proc.returncode == 1, text
    assert (tmp_path / 'summary.json').exists() and (tmp_path / 'run.json').exists()
    from nmr_formation.bag import bag_info
    assert bag_info(tmp_path / 'v_formation_paper')['/f1/odom']['count'] > 50


def test_ctrl_c_stops_a_lockstep_run_with_the_bag_intact(tmp_path):
    import signal
    import time
    proc = _start_long_lockstep_run(tmp_path)
    try:
        _until_ready(proc)
        time.sleep(2.0)
        proc.send_signal(signal.SIGINT)
        text = proc.stdout.read()
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, text
    assert 'stopped by SIGINT' in text
    from nmr_formation.bag import bag_info
    info = bag_info(tmp_path / 'v_formation_paper')
    assert info['/clock']['count'] > 10 and info['/f4/formation/error']['count'] > 10
    assert (tmp_path / 'summary.json').exists()


FREEZE_S = 0.8          # s the recorder is frozen: below the clock's stall_timeout (1 s)


def test_a_recorder_frozen_for_a_moment_loses_nothing(tmp_path):
    """The recorder frozen (SIGSTOP, every thread of it) for FREEZE_S mid-run: the clock goes on until it is
    recorder_lag samples ahead, then holds; every writer still has what the recorder did not acknowledge
    (PUBLISHER_QOS and CLOCK_QOS keep 100 samples), so after SIGCONT the bag is complete: nothing lost, the
    run equal to the reference at every sample."""
    import signal
    import time
    path, duration = ROOT / 'config/v_formation.yaml', 6.0
    proc = _start_long_lockstep_run(tmp_path, path, duration)
    pid = None
    try:
        lines = _until_ready(proc)
        time.sleep(1.0)
        pid = _node_pid(tmp_path, '/', 'recorder')
        assert pid is not None, ''.join(lines)
        os.kill(pid, signal.SIGSTOP)
        time.sleep(FREEZE_S)
        os.kill(pid, signal.SIGCONT)
        text = ''.join(lines) + proc.stdout.read()
        proc.wait(timeout=120)
    finally:
        _release(proc, pid)
    assert proc.returncode == 0, text
    info = json.loads((tmp_path / 'run.json').read_text())
    assert info['recording_lost'] == 'none', (info['recording_lost'], text[-3000:])
    scn = load_scenario(path).with_overrides(feedback='state', duration=duration, clock='lockstep')
    _assert_equal(tmp_path / 'v_formation', scn)


@pytest.mark.parametrize('namespace,module,feedback', [('/f4', 'formation_controller', 'state'),
                                                       ('/f2', 'robot_sim', 'output'),
                                                       ('/f4', 'hgo_observer', 'output')])
def test_respawn_resumes_a_killed_node_at_the_stalled_step(tmp_path, namespace, module, feedback):
    """kill -9 of a controller, a sim (with a child robot) or an observer mid-run with --respawn: the node is
    restarted from its last snapshot, the run completes (exit 0) naming the restart, and the recording still
    equals the headless reference sample by sample."""
    import signal
    import time
    path = ROOT / 'config/v_formation_paper.yaml'
    proc = _start_long_lockstep_run(tmp_path, path, DURATION, '--feedback', feedback, '--respawn')
    try:
        lines = _until_ready(proc)
        time.sleep(0.8)                 # into the run (the start lies 1 s after ready; 3 s of sim time follow)
        pid = _node_pid(tmp_path, namespace, module)
        assert pid is not None
        os.kill(pid, signal.SIGKILL)
        text = ''.join(lines) + proc.stdout.read()
        proc.wait(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
    node = f"{namespace}/{ {'formation_controller': 'controller', 'robot_sim': 'sim', 'hgo_observer': 'observer'}[module]}"
    assert proc.returncode == 0, text
    assert f'node {node} restarted (1/3): resumes at step' in text, text
    info = json.loads((tmp_path / 'run.json').read_text())
    assert info['restarts'] == {node: 1} and info['ok'], info
    scn = load_scenario(path).with_overrides(feedback=feedback, duration=DURATION, clock='lockstep')
    _assert_equal(tmp_path / 'v_formation_paper', scn)
