"""Benchmark of the recording tools: analysis time and replay timing accuracy.

Prints:
  1. the time `nmr_formation.analysis.analyze` takes on a 60 s, 5-robot recording at 100 Hz (the paper's V
     formation, state feedback; made with test/bagfactory.py, ~170k messages): target <= 10 s;
  2. the replay timing accuracy at rate 1: `nmr-formation replay` runs as a subprocess and a raw subscriber
     on every topic takes each message's DDS reception time; per message the error is
     |actual offset - recorded offset|, offsets counted from the first message of the window (median and
     p95: target median <= 5 ms).  Also the same after removing the constant delay (the median), and
     whether every message arrived, in order.
Run: make bench   (or: python bench/bench_analysis.py [--duration 60] [--replay-seconds 20])
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / 'test')]

import bagfactory  # noqa: E402
from nmr_formation.analysis import analyze, load_run  # noqa: E402
from nmr_formation.bag import bag_info, load_message_class  # noqa: E402


def bench_analysis(path: str, out: str) -> float:
    t0, c0 = time.perf_counter(), time.process_time()
    run = load_run(path)
    t_load, c_load = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    result = analyze(path, out)
    t_all, c_all = time.perf_counter() - t0, time.process_time() - c0
    worst = max((r['settle_1cm_s'] or float('inf')) for r in result['summary']['followers'].values())
    print(f'  load_run: {t_load:.2f} s wall, {c_load:.2f} s CPU ({run.t.size} samples x {len(run.robots)} robots)')
    print(f'  analyze (load + figures + report): {t_all:.2f} s wall, {c_all:.2f} s CPU  [target <= 10 s] '
          f"{'OK' if t_all <= 10 else 'SLOW'}; max t1cm {worst:.2f} s")
    if os.getloadavg()[0] > (os.cpu_count() or 1):
        print(f'  (load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs: wall times are inflated)')
    return t_all


def bench_replay(made, seconds: float, domain_id: int) -> None:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    info = bag_info(made.path)
    first = made.records[0][0]
    last = made.records[-1][0]
    offset = max(0.0, (last - first) / 1e9 - seconds)
    start_ns = first + int(round(offset * 1e9))
    expected = [(log, topic) for log, topic, _, _ in made.records if log >= start_ns]
    from nmr_formation.orchestrator import pick_domain_id
    tried = set()
    for i in range(30):                  # a domain where no other node is seen (the machine is shared)
        dom = domain_id if domain_id is not None and i == 0 else pick_domain_id(seed=os.getpid() + i, exclude=tried)
        tried.add(dom)
        context = rclpy.Context()
        rclpy.init(context=context, domain_id=dom)
        node = rclpy.create_node('replay_bench', context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        end = time.monotonic() + 0.6
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
        if all(name == 'replay_bench' for name, _ in node.get_node_names_and_namespaces()):
            domain_id = dom
            break
        executor.shutdown()
        node.destroy_node()
        context.try_shutdown()
    received = []                    # (reception ns, topic)
    for topic, meta in info.items():
        latched = 'transient_local' in meta['qos']
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
        node.create_subscription(load_message_class(meta['type']), topic,
                                 lambda data, mi, t=topic: received.append((mi['received_timestamp'], t)), qos,
                                 raw=True)
    env = dict(os.environ, PYTHONPATH=str(ROOT), ROS_DOMAIN_ID=str(domain_id),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    cmd = [sys.executable, '-m', 'nmr_formation.cli', 'replay', made.path, '--rate', '1',
           '--start-offset', f'{offset:.6f}', '--delay', '3.0']
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + seconds + 120
        while proc.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=0.05)
    finally:
        if proc.poll() is None:
            proc.kill()
        _, err = proc.communicate()
        executor.shutdown()
        node.destroy_node()
        context.try_shutdown()
    if proc.returncode != 0:
        print(f'  replay failed (rc {proc.returncode}): {err.strip()[:300]}')
        return
    # match per topic, in order (latched messages published before the window are not counted)
    by_topic_rec, by_topic_got = {}, {}
    for log, topic in expected:
        by_topic_rec.setdefault(topic, []).append(log)
    for ns, topic in received:
        by_topic_got.setdefault(topic, []).append(ns)
    rec, act, lost = [], [], {}
    for topic, logs in by_topic_rec.items():
        got = by_topic_got.get(topic, [])
        got = got[len(got) - len(logs):] if len(got) > len(logs) else got     # drop a latched pre-window copy
        if len(logs) > len(got):
            lost[topic] = len(logs) - len(got)
        rec += logs[:len(got)]
        act += got
    rec, act = np.array(rec, dtype=float), np.array(act, dtype=float)
    order = np.argsort(rec, kind='stable')
    rec, act = rec[order], act[order]
    err_first = np.abs((act - act[0]) - (rec - rec[0])) / 1e6
    delay = (act - rec) - np.median(act - rec)
    err_med = np.abs(delay) / 1e6
    print(f'  replay of {(last - start_ns) / 1e9:.1f} s, {len(expected)} messages on {len(by_topic_rec)} topics '
          f'at rate 1: {len(act)} received, {sum(lost.values())} lost {lost or ""}')
    replay_line = [ln for ln in err.splitlines() if 'lateness' in ln]
    if replay_line:
        print(f'  replay process: {replay_line[-1].split(";", 1)[-1].strip()} (publish vs schedule)')
    print(f'  |actual - recorded offset| from the first message: median {np.median(err_first):.3f} ms, '
          f'p95 {np.percentile(err_first, 95):.3f} ms, max {np.max(err_first):.3f} ms  [target median <= 5 ms] '
          f"{'OK' if np.median(err_first) <= 5 else 'SLOW'}")
    print(f'  after removing the constant delay ({np.median(act - rec) / 1e6 - (act[0] - rec[0]) / 1e6:+.3f} ms '
          f'vs the first message): median {np.median(err_med):.3f} ms, p95 {np.percentile(err_med, 95):.3f} ms')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--duration', type=float, default=60.0, help='recording length [s] (default 60)')
    ap.add_argument('--replay-seconds', type=float, default=20.0,
                    help='replay the last S seconds of the recording (default 20; 0 = skip the replay)')
    ap.add_argument('--domain-id', type=int, help='first domain to try (default: a free one)')
    ap.add_argument('--keep', help='directory to keep the recording and the analysis in')
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(args.keep or tmp)
        d.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        made = bagfactory.write_bag(d / 'v_formation_60s', duration=args.duration, keep_records=True)
        n = sum(made.counts.values())
        size = os.path.getsize(made.file) / 1e6
        print(f'analysis benchmark: {args.duration:g} s, {len(made.scenario.robots)} robots at 100 Hz: {n} messages, '
              f'{size:.1f} MB (generated in {time.perf_counter() - t0:.1f} s)')
        bench_analysis(made.path, str(d / 'analysis'))
        if args.replay_seconds > 0:
            bench_replay(made, args.replay_seconds, args.domain_id)
    return 0


if __name__ == '__main__':
    sys.exit(main())
