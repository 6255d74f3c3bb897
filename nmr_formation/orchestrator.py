"""`nmr-formation run`: the launch file of this package, in plain Python.

`run(scenario, out_dir)` starts every node of `launch_plan.plan(scenario, out_dir)` as its own process,
waits until the ROS graph shows every node and every expected publisher/subscriber pair (the recorder's
subscriptions on every topic included), then publishes `/formation/scenario` and `/formation/start`
(reliable, transient_local) so that all robots start at one instant, shows the progress, and stops at the
scenario's `duration`, on Ctrl-C / SIGTERM, or when a node dies.  The recording is the rosbag2 bag
directory `out_dir/<scenario-stem>/` (`launch_plan.bag_path`: `metadata.yaml`, written when the recorder
closes the bag, and `<scenario-stem>_0.mcap`).  Afterwards it writes `out_dir/summary.json`
(``analysis.summary_from_bag``), `out_dir/run.json` (`bag`: that directory), prints the per-follower table
and runs ``analysis.analyze`` on the bag.

Processes
    Every child runs `python -m nmr_formation.nodes.<exe> --ros-args ...` in its own process group (so a
    Ctrl-C in the terminal reaches only the orchestrator, which then stops the children in launch order),
    with ``prctl(PR_SET_PDEATHSIG, SIGINT)``: if the orchestrator is killed outright every child still
    gets SIGINT and shuts down cleanly.  stdout and stderr of each go to `out_dir/logs/<robot>_<node>.log`.
    The run uses its own ROS_DOMAIN_ID (a free one, by default) and ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST;
    it is printed as `ROS_DOMAIN_ID=N` so that other tools can attach.

Shutdown (as ros2 launch does)
    SIGINT to every node except the recorder, wait up to `SHUTDOWN_TIMEOUT` s, SIGTERM to those still
    alive, wait, SIGKILL; then the same for the recorder, so the bag holds the nodes' last messages.  A
    second Ctrl-C during shutdown shortens the waits.

Exit code
    0   the run completed (duration reached, or stopped by the user with Ctrl-C / SIGTERM: the bag and
        the summary are still written) and every node exited with 0;
    1   a node died during the run and was not respawned, a node exited non-zero at shutdown (a node that
        had to be SIGKILLed at shutdown after running to the end is only warned about), the graph
        never became ready, or the analysis failed.  With `respawn=True` a node that died and was
        restarted (at most `max_respawns` times) is reported and kept in run.json's `restarts`, but
        does not fail the run if the restarted process then runs to the end and exits 0.  In lockstep a
        restarted sim, controller, observer or reference resumes at the stalled step from its last
        snapshot (docs/interfaces.md, "Respawn in lockstep"); the clock and the recorder are not restarted.
    The CLI exits 2 for a bad scenario before anything starts.
"""
from __future__ import annotations

import contextlib
import secrets
import ctypes
import json
import math
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from .launch_plan import (ORCHESTRATOR, SCENARIO_TOPIC, START_TOPIC, NodeSpec, bag_path, composed_robots,
                          error_topics, expected_pairs, plan, processes)
from .bag import storage_path
from .scenario import Scenario

SHUTDOWN_TIMEOUT = 5.0        # s per stage (SIGINT, SIGTERM) of the shutdown
READY_TIMEOUT = 90.0          # s to wait for the graph: generous, 15 Python processes start on 2 cores
START_LEAD = 1.0              # s: the start stamp lies this far ahead of its publication, so that every node
                              # has it (and has finished its own discovery) before the instant comes
END_MARGIN = 0.25             # s run past `duration` so the bag covers the sample at t = duration
MAX_RESPAWNS = 3
RESUME_TIMEOUT = 60.0         # s (wall) for a node restarted in lockstep to rejoin (start-up, discovery, restore)
SLOW_STALL_LIMIT = 30.0       # s (wall) a lockstep step may wait on live, running nodes (a loaded machine) before
                              # the run fails; a dead or frozen node fails it at the clock's first stall report
RESUMABLE = ('robot_sim', 'formation_controller', 'hgo_observer', 'leader_reference')   # lockstep --respawn
POLL = 0.05                   # s

PR_SET_PDEATHSIG = 1
_libc = ctypes.CDLL(None, use_errno=True)
PACKAGE_ROOT = str(Path(__file__).resolve().parents[1])


class StackError(RuntimeError):
    """The stack cannot run: a node died or the graph never became ready.  str() is one line."""


# -- domain id --------------------------------------------------------------------------------------------

def _udp_ports() -> set[int]:
    ports = set()
    for name in ('/proc/net/udp', '/proc/net/udp6'):
        try:
            with open(name) as fh:
                next(fh)
                for line in fh:
                    ports.add(int(line.split()[1].rsplit(':', 1)[1], 16))
        except (OSError, StopIteration, ValueError, IndexError):
            pass
    return ports


def domain_in_use(domain_id: int, ports: set[int] | None = None) -> bool:
    """Whether a DDS participant on this machine holds a port of the domain (RTPS: 7400 + 250 d ... + 249)."""
    ports = _udp_ports() if ports is None else ports
    base = 7400 + 250 * domain_id
    return any(base <= p < base + 250 for p in ports)


# Domain ids whose RTPS ports (7400 + 250 d .. + 249) lie outside Linux's ephemeral range (32768-60999):
# in 102..214 a port of the domain can be taken at any moment by an outgoing socket of any program, and a
# participant then fails to open it.  0 is everybody's default, so runs never pick it.
SAFE_DOMAIN_IDS = (*range(1, 102), *range(215, 233))
SAFE_DOMAIN_TEXT = '1..101 or 215..232'


def check_domain_id(domain_id: int, what: str = 'domain id') -> int:
    """`domain_id` if it is one of SAFE_DOMAIN_IDS, else StackError naming the allowed ranges."""
    if domain_id not in SAFE_DOMAIN_IDS:
        raise StackError(f'{what} {domain_id}: must be in {SAFE_DOMAIN_TEXT} (0 is the shared default; '
                         '102..214 collide with ephemeral ports)')
    return int(domain_id)


def pick_domain_id(seed: int | None = None, exclude=()) -> int:
    """A domain id of SAFE_DOMAIN_IDS that no participant on this machine uses (nor in `exclude`), starting
    from one derived from the pid (or `seed`)."""
    ports = _udp_ports()
    n = len(SAFE_DOMAIN_IDS)
    start = (os.getpid() if seed is None else seed) % n
    for k in range(n):
        d = SAFE_DOMAIN_IDS[(start + k) % n]
        if d not in exclude and not domain_in_use(d, ports):
            return d
    raise StackError(f'no free ROS domain id in {SAFE_DOMAIN_TEXT}')


