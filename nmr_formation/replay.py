"""Replay a recording onto the ROS graph, like ``ros2 bag play`` (`nmr-formation replay BAG`, BAG a bag
directory or its .mcap file).

One node ``replay`` gets a publisher per recorded topic with the recorded QoS (the ``offered_qos_profiles``
YAML of the channel metadata: reliability, durability, history and depth; several offered profiles are
merged into one every subscriber can match; unreadable or missing -> reliable, volatile, keep_last 10).  The
messages' CDR bytes are published unchanged (no deserialization) at their recorded log-time offsets scaled
by 1/rate.  All messages are loaded before playback starts so reading never delays a publication.

Options: ``clock_hz`` publishes ``/clock`` (rosgraph_msgs/Clock, the recorded time) at that rate for nodes
with ``use_sim_time``; ``loop`` repeats forever; ``start_offset`` skips the first seconds (the last message
of each transient_local topic before that point, e.g. ``/formation/scenario``, is still published first);
``markers`` publishes ``/formation/markers`` (visualization_msgs/MarkerArray, ~10 Hz, frame ``world``): an
arrow and a name per robot at its recorded odom pose, a LINE_STRIP trail per robot and the digraph edges
parent -> child as a LINE_LIST, for RViz or Foxglove.  ``delay`` waits before the first message so that
subscribers started beforehand are discovered (DDS discovery takes a few hundred ms).
Ctrl-C (SIGINT) or SIGTERM stops playback cleanly; the function then returns 0.

A truncated recording (`analysis.bag_extent`) is announced on the first lines (`TRUNCATED recording: data up
to t = ... s of the ... s run ...; replaying what exists`, then the file's problems) and played as far as it
goes.  What playback keeps per message is bounded however long ``loop`` runs: the publication lateness goes
into `LatenessStats` (count, mean, max; median and p95 over the last LATENESS_WINDOW messages).
"""
from __future__ import annotations

import array
import gc
import json
import math
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import yaml

from .analysis import AnalysisError, bag_extent, describe_extent
from .bag import BagError, load_message_class, open_bag, read_bag
from .qos_yaml import qos_from_yaml
from .interfaces import CLOCK_TOPIC, FRAMES_TOPIC, MARKERS_TOPIC, ODOM, POSE, T_MARKERS, T_ODOM, T_POSE2D
from .view import PALETTE, TRAIL_MAX_POINTS, TRAIL_PERIOD_NS
from .core.alignment import yaw_of

DEFAULT_DELAY = 0.5          # s before the first message (discovery)
DEFAULT_CLOCK_HZ = 100.0
MARKER_HZ = 10.0
ACK_TIMEOUT_S = 1.0
LATENESS_WINDOW = 65536      # messages whose lateness is kept for the median and p95 (512 KB)


# ----------------------------------------------------------------------------------------------- plan

@dataclass
class _Plan:
    path: str
    topics: Dict[str, Tuple[str, str]]           # topic -> (type, qos yaml)
    messages: List[Tuple[int, str, bytes]]       # (log_ns, topic, cdr) in log order, all of the bag's selection
    index0: int                                  # first message at or after the start offset
    start_ns: int                                # recorded time that maps to the playback start
    latched: List[Tuple[int, str, bytes]]        # transient_local messages before the offset, published first
    robots: List[str] = field(default_factory=list)
    edges: List[Tuple[str, str]] = field(default_factory=list)      # (parent, child)
    poses: Dict[str, np.ndarray] = field(default_factory=dict)      # robot -> rows (log_ns, x, y, theta)
    recording: dict = field(default_factory=dict)    # analysis.recording_extent: how much of the run is there
    notes: List[str] = field(default_factory=list)   # what is wrong with the file (BagStatus.problems)

    def heading(self) -> List[str]:
        """The lines replay prints first: the truncation, if any, then the file's problems."""
        line = describe_extent(self.recording)
        return ([line + '; replaying what exists'] if line else []) + [f'note: {n}' for n in self.notes]


def _short(err: Exception) -> str:
    return str(err).splitlines()[0] if str(err) else type(err).__name__


