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

import json
from dataclasses import dataclass, field

CLOCK_MODES = ('wall', 'lockstep')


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
    """Step numbers of an unstamped topic (Pose2D, Twist).

    The first message is step `first` (default: its DDS publication sequence number - 1, i.e. the writer's
    count of messages, or 0 without one), each later one the previous step plus its sequence-number advance
    (1 without a sequence number: reliable, in-order delivery).  A sequence number that does not increase
    comes from a new writer (a restarted node): it continues the count.  `first` is for a restarted
    receiver, which knows the step of the next message it will get (docs/interfaces.md, respawn)."""

    def __init__(self, first: int | None = None):
        self.first = first
        self.last_k = None
        self.last_seq = None

    def step(self, info) -> int:
        seq = info.get('publication_sequence_number') if isinstance(info, dict) else None
        seq = int(seq) if seq else None
        if self.last_k is None:
            k = self.first if self.first is not None else (seq - 1 if seq else 0)
        elif seq is None or self.last_seq is None or seq <= self.last_seq:
            k = self.last_k + 1
        else:
            k = self.last_k + (seq - self.last_seq)
        self.last_k, self.last_seq = k, seq
        return k

    def state(self) -> tuple:
        return self.last_k, self.last_seq

    def restore(self, state: tuple) -> None:
        """Undo the last `step`: a refused sample (a forger's, `ShellNode.plausible`) is not the topic's
        writer, and its sequence number must not move the count of the genuine one."""
        self.last_k, self.last_seq = state


# -- respawn: the snapshots and the resume file (docs/interfaces.md, "Respawn in lockstep") ------------------

def snapshot_text(node: str, state: dict) -> str:
    """A snapshot's message text: the node's name, a newline, its state as JSON (the clock keys it by the
    name without parsing the JSON)."""
    return node + '\n' + json.dumps(state, separators=(',', ':'))


def parse_snapshot(text: str) -> tuple[str, dict]:
    node, _, body = text.partition('\n')
    return node, json.loads(body)


def snapshot_key(cdr: bytes) -> bytes:
    """The node name of a serialized snapshot (std_msgs/String: the CDR header, uint32 length, chars)."""
    end = cdr.find(b'\n', 8)
    return cdr[8:end] if end > 0 else b''


@dataclass
class Resume:
    """What a restarted node gets (the file named by its `lockstep_resume` parameter): the stalled step,
    the robots whose acknowledgement it misses, the last snapshot of every node (its own among them) and
    the last acknowledgement (cmd_vel_out: step, applied (v, w)) of every robot, as the clock kept them."""
    node: str
    step: int
    missing: list
    run_id: str
    snapshots: dict
    acks: dict = field(default_factory=dict)
    readers: dict = field(default_factory=dict)     # topic -> subscribers to wait for on each publication
    writers: dict = field(default_factory=dict)     # topic -> publishers to wait for on each subscription

    @classmethod
    def load(cls, path) -> 'Resume':
        with open(path) as fh:
            raw = json.load(fh)
        return cls(raw['node'], int(raw['step']), list(raw['missing']), raw.get('run_id', ''), raw['snapshots'],
                   raw.get('acks', {}), raw.get('readers', {}), raw.get('writers', {}))

    def dump(self, path) -> None:
        with open(path, 'x') as fh:           # never over an earlier file
            json.dump({'node': self.node, 'step': self.step, 'missing': self.missing, 'run_id': self.run_id,
                       'snapshots': self.snapshots, 'acks': self.acks, 'readers': self.readers,
                       'writers': self.writers}, fh)

    @property
    def own(self) -> dict:
        return self.snapshots[self.node]

    def output(self, node: str, what: str, step: int):
        """`what` of `node`'s snapshot if that snapshot is of `step` (None otherwise)."""
        snap = self.snapshots.get(node)
        if snap is None or snap.get('step') != step:
            return None
        return snap.get(what)

    def applied(self, robot: str, step: int):
        """What `robot`'s sim applied at sample `step` (its acknowledgement), if that is its last one."""
        ack = self.acks.get(robot)
        if ack is None or ack.get('step') != step:
            return None
        return float(ack['cmd'][0]), float(ack['cmd'][1])

    def command(self, node: str, step: int):
        """The command `node` (a controller or leader_reference) sent for sample `step`, from its snapshot."""
        snap = self.snapshots.get(node) or {}
        cmd = (snap.get('cmd') or {}).get(str(step))
        return None if cmd is None else (float(cmd[0]), float(cmd[1]))


def last_two(cmds: dict, k: int, value) -> dict:
    """A commander's `cmd` entry of its snapshot: its commands of samples k and k - 1."""
    out = {str(k): [float(value[0]), float(value[1])]}
    prev = cmds.get(str(k - 1))
    if prev is not None:
        out[str(k - 1)] = prev
    return out
