"""Benchmarks of the distributed stack (`nmr-formation run`) on the V formation.

    PYTHONPATH=. .venv/bin/python bench/bench_stack.py [--feedback state|output|both] [--duration 6]

Prints, per feedback mode, from one `nmr-formation run` started as a subprocess on its own domain:

(a) time from the command to "all nodes up and all pairs matched": measured outside (bench clock from
    Popen to the `ready:` line) and inside (the orchestrator's own figure, from its process start).
(b) pose -> controller -> cmd_vel -> applied latency, per follower, median and p90 over the run, from the
    recording (see `latency`): from the publication of the own measurement to the instant the sim applied
    the command it produced (and, separately, from the sample instant t_k);
    compared with a bare rclpy round trip measured during the same run, from 'ready' to the end: a ping
    process publishes std_msgs/Header at 50 Hz, a pong process echoes it back (both spin rclpy's default
    executor and do nothing else).  Until session 4 the ping side ran in this process, among the counting
    subscriptions below; it has a process of its own so that the baseline does not depend on the bench's
    own work.
(c) messages lost between the publishers and the recording on the reliable topics: per topic, messages with
    a source timestamp inside the run's window counted by an independent raw subscriber in this process
    versus the bag; and the sibling check (pose vs odom of one sim, cmd_vel vs formation/error vs
    formation/sliding of one controller: published in the same tick, so equal counts when nothing is lost);
    and the recorder's own count of the messages DDS reported lost to it (run.json `recording_lost`).
Also the CPU time of every node process over the run (from /proc, just before the stop).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nmr_formation.bag import bag_info, read_bag  # noqa: E402
from nmr_formation.launch_plan import bag_path, plan  # noqa: E402
from nmr_formation.orchestrator import child_env, pick_domain_id  # noqa: E402
from nmr_formation.outdir import claim_fresh  # noqa: E402
from nmr_formation.scenario import load_scenario  # noqa: E402

SCENARIO = ROOT / 'config' / 'v_formation.yaml'
PING_RATE = 50.0
EDGE = 0.5          # s trimmed at both ends of the loss-count window


def _ns(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def pct(values, q):
    return float(np.percentile(values, q)) if len(values) else math.nan


def fmt_ms(values) -> str:
    if not len(values):
        return 'n/a'
    return f'median {1e3 * pct(values, 50):6.2f} ms  p90 {1e3 * pct(values, 90):6.2f} ms  (n={len(values)})'


# -- pong (a separate process) --------------------------------------------------------------------------

def pong_main() -> None:
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import QoSProfile
    from std_msgs.msg import Header
    rclpy.init()
    node = rclpy.create_node('bench_pong')
    pub = node.create_publisher(Header, '/bench/pong', QoSProfile(depth=10))
    node.create_subscription(Header, '/bench/ping', pub.publish, QoSProfile(depth=10))
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


def ping_main(out_path: str) -> None:
    """The ping side, in a process of its own: a Header stamped now at PING_RATE to /bench/ping; on each
    echo, (send time ns, round trip s); written to out_path as JSON at SIGINT."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import QoSProfile
    from std_msgs.msg import Header
    rclpy.init()
    node = rclpy.create_node('bench_ping')
    rtts = []
    pub = node.create_publisher(Header, '/bench/ping', QoSProfile(depth=10))

    def ping():
        msg = Header()
        msg.stamp = node.get_clock().now().to_msg()
        pub.publish(msg)

    def on_pong(msg):
        sent = _ns(msg.stamp)
        rtts.append((sent, (node.get_clock().now().nanoseconds - sent) * 1e-9))
    node.create_subscription(Header, '/bench/pong', on_pong, QoSProfile(depth=10))
    node.create_timer(1.0 / PING_RATE, ping)
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        Path(out_path).write_text(json.dumps(rtts))
        node.destroy_node()
        rclpy.try_shutdown()


# -- the observing node in this process ---------------------------------------------------------------------

