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

The layers below, each used only from above: `stack` (the processes of the scenario and the
orchestrator's node: readiness, the start protocol, respawn, shutdown), `lockstep_watch` (the clock's
reports, stalls), `processes` (the child processes, ROS-free), `network` (domain ids, DDS transport and
the children's environment, ROS-free), `interfaces` (topic names, message types, QoS).

Processes
    Every child runs `python -m nmr_formation.nodes.<exe> --ros-args ...` in its own process group, and
    dies with the orchestrator (`processes.die_with_parent`).  stdout and stderr of each go to
    `out_dir/logs/<robot>_<node>.log`.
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

import json
import math
import signal
import sys
import threading
import time
from pathlib import Path

from .bag import storage_path
from .cpu import SATURATED, CpuMeter
from .launch_plan import error_topics
from . import network
from .lockstep_watch import RESUME_TIMEOUT, await_stall
from .network import SAFE_DOMAIN_IDS, SAFE_DOMAIN_TEXT, child_env, pick_domain_id, use_fleet_transport
from .processes import POLL, SHUTDOWN_TIMEOUT, ServerChild, StackError, process_age, stop_processes
from .scenario import Scenario
from .readiness import READY_TIMEOUT
from .stack import MAX_RESPAWNS, Stack

END_MARGIN = 0.25             # s run past `duration` so the bag covers the sample at t = duration

# `run` and what the CLI, the tests and the benchmarks take from here (defined in network, stack)
__all__ = ['run', 'recorder_lost', 'READY_TIMEOUT', 'SAFE_DOMAIN_IDS', 'SAFE_DOMAIN_TEXT', 'Stack', 'StackError',
           'child_env', 'pick_domain_id', 'use_fleet_transport']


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

    The orchestrator shares the CPU with the nodes, so the error topics (one message per follower and
    control period) are not taken as they come: their subscriptions (depth 1, raw) are on a node of their
    own that the run's executor does not spin; when the line is drawn, that node is spun until nothing is
    pending, which takes the newest message of each topic, and only those are deserialized.
    """

    def __init__(self, stack: Stack, enabled: bool, stream=None):
        from .interfaces import LATEST_QOS
        self.stack, self.enabled = stack, enabled
        self.stream = stream or sys.stdout
        self.tty = self.stream.isatty()
        self._raw = {}
        self._last = 0.0
        self._written = False
        self._node = self._executor = None
        if enabled:
            import rclpy
            from geometry_msgs.msg import Vector3Stamped
            from rclpy.executors import SingleThreadedExecutor
            self._type = Vector3Stamped
            self._node = rclpy.create_node(f'{stack.node.get_name()}_progress', context=stack.context)
            for robot, topic in error_topics(stack.scenario).items():
                self._node.create_subscription(Vector3Stamped, topic, self._cb(robot), LATEST_QOS, raw=True)
            self._executor = SingleThreadedExecutor(context=stack.context)
            self._executor.add_node(self._node)

    def _cb(self, robot):
        def cb(data):
            self._raw[robot] = data
        return cb

    def _take(self) -> None:
        """The newest pending message of every error topic (at most one each: depth 1)."""
        for _ in range(2 * len(error_topics(self.stack.scenario)) + 1):
            before = dict(self._raw)
            self._executor.spin_once(timeout_sec=0.0)
            if self._raw == before:
                return

    @property
    def errors(self) -> dict:
        from rclpy.serialization import deserialize_message
        if self._executor is not None:
            self._take()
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
            self._executor.shutdown(timeout_sec=1.0)
            self._node.destroy_node()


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
    ok, loaded = True, None
    try:
        run = analysis.load_run(str(stack.bag))
        summary = analysis.summary_from_run(run)
        loaded = (run, dict(summary))             # analyze adds its claims to a copy
        path = out_dir / 'summary.json'
        path.write_text(json.dumps(summary, indent=2) + '\n')
        truncated = analysis.describe_extent(summary.get('recording', {}))
        if truncated:
            log(truncated)
        gaps = analysis.describe_gaps(summary.get('recording', {}))
        if gaps:                     # a lockstep run promises every sample: one missing fails the run
            log(f'error: {gaps}')
            ok = False
        log(format_table(summary))
        log(f'wrote {path}')
    except Exception as exc:         # noqa: BLE001 - report in one line, keep going
        log(f'error: summary of {stack.bag} failed: {exc.__class__.__name__}: {exc}')
        ok = False
    if hasattr(analysis, 'analyze'):
        try:
            analysis.analyze(str(stack.bag), str(out_dir), loaded=loaded)   # the recording read once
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


def _run(scenario: Scenario, out_dir: Path, domain_id, respawn, progress, ready_timeout, max_respawns,
         compose, age0, host=None, transport=None, start_discovery_server=False, foxglove=None) -> int:
    t0 = time.monotonic()

    def log(line):
        print(line, flush=True)

    stack = Stack(scenario, out_dir, domain_id, respawn, max_respawns, log, compose=compose, host=host,
                  transport=transport, foxglove=foxglove)
    server = None
    if start_discovery_server:
        server = network.start_discovery_server(stack.transport, out_dir, log)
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
    ready_s = since_cmd = ran_s = cpu_busy = None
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
            since = f' ({since_cmd:.2f} s since the command)' if since_cmd is not None else ''
            if stack.ready_behind:
                log(f'warning: the start came from host {scenario.coordinator} before this host saw the whole graph; '
                    'it follows the coordinator, which saw every node ready; this host lacked: '
                    + '; '.join(stack.ready_behind))
                log(f'ready: started by the coordinator (host {scenario.coordinator}) in {ready_s:.2f} s{since}')
            else:
                log(f'ready: {len(stack.specs)} nodes up and connected, {len(stack.pairs)} endpoint pairs matched in '
                    f'{ready_s:.2f} s{since}')
            if host is not None:
                log(f'scenario digest {stack.digests.own["sha256"][:12]}, the same on host'
                    f'{"s" if len(stack.digests.hosts()) > 1 else ""} {", ".join(stack.digests.hosts())}')
            prog = _Progress(stack, progress and not lockstep)   # lockstep: the clock's reports instead
            meter = CpuMeter()                                 # the machine over the motion (nmr_formation.cpu)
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
                        await_stall(stack, executor)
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
                        stack.fail(f'{stack.lockstep.describe_stall()}; the restarted node did not resume within '
                                   f'{RESUME_TIMEOUT:g} s')
                        stop_reason = 'stalled'
                        break
                    if stack.lockstep.stalled is not None and stack.lockstep.slow_stall(log):
                        continue                      # every node it waits on is alive and running: a slow step
                    if stack.lockstep.stalled is not None:
                        stack.fail(stack.lockstep.describe_stall())
                        stop_reason = 'stalled'
                        break
                elif stack.elapsed() >= end:
                    completed, stop_reason = True, 'duration'
                    break
            prog.end()
            ran_s = stack.elapsed()
            cpu_busy = meter.busy()
            cpu_busy = None if cpu_busy is None else round(cpu_busy, 3)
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
                stop_processes([ServerChild(server[0])], SHUTDOWN_TIMEOUT)
                server[1].close()
            if stack.guards is not None:
                stack.guards.drain()          # the nodes' last diagnostics, sent as they stopped
            stack.ros_close()
    for c in stack.pending_resume():
        stack.fail(f'node {c.name} died (exit code {c.returncode}) and was not restarted: the run ended first')
    died = {c.name for c in stack.children if c.deaths and c.popen is None}   # died and not restarted
    # A node that ran to the end but ignored SIGINT and SIGTERM at shutdown (rclpy can hang in its
    # teardown) is named, but does not fail a run whose recording is complete; the recorder itself gets no
    # such leniency: its bag is the result.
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
    extra = {'clock': scenario.simulation.clock, 'compose': compose, 'duration': scenario.duration,
             'cpu_busy': cpu_busy}
    if cpu_busy is not None and cpu_busy >= SATURATED and not lockstep:
        log(f'note: the cores were {100 * cpu_busy:.0f} % busy during the run: in wall-clock time the nodes '
            f'then run below their rates, and the errors show the machine as much as the laws '
            f'(a run with --clock lockstep does not depend on it)')
    if host is not None:
        extra.update(host=host, coordinator=scenario.coordinator, hosts_lost=stack.hosts_lost,
                     discovery_server=stack.transport.discovery_server, scenario_digest=stack.digests.own,
                     host_digests={h: m['sha256'] for h, m in stack.digests.received.items()},
                     names_recovered=sorted(stack.names.recovered),   # nodes the graph forgot (graph_names)
                     ready_behind=stack.ready_behind)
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


def recorder_lost(stack: Stack) -> str | None:
    """The recorder's final count of messages lost on the way to it ('none', or 'N (topic: n, ...)'), from
    its log; None when it wrote none (killed, or not recording)."""
    from .nodes.recorder import Recorder
    for c in stack.children:
        if c.spec.executable == 'recorder' and c.log_path.exists():
            return Recorder.lost_from_log(c.log_path.read_text(errors='replace'))
    return None


def _write_run_json(stack: Stack, out_dir: Path, ready_s, since_cmd, stop_reason, codes, ok,
                    lost: str | None = None, extra: dict | None = None) -> None:
    info = {'run_id': stack.run_id, 'domain_id': stack.domain_id, 'start_ns': stack.start_ns,
            'ready_s': ready_s, 'ready_since_command_s': since_cmd, 'stop_reason': stop_reason,
            'bag': str(stack.bag) if stack.bag else None, 'ok': ok, 'exit_codes': codes,
            'failures': stack.failures, 'restarts': {c.name: c.restarts for c in stack.children if c.restarts},
            'slow_steps': stack.slow_steps, 'recording_lost': lost, 'commands': {s.fqn: s.cmd for s in stack.specs}, **(extra or {})}
    (out_dir / 'run.json').write_text(json.dumps(info, indent=2) + '\n')
