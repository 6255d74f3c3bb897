"""Shared shell of the nmr_formation nodes: parameters, QoS, health, the start protocol and main().

The nodes are thin shells around `nmr_formation.core`: they declare their parameters here, take their
inputs from topics, call the core once per timer tick and publish the result.  Everything that is the
same in every node lives in this module:

* `Param` / `declare_parameters` / `watch_parameters`: parameters with descriptors (description, range,
  explicit type); the structural ones read-only, the `dynamic` ones (gains, limits, timeouts) writable
  while the node runs, checked like at start-up and applied by the node (`ShellNode.prepare_parameters`);
  a malformed value raises `ConfigError`.  `parameters_help`: the same specs as an executable's --help.
* QoS profiles of docs/interfaces.md: `SENSOR_QOS` (subscriptions to sensor and command topics),
  `PUBLISHER_QOS` (their publishers: the same with a deeper history), `LATCHED_QOS` (`/formation/*`),
  `DIAGNOSTICS_QOS`.
* `Health`: one DiagnosticStatus on `/diagnostics` at 1 Hz and on every change of level, with the
  counters `rejected_nonfinite`, `rejected_stale`, `timeouts` and the `state`.
* `StartGate`: the start protocol (`/formation/start`, `wait_for_start`).
* `Input`: the latest value of one input with its receive time (freshness watchdogs) and its measurement
  time (header stamp, or for stampless Pose2D the DDS publish time: `measurement_time`).
* Input guards (docs/interfaces.md, "Input guards"): `ShellNode.plausible` refuses a measured pose that
  jumps farther than the robot can move (`core.plausibility.JumpGuard`, parameters `jump_params`;
  `rejected_jump`), and `ShellNode._check_publishers` reports an input topic with more publishers than the
  plan's one (`extra_publishers`, WARN naming them).
* `CommandHistory` / `advance_pose`: move a robot's measured pose in time with the commands it was sent
  (`integrate_held`), so a law sees its robot and the parent at one instant, as in the headless reference.
* `ShellNode`: a Node that declares the common parameters and owns a Health and a StartGate;
  `SingleRobotNode`: its `pose`-watchdog variant for the stabilizer and the tracker.
* `subscribe_with_info`: a subscription whose callback gets the message info too, with any executor.

How a node process runs and stops (`run_node`, the executor, signals) is `nmr_formation.nodes.process`.

Every node class takes `**kwargs` through to `rclpy.node.Node`, so nodes can be composed in one process
(several nodes in one executor, each with its own context, namespace, overrides and remappings).  All
time comes from `self.get_clock()`, so `use_sim_time` works.
"""
from __future__ import annotations

import dataclasses
import math
import textwrap
import time
from types import SimpleNamespace
from typing import Callable, Optional, Sequence

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Pose2D, Twist
from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor, ParameterType,
                                SetParametersResult)
from rclpy.exceptions import ParameterException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.time import Duration, Time
from std_msgs.msg import Header

from nmr_formation.core.kinematics import Limits, integrate_held
from nmr_formation.core.plausibility import REINIT, REINIT_SAMPLES, REJECT, JumpBounds, JumpGuard
# the parameter specs are ROS-free (nmr-formation check validates a run's parameters against them)
from nmr_formation.node_params import COMMON_PARAMS, SINGLE_ROBOT_EXTRA, Param

# -- QoS (docs/interfaces.md) --------------------------------------------------------------------------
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

OK = 0
WARN = 1
ERROR = 2
LEVEL_NAMES = {OK: 'OK', WARN: 'WARN', ERROR: 'ERROR'}

COUNTERS = ('rejected_nonfinite', 'rejected_stale', 'timeouts')

WATCHDOG_PERIOD = 0.02   # s: nodes that run on message arrival look for stale inputs this often
REPEAT_LOG = 5.0         # s: a repeated rejection (`Health.reject(..., repeat_log=True)`) is logged at most this often
PUBLISH_ON_REJECT = 0.25  # s: a rejection publishes the diagnostics at once, at most this often
RESET_AFTER_STOP = 1.0   # s: a controller stopped longer than this re-initialises its ISM (s = 0)


class ConfigError(ValueError):
    """A parameter value the node cannot run with; `run_node` logs it and exits with status 2."""


# -- parameters --------------------------------------------------------------------------------------------

TYPE_NAMES = {ParameterType.PARAMETER_BOOL: 'bool', ParameterType.PARAMETER_INTEGER: 'integer',
              ParameterType.PARAMETER_DOUBLE: 'double', ParameterType.PARAMETER_STRING: 'string',
              ParameterType.PARAMETER_DOUBLE_ARRAY: 'double[]', ParameterType.PARAMETER_STRING_ARRAY: 'string[]',
              ParameterType.PARAMETER_INTEGER_ARRAY: 'integer[]', ParameterType.PARAMETER_BOOL_ARRAY: 'bool[]'}


def _constraints(spec: Param) -> list[str]:
    """The constraints that a descriptor has no field for (choices, length)."""
    constraints = []
    if spec.choices:
        constraints.append('one of: ' + ', '.join(map(str, spec.choices)))
    if spec.length is not None:
        constraints.append(f'exactly {spec.length} values')
    return constraints


