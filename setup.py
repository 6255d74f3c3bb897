"""ament_python package setup for nmr_formation: what pyproject.toml cannot say.

pyproject.toml holds the metadata, the dependencies and the executables ([project.scripts]); setuptools
reads it whether pip builds the wheel or colcon runs this file.  Here: the data_files of a ROS package, and
the `ros2 run` layout.  `colcon build` puts the console scripts in <prefix>/lib/nmr_formation (setup.cfg's
install_scripts), where `ros2 run` looks for them.  A wheel puts console scripts in <prefix>/bin instead, so
install_data also writes a small launcher per executable into lib/nmr_formation.

A PEP 517 build (pip, python -m build) runs in the source tree: its build/ and *.egg-info go to a scratch
directory instead, removed when the build ends.  colcon runs this file itself, with its own --build-base and
--egg-base in its build directory.
"""
import atexit
import os
import shutil
import sys
import tempfile
from glob import glob

from setuptools import setup
from distutils.command.install_data import install_data  # setuptools' distutils; import after setuptools

PACKAGE = 'nmr_formation'

LAUNCHER = '''#!/bin/sh
# `ros2 run {pkg} {exe}` launcher, installed by pip through data_files: calls {target} as the console script does.
here=$(dirname "$(readlink -f "$0")")
py="$here/../../bin/python3"
[ -x "$py" ] || py=python3
exec "$py" -c 'import sys; from {module} import {func}; sys.argv[0] = "{exe}"; sys.exit({func}())' "$@"
'''


class InstallDataWithLaunchers(install_data):
    """install_data, plus a launcher in lib/<package> for every console script (written to the build dir)."""

    def run(self):
        out_dir = os.path.join(self.get_finalized_command('build').build_base, 'launchers')
        os.makedirs(out_dir, exist_ok=True)
        paths = []
        for ep in self.distribution.entry_points.get('console_scripts', []):
            exe, target = (s.strip() for s in ep.split('=', 1))
            module, func = (s.strip() for s in target.split(':', 1))
            path = os.path.join(out_dir, exe)
            with open(path, 'w') as f:
                f.write(LAUNCHER.format(pkg=PACKAGE, exe=exe, target=target, module=module, func=func))
            os.chmod(path, 0o755)
            paths.append(path)
        self.data_files = list(self.data_files or []) + [('lib/' + PACKAGE, paths)]
        super().run()


def tree_data_files(top, dest):
    """(dest/<dir>, [files]) for every file under `top`, sub-directories kept; none if `top` is empty or absent."""
    by_dir = {}
    for path in sorted(glob(os.path.join(top, '**', '*'), recursive=True)):
        if os.path.isfile(path):
            by_dir.setdefault(os.path.dirname(path), []).append(path)
    return [(os.path.join(dest, d), files) for d, files in by_dir.items()]


def scratch_options():
    """build/ and egg-info outside the source tree when a PEP 517 frontend (pip, build) runs this file."""
    if 'setuptools.build_meta' not in sys.modules:
        return {}       # `setup.py ...` run directly (colcon, including `develop` for --symlink-install)
    scratch = tempfile.mkdtemp(prefix=PACKAGE + '-build-')
    atexit.register(shutil.rmtree, scratch, ignore_errors=True)
    return {'build': {'build_base': os.path.join(scratch, 'build')}, 'egg_info': {'egg_base': scratch}}


setup(
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', sorted(glob('config/*.yaml'))),
        ('share/' + PACKAGE + '/foxglove', sorted(glob('foxglove/*.json'))),   # the Foxglove layout
        *tree_data_files('launch', 'share/' + PACKAGE),
    ],
    cmdclass={'install_data': InstallDataWithLaunchers},
    options=scratch_options(),
    license='Apache-2.0',   # here, not in pyproject.toml: see its `dynamic`
)
