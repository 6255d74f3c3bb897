"""What a viewer draws of a run: the fleet's poses, the digraph, the followers' slots and trails.

`FleetView` keeps the latest pose and a bounded trail of each robot, fed with the odometry of a run as it
is recorded or played; the slots come from the formation geometry (`core.formation.desired_pose`: the pose
with the follower's offset point on P_j^d, at the follower's heading).  From it this module builds the two
messages every recording carries for viewers (the recorder writes them, `nmr_formation.live` serves them):

* ``/formation/markers`` (visualization_msgs/MarkerArray, frame ``world``): per robot a filled triangle at its
  pose pointing along its heading and its name, a LINE_STRIP trail (one point per 0.1 s, the last
  `TRAIL_MAX_POINTS`), per follower the outline of its slot (where it should be), and the digraph edges
  parent -> child as one LINE_LIST.
* ``/formation/frames`` (geometry_msgs/TransformStamped, one message per robot): ``world`` ->
  ``<robot>/base_link``, the transform tree a viewer needs to attach anything to a robot.  tf2_msgs (whose
  TFMessage on ``/tf`` is what RViz listens to) has no package on the index this stack installs from, so
  the frames go out as plain TransformStamped messages of geometry_msgs, which every tool reads; the live
  server sends them as Foxglove FrameTransforms as well (``/formation/tf``), which Foxglove's 3D panel uses
  as its transform tree.

Both are built `VIEW_HZ` times a second of recorded time, stamped with the odometry's sample time.  The
module is ROS-free but for the message builders, which import the message classes when called.
"""
from __future__ import annotations

import json
import math
from collections import deque
from typing import Dict, List, Optional, Tuple

from .interfaces import FRAMES_TOPIC, MARKERS_TOPIC, SCENARIO_TOPIC, T_MARKERS, T_ODOM, T_TRANSFORM, WORLD_FRAME
from .interfaces import ODOM, robot_topic
from .cdr import read as read_cdr
from .core.alignment import yaw_of

VIEW_HZ = 10.0
VIEW_PERIOD_NS = int(1e9 / VIEW_HZ)
TRAIL_PERIOD_NS = 100_000_000   # one trail point per 0.1 s of recorded time
TRAIL_MAX_POINTS = 5000         # replay --markers: the whole trail of an 8 min run
LIVE_TRAIL_POINTS = 600         # recorded and live markers: the last 60 s (bounds each message, ~10 KB/robot)
ROBOT_LENGTH = 0.45             # m, the drawn triangle
ROBOT_WIDTH = 0.30

PALETTE = [(0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16), (0.58, 0.4, 0.74),
           (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5), (0.74, 0.74, 0.13), (0.09, 0.75, 0.81)]

Pose = Tuple[float, float, float]


def base_frame(robot: str) -> str:
    """The robot's body frame, as robot_sim names it in its odometry's child_frame_id."""
    return f'{robot}/base_link'


class FleetView:
    """Latest poses and trails of a fleet; `parents`: follower -> parent, `geometries`: follower -> Geometry."""

    def __init__(self, robots: List[str], parents: Optional[Dict[str, str]] = None,
                 geometries: Optional[dict] = None, trail_points: int = LIVE_TRAIL_POINTS):
        self.robots = list(robots)
        self.parents = dict(parents or {})
        self.geometries = dict(geometries or {})
        self.poses: Dict[str, Pose] = {}
        self.stamp_ns = 0                            # the latest sample's stamp
        self.trails: Dict[str, deque] = {r: deque(maxlen=int(trail_points)) for r in self.robots}
        self._trail_slot: Dict[str, int] = {}
        self._next_due: Optional[int] = None

    @classmethod
    def from_scenario_json(cls, text: str, trail_points: int = LIVE_TRAIL_POINTS) -> Optional['FleetView']:
        """The view of the run that `/formation/scenario` (its JSON) describes; None for a single-robot task
        or a scenario that does not parse."""
        from .scenario import load_yaml, parse_scenario
        try:
            scn = parse_scenario(load_yaml(json.loads(text)['scenario_yaml']))
        except Exception:  # noqa: BLE001 - a viewer does without a scenario it cannot read
            return None
        return cls([r.name for r in scn.robots], {r.name: r.parent for r in scn.robots if r.parent},
                   {r.name: r.geometry for r in scn.robots if r.geometry is not None}, trail_points)

    def update(self, robot: str, stamp_ns: int, x: float, y: float, th: float) -> None:
        if robot not in self.trails or not all(map(math.isfinite, (x, y, th))):
            return
        self.poses[robot] = (x, y, th)
        self.stamp_ns = max(self.stamp_ns, int(stamp_ns))
        slot = int(stamp_ns) // TRAIL_PERIOD_NS
        if self._trail_slot.get(robot) != slot:
            self._trail_slot[robot] = slot
            self.trails[robot].append((x, y))

    def due(self, time_ns: int) -> bool:
        """True once per VIEW_PERIOD_NS of `time_ns` (the caller then publishes the view)."""
        if self._next_due is None or time_ns >= self._next_due:
            self._next_due = max((self._next_due or time_ns) + VIEW_PERIOD_NS, time_ns)
            return True
        return False

    def slots(self) -> Dict[str, Pose]:
        """follower -> where it should be: its offset point on the slot, its own heading (so the outline
        covers the robot exactly when (ex, ey) = 0); for followers whose parent and own pose are known."""
        from .core.formation import desired_pose
        return {f: desired_pose(self.poses[p], self.geometries[f], self.poses[f][2])
                for f, p in self.parents.items() if p in self.poses and f in self.poses and f in self.geometries}

    def edges(self) -> List[Tuple[str, str]]:
        return [(p, c) for c, p in self.parents.items() if p in self.poses and c in self.poses]