# Fast DDS: user data over UDP on loopback only, never shared memory (nmr_formation/fastdds_loopback.xml).  A
# node that is frozen (SIGSTOP, a debugger, a hung process) or killed while it holds the lock of a
# shared-memory port otherwise stalls every participant of the domain for about 1 s, i.e. the whole fleet
# (seen here: 1.0-1.2 s without a single message on any topic, right at a SIGSTOP).  FASTDDS_BUILTIN_TRANSPORTS
# =UDPv4 does not do it: with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST rmw_fastrtps registers the shared-memory
# transport anyway (test_stack checks that no node maps a shared-memory port).  A user's profile wins.
FASTDDS_PROFILE = str(Path(__file__).resolve().parent / 'fastdds_loopback.xml')
PROFILE_VARS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def use_fleet_transport(env) -> None:
    if not any(env.get(key) for key in PROFILE_VARS):
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = FASTDDS_PROFILE


def child_env(domain_id: int, base: dict | None = None, transport=None, super_client: bool = False) -> dict:
    """A child's environment: its domain, and discovery on this machine only unless `transport`
    (network.Transport) says across hosts; `super_client`: the process reads the whole graph."""
    from .network import Transport
    env = dict(os.environ if base is None else base)
    (transport or Transport()).apply(env, super_client=super_client)
    env.update(ROS_DOMAIN_ID=str(domain_id), PYTHONUNBUFFERED='1', RCUTILS_COLORIZED_OUTPUT='0')
    paths = [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p]
    if PACKAGE_ROOT not in paths:
        env['PYTHONPATH'] = os.pathsep.join([PACKAGE_ROOT] + paths)
    return env


def process_age() -> float | None:
    """Seconds since this process was started (from /proc), i.e. since the command was typed."""
    try:
        with open('/proc/self/stat') as fh:
            start_ticks = int(fh.read().rsplit(')', 1)[1].split()[19])
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf('SC_CLK_TCK')
    except (OSError, ValueError, IndexError):
        return None


# -- child processes --------------------------------------------------------------------------------------

def _preexec(parent_pid: int):
    def setup():                    # runs in the child between fork and exec: keep it to system calls
        _libc.prctl(PR_SET_PDEATHSIG, signal.SIGINT, 0, 0, 0)
        if os.getppid() != parent_pid:          # the parent died before prctl took effect
            os._exit(1)
        os.setpgid(0, 0)
    return setup


