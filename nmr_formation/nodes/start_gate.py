"""The start protocol of the nodes: `/formation/start` and the `wait_for_start` parameter."""
from __future__ import annotations

from typing import Callable, Optional

from rclpy.node import Node
from rclpy.time import Time
from std_msgs.msg import Header

from nmr_formation.nodes.inputs import seconds
from nmr_formation.interfaces import LATCHED_QOS, START_TOPIC


class StartGate:
    """The start protocol: with `wait_for_start`, hold until /formation/start and count t from its stamp.

    Without it the node starts at the first `started(now)` call with a valid time (with use_sim_time that
    is the first /clock, not the zero time before it).  A start stamp in the future (a synchronised start)
    is honoured: `started(now)` stays False until the node clock reaches it.
    """

    def __init__(self, node: Node, wait_for_start: bool, on_start: Optional[Callable[[], None]] = None):
        self._node = node
        self._on_start = on_start
        self.run_id = ''
        self.start_time: Optional[Time] = None
        self.wait = wait_for_start
        self._sub = None
        if wait_for_start:
            self._sub = node.create_subscription(Header, START_TOPIC, self._on_start_msg, LATCHED_QOS)

    def _on_start_msg(self, msg: Header) -> None:
        if self.start_time is not None:
            if msg.frame_id != self.run_id:
                self._node.get_logger().warning(
                    f"ignoring start of run '{msg.frame_id}': already started run '{self.run_id}'")
            return
        now = self._node.get_clock().now()
        if msg.stamp.sec == 0 and msg.stamp.nanosec == 0:
            self.start_time = now
        else:
            self.start_time = Time.from_msg(msg.stamp, clock_type=now.clock_type)
        self.run_id = msg.frame_id
        self._node.get_logger().info(
            f"start of run '{self.run_id}' at t = {self.start_time.nanoseconds * 1e-9:.3f} s")
        if self._on_start is not None:
            self._on_start()

    def started(self, now: Time) -> bool:
        if self.start_time is None and not self.wait and now.nanoseconds > 0:
            self.start_time = now
            if self._on_start is not None:
                self._on_start()
        return self.start_time is not None and now >= self.start_time

    def elapsed(self, now: Time) -> float:
        """Scenario time t [s] since the start (call only once started)."""
        return seconds(now - self.start_time)

