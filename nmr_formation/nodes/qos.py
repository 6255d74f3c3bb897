"""The nodes' QoS profiles and shell-wide topic names, defined in nmr_formation.interfaces (docs/interfaces.md).

`SENSOR_QOS`: subscriptions to sensor and command topics; `PUBLISHER_QOS`: their publishers (the same with a
deeper history); `LATCHED_QOS`: `/formation/*`; `DIAGNOSTICS_QOS`.
"""
from __future__ import annotations

from nmr_formation.interfaces import (COMMAND_QOS, DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, LATCHED_QOS,  # noqa: F401
                                      PUBLISHER_DEPTH, PUBLISHER_QOS, SENSOR_QOS, START_TOPIC)
