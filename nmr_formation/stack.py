"""The processes of one scenario and the orchestrator's own rclpy node: `Stack`.

`Stack` starts the children of `launch_plan.plan` (processes.Child), waits until the ROS graph shows every
node and every expected publisher/subscriber pair and every node reports its subscriptions matched, and,
across hosts, every host's orchestrator has published the same scenario digest on /formation/hosts
(`wait_ready`, from readiness.Readiness; scenario.digest), publishes /formation/scenario and /formation/start (`start`: the start protocol of
docs/interfaces.md), watches the children (respawn, lockstep resume) and stops them in launch order.
"""
from __future__ import annotations

import json
import os
import secrets
import sys
import time
from pathlib import Path

from .interfaces import (DIAGNOSTICS_TOPIC, HOSTS_TOPIC, MATCHED_OUTPUTS_KEY, ORCHESTRATOR, SCENARIO_TOPIC,
                         SNAPSHOT_TOPIC, START_LEAD, START_TOPIC, UNMATCHED_KEY, UNMATCHED_TOPICS_KEY,
                         orchestrator_fqn, parse_matched)
from .launch_plan import NodeSpec, bag_path, expected_pairs, plan, processes
from .lockstep_watch import RESUMABLE, LockstepWatch
from .network import Transport, check_domain_id, child_env, pick_domain_id
from .processes import SHUTDOWN_TIMEOUT, Child, StackError, stop_processes
from .scenario import RECORDER, Scenario
from .graph_names import EndpointNames
from .host_check import HostDigests
from .readiness import Readiness

MAX_RESPAWNS = 3


def host_of_spec(scenario: Scenario, spec: NodeSpec) -> str | None:
    """The host that runs a node across hosts: its robot's, the recorder's for the recorder, the
    coordinator's for the lockstep clock (it steps the run that host starts)."""
    if spec.executable == 'recorder':
        return scenario.host_of(RECORDER)
    if spec.executable == 'lockstep_clock':
        return scenario.coordinator
    return scenario.host_of(spec.robot)


def live_view_spec(scenario: Scenario, port: int) -> NodeSpec:
    """The live view's process (nmr_formation.live): a subscriber outside the plan and in no control path, so
    not `required`: the run survives its death."""
    from .live import live_topics
    return NodeSpec('live_view', 'live_view', '/', None, {}, required=False, cmd=[
        sys.executable, '-m', 'nmr_formation.live', '--port', str(int(port)),
        '--ros-args', '-r', '__node:=live_view', '-p', f'topics:={json.dumps(live_topics(scenario))}'])


