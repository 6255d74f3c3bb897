"""QoS profiles and the two shell-wide topic names of the nodes (docs/interfaces.md).

`SENSOR_QOS`: subscriptions to sensor and command topics; `PUBLISHER_QOS`: their publishers (the same with a
deeper history); `LATCHED_QOS`: `/formation/*`; `DIAGNOSTICS_QOS`.
"""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

SENSOR_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                        reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
COMMAND_QOS = SENSOR_QOS
# A reliable writer can resend a sample that a reader missed (a datagram dropped on a full socket buffer
# while the reader's process was descheduled) only while the sample is still in its history; with
# KEEP_LAST 10 at 100 Hz that is 0.1 s, about one 50 ms heartbeat and the reader's answer on the loaded
# 2-core machine, and a recording then missed a message now and then.  100 samples hold 1 s.  Readers
# keep depth 10: a controller wants the latest sample, not a 1 s backlog after a hiccup.
PUBLISHER_DEPTH = 100
PUBLISHER_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=PUBLISHER_DEPTH,
                           reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
DIAGNOSTICS_QOS = PUBLISHER_QOS
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)

START_TOPIC = '/formation/start'
DIAGNOSTICS_TOPIC = '/diagnostics'