def _digraph(path: str, info: dict) -> Tuple[List[str], List[Tuple[str, str]]]:
    """Robots and parent->child edges from /formation/scenario (raw YAML, no validation but a `fleet:`'s)."""
    if '/formation/scenario' not in info:
        return [], []
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import String
    try:
        last = None
        for m in read_bag(path, topics=['/formation/scenario'], raw=True):
            last = m.msg
        if last is None:
            return [], []
        raw = yaml.safe_load(json.loads(deserialize_message(last, String).data)['scenario_yaml'])
        if 'leader' in raw and 'fleet' in raw:      # followers by shape: expanded as the run expanded them
            from .scenario import parse_scenario
            scn = parse_scenario(raw)
            return [r.name for r in scn.robots], [(r.parent, r.name) for r in scn.followers]
        if 'leader' in raw:
            robots = [raw['leader']['name']] + [f['name'] for f in raw.get('followers') or []]
            edges = [(f['parent'], f['name']) for f in raw.get('followers') or []]
            return [str(r) for r in robots], [(str(a), str(b)) for a, b in edges]
        if 'robot' in raw:
            return [str(raw['robot']['name'])], []
    except Exception:  # noqa: BLE001 - a scenario we cannot read only costs the edges
        pass
    return [], []


def _poses(path: str, info: dict, robots: List[str]) -> Dict[str, np.ndarray]:
    """Recorded odom (or pose) of each robot as rows (log_ns, x, y, theta)."""
    from rclpy.serialization import deserialize_message
    odom = {t.split('/')[1]: t for t, meta in info.items()
            if t.count('/') == 2 and t.endswith('/' + ODOM) and meta['type'] == T_ODOM}
    pose = {t.split('/')[1]: t for t, meta in info.items()
            if t.count('/') == 2 and t.endswith('/' + POSE) and meta['type'] == T_POSE2D}
    names = robots or sorted(odom) or sorted(pose)
    wanted = {}
    for r in names:
        if r in odom:
            wanted[odom[r]] = r
        elif r in pose:
            wanted[pose[r]] = r
    rows: Dict[str, list] = {r: [] for r in wanted.values()}
    classes = {}
    for m in read_bag(path, topics=list(wanted), raw=True):
        cls = classes.get(m.type_name) or classes.setdefault(m.type_name, load_message_class(m.type_name))
        msg = deserialize_message(m.msg, cls)
        if m.type_name == T_ODOM:
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            th = yaw_of(q.x, q.y, q.z, q.w)
            rows[wanted[m.topic]].append((m.log_time_ns, p.x, p.y, th))
        else:
            rows[wanted[m.topic]].append((m.log_time_ns, msg.x, msg.y, msg.theta))
    return {r: np.array(v, dtype=float).reshape(-1, 4) for r, v in rows.items() if v}


def load_plan(bag_path, topics: Optional[Sequence[str]] = None, start_offset: float = 0.0,
              markers: bool = False, drop: Sequence[str] = ()) -> _Plan:
    """Everything replay needs from the bag, read before any ROS activity (raises AnalysisError).  `drop`:
    topics not to replay unless named in `topics` (the recorded /clock of a lockstep run under --clock)."""
    path = str(bag_path)
    try:
        bag = open_bag(path)
        info = bag.info()
        if not info:
            raise AnalysisError(f'{path}: no topics in the bag (empty or truncated before the first complete '
                                'chunk)')
        if topics:
            unknown = [t for t in topics if t not in info]
            if unknown:
                raise AnalysisError(f'{path}: not in the bag: {", ".join(unknown)} (topics: '
                                    f'{", ".join(sorted(info)[:8])}{" ..." if len(info) > 8 else ""})')
            selected = list(dict.fromkeys(topics))
        else:
            selected = [t for t, meta in info.items() if meta['count'] > 0 and t not in drop]
        for t in selected:
            load_message_class(info[t]['type'])
        messages = [(m.log_time_ns, m.topic, m.msg) for m in bag.messages(topics=selected, raw=True)]
        if not messages:
            raise AnalysisError(f'{path}: no messages to replay')
        first, last = messages[0][0], messages[-1][0]
        start_ns = first + int(round(start_offset * 1e9))
        index0 = next((i for i, m in enumerate(messages) if m[0] >= start_ns), len(messages))
        if index0 >= len(messages):
            raise AnalysisError(f'--start-offset {start_offset:g} s is past the end of the bag '
                                f'({(last - first) / 1e9:.3f} s)')
        from rclpy.qos import DurabilityPolicy
        latched_topics = {t for t in selected
                          if qos_from_yaml(info[t]['qos']).durability == DurabilityPolicy.TRANSIENT_LOCAL}
        latest: Dict[str, Tuple[int, str, bytes]] = {}
        for m in messages[:index0]:
            if m[1] in latched_topics:
                latest[m[1]] = m
        plan = _Plan(path, {t: (info[t]['type'], info[t]['qos']) for t in selected}, messages, index0, start_ns,
                     sorted(latest.values(), key=lambda m: m[0]))
        plan.notes = list(bag.status.problems)
        plan.recording = bag_extent(bag, plan.notes)
        if markers:
            plan.robots, plan.edges = _digraph(path, info)
            plan.poses = _poses(path, info, plan.robots)
            plan.robots = [r for r in (plan.robots or sorted(plan.poses)) if r in plan.poses]
    except BagError as err:
        raise AnalysisError(_short(err)) from None
    return plan


