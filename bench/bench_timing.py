"""Timing figures of the machine and of recorded runs (docs/control.md section 6).

    PYTHONPATH=. .venv/bin/python bench/bench_timing.py [--probe 12] [BAG ...]

BAG: a recording, its bag directory (e.g. out/bench_stack/state/v_formation) or its .mcap file.

(a) Stall probe: a Python loop that sleeps 1 ms, alone, for --probe seconds; prints every gap > 20 ms.
    On a VM that steals the CPU now and then, these are the stalls every process of a run also sees.
(b) For each recording: per robot, how long after its sample instant t_k each pose went out (the source
    timestamp of the Pose2D published just before the odometry stamped t_k), and how many went out a period
    or more late (those a receiver would date a period late: `nodes.inputs.measurement_time`); and the
    counters `late_samples` (sims) and `rejected_misdated` (controllers, observers) from the last
    /diagnostics of each node.
(c) With --silences: for each recording, the instants at which every robot's odometry fell silent at once
    for more than --gap seconds (reception times in the bag), i.e. a stall of the whole domain rather than
    of one node, as Fast DDS's shared-memory transport caused after a SIGSTOP or SIGKILL.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nmr_formation.bag import read_bag  # noqa: E402


def probe(seconds: float) -> None:
    t0 = time.monotonic()
    last, gaps, n = t0, [], 0
    while time.monotonic() - t0 < seconds:
        time.sleep(0.001)
        now = time.monotonic()
        if now - last > 0.020:
            gaps.append((now - t0, (now - last) * 1e3))
        last, n = now, n + 1
    print(f'(a) stall probe, {seconds:g} s of 1 ms sleeps ({n} wake-ups): {len(gaps)} gaps > 20 ms'
          + (f', longest {max(g for _, g in gaps):.1f} ms' if gaps else ''))
    for t, g in gaps[:20]:
        print(f'      t = {t:6.2f} s: {g:6.1f} ms')


def pose_dating(bag: Path) -> None:
    start, period = None, None
    pose_pub, odom = {}, {}
    diag = {}
    for m in read_bag(bag):
        if m.topic == '/formation/start':
            start = m.msg.stamp.sec * 1_000_000_000 + m.msg.stamp.nanosec
        elif m.topic.endswith('/pose') and m.topic.count('/') == 2:
            pose_pub.setdefault(m.topic.split('/')[1], []).append(m.publish_time_ns)
        elif m.topic.endswith('/odom'):
            st = m.msg.header.stamp.sec * 1_000_000_000 + m.msg.header.stamp.nanosec
            odom.setdefault(m.topic.split('/')[1], []).append((m.publish_time_ns, st))
        elif m.topic == '/diagnostics':
            for s in m.msg.status:
                diag[s.name] = {kv.key: kv.value for kv in s.values}
    print(f'(b) {bag}:')
    if start is None:
        print('    no /formation/start: not a recorded run')
        return
    total = late = 0
    for robot in sorted(odom):
        samples = np.array([o for o in odom[robot] if o[1] >= start])
        pubs = np.array(sorted(pose_pub.get(robot, [])))
        if not len(samples) or not len(pubs):
            continue
        if period is None and len(samples) > 2:
            period = int(np.median(np.diff(samples[:, 1])))
        idx = np.searchsorted(pubs, samples[:, 0], side='right') - 1
        ok = idx >= 0
        delay = (pubs[idx[ok]] - samples[ok, 1]) * 1e-6          # ms after t_k
        n_late = int((delay >= period * 1e-6).sum())
        total, late = total + len(delay), late + n_late
        print(f'    {robot:8} {len(delay):6d} samples: pose out {np.median(delay):5.2f} ms after t_k (median), '
              f'p99 {np.percentile(delay, 99):6.2f} ms, max {delay.max():7.1f} ms; a period or more late: {n_late}')
    if total:
        print(f'    all: {late} of {total} poses ({100.0 * late / total:.2f} %) a period or more late')
    for name in sorted(diag):
        counters = {k: v for k, v in diag[name].items() if k in ('late_samples', 'rejected_misdated')}
        if counters:
            print(f'    {name:18} ' + ', '.join(f'{k} {v}' for k, v in counters.items()))


def silences(bag: Path, gap_s: float) -> None:
    """Intervals longer than gap_s in which no robot's odometry reached the recorder."""
    times = sorted(m.log_time_ns for m in read_bag(bag, raw=True) if m.topic.endswith('/odom'))
    start = next((m.msg.stamp.sec * 1_000_000_000 + m.msg.stamp.nanosec
                  for m in read_bag(bag, ['/formation/start'])), times[0] if times else 0)
    gaps = [(a, b) for a, b in zip(times, times[1:]) if b - a > gap_s * 1e9]
    print(f'(c) {bag}: {len(gaps)} whole-fleet odometry silences > {gap_s:g} s'
          + ''.join(f'\n      t = {(a - start) * 1e-9:7.3f} s: {(b - a) * 1e-9:.3f} s' for a, b in gaps))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('bags', nargs='*', type=Path)
    p.add_argument('--probe', type=float, default=12.0, help='seconds of stall probe (0 = none)')
    p.add_argument('--silences', action='store_true', help='(c) only: whole-fleet silences in the recordings')
    p.add_argument('--gap', type=float, default=0.3, help='(c): shortest silence reported [s]')
    args = p.parse_args(argv)
    if args.silences:
        for bag in args.bags:
            silences(bag, args.gap)
        return 0
    if args.probe > 0:
        probe(args.probe)
    for bag in args.bags:
        pose_dating(bag)
    return 0


if __name__ == '__main__':
    sys.exit(main())
