"""Analysis and replay of recordings, on synthetic bags from test/bagfactory.py (no ROS stack running)."""
import html
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import bagfactory
from nmr_formation import cli
from nmr_formation.analysis import (CLAIM_OF, CLAIM_RECOVERS, CLAIM_SF, AnalysisError, analyze, load_run,
                                    summary_from_bag, watchdog_stops)
from nmr_formation.replay import qos_from_yaml

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
SAMPLE = 0.01          # control / publish period of config/v_formation.yaml


def _env(domain_id=None):
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join([str(REPO), env.get('PYTHONPATH', '')]).rstrip(os.pathsep)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(domain_id)
    return env


def _listener(topics, salt):
    """A _Listener on a free safe domain where no other node is seen (others' tests share the machine)."""
    from nmr_formation.orchestrator import pick_domain_id
    tried = set()
    for i in range(30):
        dom = pick_domain_id(seed=os.getpid() + salt + i, exclude=tried)
        tried.add(dom)
        listener = _Listener(dom, topics)
        if listener.alone():
            return dom, listener
        listener.close()
    pytest.skip('no quiet ROS domain found in 30 tries')


@pytest.fixture(scope='module')
def bags(tmp_path_factory):
    d = tmp_path_factory.mktemp('bags')
    sf = bagfactory.write_bag(d / 'sf', duration=6.0)
    of = bagfactory.write_bag(d / 'of', duration=6.0, feedback='output', observer_type='parent_velocity')
    return {'dir': d, 'sf': sf, 'of': of}


@pytest.fixture(scope='module')
def analysed(bags, tmp_path_factory):
    out = tmp_path_factory.mktemp('analysis')
    result = analyze(bags['sf'].path, out, compare=[bags['of'].path])
    return out, result


# ---------------------------------------------------------------------------------- numbers

@pytest.mark.parametrize('which', ['sf', 'of'])
def test_summary_reproduces_simulate(bags, which):
    made = bags[which]
    got = summary_from_bag(made.path)
    want = made.sim.summary
    assert set(got) == set(want) | {'recording'}          # the analysis adds how complete the bag is
    assert got['recording']['truncated'] is False and got['recording']['file_intact'] is True
    assert got['recording']['data_until_s'] == pytest.approx(made.scenario.duration)
    assert got['feedback'] == want['feedback'] and got['task'] == want['task']
    assert got['controller'] == want['controller']
    assert got.get('observer') == want.get('observer')
    assert list(got['followers']) == list(want['followers'])
    for name, w in want['followers'].items():
        g = got['followers'][name]
        assert set(g) == set(w)
        assert g['parent'] == w['parent']
        for key in ('settle_5pct_s', 'settle_1cm_s'):
            assert (g[key] is None) == (w[key] is None)
            if w[key] is not None:
                assert abs(g[key] - w[key]) <= SAMPLE + 1e-9, (name, key)
        assert g['initial_error_m'] == pytest.approx(w['initial_error_m'], rel=1e-9, abs=1e-12)
        assert g['final_error_m'] == pytest.approx(w['final_error_m'], rel=1e-3, abs=1e-9)
        assert g['rms_error_m'] == pytest.approx(w['rms_error_m'], rel=1e-6)
        assert g['peak_v'] == pytest.approx(w['peak_v'], rel=1e-2)
        assert g['peak_w'] == pytest.approx(w['peak_w'], rel=1e-2)