def triangle(pose: Pose, length: float = ROBOT_LENGTH, width: float = ROBOT_WIDTH) -> List[Tuple[float, float]]:
    """The corners (tip, rear left, rear right) of a robot drawn at `pose`, its centre on the axle."""
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    local = [(length * 2 / 3, 0.0), (-length / 3, width / 2), (-length / 3, -width / 2)]
    return [(x + c * u - s * v, y + s * u + c * v) for u, v in local]


def odom_pose(cdr: bytes) -> Tuple[int, Pose]:
    """(stamp_ns, (x, y, heading)) of a serialized nav_msgs/Odometry, read in place (`nmr_formation.cdr`):
    the recorder sees every odometry sample, and building each message costs 30 times more."""
    got = read_cdr(T_ODOM, cdr)
    if got is None:
        return _odom_pose_deserialized(cdr)
    stamp, (x, y, th, _v, _w) = got
    return stamp, (x, y, th)


def _odom_pose_deserialized(cdr: bytes) -> Tuple[int, Pose]:
    from nav_msgs.msg import Odometry
    from rclpy.serialization import deserialize_message
    msg = deserialize_message(cdr, Odometry)
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    return msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec, (p.x, p.y, yaw_of(q.x, q.y, q.z, q.w))


def _time(ns: int):
    from builtin_interfaces.msg import Time
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return Time(sec=sec, nanosec=nsec)


def marker_array(view: FleetView, stamp_ns: int):
    """The fleet as a visualization_msgs/MarkerArray in frame `world` (see the module docstring)."""
    from geometry_msgs.msg import Point
    from visualization_msgs.msg import Marker, MarkerArray
    stamp = _time(stamp_ns)
    out = MarkerArray()

    def marker(ns, mid, kind, color, alpha=1.0):
        m = Marker()
        m.header.frame_id = WORLD_FRAME
        m.header.stamp = stamp
        m.ns, m.id, m.type, m.action = ns, mid, kind, Marker.ADD
        m.color.r, m.color.g, m.color.b, m.color.a = (*color, alpha)
        m.pose.orientation.w = 1.0
        m.scale.x = m.scale.y = m.scale.z = 1.0
        return m

    slots = view.slots()
    for i, r in enumerate(view.robots):
        pose = view.poses.get(r)
        if pose is None:
            continue
        color = PALETTE[i % len(PALETTE)]
        body = marker('robots', i, Marker.TRIANGLE_LIST, color)
        body.points = [Point(x=px, y=py, z=0.0) for px, py in triangle(pose)]
        out.markers.append(body)
        label = marker('labels', i, Marker.TEXT_VIEW_FACING, color)
        label.pose.position.x, label.pose.position.y, label.pose.position.z = pose[0], pose[1], 0.35
        label.scale.x = label.scale.y = label.scale.z = 0.25
        label.text = r
        out.markers.append(label)
        trail = list(view.trails[r])
        if trail and trail[-1] != pose[:2]:
            trail.append(pose[:2])
        if len(trail) >= 2:
            line = marker('trails', i, Marker.LINE_STRIP, color, 0.8)
            line.scale.x = 0.03
            line.points = [Point(x=px, y=py, z=0.0) for px, py in trail]
            out.markers.append(line)
        if r in slots:
            corners = triangle(slots[r])
            outline = marker('slots', i, Marker.LINE_STRIP, color, 0.9)
            outline.scale.x = 0.02
            outline.points = [Point(x=px, y=py, z=0.0) for px, py in (*corners, corners[0])]
            out.markers.append(outline)
    edges = view.edges()
    if edges:
        lines = marker('edges', 0, Marker.LINE_LIST, (0.4, 0.4, 0.4), 0.9)
        lines.scale.x = 0.02
        for p, c in edges:
            for name in (p, c):
                lines.points.append(Point(x=view.poses[name][0], y=view.poses[name][1], z=0.0))
        out.markers.append(lines)
    return out