class Observer:
    """Raw counting subscriptions on the recorded topics (thousands of messages a second: this process is
    busy, which is why the ping side of the round trip is a process of its own)."""

    def __init__(self, domain_id: int, topics: dict, count: bool):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('bench', context=self.context)
        self.stamps = defaultdict(list)            # topic -> source timestamps (ns)
        self._subs = []
        if count:
            from nmr_formation.bag import load_message_class
            for topic, type_name in topics.items():
                latched = topic.startswith('/formation/')
                qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                                 durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)
                self._subs.append(self.node.create_subscription(
                    load_message_class(type_name), topic, self._counter(topic), qos, raw=True))
        self._executor = SingleThreadedExecutor(context=self.context)
        self._executor.add_node(self.node)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _counter(self, topic):
        stamps = self.stamps[topic]

        def cb(data, info):
            stamps.append(info.get('source_timestamp') or 0)
        return cb

    def _spin(self):
        while not self._stop.is_set() and self.context.ok():
            self._executor.spin_once(timeout_sec=0.05)

    def close(self):
        import rclpy
        self._stop.set()
        self._thread.join(timeout=5)
        self._executor.shutdown(timeout_sec=2)
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


# -- /proc ---------------------------------------------------------------------------------------------------

def children_of(pid: int) -> list[int]:
    out = []
    for entry in os.listdir('/proc'):
        if entry.isdigit():
            try:
                with open(f'/proc/{entry}/stat') as fh:
                    if int(fh.read().rsplit(')', 1)[1].split()[1]) == pid:
                        out.append(int(entry))
            except (OSError, ValueError, IndexError):
                pass
    return out


