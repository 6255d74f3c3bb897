"""Benchmark of lockstep simulation time (`nmr-formation run --clock lockstep`): real-time factor and cost.

    PYTHONPATH=. .venv/bin/python bench/bench_lockstep.py [--duration 30] [--compose node robot fleet]
        [--fleets 5 10 20] [--fleet-duration 10] [--fleet-compose robot]

Part 1, the paper's V formation (config/v_formation_paper.yaml: 5 robots, 100 Hz control, 1 ms plant step),
recorded, state and output feedback (extended HGO, eps 0.01 s), for each process layout (`--compose`):
the time to ready, the wall time from ready to the end of the last sample, the real-time factor (sim s per
wall s, start to last sample, run.json), whether the recording equals the headless reference
(`nmr_formation.equality`, max |diff| over poses, commands, errors), the CPU per sample of every process
(from /proc over the run), and, measured during the same run, a bare rclpy round trip (two extra processes,
std_msgs/Header ping-pong at 50 Hz on the EventsExecutor: the cost of one DDS hop there and back under the
same load).  Targets (issue): SF >= 2x (<= 15 s from ready to the end), OF >= 1.5x (<= 20 s).

Part 2, generated V formations of 5, 10 and 20 robots (leader plus two branches, state feedback): the
real-time factor for `--fleet-duration` s of simulation time.

Wall-clock figures depend on the machine's load: the load average is printed with every figure.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from nmr_formation.outdir import claim_fresh  # noqa: E402

PAPER = ROOT / 'config' / 'v_formation_paper.yaml'
FLEET_FILE = ROOT / 'config' / 'v_formation.yaml'     # its limits keep the generated fleets' loops bounded
PING_RATE = 50.0


def loadavg() -> str:
    return open('/proc/loadavg').read().split()[0]


# -- bare round trip -----------------------------------------------------------------------------------

def pong_main() -> None:
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import QoSProfile
    from std_msgs.msg import Header
    rclpy.init()
    node = rclpy.create_node('bench_pong')
    pub = node.create_publisher(Header, '/bench/pong', QoSProfile(depth=10))
    node.create_subscription(Header, '/bench/ping', pub.publish, QoSProfile(depth=10))
    ex = EventsExecutor()
    ex.add_node(node)
    try:
        while rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
    except KeyboardInterrupt:
        pass


def ping_main(out_path: str) -> None:
    import rclpy
    from rclpy.experimental import EventsExecutor
    from rclpy.qos import QoSProfile
    from std_msgs.msg import Header
    rclpy.init()
    node = rclpy.create_node('bench_ping')
    rtts = []
    pub = node.create_publisher(Header, '/bench/ping', QoSProfile(depth=10))

    def on_pong(msg):
        sent = msg.stamp.sec * 1_000_000_000 + msg.stamp.nanosec
        rtts.append((time.monotonic_ns() - sent) * 1e-9)
    node.create_subscription(Header, '/bench/pong', on_pong, QoSProfile(depth=10))
    ex = EventsExecutor()
    ex.add_node(node)
    next_t = time.monotonic()
    try:
        while rclpy.ok():
            ex.spin_once(timeout_sec=0.005)
            if time.monotonic() >= next_t:
                next_t += 1.0 / PING_RATE
                m = Header()
                m.stamp.sec, m.stamp.nanosec = divmod(time.monotonic_ns(), 1_000_000_000)
                pub.publish(m)
    except KeyboardInterrupt:
        pass
    finally:
        Path(out_path).write_text(json.dumps(rtts))


# -- one run -------------------------------------------------------------------------------------------

def _children(pid: int) -> dict:
    tck = os.sysconf('SC_CLK_TCK')
    out = {}
    for p in os.listdir('/proc'):
        if not p.isdigit():
            continue
        try:
            st = open(f'/proc/{p}/stat').read()
            cmd = open(f'/proc/{p}/cmdline').read().split('\0')
        except OSError:
            continue
        f = st.rsplit(')', 1)[1].split()
        if int(f[1]) != pid:
            continue
        mod = next((c for c in cmd if c.startswith('nmr_formation.nodes')), '?').split('.')[-1]
        ns = next((c.split('=', 1)[1] for c in cmd if c.startswith('__ns:=')), '/')
        if mod == 'compose':
            members = json.loads(cmd[cmd.index('nmr_formation.nodes.compose') + 1])
            ns = ','.join(sorted({next(a.split('=', 1)[1] for a in m['args'] if a.startswith('__ns:='))
                                  for m in members}))
        out[p] = (f"{mod} {ns if ns != '/' else ''}".strip(), (int(f[11]) + int(f[12])) / tck)
    return out


def run_once(scenario: Path, out: Path, feedback: str, duration: float, compose: str, bare: bool = True,
             env_extra=None) -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get('PYTHONPATH', '')]))
    env.pop('ROS_DOMAIN_ID', None)
    env.update(env_extra or {})
    work = out.parent / f'{out.name}.bench'          # the run's own OUT must be new (nmr_formation.outdir)
    work.mkdir(parents=True, exist_ok=True)
    log = open(work / 'bench.log', 'w')
    proc = subprocess.Popen([sys.executable, '-m', 'nmr_formation.cli', 'run', str(scenario), '--clock', 'lockstep',
                             '--feedback', feedback, '--duration', str(duration), '--compose', compose,
                             '--out', str(out), '--no-progress'], cwd=ROOT, env=env, stdout=log,
                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    ping = pong = None
    at_ready = at_end = None
    seen = {}
    loads = []
    try:
        while proc.poll() is None:
            text = (work / 'bench.log').read_text()
            kids = _children(proc.pid)
            if 'ready:' in text and at_ready is None:
                at_ready = kids
                domain = next(ln.split('=')[1] for ln in text.splitlines() if ln.startswith('ROS_DOMAIN_ID='))
                if bare:
                    benv = dict(env, ROS_DOMAIN_ID=domain, ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                                FASTRTPS_DEFAULT_PROFILES_FILE=str(ROOT / 'nmr_formation' / 'fastdds_loopback.xml'))
                    pong = subprocess.Popen([sys.executable, __file__, '--pong'], env=benv)
                    ping = subprocess.Popen([sys.executable, __file__, '--ping', str(work / 'rtt.json')], env=benv)
            if at_ready is not None:
                loads.append(float(loadavg()))
            if 'real-time factor' in text or 'FAILED' in text:
                break
            for pid, (name, c) in kids.items():     # a process keeps its first name (a zombie has no cmdline)
                seen[pid] = (seen[pid][0] if pid in seen else name, c)
            time.sleep(0.1)
        at_end = seen
        proc.wait(timeout=120)
    finally:
        for p in (ping, pong):
            if p is not None:
                p.send_signal(2)
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()
        if proc.poll() is None:
            proc.kill()
    info = json.loads((out / 'run.json').read_text())
    steps = int(round(duration * 100)) + 1
    cpu = {}
    for pid, (name, c) in (at_end or {}).items():
        c0 = (at_ready or {}).get(pid, (name, 0.0))[1]
        cpu[name] = cpu.get(name, 0.0) + (c - c0)
    rtt = json.loads((work / 'rtt.json').read_text()) if (work / 'rtt.json').exists() else []
    rtt = sorted(rtt)
    return {'ok': info.get('ok'), 'ready_s': info.get('ready_s'), 'wall_s': info.get('wall_s'),
            'rtf': info.get('real_time_factor'), 'cpu_ms_per_step': {k: 1e3 * v / steps for k, v in cpu.items()},
            'rtt_ms': 1e3 * rtt[len(rtt) // 2] if rtt else None,
            'rtt_p90_ms': 1e3 * rtt[int(len(rtt) * 0.9)] if rtt else None, 'load': max(loads) if loads else None,
            'bag': str(out / scenario.stem), 'log': (work / 'bench.log').read_text()}


def equality(bag: str, scenario: Path, feedback: str, duration: float) -> float:
    from nmr_formation.equality import compare_with_reference
    from nmr_formation.scenario import load_scenario
    scn = load_scenario(scenario).with_overrides(feedback=feedback, duration=duration, clock='lockstep')
    got = compare_with_reference(bag, scn)
    return math.inf if got['missing'] else max(got['pose'], got['command'], got['error'])


# -- generated fleets ------------------------------------------------------------------------------------

def fleet_yaml(n: int, path: Path) -> Path:
    """A V of n robots: leader, then two branches (bearing 240 deg right-rear, 120 deg left-rear), each
    follower 1 m behind its parent, started 0.3 m off its place; the paper's leader and gains, the fleet
    file's limits (without them the 20-robot chain diverges in the headless reference at 0.5 s, and `run`
    refuses it before the start)."""
    raw = yaml.safe_load(PAPER.read_text())
    raw['limits'] = yaml.safe_load(FLEET_FILE.read_text())['limits']
    lead = raw['leader']
    x0, y0, th = lead['pose'][0], lead['pose'][1], math.radians(lead['pose'][2])
    pos = {'leader': (x0, y0)}
    followers = []
    for i in range(1, n):
        parent = 'leader' if i <= 2 else f'f{i - 2}'
        bearing = 240.0 if i % 2 else 120.0
        px, py = pos[parent]
        a = th + math.radians(bearing)
        x = px + math.cos(a) - 0.6 * math.cos(th) + 0.3 * math.cos(1.7 * i)
        y = py + math.sin(a) - 0.6 * math.sin(th) + 0.3 * math.sin(1.7 * i)
        pos[f'f{i}'] = (x + 0.6 * math.cos(th), y + 0.6 * math.sin(th))
        followers.append({'name': f'f{i}', 'parent': parent, 'separation': 1.0, 'bearing': bearing,
                          'pose': [round(x, 4), round(y, 4), lead['pose'][2]]})
    raw['followers'] = followers
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--duration', type=float, default=30.0)
    ap.add_argument('--compose', nargs='+', default=['node', 'robot', 'fleet'])
    ap.add_argument('--feedback', nargs='*', default=['state', 'output'], help='part 1 modes (none: skip it)')
    ap.add_argument('--fleets', type=int, nargs='*', default=[5, 10, 20])
    ap.add_argument('--fleet-duration', type=float, default=10.0)
    ap.add_argument('--fleet-compose', nargs='+', default=['robot'])
    ap.add_argument('--out', default=str(ROOT / 'out' / 'bench_lockstep'))
    ap.add_argument('--ping', help=argparse.SUPPRESS)
    ap.add_argument('--pong', action='store_true', help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.pong:
        return pong_main()
    if args.ping:
        return ping_main(args.ping)
    fresh = claim_fresh(args.out, 'bench', 'bench_lockstep.py')    # an earlier benchmark stays as it is
    fresh.finish()
    out = fresh.path
    print(f'runs in {out}')
    if args.feedback:
        print(f'Part 1: {PAPER.name}, {args.duration:g} s of simulation time, recorded (load average now '
              f'{loadavg()})')
    print(f"{'feedback':<8} {'compose':<7} {'ready s':>7} {'wall s':>7} {'RTF':>5} {'target':>7} {'max|diff|':>9} "
          f"{'bare RTT ms':>12} {'load':>5}  CPU ms/sample (top 4)")
    for feedback in args.feedback:
        target = 2.0 if feedback == 'state' else 1.5
        for compose in args.compose:
            r = run_once(PAPER, out / f'paper_{feedback}_{compose}', feedback, args.duration, compose)
            if not r['ok'] or r['rtf'] is None:
                print(f'{feedback:<8} {compose:<7} FAILED; log tail:\n' + r['log'][-1500:])
                continue
            diff = equality(r['bag'], PAPER, feedback, args.duration)
            top = sorted(r['cpu_ms_per_step'].items(), key=lambda kv: -kv[1])
            total = sum(v for _, v in top)
            tops = ', '.join(f'{k} {v:.2f}' for k, v in top[:4])
            rtt = f"{r['rtt_ms']:.2f}/{r['rtt_p90_ms']:.2f}" if r['rtt_ms'] is not None else 'n/a'
            print(f"{feedback:<8} {compose:<7} {r['ready_s']:7.2f} {r['wall_s']:7.2f} {r['rtf']:5.2f} "
                  f"{'>= ' + format(target, 'g'):>7} {diff:9.1e} {rtt:>12} {r['load']:5.2f}  "
                  f"total {total:.2f}: {tops}")
    if args.fleets:
        print(f'\nPart 2: generated V formations, state feedback, {args.fleet_duration:g} s, recorded')
        print(f"{'robots':>6} {'compose':<7} {'processes':>9} {'RTF':>5} {'wall s':>7} {'max|diff|':>9} {'load':>5}")
        for n in args.fleets:
            scn_path = fleet_yaml(n, out.parent / f'bench_fleet_{n}.yaml' if out.parent.exists() else
                                  Path(f'/tmp/bench_fleet_{n}.yaml'))
            for compose in args.fleet_compose:
                r = run_once(scn_path, out / f'fleet_{n}_{compose}', 'state', args.fleet_duration, compose,
                             bare=False)
                if not r['ok'] or r['rtf'] is None:
                    print(f'{n:6d} {compose:<7} FAILED; log tail:\n' + r['log'][-1500:])
                    continue
                diff = equality(r['bag'], scn_path, 'state', args.fleet_duration)
                nproc = len(r['cpu_ms_per_step'])
                print(f"{n:6d} {compose:<7} {nproc:9d} {r['rtf']:5.2f} {r['wall_s']:7.2f} {diff:9.1e} "
                      f"{r['load']:5.2f}")


if __name__ == '__main__':
    main()