def test_load_run_series(bags):
    made = bags['of']
    run = load_run(made.path)
    assert run.start_source == '/formation/start' and run.start_ns == made.start_ns
    assert run.robots == [r.name for r in made.scenario.robots]
    assert run.parents == {f.name: f.parent for f in made.scenario.followers}
    assert run.t[0] == pytest.approx(0.0) and run.t[-1] == pytest.approx(6.0)
    sim = made.sim.columns
    for f in run.followers:
        # recomputed from poses == what the controller computed (no noise)
        np.testing.assert_allclose(run.columns[f'{f}.e_x'], sim[f'{f}.e_x'], atol=1e-9)
        np.testing.assert_allclose(run.columns[f'{f}.s_y'], sim[f'{f}.s_y'], atol=1e-12)
        np.testing.assert_allclose(run.columns[f'{f}.v_parent_hat'], sim[f'{f}.v_parent_hat'], atol=1e-12)
        rec = run.recorded[f'{f}.cmd_vel']
        assert len(rec) == len(run.t)
        err = run.observer_errors[f]
        assert err['type'] == 'parent_velocity'
        assert 0 <= err['v']['max_after_1s'] < 0.1 and err['w']['rms_after_1s'] <= err['w']['max_after_1s']
    assert run.rates['/leader/odom']['rate_hz'] == pytest.approx(100.0, rel=0.02)
    lat = run.latencies['/f1/odom']
    assert 0.2 <= lat['median_ms'] <= 0.8 and lat['max_ms'] < 1.0
    assert '/f1/cmd_vel' not in run.latencies            # Twist has no header
    assert {d['name'] for d in run.diagnostics} >= {'/leader/sim', '/f1/controller', '/f1/observer'}
    assert not run.notes and run.complete
    assert watchdog_stops(run) == {}


def test_watchdog_stops_are_the_first_stop_of_each_node_after_the_start():
    from types import SimpleNamespace

    def status(name, robot, t, state):
        return {'name': name, 'hardware_id': robot, 't': t, 'values': {'state': state, 'timeouts': '0'}}
    run = SimpleNamespace(diagnostics=[
        status('/f1/controller', 'f1', -0.5, 'stopped'),          # before the start: not a stop of the run
        status('/f1/controller', 'f1', 1.0, 'running'),
        status('/f1/controller', 'f1', 2.0, 'stopped'), status('/f1/controller', 'f1', 3.0, 'stopped'),
        status('/f2/sim', 'f2', 2.5, 'cmd_timeout'), status('/f3/observer', 'f3', 2.5, 'waiting_for_inputs')])
    assert watchdog_stops(run) == {'/f1/controller': ('f1', 2.0), '/f2/sim': ('f2', 2.5)}


def test_extended_observer_error(tmp_path):
    made = bagfactory.write_bag(tmp_path / 'ext', duration=2.0, feedback='output', observer_type='extended')
    run = load_run(made.path)
    for f in run.followers:
        e = run.observer_errors[f]['sigma']
        assert e['samples'] > 50 and e['max_after_1s'] < 0.1 <= e['max']     # peaks early, includes eta later


def test_bag_without_scenario_uses_recorded_errors(tmp_path):
    made = bagfactory.write_bag(tmp_path / 'bare', duration=2.0,
                                omit_topics=('/formation/scenario', '/formation/start'))
    run = load_run(made.path)
    assert run.scenario is None and run.start_source == 'first odom message'
    assert run.leader == 'leader' and set(run.parents) == {'f1', 'f2', 'f3', 'f4'}
    assert any('no /formation/scenario' in n for n in run.notes)
    got = summary_from_bag(made.path)
    for name, w in made.sim.summary['followers'].items():
        g = got['followers'][name]
        assert g['parent'] == '?' and math.isfinite(g['initial_error_m'])
        # t = 0 is the first (pre-start) odom sample, two samples before the real start
        assert abs(g['settle_1cm_s'] - (w['settle_1cm_s'] + 2 * SAMPLE)) <= SAMPLE + 1e-9


