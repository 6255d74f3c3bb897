"""The installed layout: what `ros2 run` and launch_ros need, after `pip install .` and after `colcon build`.

`ros2 run PKG EXE` resolves PKG's prefix through the ament index and executes <prefix>/lib/PKG/EXE.
"""
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from nmr_formation.orchestrator import pick_domain_id

ROOT = Path(__file__).resolve().parents[1]
EXECUTABLES = ['robot_sim', 'leader_reference', 'formation_controller', 'hgo_observer', 'stabilizer', 'tracker',
               'recorder']


def ros2_run_path(prefix: Path, exe: str) -> Path:
    return prefix / 'lib' / 'nmr_formation' / exe


def copy_checkout(dst: Path, src: Path = ROOT) -> Path:
    """The checkout's sources, without what a build, a run or a venv left in it."""
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns('.venv', '.git', 'out', 'build', 'install', 'log',
                                                            '__pycache__', '*.mcap', '*.egg-info'))
    return dst


def check_layout(prefix: Path, src: Path = ROOT):
    assert (prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / 'nmr_formation').is_file()
    assert (prefix / 'share' / 'nmr_formation' / 'package.xml').is_file()
    assert (prefix / 'share' / 'nmr_formation' / 'config' / 'v_formation.yaml').is_file()
    assert (prefix / 'share' / 'nmr_formation' / 'foxglove' / 'nmr_formation_layout.json').is_file()
    for path in (src / 'launch').rglob('*'):        # every launch file, sub-directories kept
        if path.is_file():
            assert (prefix / 'share' / 'nmr_formation' / path.relative_to(src)).is_file(), path
    for exe in EXECUTABLES:
        path = ros2_run_path(prefix, exe)
        assert path.is_file() and os.access(path, os.X_OK), path


def run_like_ros2_run(prefix: Path, env_extra: dict, domain: int, base_env: dict | None = None):
    """Start robot_sim the way `ros2 run nmr_formation robot_sim` would, check it runs, stop it with SIGINT."""
    env = dict(os.environ if base_env is None else base_env, ROS_DOMAIN_ID=str(domain),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', **env_extra)
    proc = subprocess.Popen([str(ros2_run_path(prefix, 'robot_sim')), '--ros-args', '-r', '__ns:=/pkgtest'],
                            env=env, cwd='/', stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        time.sleep(3.0)
        assert proc.poll() is None, proc.stdout.read()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_pip_installed_layout():
    prefix = Path(sys.prefix)
    if not (prefix / 'lib' / 'nmr_formation').exists():
        pytest.skip('package not pip-installed into this environment (run `make install`)')
    check_layout(prefix)
    from ament_index_python.packages import get_package_prefix
    os.environ.setdefault('AMENT_PREFIX_PATH', str(prefix))
    assert Path(get_package_prefix('nmr_formation')) == prefix
    run_like_ros2_run(prefix, {}, pick_domain_id())


def test_colcon_build_layout(tmp_path):
    colcon = shutil.which('colcon') or str(Path(sys.prefix) / 'bin' / 'colcon')
    if not Path(colcon).exists():
        pytest.skip('colcon not installed')
    src = copy_checkout(tmp_path / 'src' / 'nmr_formation')
    env = dict(os.environ, AMENT_PREFIX_PATH=sys.prefix, PATH=f'{Path(sys.prefix) / "bin"}:{os.environ["PATH"]}')
    res = subprocess.run([colcon, 'build', '--base-paths', 'src'], cwd=tmp_path, env=env, capture_output=True,
                         text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    prefix = tmp_path / 'install' / 'nmr_formation'
    check_layout(prefix, src)
    site = next((prefix / 'lib').glob('python3*/site-packages'))
    run_like_ros2_run(prefix, {'PYTHONPATH': str(site), 'AMENT_PREFIX_PATH': f'{prefix}:{sys.prefix}'},
                      pick_domain_id(seed=os.getpid() + 1))


def test_declared_dependencies_are_pinned():
    """Every dependency pyproject.toml declares, runtime or test, has its tested version in requirements.txt
    (`make install` resolves against the pins and fails if one is outside the declared range)."""
    def name(req):
        return re.sub(r'[-_.]+', '-', re.match(r'\s*([A-Za-z0-9._-]+)', req).group(1)).lower()
    project = tomllib.loads((ROOT / 'pyproject.toml').read_text())['project']
    declared = {name(r) for r in project['dependencies'] + project['optional-dependencies']['test']}
    pinned = {name(line) for line in (ROOT / 'requirements.txt').read_text().splitlines()
              if '==' in line.split('#')[0]}
    assert declared - pinned == set(), 'declared in pyproject.toml, not pinned in requirements.txt'
