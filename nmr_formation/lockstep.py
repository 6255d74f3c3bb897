"""The lockstep protocol's bookkeeping, ROS-free (docs/interfaces.md, "Lockstep simulation time").

In `simulation.clock: lockstep` a run advances in simulation time, one control period T at a time:

1. the clock node publishes /clock = t_k (k = 0 is the start: /formation/start);
2. each robot_sim publishes its sample k: `pose` (the measured pose) and `odom` (header stamp t_k), and the
   leader_reference its command for t_k;
3. each follower's observer and controller compute once they hold every input of sample k
   (`SampleBuffer`), and publish their estimate / command;
4. each robot_sim applies its command for sample k, publishes `cmd_vel_out` stamped t_k (the
   acknowledgement) and integrates to t_{k+1};
5. the clock (`StepBarrier`) publishes t_{k+1} when every robot has acknowledged sample k.

Samples are numbered, never timed: a stamped message belongs to step `step_of(stamp)`, a Pose2D (which has
no stamp) to step (DDS publication sequence number - 1): a sim publishes exactly one pose per step.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field

CLOCK_MODES = ('wall', 'lockstep')
STATUS_TOPIC = '/formation/lockstep'     # the clock's progress / done / stalled reports (std_msgs/String JSON)


def period_ns(rate: float) -> int:
    """The sample period [ns] of a rate [Hz], the unit of every lockstep stamp."""
    return int(round(1e9 / rate))


def stamp_ns(k: int, period: int) -> int:
    """Simulation time [ns] of sample k: t_k = k T (the run starts at simulation time 0)."""
    return k * period


def step_of(ns: int, period: int) -> int | None:
    """The sample a stamp [ns] names, or None when it is not on the grid (a misdated message)."""
    k = (ns + period // 2) // period
    return k if k >= 0 and abs(ns - k * period) <= 1 else None


def header_stamp_ns(cdr: bytes) -> int:
    """The header stamp [ns] of a serialized std_msgs/Header-first message (TwistStamped, Odometry, ...):
    the 4-byte CDR encapsulation, then int32 sec, uint32 nanosec."""
    little = cdr[1] == 1
    sec, nsec = struct.unpack_from('<iI' if little else '>iI', cdr, 4)
    return sec * 1_000_000_000 + nsec


class StepBarrier:
    """The clock's state: which robots have acknowledged the current sample; when to advance, when done.

    `ack(robot, k)` returns 'advance' (every robot acknowledged sample k: publish t_{k+1}), 'done' (the
    same for the last sample), or None (still waiting, or an acknowledgement of another step: ignored).
    """

    def __init__(self, robots, n_steps: int):
        self.robots = tuple(robots)
        self.n_steps = n_steps            # samples k = 0 .. n_steps - 1
        self.k = 0
        self.acked: set[str] = set()
        self.ignored = 0
        self.finished = False

    def ack(self, robot: str, k: int):
        if self.finished or k != self.k or robot not in self.robots:
            self.ignored += 1
            return None
        self.acked.add(robot)
        if len(self.acked) < len(self.robots):
            return None
        if self.k + 1 >= self.n_steps:
            self.finished = True
            return 'done'
        self.k += 1
        self.acked = set()
        return 'advance'

    def missing(self) -> list[str]:
        return [r for r in self.robots if r not in self.acked]


@dataclass
class SampleBuffer:
    """A node's inputs by sample: `put(name, k, value)`; `take(k)` gives every input of sample k once all
    are there.  A rejected input (non-finite, or misdated) is put as None: the step then uses that input's
    last valid value (as wall mode keeps the latest one), so a bad message never stalls the step."""
    names: tuple
    samples: dict = field(default_factory=dict)      # k -> {name: value}
    last: dict = field(default_factory=dict)         # name -> last valid value

    def put(self, name: str, k: int, value) -> None:
        self.samples.setdefault(k, {})[name] = value

    def take(self, k: int):
        got = self.samples.get(k)
        if got is None or any(name not in got for name in self.names):
            return None
        del self.samples[k]
        for old in [j for j in self.samples if j < k]:
            del self.samples[old]
        out = {}
        for name in self.names:
            value = got[name]
            if value is None:
                value = self.last.get(name)
                if value is None:
                    return self._missing_first(k, name)
            else:
                self.last[name] = value
            out[name] = value
        return out

    def _missing_first(self, k: int, name: str):
        raise LookupError(f'sample {k}: input {name!r} rejected and no earlier valid value')


class SeqCounter:
    """Step numbers of an unstamped topic: the DDS publication sequence number - 1 when the middleware gives
    it, else the arrival count (reliable, in-order delivery: the same)."""

    def __init__(self):
        self.count = 0

    def step(self, info) -> int:
        seq = info.get('publication_sequence_number') if isinstance(info, dict) else None
        self.count += 1
        return int(seq) - 1 if seq else self.count - 1
