"""The orchestrator's watch of a lockstep run: the clock's reports, stalls, slow steps, respawn limits.

The clock node (nodes/lockstep_clock.py) reports on /formation/lockstep: progress, done, stalled (with the
robots whose acknowledgement it waits for).  `LockstepWatch` keeps the last report and names the node a
stall waits on: dead, frozen (stopped), or alive and running, in which case the run waits up to
`SLOW_STALL_LIMIT` s (a loaded machine) before it fails.  docs/interfaces.md, "Lockstep simulation time".
"""
from __future__ import annotations

import json
import time

from .interfaces import STATUS_TOPIC
from .processes import POLL, process_state

RESUME_TIMEOUT = 60.0         # s (wall) for a node restarted in lockstep to rejoin (start-up, discovery, restore)
SLOW_STALL_LIMIT = 30.0       # s (wall) a lockstep step may wait on live, running nodes (a loaded machine) before
                              # the run fails; a dead or frozen node fails it at the clock's first stall report
RESUMABLE = ('robot_sim', 'formation_controller', 'hgo_observer', 'leader_reference')   # lockstep --respawn


def _runs_one_of(spec, robots) -> bool:
    """Whether a node's (or a composed process's) spec runs a node of one of `robots`, the recorder being
    'recorder' there (a stall report's `missing`)."""
    if spec.executable == 'recorder':
        return 'recorder' in robots
    return bool(({m.robot for m in spec.members} | {spec.robot}) & set(robots))


class LockstepWatch:
    """The orchestrator's view of a lockstep run: the clock node's reports on /formation/lockstep (progress,
    done, stalled; nodes/lockstep_clock.py), and which node a stall waits on."""

    def __init__(self, stack):            # stack.Stack
        from std_msgs.msg import String

        from .interfaces import STATUS_QOS
        self.stack = stack
        self.t, self.step = 0.0, 0
        self.done = self.stalled = None
        self.done_wall = None
        self._slow_since = self._slow_checked = None   # wall time a stall on live nodes began to be waited out
        self._printed = 0.0
        stack.node.create_subscription(String, STATUS_TOPIC, self._on_status, STATUS_QOS)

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
        most SLOW_STALL_LIMIT s: a loaded machine, not a fault (a busy recorder, say, can take longer than
        the clock's 1 s stall timeout over a sample).  Said once per stall; the wait goes into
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
            if not _runs_one_of(c.spec, robots):
                continue
            state = None if c.popen is None else process_state(c.popen.pid)
            if c.popen is None or c.poll() is not None or state in (None, 'Z', 'X'):
                bad.append(f'{c.name} (dead)')
            elif state in ('T', 't'):
                bad.append(f'{c.name} (frozen: stopped)')
            else:
                others.append(c.name)
        if self.stack.host is not None:          # across hosts: another host's nodes, by the graph
            nodes = self.stack.graph_nodes()
            for spec in self.stack.specs:
                if self.stack.host_of.get(spec.fqn) in (None, self.stack.host) or not _runs_one_of(spec, robots):
                    continue
                if spec.fqn in nodes:
                    others.append(spec.fqn)
                else:
                    bad.append(f'{spec.fqn} (gone from the graph)')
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


def await_stall(stack, executor, timeout: float = 1.6) -> None:
    """A node died in a lockstep run: wait for the clock's stall report (<= its stall_timeout) to name the
    step it stopped at."""
    deadline = time.monotonic() + timeout
    while stack.lockstep.stalled is None and stack.lockstep.done is None and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=POLL)
    if stack.lockstep.stalled is not None:
        stack.fail(stack.lockstep.describe_stall())