def frame_transforms(view: FleetView, stamp_ns: int) -> list:
    """world -> <robot>/base_link for every robot with a pose: geometry_msgs/TransformStamped messages."""
    from geometry_msgs.msg import TransformStamped
    out = []
    for r in view.robots:
        pose = view.poses.get(r)
        if pose is None:
            continue
        t = TransformStamped()
        t.header.stamp = _time(stamp_ns)
        t.header.frame_id = WORLD_FRAME
        t.child_frame_id = base_frame(r)
        t.transform.translation.x, t.transform.translation.y = pose[0], pose[1]
        t.transform.rotation.z, t.transform.rotation.w = math.sin(pose[2] / 2), math.cos(pose[2] / 2)
        out.append(t)
    return out


class ViewWriter:
    """Feeds a FleetView from a stream of (topic, cdr) and writes the view messages to a sink with the
    BagWriter interface (add_topic, write): the recorder's bag, the live server.  `wanted(topic)`: whether
    the sink takes that topic (the recorder's filters)."""

    def __init__(self, sink, wanted=lambda topic: True):
        self.sink = sink
        self.view: Optional[FleetView] = None
        self._odom: Dict[str, str] = {}
        self._markers = wanted(MARKERS_TOPIC)
        self._frames = wanted(FRAMES_TOPIC)
        self._registered = False
        self._last: Dict[str, int] = {}       # robot -> stamp of its last odom
        self._pending: Optional[int] = None   # a due instant waiting for every robot's odom of it

    def on_message(self, topic: str, data: bytes, log_ns: int) -> None:
        if topic == SCENARIO_TOPIC:
            from rclpy.serialization import deserialize_message
            from std_msgs.msg import String
            try:
                view = FleetView.from_scenario_json(deserialize_message(data, String).data)
            except Exception:  # noqa: BLE001
                view = None
            if view is not None and (self.view is None or view.robots != self.view.robots):
                self.view = view
                self._odom = {robot_topic(r, ODOM): r for r in view.robots}
            return
        if self.view is None or (not self._markers and not self._frames):
            return
        robot = self._odom.get(topic)
        if robot is None:
            return
        stamp_ns, (x, y, th) = odom_pose(data)
        self.view.update(robot, stamp_ns, x, y, th)
        self._last[robot] = stamp_ns
        if robot == self.view.robots[0] and self.view.due(stamp_ns):
            if self._pending is not None:     # a robot never reached the previous one (stopped): as it is
                self.write_view(self._pending)
            self._pending = stamp_ns
        # written once every robot's odom of the due instant is in, stamped and logged at that instant:
        # the same messages whatever order the robots' samples arrived in (two lockstep runs record the
        # same bytes), and in wall time a view of one instant of the whole fleet
        if self._pending is not None and all(self._last.get(r, -1) >= self._pending for r in self.view.robots):
            pending, self._pending = self._pending, None
            self.write_view(pending)

    def write_view(self, stamp: int) -> None:
        """The view of instant `stamp` [ns] (its stamp and its log time)."""
        from rclpy.serialization import serialize_message
        if not self._registered:
            if self._markers:
                self.sink.add_topic(MARKERS_TOPIC, T_MARKERS)
            if self._frames:
                self.sink.add_topic(FRAMES_TOPIC, T_TRANSFORM)
            self._registered = True
        if self._markers:
            self.sink.write(MARKERS_TOPIC, serialize_message(marker_array(self.view, stamp)), stamp, stamp)
        if self._frames:
            transforms = frame_transforms(self.view, stamp)
            for t in transforms:
                self.sink.write(FRAMES_TOPIC, serialize_message(t), stamp, stamp)
            frames = getattr(self.sink, 'frames', None)
            if frames is not None:
                frames(transforms)
