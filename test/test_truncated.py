"""Truncated recordings (issue 15, class 5) and the memory of `replay --loop` (class 6).

A recording cut as a killed recorder or a full disk leaves it is analysed as what it is: `analyze` exits 0,
its first stdout line and summary.json's `recording` say up to which scenario instant data exist and how
much of the expected duration is missing, claims the data cannot decide are NOT JUDGED (never NOT MET from a
fragment), report.md/html say the same, no traceback, within 10 s of CPU per recording analysed and 500 MB.  The bags come from
test/bagfactory.py with chunks closed every 0.25 s of recorded time, as the recorder closes them.
"""
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import bagfactory
from nmr_formation.analysis import NOT_JUDGED, describe_extent, load_run
from nmr_formation.bag import METADATA_FILE, bag_status, storage_path
from nmr_formation.nodes.recorder import FLUSH_PERIOD
from nmr_formation.replay import LATENESS_WINDOW, LatenessStats, load_plan

REPO = Path(__file__).resolve().parents[1]
PY = sys.executable
DURATION = 6.0
CPU_LIMIT_S = 10.0
RSS_LIMIT_MB = 500.0
# Runs the CLI and reports its own CPU time and peak RSS on the last stderr line.
WRAPPER = ('import resource, sys\n'
           'from nmr_formation import cli\n'
           'try:\n'
           '    rc = cli.main(sys.argv[1:])\n'
           'finally:\n'
           '    u = resource.getrusage(resource.RUSAGE_SELF)\n'
           "    print(f'RUSAGE {u.ru_utime + u.ru_stime:.3f} {u.ru_maxrss}', file=sys.stderr)\n"
           'sys.exit(rc)\n')


def _env(domain_id=None):
    env = dict(os.environ)
    env['PYTHONPATH'] = os.pathsep.join([str(REPO), env.get('PYTHONPATH', '')]).rstrip(os.pathsep)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    if domain_id is not None:
        env['ROS_DOMAIN_ID'] = str(domain_id)
    return env


def run_cli(*args, timeout=120):
    """(returncode, stdout, stderr without the RUSAGE line, cpu_s, maxrss_mb) of `nmr-formation ARGS`."""
    proc = subprocess.run([PY, '-c', WRAPPER, *map(str, args)], capture_output=True, text=True, env=_env(),
                          timeout=timeout)
    lines = proc.stderr.splitlines()
    usage = next(ln for ln in reversed(lines) if ln.startswith('RUSAGE '))
    _, cpu, rss_kb = usage.split()
    err = '\n'.join(ln for ln in lines if not ln.startswith('RUSAGE ')) + ('\n' if len(lines) > 1 else '')
    return proc.returncode, proc.stdout, err, float(cpu), int(rss_kb) / 1024.0


@pytest.fixture(scope='module')
def source(tmp_path_factory):
    d = tmp_path_factory.mktemp('truncated')
    sf = bagfactory.write_bag(d / 'src' / 'v', duration=DURATION, flush_period=FLUSH_PERIOD, keep_records=True)
    of = bagfactory.write_bag(d / 'src_of' / 'v', duration=DURATION, feedback='output',
                              observer_type='parent_velocity', flush_period=FLUSH_PERIOD, keep_records=True)
    bare = bagfactory.write_bag(d / 'src_noscn' / 'v', duration=DURATION, flush_period=FLUSH_PERIOD,
                                omit_topics=('/formation/scenario',), keep_records=True)
    return {'dir': d, 'sf': sf, 'of': of, 'noscn': bare}


def chunk_spans(path):
    """[(start offset, end offset)] of each chunk record of a complete MCAP file, in file order."""
    from mcap.reader import make_reader
    with open(path, 'rb') as f:
        indexes = make_reader(f).get_summary().chunk_indexes
    return sorted((c.chunk_start_offset, c.chunk_start_offset + c.chunk_length) for c in indexes)


def _footer(path):
    import io

    from mcap.records import Footer
    from mcap.data_stream import ReadDataStream
    data = Path(path).read_bytes()
    # footer record: opcode (1) + length (8) + body (20), then the 8-byte magic
    body = data[-8 - 20:-8]
    return Footer.read(ReadDataStream(io.BytesIO(body)))


def write_cut(made, where: Path, size: int, *, zeros_to=None, keep_metadata=False, bare=False) -> Path:
    """A copy of `made`'s bag whose MCAP file keeps its first `size` bytes (then zeros up to `zeros_to`)."""
    data = Path(made.file).read_bytes()
    cut = data[:size] + (b'\0' * (zeros_to - size) if zeros_to else b'')
    if bare:
        where.mkdir(parents=True)
        path = where / 'cut.mcap'
        path.write_bytes(cut)
        return path
    target = Path(storage_path(where))
    target.parent.mkdir(parents=True)
    target.write_bytes(cut)
    if keep_metadata:
        (where / METADATA_FILE).write_text((Path(made.path) / METADATA_FILE).read_text())
    return where