def _descriptor(spec: Param, ptype: int) -> ParameterDescriptor:
    desc = ParameterDescriptor(description=spec.description, type=ptype, read_only=not spec.dynamic,
                               additional_constraints='; '.join(_constraints(spec)))
    lo = -math.inf if spec.min is None else spec.min
    hi = math.inf if spec.max is None else spec.max
    if ptype == ParameterType.PARAMETER_DOUBLE and (spec.min is not None or spec.max is not None):
        desc.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    if ptype == ParameterType.PARAMETER_INTEGER and (spec.min is not None or spec.max is not None):
        desc.integer_range = [IntegerRange(from_value=int(spec.min if spec.min is not None else -2**63),
                                           to_value=int(spec.max if spec.max is not None else 2**63 - 1),
                                           step=1)]
    return desc


def _as_declared(param: Parameter, ptype: int) -> Parameter:
    """An integer given for a double parameter as that double (integers are exact in doubles): `-p
    v_max:=1`, `initial_pose:=[1,2,0]`, `ros2 param set ... v_max 1`."""
    if ptype == ParameterType.PARAMETER_DOUBLE and param.type_ == Parameter.Type.INTEGER:
        return Parameter(param.name, Parameter.Type.DOUBLE, float(param.value))
    if ptype == ParameterType.PARAMETER_DOUBLE_ARRAY and param.type_ == Parameter.Type.INTEGER_ARRAY:
        return Parameter(param.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in param.value])
    return param


def _coerce_integer_override(node: Node, name: str, ptype: int) -> None:
    overrides = getattr(node, '_parameter_overrides', None)
    if isinstance(overrides, dict) and name in overrides:
        overrides[name] = _as_declared(overrides[name], ptype)


def _plain(value):
    """A parameter value with arrays (rclpy gives array.array or numpy arrays) as lists."""
    return list(value) if isinstance(value, (list, tuple)) or hasattr(value, 'tolist') else value


def check_value(spec: Param, value):
    """`value` of parameter `spec` as the node uses it (arrays as lists); ConfigError if it breaks a
    constraint that the descriptor does not enforce (choices, length, finite doubles).  The range is the
    descriptor's, which rclpy checks at declaration and at every set."""
    value = _plain(value)
    if spec.choices and value not in spec.choices:
        raise ConfigError(f"parameter {spec.name}: {value!r} is not one of "
                          f"{', '.join(map(str, spec.choices))}")
    if spec.length is not None and len(value) != spec.length:
        raise ConfigError(f'parameter {spec.name}: needs exactly {spec.length} values, got {value!r}')
    ptype = spec.ptype
    if ptype == ParameterType.PARAMETER_DOUBLE_ARRAY and not all(math.isfinite(v) for v in value):
        raise ConfigError(f'parameter {spec.name}: values must be finite, got {value!r}')
    if ptype == ParameterType.PARAMETER_DOUBLE and not math.isfinite(value):
        raise ConfigError(f'parameter {spec.name}: must be finite, got {value!r}')
    return value


def declare_parameters(node: Node, specs: Sequence[Param]) -> SimpleNamespace:
    """Declare `specs` on `node` and return their values as attributes (arrays as lists).

    An array parameter with an empty default is declared typed and unset (an empty list would make it a
    byte array); its value here is [].
    """
    values = {}
    for spec in specs:
        ptype = spec.ptype
        _coerce_integer_override(node, spec.name, ptype)
        default = spec.default
        if ptype == ParameterType.PARAMETER_DOUBLE_ARRAY:
            default = [float(v) for v in default]
        if isinstance(default, (list, tuple)) and not default:
            default = Parameter.Type(ptype)
        try:
            value = node.declare_parameter(spec.name, default, _descriptor(spec, ptype)).value
        except ParameterException as exc:
            raise ConfigError(f'parameter {spec.name}: {exc}') from None
        values[spec.name] = [] if value is None else check_value(spec, value)
    return SimpleNamespace(**values)


def watch_parameters(node: Node, specs: Sequence[Param], prepare: Callable) -> None:
    """Let the dynamic parameters of `specs` change while `node` runs.

    A set (the `set_parameters` services, i.e. `ros2 param set`) is checked by rclpy against the descriptor
    (read-only, type, range), then here against the other constraints (`check_value`), then by
    `prepare(p, changed)`: `p` is `node.p` with the new values, `changed` their names; it builds what the
    node will run with (a law refuses gains by raising ValueError or ConfigError, the reason goes back to
    the caller) and returns a `commit()` that puts it in place, called once rclpy has stored the values;
    `node.p` is then the new namespace.  Integers given for doubles are taken (`_as_declared`).  rclpy
    publishes every accepted set on /parameter_events, which `nmr-formation run` records.
    """
    by_name = {s.name: s for s in specs}
    pending: list[Callable[[], None]] = []

    def pre_set(params):
        return [_as_declared(q, by_name[q.name].ptype) if q.name in by_name else q for q in params]

    def on_set(params):
        ours = [q for q in params if q.name in by_name]
        pending.clear()
        if not ours:
            return SetParametersResult(successful=True)
        new = SimpleNamespace(**vars(node.p))
        try:
            for q in ours:
                spec = by_name[q.name]
                if not spec.dynamic:
                    raise ConfigError(f'parameter {q.name} is read-only')
                setattr(new, q.name, check_value(spec, q.value))
            commit = prepare(new, {q.name for q in ours})
        except (ConfigError, ValueError) as exc:
            given = ', '.join(f'{q.name} = {_plain(q.value)!r}' for q in ours)
            node.get_logger().warning(f'refused {given}: {exc}')
            return SetParametersResult(successful=False, reason=str(exc))

        def apply():
            commit()
            node.p = new
            node.get_logger().info('set ' + ', '.join(f'{q.name} = {getattr(new, q.name)!r}' for q in ours))
        pending.append(apply)
        return SetParametersResult(successful=True)

    def post_set(params):
        while pending:
            pending.pop(0)()

    node.add_pre_set_parameters_callback(pre_set)
    node.add_on_set_parameters_callback(on_set)
    node.add_post_set_parameters_callback(post_set)


