"""How busy the machine's cores were over an interval: a wall-clock run's rates are the machine's as much
as the stack's.

A wall-clock stack at 100 Hz needs the cycles it is configured for; on a 2-core machine one process per
node can take both cores, and then every node runs below its rate for that reason alone.  `CpuMeter`
measures it from /proc/stat (all processes, not only the run's); the orchestrator keeps the figure of a
run's motion in run.json (`cpu_busy`) and says when the cores were saturated, and the tests use it to tell
a starved run from a slow node.  Linux only: elsewhere `busy()` is None.  No ROS.
"""
from __future__ import annotations

from typing import Optional

SATURATED = 0.9          # busy fraction of all cores from which the machine counts as saturated


def cpu_times() -> Optional[tuple[int, int]]:
    """(busy, total) jiffies of all cores since boot, from /proc/stat (busy: all but idle and iowait);
    None where there is no /proc/stat."""
    try:
        with open('/proc/stat') as fh:
            fields = [int(v) for v in fh.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)
    total = sum(fields[:8])
    return total - idle, total


class CpuMeter:
    """How busy the machine's cores were since the meter was made: `busy()`, a fraction of all cores."""

    def __init__(self):
        self.start = cpu_times()

    def busy(self) -> Optional[float]:
        now = cpu_times()
        if now is None or self.start is None:
            return None
        dt = now[1] - self.start[1]
        return (now[0] - self.start[0]) / dt if dt > 0 else 0.0