def test_lockstep_recording_names_its_missing_samples(tmp_path):
    """A lockstep run has one message per sample on each stamped topic: samples lost inside a series (a node
    killed between two of its publications) are named in summary.json's `recording` and the notes, and the
    run that recorded them fails (orchestrator._finalize: exit 1); a complete one has none, and a wall-clock
    recording is not judged so."""
    from types import SimpleNamespace

    from nmr_formation.orchestrator import _finalize
    omit = {'/f4/formation/error': [109], '/f2/odom': [5, 6]}
    lost = bagfactory.write_bag(tmp_path / 'lost', duration=2.0, clock='lockstep', omit_samples=omit)
    got = summary_from_bag(lost.path)['recording']['samples_missing']
    assert got == {'/f4/formation/error': {'count': 1, 'first_s': pytest.approx(1.09)},
                   '/f2/odom': {'count': 2, 'first_s': pytest.approx(0.05)}}, got
    assert any('SAMPLES MISSING' in n and '/f4/formation/error 1 (first t = 1.090 s)' in n
               for n in load_run(lost.path).notes)
    lines = []
    (tmp_path / 'out_lost').mkdir()
    assert _finalize(SimpleNamespace(bag=lost.path), tmp_path / 'out_lost', lines.append) is False
    assert any(line.startswith('error: SAMPLES MISSING') for line in lines), lines
    whole = bagfactory.write_bag(tmp_path / 'whole', duration=2.0, clock='lockstep')
    assert summary_from_bag(whole.path)['recording']['samples_missing'] == {}
    lines = []
    (tmp_path / 'out_whole').mkdir()
    assert _finalize(SimpleNamespace(bag=whole.path), tmp_path / 'out_whole', lines.append) is True, lines
    wall = bagfactory.write_bag(tmp_path / 'wall', duration=2.0, omit_samples=omit)
    assert 'samples_missing' not in summary_from_bag(wall.path)['recording']


def test_lockstep_recording_names_samples_missing_at_its_start_and_end(tmp_path):
    """Every stepping node publishes sample 0: a series that begins late lost its first samples (a writer
    that had not yet matched the recorder's reader sent it nothing: f3's first 8 errors in CI), and in a
    whole recording of a run that ran its duration, one that ends before the last sample lost its last."""
    omit = {'/f3/formation/error': range(8), '/f1/formation/sliding': [199, 200]}
    bag = bagfactory.write_bag(tmp_path / 'ends', duration=2.0, clock='lockstep', omit_samples=omit)
    got = summary_from_bag(bag.path)['recording']['samples_missing']
    assert got == {'/f3/formation/error': {'count': 8, 'first_s': 0.0},
                   '/f1/formation/sliding': {'count': 2, 'first_s': pytest.approx(1.99)}}, got
    stopped = bagfactory.write_bag(tmp_path / 'stopped', duration=2.0, clock='lockstep', stop_at=1.0,
                                   omit_samples={'/f1/formation/sliding': [99, 100]})
    recording = summary_from_bag(stopped.path)['recording']
    assert recording['truncated'] and recording['samples_missing'] == {}, recording   # the extent says it


def test_loop_rates_are_the_recorded_rates_of_each_robots_loops(tmp_path):
    """extent.loop_rates (what bench_scale's "runs at 100 Hz" and the tests' starvation judgement read): each
    sim's odometry and each follower's cmd_vel, at the rate they were recorded, beside the configured one; a
    sim that published every other sample shows at half its rate."""
    from nmr_formation.analysis.extent import loop_rates
    from nmr_formation.scenario import load_scenario
    made = bagfactory.write_bag(tmp_path / 'half', duration=2.0, omit_samples={'/f2/odom': range(1, 200, 2)})
    scn = load_scenario(bagfactory.DEFAULT_SCENARIO)
    rates = loop_rates(made.path, scn)
    assert set(rates) == ({f'/{r.name}/odom' for r in scn.robots} | {f'/{f.name}/cmd_vel' for f in scn.followers})
    for topic, (robot, rate, configured) in rates.items():
        assert topic.startswith(f'/{robot}/')
        want = configured / 2 if topic == '/f2/odom' else configured
        assert rate == pytest.approx(want, rel=0.02), (topic, rate, configured)


@pytest.mark.parametrize('scenario', ['stabilization', 'tracking_circle'])
def test_single_robot_tasks(tmp_path, scenario):
    made = bagfactory.write_bag(tmp_path / scenario, scenario=REPO / 'config' / f'{scenario}.yaml',
                                duration=5.0)
    got = summary_from_bag(made.path)
    want = made.sim.summary
    assert got['task'] == want['task'] and 'robots' in got
    for name, w in want['robots'].items():
        g = got['robots'][name]
        assert g['parent'] == w['parent']
        assert abs(g['settle_1cm_s'] - w['settle_1cm_s']) <= SAMPLE + 1e-9
        assert g['final_error_m'] == pytest.approx(w['final_error_m'], rel=1e-2)


# ---------------------------------------------------------------------------------- outputs

