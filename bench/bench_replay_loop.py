"""Memory of `nmr-formation replay --loop` over time: does it stay bounded?

Makes a recording with test/bagfactory.py (the paper's V formation, 5 robots, 100 Hz), runs
`python -m nmr_formation.cli replay BAG --loop --rate R` as a subprocess on a free ROS domain with no
subscriber, samples its resident set size (VmRSS in /proc/PID/status) every 0.5 s from the first published
message on for `--seconds`, then stops it with SIGINT and prints the RSS at 0, 10, 20, 30 ... s, the growth,
and the number of messages the replay published (its own count, printed on stop).

Run: python bench/bench_replay_loop.py [--rate 50] [--seconds 30] [--duration 6] [--markers]
"""
from __future__ import annotations

import argparse
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / 'test')]

import bagfactory  # noqa: E402


def rss_mb(pid: int) -> float:
    with open(f'/proc/{pid}/status') as f:
        for line in f:
            if line.startswith('VmRSS:'):
                return int(line.split()[1]) / 1024.0
    return float('nan')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--rate', type=float, default=50.0, help='replay speed factor (default 50: as fast as it goes)')
    ap.add_argument('--seconds', type=float, default=30.0, help='how long to watch (default 30 s)')
    ap.add_argument('--duration', type=float, default=6.0, help='length of the recording [s] (default 6)')
    ap.add_argument('--markers', action='store_true', help='replay with --markers --clock 100 as well')
    args = ap.parse_args()
    from nmr_formation.orchestrator import pick_domain_id
    domain = pick_domain_id(seed=os.getpid())
    with tempfile.TemporaryDirectory() as tmp:
        made = bagfactory.write_bag(Path(tmp) / 'loop', duration=args.duration)
        total = sum(made.counts.values())
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get('PYTHONPATH', '')]),
                   ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
        cmd = [sys.executable, '-m', 'nmr_formation.cli', 'replay', made.path, '--loop', '--rate', f'{args.rate:g}',
               '--domain-id', str(domain), '--delay', '0'] + (['--markers', '--clock', '100'] if args.markers else [])
        print(f'recording: {total} messages over {args.duration:g} s; command: {" ".join(cmd[1:])}')
        proc = subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True, env=env)
        try:
            line = proc.stderr.readline()            # 'replay: N messages on M topics ...' once loaded
            while line and 'messages on' not in line:
                line = proc.stderr.readline()
            t0 = time.monotonic()
            samples = []
            while time.monotonic() - t0 < args.seconds and proc.poll() is None:
                samples.append((time.monotonic() - t0, rss_mb(proc.pid)))
                time.sleep(0.5)
            samples.append((time.monotonic() - t0, rss_mb(proc.pid)))
        finally:
            proc.send_signal(signal.SIGINT)
            err = proc.communicate(timeout=30)[1]
    marks = [0.0] + [t for t in (10, 20, 30, 60, 120) if t <= args.seconds] + [args.seconds]
    shown = []
    for m in sorted(set(marks)):
        t, rss = min(samples, key=lambda s: abs(s[0] - m))
        shown.append(f'{t:.0f} s {rss:.0f} MB')
    published = re.search(r'(\d+) messages published', err)
    n = int(published.group(1)) if published else None
    print('RSS: ' + ', '.join(shown) + f'; growth {samples[-1][1] - samples[0][1]:+.0f} MB, peak '
          f'{max(r for _, r in samples):.0f} MB')
    if n is not None:
        print(f'published {n} messages ({n / max(samples[-1][0], 1e-9):.0f}/s, {n / total:.1f} passes)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
