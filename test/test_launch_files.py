"""`nmr-formation plan --launch`: ROS 2 launch files (XML frontend) that start the processes of `run`.

(a) A generated launch file, parsed here (ros2 launch is not installed), starts exactly `plan()`'s nodes:
executable, name, namespace, every parameter of the referenced parameter file plus the launch's own
<param> overrides (wait_for_start, the recorder's output), and the remaps.  (b) The launch files shipped in
launch/ are what `plan` generates now.  No ROS processes are started.
"""
import os
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
import yaml

from nmr_formation.launch_file import (BAG_ARG, LAUNCH_OUT, LAUNCH_WAIT_FOR_START, PACKAGE, START_ARG,
                                       launch_params_dir, launch_stem, write_launch)
from nmr_formation.launch_plan import bag_path, plan
from nmr_formation.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
SHIPPED_DIR = ROOT / 'launch'
# (scenario stem in config/, feedback): launch/<stem>_<feedback>.launch.xml
SHIPPED = [('v_formation', 'state'), ('v_formation', 'output'), ('v_formation_paper', 'state'),
           ('v_formation_paper', 'output'), ('stabilization', 'state'), ('tracking_circle', 'state'),
           ('tree_fleet', 'state'), ('tree_fleet', 'output')]


def _scenario(stem, feedback):
    return load_scenario(ROOT / 'config' / f'{stem}.yaml').with_overrides(feedback=feedback)


def _launch_name(stem, feedback):
    return f'{stem}_{feedback}.launch.xml'


def _substitute(text: str, launch_file: Path, args: dict) -> str:
    """The launch substitutions the generated files use: $(dirname), $(find-pkg-share nmr_formation) (the
    directory above launch/, as installed in share/nmr_formation), $(var NAME) (the argument's default)."""
    text = text.replace('$(dirname)', str(launch_file.parent))
    text = text.replace(f'$(find-pkg-share {PACKAGE})', str(launch_file.parent.parent))
    for name, default in args.items():
        text = text.replace(f'$(var {name})', default)
    assert '$(' not in text, text
    return text


def parse_launch(launch_file: Path):
    """(arg defaults, [node]) of a launch file; a node: dict exec, name, namespace, params (file, then the
    inline <param>s in order, values parsed as YAML like launch_ros does), params_file, inline (the inline
    <param>s alone), remaps."""
    root = ET.parse(launch_file).getroot()
    assert root.tag == 'launch'
    args = {a.get('name'): a.get('default') for a in root.findall('arg')}
    nodes = []
    for n in root:
        if n.tag == 'arg' or not isinstance(n.tag, str):
            continue
        assert n.tag == 'node', n.tag
        assert n.get('pkg') == PACKAGE
        params, params_file, inline = {}, None, {}
        for p in n.findall('param'):
            if p.get('from') is not None:
                params_file = Path(_substitute(p.get('from'), launch_file, args))
                data = yaml.safe_load(params_file.read_text())
                assert list(data) == [(n.get('namespace').rstrip('/') + '/' + n.get('name'))], data
                params.update(data[next(iter(data))]['ros__parameters'])
            else:
                inline[p.get('name')] = yaml.safe_load(_substitute(p.get('value'), launch_file, args))
                params[p.get('name')] = inline[p.get('name')]
        nodes.append({'exec': n.get('exec'), 'name': n.get('name'), 'namespace': n.get('namespace'),
                      'params': params, 'params_file': params_file, 'inline': inline,
                      'remaps': [(r.get('from'), r.get('to')) for r in n.findall('remap')]})
    return args, nodes


@pytest.mark.parametrize('share', [False, True])
@pytest.mark.parametrize('stem,feedback', SHIPPED)
def test_launch_file_starts_the_nodes_of_plan(tmp_path, stem, feedback, share):
    scn = _scenario(stem, feedback)
    launch_file = tmp_path / 'launch' / _launch_name(stem, feedback)
    written = write_launch(scn, launch_file, share=share)
    assert written[0] == launch_file and all(p.parent == launch_params_dir(launch_file) for p in written[1:])
    assert launch_params_dir(launch_file) == tmp_path / 'launch' / 'params' / f'{stem}_{feedback}'
    args, nodes = parse_launch(launch_file)
    bag_default = str(bag_path(scn, Path(LAUNCH_OUT) / launch_stem(launch_file)))
    assert args == {BAG_ARG: bag_default, START_ARG: str(LAUNCH_WAIT_FOR_START).lower()}
    assert not Path(bag_default).is_absolute() and bag_default == f'out/{stem}_{feedback}/{stem}'

    specs = plan(scn, tmp_path / 'run')                       # what `nmr-formation run` starts
    assert sorted(n['params_file'].name for n in nodes) == sorted(Path(p).name for p in written[1:])
    assert [n['exec'] for n in nodes][0] == 'recorder'          # run's launch order: the recorder first
    by_fqn = {f"{n['namespace'].rstrip('/')}/{n['name']}": n for n in nodes}
    assert sorted(by_fqn) == sorted(s.fqn for s in specs) and len(nodes) == len(specs)
    for s in specs:
        node = by_fqn[s.fqn]
        assert (node['exec'], node['name'], node['namespace']) == (s.executable, s.name, s.namespace)
        assert node['remaps'] == s.remaps
        assert node['params_file'].name == f'{s.key}.yaml'
        # every parameter of run's file, except what the launch file sets itself (no orchestrator)
        expected = dict(s.parameters)
        if START_ARG in expected:
            assert expected[START_ARG] is True                  # run: hold until /formation/start
            expected[START_ARG] = LAUNCH_WAIT_FOR_START
        if s.executable == 'recorder':
            assert expected['output'] == str(bag_path(scn, tmp_path / 'run'))
            expected['output'] = bag_default
        assert node['params'] == expected, s.fqn
        assert all(type(node['params'][k]) is type(v) for k, v in expected.items()), s.fqn