def expected_until(made, messages: int) -> float:
    """The last scenario instant at which every robot's odom is among the first `messages` records."""
    last = {}
    for log_ns, topic, _, pub_ns in made.records[:messages]:
        if topic.endswith('/odom'):
            last[topic] = pub_ns
    return (min(last.values()) - made.start_ns) / 1e9


def assert_truncated_result(out: Path, rc, stdout, stderr, cpu, rss, until=None):
    """The checks every truncated case shares; returns summary.json."""
    assert rc == 0, stderr
    assert 'Traceback' not in stdout + stderr, stderr
    assert cpu < CPU_LIMIT_S and rss < RSS_LIMIT_MB, (cpu, rss)
    summary = json.loads((out / 'summary.json').read_text())
    rec = summary['recording']
    assert rec['truncated'] is True
    first = stdout.splitlines()[0]
    assert first.startswith('TRUNCATED recording: data up to t = ') and f"{rec['data_until_s']:.3f} s" in first
    if rec['expected_duration_s'] is not None:
        assert rec['missing_s'] == pytest.approx(rec['expected_duration_s'] - rec['data_until_s'])
        assert f"{rec['missing_s']:.3f} s" in first and f"of the {rec['expected_duration_s']:g} s run" in first
    if until is not None:
        assert rec['data_until_s'] == pytest.approx(until, abs=1e-6)
    # nothing judged NOT MET from the fragment: the paper's SF case settles by 0.91 s < 2 s
    claims = {c['claim']: c for c in summary['claims']}
    sf = claims['SF errors converge < 2 s']
    assert sf['status'] == NOT_JUDGED and 'needs the missing data' in sf['detail'], sf
    assert re.search(r'SF errors converge < 2 s: NOT JUDGED \(.*holds data up to t = ', stdout), stdout
    assert 'NOT MET' not in stdout
    md, page = (out / 'report.md').read_text(), (out / 'report.html').read_text()
    for text in (md, page):
        assert 'TRUNCATED recording' in text and NOT_JUDGED in text and 'NOT MET' not in text
    return summary


# ----------------------------------------------------------------------------------------- cut files

@pytest.mark.parametrize('percent', [10, 50, 90])
def test_cut_at_a_fraction_of_the_file(source, tmp_path, percent):
    """The issue's cuts (10 %, 50 %) and 90 %: the file keeps its first bytes only, no metadata.yaml."""
    made = source['sf']
    size = os.path.getsize(made.file) * percent // 100
    bag = write_cut(made, tmp_path / 'v', size)
    status = bag_status(bag)
    out = tmp_path / 'out'
    summary = assert_truncated_result(out, *run_cli('analyze', bag, '--out', out),
                                      until=expected_until(made, status.messages))
    rec = summary['recording']
    assert rec['duration_source'] == '/formation/scenario' and rec['expected_duration_s'] == DURATION
    assert rec['metadata_yaml'] == 'missing' and rec['footer'] is False and rec['cause'].startswith('the file was cut')
    assert rec['messages'] == status.messages