def _assert_png(path, min_kb=15):
    import matplotlib.image as mpimg
    path = Path(path)
    assert path.is_file() and path.stat().st_size > min_kb * 1024, path
    img = mpimg.imread(path)
    rgb = img[..., :3]
    assert rgb.shape[0] > 300 and rgb.shape[1] > 300
    non_white = np.mean(np.any(rgb < 0.9, axis=-1))
    assert non_white > 0.02, f'{path.name} is almost blank ({non_white:.3%} non-white)'
    assert float(rgb.std()) > 0.05


def test_figures(analysed, bags):
    out, result = analysed
    names = ['paths.png', 'inputs.png', 'sliding.png', 'compare.png'] + \
        [f'errors_{f}.png' for f in bags['sf'].sim.summary['followers']]
    for name in names:
        _assert_png(out / name)
    assert set(Path(p).name for p in result['figures'].values()) == set(names)


def test_report_and_claims(analysed, bags):
    out, result = analysed
    md = (out / 'report.md').read_text()
    page = (out / 'report.html').read_text()
    claims = {c['claim']: c for c in result['claims']}
    assert set(claims) == {CLAIM_SF, CLAIM_OF, CLAIM_RECOVERS}
    # SF: max t1cm 0.91 s < 2 s; OF with HGO-A: F4 needs 1.47 s > 1.2 s; so OF does not recover SF for F4
    assert claims[CLAIM_SF]['status'] == 'MET'
    assert claims[CLAIM_SF]['measured'] == pytest.approx(bags['sf'].sim.summary['followers']['f4']['settle_1cm_s'],
                                                         abs=SAMPLE)
    assert claims[CLAIM_OF]['status'] == 'NOT MET'
    assert claims[CLAIM_RECOVERS]['status'] == 'NOT MET'
    for claim in claims:
        line = next(ln for ln in md.splitlines() if claim in ln)
        assert ('MET' in line) and any(ch.isdigit() for ch in line), line
        assert html.escape(claim) in page
    assert 'rule:' in md and '20%' in md
    head_pngs = [f for f in result['report_files'].values() if f.endswith('.png')]   # the summary's chart
    assert page.count('data:image/png;base64,') == len(result['figures']) + len(head_pngs)
    assert '<img src="paths.png"' not in page and 'src="data:image/png' in page
    for heading in ('t1cm [s]', 't5% [s]', 'rms [m]', 'peak |v|', 'Observer estimation error', 'latency median'):
        assert heading.replace('|', '\\|') in md or heading in md, heading
    assert '/f1/observer/parent_velocity' in md and '/diagnostics' in md
    import json
    written = json.loads((out / 'summary.json').read_text())
    assert written == result['summary']
    assert [c['status'] for c in written['claims']] == [c['status'] for c in result['claims']]


def test_report_templates_render_every_block_kind(tmp_path):
    """report.md and report.html come from the Jinja2 templates: Markdown table cells escape |, the HTML is
    autoescaped (text never becomes markup), a claim's status is coloured by its class, images are embedded."""
    from nmr_formation.analysis import render_report
    png = tmp_path / 'chart.png'
    png.write_bytes(b'\x89PNG fake')
    claims = [{'claim': 'A < 2 s', 'status': 'MET', 'detail': 'x <b>y</b>'},
              {'claim': 'B', 'status': 'NOT JUDGED', 'detail': 'truncated'}]
    blocks = [('h1', 'T & <x>'), ('p', 'a <script>alert(1)</script> b'), ('ul', ['one', '**not bold**']),
              ('claims', claims), ('table', ['k|v', 'n'], [['a|b', '1'], ['c', 2]]), ('img', png, 'cap "q"'),
              ('h3', 'end')]
    text = render_report(blocks, 'title <t>')
    assert text['md'] == ('# T & <x>\n\na <script>alert(1)</script> b\n\n- one\n- **not bold**\n\n'
                          '- **A < 2 s**: MET — x <b>y</b>\n- **B**: NOT JUDGED — truncated\n\n'
                          '| k\\|v | n |\n|---|---|\n| a\\|b | 1 |\n| c | 2 |\n\n![cap "q"](chart.png)\n\n### end\n')
    page = text['html']
    assert page.startswith('<!DOCTYPE html>\n') and page.endswith('</body></html>\n')
    assert '<title>title &lt;t&gt;</title>' in page and '<h1>T &amp; &lt;x&gt;</h1>' in page
    assert '<script>' not in page and '&lt;script&gt;' in page
    assert '<li>**not bold**</li>' in page
    assert '<li><b>A &lt; 2 s</b>: <span class="MET">MET</span> — x &lt;b&gt;y&lt;/b&gt;</li>' in page
    assert '<span class="NA">NOT JUDGED</span>' in page
    assert '<th>k|v</th>' in page and '<td>2</td>' in page
    import base64
    assert f'src="data:image/png;base64,{base64.b64encode(png.read_bytes()).decode()}"' in page
    assert 'alt="cap &#34;q&#34;"' in page


