"""`pip install <checkout>` into a fresh venv, with nothing else, gives a working package (README, "Set-up").

One test, the way a Python user installs: a wheel built from a copy of the checkout (pip's build isolation, as
`pip install <checkout>` does) installed into a new virtual environment, then `nmr-formation check`, `sim`,
`run`, `analyze` and `replay` there, from an environment that holds nothing of this one (no PYTHONPATH, no ROS
libraries of this venv).  The pins of requirements.txt constrain the versions only; they add no package.
"""
import os
import re
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from nmr_formation.orchestrator import pick_domain_id
from test_package import ROOT, check_layout, copy_checkout, run_like_ros2_run

PIP_TIMEOUT = 600          # a fresh venv's ROS wheels from pip's cache: about 20 s here, from PyPI much longer
RUN_TIMEOUT = 300


def run(cmd, timeout, **kwargs) -> subprocess.CompletedProcess:
    """subprocess.run in a session of its own: on timeout SIGTERM (the orchestrator stops its nodes), then
    SIGKILL to the whole group, so that nothing outlives the test."""
    proc = subprocess.Popen([str(c) for c in cmd], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True, **kwargs)
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, _ = proc.communicate()
        pytest.fail(f'timed out after {timeout} s: {" ".join(map(str, cmd))}\n{out}')
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, '')


def outside_env(prefix: Path) -> dict:
    """os.environ without anything that points into this venv or the checkout, for a user of `prefix`."""
    here = os.path.realpath(sys.prefix)

    def keep(paths):
        return os.pathsep.join(p for p in paths.split(os.pathsep)
                               if p and not os.path.realpath(p).startswith(here))
    env = {k: v for k, v in os.environ.items()
           if k not in ('PYTHONPATH', 'PYTHONHOME', 'VIRTUAL_ENV', 'ROS_DOMAIN_ID', '_ROS_WHEELS_BOOTSTRAP_COMPLETE',
                        'FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')
           and not k.startswith(('COLCON', 'AMENT', 'PYTEST', 'COV_'))}
    env['PATH'] = keep(env.get('PATH', '/usr/bin:/bin'))
    env['LD_LIBRARY_PATH'] = keep(env.get('LD_LIBRARY_PATH', ''))
    if not env['LD_LIBRARY_PATH']:
        del env['LD_LIBRARY_PATH']
    env.update(AMENT_PREFIX_PATH=str(prefix), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')   # as README says
    return env


def tree_state(src: Path) -> str:
    return run(['git', 'status', '--porcelain', '--ignored', '--untracked-files=all'], 60, cwd=src).stdout


@pytest.mark.slow
def test_pip_install_into_fresh_venv(tmp_path):
    if shutil.which('git') is None:
        pytest.skip('git not installed')
    try:
        src = copy_checkout(tmp_path / 'src')
        # a launch file in a sub-directory: setup.py installs the whole launch/ tree, keeping its layout
        probe = src / 'launch' / 'params' / 'test_install' / 'probe.yaml'
        probe.parent.mkdir(parents=True)
        probe.write_text('probe: 1\n')
        git = ['git', '-c', 'user.name=test', '-c', 'user.email=test@invalid']
        for cmd in (['init', '-q'], ['add', '-A'], ['commit', '-q', '-m', 'checkout']):
            assert run(git + cmd, 60, cwd=src).returncode == 0
        before = tree_state(src)

        wheels = tmp_path / 'wheels'
        env = outside_env(tmp_path / 'venv')
        res = run([sys.executable, '-m', 'pip', 'wheel', '-q', '--no-deps', '-w', wheels, src], PIP_TIMEOUT, env=env)
        assert res.returncode == 0, res.stdout
        assert tree_state(src) == before, 'building the wheel wrote into the source tree'
        wheel, = wheels.glob('nmr_formation-*.whl')

        venv = tmp_path / 'venv'
        res = run([sys.executable, '-m', 'venv', venv], 120, env=env)
        assert res.returncode == 0, res.stdout
        py = venv / 'bin' / 'python'
        # requirements.txt as constraints: its versions, none of its packages (constraints carry no extras)
        constraints = tmp_path / 'constraints.txt'
        constraints.write_text(re.sub(r'\[[^\]]*\]', '', (ROOT / 'requirements.txt').read_text()))
        res = run([py, '-m', 'pip', 'install', '-q', '-c', constraints, wheel], PIP_TIMEOUT, env=env)
        assert res.returncode == 0, res.stdout
        res = run([py, '-m', 'pip', 'check'], 120, env=env)
        assert res.returncode == 0, res.stdout
        res = run([py, '-c', 'import importlib.util as u; print([m for m in ("rosbags", "mcap_ros2", "pytest") '
                             'if u.find_spec(m)])'], 60, env=env)
        assert res.stdout.strip() == '[]', f'test dependencies installed as runtime ones: {res.stdout}'
        check_layout(venv, src)

        exe = venv / 'bin' / 'nmr-formation'
        out = tmp_path / 'out'
        res = run([exe, 'check', 'config/v_formation.yaml'], 60, env=env, cwd=src)
        assert res.returncode == 0, res.stdout
        res = run([exe, 'sim', 'config/v_formation.yaml', '--duration', '3', '--out', out / 'sim'], 120, env=env,
                  cwd=src)
        assert res.returncode == 0, res.stdout
        assert (out / 'sim' / 'summary.json').is_file(), res.stdout
        res = run([exe, 'run', 'config/v_formation.yaml', '--duration', '3', '--no-progress', '--out', out / 'run',
                   '--domain-id', pick_domain_id()], RUN_TIMEOUT, env=env, cwd=src)
        assert res.returncode == 0, res.stdout
        assert (out / 'run' / 'summary.json').is_file(), res.stdout
        bag = out / 'run' / 'v_formation'             # the run's bag directory
        res = run([exe, 'analyze', bag, '--out', out / 'analysis'], RUN_TIMEOUT, env=env, cwd=tmp_path)
        assert res.returncode == 0, res.stdout
        assert (out / 'analysis' / 'summary.json').is_file(), res.stdout
        res = run([exe, 'replay', bag, '--rate', '4', '--domain-id', pick_domain_id(seed=os.getpid() + 3)],
                  RUN_TIMEOUT, env=env, cwd=tmp_path)
        assert res.returncode == 0, res.stdout

        # `ros2 run nmr_formation robot_sim` resolves to the launcher the wheel installed
        run_like_ros2_run(venv, {}, pick_domain_id(seed=os.getpid() + 2), base_env=env)
    finally:
        shutil.rmtree(tmp_path, ignore_errors=True)        # the venv alone is about 400 MB