# --------------------------------------------------------------------------------------------- markers

class _MarkerBuilder:
    def __init__(self, plan: _Plan):
        self.plan = plan
        self.times = {r: plan.poses[r][:, 0].astype(np.int64) for r in plan.robots}
        self.trail_idx = {}
        for r, t in self.times.items():
            slots = (t - t[0]) // TRAIL_PERIOD_NS
            self.trail_idx[r] = np.flatnonzero(np.concatenate([[True], np.diff(slots) > 0]))

    def build(self, rec_ns: int, stamp):
        from geometry_msgs.msg import Point
        from visualization_msgs.msg import Marker, MarkerArray
        out = MarkerArray()
        current = {}

        def marker(ns, mid, kind, color, alpha=1.0):
            m = Marker()
            m.header.frame_id = 'world'
            m.header.stamp = stamp
            m.ns, m.id, m.type, m.action = ns, mid, kind, Marker.ADD
            m.color.r, m.color.g, m.color.b, m.color.a = (*color, alpha)
            m.pose.orientation.w = 1.0
            return m

        for i, r in enumerate(self.plan.robots):
            k = int(np.searchsorted(self.times[r], rec_ns, side='right')) - 1
            if k < 0:
                continue
            rows = self.plan.poses[r]
            _, x, y, th = rows[k]
            current[r] = (x, y)
            color = PALETTE[i % len(PALETTE)]
            arrow = marker('robots', i, Marker.ARROW, color)
            arrow.pose.position.x, arrow.pose.position.y = float(x), float(y)
            arrow.pose.orientation.z, arrow.pose.orientation.w = math.sin(th / 2), math.cos(th / 2)
            arrow.scale.x, arrow.scale.y, arrow.scale.z = 0.45, 0.15, 0.15
            out.markers.append(arrow)
            label = marker('labels', i, Marker.TEXT_VIEW_FACING, color)
            label.pose.position.x, label.pose.position.y, label.pose.position.z = float(x), float(y), 0.35
            label.scale.z = 0.25
            label.text = r
            out.markers.append(label)
            idx = self.trail_idx[r]
            idx = idx[idx <= k][-TRAIL_MAX_POINTS:]
            if idx.size and idx[-1] != k:
                idx = np.append(idx, k)
            if idx.size >= 2:
                trail = marker('trails', i, Marker.LINE_STRIP, color, 0.8)
                trail.scale.x = 0.03
                trail.points = [Point(x=float(rows[j, 1]), y=float(rows[j, 2]), z=0.0) for j in idx]
                out.markers.append(trail)
        edges = [(p, c) for p, c in self.plan.edges if p in current and c in current]
        if edges:
            lines = marker('edges', 0, Marker.LINE_LIST, (0.4, 0.4, 0.4), 0.9)
            lines.scale.x = 0.02
            for p, c in edges:
                lines.points.append(Point(x=float(current[p][0]), y=float(current[p][1]), z=0.0))
                lines.points.append(Point(x=float(current[c][0]), y=float(current[c][1]), z=0.0))
            out.markers.append(lines)
        return out


# ---------------------------------------------------------------------------------------------- replay