def test_analysis_modules_small_and_layered():
    """nmr_formation/analysis: each module under 500 lines, each importing only the layers before it (records,
    extent, reconstruction, claims, figures, animation, report), so a change goes down, never back up."""
    import ast
    layers = ['records', 'extent', 'reconstruction', 'claims', 'figures', 'animation', 'report']
    pkg = REPO / 'nmr_formation' / 'analysis'
    assert sorted(p.stem for p in pkg.glob('*.py')) == sorted(layers + ['__init__'])
    for i, name in enumerate(layers):
        source = (pkg / f'{name}.py').read_text()
        assert len(source.splitlines()) < 500, name
        used = {node.module.split('.')[0] for node in ast.walk(ast.parse(source))
                if isinstance(node, ast.ImportFrom) and node.level == 1 and node.module}
        assert used <= set(layers[:i]), f'{name} imports {used - set(layers[:i])}'


def test_single_bag_claims_not_applicable(bags, tmp_path):
    result = analyze(bags['of'].path, tmp_path)
    status = {c['claim']: c['status'] for c in result['claims']}
    assert status == {CLAIM_SF: 'N/A', CLAIM_OF: 'NOT MET', CLAIM_RECOVERS: 'N/A'}
    assert not (tmp_path / 'compare.png').exists()


def test_default_out_is_the_run_directory(tmp_path):
    """`analyze OUT/<bag>` and `analyze OUT/<bag>/<bag>_0.mcap` write into OUT, never into the bag directory;
    a bare .mcap file's analysis goes beside it."""
    made = bagfactory.write_bag(tmp_path / 'run' / 'v', duration=1.0)
    before = sorted(os.listdir(made.path))
    for given in (made.path, made.file):
        assert cli.main(['analyze', given]) == 0
        assert (tmp_path / 'run' / 'report.html').is_file() and (tmp_path / 'run' / 'summary.json').is_file()
        assert sorted(os.listdir(made.path)) == before
    bare = tmp_path / 'loose' / 'v.mcap'
    bare.parent.mkdir()
    bare.write_bytes(Path(made.file).read_bytes())
    assert cli.main(['analyze', str(bare)]) == 0
    assert (bare.parent / 'summary.json').is_file()


# ---------------------------------------------------------------------------------- bad input

def _bad_files(d: Path, good: Path) -> dict:
    data = good.read_bytes()
    files = {'empty': b'', 'text': b'duration: 30.0\nthis is not a bag\n', 'random': os.urandom(4096),
             'truncated': data[:1500], 'magic-only': data[:6]}
    paths = {}
    for name, content in files.items():
        p = d / f'{name}.mcap'
        p.write_bytes(content)
        paths[name] = p
    paths['foreign'] = Path(bagfactory.write_foreign_bag(d / 'foreign'))
    paths['missing'] = d / 'missing.mcap'
    paths['missing-dir'] = d / 'missing'
    paths['empty-dir'] = d / 'empty'
    paths['empty-dir'].mkdir()
    return paths


def test_bad_bags_exit_2(bags, tmp_path, capsys):
    for name, path in _bad_files(tmp_path, Path(bags['sf'].file)).items():
        with pytest.raises(AnalysisError):
            load_run(path)
        assert cli.main(['analyze', str(path), '--out', str(tmp_path / 'out')]) == 2, name
        err = capsys.readouterr().err
        assert err.startswith('error: ') and err.count('\n') == 1, (name, err)
        assert 'Traceback' not in err