@dataclass
class Child:
    spec: NodeSpec
    log_path: Path
    popen: object = None
    restarts: int = 0
    returncode: int | None = None          # final exit code (after shutdown)
    deaths: list = field(default_factory=list)   # exit codes of unexpected deaths
    all_pids: list = field(default_factory=list)  # every pid it had (respawns)
    pending_resume: bool = False           # died in a lockstep run: restarted once the clock reports the stall
    _log: object = None

    @property
    def name(self) -> str:
        return self.spec.fqn

    def start(self, env: dict, extra=()) -> None:
        import subprocess
        if self._log is None:
            self._log = open(self.log_path, 'wb' if not self.all_pids else 'ab', buffering=0)
        self._log.write(f'--- {time.strftime("%Y-%m-%d %H:%M:%S")} start #{self.restarts}: '
                        f'{" ".join([*self.spec.cmd, *extra])}\n'.encode())
        self.pending_resume = False
        self.popen = subprocess.Popen([*self.spec.cmd, *extra], stdin=subprocess.DEVNULL, stdout=self._log,
                                      stderr=subprocess.STDOUT, env=env,
                                      preexec_fn=_preexec(os.getpid()), close_fds=True)
        self.all_pids.append(self.popen.pid)
        self.returncode = None

    def describe(self) -> str:
        """'node /f1/sim', or a composed process with its robots: 'worker /fleet1_nodes (robots leader,
        f1, f3: 6 nodes)'."""
        if not self.spec.members:
            return f'node {self.name}'
        robots = composed_robots(self.spec)
        return (f'worker {self.name} (robot{"s" if len(robots) != 1 else ""} {", ".join(robots)}: '
                f'{len(self.spec.members)} nodes)')

    @property
    def pid(self) -> int | None:
        return self.popen.pid if self.popen is not None else None

    def poll(self) -> int | None:
        return None if self.popen is None else self.popen.poll()

    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def signal(self, sig) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                self.popen.send_signal(sig)

    def close_log(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None


def stop_processes(children, timeout: float = SHUTDOWN_TIMEOUT, hurry=lambda: False, log=None) -> None:
    """SIGINT, wait, SIGTERM, wait, SIGKILL, wait: the launch escalation, on one group of children."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        alive = [c for c in children if c.alive()]
        if not alive:
            return
        if sig != signal.SIGINT and log:
            log(f'sending {sig.name} to {", ".join(c.name for c in alive)}')
        if sig == signal.SIGKILL:         # first a stack dump into their logs (nodes.process.install_stop_handlers)
            for c in alive:
                c.signal(signal.SIGQUIT)
            time.sleep(0.3)
        for c in alive:
            c.signal(sig)
        deadline = time.monotonic() + (timeout if sig != signal.SIGKILL else 10.0)
        while time.monotonic() < deadline and any(c.alive() for c in alive):
            if hurry() and sig != signal.SIGKILL:
                deadline = min(deadline, time.monotonic() + 0.5)
            time.sleep(POLL)
    for c in children:
        if c.popen is not None:
            with contextlib.suppress(Exception):
                c.popen.wait(timeout=1.0)


def pid_alive(pid: int) -> bool:
    """Whether a process with that pid still exists (and is not a zombie), from /proc."""
    try:
        with open(f'/proc/{pid}/stat') as fh:
            state = fh.read().rsplit(')', 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state not in ('Z', 'X')


# -- the stack ------------------------------------------------------------------------------------------------

class Stack:
    """The processes of one scenario plus the orchestrator's own rclpy node (`/orchestrator`).

    Used by `run()` and by the test harness.  Lifecycle: `launch()` (processes), `ros_init()` (context,
    node, /formation/* publishers), `wait_ready()`, `start()`, `check_children()` while running,
    `shutdown()` (launch order; returns the exit codes), `ros_close()`.  `close()` does the last two.
    """

    def __init__(self, scenario: Scenario, out_dir, domain_id: int | None = None, respawn: bool = False,
                 max_respawns: int = MAX_RESPAWNS, log=None, shutdown_timeout: float = SHUTDOWN_TIMEOUT,
                 compose: str = 'node', host: str | None = None, transport=None,
                 foxglove: int | None = None):
        from .network import Transport
        self.scenario = scenario
        self.out_dir = Path(out_dir).resolve()         # children get absolute paths only
        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / 'logs').mkdir(exist_ok=True)
        self.specs = plan(scenario, self.out_dir)
        self.pairs = expected_pairs(self.specs)
        self.domain_id = check_domain_id(int(domain_id)) if domain_id else pick_domain_id()
        # across hosts (`--host`): this host starts only its own nodes, but waits for every host's (self.specs)
        self.host = host
        self.transport = transport or Transport(lan=host is not None)
        self.coordinator = host is None or host == scenario.coordinator   # publishes the start, records
        self.host_of = {s.fqn: (scenario.host_of('recorder') if s.executable == 'recorder' else scenario.host_of(s.robot))
                        for s in self.specs} if host is not None else {}
        self.local_specs = [s for s in self.specs if host is None or self.host_of[s.fqn] == host]
        self.hosts_lost: dict[str, float] = {}    # host -> scenario time its nodes left the graph
        self.env = child_env(self.domain_id, transport=self.transport)
        # the recorder finds its topics in the graph: a super client of a discovery server (network.py)
        self.recorder_env = child_env(self.domain_id, transport=self.transport, super_client=True)
        self.respawn, self.max_respawns = respawn, max_respawns
        self.restart_log: list[str] = []
        self.shutdown_timeout = shutdown_timeout
        self.log = log or (lambda line: print(line, flush=True))
        self.compose = compose
        self.children = [Child(s, self.out_dir / 'logs' / f'{s.key}.log')
                         for s in processes(self.local_specs, compose)]
        if foxglove is not None:            # the live view (nmr_formation.live): a subscriber outside the plan
            from .live import live_topics
            live = NodeSpec('live_view', 'live_view', '/', None, {}, cmd=[
                sys.executable, '-m', 'nmr_formation.live', '--port', str(int(foxglove)),
                '--ros-args', '-r', '__node:=live_view', '-p', f'topics:={json.dumps(live_topics(scenario))}'])
            self.children.append(Child(live, self.out_dir / 'logs' / 'live_view.log'))
        self.bag = (bag_path(scenario, self.out_dir) if scenario.recording.enabled and self.coordinator
                    else None)
        self.run_id = (f'{Path(scenario.path).stem}-{scenario.feedback}-{time.strftime("%Y%m%d-%H%M%S")}'
                       f'-{os.getpid()}-{secrets.token_hex(2)}')
        self.start_ns = None
        self.context = self.node = None
        self.hurry = False
        self._shut = False
        self.failures: list[str] = []        # one line per node death / failure
        self.lockstep = None                 # LockstepWatch of a lockstep run (after ros_init)
        self.guards = None                   # GuardWatch: foreign publishers, the nodes' guard counters
        self.wall_start = None
        # lockstep --respawn: every stepping node publishes its state each step, the clock keeps the last ones
        self.resume_lockstep = respawn and scenario.simulation.clock == 'lockstep' and compose == 'node'
        self.resume_started = None           # wall time of the last resume, until the clock reports progress
        self.slow_steps: list[dict] = []      # lockstep steps that waited out a stall on live nodes (run.json)
        if self.resume_lockstep:
            self._enable_snapshots()

    def _enable_snapshots(self) -> None:
        from .launch_plan import Pair
        from .interfaces import SNAPSHOT_TOPIC
        clock = next(c.spec for c in self.children if c.spec.executable == 'lockstep_clock')
        for c in self.children:
            if c.spec.executable in RESUMABLE or c.spec is clock:
                c.spec.cmd = [*c.spec.cmd, '-p', 'lockstep_snapshots:=true']
            if c.spec.executable in RESUMABLE:
                self.pairs.append(Pair(SNAPSHOT_TOPIC, c.spec.fqn, clock.fqn))

    # processes
    def launch(self) -> None:
        """Start every child; the recorder first: it has the most endpoints to discover and is the slowest
        to come up, so starting it first shortens the wait for the whole graph (measured: `bench_stack`)."""
        for c in sorted(self.children, key=lambda c: c.spec.executable != "recorder"):
            c.start(self.env_of(c))

    def env_of(self, c: Child) -> dict:
        return self.recorder_env if c.spec.executable == 'recorder' else self.env

    def child(self, fqn: str) -> Child:
        return next(c for c in self.children if c.name == fqn)

    def check_children(self) -> list[Child]:
        """Children that died since the last look (respawned if allowed); each also logged as a failure."""
        dead = []
        for c in self.children:
            rc = c.poll()
            if rc is None or c.popen is None:
                continue
            c.deaths.append(rc)
            dead.append(c)
            if self.resume_lockstep and c.spec.executable in RESUMABLE and c.restarts < self.max_respawns:
                line = (f'node {c.name} died with exit code {rc}; restarting it at the stalled step once the '
                        f'clock reports it')
                self.restart_log.append(line)
                self.log(line)
                c.returncode, c.popen, c.pending_resume = rc, None, True
            elif self.respawn and c.restarts < self.max_respawns and not self.resume_lockstep:
                c.restarts += 1
                line = f'node {c.name} died with exit code {rc}; respawning ({c.restarts}/{self.max_respawns})'
                self.restart_log.append(line)
                self.log(line)
                c.start(self.env_of(c))
            else:
                line = f'{c.describe()} died with exit code {rc} (log: {c.log_path})'
                self.failures.append(line)
                self.log(f'error: {line}')
                c.returncode, c.popen = rc, None
                c.close_log()
        return dead

    def any_dead(self) -> bool:
        return any(c.popen is None and c.deaths and not c.pending_resume for c in self.children)

    def pending_resume(self) -> list[Child]:
        return [c for c in self.children if c.pending_resume]

    def resume_pending(self, report: dict) -> None:
        """Restart the children that died in a lockstep run, each with a resume file (lockstep.Resume: the
        stalled step, the robots missing, the clock's last snapshot of every node) in the log directory."""
        from .lockstep import Resume
        snapshots = report.get('snapshots') or {}
        for c in self.pending_resume():
            if c.name not in snapshots:
                line = f'node {c.name} died before its first snapshot reached the clock: it cannot resume'
                self.failures.append(line)
                self.log(f'error: {line}')
                c.pending_resume = False
                c.close_log()
                continue
            step = int(report['step'])
            readers, writers = {}, {}       # the endpoints it must match before it acts (the readiness pairs)
            for p in self.pairs:
                if p.publisher == c.name:
                    readers[p.topic] = readers.get(p.topic, 0) + 1
                if p.subscriber == c.name:
                    writers[p.topic] = writers.get(p.topic, 0) + 1
            n = 0
            while True:
                path = self.out_dir / 'logs' / f'{c.spec.key}.resume{c.restarts + 1}{"-" + str(n) if n else ""}.json'
                try:
                    Resume(c.name, step, list(report.get('missing', [])), self.run_id, snapshots,
                           report.get('acks') or {}, readers, writers).dump(path)
                    break
                except FileExistsError:
                    n += 1
            c.restarts += 1
            line = (f'node {c.name} restarted ({c.restarts}/{self.max_respawns}): resumes at step {step} from its '
                    f'snapshot of step {snapshots[c.name].get("step")} ({path.name})')
            self.restart_log.append(line)
            self.log(line)
            c.start(self.env_of(c), ['-p', f'lockstep_resume:={path}'])
            self.resume_started = time.monotonic()

    # ROS side
    def ros_init(self, node_name: str = ORCHESTRATOR.lstrip('/')) -> None:
        import rclpy
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import Header, String
        self.transport.apply(os.environ, super_client=True)
        if not self.coordinator:
            node_name = f'{node_name}_{self.host}'       # the start comes from the coordinator's /orchestrator
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=self.domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(node_name, context=self.context)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        if self.coordinator:
            self._scenario_pub = self.node.create_publisher(String, SCENARIO_TOPIC, latched)
            self._start_pub = self.node.create_publisher(Header, START_TOPIC, latched)
        else:
            self.start_msg = None

            def on_start(msg):
                self.start_msg = self.start_msg or msg
            self.node.create_subscription(Header, START_TOPIC, on_start, latched)
        from diagnostic_msgs.msg import DiagnosticArray

        from nmr_formation.nodes.common import DIAGNOSTICS_TOPIC, UNMATCHED_KEY, UNMATCHED_TOPICS_KEY
        self.unmatched = {}               # node FQN -> its last `unmatched_inputs` (nodes.common.ShellNode)
        self.unmatched_topics = {}        # node FQN -> its last `unmatched_topics`

        def on_diagnostics(msg):
            for status in msg.status:
                for kv in status.values:
                    if kv.key == UNMATCHED_KEY:
                        self.unmatched[status.name] = int(kv.value)
                    elif kv.key == UNMATCHED_TOPICS_KEY:
                        self.unmatched_topics[status.name] = kv.value
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, on_diagnostics,
                                      QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
        if self.scenario.simulation.clock == 'lockstep':
            self.lockstep = LockstepWatch(self)
        from .guard_watch import GuardWatch
        self.guards = GuardWatch(self, planned=[s.fqn for s in self.specs]
                                 + [f'{ORCHESTRATOR}_{h}' for h in (self.scenario.hosts or {})])

    def ros_close(self) -> None:
        import rclpy
        if self.node is not None:
            self.node.destroy_node()
            self.node = None
        if self.context is not None:
            rclpy.try_shutdown(context=self.context)
            self.context = None

    def graph_status(self) -> tuple[list[str], list]:
        """(nodes not yet in the graph, pairs not yet matched) as seen by the orchestrator's node."""
        from rclpy.qos import QoSCompatibility, qos_check_compatible
        nodes = {ns.rstrip('/') + '/' + n for n, ns in self.node.get_node_names_and_namespaces()}
        missing_nodes = [s.fqn for s in self.specs if s.fqn not in nodes]
        endpoints = {}
        missing = []
        for p in self.pairs:
            if p.topic not in endpoints:
                endpoints[p.topic] = (self.node.get_publishers_info_by_topic(p.topic),
                                      self.node.get_subscriptions_info_by_topic(p.topic))
            pubs, subs = endpoints[p.topic]
            pubs = [e for e in pubs if _fqn(e) == p.publisher]
            subs = [e for e in subs if _fqn(e) == p.subscriber]
            if not any(qos_check_compatible(a.qos_profile, b.qos_profile)[0] != QoSCompatibility.ERROR
                       for a in pubs for b in subs):
                missing.append(p)
        return missing_nodes, missing

    def unconnected(self) -> list[str]:
        """Nodes that have not reported (on /diagnostics) a matched publisher for every subscription: the
        DDS-level check behind the graph's (see nodes.common.ShellNode._check_matched).  The recorder does
        not report; its pairs are the graph's."""
        return [s.fqn for s in self.specs if s.executable != 'recorder' and self.unmatched.get(s.fqn) != 0]

    def wait_ready(self, timeout: float = READY_TIMEOUT, should_stop=lambda: False, poll=None) -> float:
        """Block until every node is up, every pair is in the graph and every node reports its subscriptions
        matched; seconds waited.  StackError on failure.  `poll(seconds)` spins the orchestrator's node
        (for the diagnostics) where nothing else does."""
        t0 = time.monotonic()
        poll = poll or time.sleep
        missing_nodes, missing, unconnected = [s.fqn for s in self.specs], self.pairs, []
        while time.monotonic() - t0 < timeout:
            self.check_children()
            if self.any_dead():
                raise StackError(self.failures[-1])
            if should_stop():
                raise StackError('stopped before the graph was ready')
            missing_nodes, missing = self.graph_status()
            unconnected = self.unconnected()
            if not missing_nodes and not missing and not unconnected:
                return time.monotonic() - t0
            poll(0.05)
        what = []
        silent = [n for n in unconnected if n not in self.unmatched]
        waiting = [f'{n} ({self.unmatched_topics.get(n) or self.unmatched[n]})'
                   for n in unconnected if n in self.unmatched]
        if waiting:
            what.append(f'nodes without a matched publisher for every subscription: {", ".join(waiting)}')
        if silent:
            what.append(f'nodes that never reported on /diagnostics: {", ".join(silent)}')
        absent = self.hosts_absent(missing_nodes)
        if absent:
            what.append(f'hosts that never joined: {", ".join(absent)} (is `nmr-formation run --host NAME` running '
                        'there, on the same domain and discovery?)')
        if missing_nodes:
            what.append(f'nodes not in the graph: {", ".join(missing_nodes)}')
        if missing:
            shown = ', '.join(f'{p.topic} {p.publisher}->{p.subscriber}' for p in missing[:6])
            what.append(f'{len(missing)} pairs unmatched: {shown}' + (' ...' if len(missing) > 6 else ''))
        raise StackError(f'graph not ready after {timeout:g} s: ' + '; '.join(what))

    def hosts_absent(self, missing_nodes) -> list[str]:
        """The other hosts none of whose nodes are in `missing_nodes`' complement, i.e. all of theirs missing."""
        if self.host is None:
            return []
        missing = set(missing_nodes)
        return [h for h in self.scenario.hosts if h != self.host
                and all(fqn in missing for fqn, on in self.host_of.items() if on == h)]

    def watch_hosts(self, log) -> None:
        """Across hosts, while running: name each other host whose nodes all left the graph (crashed, off
        the network: their participants' leases expired) once; the run goes on with the rest."""
        if self.host is None:
            return
        now = time.monotonic()
        if now - getattr(self, '_hosts_checked', 0.0) < 1.0:
            return
        self._hosts_checked = now
        nodes = {ns.rstrip('/') + '/' + n for n, ns in self.node.get_node_names_and_namespaces()}
        for h in self.scenario.hosts:
            if h == self.host or h in self.hosts_lost:
                continue
            theirs = [fqn for fqn, on in self.host_of.items() if on == h]
            gone = [fqn for fqn in theirs if fqn not in nodes]
            if theirs and len(gone) == len(theirs):
                self.hosts_lost[h] = round(self.elapsed(), 2)
                line = f'host {h} left the run at t = {self.elapsed():.2f} s: its nodes {", ".join(gone)} are gone'
                self.failures.append(line)
                log(f'error: {line}')

    def await_start(self, timeout: float, should_stop, poll) -> int:
        """A host other than the coordinator: wait for the coordinator's /formation/start; the start ns."""
        t0 = time.monotonic()
        while self.start_msg is None:
            self.check_children()
            if self.any_dead():
                raise StackError(self.failures[-1])
            if should_stop():
                raise StackError('stopped before the start')
            if time.monotonic() - t0 > timeout:
                raise StackError(f'no /formation/start from the coordinator (host {self.scenario.coordinator}) '
                                 f'within {timeout:g} s of the graph being ready')
            poll(0.05)
        stamp = self.start_msg.stamp
        self.run_id = self.start_msg.frame_id
        self.start_ns = stamp.sec * 1_000_000_000 + stamp.nanosec
        self.wall_start = time.monotonic()
        return self.start_ns

    def others_running(self) -> list[str]:
        """Nodes of other hosts still in the graph (the coordinator waits for them before it stops the
        recorder, so that the bag holds their last messages)."""
        if self.host is None or self.node is None:
            return []
        nodes = {ns.rstrip('/') + '/' + n for n, ns in self.node.get_node_names_and_namespaces()}
        return [fqn for fqn, on in self.host_of.items() if on != self.host and fqn in nodes]

    def scenario_json(self, start_ns: int) -> str:
        try:
            text = Path(self.scenario.path).read_text()
        except OSError:
            import yaml
            text = yaml.safe_dump(self.scenario.raw, sort_keys=False)
        return json.dumps({'scenario_yaml': text, 'feedback': self.scenario.feedback,
                           'observer_type': self.scenario.observer.type, 'clock': self.scenario.simulation.clock,
                           'duration': self.scenario.duration, 'run_id': self.run_id, 'start_ns': start_ns})

    def start(self, lead: float = START_LEAD) -> int:
        """Publish /formation/scenario and /formation/start; the start instant in ns (node clock).

        The stamp is `lead` s in the future: the nodes' StartGate holds until the node clock reaches it, so
        all robots start at that one instant even though the message reaches them at different times.
        """
        from std_msgs.msg import Header, String
        if self.scenario.simulation.clock == 'lockstep':      # simulation time starts at 0 with sample 0
            self.start_ns = 0
            self.wall_start = time.monotonic()
            self._scenario_pub.publish(String(data=self.scenario_json(0)))
            self._start_pub.publish(Header(frame_id=self.run_id))
            return 0
        self.start_ns = self.node.get_clock().now().nanoseconds + int(lead * 1e9)
        self._scenario_pub.publish(String(data=self.scenario_json(self.start_ns)))
        header = Header(frame_id=self.run_id)
        header.stamp.sec, header.stamp.nanosec = divmod(self.start_ns, 1_000_000_000)
        self._start_pub.publish(header)
        return self.start_ns

    def elapsed(self) -> float:
        """Scenario time t (s since the start stamp; negative just before it), 0 before the start."""
        if self.start_ns is None or self.node is None:
            return 0.0
        if self.scenario.simulation.clock == 'lockstep':
            return self.lockstep.t if self.lockstep is not None else 0.0
        return (self.node.get_clock().now().nanoseconds - self.start_ns) * 1e-9

    def shutdown(self) -> dict:
        """Stop all children in launch order (nodes, then the recorder); fqn -> exit code.  Idempotent."""
        if not self._shut:
            self._shut = True
            nodes = [c for c in self.children if c.spec.executable != 'recorder']
            recorder = [c for c in self.children if c.spec.executable == 'recorder']
            for group in (nodes, recorder):
                if group is recorder and recorder:
                    self._await_others()
                stop_processes(group, self.shutdown_timeout, hurry=lambda: self.hurry, log=self.log)
            for c in self.children:
                if c.popen is not None:
                    c.returncode = c.popen.returncode
                c.close_log()
        return self.exit_codes()

    def _await_others(self) -> None:
        """Across hosts: before the recorder stops, the other hosts' nodes stop (they end at the same instant),
        up to 2 * shutdown_timeout + 1 s (a lost host's nodes have left the graph already)."""
        deadline = time.monotonic() + 2 * self.shutdown_timeout + 1.0
        while self.others_running() and time.monotonic() < deadline and not self.hurry:
            time.sleep(0.1)

    def exit_codes(self) -> dict:
        return {c.name: c.returncode for c in self.children}

    def pids(self) -> list[int]:
        return [c.popen.pid for c in self.children if c.popen is not None]

    def close(self) -> dict:
        try:
            return self.shutdown()
        finally:
            self.ros_close()


def process_state(pid: int) -> str | None:
    """The process state letter of /proc/<pid>/stat (R, S, T = stopped, Z, ...), None if it is gone."""
    try:
        with open(f'/proc/{pid}/stat') as fh:
            return fh.read().rsplit(')', 1)[1].split()[0]
    except (OSError, IndexError):
        return None


class LockstepWatch:
    """The orchestrator's view of a lockstep run: the clock node's reports on /formation/lockstep (progress,
    done, stalled; nodes/lockstep_clock.py), and which node a stall waits on."""

    def __init__(self, stack: 'Stack'):
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_msgs.msg import String

        from .interfaces import STATUS_TOPIC
        self.stack = stack
        self.t, self.step = 0.0, 0
        self.done = self.stalled = None
        self.done_wall = None
        self._slow_since = self._slow_checked = None   # wall time a stall on live nodes began to be waited out
        self._printed = 0.0
        stack.node.create_subscription(String, STATUS_TOPIC, self._on_status, QoSProfile(
            depth=10, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))

    def _on_status(self, msg) -> None:
        report = json.loads(msg.data)
        self.t, self.step = float(report.get('t', self.t)), int(report.get('step', self.step))
        if report['state'] == 'done' and self.done is None:
            self.done, self.done_wall = report, time.monotonic()
        elif report['state'] == 'stalled':
            self.stalled = report
            self._slow_since = self._slow_checked = None
        elif report['state'] in ('running', 'resumed'):
            if self._slow_since is not None and self.stalled is not None:
                self.stack.slow_steps.append({'step': self.stalled.get('step'),
                                              'waited_s': round(time.monotonic() - self._slow_since
                                                                + float(self.stalled.get('idle_s', 0)), 3)})
            self.stalled = None
            self._slow_since = None
            self.stack.resume_started = None

    def slow_stall(self, log, recheck: float = 0.25) -> bool:
        """True while the stalled step waits only on nodes that are alive and running (not stopped), for at
        most SLOW_STALL_LIMIT s: a loaded machine, not a fault (CI: the recorder of a 16-process run took
        over the clock's 1 s stall timeout for the last sample).  Said once per stall; the wait goes into
        run.json's `slow_steps` when the step completes."""
        now = time.monotonic()
        if self._slow_since is None:
            bad, others = self.suspects(self.stalled.get('missing', []))
            if bad or not others:
                return False
            self._slow_since = self._slow_checked = now
            log(f'warning: {self.describe_stall()} (alive and running): waiting up to '
                f'{SLOW_STALL_LIMIT:g} s more')
            return True
        if now - self._slow_since >= SLOW_STALL_LIMIT:
            return False
        if now - self._slow_checked >= recheck:
            self._slow_checked = now
            bad, _ = self.suspects(self.stalled.get('missing', []))
            if bad:
                return False
        return True

    def progress(self, log, every: float = 5.0) -> None:
        if self.t - self._printed >= every:
            self._printed = self.t
            log(f't = {self.t:6.2f} / {self.stack.scenario.duration:g} s (lockstep, step {self.step})')

    def suspects(self, robots) -> tuple[list[str], list[str]]:
        """(nodes of these robots that are dead or stopped (frozen), the other nodes of these robots)."""
        bad, others = [], []
        for c in self.stack.children:
            if c.spec.executable == 'recorder':
                if 'recorder' not in robots:
                    continue
            elif not ({m.robot for m in c.spec.members} | {c.spec.robot}) & set(robots):
                continue
            state = None if c.popen is None else process_state(c.popen.pid)
            if c.popen is None or c.poll() is not None or state in (None, 'Z', 'X'):
                bad.append(f'{c.name} (dead)')
            elif state in ('T', 't'):
                bad.append(f'{c.name} (frozen: stopped)')
            else:
                others.append(c.name)
        return bad, others

    def describe_stall(self) -> str:
        report = self.stalled or {}
        missing = report.get('missing', [])
        bad, others = self.suspects(missing)
        who = ', '.join(bad) if bad else 'no answer from ' + ', '.join(others)
        return (f"lockstep stalled at step {report.get('step', self.step)} (t = {report.get('t', self.t):.2f} s): "
                f"sample not acknowledged by {', '.join(missing)} for {report.get('idle_s', 0):.2f} s; {who}")

    def rtf(self) -> dict:
        """sim_s, wall_s (the orchestrator's: start published -> done received), real_time_factor."""
        if self.done is None or self.stack.wall_start is None:
            return {}
        wall = self.done_wall - self.stack.wall_start
        sim = float(self.done['sim_s'])
        return {'sim_s': sim, 'wall_s': wall, 'real_time_factor': sim / wall if wall > 0 else None,
                'clock_wall_s': self.done.get('wall_s')}


def _fqn(endpoint) -> str:
    return endpoint.node_namespace.rstrip('/') + '/' + endpoint.node_name


# -- run -------------------------------------------------------------------------------------------------------

class _Signals:
    """SIGINT/SIGTERM set `reason` instead of raising; restored on exit.  A second one hurries the shutdown."""

    def __init__(self, stack_ref):
        self.reason = None
        self._stack_ref = stack_ref
        self._old = {}

    def _handler(self, signum, frame):
        if self.reason is not None and self._stack_ref():
            self._stack_ref().hurry = True
        self.reason = self.reason or signal.Signals(signum).name

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc):
        for sig, old in self._old.items():
            signal.signal(sig, old)


class _Progress:
    """One status line: scenario time and the largest current error of the followers.

    The error topics are subscribed raw and only the latest message of each is deserialized, when the line
    is drawn: the orchestrator shares the CPU with the nodes.
    """

    def __init__(self, stack: Stack, enabled: bool, stream=None):
        from rclpy.qos import QoSProfile
        self.stack, self.enabled = stack, enabled
        self.stream = stream or sys.stdout
        self.tty = self.stream.isatty()
        self._raw = {}
        self._last = 0.0
        self._written = False
        self._subs = []
        if enabled:
            from geometry_msgs.msg import Vector3Stamped
            self._type = Vector3Stamped
            self._subs = [stack.node.create_subscription(Vector3Stamped, topic, self._cb(robot), QoSProfile(depth=1),
                                                         raw=True)
                          for robot, topic in error_topics(stack.scenario).items()]

    def _cb(self, robot):
        def cb(data):
            self._raw[robot] = data
        return cb

    @property
    def errors(self) -> dict:
        from rclpy.serialization import deserialize_message
        out = {}
        for robot, data in list(self._raw.items()):
            msg = deserialize_message(data, self._type)
            out[robot] = math.hypot(msg.vector.x, msg.vector.y)
        return out

    def line(self) -> str:
        t, dur = self.stack.elapsed(), self.stack.scenario.duration
        errors = self.errors
        if errors:
            robot, err = max(errors.items(), key=lambda kv: kv[1])
            return f't = {min(max(t, 0.0), dur):6.2f} / {dur:g} s   max |e| = {err:.4f} m ({robot})'
        return f't = {min(max(t, 0.0), dur):6.2f} / {dur:g} s'

    def update(self, force=False) -> None:
        now = time.monotonic()
        if not self.enabled or (not force and now - self._last < (0.25 if self.tty else 5.0)):
            return
        self._last = now
        if self.tty:
            self.stream.write('\r' + self.line().ljust(60))
        else:
            self.stream.write(self.line() + '\n')
        self.stream.flush()
        self._written = True

    def end(self) -> None:
        if self.enabled:
            self.update(force=True)
            if self.tty and self._written:
                self.stream.write('\n')
                self.stream.flush()


def _finalize(stack: Stack, out_dir: Path, log) -> bool:
    """summary.json, the table and the analysis; False when the analysis failed."""
    from .sim import format_table
    if stack.bag is None:
        log('recording disabled: no summary')
        return True
    if not Path(storage_path(stack.bag)).exists():
        log(f'error: no bag was written ({stack.bag})')
        return False
    try:
        from . import analysis
    except ImportError:
        log('note: nmr_formation.analysis is not available: no summary.json, no analysis')
        return True
    ok = True
    try:
        summary = analysis.summary_from_bag(str(stack.bag))
        path = out_dir / 'summary.json'
        path.write_text(json.dumps(summary, indent=2) + '\n')
        truncated = analysis.describe_extent(summary.get('recording', {}))
        if truncated:
            log(truncated)
        log(format_table(summary))
        log(f'wrote {path}')
    except Exception as exc:         # noqa: BLE001 - report in one line, keep going
        log(f'error: summary of {stack.bag} failed: {exc.__class__.__name__}: {exc}')
        ok = False
    if hasattr(analysis, 'analyze'):
        try:
            analysis.analyze(str(stack.bag), str(out_dir))
        except Exception as exc:     # noqa: BLE001
            log(f'error: analysis of {stack.bag} failed: {exc.__class__.__name__}: {exc}')
            ok = False
    return ok


def run(scenario: Scenario, out_dir, domain_id: int | None = None, respawn: bool = False,
        progress: bool = True, ready_timeout: float = READY_TIMEOUT, max_respawns: int = MAX_RESPAWNS,
        compose: str = 'node', claim=None, host: str | None = None, transport=None,
        start_discovery_server: bool = False, foxglove: int | None = None) -> int:
    """Run the scenario as ROS processes; exit code per the module docstring.

    `out_dir` is claimed first (nmr_formation.outdir: new or empty, locked for the run; OutDirError, before
    anything starts, otherwise) unless the caller passes its `claim` of it."""
    from . import outdir
    age0 = process_age()
    held = claim if claim is not None else outdir.claim(out_dir, 'run', scenario.path)
    with held:
        try:
            code = _run(scenario, Path(out_dir), domain_id, respawn, progress, ready_timeout, max_respawns,
                        compose, age0, host, transport, start_discovery_server, foxglove)
        except OSError as err:              # e.g. the disk filled up: one line, the run failed
            print(f'error: {out_dir}: {err.strerror or err}' + (f' ({err.filename})' if err.filename else ''),
                  flush=True)
            code = 1
        held.state = 'done' if code == 0 else 'failed'
    return code


def _discovery_server(transport, out_dir: Path, log):
    """`--start-discovery-server`: Fast DDS's discovery server on this host, as a child of the run."""
    import subprocess
    from .network import server_command
    cmd, env = server_command(transport.discovery_server)
    fh = open(out_dir / 'logs' / 'discovery_server.log', 'wb', buffering=0)
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT, env=env,
                            preexec_fn=_preexec(os.getpid()), close_fds=True)
    log(f'discovery server on {transport.discovery_server} (pid {proc.pid}, log {fh.name})')
    return proc, fh


def _run(scenario: Scenario, out_dir: Path, domain_id, respawn, progress, ready_timeout, max_respawns,
         compose, age0, host=None, transport=None, start_discovery_server=False, foxglove=None) -> int:
    t0 = time.monotonic()

    def log(line):
        print(line, flush=True)

    stack = Stack(scenario, out_dir, domain_id, respawn, max_respawns, log, compose=compose, host=host,
                  transport=transport, foxglove=foxglove)
    server = None
    if start_discovery_server:
        server = _discovery_server(stack.transport, out_dir, log)
    log(f'ROS_DOMAIN_ID={stack.domain_id}')
    if host is not None:
        t = stack.transport
        log(f'host {host}: {len(stack.local_specs)} of {len(stack.specs)} nodes here; '
            + ('coordinator (publishes the start' + (', records)' if stack.bag else ')') if stack.coordinator
               else f'waits for the start from host {scenario.coordinator}')
            + '; discovery ' + (f'server {t.discovery_server}' if t.discovery_server else 'multicast (SUBNET)'))
    if foxglove is not None:
        from .live import HOST
        log(f'live view: Foxglove WebSocket ws://{HOST}:{foxglove} (Foxglove: Open connection > Foxglove WebSocket)')
    log(f'{scenario.task}, {scenario.feedback} feedback, {scenario.duration:g} s, clock {scenario.simulation.clock}: '
        f'{len(stack.specs)} nodes in {len(stack.children)} processes, logs in {out_dir / "logs"}')
    lockstep = scenario.simulation.clock == 'lockstep'
    completed = False
    ready_s = since_cmd = ran_s = None
    stop_reason = None
    with _Signals(lambda: stack) as sig:
        try:
            stack.ros_init()          # first: its discovery then overlaps the children's start-up
            stack.launch()
            from rclpy.executors import SingleThreadedExecutor
            executor = SingleThreadedExecutor(context=stack.context)
            executor.add_node(stack.node)
            stack.wait_ready(ready_timeout, should_stop=lambda: sig.reason is not None,
                             poll=lambda s: executor.spin_once(timeout_sec=s))
            ready_s = time.monotonic() - t0
            since_cmd = None if age0 is None else age0 + ready_s
            log(f'ready: {len(stack.specs)} nodes up and connected, {len(stack.pairs)} endpoint pairs matched in {ready_s:.2f} s'
                + (f' ({since_cmd:.2f} s since the command)' if since_cmd is not None else ''))
            prog = _Progress(stack, progress and not lockstep)   # lockstep: the clock's reports instead
            if stack.coordinator:
                stack.start()
            else:
                stack.await_start(ready_timeout, should_stop=lambda: sig.reason is not None,
                                  poll=lambda s: executor.spin_once(timeout_sec=s))
                log(f'start of run {stack.run_id} received from host {scenario.coordinator}')
            end = scenario.duration + END_MARGIN
            while True:
                executor.spin_once(timeout_sec=POLL)
                prog.update()
                stack.guards.poll(log)
                stack.watch_hosts(log)
                if not stack.coordinator and scenario.coordinator in stack.hosts_lost:
                    stop_reason = f'coordinator {scenario.coordinator} left'
                    break
                if lockstep and progress:
                    stack.lockstep.progress(log)
                stack.check_children()
                if stack.any_dead():
                    stop_reason = 'node died'
                    if lockstep:
                        _await_stall(stack, executor, log)
                    break
                if sig.reason is not None:
                    stop_reason = sig.reason
                    break
                if lockstep:
                    if stack.lockstep.done is not None:
                        completed, stop_reason = True, 'duration'
                        break
                    if stack.lockstep.stalled is not None and stack.resume_lockstep and stack.pending_resume():
                        stack.resume_pending(stack.lockstep.stalled)
                        continue
                    if stack.lockstep.stalled is not None and stack.resume_started is not None:
                        waited = time.monotonic() - stack.resume_started
                        if waited < RESUME_TIMEOUT:
                            continue                  # the restarted node is on its way
                        line = (f'{stack.lockstep.describe_stall()}; the restarted node did not resume within '
                                f'{RESUME_TIMEOUT:g} s')
                        stack.failures.append(line)
                        log(f'error: {line}')
                        stop_reason = 'stalled'
                        break
                    if stack.lockstep.stalled is not None and stack.lockstep.slow_stall(log):
                        continue                      # every node it waits on is alive and running: a slow step
                    if stack.lockstep.stalled is not None:
                        line = stack.lockstep.describe_stall()
                        stack.failures.append(line)
                        log(f'error: {line}')
                        stop_reason = 'stalled'
                        break
                elif stack.elapsed() >= end:
                    completed, stop_reason = True, 'duration'
                    break
            prog.end()
            ran_s = stack.elapsed()
            executor.remove_node(stack.node)
            if sig.reason is not None and not stack.any_dead():
                completed = True              # a user stop still finalizes
                log(f'stopped by {sig.reason} at t = {stack.elapsed():.2f} s')
        except StackError as exc:
            if str(exc) not in stack.failures:
                stack.failures.append(str(exc))
                log(f'error: {exc}')
        finally:
            codes = stack.shutdown()
            if server is not None:
                stop_processes([_ServerChild(server[0])], SHUTDOWN_TIMEOUT)
                server[1].close()
            if stack.guards is not None:
                stack.guards.drain()          # the nodes' last diagnostics, sent as they stopped
            stack.ros_close()
    for c in stack.pending_resume():
        line = f'node {c.name} died (exit code {c.returncode}) and was not restarted: the run ended first'
        stack.failures.append(line)
        log(f'error: {line}')
    died = {c.name for c in stack.children if c.deaths and c.popen is None}   # died and not restarted
    # A node that ran to the end but ignored SIGINT and SIGTERM at shutdown (an intermittent rclpy hang,
    # about one run in twenty here) is named, but does not fail a run whose recording is complete; the
    # recorder itself gets no such leniency.
    forced = {n: rc for n, rc in codes.items() if rc == -signal.SIGKILL and n not in died
              and stack.child(n).spec.executable != 'recorder'}
    for name in forced:
        log(f'warning: node {name} did not stop on SIGINT/SIGTERM and was killed at shutdown '
            f'(log: {stack.child(name).log_path})')
    bad = {n: rc for n, rc in codes.items() if rc != 0 and n not in died and n not in forced}
    for name, rc in bad.items():
        log(f'error: node {name} exited with code {rc} (log: {stack.child(name).log_path})')
    ok = completed and not stack.failures and not bad
    lost = recorder_lost(stack)
    if lost is not None:
        log(f'recording: messages DDS reported lost before they reached the recorder: {lost}')
    extra = {'clock': scenario.simulation.clock, 'compose': compose, 'duration': scenario.duration}
    if host is not None:
        extra.update(host=host, coordinator=scenario.coordinator, hosts_lost=stack.hosts_lost,
                     discovery_server=stack.transport.discovery_server)
    if stack.guards is not None:
        for line in stack.guards.lines():
            log(line)
        extra['input_guards'] = stack.guards.report()
    if lockstep:
        extra.update(stack.lockstep.rtf() if stack.lockstep is not None else {})
        if extra.get('real_time_factor'):
            log(f"real-time factor {extra['real_time_factor']:.2f}: {extra['sim_s']:g} s of simulation time in "
                f"{extra['wall_s']:.2f} s of wall time (start to last sample)")
    _write_run_json(stack, out_dir, ready_s, since_cmd, stop_reason, codes, ok, lost, extra)
    if stack.start_ns is not None and ran_s is not None and ran_s <= 0.0:
        log('stopped before the start instant: the bag holds no motion, so there is no summary or analysis')
    elif stack.start_ns is not None and stack.coordinator:
        ok = _finalize(stack, out_dir, log) and ok
    log(f'run {"completed" if ok else "FAILED"} in {time.monotonic() - t0:.1f} s; bag: {stack.bag}')
    return 0 if ok else 1


class _ServerChild:
    """The discovery server's Popen as stop_processes sees a Child."""

    def __init__(self, popen):
        self.popen, self.name = popen, 'discovery_server'

    def alive(self) -> bool:
        return self.popen.poll() is None

    def signal(self, sig) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                self.popen.send_signal(sig)


def recorder_lost(stack: Stack) -> str | None:
    """The recorder's final count of messages lost on the way to it ('none', or 'N (topic: n, ...)'), from
    its log; None when it wrote none (killed, or not recording)."""
    from .nodes.recorder import Recorder
    for c in stack.children:
        if c.spec.executable == 'recorder' and c.log_path.exists():
            return Recorder.lost_from_log(c.log_path.read_text(errors='replace'))
    return None


def _await_stall(stack: Stack, executor, log, timeout: float = 1.6) -> None:
    """A node died in a lockstep run: wait for the clock's stall report (<= its stall_timeout) to name the
    step it stopped at."""
    deadline = time.monotonic() + timeout
    while stack.lockstep.stalled is None and stack.lockstep.done is None and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=POLL)
    if stack.lockstep.stalled is not None:
        line = stack.lockstep.describe_stall()
        stack.failures.append(line)
        log(f'error: {line}')


def _write_run_json(stack: Stack, out_dir: Path, ready_s, since_cmd, stop_reason, codes, ok,
                    lost: str | None = None, extra: dict | None = None) -> None:
    info = {'run_id': stack.run_id, 'domain_id': stack.domain_id, 'start_ns': stack.start_ns,
            'ready_s': ready_s, 'ready_since_command_s': since_cmd, 'stop_reason': stop_reason,
            'bag': str(stack.bag) if stack.bag else None, 'ok': ok, 'exit_codes': codes,
            'failures': stack.failures, 'restarts': {c.name: c.restarts for c in stack.children if c.restarts},
            'slow_steps': stack.slow_steps, 'recording_lost': lost, 'commands': {s.fqn: s.cmd for s in stack.specs}, **(extra or {})}
    (out_dir / 'run.json').write_text(json.dumps(info, indent=2) + '\n')