class LatenessStats:
    """Publication lateness [s] in bounded memory, however long a --loop plays: count, mean and max over
    every message, median and p95 over the last `window` messages (a preallocated ring buffer)."""

    def __init__(self, window: int = LATENESS_WINDOW):
        self.window = int(window)
        self._ring = array.array('d', bytes(8 * self.window))
        self._next = 0
        self.count = 0
        self.total = 0.0
        self.max = -math.inf

    def add(self, value: float) -> None:
        self._ring[self._next] = value
        self._next = (self._next + 1) % self.window
        self.count += 1
        self.total += value
        if value > self.max:
            self.max = value

    @property
    def kept(self) -> int:
        """How many values the window holds (<= window)."""
        return min(self.count, self.window)

    @property
    def nbytes(self) -> int:
        return self._ring.itemsize * len(self._ring)

    def describe(self) -> str:
        """'lateness median .. ms, p95 .. ms (last N messages), max .. ms, mean .. ms' ('' when empty)."""
        if not self.count:
            return ''
        recent = np.frombuffer(self._ring, dtype=np.float64)[:self.kept] * 1e3
        scope = '' if self.count <= self.window else f' of the last {self.window}'
        return (f'lateness median {np.median(recent):.3f} ms, p95 {np.percentile(recent, 95):.3f} ms{scope}, '
                f'max {self.max * 1e3:.3f} ms, mean {self.total / self.count * 1e3:.3f} ms')


def _time_msg(ns: int):
    from builtin_interfaces.msg import Time
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nsec)


def _sleep_until(deadline: float) -> None:
    delay = deadline - time.monotonic()
    if delay > 0:
        time.sleep(delay)


class _Stop(Exception):
    pass


def _serve(sink, topic: str, data: bytes) -> None:
    """One replayed message to the live server (and a recorded frame as FrameTransforms too)."""
    sink.write(topic, data, time.time_ns())
    if topic == FRAMES_TOPIC:
        from geometry_msgs.msg import TransformStamped
        from rclpy.serialization import deserialize_message
        sink.frames([deserialize_message(data, TransformStamped)])


