"""One scenario across hosts: each host's digest of its effective scenario, compared before the start.

Every `run --host` orchestrator publishes its digest (scenario.digest) on HOSTS_TOPIC.  `HostDigests` keeps
the other hosts' messages and decides, before the start, whether this host may go on: the coordinator
compares every other host's digest with its own, another host the coordinator's.  A mismatch is a
StackError naming the hosts and the sections that differ.  Another host waits MISMATCH_LINGER s after the
coordinator's digest before it refuses, so that the coordinator has its digest too and names it (rather
than reporting a host that never joined); it also stops once the coordinator's orchestrator has left the
graph (it refused to start, or failed).  Plain Python but for the graph query in `coordinator_gone`.
"""
from __future__ import annotations

import json
import time

from .interfaces import HOSTS_TOPIC, ORCHESTRATOR, endpoint_fqn
from .processes import StackError
from .scenario import Scenario
from .scenario.digest import differing, mismatch_line, scenario_digest

COORDINATOR_GRACE = 5.0       # s after the coordinator's digest came within which the graph shows its node
MISMATCH_LINGER = 2.0         # s another host stays after the coordinator's digest came before it refuses
GRAPH_CHECK_PERIOD = 0.5      # s between two looks at the graph for the coordinator's orchestrator


class CoordinatorGone(StackError):
    """Another host: the coordinator's orchestrator left the graph before this host had the start."""


class HostDigests:
    """This host's digest (`own`) and the other hosts' messages (`received`: host -> message)."""

    def __init__(self, scenario: Scenario, host: str, compose: str, names=None):
        self.scenario, self.host = scenario, host
        self.names = names                    # graph_names.EndpointNames of the orchestrator, if any
        self.coordinator = host == scenario.coordinator
        self.own = scenario_digest(scenario, compose)
        self.received: dict[str, dict] = {}
        self.coordinator_seen = False         # another host: the coordinator's orchestrator was in the graph
        self.coordinator_heard = None         # ... monotonic time its digest came
        self._checked = 0.0

    def on_message(self, msg) -> None:
        """A HOSTS_TOPIC message: kept by host name; anything else is ignored (a message that is not such
        JSON, this host's own, a host the scenario does not have)."""
        try:
            info = json.loads(msg.data)
            host = info['host']
            ok = isinstance(info['sha256'], str) and isinstance(info['sections'], dict)
        except (ValueError, TypeError, KeyError):
            return
        if ok and host != self.host and host in (self.scenario.hosts or {}):
            self.received[host] = info
            if host == self.scenario.coordinator and self.coordinator_heard is None:
                self.coordinator_heard = time.monotonic()

    def hosts(self) -> list[str]:
        """The hosts whose digest this one compares with its own: every other host on the coordinator, the
        coordinator on the others."""
        if self.coordinator:
            return [h for h in self.scenario.hosts if h != self.host]
        return [self.scenario.coordinator]

    def missing(self) -> list[str]:
        return [h for h in self.hosts() if h not in self.received]

    def mismatch(self) -> str | None:
        """One line naming the hosts (of those heard from) whose effective scenario differs from this host's,
        and the sections that differ; None when all agree."""
        differ = {h: differing(self.own, self.received[h]) for h in self.hosts() if h in self.received}
        differ = {h: names for h, names in differ.items() if names}
        return mismatch_line(differ, self.scenario.coordinator, self.host) if differ else None

    def coordinator_gone(self, node) -> bool:
        """Another host: the coordinator's orchestrator (its HOSTS_TOPIC writer) has left the graph after it
        was in it, or after its digest came; looked at every GRAPH_CHECK_PERIOD s at most.  The graph learns
        of a node apart from its data (rmw's discovery info): a digest received counts only once the graph had
        COORDINATOR_GRACE s to show its writer."""
        if self.coordinator or node is None:
            return False
        now = time.monotonic()
        if now - self._checked < GRAPH_CHECK_PERIOD:
            return False
        self._checked = now
        fqn = self.names.fqn if self.names is not None else lambda e, *_: endpoint_fqn(e)
        here = any(fqn(e, HOSTS_TOPIC, 'pub') == ORCHESTRATOR for e in node.get_publishers_info_by_topic(HOSTS_TOPIC))
        self.coordinator_seen = self.coordinator_seen or here
        heard_long_ago = self.coordinator_heard is not None and now - self.coordinator_heard > COORDINATOR_GRACE
        return not here and (self.coordinator_seen or heard_long_ago)

    def check_before_start(self, node) -> None:
        """StackError when this host must not start: a mismatch with every digest in (another host: once
        MISMATCH_LINGER s have passed since the coordinator's), or the coordinator gone."""
        mismatch = self.mismatch()
        if self.coordinator_gone(node):           # it refused to start: over a mismatch, this host's says which
            if mismatch:
                raise StackError(mismatch)
            raise CoordinatorGone(f'the coordinator (host {self.scenario.coordinator}) left before the start '
                                  '(its output says why)')
        if mismatch and not self.missing() and (
                self.coordinator or time.monotonic() - self.coordinator_heard >= MISMATCH_LINGER):
            raise StackError(mismatch)