def cpu_seconds(pid: int) -> tuple[str, float] | None:
    try:
        with open(f'/proc/{pid}/stat') as fh:
            fields = fh.read().rsplit(')', 1)[1].split()
        with open(f'/proc/{pid}/cmdline', 'rb') as fh:
            args = fh.read().split(b'\0')
    except OSError:
        return None
    ns = next((a.decode().split(':=')[1] for a in args if a.startswith(b'__ns:=')), '/')
    name = next((a.decode().split(':=')[1] for a in args if a.startswith(b'__node:=')), '?')
    fqn = f'/{name}' if ns == '/' else f'{ns}/{name}'
    return fqn, (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


# -- analysis of the bag ----------------------------------------------------------------------------------------

def load(bag, topics):
    """topic -> list of (stamp_ns or None, publish_ns, log_ns, msg)."""
    out = defaultdict(list)
    for m in read_bag(bag, topics=topics):
        header = getattr(m.msg, 'header', None)
        out[m.topic].append((_ns(header.stamp) if header is not None else None, m.publish_time_ns,
                             m.log_time_ns, m.msg))
    return out


def latency(scn, bag) -> dict:
    """Per follower: lists of latencies [s] of each control update.

    The controller stamps `formation/error` with the own measurement its update used (the sample instant
    t_k) and publishes it right after the `cmd_vel` of that update; the sim stamps `odom` with t_k and
    publishes `pose` just before it, and stamps `cmd_vel_out` with the instant the plant switched to a
    command.  So, per update: t_k = error stamp; the measurement's publication = the source timestamp of
    the odom stamped t_k (state feedback) or of the pose published just before it (output feedback); the
    cmd_vel = the last one published before the error (within 50 ms: the same update; the process may be
    preempted between); applied = the first cmd_vel_out at or after that publication carrying the same
    (clipped) v, w.  `publish_to_applied` (measurement published -> command applied) is the figure that
    compares with a bare round trip; `sample_to_applied` adds the sim's wait between t_k and publishing.
    """
    kind = 'odom' if scn.feedback == 'state' else 'pose'
    topics = [f'/{f.name}/{t}' for f in scn.followers
              for t in ('cmd_vel', 'formation/error', 'cmd_vel_out', 'odom', 'pose')]
    data = load(bag, topics)
    out = {}
    for f in scn.followers:
        cmds = data[f'/{f.name}/cmd_vel']
        cmd_pub = np.array([p for _, p, _, _ in cmds])
        applied = data[f'/{f.name}/cmd_vel_out']
        app_t = np.array([s for s, _, _, _ in applied])
        odom_pub = {s: p for s, p, _, _ in data[f'/{f.name}/odom']}
        pose_pub = np.array([p for _, p, _, _ in data[f'/{f.name}/pose']])
        res = {'pose_to_publish': [], 'to_applied': [], 'publish_to_applied': [], 'transit': [], 'unmatched': 0}
        for t_meas, e_pub, _, _ in data[f'/{f.name}/formation/error']:
            k = int(np.searchsorted(cmd_pub, e_pub, side='right')) - 1
            if k < 0 or e_pub - cmd_pub[k] > 50e6 or t_meas not in odom_pub:
                res['unmatched'] += 1
                continue
            sent = odom_pub[t_meas]
            if kind == 'pose':
                i = int(np.searchsorted(pose_pub, sent, side='right')) - 1
                if i < 0 or sent - pose_pub[i] > 20e6:
                    res['unmatched'] += 1
                    continue
                sent = pose_pub[i]
            c_pub, c = cmd_pub[k], cmds[k][3]
            a = int(np.searchsorted(app_t, c_pub, side='left'))
            hit = None
            for j in range(a, min(a + 5, len(applied))):
                tw = applied[j][3].twist
                if abs(tw.linear.x - c.linear.x) <= 1e-9 and abs(tw.angular.z - c.angular.z) <= 1e-9:
                    hit = app_t[j]
                    break
            if hit is None:
                res['unmatched'] += 1
                continue
            res['pose_to_publish'].append((c_pub - sent) * 1e-9)
            res['to_applied'].append((hit - t_meas) * 1e-9)
            res['publish_to_applied'].append((hit - sent) * 1e-9)
            res['transit'].append((hit - c_pub) * 1e-9)
        out[f.name] = res
    return out


def losses(scn, bag, observer_stamps: dict, start_ns: int) -> tuple[list, list]:
    """(per-topic rows (topic, bench count, bag count), sibling mismatches) in the trimmed window."""
    lo, hi = start_ns + int(EDGE * 1e9), start_ns + int((scn.duration - EDGE) * 1e9)
    bag_stamps = defaultdict(list)
    for m in read_bag(bag, raw=True):
        bag_stamps[m.topic].append(m.publish_time_ns)

    def n(stamps):
        return sum(1 for s in stamps if lo <= s <= hi)
    rows = []
    for topic in sorted(bag_stamps):
        if topic.startswith(('/formation/', '/bench/')):
            continue
        rows.append((topic, n(observer_stamps.get(topic, [])) if observer_stamps else None, n(bag_stamps[topic])))
    counts = {t: b for t, _, b in rows}
    siblings = []
    for r in scn.robots:
        groups = [[f'/{r.name}/pose', f'/{r.name}/odom']]
        if r.parent is not None:
            groups.append([f'/{r.name}/cmd_vel', f'/{r.name}/formation/error', f'/{r.name}/formation/sliding'])
        for g in groups:
            c = [counts.get(t, 0) for t in g]
            if max(c) - min(c) > 1:           # a window edge can split one tick
                siblings.append((g, c))
    return rows, siblings


# -- one benchmark run ----------------------------------------------------------------------------------------

def bench(feedback: str, duration: float, out: Path, count: bool) -> dict:
    scn = load_scenario(SCENARIO).with_overrides(feedback=feedback, duration=duration)
    out.parent.mkdir(parents=True, exist_ok=True)
    domain = pick_domain_id()
    env = child_env(domain)
    with tempfile.TemporaryDirectory() as scratch:  # the run's own OUT must be new (nmr_formation.outdir)
        specs = plan(scn, scratch)
    observer = None
    me, rtt_file = str(Path(__file__).resolve()), out.parent / f'{out.name}_ping_rtt.json'
    pong = subprocess.Popen([sys.executable, me, '--pong'], env=env,
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ping = subprocess.Popen([sys.executable, me, '--ping', str(rtt_file)], env=env,
                            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ready_ns = None                          # wall clock at 'ready:'
    try:
        topic_types = _topic_types(specs)
        observer = Observer(domain, topic_types, count)
        cmd = [sys.executable, '-m', 'nmr_formation.cli', 'run', str(SCENARIO), '--feedback', feedback,
               '--duration', str(duration), '--out', str(out), '--domain-id', str(domain), '--no-progress']
        t0 = time.monotonic()
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
        lines, ready_ext, cpu = [], None, {}
        for line in proc.stdout:
            lines.append(line)
            if line.startswith('ready:') and ready_ext is None:
                ready_ext = time.monotonic() - t0
                ready_ns = time.time_ns()
                threading.Thread(target=_sample_cpu, args=(proc.pid, duration - 0.3, cpu),
                                 daemon=True).start()
        proc.wait()
    finally:
        time.sleep(0.2)
        if observer is not None:
            observer.close()
        for p in (ping, pong):
            p.send_signal(2)
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
    rtts = json.loads(rtt_file.read_text()) if rtt_file.exists() else []
    end_ns = None if ready_ns is None else ready_ns + int((1.0 + duration) * 1e9)   # the start: 'ready' + 1 s
    rtts = [r for sent, r in rtts if ready_ns is not None and ready_ns <= sent <= end_ns]
    text = ''.join(lines)
    run = json.loads((out / 'run.json').read_text())
    bag = bag_path(scn, out)                       # the run's bag directory
    lat = latency(scn, bag)
    rows, siblings = losses(scn, bag, observer.stamps if count else {}, run['start_ns'])
    return {'feedback': feedback, 'rc': proc.returncode, 'output': text, 'ready_external_s': ready_ext,
            'ready_internal_s': run['ready_since_command_s'], 'ready_orchestrator_s': run['ready_s'],
            'rtt': rtts, 'latency': lat, 'loss_rows': rows, 'siblings': siblings, 'cpu': cpu,
            'recorder_lost': run.get('recording_lost'),
            'bag_counts': {t: v['count'] for t, v in bag_info(bag).items()}, 'duration': duration}


def _topic_types(specs) -> dict:
    kinds = {'pose': 'geometry_msgs/msg/Pose2D', 'odom': 'nav_msgs/msg/Odometry',
             'cmd_vel': 'geometry_msgs/msg/Twist', 'reference': 'geometry_msgs/msg/TwistStamped',
             'formation/error': 'geometry_msgs/msg/Vector3Stamped', 'cmd_vel_out': 'geometry_msgs/msg/TwistStamped',
             'formation/sliding': 'geometry_msgs/msg/Vector3Stamped',
             'observer/disturbance': 'geometry_msgs/msg/Vector3Stamped',
             'observer/parent_velocity': 'geometry_msgs/msg/TwistStamped'}
    out = {'/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray'}
    for s in specs:
        for t in s.publishes:
            rel = t.split('/', 2)[2] if t.count('/') >= 2 else t
            if rel in kinds:
                out[t] = kinds[rel]
    return out


def _sample_cpu(orchestrator_pid: int, after: float, out: dict) -> None:
    """CPU seconds of each node process between 'ready' and `after` s later (start-up excluded)."""
    def sample():
        return dict(filter(None, (cpu_seconds(pid) for pid in children_of(orchestrator_pid))))
    before, t0 = sample(), time.monotonic()
    time.sleep(max(0.0, after))
    end, dt = sample(), time.monotonic() - t0
    out['_window_s'] = dt
    for fqn, s in end.items():
        out[fqn] = s - before.get(fqn, 0.0)


def report(r: dict) -> None:
    print(f"\n=== V formation, {r['feedback']} feedback, {r['duration']:g} s: exit code {r['rc']} ===")
    if r['rc'] != 0:
        print(r['output'])
    print(f"(a) command -> all nodes matched: {r['ready_external_s']:.2f} s (bench clock, Popen to 'ready:'); "
          f"orchestrator says {r['ready_internal_s']:.2f} s since its process start "
          f"({r['ready_orchestrator_s']:.2f} s after its run() began)")
    print('(b) latency, over all control updates of the run:')
    allp, alla, allt, alls = [], [], [], []
    for name, res in r['latency'].items():
        allp += res['pose_to_publish']
        alla += res['publish_to_applied']
        allt += res['transit']
        alls += res['to_applied']
        print(f"    {name}: pose published -> applied {fmt_ms(res['publish_to_applied'])}; unmatched {res['unmatched']}")
    print(f'    all  pose published -> cmd_vel published  {fmt_ms(allp)}')
    print(f'    all  cmd_vel published -> applied         {fmt_ms(allt)}')
    print(f'    all  pose published -> applied in the sim {fmt_ms(alla)}')
    print(f'    all  sample instant t_k -> applied        {fmt_ms(alls)}  (+ the sim\'s wait from t_k to publishing)')
    rtt = np.array(r['rtt'])
    print(f'    bare rclpy ping-pong (2 processes, same run): RTT {fmt_ms(rtt)}')
    if len(alla) and len(rtt):
        ratio = pct(alla, 50) / pct(rtt, 50)
        print(f'    median pose published -> applied / median bare RTT = {ratio:.2f} (target <= 2): '
              f"{'met' if ratio <= 2.0 else 'NOT met'}")
    print('(c) messages lost on the way to the bag (source timestamps in [t0 + 0.5 s, t_end - 0.5 s]):')
    lost = [(t, a, b) for t, a, b in r['loss_rows'] if a is not None and a != b]
    total_bag = sum(b for _, _, b in r['loss_rows'])
    total_obs = sum(a for _, a, _ in r['loss_rows'] if a is not None)
    print(f'    {len(r["loss_rows"])} topics; bag {total_bag} messages, independent subscriber {total_obs}; '
          f'topics where they differ: {len(lost)}')
    for t, a, b in lost[:10]:
        print(f'      {t}: subscriber {a}, bag {b} (bag - subscriber = {b - a:+d})')
    print(f"    sibling check (same-tick topics): {'all equal' if not r['siblings'] else r['siblings']}")
    print(f"    reported lost to the recorder by DDS (message_lost events, whole run): {r['recorder_lost']}")
    cpu = dict(r['cpu'])
    window = cpu.pop('_window_s', None)
    if cpu and window:
        total = sum(cpu.values())
        print(f"CPU of the node processes while running ({window:.1f} s window after 'ready', start-up excluded): "
              f"{100 * total / window:.0f} % of one core in all (the machine has {os.cpu_count()})")
        for fqn, s in sorted(cpu.items(), key=lambda kv: -kv[1]):
            print(f'      {fqn:<20} {100 * s / window:5.1f} %')


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--feedback', choices=['state', 'output', 'both'], default='state')
    p.add_argument('--duration', type=float, default=6.0)
    p.add_argument('--out', default='out/bench_stack')
    p.add_argument('--no-count', action='store_true', help='no independent counting subscriber (less load)')
    p.add_argument('--pong', action='store_true', help=argparse.SUPPRESS)
    p.add_argument('--ping', metavar='OUT', help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.pong:
        pong_main()
        return 0
    if args.ping:
        ping_main(args.ping)
        return 0
    modes = ['state', 'output'] if args.feedback == 'both' else [args.feedback]
    root = Path(args.out)
    if any((root / fb).exists() for fb in modes):      # an earlier benchmark: keep it, write beside it
        fresh = claim_fresh(root, 'bench', 'bench_stack.py', what='--out')
        fresh.finish()
        root = fresh.path
    print(f'runs in {root}')
    rc = 0
    for fb in modes:
        r = bench(fb, args.duration, root / fb, not args.no_count)
        report(r)
        rc |= r['rc']
    return rc


if __name__ == '__main__':
    sys.exit(main())