def replay(bag_path, rate: float = 1.0, topics: Optional[Sequence[str]] = None, clock_hz: Optional[float] = None,
           loop: bool = False, start_offset: float = 0.0, markers: bool = False, domain_id: Optional[int] = None,
           delay: float = DEFAULT_DELAY, verbose: bool = False, foxglove: Optional[int] = None) -> int:
    """Play a recording back onto the ROS graph; returns 0 when done or stopped (raises AnalysisError).
    `foxglove`: also serve every published message on a Foxglove WebSocket server on that port
    (nmr_formation.live)."""
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
        raise AnalysisError(f'--rate must be a positive number, got {rate!r}')
    if clock_hz is not None and not (math.isfinite(clock_hz) and clock_hz > 0):
        raise AnalysisError(f'--clock rate must be a positive number of Hz, got {clock_hz!r}')
    if not (math.isfinite(start_offset) and start_offset >= 0):
        raise AnalysisError(f'--start-offset must be >= 0 s, got {start_offset!r}')
    if not (math.isfinite(delay) and delay >= 0):
        raise AnalysisError(f'--delay must be >= 0 s, got {delay!r}')
    if domain_id is not None and not (0 <= int(domain_id) <= 232):
        raise AnalysisError(f'--domain-id must be in 0..232, got {domain_id}')
    # A lockstep recording holds its own /clock (simulation time, log times alike): replayed as it is by
    # default; with --clock the generated /clock replaces it (two publishers of one clock would jump).
    # Likewise the recorded /formation/markers give way to the ones --markers builds.
    drop = ((CLOCK_TOPIC,) if clock_hz else ()) + ((MARKERS_TOPIC,) if markers else ())
    plan = load_plan(bag_path, topics, start_offset, markers, drop=drop)
    if verbose:
        for line in plan.heading():
            print(f'replay: {line}', file=sys.stderr, flush=True)
    gc.collect()
    gc.freeze()          # the loaded messages are permanent: keep the collector from walking them mid-playback

    import rclpy
    from rclpy.executors import ExternalShutdownException

    def log(text: str) -> None:
        if verbose:
            print(f'replay: {text}', file=sys.stderr, flush=True)

    context = rclpy.Context()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        def on_term(signum, frame):
            raise KeyboardInterrupt
        # SIGINT too: a replay started from a script in the background inherits SIGINT ignored, and Ctrl-C
        # or `kill -INT` must still stop it (as `run` does)
        previous = {sig: signal.signal(sig, on_term) for sig in (signal.SIGTERM, signal.SIGINT)}
    node = sink = None
    published = 0
    lateness = LatenessStats()                   # s, publish() return time - scheduled time; bounded
    try:
        rclpy.init(context=context, domain_id=None if domain_id is None else int(domain_id))
        node = rclpy.create_node('replay', context=context)
        publishers = {}
        for topic, (type_name, qos_text) in plan.topics.items():
            publishers[topic] = node.create_publisher(load_message_class(type_name), topic, qos_from_yaml(qos_text))
        if foxglove is not None:
            from .live import HOST, FoxgloveSink
            sink = FoxgloveSink(foxglove)
            for topic, (type_name, _) in plan.topics.items():
                sink.add_topic(topic, type_name)
            if markers:
                sink.add_topic(MARKERS_TOPIC, T_MARKERS)
            log(f'Foxglove WebSocket server on ws://{HOST}:{sink.port}')
        clock_pub = marker_pub = builder = clock_type = None
        if clock_hz:
            from rclpy.qos import QoSProfile
            from rosgraph_msgs.msg import Clock as clock_type
            clock_pub = node.create_publisher(clock_type, CLOCK_TOPIC, QoSProfile(depth=10))
        if markers:
            from visualization_msgs.msg import MarkerArray
            marker_pub = node.create_publisher(MarkerArray, MARKERS_TOPIC, 10)
            builder = _MarkerBuilder(plan)
        n = len(plan.messages)
        span = (plan.messages[-1][0] - plan.start_ns) / 1e9
        log(f'{n - plan.index0} messages on {len(plan.topics)} topics, {span:.3f} s of {plan.path} at rate {rate:g}'
            + (' (loop)' if loop else ''))
        end = time.monotonic() + delay
        while time.monotonic() < end:
            if not context.ok():
                raise _Stop
            time.sleep(min(0.05, max(0.0, end - time.monotonic())))
        for _, topic, data in plan.latched:
            publishers[topic].publish(data)
            if sink is not None:
                _serve(sink, topic, data)
            published += 1
        clock_period = 1.0 / clock_hz if clock_hz else math.inf
        marker_period = 1.0 / MARKER_HZ
        while True:                                  # one pass per loop iteration
            wall0 = time.monotonic()
            rec0 = plan.start_ns
            next_clock = wall0 if clock_pub else math.inf
            next_marker = wall0 if marker_pub else math.inf
            i = plan.index0
            while i < n:
                log_ns, topic, data = plan.messages[i]
                target = wall0 + (log_ns - rec0) / 1e9 / rate
                aux = min(next_clock, next_marker)
                if aux < target:
                    _sleep_until(aux)
                    if not context.ok():
                        raise _Stop
                    now = time.monotonic()
                    rec_ns = rec0 + int((now - wall0) * rate * 1e9)
                    if next_clock <= now:
                        clock_pub.publish(clock_type(clock=_time_msg(rec_ns)))
                        next_clock = max(next_clock + clock_period, now)
                    if next_marker <= now:
                        stamp = _time_msg(rec_ns) if clock_pub else node.get_clock().now().to_msg()
                        marker_msg = builder.build(rec_ns, stamp)
                        marker_pub.publish(marker_msg)
                        if sink is not None:
                            from rclpy.serialization import serialize_message
                            sink.write(MARKERS_TOPIC, serialize_message(marker_msg), time.time_ns())
                        next_marker = max(next_marker + marker_period, now)
                    continue
                _sleep_until(target)
                if not context.ok():
                    raise _Stop
                publishers[topic].publish(data)
                lateness.add(time.monotonic() - target)
                if sink is not None:
                    _serve(sink, topic, data)
                published += 1
                i += 1
            if not loop:
                break
            log('loop')
        stats = lateness.describe()
        log(f'done: {published} messages published' + (f'; {stats}' if stats else ''))
        deadline = time.monotonic() + ACK_TIMEOUT_S
        from rclpy.duration import Duration
        for pub in publishers.values():
            left = deadline - time.monotonic()
            if left <= 0:
                break
            pub.wait_for_all_acked(Duration(nanoseconds=int(left * 1e9)))
    except (KeyboardInterrupt, ExternalShutdownException, _Stop):
        stats = lateness.describe()
        log(f'stopped: {published} messages published' + (f'; {stats}' if stats else ''))
    except Exception as err:  # noqa: BLE001 - after a shutdown rclpy raises from publish()
        if context.ok():
            raise
        log(f'stopped ({type(err).__name__}): {published} messages published')
    finally:
        gc.unfreeze()
        if sink is not None:
            sink.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        try:
            if node is not None:
                node.destroy_node()
        finally:
            context.try_shutdown()
    return 0


__all__ = ['replay', 'load_plan', 'qos_from_yaml', 'LatenessStats', 'MARKERS_TOPIC', 'CLOCK_TOPIC']