def test_bad_bag_cli_subprocess(bags, tmp_path):
    path = _bad_files(tmp_path, Path(bags['sf'].file))['random']
    proc = subprocess.run([PY, '-m', 'nmr_formation.cli', 'analyze', str(path)], capture_output=True, text=True,
                          env=_env(), timeout=120)
    assert proc.returncode == 2
    assert proc.stderr.startswith('error: ') and proc.stderr.count('\n') == 1 and 'Traceback' not in proc.stderr
    assert 'not an MCAP file' in proc.stderr


def test_partial_bag_still_analysed(bags, tmp_path):
    """A recorder killed mid-run leaves a bag directory without metadata.yaml and an MCAP file without
    footer: its complete chunks are analysed, given as the directory or the file, and the notes say so."""
    from nmr_formation.bag import metadata_path, storage_path
    data = Path(bags['sf'].file).read_bytes()
    killed = tmp_path / 'killed'
    part = Path(storage_path(killed))
    killed.mkdir()
    part.write_bytes(data[:len(data) * 2 // 3])        # complete chunks remain
    assert not os.path.exists(metadata_path(killed))
    for given in (killed, part):
        run = load_run(given)
        assert not run.complete and any('no MCAP footer' in n for n in run.notes)
        assert run.recording['truncated'] and not run.recording['file_intact']
        assert any('no metadata.yaml' in n and 'ros2 bag reindex' in n for n in run.notes), run.notes
        assert 0.5 < run.t[-1] < 6.0
    result = analyze(killed, tmp_path / 'out')
    assert any('no metadata.yaml' in line for line in (tmp_path / 'out' / 'report.md').read_text().splitlines())
    assert result['summary']['followers']


def test_qos_from_yaml():
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, ReliabilityPolicy
    q = qos_from_yaml(bagfactory.LATCHED_QOS)
    assert (q.reliability, q.durability, q.history, q.depth) == (
        ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL, HistoryPolicy.KEEP_LAST, 1)
    q = qos_from_yaml('- history: 1\n  depth: 5\n  reliability: 2\n  durability: 2\n')     # Humble-style ints
    assert (q.reliability, q.durability, q.depth) == (ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE, 5)
    for text in ('', 'not: [valid', '[]'):
        q = qos_from_yaml(text)
        assert (q.reliability, q.durability, q.depth) == (ReliabilityPolicy.RELIABLE, DurabilityPolicy.VOLATILE, 10)


# ---------------------------------------------------------------------------------- replay

class _Listener:
    """Raw subscriptions in a private rclpy context; stores (received_timestamp, bytes) per topic."""

    def __init__(self, domain_id, topics: dict):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from nmr_formation.bag import load_message_class
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node('replay_listener', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.received = {t: [] for t in topics}
        for topic, (type_name, latched) in topics.items():
            qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
            self.node.create_subscription(load_message_class(type_name), topic,
                                          lambda data, info, t=topic: self.received[t].append(
                                              (info['received_timestamp'], data)), qos, raw=True)

    def alone(self, wait=0.6) -> bool:
        end = time.monotonic() + wait
        while time.monotonic() < end:
            self.executor.spin_once(timeout_sec=0.05)
        return all(name == 'replay_listener' for name, _ in self.node.get_node_names_and_namespaces())

    def spin_while(self, proc, timeout, until=None):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.05)
            if until is not None and until():
                return True
            if proc is not None and proc.poll() is not None:
                end = time.monotonic() + 0.5          # drain what is still in flight
                while time.monotonic() < end:
                    self.executor.spin_once(timeout_sec=0.05)
                return True
        return False

    def close(self):
        self.executor.shutdown()
        self.node.destroy_node()
        self.context.try_shutdown()


def test_replay_delivers_in_order_with_timing(tmp_path):
    made = bagfactory.write_bag(tmp_path / 'short', duration=2.0, keep_records=True)
    watched = {'/f1/odom': ('nav_msgs/msg/Odometry', False), '/leader/cmd_vel': ('geometry_msgs/msg/Twist', False),
               '/formation/scenario': ('std_msgs/msg/String', True),
               '/formation/markers': ('visualization_msgs/msg/MarkerArray', False),
               '/clock': ('rosgraph_msgs/msg/Clock', False)}
    dom, listener = _listener(watched, 1)
    try:
        proc = subprocess.Popen([PY, '-m', 'nmr_formation.cli', 'replay', made.path, '--domain-id', str(dom),
                                 '--markers', '--clock', '50', '--delay', '3.0',
                                 # only what is checked: less traffic, fewer repairs on a loaded machine
                                 '--topics', '/f1/odom', '/leader/cmd_vel', '/formation/scenario'],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(dom))
        assert listener.spin_while(proc, timeout=60), 'replay did not finish'
        out, err = proc.communicate(timeout=10)
    finally:
        listener.close()
    assert proc.returncode == 0, err
    assert 'Traceback' not in err
    from rclpy.serialization import deserialize_message
    from nmr_formation.bag import load_message_class
    for topic in ('/f1/odom', '/leader/cmd_vel', '/formation/scenario'):
        recorded = [(log, data) for log, t, data, _ in made.records if t == topic]
        got = listener.received[topic]
        assert len(got) == len(recorded), f'{topic}: {len(got)} of {len(recorded)}'
        cls = load_message_class(watched[topic][0])
        # compare messages, not bytes: DDS may add CDR alignment padding to the serialized payload
        for (_, a), (_, b) in zip(got, recorded):
            assert deserialize_message(a, cls) == deserialize_message(b, cls), topic
        if len(recorded) > 10:
            rec = np.array([log for log, _ in recorded], dtype=float)
            act = np.array([ts for ts, _ in got], dtype=float)
            # offsets against the recording, up to the constant transport delay (the median): a reference on
            # the first message alone would shift everything when that one is repaired late by reliable QoS
            delay = act - rec
            offset_err = (delay - np.median(delay)) / 1e6          # ms
            assert np.median(np.abs(offset_err)) < 20.0, (topic, np.median(np.abs(offset_err)))
    assert len(listener.received['/clock']) >= 20
    assert len(listener.received['/formation/markers']) >= 5
    from visualization_msgs.msg import Marker, MarkerArray
    last = deserialize_message(listener.received['/formation/markers'][-1][1], MarkerArray)
    kinds = {(m.ns, m.type) for m in last.markers}
    assert {('robots', Marker.ARROW), ('trails', Marker.LINE_STRIP), ('edges', Marker.LINE_LIST)} <= kinds
    assert all(m.header.frame_id == 'world' for m in last.markers)
    edges = next(m for m in last.markers if m.ns == 'edges')
    assert len(edges.points) == 2 * len(made.scenario.followers)


@pytest.mark.parametrize('inherited', ['default', 'ignored'])
def test_replay_ctrl_c_exits_0(tmp_path, inherited):
    """SIGINT stops a looping replay with exit 0; also one started with SIGINT ignored, as a background job
    of a shell script is."""
    preexec = (lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)) if inherited == 'ignored' else None
    made = bagfactory.write_bag(tmp_path / 'loop', duration=1.0)
    dom, listener = _listener({'/leader/odom': ('nav_msgs/msg/Odometry', False)}, 2)
    try:
        proc = subprocess.Popen([PY, '-m', 'nmr_formation.cli', 'replay', made.path, '--domain-id', str(dom),
                                 '--loop', '--rate', '2', '--start-offset', '0.5', '--delay', '1.0'],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(dom),
                                preexec_fn=preexec)
        n_pass = made.counts['/leader/odom']
        assert listener.spin_while(proc, 60, until=lambda: len(listener.received['/leader/odom']) > n_pass), \
            'the loop did not come around'
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        listener.close()
    assert proc.returncode == 0, err
    assert 'Traceback' not in err and 'stopped' in err


def test_replay_bad_input_exit_2(bags, tmp_path, capsys):
    bad = tmp_path / 'x.mcap'
    bad.write_text('nope')
    for argv in (['replay', str(bad)], ['replay', bags['sf'].path, '--topics', '/nope'],
                 ['replay', bags['sf'].path, '--rate', '0'], ['replay', bags['sf'].path, '--start-offset', '99']):
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.startswith('error: ') and err.count('\n') == 1, err
