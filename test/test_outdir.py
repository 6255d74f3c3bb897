"""Output directories (nmr_formation/outdir.py, issue 15 classes 1 and 4): no command overwrites or mixes
with an earlier result, two commands never share one directory, and a `--out` that cannot be a directory
is refused with one line and exit 2, before anything is written.

Most cases use `sim` (headless, fast) and synthetic bags (test/bagfactory.py); three short distributed
`run`s (1 s each, one at a time) cover what only `run` does: its own directory, recording disabled, and two
runs started together.
"""
from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

import bagfactory
from nmr_formation import cli
from nmr_formation.outdir import MANIFEST, OutDirError, claim, claim_fresh, free_name, read_manifest

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = ROOT / 'config' / 'v_formation.yaml'
RUN_TIMEOUT = 240.0


def _env():
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get('PYTHONPATH', '')]))
    env.pop('ROS_DOMAIN_ID', None)
    return env


def _cli(*args, cwd=ROOT, timeout=120.0):
    return subprocess.run([sys.executable, '-m', 'nmr_formation.cli', *map(str, args)], cwd=cwd, env=_env(),
                          stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout)


def _popen(*args, cwd=ROOT):
    return subprocess.Popen([sys.executable, '-m', 'nmr_formation.cli', *map(str, args)], cwd=cwd, env=_env(),
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _main(argv, capsys):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def snapshot(directory) -> dict:
    """Every file below `directory` with its content hash (the lock manifest included)."""
    d = Path(directory)
    return {str(p.relative_to(d)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.rglob('*'))
            if p.is_file()}


def assert_refused(code, err, *phrases):
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('error: '), err
    assert 'Traceback' not in err
    for phrase in phrases:
        assert phrase in lines[0], lines[0]


def sim_args(out, duration=2):
    return ['sim', SCENARIO, '--duration', duration, '--out', out]


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    d = tmp_path_factory.mktemp('bags')
    return {name: bagfactory.write_bag(d / name / 'v_formation_paper', duration=2.0) for name in ('a', 'b')}


# -- class 1: earlier results are never destroyed --------------------------------------------------------------

def test_sim_twice_into_one_out_refuses_the_second_and_names_a_free_one(tmp_path, capsys):
    out = tmp_path / 'ref'
    assert _main(sim_args(out), capsys)[0] == 0
    before = snapshot(out)
    code, _, err = _main(sim_args(out, 3), capsys)
    assert_refused(code, err, str(out), 'holds the sim of', f'--out {out}-2')
    assert snapshot(out) == before
    assert not (tmp_path / 'ref-2').exists()          # the hint only names it


def test_a_sequence_of_sims_each_into_its_own_directory(tmp_path, capsys):
    """The hint's directory is free, and taking it is refused in turn once used: -2, -3, ..."""
    out = tmp_path / 'seq'
    snaps = {}
    for k in range(4):
        target = out if k == 0 else free_name(out)
        assert target == (out if k == 0 else tmp_path / f'seq-{k + 1}')
        assert _main(sim_args(target, 1 + k), capsys)[0] == 0
        snaps[target] = snapshot(target)
    for target, snap in snaps.items():
        assert snapshot(target) == snap
        assert json.loads((target / 'summary.json').read_text())
    code, _, err = _main(sim_args(tmp_path / 'seq-3'), capsys)
    assert_refused(code, err, '--out ' + str(tmp_path / 'seq-5'))


def test_default_sim_directory_is_numbered_when_taken(tmp_path):
    first = _cli('sim', SCENARIO, '--duration', 1, cwd=tmp_path)
    assert first.returncode == 0, first.stderr
    before = snapshot(tmp_path / 'out' / 'sim_state')
    second = _cli('sim', SCENARIO, '--duration', 2, cwd=tmp_path)
    assert second.returncode == 0, second.stderr
    assert 'out/sim_state holds an earlier result; writing to out/sim_state-2' in second.stderr
    assert 'out/sim_state-2/summary.json' in second.stdout
    assert snapshot(tmp_path / 'out' / 'sim_state') == before
    assert json.loads((tmp_path / 'out' / 'sim_state-2' / 'summary.json').read_text())['followers']


def test_a_directory_with_any_files_is_refused_an_empty_one_is_used(tmp_path, capsys):
    full = tmp_path / 'notes'
    full.mkdir()
    (full / 'mine.txt').write_text('keep me\n')
    code, _, err = _main(sim_args(full), capsys)
    assert_refused(code, err, '1 entries (mine.txt)')
    assert sorted(os.listdir(full)) == ['mine.txt']   # no lock file left behind
    empty = tmp_path / 'empty'
    empty.mkdir()
    assert _main(sim_args(empty), capsys)[0] == 0
    assert (empty / 'summary.json').is_file()


def test_analyze_never_writes_into_another_result(tmp_path, bags, capsys):
    a, b = bags['a'].path, bags['b'].path
    sim_dir = tmp_path / 'sim'
    assert _main(sim_args(sim_dir), capsys)[0] == 0
    sim_before = snapshot(sim_dir)
    code, _, err = _main(['analyze', a, '--out', sim_dir], capsys)
    assert_refused(code, err, 'holds the sim of')
    assert snapshot(sim_dir) == sim_before
    an = tmp_path / 'analysis_a'
    assert _main(['analyze', a, '--out', an], capsys)[0] == 0
    an_before = snapshot(an)
    code, _, err = _main(['analyze', b, '--out', an], capsys)          # another recording's analysis
    assert_refused(code, err, f'holds the analysis of {a}')
    assert snapshot(an) == an_before
    # a run's directory (run.json naming its bag) is that run's: no other bag's analysis goes there
    run_dir = Path(b).parent
    (run_dir / 'run.json').write_text(json.dumps({'bag': str(b)}) + '\n')
    run_before = snapshot(run_dir)
    code, _, err = _main(['analyze', a, '--out', run_dir], capsys)
    assert_refused(code, err, 'an earlier run (run.json)')
    assert snapshot(run_dir) == run_before


def test_reanalysis_of_the_same_bag_replaces_its_own_analysis_only(tmp_path, bags, capsys):
    a, b = bags['a'].path, bags['b'].path
    an = tmp_path / 'cmp'
    assert _main(['analyze', a, '--compare', b, '--out', an], capsys)[0] == 0
    assert (an / 'compare.png').is_file()
    code, out, _ = _main(['analyze', a, '--out', an], capsys)          # the same bag, no comparison now
    assert code == 0
    assert 'removed compare.png' in out
    assert not (an / 'compare.png').exists()       # the directory shows one analysis, not two mixed
    assert read_manifest(an)['compare'] == []
    # in the run's own directory (the default): the run's manifest stays, the analysis is recorded in it
    code, _, _ = _main(['analyze', a], capsys)
    assert code == 0
    assert (Path(a).parent / 'report.md').is_file()
    manifest = read_manifest(Path(a).parent)
    assert manifest['kind'] == 'analysis' and manifest['source'] == os.path.abspath(a)


def test_run_then_everything_else_into_its_directory_is_refused(tmp_path, bags, capsys):
    """One short distributed run; then a second run, a run with recording disabled, a sim and another
    bag's analysis into its directory are all refused before anything starts, and the run's files are as
    they were.  Re-analysing its own bag there is allowed."""
    out = tmp_path / 'run'
    proc = _cli('run', SCENARIO, '--duration', 1, '--no-progress', '--out', out, timeout=RUN_TIMEOUT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    manifest = read_manifest(out)
    assert manifest['kind'] == 'run' and manifest['state'] == 'done'
    before = snapshot(out)
    unrecorded = tmp_path / 'unrecorded.yaml'
    data = yaml.safe_load(SCENARIO.read_text())
    data['recording'] = {'enabled': False}
    unrecorded.write_text(yaml.safe_dump(data))
    for argv in (['run', SCENARIO, '--duration', 1, '--no-progress', '--out', out],
                 ['run', unrecorded, '--duration', 1, '--no-progress', '--out', out],
                 sim_args(out),
                 ['analyze', bags['a'].path, '--out', out]):
        code, stdout, err = _main(argv, capsys)
        assert_refused(code, err, str(out))
        assert 'ROS_DOMAIN_ID' not in stdout, argv       # nothing started
        assert snapshot(out) == before, argv
    code, _, err = _main(['analyze', out / SCENARIO.stem], capsys)       # its own bag: derived data
    assert code == 0, err
    assert read_manifest(out)['state'] == 'done' and read_manifest(out)['analysis']['state'] == 'done'


def test_run_with_recording_disabled_leaves_nothing_old_beside_it(tmp_path):
    data = yaml.safe_load(SCENARIO.read_text())
    data['recording'] = {'enabled': False}
    scenario = tmp_path / 'v_formation.yaml'
    scenario.write_text(yaml.safe_dump(data))
    first = _cli('sim', scenario, '--duration', 1, cwd=tmp_path)        # an earlier result under the default
    assert first.returncode == 0
    Path(tmp_path / 'out' / 'v_formation_state').mkdir()
    (tmp_path / 'out' / 'v_formation_state' / 'summary.json').write_text('{"old": true}\n')
    proc = _cli('run', scenario, '--duration', 1, '--no-progress', cwd=tmp_path, timeout=RUN_TIMEOUT)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert 'writing to out/v_formation_state-2' in proc.stderr
    new = tmp_path / 'out' / 'v_formation_state-2'
    assert sorted(os.listdir(new)) == sorted([MANIFEST, 'logs', 'params', 'run.json'])
    assert json.loads((new / 'run.json').read_text())['bag'] is None
    assert (tmp_path / 'out' / 'v_formation_state' / 'summary.json').read_text() == '{"old": true}\n'


# -- two commands at once ---------------------------------------------------------------------------------------

@pytest.mark.parametrize('attempt', range(3))
def test_two_sims_started_together_never_share_a_directory(tmp_path, attempt):
    out = tmp_path / 'both'
    procs = [_popen(*sim_args(out, 20)) for _ in range(2)]
    results = [(p.wait(timeout=120), p.stdout.read(), p.stderr.read()) for p in procs]
    codes = sorted(code for code, _, _ in results)
    assert codes == [0, 2], results
    winner = next(p for p, (code, _, _) in zip(procs, results) if code == 0)
    _, _, err = next(r for r in results if r[0] == 2)
    assert_refused(2, err, str(out))
    assert 'in use by pid' in err or 'holds the sim of' in err
    manifest = read_manifest(out)
    assert manifest['pid'] == winner.pid and manifest['state'] == 'done'
    assert json.loads((out / 'summary.json').read_text())['followers']


def test_two_runs_started_together_one_refused_before_it_starts(tmp_path):
    out = tmp_path / 'shared'
    procs = [_popen('run', SCENARIO, '--duration', 1, '--no-progress', '--out', out) for _ in range(2)]
    results = [(p.wait(timeout=RUN_TIMEOUT), p.stdout.read(), p.stderr.read()) for p in procs]
    assert sorted(r[0] for r in results) == [0, 2], [(r[0], r[1][-2000:], r[2][-2000:]) for r in results]
    loser = next(r for r in results if r[0] == 2)
    assert_refused(2, loser[2], str(out))
    assert 'ROS_DOMAIN_ID' not in loser[1]                 # it started nothing
    winner = next(r for r in results if r[0] == 0)
    info = json.loads((out / 'run.json').read_text())
    assert info['ok'] and f"bag: {info['bag']}" in winner[1]


def test_a_claim_held_in_this_process_refuses_a_second_one(tmp_path):
    out = tmp_path / 'held'
    with claim(out, 'sim', 'test') as first:
        with pytest.raises(OutDirError, match=r'in use by pid %d \(sim of test' % os.getpid()):
            claim(out, 'sim', 'again')
        (first.path / 'summary.json').write_text('{}\n')
    assert read_manifest(out)['state'] == 'done'


def test_a_killed_holder_leaves_a_stale_lock_that_is_reported_or_taken_over(tmp_path):
    """The kernel drops the flock of a killed process; its manifest still says `running`.  An empty
    directory is taken over; one with files says which process left it unfinished."""
    code = ('import sys, time; from nmr_formation.outdir import claim; c = claim(sys.argv[1], "run", "x"); '
            'open(sys.argv[1] + "/partial.txt", "w").write("half") if sys.argv[2] == "1" else None; '
            'print("held", flush=True); time.sleep(60)')
    for write in ('0', '1'):
        out = tmp_path / f'stale{write}'
        holder = subprocess.Popen([sys.executable, '-c', code, str(out), write], env=_env(), stdout=subprocess.PIPE,
                                  text=True)
        assert holder.stdout.readline().strip() == 'held'
        with pytest.raises(OutDirError, match=f'in use by pid {holder.pid}'):
            claim(out, 'sim', 'y')
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=10)
        assert read_manifest(out)['state'] == 'running'
        if write == '0':
            with claim(out, 'sim', 'y') as c:             # nothing was written: taken over
                assert c.manifest['pid'] == os.getpid()
        else:
            with pytest.raises(OutDirError, match=f'left unfinished by pid {holder.pid}, which is gone'):
                claim(out, 'sim', 'y')
            assert (out / 'partial.txt').read_text() == 'half'


def test_claim_fresh_numbers_past_taken_and_busy_directories(tmp_path):
    base = tmp_path / 'demo'
    with claim(base, 'demo', 'a'):                      # busy (held) and then non-empty
        second = claim_fresh(base, 'demo', 'b')
        assert second.path == tmp_path / 'demo-2'
        second.finish()
    third = claim_fresh(base, 'demo', 'c')
    assert third.path == tmp_path / 'demo-3'          # demo holds only the manifest of a finished claim
    third.finish()


def test_make_demo_twice_writes_two_fresh_directories(tmp_path):
    """The demo target's shell with a stand-in interpreter (no install, no runs): every command gets
    directories under a fresh OUT/demo[-N], and a second `make demo` does not touch the first's."""
    fake = tmp_path / 'python'
    fake.write_text(f'''#!/bin/sh
if [ "$2" = nmr_formation.outdir ]; then exec {sys.executable} "$@"; fi
out=""; prev=""
for a in "$@"; do [ "$prev" = --out ] && out="$a"; prev="$a"; done
mkdir "$out" && echo "$*" > "$out/cmd"
''')
    fake.chmod(0o755)
    out = tmp_path / 'o'
    env = dict(_env(), PYTHONPATH=str(ROOT))
    for k in range(2):
        res = subprocess.run(['make', '-s', '-o', 'install', 'demo', f'PY={fake}', f'OUT={out}'], cwd=ROOT,
                             env=env, capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stdout + res.stderr
    first, second = out / 'demo', out / 'demo-2'
    assert f'make demo: writing to {second}' in res.stdout
    for d in (first, second):
        names = sorted(p.name for p in d.iterdir() if p.is_dir())
        assert names == sorted(['sim_paper_state', 'sim_paper_output', 'paper_lockstep_state', 'paper_lockstep_output',
                                'paper_lockstep_compare', 'v_formation_state', 'v_formation_output',
                                'v_formation_compare'])


# -- class 4: a --out that cannot be a directory: one line, exit 2, nothing written ----------------------------

def _bad_outs(tmp_path):
    afile = tmp_path / 'afile'
    afile.write_text('precious\n')
    return {
        'an existing file': (afile, 'is a file, not a directory'),
        'a path under a file': (afile / 'sub' / 'run', 'is a file, not a directory; choose a path under'),
        'a name too long': (tmp_path / ('n' * 300), '300 bytes, longer than the file system allows (255)'),
        'a path too long': (tmp_path.joinpath(*['p' * 200] * 20), 'the absolute path is'),
        'under /sys (root cannot create there)': (Path('/sys/nmr_formation_test_out'), 'cannot create it'),
        'under /proc (EACCES for root)': (Path('/proc/1/fdinfo/nmr/out'), 'cannot create /proc/1/fdinfo/nmr'),
        'an empty path': ('', 'empty path'),
    }


BAD = ['an existing file', 'a path under a file', 'a name too long', 'a path too long',
       'under /sys (root cannot create there)', 'under /proc (EACCES for root)', 'an empty path']


@pytest.mark.parametrize('case', BAD)
@pytest.mark.parametrize('command', ['sim', 'run', 'analyze'])
def test_bad_out_is_one_line_exit_2_and_nothing_written(case, command, tmp_path, bags, capsys):
    bad, phrase = _bad_outs(tmp_path)[case]
    if str(bad).startswith(('/sys', '/proc')) and not os.path.isdir(str(bad).split('/nmr')[0]):
        pytest.skip('no such directory here')
    before = snapshot(tmp_path)
    argv = {'sim': sim_args(bad), 'run': ['run', SCENARIO, '--duration', 1, '--no-progress', '--out', bad],
            'analyze': ['analyze', bags['a'].path, '--out', bad]}[command]
    code, out, err = _main(argv, capsys)
    assert_refused(code, err, phrase)
    assert 'ROS_DOMAIN_ID' not in out
    assert snapshot(tmp_path) == before
    assert sorted(os.listdir(tmp_path)) == ['afile']


def test_unwritable_existing_empty_directory(tmp_path, capsys):
    """An existing, empty directory where nothing can be created, for root too (/proc/fs/nfsd without the
    nfsd file system), or, for another user, a directory without write permission."""
    if os.geteuid() != 0:
        target = tmp_path / 'ro'
        target.mkdir()
        target.chmod(0o500)
    else:
        target = next((Path(p) for p in ('/proc/fs/nfsd', '/sys/kernel/debug', '/sys/fs/fuse/connections')
                       if os.path.isdir(p) and not os.listdir(p)), None)
        if target is None:
            pytest.skip('no empty unwritable directory here')
    code, _, err = _main(sim_args(target), capsys)
    assert_refused(code, err, f'--out {target}: cannot write there')


def test_bad_out_in_a_fresh_process_has_no_traceback(tmp_path):
    afile = tmp_path / 'afile'
    afile.write_text('x')
    for args in (sim_args(afile / 'x'), ['run', SCENARIO, '--out', afile],
                 ['run', SCENARIO, '--out', '/sys/nmr_formation_test']):
        res = _cli(*args)
        assert_refused(res.returncode, res.stderr)
    assert afile.read_text() == 'x'


@pytest.mark.parametrize('where', ['under a file', 'a directory', 'a name too long'])
def test_plan_launch_path_refused_in_one_line(where, tmp_path, capsys):
    afile = tmp_path / 'afile'
    afile.write_text('x')
    launch = {'under a file': afile / 'v.launch.xml', 'a directory': tmp_path,
              'a name too long': tmp_path / ('l' * 300 + '.launch.xml')}[where]
    before = snapshot(tmp_path)
    code, _, err = _main(['plan', SCENARIO, '--launch', launch], capsys)
    assert_refused(code, err, '--launch')
    assert snapshot(tmp_path) == before


def test_plan_again_with_fewer_robots_leaves_no_stale_parameter_files(tmp_path, capsys):
    launch = tmp_path / 'launch' / 'v.launch.xml'
    assert _main(['plan', SCENARIO, '--launch', launch], capsys)[0] == 0
    data = yaml.safe_load(SCENARIO.read_text())
    data['followers'] = [f for f in data['followers'] if f['name'] in ('f1', 'f2')]
    small = tmp_path / 'v_formation.yaml'
    small.write_text(yaml.safe_dump(data))
    code, out, _ = _main(['plan', small, '--launch', launch], capsys)
    assert code == 0 and 'removed' in out
    params = sorted(p.name for p in (tmp_path / 'launch' / 'params' / 'v').iterdir())
    assert not [p for p in params if p.startswith(('f3', 'f4'))], params