def test_cut_inside_a_chunk(source, tmp_path):
    """A cut in the middle of a chunk record (a full disk stops a write there): that chunk is lost, the
    unreadable bytes are counted, and the data end with the chunk before it."""
    made = source['sf']
    spans = chunk_spans(made.file)
    start, end = spans[len(spans) // 3]
    bag = write_cut(made, tmp_path / 'v', (start + end) // 2)
    status = bag_status(bag)
    assert status.readable == start and status.lost_data
    out = tmp_path / 'out'
    rc, stdout, stderr, cpu, rss = run_cli('analyze', bag, '--out', out)
    summary = assert_truncated_result(out, rc, stdout, stderr, cpu, rss, until=expected_until(made, status.messages))
    assert any(f'{(start + end) // 2 - start} of {(start + end) // 2} bytes after the last complete record' in p
               for p in summary['recording']['problems'])
    assert 'unreadable' in stdout


def test_cut_at_a_chunk_boundary(source, tmp_path):
    """A cut right after a complete chunk (the recorder killed between two flushes): no byte is unreadable,
    only the footer is missing; the duration the scenario gives shows what is missing."""
    made = source['sf']
    spans = chunk_spans(made.file)
    end = spans[len(spans) * 2 // 5][1]
    bag = write_cut(made, tmp_path / 'v', end)
    status = bag_status(bag)
    assert status.readable == end and not status.lost_data and not status.footer
    out = tmp_path / 'out'
    summary = assert_truncated_result(out, *run_cli('analyze', bag, '--out', out),
                                      until=expected_until(made, status.messages))
    assert not any('unreadable' in p for p in summary['recording']['problems'])


def test_zero_filled_tail(source, tmp_path):
    """A crash before the file system wrote the data leaves the file at its size with zeros: the zeros are
    not read as records, and they are named."""
    made = source['sf']
    full = os.path.getsize(made.file)
    size = full * 2 // 5
    bag = write_cut(made, tmp_path / 'v', size, zeros_to=full)
    status = bag_status(bag)
    assert status.size == full and status.lost_data
    out = tmp_path / 'out'
    summary = assert_truncated_result(out, *run_cli('analyze', bag, '--out', out),
                                      until=expected_until(made, status.messages))
    assert any('zeros' in p for p in summary['recording']['problems'])


def test_metadata_yaml_disagrees(source, tmp_path):
    """A closed bag whose MCAP file was cut afterwards (a copy that stopped): metadata.yaml lists more messages
    than the file holds, and the analysis says so instead of trusting it."""
    made = source['sf']
    bag = write_cut(made, tmp_path / 'v', os.path.getsize(made.file) * 3 // 5, keep_metadata=True)
    out = tmp_path / 'out'
    rc, stdout, stderr, cpu, rss = run_cli('analyze', bag, '--out', out)
    summary = assert_truncated_result(out, rc, stdout, stderr, cpu, rss)
    rec = summary['recording']
    assert rec['metadata_yaml'] == 'disagrees'
    total = sum(made.counts.values())
    assert any(f'{METADATA_FILE} lists {total} messages' in p and 'lost data' in p for p in rec['problems'])
    assert f'{METADATA_FILE} lists {total} messages' in stdout


def test_bare_mcap_file_cut(source, tmp_path):
    """A .mcap file alone (copied out of its bag directory), cut at 70 %: no metadata.yaml is expected."""
    made = source['sf']
    path = write_cut(made, tmp_path / 'loose', os.path.getsize(made.file) * 7 // 10, bare=True)
    out = tmp_path / 'out'
    summary = assert_truncated_result(out, *run_cli('analyze', path, '--out', out))
    assert summary['recording']['metadata_yaml'].startswith('none')
    assert not any(METADATA_FILE in p for p in summary['recording']['problems'])


def test_run_stopped_early_closed_bag(source, tmp_path):
    """A run stopped by Ctrl-C after 2.5 of its 6 s: the bag is closed and intact, yet holds 2.5 s; run.json's
    stop reason is the cause given."""
    run_dir = tmp_path / 'run'
    made = bagfactory.write_bag(run_dir / 'v', duration=DURATION, flush_period=FLUSH_PERIOD, stop_at=2.5)
    (run_dir / 'run.json').write_text(json.dumps({'bag': made.path, 'stop_reason': 'SIGINT', 'duration': DURATION}))
    assert bag_status(made.path).intact
    out = tmp_path / 'out'
    summary = assert_truncated_result(out, *run_cli('analyze', made.path, '--out', out))
    rec = summary['recording']
    assert rec['file_intact'] is True and rec['problems'] == []
    assert rec['cause'] == 'the run stopped early (SIGINT)' and rec['run_stop_reason'] == 'SIGINT'
    assert rec['data_until_s'] == pytest.approx(2.5, abs=0.011)


def test_duration_from_run_json(source, tmp_path):
    """No /formation/scenario in the bag: the expected duration comes from run.json beside the bag
    directory (a run.json about another bag is ignored)."""
    made = source['noscn']
    run_dir = tmp_path / 'run'
    bag = write_cut(made, run_dir / 'v', os.path.getsize(made.file) // 2)
    (run_dir / 'run.json').write_text(json.dumps({'bag': str(bag), 'stop_reason': None, 'duration': DURATION}))
    out = tmp_path / 'out'
    summary = assert_truncated_result(out, *run_cli('analyze', bag, '--out', out))
    assert summary['recording']['duration_source'] == 'run.json'
    (run_dir / 'run.json').write_text(json.dumps({'bag': '/elsewhere/v', 'duration': DURATION}))
    run = load_run(bag)
    assert run.recording['expected_duration_s'] is None and run.recording['truncated'] is True
    assert 'unknown duration' in describe_extent(run.recording)


def test_compare_with_a_truncated_run(source, tmp_path):
    """SF complete, OF cut at 60 %: what the OF data prove is judged (its f4 needs 1.47 s > 1.2 s, shown by
    data that reach past it), what needs the missing data (OF recovers SF) is NOT JUDGED."""
    of = source['of']
    bag = write_cut(of, tmp_path / 'of', os.path.getsize(of.file) * 3 // 5)
    out = tmp_path / 'out'
    rc, stdout, stderr, cpu, rss = run_cli('analyze', source['sf'].path, '--compare', bag, '--out', out)
    # two recordings analysed: twice the bound of one
    assert rc == 0 and 'Traceback' not in stdout + stderr and cpu < 2 * CPU_LIMIT_S and rss < RSS_LIMIT_MB, (cpu, rss)
    assert stdout.splitlines()[0].startswith('TRUNCATED recording: ') and str(bag) in stdout.splitlines()[0]
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['recording']['truncated'] is False            # the analysed (first) bag is complete
    claims = {c['claim']: c for c in summary['claims']}
    assert claims['SF errors converge < 2 s']['status'] == 'MET'
    assert claims['OF errors converge < 1.2 s']['status'] == 'NOT MET'
    assert 'shown by its data up to t = ' in claims['OF errors converge < 1.2 s']['detail']
    assert claims['OF recovers SF']['status'] == NOT_JUDGED
    assert 'TRUNCATED recording' in (out / 'report.md').read_text()


def test_cut_in_the_summary_section_is_not_truncated(source, tmp_path):
    """A cut after the last chunk (killed while closing): every message is there, only the footer is missing;
    the claims are judged and the note names the footer."""
    made = source['sf']
    start = _footer(made.file).summary_start
    bag = write_cut(made, tmp_path / 'v', start + 20)
    out = tmp_path / 'out'
    rc, stdout, stderr, cpu, rss = run_cli('analyze', bag, '--out', out)
    assert rc == 0 and 'Traceback' not in stdout + stderr
    assert not stdout.startswith('TRUNCATED') and 'no MCAP footer' in stdout
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['recording']['truncated'] is False and summary['recording']['file_intact'] is False
    assert summary['recording']['data_until_s'] == pytest.approx(DURATION)
    assert {c['claim']: c['status'] for c in summary['claims']}['SF errors converge < 2 s'] == 'MET'


def test_claims_judged_only_where_the_data_decide(tmp_path):
    """The fleet's limited V (followers settle at 3.4-5.6 s): cut at t ~ 3 s, a follower still above 1 cm
    after the 2 s limit proves NOT MET; cut before the limit, nothing is proven: NOT JUDGED."""
    from nmr_formation.analysis import evaluate_claims, summary_from_run
    made = bagfactory.write_bag(tmp_path / 'src' / 'v', scenario=REPO / 'config' / 'v_formation.yaml',
                                duration=DURATION, flush_period=FLUSH_PERIOD)
    size = os.path.getsize(made.file)
    for fraction, status in ((0.5, 'NOT MET'), (0.15, NOT_JUDGED)):
        bag = write_cut(made, tmp_path / f'cut{fraction}', int(size * fraction))
        run = load_run(bag)
        assert run.recording['truncated']
        until = run.recording['data_until_s']
        assert (until > 2.0) == (status == 'NOT MET'), until
        claim = evaluate_claims([(run, summary_from_run(run))], comparing=False)[0]
        assert claim['status'] == status, claim
        assert f't = {until:.3f} s' in claim['detail']


@pytest.mark.parametrize('size', [9, 300, 'pre-start'])
def test_cut_before_anything_to_analyse(source, tmp_path, size):
    """Cuts that leave no sample after the start: one line naming how far the data go, exit 2, no traceback."""
    made = source['sf']
    if size == 'pre-start':
        size = chunk_spans(made.file)[2][1]          # three chunks: the scenario and the waiting samples
    bag = write_cut(made, tmp_path / 'v', size)
    rc, stdout, stderr, cpu, rss = run_cli('analyze', bag, '--out', tmp_path / 'out')
    assert rc == 2 and stderr.startswith('error: ') and stderr.count('\n') == 1, stderr
    assert 'Traceback' not in stderr and cpu < CPU_LIMIT_S and rss < RSS_LIMIT_MB


# ---------------------------------------------------------------------------------------------- replay

def test_replay_plan_of_a_truncated_bag(source, tmp_path):
    made = source['sf']
    bag = write_cut(made, tmp_path / 'v', os.path.getsize(made.file) // 2)
    plan = load_plan(bag)
    heading = plan.heading()
    assert heading[0].startswith('TRUNCATED recording: data up to t = ') and 'replaying what exists' in heading[0]
    assert any('no MCAP footer' in line for line in heading[1:])
    assert plan.recording['data_until_s'] == pytest.approx(load_run(bag).recording['data_until_s'])
    assert len(plan.messages) == bag_status(bag).messages
    assert load_plan(made.path).heading() == []


def test_replay_cli_says_truncated_first(source, tmp_path):
    """`replay` of a cut bag prints the truncation on its first line, then plays what exists (exit 0)."""
    from nmr_formation.orchestrator import pick_domain_id
    made = source['sf']
    bag = write_cut(made, tmp_path / 'v', os.path.getsize(made.file) // 5)
    n = bag_status(bag).messages
    proc = subprocess.run([PY, '-m', 'nmr_formation.cli', 'replay', str(bag), '--rate', '20', '--delay', '0',
                           '--domain-id', str(pick_domain_id(seed=os.getpid() + 7))],
                          capture_output=True, text=True, env=_env(), timeout=120)
    assert proc.returncode == 0, proc.stderr
    lines = proc.stderr.splitlines()
    assert lines[0].startswith('replay: TRUNCATED recording: data up to t = '), lines[:3]
    assert 'Traceback' not in proc.stderr
    assert any(f'replay: {n} messages on' in ln for ln in lines), lines
    assert any(f'done: {n} messages published' in ln for ln in lines), lines


# ------------------------------------------------------------------------------------- replay --loop

def test_lateness_statistics_are_bounded():
    """What replay keeps per message is a fixed window: 50 windows' worth of values leave its size as it was,
    and the statistics still cover every value (count, max, mean) or the latest window (median, p95)."""
    stats = LatenessStats(window=1000)
    size = stats.nbytes
    for i in range(50_000):
        stats.add(i * 1e-6)
    assert stats.nbytes == size == 8000 and stats.kept == 1000 and stats.count == 50_000
    assert stats.max == pytest.approx(49_999e-6)
    text = stats.describe()
    assert 'of the last 1000' in text and 'max 49.999 ms' in text
    assert 'median 49.4' in text                           # the latest 1000 values: 49.000 .. 49.999 ms
    assert LatenessStats().nbytes == 8 * LATENESS_WINDOW <= 1 << 20


def test_replay_loop_keeps_a_bounded_window(tmp_path):
    """`replay --loop` at a high rate publishes more messages than the window holds; on Ctrl-C it reports the
    statistics of the window, so what it kept per message is bounded (not the wall-time speed)."""
    from nmr_formation.orchestrator import pick_domain_id
    made = bagfactory.write_bag(tmp_path / 'loop', duration=1.0)
    total = sum(made.counts.values())
    proc = subprocess.Popen([PY, '-m', 'nmr_formation.cli', 'replay', made.path, '--loop', '--rate', '100',
                             '--delay', '0', '--domain-id', str(pick_domain_id(seed=os.getpid() + 11))],
                            stderr=subprocess.PIPE, text=True, env=_env())
    try:
        deadline = time.monotonic() + 120
        loops = 0
        while time.monotonic() < deadline and proc.poll() is None:
            line = proc.stderr.readline()
            loops += line.strip() == 'replay: loop'
            if loops * total > 2 * LATENESS_WINDOW:
                break
        assert loops * total > 2 * LATENESS_WINDOW, 'the loop did not come around often enough'
    finally:
        proc.send_signal(signal.SIGINT)
        err = proc.communicate(timeout=30)[1]
    assert proc.returncode == 0, err
    stopped = next(ln for ln in err.splitlines() if 'stopped:' in ln)
    published = int(re.search(r'stopped: (\d+) messages published', stopped).group(1))
    assert published > 2 * LATENESS_WINDOW
    assert f'of the last {LATENESS_WINDOW}' in stopped and 'Traceback' not in err


@pytest.mark.parametrize('offset_ns', [16_859_212, 26_859_212, 123_456_789])
def test_replay_plan_of_a_complete_bag_at_any_start_instant(tmp_path, offset_ns):
    """The extent of a complete bag whatever its epoch-scale stamps: 1.797e18 ns - 1.0 rounds *above* the
    last stamp as a float, which once left common_end nothing to take the minimum of (a ValueError in
    `replay` and `test_node_cli`, depending on the run's start instant)."""
    from bagfactory import START_NS, write_bag
    made = write_bag(tmp_path / 'v', duration=1.0, start_ns=START_NS + 97_453_874 * 10**9 + offset_ns)
    plan = load_plan(made.path)
    assert plan.heading() == [] and plan.recording['truncated'] is False