def _format_default(value) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return repr(value)
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(_format_default(v) for v in value) + ']' if value else 'unset ([])'
    return f'{value!r}'


HELP_WIDTH = 100


def parameters_help(specs: Sequence[Param]) -> str:
    """The parameter list of an executable's --help: name, type, default, constraints, writable or
    read-only, description; from the specs the node declares."""
    lines = textwrap.wrap('parameters (give them after --ros-args: -p NAME:=VALUE, or --params-file FILE; '
                          'the writable ones can also be set while the node runs, e.g. `ros2 param set '
                          '/<ns>/<node> NAME VALUE`, checked against the same constraints):', HELP_WIDTH)
    for spec in specs:
        ptype = spec.ptype
        facts = [TYPE_NAMES.get(ptype, str(ptype)), f'default {_format_default(spec.default)}']
        if spec.min is not None and spec.max is not None:
            facts.append(f'in [{spec.min:g}, {spec.max:g}]')
        elif spec.min is not None:
            facts.append(f'>= {spec.min:g}')
        elif spec.max is not None:
            facts.append(f'<= {spec.max:g}')
        facts += _constraints(spec)
        facts.append('writable' if spec.dynamic else 'read-only')
        lines.append(f'  {spec.name}  ({"; ".join(facts)})')
        lines += textwrap.wrap(spec.description, HELP_WIDTH, initial_indent=' ' * 6, subsequent_indent=' ' * 6)
    lines.append("  and rclpy's own use_sim_time (bool; default false): the node clock follows /clock")
    return '\n'.join(lines)


def limits_from(v_max: float, w_max: float) -> Limits:
    """Limits from the `v_max`, `w_max` parameters (0.0 = unlimited)."""
    return Limits(v_max if v_max > 0.0 else math.inf, w_max if w_max > 0.0 else math.inf)


# -- small helpers -----------------------------------------------------------------------------------------

def all_finite(*values) -> bool:
    return all(math.isfinite(v) for v in values)


def is_finite_pose(pose) -> bool:
    """True if a Pose2D message or an (x, y, theta) sequence has only finite values."""
    if hasattr(pose, 'theta'):
        return all_finite(pose.x, pose.y, pose.theta)
    return all_finite(*pose)


def is_finite_twist(twist) -> bool:
    return all_finite(twist.linear.x, twist.linear.y, twist.linear.z,
                      twist.angular.x, twist.angular.y, twist.angular.z)


def is_finite_odom(msg) -> bool:
    p, q = msg.pose.pose.position, msg.pose.pose.orientation
    return all_finite(p.x, p.y, p.z, q.x, q.y, q.z, q.w) and is_finite_twist(msg.twist.twist)