class Stack(Readiness):
    """The processes of one scenario plus the orchestrator's own rclpy node (`/orchestrator`).

    Used by `run()` and by the test harness.  Lifecycle: `launch()` (processes), `ros_init()` (context,
    node, /formation/* publishers), `wait_ready()`, `start()`, `check_children()` while running,
    `shutdown()` (launch order; returns the exit codes), `ros_close()`.  `close()` does the last two.
    """

    def __init__(self, scenario: Scenario, out_dir, domain_id: int | None = None, respawn: bool = False,
                 max_respawns: int = MAX_RESPAWNS, log=None, shutdown_timeout: float = SHUTDOWN_TIMEOUT,
                 compose: str = 'node', host: str | None = None, transport=None,
                 foxglove: int | None = None):
        self.scenario = scenario
        self.out_dir = Path(out_dir).resolve()         # children get absolute paths only
        self.out_dir.mkdir(parents=True, exist_ok=True)
        (self.out_dir / 'logs').mkdir(exist_ok=True)
        self.coordinator = host is None or host == scenario.coordinator   # publishes the start, records
        # --foxglove: the recorder serves the live view where there is one (nmr_formation.live)
        served_by_recorder = foxglove is not None and scenario.recording.enabled and self.coordinator
        self.specs = plan(scenario, self.out_dir, foxglove=foxglove if served_by_recorder else None)
        self.pairs = expected_pairs(self.specs)
        self.domain_id = check_domain_id(int(domain_id)) if domain_id else pick_domain_id()
        # across hosts (`--host`): this host starts only its own nodes, but waits for every host's (self.specs)
        self.host = host
        self.transport = transport or Transport(lan=host is not None)
        self.host_of = {s.fqn: host_of_spec(scenario, s) for s in self.specs} if host is not None else {}
        self.local_specs = [s for s in self.specs if host is None or self.host_of[s.fqn] == host]
        self.hosts_lost: dict[str, float] = {}    # host -> scenario time its nodes left the graph
        self.hosts_seen: set[str] = set()         # other hosts with a node seen in this host's graph (watch_hosts)
        # across hosts: this host's digest of the effective scenario and the other hosts' (host_check)
        # the node of each endpoint, also after the graph forgot it (a participant dropped by lease, found again)
        self.names = EndpointNames()
        self.graph_unnamed: set[bytes] = set()       # endpoint GIDs there with no node name (graph_status)
        self.graph_participants = (0, 0)             # participants there with node names, without
        self.graph_nodes_last: set[str] = set()
        self.ready_behind: list[str] = []            # another host: what its graph lacked when the start came
        self.digests = HostDigests(scenario, host, compose, self.names) if host is not None else None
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
        if foxglove is not None and not served_by_recorder:
            self.children.append(Child(live_view_spec(scenario, foxglove), self.out_dir / 'logs' / 'live_view.log'))
        self.bag = (bag_path(scenario, self.out_dir) if scenario.recording.enabled and self.coordinator
                    else None)
        if self.bag is not None and host is not None:      # the bag holds every host's digest before the start
            from .launch_plan import Pair
            recorder = next(s.fqn for s in self.specs if s.executable == 'recorder')
            self.pairs += [Pair(HOSTS_TOPIC, orchestrator_fqn(h, h == scenario.coordinator), recorder)
                           for h in scenario.hosts]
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

    def fail(self, line: str, log=None) -> None:
        """A failure of the run: kept (run.json `failures`) and logged as an error."""
        self.failures.append(line)
        (log or self.log)(f'error: {line}')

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
            elif not c.spec.required:
                line = (f'warning: {c.describe()} died with exit code {rc} (log: {c.log_path}); it is in no control '
                        f'path: the run goes on without it')
                self.log(line)
                c.returncode, c.popen = rc, None
                c.close_log()
            else:
                line = f'{c.describe()} died with exit code {rc} (log: {c.log_path})'
                self.fail(line)
                c.returncode, c.popen = rc, None
                c.close_log()
        return dead

    def any_dead(self) -> bool:
        return any(c.popen is None and c.deaths and not c.pending_resume and c.spec.required
                   for c in self.children)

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
                self.fail(line)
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
        from rclpy.signals import SignalHandlerOptions
        from std_msgs.msg import Header, String
        self.transport.apply(os.environ, super_client=True)
        if not self.coordinator:                         # the start comes from the coordinator's /orchestrator
            node_name = orchestrator_fqn(self.host, False).lstrip('/')
        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=self.domain_id, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node(node_name, context=self.context)
        from .interfaces import DIAGNOSTICS_QOS, LATCHED_QOS as latched
        if self.coordinator:
            self._scenario_pub = self.node.create_publisher(String, SCENARIO_TOPIC, latched)
            self._start_pub = self.node.create_publisher(Header, START_TOPIC, latched)
        else:
            self.start_msg = None

            def on_start(msg):
                self.start_msg = self.start_msg or msg
            self.node.create_subscription(Header, START_TOPIC, on_start, latched)
        if self.host is not None:
            self._hosts_pub = self.node.create_publisher(String, HOSTS_TOPIC, latched)
            self._hosts_pub.publish(String(data=json.dumps({'host': self.host, 'coordinator': self.coordinator,
                                                            'scenario': str(self.scenario.path), **self.digests.own})))
            from .interfaces import HOSTS_READER_QOS
            self.node.create_subscription(String, HOSTS_TOPIC, self.digests.on_message, HOSTS_READER_QOS)
        from diagnostic_msgs.msg import DiagnosticArray

        self.unmatched = {}               # node FQN -> its last `unmatched_inputs` (nodes.common.ShellNode)
        self.unmatched_topics = {}        # node FQN -> its last `unmatched_topics`
        self.matched_outputs = {}         # node FQN -> {topic: readers its publisher has matched}

        def on_diagnostics(msg):
            for status in msg.status:
                for kv in status.values:
                    if kv.key == UNMATCHED_KEY:
                        self.unmatched[status.name] = int(kv.value)
                    elif kv.key == UNMATCHED_TOPICS_KEY:
                        self.unmatched_topics[status.name] = kv.value
                    elif kv.key == MATCHED_OUTPUTS_KEY:
                        self.matched_outputs[status.name] = parse_matched(kv.value)
        self.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, on_diagnostics, DIAGNOSTICS_QOS)
        if self.scenario.simulation.clock == 'lockstep':
            self.lockstep = LockstepWatch(self)
        from .guard_watch import GuardWatch
        self.guards = GuardWatch(self, planned=[s.fqn for s in self.specs]
                                 + [orchestrator_fqn(h, False) for h in (self.scenario.hosts or {})])

    def ros_close(self) -> None:
        import rclpy
        if self.node is not None:
            self.node.destroy_node()
            self.node = None
        if self.context is not None:
            rclpy.try_shutdown(context=self.context)
            self.context = None

    def watch_hosts(self, log) -> None:
        """Across hosts, while running: name each other host whose nodes all left the graph (crashed, off
        the network: their participants' leases expired) once; the run goes on with the rest."""
        if self.host is None:
            return
        now = time.monotonic()
        if now - getattr(self, '_hosts_checked', 0.0) < 1.0:
            return
        self._hosts_checked = now
        nodes = self.graph_nodes()
        for h in self.scenario.hosts:
            if h == self.host or h in self.hosts_lost:
                continue
            theirs = [fqn for fqn, on in self.host_of.items() if on == h]
            gone = [fqn for fqn in theirs if fqn not in nodes]
            if len(gone) < len(theirs):
                self.hosts_seen.add(h)
            # a host this one never saw (it followed the coordinator's start with its view behind) has not left
            if theirs and len(gone) == len(theirs) and h in self.hosts_seen:
                self.hosts_lost[h] = round(self.elapsed(), 2)
                line = f'host {h} left the run at t = {self.elapsed():.2f} s: its nodes {", ".join(gone)} are gone'
                self.fail(line, log)

    def await_start(self, timeout: float, should_stop, poll) -> int:
        """A host other than the coordinator: wait for the coordinator's /formation/start; the start ns."""
        t0 = time.monotonic()
        while self.start_msg is None:
            self.check_waiting(should_stop, 'the start')
            if self.digests is not None:
                self.digests.check_before_start(self.node)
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
        nodes = self.graph_nodes()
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
