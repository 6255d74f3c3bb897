"""The orchestrator's view of the input guards (docs/interfaces.md, "Input guards").

* Foreign publishers: every `GRAPH_CHECK_PERIOD` s during a run the orchestrator lists the publishers of
  every topic in the graph and flags those whose node it did not start (not in the plan, not itself):
  DDS without security cannot stop them, but the run names them (a `warning:` line when first seen) and
  keeps them in run.json (`input_guards.foreign_publishers`: topic, node, first seen at scenario time t).
  /rosout and /parameter_events are left out: every ROS node, `ros2 topic echo` included, publishes them.
* The nodes' counters: what each node reports on /diagnostics of `nodes.common.GUARD_COUNTERS`
  (rejected_jump, jump_reinit, over_limit_commands) and of `extra_publishers` (the most it reported), as
  last received; the nodes publish a last status when they stop, which `drain()` takes after the shutdown.
  Kept in run.json (`input_guards.refused`, `totals`, `extra_publishers`) and printed at the end.
"""
from __future__ import annotations

import time

from .interfaces import DIAGNOSTICS_TOPIC, EXTRA_PUBLISHERS_KEY, ORCHESTRATOR, PARAMETER_EVENTS, ROSOUT, endpoint_fqn

GRAPH_CHECK_PERIOD = 1.0             # s of wall time between two looks at the graph
IGNORED_TOPICS = (ROSOUT, PARAMETER_EVENTS)


class GuardWatch:
    """Subscribes /diagnostics on the orchestrator's node and looks at the graph (`poll`)."""

    def __init__(self, stack, planned=None):
        from diagnostic_msgs.msg import DiagnosticArray

        from .interfaces import DIAGNOSTICS_QOS
        from .nodes.common import GUARD_COUNTERS
        self.stack = stack
        self.planned = set(planned if planned is not None else (s.fqn for s in stack.specs)) | {ORCHESTRATOR}
        self.counters: dict[str, dict] = {}      # node -> {counter: last reported value}
        self.extra: dict[str, int] = {}          # node -> most extra publishers it reported on its inputs
        self.foreign: dict[tuple, float] = {}    # (topic, node) -> scenario time first seen
        self._next = 0.0
        keys, extra_key = set(GUARD_COUNTERS), EXTRA_PUBLISHERS_KEY

        def on_diagnostics(msg):
            for status in msg.status:
                for kv in status.values:
                    try:
                        if kv.key in keys:
                            self.counters.setdefault(status.name, {})[kv.key] = int(kv.value)
                        elif kv.key == extra_key:
                            self.extra[status.name] = max(self.extra.get(status.name, 0), int(kv.value))
                    except ValueError:
                        pass
        self._sub = stack.node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, on_diagnostics,
                                                   DIAGNOSTICS_QOS)

    def poll(self, log=None, force: bool = False) -> list[tuple]:
        """Look at the graph (at most every GRAPH_CHECK_PERIOD s unless `force`); the foreign publishers
        seen for the first time, each logged as a warning."""
        now = time.monotonic()
        if not force and now < self._next:
            return []
        self._next = now + GRAPH_CHECK_PERIOD
        node = self.stack.node
        names = getattr(self.stack, 'names', None)      # graph_names.EndpointNames: forgotten names too
        fqn = names.fqn if names is not None else lambda info, *_: endpoint_fqn(info)
        new = []
        try:
            for topic, _ in node.get_topic_names_and_types():
                if topic in IGNORED_TOPICS:
                    continue
                for info in node.get_publishers_info_by_topic(topic):
                    who = fqn(info, topic, 'pub')
                    if who not in self.planned and (topic, who) not in self.foreign:
                        self.foreign[(topic, who)] = round(self.stack.elapsed(), 3)
                        new.append((topic, who))
        except Exception:  # noqa: BLE001 - the graph is gone (shutdown)
            return new
        for topic, who in new:
            if log is not None:
                log(f'warning: foreign publisher {who} on {topic}: not started by this run (first seen at '
                    f't = {self.foreign[(topic, who)]:.2f} s); the nodes refuse its samples that jump')
        return new

    def drain(self, seconds: float = 0.5) -> None:
        """Take the diagnostics still queued (the nodes' last ones, published as they stopped)."""
        from rclpy.executors import SingleThreadedExecutor
        if self.stack.context is None or self.stack.node is None:
            return
        executor = SingleThreadedExecutor(context=self.stack.context)
        executor.add_node(self.stack.node)
        deadline = time.monotonic() + seconds
        try:
            while time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
        finally:
            executor.remove_node(self.stack.node)
            executor.shutdown(timeout_sec=0.5)

    def report(self) -> dict:
        """run.json's `input_guards`."""
        refused = {n: {k: v for k, v in c.items() if v} for n, c in sorted(self.counters.items())}
        refused = {n: c for n, c in refused.items() if c}
        totals: dict[str, int] = {}
        for c in refused.values():
            for k, v in c.items():
                totals[k] = totals.get(k, 0) + v
        return {'refused': refused, 'totals': totals,
                'extra_publishers': {n: v for n, v in sorted(self.extra.items()) if v},
                'foreign_publishers': [{'topic': t, 'node': n, 'first_seen_s': s}
                                       for (t, n), s in sorted(self.foreign.items())]}

    def lines(self) -> list[str]:
        """What the end of a run prints (nothing when nothing happened)."""
        rep = self.report()
        out = []
        for counter, total in sorted(rep['totals'].items()):
            who = ', '.join(f'{n} {c[counter]}' for n, c in rep['refused'].items() if counter in c)
            out.append(f'input guards: {counter} {total} ({who})')
        if rep['foreign_publishers']:
            out.append('input guards: foreign publishers ' + ', '.join(
                f"{f['node']} on {f['topic']}" for f in rep['foreign_publishers']))
        if rep['extra_publishers']:
            out.append('input guards: nodes that saw more publishers on an input than planned: ' + ', '.join(
                rep['extra_publishers']))
        return out