def yaw_from_quaternion(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def quaternion_from_yaw(q, yaw: float):
    """Fill geometry_msgs/Quaternion `q` with a rotation of `yaw` about z; returns q."""
    q.x = q.y = 0.0
    q.z = math.sin(0.5 * yaw)
    q.w = math.cos(0.5 * yaw)
    return q


def pose_from_odom(msg) -> tuple[float, float, float]:
    p = msg.pose.pose.position
    return p.x, p.y, yaw_from_quaternion(msg.pose.pose.orientation)


def advance_pose(pose, v: float, w: float, dt: float, step: float = 0.001) -> tuple[float, float, float]:
    """The pose `dt` seconds later (earlier, if dt < 0) with (v, w) held: `integrate_held` with RK4 steps."""
    if dt == 0.0:
        return tuple(pose)
    state = integrate_held(np.array([pose], dtype=float), np.array([float(v)]), np.array([float(w)]),
                           0.0, dt, math.copysign(step, dt))
    return tuple(float(q) for q in state[0])


class CommandHistory:
    """The (v, w) commands a node published, with when; moves its robot's measured pose in time.

    A measured pose is a few ms old when the law runs (the sim publishes on its own timer, and more on a
    loaded machine); some laws do not tolerate that delay (the chained-form stabiliser fails from about
    8 ms).  `advance(pose, t_from, t_to)` moves the pose from its measurement instant to another with the
    commands that were in force in between (each from its publication on; delivery is ~1 ms).
    """

    def __init__(self, keep: float = 2.0):
        self._items: list[tuple[int, float, float]] = []     # (ns, v, w), oldest first
        self._keep_ns = int(keep * 1e9)

    def record(self, t: Time, v: float, w: float) -> None:
        ns = t.nanoseconds
        self._items.append((ns, float(v), float(w)))
        # drop what is older than `keep`, but keep the command in force at that horizon
        while len(self._items) > 1 and self._items[1][0] < ns - self._keep_ns:
            self._items.pop(0)

    def speed_spread(self, a_ns: int, b_ns: int) -> float:
        """max - min of the commanded v in force at some instant of [a, b]."""
        vs = [self.command_at(a_ns)[0]] + [v for t, v, _ in self._items if a_ns < t <= b_ns]
        return max(vs) - min(vs)

    def command_at(self, ns: int) -> tuple[float, float]:
        for t, v, w in reversed(self._items):
            if t <= ns:
                return v, w
        return 0.0, 0.0

    def advance(self, pose, t_from: Time, t_to: Time, step: float = 0.001):
        a, b = t_from.nanoseconds, t_to.nanoseconds
        if a == b:
            return tuple(pose)
        lo, hi = min(a, b), max(a, b)
        points = [lo] + sorted({t for t, _, _ in self._items if lo < t < hi}) + [hi]
        segments = list(zip(points[:-1], points[1:]))
        if b < a:                                        # backwards in time: last segment first
            segments.reverse()
        for start, end in segments:
            v, w = self.command_at(start)
            dt = (end - start) * 1e-9
            pose = advance_pose(pose, v, w, dt if b > a else -dt, step)
        return tuple(pose)


def seconds(duration: Duration) -> float:
    return duration.nanoseconds * 1e-9


def stamp_age(now: Time, stamp) -> Optional[float]:
    """Age [s] of a header stamp by the node clock `now`; None for a zero (unset) stamp."""
    if stamp.sec == 0 and stamp.nanosec == 0:
        return None
    return seconds(now - Time.from_msg(stamp, clock_type=now.clock_type))


def measurement_time(node: Node, info, now: Time, timeout: float, grid=None) -> Time:
    """When a stampless message (Pose2D) was measured: from its DDS source timestamp, else its arrival.

    The source timestamp is taken when the node runs on system time (it is a system-clock instant) and is
    plausible (not in the future, at most `timeout` old); with use_sim_time it is the arrival time.  With
    `grid` = (start, period), the sample grid the sims measure on (`robot_sim`: the pose published after
    t_k = start + k period is the pose at t_k), the instant is snapped down to the grid, so a publication
    delayed by less than a period (a preempted process) is still dated exactly.
    """
    if info is None or node.get_clock().ros_time_is_active:
        sent = now
    else:
        ns = info.get('source_timestamp') if isinstance(info, dict) else getattr(info, 'source_timestamp', None)
        sent = Time(nanoseconds=int(ns), clock_type=now.clock_type) if ns else now
        if not (sent <= now and seconds(now - sent) <= timeout):
            sent = now
    if grid is None or grid[0] is None or sent < grid[0]:
        return sent
    start, period_ns = grid[0], grid[1]
    k = (sent.nanoseconds - start.nanoseconds) // period_ns
    return Time(nanoseconds=start.nanoseconds + k * period_ns, clock_type=now.clock_type)


MAX_MISDATED = 3          # misdated poses refused in a row; the next is taken (the robot really jumped)
MISDATED_FRACTION = 0.5   # of the motion over one sample period (see `misdated`)
MISDATED_FLOOR = 0.002    # m


def misdated(pose, predicted, speed: float, period: float, slack: float = 0.0) -> bool:
    """True if a Pose2D is implausibly far from where the robot was predicted at its date.

    A pose published by a sim preempted for more than a period between measuring and publishing is
    dated (by `measurement_time`) j >= 1 periods after its true instant, so it lies about j * speed *
    period behind the prediction; a correctly dated one lies within the prediction's own error (a few
    tenths of a mm at 100 Hz).  The test is |pose - predicted| > MISDATED_FRACTION * speed * period +
    MISDATED_FLOOR + slack: the floor keeps it quiet at low speed, where a misdating is harmless anyway, and
    `slack` is what the predictor knows it may be off by (e.g. a command that took effect a little later).
    """
    d = math.hypot(pose[0] - predicted[0], pose[1] - predicted[1])
    return d > MISDATED_FRACTION * abs(speed) * period + MISDATED_FLOOR + slack


def twist_predictor(inp: 'Input', v: float, w: float):
    """`predict` for `ShellNode.accept_pose`: the robot moved on from its previous sample with (v, w) held."""
    pose, measured = inp.value, inp.measured
    return lambda t: (advance_pose(pose, v, w, seconds(t - measured)), v)


def sample_period_ns(rate: float) -> int:
    """The sample period 1/rate in whole ns (the grid of `measurement_time`)."""
    return int(round(1e9 / rate))


def jump_bounds_of(p) -> JumpBounds:
    """The JumpBounds of a node's parameters (inactive without `jump_params`)."""
    if not hasattr(p, 'jump_speed'):
        return JumpBounds()
    return JumpBounds(p.jump_speed if p.jump_speed > 0.0 else math.inf,
                      p.jump_turn_rate if p.jump_turn_rate > 0.0 else math.inf, p.jump_slack, p.jump_heading_slack)


class Input:
    """The latest accepted value of one input, when it was received and when it was measured (node clock).

    `received` drives the freshness watchdog; `measured` (the header stamp or the publish time, else the
    arrival) is the instant the value describes.
    """

    def __init__(self, label: str, topic: str):
        self.label, self.topic = label, topic
        self.value = None
        self.received: Optional[Time] = None
        self.measured: Optional[Time] = None
        self.misdated_in_row = 0
        self.guard: Optional[JumpGuard] = None      # the jump check of a measured pose (`ShellNode.plausible`)

    def put(self, value, now: Time, measured: Optional[Time] = None) -> None:
        self.value, self.received = value, now
        self.measured = now if measured is None else measured

    def age(self, now: Time) -> Optional[float]:
        return None if self.received is None else seconds(now - self.received)

    def fresh(self, now: Time, timeout: float) -> bool:
        age = self.age(now)
        return age is not None and age <= timeout

    def describe_stale(self, now: Time, timeout: float) -> str:
        age = self.age(now)
        what = 'no message yet' if age is None else f'no message for > {timeout:g} s'
        return f'{self.label} ({self.topic}): {what}'


# -- health --------------------------------------------------------------------------------------------

class Health:
    """The node's DiagnosticStatus on /diagnostics: at 1 Hz and whenever the level changes.

    `set(level, state, message)` gives the node's main condition (logged once per change of state);
    `reject(counter, what)` counts a rejected input and raises the level to WARN for `hold` seconds.
    """

    def __init__(self, node: Node, robot: str, state: str = 'starting', hold: float = 1.0):
        self._node = node
        self.name = node.get_fully_qualified_name()
        self.robot = robot
        self.counters = {name: 0 for name in COUNTERS}
        self.hold = hold
        self._base = (OK, state, '')
        self._rejection: Optional[tuple[Time, str]] = None
        self._published_level: Optional[int] = None
        self._logged: set[str] = set()        # counters whose first rejection was logged
        self._repeats: dict[str, tuple] = {}  # counter -> (when last logged, rejections since)
        self.values: dict[str, str] = {}      # further key-values (`set_value`)
        self.alerts: dict[str, str] = {}      # standing conditions that hold the level at WARN (`alert`)
        self._published_at: Optional[Time] = None
        self._pub = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        self._timer = node.create_timer(1.0, self._periodic)

    @property
    def state(self) -> str:
        return self._base[1]

    def level(self, now: Optional[Time] = None) -> int:
        return self._effective(now)[0]

    def count(self, counter: str, n: int = 1) -> None:
        self.counters[counter] = self.counters.get(counter, 0) + n

    def set(self, level: int, state: str, message: str = '') -> None:
        old_level, old_state, _ = self._base
        self._base = (level, state, message)
        if state != old_state or level != old_level:
            log = self._node.get_logger()
            text = f'{state}' + (f': {message}' if message else '')
            if level >= ERROR:
                log.error(text)
            elif level == WARN:
                log.warning(text)
            else:
                log.info(text)
        self._maybe_publish()

    def set_value(self, key: str, value) -> None:
        """A key-value of the status; a change is published at once."""
        if self.values.get(key) != str(value):
            self.values[key] = str(value)
            self.publish()

    def reject(self, counter: str, what: str, repeat_log: bool = False) -> None:
        """Count a rejected input, WARN for `hold` s.  Logged the first time; with `repeat_log` again at most
        every REPEAT_LOG s, with the number refused since.  The diagnostics go out at once (at most every
        PUBLISH_ON_REJECT s), so that a burst is reported while it lasts."""
        now = self._node.get_clock().now()
        self.counters[counter] = self.counters.get(counter, 0) + 1
        self._rejection = (now, what)
        if counter not in self._logged:
            self._logged.add(counter)
            self._repeats[counter] = (now, 0)
            further = (f'further ones are logged at most every {REPEAT_LOG:g} s' if repeat_log
                       else 'further ones are only counted')
            self._node.get_logger().warning(f'{what} ({further}; counted in /diagnostics, {counter})')
        elif repeat_log:
            when, since = self._repeats[counter]
            if seconds(now - when) >= REPEAT_LOG:
                self._repeats[counter] = (now, 0)
                self._node.get_logger().warning(f'{what} ({since + 1} refused since the last such line; '
                                                f'{self.counters[counter]} in all, {counter})')
            else:
                self._repeats[counter] = (when, since + 1)
        if self._published_at is None or abs(seconds(now - self._published_at)) >= PUBLISH_ON_REJECT:
            self.publish()
        else:
            self._maybe_publish()

    def alert(self, key: str, message: Optional[str]) -> None:
        """A standing condition (`message`; None clears it) that holds the level at WARN at least, its
        message appended to the status message; logged when it appears or changes."""
        if message is None:
            if self.alerts.pop(key, None) is not None:
                self._node.get_logger().info(f'cleared: {key}')
                self.publish()
            return
        if self.alerts.get(key) != message:
            self.alerts[key] = message
            self._node.get_logger().warning(message)
            self.publish()

    def _effective(self, now: Optional[Time] = None) -> tuple[int, str, str]:
        level, state, message = self._base
        if self._rejection is not None and level < WARN:
            now = now or self._node.get_clock().now()
            when, what = self._rejection
            if seconds(now - when) <= self.hold:
                level, message = WARN, what
        if self.alerts:
            level = max(level, WARN)
            message = '; '.join([m for m in (message, *self.alerts.values()) if m])
        return level, state, message

    def _maybe_publish(self) -> None:
        if self._effective()[0] != self._published_level:
            self.publish()

    def _periodic(self) -> None:
        self.publish()

    def status(self) -> DiagnosticStatus:
        level, state, message = self._effective()
        values = [KeyValue(key=k, value=str(v)) for k, v in self.counters.items()]
        values += [KeyValue(key=k, value=v) for k, v in self.values.items()]
        values.append(KeyValue(key='state', value=state))
        return DiagnosticStatus(level=bytes([level]), name=self.name, message=message,
                                hardware_id=self.robot, values=values)

    def publish(self) -> None:
        status = self.status()
        self._published_level = status.level[0]
        msg = DiagnosticArray()
        self._published_at = self._node.get_clock().now()
        msg.header.stamp = self._published_at.to_msg()
        msg.status = [status]
        self._pub.publish(msg)


# -- start protocol ------------------------------------------------------------------------------------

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


# -- the node base ----------------------------------------------------------------------------------------

MATCH_CHECK_PERIOD = 0.1      # s, until every subscription has a matched publisher
MATCH_REPORT_PERIOD = 1.0     # s of steady time: the matched report is repeated this often until the start
UNMATCHED_KEY = 'unmatched_inputs'
UNMATCHED_TOPICS_KEY = 'unmatched_topics'
PUBLISHER_CHECK_PERIOD = 0.5  # s: how often a node looks for more publishers on its inputs than planned
PLANNED_PUBLISHERS = 1        # every input topic of the plan has exactly one publisher (launch_plan)
EXTRA_PUBLISHERS_KEY = 'extra_publishers'
UNWATCHED_TOPICS = (START_TOPIC, '/clock', '/parameter_events')   # (publishers: the orchestrator, the clock)
JUMP_COUNTER = 'rejected_jump'
GUARD_COUNTERS = (JUMP_COUNTER, 'jump_reinit', 'over_limit_commands')   # what run.json collects


class ShellNode(Node):
    """Node with the common parameters (`wait_for_start`, `robot`), a Health and a StartGate.

    A subclass lists its own parameters in `PARAMS`; `parameter_specs()` is everything it declares (what
    its --help shows).  Its dynamic parameters take effect through `prepare_parameters`.
    """

    PARAMS: Sequence[Param] = ()

    @classmethod
    def parameter_specs(cls, params: Optional[Sequence[Param]] = None) -> list[Param]:
        return [*COMMON_PARAMS, *(cls.PARAMS if params is None else params)]

    def __init__(self, node_name: str, params: Optional[Sequence[Param]] = None, **kwargs):
        super().__init__(node_name, **kwargs)
        robot_default = self.get_namespace().strip('/')
        self.specs = [dataclasses.replace(s, default=robot_default) if s.name == 'robot' else s
                      for s in self.parameter_specs(params)]
        self.p = declare_parameters(self, self.specs)
        self.robot = self.p.robot
        self.base_frame = f'{self.robot}/base_link' if self.robot else 'base_link'
        self.health = Health(self, self.robot, 'waiting_for_start' if self.p.wait_for_start else 'starting')
        self.gate = StartGate(self, self.p.wait_for_start, on_start=self.on_start)
        rate = getattr(self.p, 'pose_rate', 0.0)
        self.pose_period_ns = sample_period_ns(rate) if rate > 0.0 else None
        self.jump_bounds = jump_bounds_of(self.p)
        if self.jump_bounds.active:
            self.health.count(JUMP_COUNTER, 0)               # listed in the diagnostics from the start
        self._foreign: dict[str, tuple] = {}                 # topic -> publishers seen beyond the plan's
        self._publisher_timer = self.create_timer(PUBLISHER_CHECK_PERIOD, self._check_publishers,
                                                  clock=steady_clock())
        # steady: under use_sim_time a ROS-time timer would wait for the first /clock, which comes after
        # the start, which waits for this check
        self._match_reported = float('-inf')     # time.monotonic() of the last repeated matched report
        self._match_timer = self.create_timer(MATCH_CHECK_PERIOD, self._check_matched, clock=steady_clock())
        watch_parameters(self, self.specs, self.prepare_parameters)

    def prepare_parameters(self, p: SimpleNamespace, changed: set) -> Callable[[], None]:
        """Hook: dynamic parameters `changed` are to take the values in `p` (the node's parameters with the
        new values).  Build what the node then runs with, raise ValueError / ConfigError to refuse, and
        return the commit() that puts it in place (see `watch_parameters`).  A node that declares dynamic
        parameters overrides it (and calls the base class's)."""
        return lambda: None

    def create_subscription(self, msg_type, topic, callback, qos_profile, **kwargs):
        """rclpy's create_subscription for message-only callbacks; a callback that takes (msg, info) is
        refused here, under any executor: rclpy 7.1's EventsExecutor (the one node processes spin, see
        `nodes.process`) calls it with a single (msg, info) tuple, which crashed the stabilizer, the tracker
        and the extended observer at their first message.  Such callbacks go through `subscribe_with_info`."""
        from rclpy.subscription import Subscription
        sub = super().create_subscription(msg_type, topic, callback, qos_profile, **kwargs)
        if (sub._callback_type is Subscription.CallbackType.WithMessageInfo
                and not getattr(callback, WITH_INFO_MARK, False)):
            self.destroy_subscription(sub)
            raise TypeError(f'{self.get_fully_qualified_name()}: the callback of {topic!r} takes (msg, info): '
                            'subscribe with nmr_formation.nodes.common.subscribe_with_info')
        return sub

    def _check_matched(self) -> None:
        """`unmatched_inputs` in the diagnostics: how many of this node's subscriptions have no publisher
        matched at the DDS level (`get_publisher_count`), and `unmatched_topics` which.  The orchestrator
        starts a run only when every node reports 0: the ROS graph lists both ends of a topic before the two
        processes have discovered each other, and then the first samples after the start never arrive
        (seen: an observer without its parent's poses until 0.3 s after the start, in 4 of 10 runs).

        Once 0, the report is repeated every MATCH_REPORT_PERIOD s of steady time until the start instant
        is known: a report published before this node's diagnostics writer had matched the orchestrator's
        reader is lost (the topic is volatile), and under lockstep the Health's own 1 Hz timer runs on
        simulation time, which stands still until the start (seen: a run that waited 90 s for a report
        sent once, 1 in ~60 lockstep runs in CI)."""
        if self.gate.start_time is not None:
            self._match_timer.cancel()
            return
        unmatched = [sub.topic_name for sub in self.subscriptions if sub.get_publisher_count() == 0]
        self.health.set_value(UNMATCHED_TOPICS_KEY, ' '.join(unmatched))
        self.health.set_value(UNMATCHED_KEY, len(unmatched))
        if unmatched:
            return
        now = time.monotonic()
        if now - self._match_reported >= MATCH_REPORT_PERIOD:
            self._match_reported = now
            self.health.publish()

    def _check_publishers(self) -> None:
        """`extra_publishers` in the diagnostics, and WARN naming them: input topics with more publishers
        than the plan's one (a second publisher on a parent's pose is a forger, or a mistake).  rclpy 7.1
        does not say which publisher sent a sample (MessageInfo has no publisher_gid before rclpy 10), so
        their samples cannot be told apart: those that jump are refused by `plausible`."""
        found = {}
        for sub in list(self.subscriptions):
            topic = sub.topic_name
            if topic in UNWATCHED_TOPICS:
                continue
            try:
                if self.count_publishers(topic) <= PLANNED_PUBLISHERS:
                    continue
                found[topic] = tuple(sorted(info.node_namespace.rstrip('/') + '/' + info.node_name
                                            for info in self.get_publishers_info_by_topic(topic)))
            except Exception:  # noqa: BLE001 - the graph is gone at shutdown
                return
        if found == self._foreign:
            return
        self._foreign = found
        self.health.set_value(EXTRA_PUBLISHERS_KEY, sum(len(v) - PLANNED_PUBLISHERS for v in found.values()))
        self.health.alert('extra publishers', None if not found else 'more publishers than planned on ' + '; '.join(
            f"{topic} ({', '.join(names)})" for topic, names in sorted(found.items())))

    def plausible(self, inp: 'Input', pose, measured: Time, now: Optional[Time], timeout: float) -> bool:
        """The jump check (`core.plausibility.JumpGuard`) of a measured pose for `inp`: False (counted as
        rejected_jump, WARN, a log line at most every REPEAT_LOG s) when it lies farther from the last
        accepted pose than the robot can move; a new place is taken once its samples agree and the old one
        has gone silent for `timeout` (counted as jump_reinit).  `now`: the arrival (None: judge by
        `measured` alone, as in lockstep)."""
        if not self.jump_bounds.active:
            return True
        if inp.guard is None:
            # lockstep: a genuine sample is never late, so a place far from the accepted one is never the
            # robot's (a forger whose numbering ran ahead of a slow step was taken once, and stalled the run)
            inp.guard = JumpGuard(self.jump_bounds, timeout, period=(self.pose_period_ns or 0) * 1e-9,
                                  reinit_samples=None if self.p.lockstep else REINIT_SAMPLES)
        guard = inp.guard
        guard.stale_after = timeout
        verdict = guard.check(pose, measured.nanoseconds * 1e-9, None if now is None else now.nanoseconds * 1e-9)
        if verdict == REJECT:
            self._check_publishers()
            names = self._foreign.get(inp.topic)
            self.health.reject(JUMP_COUNTER, f'refused a {inp.label} ({inp.topic}) {guard.reason}: faster than '
                               'the robot can move' + (f"; publishers: {', '.join(names)}" if names else ''),
                               repeat_log=True)
            return False
        if verdict == REINIT:
            self.health.count('jump_reinit')
            self.get_logger().warning(f'{inp.label} ({inp.topic}): {guard.reason}, after {guard.reinit_samples} '
                                      f'agreeing samples and {timeout:g} s without one from the old place')
        return True

    def destroy_node(self):
        """A last /diagnostics with the final counters (the recorder, stopped last, records it)."""
        try:
            self.health.publish()
        except Exception:  # noqa: BLE001 - the context may be gone already
            pass
        return super().destroy_node()

    def on_start(self) -> None:
        """Hook: the start instant became known (`self.gate.start_time`, possibly still in the future)."""

    def now(self) -> Time:
        return self.get_clock().now()

    def accept_pose(self, inp: 'Input', msg, info, timeout: float, predict=None) -> bool:
        """A Pose2D for `inp`: refused and counted when non-finite or when it jumps (`plausible`), else
        stored with its measurement time.

        With the sims' sample grid known (`pose_rate`) and `predict(t) -> (pose, speed[, slack])`, the
        robot's predicted pose at t from the previous sample, its speed and the prediction's own error
        bound, a pose that is `misdated` is refused
        and counted (`rejected_misdated`), unless MAX_MISDATED were refused in a row.
        """
        if not is_finite_pose(msg):
            self.health.reject('rejected_nonfinite', f'ignored a non-finite {inp.label} message')
            return False
        now = self.now()
        pose = (msg.x, msg.y, msg.theta)
        grid = None if self.pose_period_ns is None else (self.gate.start_time, self.pose_period_ns)
        measured = measurement_time(self, info, now, timeout, grid)
        if not self.plausible(inp, pose, measured, now, timeout):
            return False
        if (predict is not None and grid is not None and grid[0] is not None and inp.measured is not None
                and inp.measured >= grid[0] and measured > inp.measured):
            predicted = predict(measured)
            if predicted is not None and misdated(pose, predicted[0], predicted[1], self.pose_period_ns * 1e-9,
                                                  *predicted[2:]):
                inp.misdated_in_row += 1
                if inp.misdated_in_row <= MAX_MISDATED:
                    self.health.reject('rejected_misdated', f'ignored a {inp.label} published too late to '
                                       'be dated (more than a sample period)')
                    return False
            inp.misdated_in_row = 0
        inp.put(pose, now, measured)
        return True

    def accept_stamp(self, stamp, now: Time, timeout: float, what: str) -> bool:
        """False (and counted) if a header stamp is older than `timeout` by the node clock."""
        age = stamp_age(now, stamp)
        if age is not None and age > timeout:
            self.health.reject('rejected_stale', f'rejected stale {what} (stamp {age:.2f} s old)')
            return False
        return True


def steady_clock():
    """A steady clock for timers that must run in wall time whatever use_sim_time says."""
    from rclpy.clock import Clock, ClockType
    return Clock(clock_type=ClockType.STEADY_TIME)


WITH_INFO_MARK = '_nmr_with_info'       # set on `subscribe_with_info`'s wrapper (`ShellNode.create_subscription`)


def subscribe_with_info(node: Node, msg_type, topic: str, callback: Callable, qos, **kwargs):
    """create_subscription for `callback(msg, info)` (info: the rmw message info, with the DDS source
    timestamp) that works with every executor.

    rclpy 7.1's EventsExecutor calls a with-info subscription callback with one argument, the tuple
    (msg, info), where the other executors pass two; `deliver` takes either.  Its signature binds one
    argument, so rclpy would classify it as message-only: the subscription's callback type is set
    explicitly (rclpy's own attribute, read by both executors).
    """
    from rclpy.subscription import Subscription

    def deliver(*args):
        msg, info = args if len(args) == 2 else args[0]
        callback(msg, info)
    setattr(deliver, WITH_INFO_MARK, True)
    sub = node.create_subscription(msg_type, topic, deliver, qos, **kwargs)
    sub._callback_type = Subscription.CallbackType.WithMessageInfo
    return sub


class SingleRobotNode(ShellNode):
    """Base of the section 3 nodes (stabilizer, tracker): one `pose` input with a freshness watchdog.

    `control_tick(now)` returns the pose to control with (the latest measured pose moved from the instant
    it was published to `now` with the commands sent since), or None after doing the right thing: nothing
    before the start or while the first pose is on its way, v = w = 0 (ERROR, logged once) while the pose
    is stale.  `on_resume(stopped_for)` is called when a fresh pose comes back after a stop.
    """

    @classmethod
    def parameter_specs(cls, params: Optional[Sequence[Param]] = None) -> list[Param]:
        return [*super().parameter_specs(params), *SINGLE_ROBOT_EXTRA]

    def __init__(self, node_name: str, params: Optional[Sequence[Param]] = None, **kwargs):
        super().__init__(node_name, params, **kwargs)
        self.pose_timeout = self.p.pose_timeout
        self.pose = Input('pose', self.resolve_topic_name('pose'))
        subscribe_with_info(self, Pose2D, 'pose', self._on_pose, SENSOR_QOS)
        self.cmd_pub = self.create_publisher(Twist, 'cmd_vel', PUBLISHER_QOS)
        self.commands = CommandHistory()
        self.stopped_since: Optional[Time] = None

    def prepare_parameters(self, p, changed):
        base = super().prepare_parameters(p, changed)

        def commit():
            base()
            self.pose_timeout = p.pose_timeout
        return commit

    def _on_pose(self, msg, info) -> None:
        self.accept_pose(self.pose, msg, info, self.pose_timeout)

    def publish_cmd(self, v: float, w: float) -> None:
        cmd = Twist()
        cmd.linear.x, cmd.angular.z = float(v), float(w)
        self.commands.record(self.get_clock().now(), v, w)
        self.cmd_pub.publish(cmd)

    def stop(self, now: Time, state: str, message: str) -> None:
        if self.stopped_since is None:
            self.stopped_since = now
            self.health.count('timeouts')
        self.health.set(ERROR, state, message)
        self.publish_cmd(0.0, 0.0)

    def on_resume(self, stopped_for: float) -> None:
        """Hook: a fresh pose is back after a stop of `stopped_for` seconds."""

    def control_tick(self, now: Time):
        if not self.gate.started(now):
            return None
        if not self.pose.fresh(now, self.pose_timeout):
            if (self.stopped_since is None and self.pose.received is None
                    and self.gate.elapsed(now) <= self.pose_timeout):
                self.health.set(OK, 'waiting_for_inputs')
                return None
            self.stop(now, 'stopped', f'stale: {self.pose.describe_stale(now, self.pose_timeout)} '
                      '-> v = w = 0')
            return None
        if self.stopped_since is not None:
            self.on_resume(seconds(now - self.stopped_since))
            self.stopped_since = None
        self.health.set(OK, 'running')
        # the pose now: moved from its publication with the commands sent since (see CommandHistory)
        return self.commands.advance(self.pose.value, self.pose.measured, now)
