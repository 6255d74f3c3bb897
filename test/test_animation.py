"""The report's animation and one-screen summary (nmr_formation/analysis/animation.py), on synthetic bags."""
import base64
import html
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

import bagfactory
from nmr_formation import cli
from nmr_formation.analysis import analyze, load_run
from nmr_formation.analysis.animation import ANIMATION, FPS, MAX_FRAMES, SETTLE_CHART, frame_times

LIMIT_BYTES = 5 * 1024 * 1024


def _gif_frames(path) -> int:
    from PIL import Image
    with Image.open(path) as im:
        return im.n_frames


@pytest.fixture(scope='module')
def run30(tmp_path_factory):
    d = tmp_path_factory.mktemp('anim')
    made = bagfactory.write_bag(d / 'v30', duration=30.0)
    result = analyze(made.path, d / 'out')
    return made, result, d / 'out'


def test_gif_small_with_one_frame_per_tenth_of_a_second(run30):
    made, result, out = run30
    gif = Path(result['report_files']['animation'])
    assert gif == out / ANIMATION and gif.is_file()
    assert gif.stat().st_size < LIMIT_BYTES
    assert gif.read_bytes()[:6] == b'GIF89a'
    run = load_run(made.path)
    assert _gif_frames(gif) == frame_times(run.t).size == int(30.0 * FPS) + 1


def test_report_opens_with_animation_then_summary_then_tables(run30):
    _, result, out = run30
    text = Path(result['report_html']).read_text()
    body = text[text.index('<body>'):]
    first_img = re.search(r'<img [^>]*src="data:([^;]+);base64,([^"]+)"', body)
    assert first_img.group(1) == 'image/gif'
    assert base64.b64decode(first_img.group(2)) == (out / ANIMATION).read_bytes()
    summary, claims, table = body.index('<h2>Summary</h2>'), body.index('<h2>Paper claims</h2>'), body.index('<table>')
    assert first_img.start() < summary < claims and summary < table
    head = body[summary:claims]
    for claim in result['claims']:
        assert html.escape(claim['claim']) in head
    assert 'Worst follower: ' in head and 'data:image/png;base64,' in head     # the settle-time chart
    assert (out / SETTLE_CHART).is_file()
    md = Path(result['report_md']).read_text()
    assert md.index(f'({ANIMATION})') < md.index('## Summary') < md.index('## Paper claims')


def test_frames_bounded_up_front():
    assert frame_times(np.linspace(0.0, 3.0, 301)).size == 31
    long = frame_times(np.linspace(0.0, 600.0, 60001))
    assert long.size == MAX_FRAMES and long[0] == 0.0 and long[-1] == pytest.approx(600.0)
    assert frame_times(np.array([0.0])).size == 1


def test_truncated_recording_animates_what_exists(tmp_path):
    made = bagfactory.write_bag(tmp_path / 'cut', duration=6.0, stop_at=2.5)
    result = analyze(made.path, tmp_path / 'out')
    assert result['summary']['recording']['truncated'] is True
    run = load_run(made.path)
    assert run.t[-1] <= 2.5 + 1e-9
    assert _gif_frames(result['report_files']['animation']) == frame_times(run.t).size == int(run.t[-1] * FPS) + 1
    head = Path(result['report_html']).read_text().split('<h2>Paper claims</h2>')[0]
    assert 'TRUNCATED' in head or 'truncated' in head


def test_reanalysis_keeps_the_animation(tmp_path):
    made = bagfactory.write_bag(tmp_path / 'v', duration=2.0)
    out = tmp_path / 'out'
    assert cli.main(['analyze', made.path, '--out', str(out)]) == 0
    assert cli.main(['analyze', made.path, '--out', str(out)]) == 0     # the same recording: replaced
    assert (out / ANIMATION).is_file() and (out / SETTLE_CHART).is_file()


def _chromium():
    return shutil.which('chromium') or shutil.which('chromium-browser')


@pytest.mark.skipif(_chromium() is None, reason='chromium is not installed (apt-get install -y chromium)')
def test_report_renders_in_headless_chromium(run30, tmp_path):
    from PIL import Image
    _, result, _ = run30
    shot = tmp_path / 'report.png'
    cmd = [_chromium(), '--headless', '--no-sandbox', '--disable-gpu', '--hide-scrollbars',
           f'--user-data-dir={tmp_path / "profile"}', f'--screenshot={shot}', '--window-size=1280,900',
           Path(result['report_html']).resolve().as_uri()]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=180, env=dict(os.environ, HOME=str(tmp_path)))
    assert proc.returncode == 0 and shot.is_file(), proc.stderr[-2000:]
    img = np.asarray(Image.open(shot).convert('RGB')).astype(int)
    assert img.shape[:2] == (900, 1280)
    non_white = np.any(img < 240, axis=2)
    assert non_white.mean() > 0.02, 'the screenshot is blank'
    # the animation's first frame is on screen: the leader's colour (tab10 blue, #1f77b4) is drawn
    blue = np.all(np.abs(img - np.array([31, 119, 180])) < 12, axis=2)
    assert blue.sum() > 30, 'no robot drawn on the first screen'
