"""ament_python package setup for nmr_formation.

`colcon build` puts the console scripts in <prefix>/lib/nmr_formation (setup.cfg's install_scripts), where
`ros2 run` looks for them.  A plain `pip install` puts console scripts in <prefix>/bin instead, so the same
executables are also shipped as small launchers through data_files into lib/nmr_formation.
"""
import os
from glob import glob

from setuptools import find_packages, setup

PACKAGE = 'nmr_formation'

# executable name -> module whose main() it runs
NODES = {
    'robot_sim': 'nmr_formation.nodes.robot_sim',
    'leader_reference': 'nmr_formation.nodes.leader_reference',
    'formation_controller': 'nmr_formation.nodes.formation_controller',
    'hgo_observer': 'nmr_formation.nodes.hgo_observer',
    'stabilizer': 'nmr_formation.nodes.stabilizer',
    'tracker': 'nmr_formation.nodes.tracker',
    'recorder': 'nmr_formation.nodes.recorder',
    'lockstep_clock': 'nmr_formation.nodes.lockstep_clock',
}

LAUNCHER = '''#!/bin/sh
# `ros2 run {pkg} {exe}` launcher, installed by pip through data_files.
here=$(dirname "$(readlink -f "$0")")
py="$here/../../bin/python3"
[ -x "$py" ] || py=python3
exec "$py" -m {module} "$@"
'''


def launchers():
    out_dir = os.path.join('build', 'launchers')
    os.makedirs(out_dir, exist_ok=True)
    paths = []
    for exe, module in NODES.items():
        path = os.path.join(out_dir, exe)
        with open(path, 'w') as f:
            f.write(LAUNCHER.format(pkg=PACKAGE, exe=exe, module=module))
        os.chmod(path, 0o755)
        paths.append(path)
    return paths


setup(
    name=PACKAGE,
    version='0.1.0',
    packages=find_packages(exclude=['test']),
    package_data={PACKAGE: ['fastdds_loopback.xml']},      # the default Fast DDS profile of the orchestrator
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + PACKAGE]),
        ('share/' + PACKAGE, ['package.xml']),
        ('share/' + PACKAGE + '/config', sorted(glob('config/*.yaml'))),
        ('lib/' + PACKAGE, launchers()),
    ],
    install_requires=['setuptools'],
    zip_safe=True,
    maintainer='nmr_formation developers',
    maintainer_email='dev@nmr-formation.invalid',
    description='Leader-follower sliding-mode formation control with output feedback for unicycle robots',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [f'{exe} = {module}:main' for exe, module in NODES.items()]
        + ['nmr-formation = nmr_formation.cli:main'],
    },
)
