"""The node of every endpoint in the ROS graph, including those the graph forgot: `EndpointNames`.  Plain
Python (it reads rclpy's TopicEndpointInfo attributes, imports nothing of ROS).

rmw_fastrtps learns which node owns an endpoint from the participant's sample on ros_discovery_info
(rmw_dds_common's ParticipantEntitiesInfo: reliable, transient-local, one per participant) and forgets it
when it drops the participant.  A participant that was silent for longer than its lease (5 s across hosts,
fastdds_lan.xml: a CPU starved of time, a socket whose receive buffer overflowed, a Wi-Fi gap) but is alive
is found again a moment later with all its endpoints, and data flow again -- but not its node names: a
Fast DDS 2.14 reader keeps the sequence number it last delivered of a writer dropped by lease
(RTPSReader::may_remove_history_record), so the copy of the ros_discovery_info sample resent to it is
discarded as a duplicate, and the graph lists the endpoints as node _NODE_NAME_UNKNOWN_ in namespace
_NODE_NAMESPACE_UNKNOWN_ until that process creates or destroys an entity (in practice: for the rest of the
run).  docs/deployment.md shows it with two namespace hosts and 8 s of silence, and in the 10-host runs.

The orchestrator reads the graph for readiness, the hosts lost, the coordinator's presence and foreign
publishers; each goes through one `EndpointNames`.  It remembers the node of every endpoint it is shown
with a name, by endpoint GID (the same after a rediscovery: the entity did not change), and names an
unnamed endpoint from that memory.  `nodes()` adds to the graph's node names the remembered nodes that have
an endpoint in the graph now.  An endpoint never seen with a name stays unnamed.
"""
from __future__ import annotations

from .interfaces import endpoint_fqn

UNKNOWN_NODE = '_NODE_NAME_UNKNOWN_'            # rmw_dds_common's names of an endpoint whose node is unknown
UNKNOWN_NAMESPACE = '_NODE_NAMESPACE_UNKNOWN_'
UNKNOWN_FQN = f'{UNKNOWN_NAMESPACE}/{UNKNOWN_NODE}'
PARTICIPANT_PREFIX = 12                         # bytes of an endpoint GID that name its participant (RTPS GUID prefix)


class EndpointNames:
    """Endpoint GID -> node FQN, as far as the graph ever said; `recovered`: the nodes named from memory."""

    def __init__(self):
        self.known: dict[bytes, str] = {}
        self.where: dict[str, set[tuple[str, str]]] = {}     # node FQN -> {(topic, 'pub' / 'sub')} remembered
        self.recovered: set[str] = set()

    def fqn(self, info, topic: str | None = None, kind: str = 'pub') -> str:
        """The node FQN of `info` (a TopicEndpointInfo of `topic`): the graph's, or, when the graph does not
        know it, the one remembered for its GID (else the graph's unknown name)."""
        gid = bytes(info.endpoint_gid)
        if info.node_name != UNKNOWN_NODE:
            name = endpoint_fqn(info)
            self.known[gid] = name
            if topic is not None:
                self.where.setdefault(name, set()).add((topic, kind))
            return name
        name = self.known.get(gid)
        if name is None:
            return endpoint_fqn(info)
        self.recovered.add(name)
        return name

    def nodes(self, named: set[str], endpoints) -> set[str]:
        """`named` (the graph's node FQNs) plus each remembered node missing from it of which an endpoint is in
        the graph now; `endpoints(topic, kind)` lists the graph's TopicEndpointInfo of a topic."""
        found = set(named)
        cache = {}
        for name, places in list(self.where.items()):     # fqn() below may remember more
            if name in found:
                continue
            for topic, kind in sorted(places):
                if (topic, kind) not in cache:
                    cache[(topic, kind)] = endpoints(topic, kind)
                if any(self.fqn(e, topic, kind) == name for e in cache[(topic, kind)]):
                    found.add(name)
                    break
        return found
