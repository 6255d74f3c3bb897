"""graph_names.EndpointNames: the node of an endpoint the ROS graph forgot (a participant dropped by lease and
found again) comes from what the graph said of that endpoint before.  No ROS: endpoints are stand-ins with
rclpy TopicEndpointInfo's attributes.  The DDS behaviour itself: test_multi_host.py, a silent host."""
from __future__ import annotations

from types import SimpleNamespace

from nmr_formation.graph_names import UNKNOWN_NAMESPACE, UNKNOWN_NODE, EndpointNames


def info(gid: int, ns: str = '/f1', name: str = 'sim'):
    return SimpleNamespace(endpoint_gid=[gid] * 16, node_namespace=ns, node_name=name)


def forgotten(gid: int):
    return info(gid, UNKNOWN_NAMESPACE, UNKNOWN_NODE)


def test_an_unnamed_endpoint_is_named_from_memory():
    names = EndpointNames()
    assert names.fqn(info(1), '/f1/pose', 'pub') == '/f1/sim'
    assert names.fqn(forgotten(1), '/f1/pose') == '/f1/sim'          # same GID: the same entity, rediscovered
    assert names.recovered == {'/f1/sim'}
    assert names.fqn(forgotten(2)) == f'{UNKNOWN_NAMESPACE}/{UNKNOWN_NODE}'   # never seen named: stays unknown


def test_nodes_adds_forgotten_nodes_whose_endpoints_are_in_the_graph():
    names = EndpointNames()
    graph = {('/f1/pose', 'pub'): [info(1)], ('/f1/cmd_vel', 'sub'): [info(2)]}
    for (topic, kind), infos in graph.items():
        for i in infos:
            names.fqn(i, topic, kind)
    assert names.nodes({'/f1/sim'}, lambda t, k: graph.get((t, k), [])) == {'/f1/sim'}
    graph = {('/f1/pose', 'pub'): [forgotten(1)], ('/f1/cmd_vel', 'sub'): [forgotten(2)]}   # names forgotten
    assert names.nodes(set(), lambda t, k: graph.get((t, k), [])) == {'/f1/sim'}
    assert names.nodes(set(), lambda t, k: []) == set()               # endpoints gone too: the node left


def test_nodes_while_the_graph_names_a_new_node():
    """Looking for a forgotten node's endpoints can meet a node never seen before (remembered on the way)."""
    names = EndpointNames()
    names.fqn(info(1), '/t', 'pub')
    graph = {('/t', 'pub'): [info(3, '/f2', 'sim'), forgotten(1)]}
    assert names.nodes(set(), lambda t, k: graph.get((t, k), [])) == {'/f1/sim'}
    assert names.fqn(forgotten(3)) == '/f2/sim'
