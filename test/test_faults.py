"""Faults and bad input (issue "Faults and bad input", items 2-5), on the V formation of config/v_formation.yaml.

* item 2, bad runtime data (harness, state feedback, `bad_data`): non-finite parent poses (/f1/odom, f3's
  parent) are ignored and counted; a silent parent (its sim SIGSTOPped) makes the child's controller command
  v = w = 0 past parent_timeout, and it resumes when the parent is back; a sim without cmd_vel (its
  controller SIGSTOPped) stops its robot; /diagnostics is in the bag with the rest.
* item 3, process faults: SIGKILL of a leaf's controller and of a parent's sim (harness, state feedback,
  `state_faults`), of an observer (harness, output feedback, `observer_fault`), judged on the recording;
  and through `nmr-formation run`: the orchestrator names the dead node, finalizes the bag and exits 1;
  with `--respawn` the node comes back and its robot rejoins.
* item 4, orchestrator faults: SIGINT / SIGTERM / SIGKILL to `nmr-formation run`.
* item 5, isolation: two `nmr-formation run` at once.

Scenario: config/v_formation.yaml (the fleet's V formation) with twice its actuator limits (FAULT_LIMITS:
|v| <= 3 m/s, |w| <= 6 rad/s, so that a robot stopped for seconds by a fault catches up within the run; at
1.5 m/s it closes only 0.5 m/s on a slot moving at ~1 m/s), short durations and the followers starting
*in their formation slots* (their desired pose w.r.t. their parent's
initial pose, e(0) = 0): these tests are about faults, so they start from a settled formation (the
limited transient takes 4-6 s); every fault comes after FAULT_AT s.

Every node must exit 0 at the launch-order shutdown: the two rclpy shutdown races first seen here (a
RuntimeError from take_message in a node, a KeyboardInterrupt inside the recorder's close()) are handled in
nodes/common.py and nodes/recorder.py.

Timing: watchdog deadlines are checked on the recording's node clock (odom header stamps; the recorder's
log times for the unstamped cmd_vel) against the wall-clock instant of the fault (the same clock, no
use_sim_time): a robot that depends on a SIGKILLed node must stop within STOP_WITHIN = 0.5 s of the kill;
the SIGSTOP cases allow SLACK s beyond the timeout.  A robot "stops" at the stamp of the `cmd_vel_out`
from which on its sim applies v = w = 0 for good, and its odometry then shows v = w = 0 (its position
then moves only by the paper's slip disturbance, <= 1.1 cm/s, which acts on stopped robots too).  Each
measured stop delay is printed (`pytest -s -k "dead or respawn" test/test_faults.py` shows them).
"Keeps formation" is judged like test_stack.py: p90 of |e| < 1 cm and median < 5 mm (not the maximum:
a 20 ms stall of any process is a 2 cm transient at 1 m/s), `launch_harness.FORMATION_BAND`; in an
interval in which the machine starved the run (the leader's recorded odometry, which no fault here touches,
below KEEP_UP of its rate) in the wider STARVED_BAND.  Likewise a stop deadline gets STARVED_SLACK more
when the run was starved in the second before the fault: every watchdog timer then fires late.
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from launch_harness import FORMATION_BAND, KEEP_UP, STARVED_BAND, launched
from nmr_formation.bag import bag_info, read_bag
from nmr_formation.core.formation import Geometry, offset_point_error
from nmr_formation.launch_plan import bag_path
from nmr_formation.processes import pid_alive
from nmr_formation.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]
BASE = ROOT / 'config' / 'v_formation.yaml'
FAULT_LIMITS = {'v_max': 3.0, 'w_max': 6.0}   # twice the fleet file's: a robot stopped for seconds catches up
FAULT_AT = 3.0               # s of scenario time before the first fault (the formation has settled)
SLACK = 0.75                 # s beyond a watchdog timeout for the stop to show (SIGSTOP cases; a stall of the
                             # domain, which SIGSTOP can cause, delays the zero commands the recorder sees)
STOP_WITHIN = 0.5            # s: robots that depend on a SIGKILLed node stop within this (the figure)
STARVED_SLACK = 0.5          # s more for a stop in a starved run: its timers fire late (module doc)
SLIP = 0.02                  # m/s: a stopped follower still drifts with the paper's slip disturbance (<= 0.011)
CLI_TIMEOUT = 240.0          # s of wall time for one `nmr-formation run`
OK, WARN, ERROR = 0, 1, 2


# -- scenarios ------------------------------------------------------------------------------------------------

def v_formation(rename: dict | None = None) -> dict:
    """config/v_formation.yaml with every follower starting in its formation slot (e(0) = 0); robots renamed."""
    raw = yaml.safe_load(BASE.read_text())
    raw['limits'] = dict(FAULT_LIMITS)
    offset = float(raw['controller']['offset'])
    poses = {raw['leader']['name']: [float(v) for v in raw['leader']['pose']]}      # degrees
    for f in raw['followers']:                                                       # parents first
        xi, yi, thi = poses[f['parent']]
        a, th = math.radians(thi + f['bearing']), math.radians(thi)
        x = xi + f['separation'] * math.cos(a) - offset * math.cos(th)
        y = yi + f['separation'] * math.sin(a) - offset * math.sin(th)
        poses[f['name']] = [round(x, 6), round(y, 6), thi]
        f['pose'] = poses[f['name']]
        err = offset_point_error((x, y, th), (xi, yi, th), Geometry(f['separation'], math.radians(f['bearing']),
                                                                    offset))
        assert math.hypot(err[0], err[1]) < 1e-5
    if rename:
        raw['leader']['name'] = rename[raw['leader']['name']]
        for f in raw['followers']:
            f['name'], f['parent'] = rename[f['name']], rename[f['parent']]
    return raw


def write_scenario(directory: Path, raw: dict, stem: str = 'v_formation') -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f'{stem}.yaml'
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


# -- processes ---------------------------------------------------------------------------------------------

def _read(path: str) -> bytes:
    try:
        with open(path, 'rb') as fh:
            return fh.read()
    except OSError:
        return b''


def cmdline_of(pid: int) -> list[str]:
    return [a.decode(errors='replace') for a in _read(f'/proc/{pid}/cmdline').split(b'\0') if a]


def children_of(pid: int) -> list[int]:
    out = []
    for entry in os.listdir('/proc'):
        if entry.isdigit():
            stat = _read(f'/proc/{entry}/stat').decode(errors='replace')
            try:
                if int(stat.rsplit(')', 1)[1].split()[1]) == pid:
                    out.append(int(entry))
            except (IndexError, ValueError):
                pass
    return out


def node_pid(orchestrator_pid: int, namespace: str, name: str) -> int:
    """PID of the node process `<namespace>/<name>` started by the orchestrator (from /proc/*/cmdline)."""
    want = {f'__ns:={namespace}', f'__node:={name}'}
    found = [p for p in children_of(orchestrator_pid) if want <= set(cmdline_of(p)) and pid_alive(p)]
    assert len(found) == 1, f'{namespace}/{name}: processes {found} among the children of {orchestrator_pid}'
    return found[0]


def _boot_time_of(pid: int) -> float | None:
    """Start of a process in s since boot (CLOCK_BOOTTIME), from /proc/<pid>/stat."""
    try:
        ticks = int(_read(f'/proc/{pid}/stat').decode(errors='replace').rsplit(')', 1)[1].split()[19])
    except (IndexError, ValueError):
        return None
    return ticks / os.sysconf('SC_CLK_TCK')


def boot_now() -> float:
    return time.clock_gettime(time.CLOCK_BOOTTIME)


def run_processes(out_dir, domain_id: int | None = None, window: tuple | None = None) -> list[int]:
    """Live processes of one run (/proc scan, this process excluded): its out dir on the command line (every
    node has its params file there), or its ROS_DOMAIN_ID in the environment with an nmr_formation command
    line, started within `window` (boot-clock s, the run's lifetime: afterwards the id may be someone else's)."""
    out_dir = str(out_dir)
    marker = f'ROS_DOMAIN_ID={domain_id}'.encode() if domain_id is not None else None
    found = []
    for entry in os.listdir('/proc'):
        if not entry.isdigit() or int(entry) == os.getpid() or not pid_alive(int(entry)):
            continue
        cmd = ' '.join(cmdline_of(int(entry)))
        if out_dir in cmd:
            found.append(int(entry))
        elif marker is not None and window is not None and 'nmr_formation' in cmd and \
                marker in _read(f'/proc/{entry}/environ').split(b'\0'):
            started = _boot_time_of(int(entry))
            if started is not None and window[0] - 1.0 <= started <= window[1] + 1.0:
                found.append(int(entry))
    return found


def wait_gone(out_dir, domain_id=None, timeout: float = 10.0, window: tuple | None = None) -> list[int]:
    deadline = time.monotonic() + timeout
    while True:
        left = run_processes(out_dir, domain_id, window)
        if not left or time.monotonic() > deadline:
            return left
        time.sleep(0.2)


class CliRun:
    """`nmr-formation run` in a subprocess (stdout and stderr merged), its lines collected by a thread."""

    def __init__(self, scenario: Path, out: Path, duration: float, *args):
        env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get('PYTHONPATH', '')]))
        env.pop('ROS_DOMAIN_ID', None)          # the orchestrator picks a free one
        self.out = out
        self.started_at, self.ended_at = boot_now(), None
        self.scenario = load_scenario(scenario)
        self.bag = bag_path(self.scenario, out)        # the bag directory
        self.proc = subprocess.Popen(
            [sys.executable, '-m', 'nmr_formation.cli', 'run', str(scenario), '--duration', str(duration),
             '--out', str(out), '--no-progress', *args],
            cwd=ROOT, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True)
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self):
        for line in self.proc.stdout:
            with self._cond:
                self.lines.append(line.rstrip('\n'))
                self._cond.notify_all()
        with self._cond:
            self.lines.append(None)          # EOF marker
            self._cond.notify_all()

    @property
    def text(self) -> str:
        with self._cond:
            return '\n'.join(ln for ln in self.lines if ln is not None)

    def wait_line(self, prefix: str, timeout: float = 120.0) -> str:
        def find():
            return next((ln for ln in self.lines if ln is not None and prefix in ln), None) \
                or (None in self.lines and 'EOF')
        with self._cond:
            self._cond.wait_for(find, timeout)
            hit = find()
        if not hit or hit == 'EOF':
            raise AssertionError(f'no line with {prefix!r} within {timeout:g} s:\n{self.text}')
        return hit

    @property
    def domain_id(self) -> int:
        return int(self.wait_line('ROS_DOMAIN_ID=', 60.0).split('=', 1)[1])

    def wait(self, timeout: float = CLI_TIMEOUT) -> int:
        rc = self.proc.wait(timeout)
        self.ended_at = boot_now()
        self._thread.join(10.0)
        return rc

    @property
    def lifetime(self) -> tuple:
        """(start, end) of the orchestrator process on the boot clock (end: now while it runs)."""
        return self.started_at, self.ended_at if self.ended_at is not None else boot_now()

    def close(self) -> None:
        """Make sure nothing of the run is left, whatever the test did (the processes are ours)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(60.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for pid in wait_gone(self.out, timeout=20.0):           # only what has our out dir on its command line
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)


def run_json(out: Path) -> dict:
    return json.loads((out / 'run.json').read_text())


def key_of(fqn: str) -> str:
    """'/f3/controller' -> 'f3_controller' (the log file stem), '/recorder' -> 'recorder'."""
    return fqn.strip('/').replace('/', '_')


# -- recordings -------------------------------------------------------------------------------------------

def ns_of(stamp) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


class Recording:
    """The messages of a bag, by topic, deserialized once."""

    def __init__(self, bag):
        self.bag = Path(bag)
        self.info = bag_info(bag)
        self.topics: dict[str, list] = {}
        for m in read_bag(bag):
            self.topics.setdefault(m.topic, []).append(m)
        start = self.topics.get('/formation/start')
        self.start_ns = ns_of(start[0].msg.stamp) if start else None

    def t(self, ns: int) -> float:
        """Scenario time of a node-clock instant."""
        return (ns - self.start_ns) * 1e-9

    def odom(self, robot: str) -> list[tuple]:
        """(stamp ns, v, w, x, y) of /<robot>/odom."""
        return [(ns_of(m.msg.header.stamp), m.msg.twist.twist.linear.x, m.msg.twist.twist.angular.z,
                 m.msg.pose.pose.position.x, m.msg.pose.pose.position.y)
                for m in self.topics.get(f'/{robot}/odom', [])]

    def applied(self, robot: str) -> list[tuple]:
        """(stamp ns, v, w) of /<robot>/cmd_vel_out: the command the sim applied, stamped when it did."""
        return [(ns_of(m.msg.header.stamp), m.msg.twist.linear.x, m.msg.twist.angular.z)
                for m in self.topics.get(f'/{robot}/cmd_vel_out', [])]

    def cmds(self, robot: str) -> list[tuple]:
        """(log time ns, v, w) of /<robot>/cmd_vel (unstamped: the recorder's reception time)."""
        return [(m.log_time_ns, m.msg.linear.x, m.msg.angular.z) for m in self.topics.get(f'/{robot}/cmd_vel', [])]

    def errors(self, robot: str, a_ns: int, b_ns: int) -> list[float]:
        """|e| of /<robot>/formation/error stamped in [a, b], sorted."""
        return sorted(math.hypot(m.msg.vector.x, m.msg.vector.y)
                      for m in self.topics.get(f'/{robot}/formation/error', [])
                      if a_ns <= ns_of(m.msg.header.stamp) <= b_ns)

    def statuses(self, name: str | None = None) -> list[tuple]:
        """(stamp ns, DiagnosticStatus, values dict) from /diagnostics, for one node or all."""
        out = []
        for m in self.topics.get('/diagnostics', []):
            for st in m.msg.status:
                if name is None or st.name == name:
                    out.append((ns_of(m.msg.header.stamp), st, {kv.key: kv.value for kv in st.values}))
        return out


def leader_odom(rec: Recording, a_ns: int, b_ns: int) -> int:
    """The leader's odometry samples stamped in [a, b]: no fault here touches the leader's sim, so fewer
    than KEEP_UP of its 100 Hz mean the machine starved the run (launch_harness.starved)."""
    return sum(1 for m in rec.topics.get('/leader/odom', []) if a_ns <= ns_of(m.msg.header.stamp) <= b_ns)


def starved_around(rec: Recording, fault_ns: int) -> bool:
    """The machine starved the run in the second before `fault_ns` (leader_odom; before the fault, as one
    fault, the fleet:2 worker's, takes the leader's sim with it)."""
    return leader_odom(rec, fault_ns - 1_000_000_000, fault_ns) < KEEP_UP * 100 * 1.0


def keeps_formation(rec: Recording, robots, a_ns: int, b_ns: int) -> list[str]:
    """Problems (empty = fine) of the followers' errors in [a, b] against FORMATION_BAND (STARVED_BAND when
    the leader's odometry shows that the machine starved the run in [a, b]: module doc)."""
    problems = []
    odom = leader_odom(rec, a_ns, b_ns)
    starved = odom < KEEP_UP * 100 * (b_ns - a_ns) * 1e-9
    err_p90, err_median = STARVED_BAND if starved else FORMATION_BAND
    for r in robots:
        err = rec.errors(r, a_ns, b_ns)
        expected = 0.25 * 100 * (b_ns - a_ns) * 1e-9         # > 25 % of the 100 Hz control rate
        if len(err) < expected:
            problems.append(f'{r}: {len(err)} error messages in [{rec.t(a_ns):.2f}, {rec.t(b_ns):.2f}] s')
            continue
        p90, median = err[int(0.9 * (len(err) - 1))], err[len(err) // 2]
        if not (p90 < err_p90 and median < err_median):
            problems.append(f'{r}: |e| median {median:.4f} m, p90 {p90:.4f} m, max {err[-1]:.4f} m '
                            f'in [{rec.t(a_ns):.2f}, {rec.t(b_ns):.2f}] s'
                            + (f' (starved: {odom} leader odom, judged in {STARVED_BAND})' if starved else ''))
    return problems


def _still(sample) -> bool:
    return sample[1] == 0.0 and sample[2] == 0.0


def stops_after(rec: 'Recording', robot: str, fault_ns: int, deadline_s: float, until_ns: int | None = None,
                what: str = '') -> int:
    """A robot that moved in the 2 s before the fault stands still within deadline_s of it, for good.

    The instant it stopped is the stamp of the sim's `cmd_vel_out` from which on every applied command (up
    to until_ns) is v = w = 0: the plant's own record, which holds even when the sim process was held up
    and published no odometry meanwhile (the sim integrates the interval afterwards, with the watchdog's
    stop at its deadline).  Every odometry sample from a period after that instant has v = w = 0 and a
    position that changes only by the slip drift.  Returns the stop instant.

    On the loaded machine a robot may also be stopped now and then by its own watchdogs before the fault;
    what counts is the last time it moved.
    """
    series, applied = rec.odom(robot), rec.applied(robot)
    before = [x for x in series if fault_ns - 2_000_000_000 <= x[0] <= fault_ns]
    assert any(not _still(x) for x in before), f'{what}: not moving in the 2 s before the fault'
    after = [a for a in applied if a[0] > fault_ns and (until_ns is None or a[0] <= until_ns)]
    moving = [i for i, a in enumerate(after) if not _still(a)]
    rest = after[moving[-1] + 1:] if moving else after
    assert rest, f'{what}: no v = w = 0 applied after the fault ({len(after)} applied commands)'
    stop_ns = rest[0][0]
    delay = (stop_ns - fault_ns) * 1e-9
    if starved_around(rec, fault_ns):
        deadline_s += STARVED_SLACK
        what += ' (starved run: the leader\'s odometry below KEEP_UP of its rate before the fault)'
    print(f'[stop delay] {what}: stopped {delay:.3f} s after the fault (allowed {deadline_s:g} s)')
    assert delay <= deadline_s, f'{what}: stopped for good {delay:.3f} s after the fault, allowed {deadline_s:g} s'
    still = [x for x in series if x[0] > stop_ns + 10_000_000 and (until_ns is None or x[0] <= until_ns)]
    assert len(still) >= 20, f'{what}: {len(still)} odometry samples after the stop'
    assert all(_still(x) for x in still), f'{what}: odometry shows motion after the stop'
    first = still[0]
    drift = [x for x in still if math.hypot(x[3] - first[3], x[4] - first[4]) > SLIP * (x[0] - first[0]) * 1e-9 + 1e-3]
    assert not drift, f'{what}: moved while v = w = 0: {drift[:3]}'
    return stop_ns


def zero_cmds_after(cmds: list[tuple], fault_ns: int, deadline_s: float, until_ns: int | None = None,
                    what: str = '') -> int:
    """cmd_vel samples (log ns, v, w): v = w = 0 for good within deadline_s of the fault, still published."""
    after = [c for c in cmds if c[0] > fault_ns and (until_ns is None or c[0] <= until_ns)]
    assert all(math.isfinite(c[1]) and math.isfinite(c[2]) for c in after), f'{what}: non-finite cmd_vel'
    moving = [i for i, c in enumerate(after) if not _still(c)]
    rest = after[moving[-1] + 1:] if moving else after
    assert len(rest) >= 20, f'{what}: {len(rest)} zero commands after the fault ({len(after)} in all)'
    delay = (rest[0][0] - fault_ns) * 1e-9
    assert delay <= deadline_s, f'{what}: zero for good {delay:.3f} s after the fault, allowed {deadline_s:g} s'
    return rest[0][0]


# -- the harness runs (items 2 and 3) ----------------------------------------------------------------------

def _sleep_until(handle, t: float, timeout: float = 60.0) -> None:
    """Wait for scenario time t without the harness's check_alive (a killed node is expected here)."""
    deadline = time.monotonic() + timeout
    while handle.elapsed() < t:
        assert time.monotonic() < deadline, f'scenario time {t} s not reached within {timeout} s'
        time.sleep(0.02)


def _signal_node(handle, fqn: str, sig) -> int:
    """Send sig to a node's process; the wall-clock (= node clock) instant in ns."""
    pid = handle.stack.child(fqn).pid
    assert pid and pid_alive(pid), f'{fqn} is not running'
    now = time.time_ns()
    os.kill(pid, sig)
    return now


STALL_GAP_NS = 300_000_000     # a gap in the leader's odometry this long is no scheduling hiccup (those are < 0.1 s)


def _domain_stalled(rec, ev) -> bool:
    """True when the whole domain stalled after a fault: the *leader's* odometry, which no fault touches, has
    a gap of STALL_GAP_NS or more within the 3 s after one of the fault instants (the events that are
    instants; `nan_frozen` is a count).  The defect behind it (README "Faults"): Fast DDS's shared-memory
    transport, where a frozen or killed process can hold every participant up for about 1 s."""
    faults = [v for k, v in ev.items() if k != 'end' and isinstance(v, int) and v > 10**18]
    stamps = [x[0] for x in rec.odom('leader')]
    for t0 in faults:
        window = [t for t in stamps if t0 - STALL_GAP_NS <= t <= t0 + 3_000_000_000]
        if len(window) < 2 or max(b - a for a, b in zip(window, window[1:])) >= STALL_GAP_NS:
            return True
    return False


def _faulted(tmp_path_factory, name: str, feedback: str, script, attempts: int = 2, compose: str = 'node'):
    """Run the harness stack, call script(handle, events) while it runs; the recording and the rest after.

    The experiment is run once more (and the first attempt reported) when the domain-wide stall of
    `_domain_stalled` hid the behaviour under test; the assertions are unchanged."""
    for attempt in range(1, attempts + 1):
        out = tmp_path_factory.mktemp(name)
        ev = {}
        with launched({'name': 'v_formation', **v_formation()}, out, feedback=feedback, duration=30.0,
                      compose=compose) as h:
            script(h, ev)
            ev.setdefault('end', time.time_ns())
        (out / 'events.json').write_text(json.dumps(ev, indent=1))     # wall-clock ns, for a look afterwards
        rec = Recording(h.bag)
        if attempt == attempts or not _domain_stalled(rec, ev):
            break
        print(f'{name}: the whole domain stalled after the fault (known defect, see _domain_stalled); '
              f'recording in {out}; running the experiment again')
    return SimpleNamespace(handle=h, ev=ev, rec=rec, scn=h.scenario, leftover=h.leftover_pids())


def _statuses_between(rec, node, a_ns, b_ns):
    return [(st, v) for ns, st, v in rec.statuses(node) if a_ns <= ns <= b_ns]


def _exit_codes_ok(run, killed):
    codes = run.handle.exit_codes
    assert all(codes[n] == -signal.SIGKILL for n in killed), codes
    bad = {n: rc for n, rc in codes.items() if n not in killed and rc != 0}
    assert not run.leftover
    assert not bad, f'exit codes at the launch-order shutdown: {bad} (logs in {run.handle.out_dir / "logs"})'


# item 2: bad runtime data --------------------------------------------------------------------------------

NAN_BURST = 10               # non-finite parent odom messages, one per 50 ms


def _bad_data_script(h, ev):
    """State feedback, in scenario time (T = FAULT_AT):

    T .. T+0.5   NAN_BURST non-finite /f1/odom (f3's parent pose; f1's own odom) among the real ones
    T+2          SIGSTOP /f1/sim (f3's parent falls silent) and /f4/controller (f4's sim gets no cmd_vel);
                 non-finite /f1/odom at 20 Hz meanwhile
    T+3.2        SIGCONT both
    T+10         end (with |v| <= 1.5 m/s the frozen robots need a few s to catch up)
    """
    from nav_msgs.msg import Odometry

    from nmr_formation.interfaces import SENSOR_QOS
    with h.entity_lock:
        pub = h.node.create_publisher(Odometry, '/f1/odom', SENSOR_QOS)
    deadline = time.monotonic() + 30.0                 # f1's and f3's controllers and the recorder
    while pub.get_subscription_count() < 3 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert pub.get_subscription_count() >= 3, pub.get_subscription_count()

    def bad():
        msg = Odometry()
        msg.header.stamp = h.node.get_clock().now().to_msg()
        msg.header.frame_id = 'world'
        msg.pose.pose.position.x = math.nan
        msg.pose.pose.orientation.w = 1.0
        return msg
    _sleep_until(h, FAULT_AT)
    ev['nan_start'] = time.time_ns()
    for _ in range(NAN_BURST):
        pub.publish(bad())
        time.sleep(0.05)
    ev['nan_end'] = time.time_ns()
    _sleep_until(h, FAULT_AT + 2.0)
    paused = []
    try:
        for fqn in ('/f1/sim', '/f4/controller'):
            ev['freeze'] = _signal_node(h, fqn, signal.SIGSTOP)
            paused.append(fqn)
        n = 0
        while h.elapsed() < FAULT_AT + 3.2:
            pub.publish(bad())
            n += 1
            time.sleep(0.05)
        ev['nan_frozen'] = n
    finally:
        for fqn in paused:
            ev['thaw'] = _signal_node(h, fqn, signal.SIGCONT)
    _sleep_until(h, FAULT_AT + 10.0)
    ev['end'] = time.time_ns()
    with h.entity_lock:
        h.node.destroy_publisher(pub)


@pytest.fixture(scope='module')
def bad_data(tmp_path_factory):
    return _faulted(tmp_path_factory, 'bad_data', 'state', _bad_data_script)


def test_nonfinite_parent_pose_ignored_and_counted(bad_data):
    """f3's controller ignores the NaN parent poses (/f1/odom): keeps formation with finite commands, counts
    them in /diagnostics (rejected_nonfinite; WARN while they come).  f1's controller (own odom) too."""
    s = bad_data
    a, freeze = s.ev['nan_start'], s.ev['freeze']
    counts = {node: max((int(v['rejected_nonfinite']) for _, v in _statuses_between(s.rec, node, a, freeze)),
                        default=0) for node in ('/f3/controller', '/f1/controller')}
    # reliable, depth 10: a message may be lost to a full queue when a node stalls; not half of them
    assert all(NAN_BURST // 2 <= c <= NAN_BURST for c in counts.values()), \
        f'rejected_nonfinite after {NAN_BURST} sent: {counts}'
    # (the test's publisher is a second one on /f1/odom: the controllers also WARN about that, input guards)
    warned = [st for st, v in _statuses_between(s.rec, '/f3/controller', a, freeze)
              if st.level[0] == WARN and v['state'] == 'running' and 'non-finite' in st.message]
    assert warned and 'f1' in warned[0].message, \
        'no WARN diagnostics of /f3/controller for the NaN parent poses'
    assert all(math.isfinite(v) and math.isfinite(w) for _, v, w in s.rec.cmds('f3'))
    assert all(math.isfinite(o[3]) and math.isfinite(o[4]) for o in s.rec.odom('f3'))
    problems = keeps_formation(s.rec, ['f1', 'f3'], a, freeze)
    assert not problems, '; '.join(problems)


def test_silent_parent_zero_cmd_then_resume(bad_data):
    """/f1/sim stopped (SIGSTOP) while only NaN parent poses arrive: f3's controller commands v = w = 0 past
    parent_timeout (a NaN pose is not a fresh one) and resumes when f1's sim goes on."""
    s = bad_data
    freeze, thaw = s.ev['freeze'], s.ev['thaw']
    cmds = s.rec.cmds('f3')
    zero_cmds_after(cmds, freeze, s.scn.watchdog.parent_timeout + SLACK, until_ns=thaw, what='f3 cmd_vel')
    diag = _statuses_between(s.rec, '/f3/controller', freeze, thaw + 200_000_000)
    assert any(st.level[0] == ERROR and v['state'] == 'stopped' and '/f1/odom' in st.message for st, v in diag), \
        [(st.message, v) for st, v in diag]
    final = max(int(v['rejected_nonfinite']) for ns, st, v in s.rec.statuses('/f3/controller'))
    assert final >= NAN_BURST // 2 + s.ev['nan_frozen'] // 2, (final, s.ev)
    resumed = next((c for c in cmds if c[0] > thaw and not _still(c)), None)
    assert resumed is not None and (resumed[0] - thaw) * 1e-9 < 5.0, 'f3 controller did not resume'
    assert any(v['state'] == 'running' for ns, st, v in s.rec.statuses('/f3/controller') if ns > resumed[0])
    problems = keeps_formation(s.rec, ['f1', 'f3'], s.ev['end'] - 1_000_000_000, s.ev['end'])
    assert not problems, 'back in formation 6.8 s after the parent came back: ' + '; '.join(problems)


def test_sim_without_cmd_vel_stops_robot(bad_data):
    """/f4/controller stopped (SIGSTOP): f4's sim holds v = w = 0 from cmd_timeout on; moves on after."""
    s = bad_data
    freeze, thaw = s.ev['freeze'], s.ev['thaw']
    odom = s.rec.odom('f4')
    stops_after(s.rec, 'f4', freeze, s.scn.watchdog.cmd_timeout + SLACK, until_ns=thaw, what='f4 odom')
    assert any(v['state'] == 'cmd_timeout' and st.level[0] == WARN and 'cmd_vel' in st.message
               for st, v in _statuses_between(s.rec, '/f4/sim', freeze, thaw + 500_000_000))
    assert any(not _still(o) for o in odom if o[0] > thaw), 'f4 did not move again'
    problems = keeps_formation(s.rec, ['f4'], s.ev['end'] - 1_000_000_000, s.ev['end'])
    assert not problems, 'back in formation 6.8 s after its controller went on: ' + '; '.join(problems)


def test_diagnostics_recorded_with_the_rest(bad_data):
    """/diagnostics is in the bag with the rest: every node's status at ~1 Hz, its FQN, hardware_id = robot."""
    s = bad_data
    assert s.rec.info['/diagnostics']['count'] > 0 and '/f3/formation/error' in s.rec.info
    span = (s.ev['end'] - s.rec.start_ns) * 1e-9
    for spec in s.handle.specs:
        if spec.executable == 'recorder':
            continue
        got = [g for g in s.rec.statuses(spec.fqn) if g[0] >= s.rec.start_ns]
        assert len(got) >= 0.5 * span, (spec.fqn, len(got), span)
        assert {st.hardware_id for _, st, _ in got} == {spec.robot}, spec.fqn
        assert {'rejected_nonfinite', 'rejected_stale', 'timeouts', 'state'} <= set(got[-1][2]), spec.fqn


def test_bad_data_exit_codes_and_no_process_left(bad_data):
    _exit_codes_ok(bad_data, killed=set())


# item 3: process faults, watchdogs --------------------------------------------------------------------------

def _kill_script(h, ev):
    """State feedback: SIGKILL /f4/controller (a leaf's) at FAULT_AT, /f1/sim (f3's parent) 3 s later."""
    _sleep_until(h, FAULT_AT)
    ev['kill_controller'] = _signal_node(h, '/f4/controller', signal.SIGKILL)
    _sleep_until(h, FAULT_AT + 3.0)
    ev['kill_sim'] = _signal_node(h, '/f1/sim', signal.SIGKILL)
    _sleep_until(h, FAULT_AT + 5.5)


@pytest.fixture(scope='module')
def state_faults(tmp_path_factory):
    return _faulted(tmp_path_factory, 'faults_state', 'state', _kill_script)


def test_dead_leaf_controller_stops_its_robot(state_faults):
    """SIGKILL of f4/controller: f4's sim gets no cmd_vel and holds v = w = 0 within STOP_WITHIN."""
    s = state_faults
    kill = s.ev['kill_controller']
    stops_after(s.rec, 'f4', kill, STOP_WITHIN, what='f4')
    assert any(st.level[0] == WARN and v['state'] == 'cmd_timeout'
               for st, v in _statuses_between(s.rec, '/f4/sim', kill, s.ev['end'])), \
        'no WARN cmd_timeout diagnostics of /f4/sim after the kill'


def test_dead_leaf_controller_others_keep_formation(state_faults):
    s = state_faults
    a, b = s.ev['kill_controller'], s.ev['kill_sim']
    problems = keeps_formation(s.rec, ['f1', 'f2', 'f3'], a, b)
    assert not problems, '; '.join(problems)
    for robot in ('leader', 'f1', 'f2', 'f3'):          # and they keep moving
        window = [o for o in s.rec.odom(robot) if a < o[0] < b]
        still = [o for o in window if _still(o)]
        assert window and not still, f'{robot} stood still {len(still)} times after the f4 controller died'


def _stopped_by_controller(s, robot: str, fault_ns: int) -> list[tuple]:
    """The robot whose controller lost an input at the fault: its controller commands v = w = 0, and the
    robot stops within STOP_WITHIN (its sim's record).  The zero commands are seen by the recorder when
    they arrive, which a stall of the domain can delay (SLACK).  Returns the controller's statuses since."""
    zero_cmds_after(s.rec.cmds(robot), fault_ns, s.scn.watchdog.parent_timeout + SLACK, what=f'{robot} cmd_vel')
    stops_after(s.rec, robot, fault_ns, STOP_WITHIN, what=robot)
    return _statuses_between(s.rec, f'/{robot}/controller', fault_ns, s.ev['end'])


def test_dead_parent_sim_stops_children(state_faults):
    """SIGKILL of f1/sim: f3's controller sees its parent's odom go stale and commands v = w = 0; f3 stops.
    f1's controller (own odom gone) commands v = w = 0 too; f2 keeps formation."""
    s = state_faults
    kill = s.ev['kill_sim']
    diag = _stopped_by_controller(s, 'f3', kill)
    assert any(st.level[0] == ERROR and v['state'] == 'stopped' and '/f1/odom' in st.message
               and int(v['timeouts']) >= 1 for st, v in diag), [(st.message, v) for st, v in diag][-3:]
    zero_cmds_after(s.rec.cmds('f1'), kill, s.scn.watchdog.parent_timeout + SLACK, what='f1 cmd_vel')
    problems = keeps_formation(s.rec, ['f2'], kill, s.ev['end'])
    assert not problems, '; '.join(problems)


def test_state_faults_exit_codes_and_no_process_left(state_faults):
    _exit_codes_ok(state_faults, killed={'/f4/controller', '/f1/sim'})


def _worker_script(h, ev):
    """--compose fleet:2: SIGKILL the worker of leader, f1, f3 at FAULT_AT; the other (f2, f4) runs on."""
    _sleep_until(h, FAULT_AT)
    ev['kill_worker'] = _signal_node(h, WORKER, signal.SIGKILL)
    _sleep_until(h, FAULT_AT + 2.5)
    h.stack.check_children()            # the orchestrator's look: the death line, as `run` prints it


WORKER = '/fleet1_nodes'     # --compose fleet:2 of the V: leader, f1, f3 (depth first), and f2, f4


@pytest.fixture(scope='module')
def worker_fault(tmp_path_factory):
    """State feedback, the V in two composed workers (4 processes): SIGKILL the one holding the leader."""
    return _faulted(tmp_path_factory, 'faults_worker', 'state', _worker_script, compose='fleet:2')


def test_dead_worker_stops_dependants_in_the_other(worker_fault):
    """SIGKILL of the worker holding leader, f1 and f3: the run names the worker and its robots; f2, in the
    other worker, sees its parent's (the leader's) odometry go stale, commands v = w = 0 and stops (ERROR
    diagnostics naming /leader/odom); the surviving worker exits 0 at the shutdown."""
    s = worker_fault
    procs = {c.name: [m.fqn for m in c.spec.members] for c in s.handle.stack.children}
    assert set(procs) == {'/recorder', WORKER, '/fleet2_nodes'}, procs
    assert {m.split('/')[1] for m in procs['/fleet2_nodes']} == {'f2', 'f4'}, procs
    died = [ln for ln in s.handle.log_lines if 'died' in ln]
    assert died and WORKER in died[0] and 'robots leader, f1, f3' in died[0], s.handle.log_lines
    kill = s.ev['kill_worker']
    diag = _stopped_by_controller(s, 'f2', kill)
    assert any(st.level[0] == ERROR and v['state'] == 'stopped' and 'stale' in st.message
               and '/leader/odom' in st.message for st, v in diag), [(st.message, v) for st, v in diag][-3:]
    _exit_codes_ok(s, killed={WORKER})


def _observer_script(h, ev):
    _sleep_until(h, FAULT_AT)
    ev['kill_observer'] = _signal_node(h, '/f3/observer', signal.SIGKILL)
    _sleep_until(h, FAULT_AT + 2.5)


@pytest.fixture(scope='module')
def observer_fault(tmp_path_factory):
    """Output feedback (15 processes): SIGKILL /f3/observer at FAULT_AT."""
    return _faulted(tmp_path_factory, 'faults_output', 'output', _observer_script)


def test_dead_observer_stops_follower(observer_fault):
    """SIGKILL of /f3/observer: f3's controller loses its estimate, commands v = w = 0, f3 stops.

    Only the stop is judged here; output-feedback formation keeping is test_run_cli's and test_stack's.
    """
    s = observer_fault
    kill = s.ev['kill_observer']
    diag = _stopped_by_controller(s, 'f3', kill)
    assert any(st.level[0] == ERROR and v['state'] == 'stopped' and '/f3/observer/' in st.message
               for st, v in diag), [(st.message, v) for st, v in diag][-3:]
    assert not s.rec.statuses('/f3/observer') or max(ns for ns, _, _ in s.rec.statuses('/f3/observer')) < kill


def test_observer_fault_exit_codes_and_no_process_left(observer_fault):
    _exit_codes_ok(observer_fault, killed={'/f3/observer'})


# -- `nmr-formation run` (items 3, 4, 5) ---------------------------------------------------------------------

@pytest.fixture
def cli(tmp_path):
    runs = []

    def start(duration, *args, raw=None, stem='v_formation', name='run'):
        scenario = write_scenario(tmp_path / name, raw or v_formation(), stem)
        run = CliRun(scenario, tmp_path / name / 'out', duration, *args)
        runs.append(run)
        return run
    yield start
    for run in runs:
        run.close()


def _open_with_rosbags(bag: Path) -> int:
    """Message count of a bag opened with rosbags' AnyReader (needs a finalized bag: metadata.yaml, and the
    MCAP's summary and footer)."""
    from rosbags.highlevel import AnyReader
    with AnyReader([bag]) as reader:
        assert {'/formation/start', '/diagnostics'} <= {c.topic for c in reader.connections}
        return reader.message_count


def assert_finalized(run: CliRun) -> None:
    """rosbags' AnyReader opens the run's bag: it was finalized."""
    assert _open_with_rosbags(run.bag) > 0


def test_run_names_dead_node_finalizes_and_exits_1(cli):
    """SIGKILL of /f4/controller under `nmr-formation run`: the orchestrator names it, stops the run in launch
    order, finalizes the bag (rosbags reads it) and exits 1."""
    run = cli(30.0)
    run.wait_line('ready:')
    domain = run.domain_id
    time.sleep(FAULT_AT)
    pid = node_pid(run.proc.pid, '/f4', 'controller')
    os.kill(pid, signal.SIGKILL)
    rc = run.wait()
    text = run.text
    assert rc == 1, text
    died = [ln for ln in text.splitlines() if '/f4/controller' in ln and 'died' in ln]
    assert died, text
    info = run_json(run.out)
    assert info['stop_reason'] == 'node died' and not info['ok'], info
    assert info['exit_codes']['/f4/controller'] == -signal.SIGKILL
    assert not wait_gone(run.out, domain, 10.0, run.lifetime)
    assert_finalized(run)
    bad = {n: c for n, c in info['exit_codes'].items() if n != '/f4/controller' and c != 0}
    assert not bad, text


def test_run_respawn_rejoins(cli):
    """`--respawn`: SIGKILL of /f4/controller; f4 stops (cmd_timeout), the orchestrator restarts the node, f4
    rejoins the formation (|e| back < 1 cm) and the run goes on to its duration."""
    duration = 16.0
    run = cli(duration, '--respawn')
    run.wait_line('ready:')
    domain = run.domain_id
    time.sleep(FAULT_AT)
    pid = node_pid(run.proc.pid, '/f4', 'controller')
    kill = time.time_ns()
    os.kill(pid, signal.SIGKILL)
    run.wait_line('respawning', 30.0)
    rc = run.wait()
    text = run.text
    info = run_json(run.out)
    assert info['restarts'] == {'/f4/controller': 1}, info
    assert info['stop_reason'] == 'duration', info
    assert (run.out / 'logs' / 'f4_controller.log').read_text().count(' start #') == 2
    rec = Recording(run.bag)
    applied = rec.applied('f4')               # the sim's record: (stamp, v, w) when each command acted
    zero = next(a[0] for a in applied if a[0] > kill and _still(a))
    resumed = next((a[0] for a in applied if a[0] > zero and not _still(a)), None)
    assert resumed is not None, 'f4 never moved again after the respawn'
    # The first odometry sample that shows motion again bounds the resumption too: a recording that missed
    # the cmd_vel_out of the first command after the respawn (reported in run.json's recording_lost)
    # would otherwise date it at the next one and count the motion in between as motion after the stop.
    moving_odom = next((o[0] for o in rec.odom('f4') if o[0] > zero and not _still(o)), None)
    if moving_odom is not None and moving_odom < resumed:
        print(f"[respawn] f4's odometry moves at t = {rec.t(moving_odom):.3f} s, before the first recorded "
              f"non-zero cmd_vel_out at t = {rec.t(resumed):.3f} s; recording_lost: {info.get('recording_lost')}")
        resumed = moving_odom
    stopped = stops_after(rec, 'f4', kill, STOP_WITHIN, until_ns=resumed - 1, what='f4')
    end = rec.start_ns + int(duration * 1e9)
    problems = keeps_formation(rec, ['f4'], end - int(1.5e9), end)
    assert not problems, (f'f4 stopped at t = {rec.t(stopped):.2f} s, moving again (respawned controller) from '
                          f't = {rec.t(resumed):.2f} s: ' + '; '.join(problems))
    problems = keeps_formation(rec, ['f1', 'f2', 'f3'], kill, end)
    assert not problems, '; '.join(problems)
    assert not wait_gone(run.out, domain, 10.0, run.lifetime)
    bad = {n: c for n, c in info['exit_codes'].items() if c != 0}
    assert not bad, text
    assert rc == 0, text


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_run_stopped_by_signal(cli, sig):
    """SIGINT / SIGTERM to `nmr-formation run`: launch-order shutdown, finalized bag, exit 0 (a user stop, as
    documented in orchestrator.py), no process of the run left."""
    run = cli(60.0)
    run.wait_line('ready:')
    domain = run.domain_id
    time.sleep(2.0)
    run.proc.send_signal(sig)
    rc = run.wait()
    text = run.text
    assert f'stopped by {sig.name}' in text, text
    assert not wait_gone(run.out, domain, 5.0, run.lifetime)
    info = run_json(run.out)
    assert info['stop_reason'] == sig.name, info
    assert_finalized(run)
    assert (run.out / 'summary.json').is_file()
    bad = {n: c for n, c in info['exit_codes'].items() if c != 0}
    assert rc == 0 and info['ok'] and not bad, text


def test_orchestrator_sigkill_leaves_no_orphan_and_bag_readable(cli, tmp_path):
    """SIGKILL of the orchestrator: its children die with it (PDEATHSIG), the recording stays readable up to
    ~1 s before the kill, and `nmr-formation analyze` reads it."""
    run = cli(60.0)
    run.wait_line('ready:')
    domain = run.domain_id
    children = children_of(run.proc.pid)
    assert len(children) == 11, children
    time.sleep(FAULT_AT)
    kill = time.time_ns()
    run.proc.kill()
    assert run.wait(30.0) == -signal.SIGKILL
    left = wait_gone(run.out, domain, 60.0, run.lifetime)
    assert not left, [(p, cmdline_of(p)) for p in left]
    assert not [p for p in children if pid_alive(p)]
    last = max(m.log_time_ns for m in read_bag(run.bag, topics=['/leader/odom', '/f4/formation/error']))
    assert last >= kill - 1_000_000_000, f'last message {(kill - last) * 1e-9:.2f} s before the kill'
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get('PYTHONPATH', '')]))
    proc = subprocess.run([sys.executable, '-m', 'nmr_formation.cli', 'analyze', str(run.bag), '--out',
                           str(tmp_path / 'analysis')], cwd=ROOT, env=env, stdin=subprocess.DEVNULL,
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (tmp_path / 'analysis' / 'summary.json').is_file()
    # more than asked: the recorder got SIGINT (PDEATHSIG) and finalized the bag, so rosbags opens it
    assert_finalized(run)


def test_two_runs_do_not_hear_each_other(cli):
    """Two `nmr-formation run` at once, domains chosen automatically, different robot names: each bag holds
    only its own fleet's topics, one start, its own run id, and single-publisher message counts."""
    rename = {'leader': 'boss', 'f1': 'g1', 'f2': 'g2', 'f3': 'g3', 'f4': 'g4'}
    runs = {'a': cli(4.0, name='a'), 'b': cli(4.0, raw=v_formation(rename), stem='v_formation_b', name='b')}
    names = {'a': {'leader', 'f1', 'f2', 'f3', 'f4'}, 'b': set(rename.values())}
    domains = {k: r.domain_id for k, r in runs.items()}
    codes = {k: r.wait() for k, r in runs.items()}
    assert domains['a'] != domains['b'], domains
    run_ids = {}
    for k, run in runs.items():
        rec = Recording(run.bag)
        own = names[k]
        robots_seen = {t.split('/')[1] for t in rec.info if t.count('/') >= 2 and not t.startswith('/formation/')}
        assert robots_seen == own, (k, sorted(rec.info))
        assert rec.info['/formation/start']['count'] == 1 and rec.info['/formation/scenario']['count'] == 1, k
        scenario = json.loads(rec.topics['/formation/scenario'][0].msg.data)
        run_ids[k] = scenario['run_id']
        assert scenario['run_id'] == run_json(run.out)['run_id'] == rec.topics['/formation/start'][0].msg.frame_id
        # the robots' nodes (the recorder, no robot's, reports its matches before the start too)
        robot_statuses = [st for _, st, _ in rec.statuses() if st.name != '/recorder']
        nodes = {st.name for st in robot_statuses}
        assert {n.split('/')[1] for n in nodes} == own, (k, nodes)
        assert {st.hardware_id for st in robot_statuses} == own
        for robot in own:                     # one publisher per topic: at most ~the configured rate
            info = rec.info[f'/{robot}/odom']
            span = (info['last_ns'] - info['first_ns']) * 1e-9
            assert info['count'] <= 1.2 * 100.0 * span + 20, (k, robot, info['count'], span)
        assert not wait_gone(run.out, domains[k], 10.0, run.lifetime)
    assert run_ids['a'] != run_ids['b'], run_ids
    assert codes == {'a': 0, 'b': 0}, {k: r.text for k, r in runs.items()}


def test_run_ids_unique_for_simultaneous_runs_of_one_scenario(tmp_path):
    """Two runs of one scenario started in the same second must still get different run ids (the run id
    names the run in /formation/start, /formation/scenario, run.json and the analysis)."""
    from nmr_formation.stack import Stack
    scenario = load_scenario(write_scenario(tmp_path, v_formation()))
    for _ in range(3):                     # both within one wall-clock second
        t0 = int(time.time())
        ids = [Stack(scenario, tmp_path / f'out{k}', domain_id=100 + k).run_id for k in range(2)]
        if int(time.time()) == t0:
            break
    assert ids[0] != ids[1]
