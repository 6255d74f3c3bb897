"""Nodes under test in this process: a context on a domain of its own, the executor the node processes
spin (`nodes.process.make_executor`: rclpy's EventsExecutor, so that a node is tested as it runs), a probe
node for the test's own publishers and subscriptions, and waits on events with generous timeouts."""
from __future__ import annotations

import os
import time

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'   # before any rclpy context exists

import rclpy  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.node import Node  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from nmr_formation.nodes.process import make_executor  # noqa: E402
from nmr_formation.orchestrator import pick_domain_id  # noqa: E402

TIMEOUT = 30.0                 # s of wall time for any one event; generous on a shared machine


class Harness:
    """A context, an executor and a probe node; nodes under test are added to the same executor."""

    def __init__(self, domain: int | None = None):
        self.domain = pick_domain_id() if domain is None else domain
        self.context = Context()
        rclpy.init(context=self.context, domain_id=self.domain)
        self.executor = make_executor(self.context)
        self.nodes = []
        self.probe = self.add_node(Node('probe', context=self.context))

    def add_node(self, node):
        self.nodes.append(node)
        self.executor.add_node(node)
        return node

    def add(self, cls, namespace, params=None, remap=None):
        """A node of class `cls` in `namespace`, with parameter overrides and remaps, spun here."""
        overrides = [Parameter(k, value=v) for k, v in (params or {}).items()]
        cli = ['--ros-args'] + [a for src, dst in (remap or {}).items() for a in ('-r', f'{src}:={dst}')]
        return self.add_node(cls(context=self.context, namespace=namespace, parameter_overrides=overrides,
                                 cli_args=cli if remap else None))

    def spin_until(self, predicate, timeout=TIMEOUT) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate():
                return True
            self.executor.spin_once(timeout_sec=0.02)
        return bool(predicate())

    def spin_for(self, seconds):
        self.spin_until(lambda: False, seconds)

    def close(self):
        self.executor.shutdown(timeout_sec=1.0)
        for node in self.nodes:
            node.destroy_node()
        rclpy.try_shutdown(context=self.context)