def _generated_commands():
    return '\n'.join(f'  nmr-formation plan config/{stem}.yaml --feedback {fb} --share --launch '
                     f'launch/{_launch_name(stem, fb)}' for stem, fb in SHIPPED)


def test_shipped_launch_files_are_up_to_date(tmp_path):
    """launch/ holds exactly what `plan --share` generates now for SHIPPED (regenerate with the commands in
    the failure message, from the repository root)."""
    generated = set()
    for stem, feedback in SHIPPED:
        for path in write_launch(_scenario(stem, feedback), tmp_path / _launch_name(stem, feedback), share=True):
            generated.add(path.relative_to(tmp_path))
    shipped = {p.relative_to(SHIPPED_DIR) for p in SHIPPED_DIR.rglob('*') if p.is_file()}
    stale = sorted(str(p) for p in generated if not (SHIPPED_DIR / p).is_file()
                   or (SHIPPED_DIR / p).read_text() != (tmp_path / p).read_text())
    extra = sorted(str(p) for p in shipped - generated)
    assert not stale and not extra, (f'launch/ is out of date (differs or missing: {stale}; not generated: '
                                     f'{extra}); regenerate:\n{_generated_commands()}')


def test_plan_cli_writes_the_launch_file(tmp_path):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get('PYTHONPATH', '')]))
    launch_file = tmp_path / 'mine.launch.xml'
    proc = subprocess.run([sys.executable, '-m', 'nmr_formation.cli', 'plan', str(ROOT / 'config' / 'v_formation.yaml'),
                           '--feedback', 'output', '--launch', str(launch_file)],
                          env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert f'wrote {launch_file} and 15 parameter files in {tmp_path / "params" / "mine"}' in proc.stdout
    args, nodes = parse_launch(launch_file)
    assert args[BAG_ARG] == 'out/mine/v_formation'
    assert ET.parse(launch_file).getroot().find('node/param').get('from').startswith('$(dirname)/params/mine/')
    bad = subprocess.run([sys.executable, '-m', 'nmr_formation.cli', 'plan', str(tmp_path / 'nope.yaml'),
                          '--launch', str(tmp_path / 'x.launch.xml')], env=env, capture_output=True, text=True,
                         timeout=120)
    assert bad.returncode == 2 and bad.stderr.startswith('error: ') and not (tmp_path / 'x.launch.xml').exists()
    # regenerating overwrites its own file; a launch file plan did not write is left alone
    again = subprocess.run(proc.args, env=env, capture_output=True, text=True, timeout=120)
    assert again.returncode == 0, again.stderr
    mine = tmp_path / 'hand.launch.xml'
    mine.write_text('<launch/>\n')
    refused = subprocess.run([*proc.args[:-1], str(mine)], env=env, capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2 and 'not overwriting' in refused.stderr, refused.stderr
    assert mine.read_text() == '<launch/>\n'


def _ros_arg(value) -> str:
    return str(value).lower() if isinstance(value, bool) else str(value)


def test_launch_file_nodes_run_without_orchestrator(tmp_path):
    """The processes of a shipped launch file, started the way `ros2 launch` starts them (its parameter file,
    then its inline <param>s, its remaps; the working directory is the launch's), run without an orchestrator:
    the robot moves at once (wait_for_start false) and Ctrl-C leaves a finalized bag at the default `bag`,
    which `analyze` reads.  The single-robot tracking scenario: three processes."""
    from nmr_formation.bag import METADATA_FILE, bag_info, metadata_path
    from nmr_formation.orchestrator import child_env, pick_domain_id

    launch_file = SHIPPED_DIR / _launch_name('tracking_circle', 'state')
    args, nodes = parse_launch(launch_file)
    env = child_env(pick_domain_id())
    procs = []
    try:
        for n in nodes:
            cmd = [sys.executable, '-m', f"nmr_formation.nodes.{n['exec']}", '--ros-args',
                   '-r', f"__ns:={n['namespace']}", '-r', f"__node:={n['name']}", '--params-file', str(n['params_file'])]
            for key, value in n['inline'].items():
                cmd += ['-p', f'{key}:={_ros_arg(value)}']
            for src, dst in n['remaps']:
                cmd += ['-r', f'{src}:={dst}']
            procs.append(subprocess.Popen(cmd, cwd=tmp_path, env=env, stdin=subprocess.DEVNULL,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        bag = tmp_path / args[BAG_ARG]

        def moved():
            try:
                return bag_info(bag).get('/robot/cmd_vel', {}).get('count', 0) >= 100
            except Exception:  # noqa: BLE001 - not written yet
                return False
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not moved():
            assert all(p.poll() is None for p in procs), [p.returncode for p in procs]
            time.sleep(0.2)
        assert moved(), 'the tracker did not drive the robot'
    finally:
        for p in procs[1:] + procs[:1]:                     # the recorder (launched first) last
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    assert [p.returncode for p in procs] == [0] * len(procs)
    assert os.path.isfile(metadata_path(bag)), sorted(os.listdir(bag))
    info = bag_info(bag)
    assert '/formation/start' not in info and info['/robot/odom']['count'] > 0
    proc = subprocess.run([sys.executable, '-m', 'nmr_formation.cli', 'analyze', str(bag), '--out',
                           str(tmp_path / 'analysis')], env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert 'no /formation/start in the bag' in proc.stdout and METADATA_FILE not in proc.stdout
