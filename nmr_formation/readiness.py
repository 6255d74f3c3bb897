"""When a run is ready to start: `Readiness`, the part of `stack.Stack` that waits for the graph.

Ready means: every planned node is in the ROS graph, every expected publisher/subscriber pair is matched
there, every node reports on /diagnostics that each of its subscriptions has a matched publisher and that
each of its publishers has matched the readers the plan gives it (the DDS-level check, in both directions:
nodes.common.ShellNode._check_matched), and, across hosts, every host's orchestrator has
published the same scenario digest.  The nodes' reports are read first and the graph is queried only when
they all say so (a query costs two graph calls per topic).  `not_ready` says, one phrase each, what is
missing.  A mixin: it uses the Stack's node, specs, pairs, names and digests.
"""
from __future__ import annotations

import time
from collections import Counter

from .graph_names import PARTICIPANT_PREFIX, UNKNOWN_FQN
from .host_check import CoordinatorGone
from .interfaces import EVERY_ORCHESTRATOR_READS, UNCOUNTED_OUTPUTS, node_fqn
from .processes import StackError

READY_TIMEOUT = 90.0          # s to wait for the graph: generous, 15 Python processes start on 2 cores


class Readiness:
    def graph_status(self) -> tuple[list[str], list]:
        """(nodes not yet in the graph, pairs not yet matched) as seen by the orchestrator's node."""
        from rclpy.qos import QoSCompatibility, qos_check_compatible
        nodes = self.graph_nodes()
        missing_nodes = [s.fqn for s in self.specs if s.fqn not in nodes]
        endpoints = {}
        missing = []
        for p in self.pairs:
            if p.topic not in endpoints:
                endpoints[p.topic] = (self.node.get_publishers_info_by_topic(p.topic),
                                      self.node.get_subscriptions_info_by_topic(p.topic))
            pubs, subs = endpoints[p.topic]
            pubs = [e for e in pubs if self.names.fqn(e, p.topic, 'pub') == p.publisher]
            subs = [e for e in subs if self.names.fqn(e, p.topic, 'sub') == p.subscriber]
            if not any(qos_check_compatible(a.qos_profile, b.qos_profile)[0] != QoSCompatibility.ERROR
                       for a in pubs for b in subs):
                missing.append(p)
        named = {bytes(e.endpoint_gid)[:PARTICIPANT_PREFIX] for pubs, subs in endpoints.values() for e in (*pubs, *subs)
                 if self.names.fqn(e) in self.graph_nodes_last}
        self.graph_unnamed = {bytes(e.endpoint_gid) for pubs, subs in endpoints.values() for e in (*pubs, *subs)
                              if self.names.fqn(e) == UNKNOWN_FQN}
        self.graph_participants = (len(named), len({g[:PARTICIPANT_PREFIX] for g in self.graph_unnamed} - named))
        return missing_nodes, missing

    def graph_nodes(self) -> set[str]:
        """The FQNs of the nodes in the graph, as the orchestrator's node sees it, with those whose names the
        graph forgot but whose endpoints are in it (graph_names)."""
        named = {node_fqn(ns, n) for n, ns in self.node.get_node_names_and_namespaces()}
        self.graph_nodes_last = self.names.nodes(named, self._endpoints)
        return self.graph_nodes_last

    def _endpoints(self, topic: str, kind: str) -> list:
        return (self.node.get_publishers_info_by_topic(topic) if kind == 'pub'
                else self.node.get_subscriptions_info_by_topic(topic))

    def unconnected(self) -> list[str]:
        """Nodes that have not reported (on /diagnostics) a matched publisher for every subscription, or
        whose publishers have not matched every reader planned for them: the DDS-level check behind the
        graph's (see nodes.common.ShellNode._check_matched; the recorder reports its planned topics,
        nodes/recorder).  An optional node (the live view) does not hold the run."""
        short = self.outputs_short()
        return [s.fqn for s in self.specs
                if s.required and (self.unmatched.get(s.fqn) != 0 or s.fqn in short)]

    def planned_readers(self) -> dict:
        """(publisher FQN, topic) -> how many planned nodes read it: the required subscribers of the pairs
        whose publisher is a planned node (infrastructure topics left out: UNCOUNTED_OUTPUTS)."""
        if getattr(self, '_planned_readers', None) is None:
            nodes = {s.fqn: s for s in self.specs}
            readers: dict = {}
            for p in self.pairs:
                sub = nodes.get(p.subscriber)
                if p.publisher in nodes and sub is not None and sub.required and p.topic not in UNCOUNTED_OUTPUTS:
                    readers.setdefault((p.publisher, p.topic), set()).add(p.subscriber)
            self._planned_readers = {k: len(v) for k, v in readers.items()}
        return self._planned_readers

    def outputs_short(self) -> dict:
        """node FQN -> ['topic n of m', ...]: its planned outputs whose publisher has matched fewer readers at
        the DDS level (its `matched_outputs`) than the plan gives it plus this orchestrator's own
        subscriptions on the topic.  Discovery runs separately in each direction: a reader can have
        matched its writer while the writer does not know the reader yet and sends it nothing, and a
        volatile topic's samples are not sent again.  A reader outside the plan (a viewer) counts too, so
        it can stand in for a planned one that is missing: the check is necessary, not sufficient.
        A topic every host's orchestrator reads (EVERY_ORCHESTRATOR_READS: the lockstep clock's reports)
        wants one reader per host: a host whose reader the clock's writer never matched would not hear
        `done` once the clock has exited, transient-local or not."""
        own = Counter(sub.topic_name for sub in self.node.subscriptions)
        wanted = dict(self.planned_readers())
        others = len(self.scenario.hosts) - 1 if self.host is not None else 0
        for s in self.specs:
            for topic in s.publishes:
                if topic in EVERY_ORCHESTRATOR_READS and own[topic]:
                    wanted[(s.fqn, topic)] = wanted.get((s.fqn, topic), 0) + others * own[topic]
        short: dict = {}
        for (pub, topic), n in wanted.items():
            want, have = n + own[topic], self.matched_outputs.get(pub, {}).get(topic, 0)
            if have < want:
                short.setdefault(pub, []).append(f'{topic} {have} of {want}')
        return short

    def check_waiting(self, should_stop, what: str) -> None:
        """One look while waiting until `what` (the graph ready, the start): a dead child or a stop request
        (`should_stop()`) ends the wait with StackError."""
        self.check_children()
        if self.any_dead():
            raise StackError(self.failures[-1])
        if should_stop():
            raise StackError(f'stopped before {what}')

    def wait_ready(self, timeout: float = READY_TIMEOUT, should_stop=lambda: False, poll=None) -> float:
        """Block until every node is up, every pair is in the graph and every node reports its subscriptions
        matched; seconds waited.  StackError on failure.  `poll(seconds)` spins the orchestrator's node
        (for the diagnostics) where nothing else does."""
        t0 = time.monotonic()
        poll = poll or time.sleep
        missing_nodes, missing, unconnected = [s.fqn for s in self.specs], self.pairs, []
        queried = False
        while time.monotonic() - t0 < timeout:
            self.check_waiting(should_stop, 'the graph was ready')
            if self.digests is not None:
                try:
                    self.digests.check_before_start(self.node)
                except CoordinatorGone as exc:        # what this host still lacked says why it was not ready
                    if not queried:
                        missing_nodes, missing = self.graph_status()
                    raise StackError(f'{exc}; after {time.monotonic() - t0:.1f} s this host was not ready: '
                                     + '; '.join(self.not_ready(missing_nodes, missing, unconnected))) from None
            # the nodes' own reports first: the graph's pairs are queried only once every node reports its
            # subscriptions matched, and then at most a fifth of the time, since a query costs two graph
            # calls per topic (~1 s for the 700 topics of 50 robots), CPU the starting nodes need
            unconnected = self.unconnected()
            queried, wait = False, 0.05
            if not unconnected and not self.digests_missing():
                began = time.monotonic()
                missing_nodes, missing = self.graph_status()
                queried = True
                if not missing_nodes and not missing:
                    self.hosts_seen.update(h for h in self.scenario.hosts or {} if h != self.host)
                    return time.monotonic() - t0
                wait = max(0.05, 4.0 * (time.monotonic() - began))
            if not self.coordinator and getattr(self, 'start_msg', None) is not None:
                # another host, and the coordinator has started: it saw every node of every host with its inputs
                # matched and every host's digest equal to its own, this host's nodes have the start too, and
                # this host's own view of the graph is behind (a participant it has not found again, names the
                # graph forgot: graph_names).  Holding back would only fail a host whose robots are running.
                if not queried:
                    missing_nodes, missing = self.graph_status()
                self.ready_behind = self.not_ready(missing_nodes, missing, unconnected)
                return time.monotonic() - t0
            poll(wait)
        if not queried:
            missing_nodes, missing = self.graph_status()
        raise StackError(f'graph not ready after {timeout:g} s: '
                         + '; '.join(self.not_ready(missing_nodes, missing, unconnected)))

    def not_ready(self, missing_nodes, missing, unconnected) -> list[str]:
        """What keeps the graph from being ready, one phrase each: a digest mismatch, nodes without a matched
        publisher, hosts that never joined, nodes not in the graph, pairs unmatched."""
        what = []
        mismatch = self.digests.mismatch() if self.digests is not None else None
        if mismatch:
            what.append(mismatch)
        silent = [n for n in unconnected if n not in self.unmatched]
        waiting = [f'{n} ({self.unmatched_topics.get(n) or self.unmatched[n]})'
                   for n in unconnected if self.unmatched.get(n, 0) != 0]
        if waiting:
            what.append(f'nodes without a matched publisher for every subscription: {", ".join(waiting)}')
        short = self.outputs_short() if unconnected else {}
        writers = [f'{n} ({", ".join(short[n])} readers matched)' for n in unconnected
                   if n in self.unmatched and n in short]
        if writers:
            what.append(f'nodes whose publishers have not matched every planned reader: {", ".join(writers)}')
        if silent:
            what.append(f'nodes that never reported on /diagnostics: {", ".join(silent)}')
        absent = self.hosts_absent(missing_nodes)
        absent += [h for h in self.digests_missing() if h not in absent]     # its orchestrator never spoke
        if absent:
            what.append(f'hosts that never joined: {", ".join(absent)} (is `nmr-formation run --host NAME` running '
                        'there, on the same domain and discovery?)')
        if missing_nodes:
            what.append(f'nodes not in the graph: {", ".join(missing_nodes)}')
        if missing:
            shown = ', '.join(f'{p.topic} {p.publisher}->{p.subscriber}' for p in missing[:6])
            what.append(f'{len(missing)} pairs unmatched: {shown}' + (' ...' if len(missing) > 6 else ''))
        named, unnamed = self.graph_participants
        if missing_nodes or missing:      # whether DDS found the others' participants, or only rmw lost their names
            what.append(f'endpoints on those topics from {named} participants with node names and {unnamed} without '
                        f'({len(self.graph_unnamed)} endpoints without a node name, never seen with one: graph_names)')
        return what

    def digests_missing(self) -> list[str]:
        """The hosts whose scenario digest has not come yet (host_check.HostDigests.missing); [] on one host."""
        return self.digests.missing() if self.digests is not None else []

    def hosts_absent(self, missing_nodes) -> list[str]:
        """The other hosts none of whose nodes are in `missing_nodes`' complement, i.e. all of theirs missing."""
        if self.host is None:
            return []
        missing = set(missing_nodes)
        return [h for h in self.scenario.hosts if h != self.host
                and all(fqn in missing for fqn, on in self.host_of.items() if on == h)]
