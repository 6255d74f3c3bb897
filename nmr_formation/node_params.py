"""The nodes' parameters, ROS-free: each executable's `Param` specs (name, default, range, choices, length).

One definition for two users: the nodes declare these specs (`nodes/common.py` builds the descriptors rclpy
enforces from them), and `nmr-formation check` (`preflight`) checks every parameter a run would give a node
against the same specs before anything starts, so that a scenario which passes `check` is one the nodes
accept.  Nothing here imports rclpy; the type codes are rcl_interfaces' ParameterType values (a test checks
them).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Optional

from dataclasses import fields

from .core.config import (FEEDBACKS, RATE, RATE_RANGE, DisturbanceConfig, NoiseConfig, SimulationConfig,
                          WatchdogConfig, ros_name, ros_value, section_field)
from .core.formation import ControllerConfig
from .core.kinematics import DISTURBANCES, Limits
from .core.observer import ObserverConfig, observer_bounds
from .core.plausibility import HEADING_FLOOR, JUMP_FLOOR
from .core.stabilization import StabilizerConfig
from .core.tracking import TrackerConfig
from .core.trajectories import TRAJECTORIES

# rcl_interfaces/msg/ParameterType
PARAMETER_BOOL, PARAMETER_INTEGER, PARAMETER_DOUBLE, PARAMETER_STRING = 1, 2, 3, 4
PARAMETER_BOOL_ARRAY, PARAMETER_INTEGER_ARRAY, PARAMETER_DOUBLE_ARRAY, PARAMETER_STRING_ARRAY = 6, 7, 8, 9
INT64_MIN, INT64_MAX = -2**63, 2**63 - 1


@dataclass(frozen=True)
class Param:
    """One parameter: name, default, description and constraints (the descriptor is built from them).

    `dynamic`: writable while the node runs (`ros2 param set`), checked against the same constraints and
    applied by the node (`ShellNode.prepare_parameters`); every other parameter is read-only, read once at
    start-up (names, topics, rates, the structure of the node).
    """
    name: str
    default: Any
    description: str
    type: Optional[int] = None          # ParameterType.PARAMETER_*; inferred from `default` when None
    min: Optional[float] = None         # inclusive range for numbers
    max: Optional[float] = None
    choices: tuple = ()                 # allowed values of a string parameter
    length: Optional[int] = None        # required length of an array parameter
    dynamic: bool = False               # writable at run time (else read-only)

    @property
    def ptype(self) -> int:
        return self.type if self.type is not None else _infer_type(self.default)


def _infer_type(default) -> int:
    if isinstance(default, bool):
        return PARAMETER_BOOL
    if isinstance(default, int):
        return PARAMETER_INTEGER
    if isinstance(default, float):
        return PARAMETER_DOUBLE
    if isinstance(default, str):
        return PARAMETER_STRING
    if isinstance(default, (list, tuple)) and default:
        if all(isinstance(v, float) for v in default):
            return PARAMETER_DOUBLE_ARRAY
        if all(isinstance(v, str) for v in default):
            return PARAMETER_STRING_ARRAY
    raise TypeError(f'give an explicit type for a parameter with default {default!r}')


# -- the specs ---------------------------------------------------------------------------------------------
# A parameter that configures a scenario section is declared from the section's field (core/config.py
# `setting`: name, default, description, range, choices, dynamic); the rest are the nodes' own.

def param(section, name: str, ros: str | None = None, what: str | None = None) -> Param:
    """The node parameter of the field `name` of a section class, under its ROS name (or `ros`)."""
    f = section_field(section, name)
    meta = f.metadata
    return Param(ros or ros_name(f) or f.name, ros_value(f.default), what or meta['what'], min=meta['min'],
                 max=meta['max'], choices=meta['choices'],
                 length=len(f.default) if isinstance(f.default, tuple) else None, dynamic=meta['dynamic'])


def section_params(section, *names: str) -> list[Param]:
    """The node parameters of a section class: every field with a ROS name (those of `names`), in order."""
    return [param(section, f.name) for f in fields(section)
            if ros_name(f) is not None and (not names or f.name in names)]


def rate_param(default: float = RATE, what: str = 'control') -> Param:
    return Param('rate', default, f'{what} rate [Hz]', min=RATE_RANGE[0], max=RATE_RANGE[1])


def limit_params() -> list[Param]:
    return [Param('v_max', 0.0, 'linear speed limit |v| <= v_max [m/s]; 0.0 = unlimited', min=0.0, dynamic=True),
            Param('w_max', 0.0, 'turn rate limit |w| <= w_max [rad/s]; 0.0 = unlimited', min=0.0, dynamic=True)]


def pose_rate_param() -> Param:
    return Param('pose_rate', 0.0, "rate [Hz] of the sims' sample grid (their publish_rate): a Pose2D is "
                 'dated by snapping its publication time down to it; 0.0 = use the publication time', min=0.0)


def jump_params() -> list[Param]:
    """The jump check of measured poses (`ShellNode.plausible`, `core.plausibility`); the orchestrator sets
    them from the scenario (`launch_plan.jump_parameters`: its limits, slip disturbance and noise)."""
    return [
        Param('jump_speed', 0.0, 'the fastest a measured robot can move [m/s]: a pose farther than jump_speed * '
              'dt + jump_slack from the last accepted one is refused (rejected_jump); 0.0 = no check', min=0.0),
        Param('jump_turn_rate', 0.0, 'the fastest a measured robot can turn [rad/s] (the same check on the '
              'heading, with jump_heading_slack); 0.0 = no heading check', min=0.0),
        Param('jump_slack', JUMP_FLOOR, 'slack of the jump check [m] (measurement noise, quantisation)', min=0.0),
        Param('jump_heading_slack', HEADING_FLOOR, 'slack of the heading jump check [rad]', min=0.0),
    ]


COMMON_PARAMS = [
    Param('wait_for_start', False, 'hold still until /formation/start, and count time from its stamp'),
    Param('robot', '', "robot name (default: the node's namespace without '/')"),
    Param('lockstep', False, 'step in simulation time on /clock, one sample per step (use with use_sim_time; '
          'docs/interfaces.md, lockstep)'),
    Param('lockstep_snapshots', False, 'lockstep: publish this node\'s state every step on '
          '/formation/lockstep/snapshot, so that a restart can resume it (`run --respawn`)'),
    Param('lockstep_resume', '', 'lockstep: resume from this file (written by `run --respawn` for a restarted '
          'node) at the stalled step instead of starting at sample 0'),
]

POSE_TIMEOUT_PARAM = param(WatchdogConfig, 'parent_timeout', 'pose_timeout',
                           'the pose is stale when older than this [s]: publish v = w = 0')

ROBOT_SIM = [
    Param('initial_pose', [0.0, 0.0, 0.0], 'initial pose [x m, y m, theta rad]', length=3),
    *section_params(SimulationConfig),
    *limit_params(),
    Param('disturbance', 'none', 'slip disturbance acting on this robot', choices=tuple(DISTURBANCES)),
    *section_params(DisturbanceConfig),
    *section_params(NoiseConfig),
    param(WatchdogConfig, 'cmd_timeout'),
]

LEADER_REFERENCE = [
    Param('trajectory', 'paper_sine', 'reference trajectory', choices=tuple(TRAJECTORIES)),
    Param('trajectory_params', '{}', "JSON object of the trajectory's parameters, e.g. "
          '{"v": 1.0, "w": 0.5} for circle'),
    rate_param(what='publish'),
    *limit_params(),
]



def geometry_params() -> list[Param]:
    return [
        Param('parent', '', 'name of the parent robot (for messages; the orchestrator remaps parent/*)'),
        Param('separation', 1.0, 'desired separation L^d from the parent [m]', min=1e-6),
        Param('bearing', math.radians(240.0), 'desired bearing psi^d, counter-clockwise from the '
              "parent's heading [rad]"),
        param(ControllerConfig, 'offset', 'offset'),
    ]


FORMATION_CONTROLLER = [
    *geometry_params(),
    *section_params(ControllerConfig),
    Param('feedback', FEEDBACKS[0], 'state: odom of both robots; output: poses and the observer estimate',
          choices=FEEDBACKS),
    param(ObserverConfig, 'type', what='observer whose estimate is used in output feedback'),
    *limit_params(),
    pose_rate_param(),
    param(WatchdogConfig, 'parent_timeout'),
    *jump_params(),
]

# the reference's bounds for a scenario without limits and without observer.estimate_bound
V_BOUND, W_BOUND, SIGMA_BOUND = observer_bounds(ObserverConfig(), Limits())

HGO_OBSERVER = [
    *geometry_params(),
    *section_params(ObserverConfig),
    rate_param(what='observer'),
    Param('v_bound', V_BOUND, 'saturation of v_i^ [m/s] (nmr_formation.core.observer.observer_bounds)',
          min=1e-9, dynamic=True),
    Param('w_bound', W_BOUND, 'saturation of w_i^ [rad/s] (nmr_formation.core.observer.observer_bounds)',
          min=1e-9, dynamic=True),
    Param('sigma_bound', SIGMA_BOUND, 'saturation of sigma^ [m/s] (nmr_formation.core.observer.observer_bounds)',
          min=1e-9, dynamic=True),
    pose_rate_param(),
    param(WatchdogConfig, 'parent_timeout', what='an input older than this [s] is stale: stop publishing '
          'estimates'),
    *jump_params(),
]

STABILIZER = [
    *section_params(StabilizerConfig),
    *limit_params(),
]

TRACKER = [
    *section_params(TrackerConfig),
    Param('reference_pose', [0.0, 0.0, 0.0], 'initial pose of the reference unicycle [x m, y m, theta rad]',
          length=3),
    Param('trajectory', 'circle', 'trajectory of the reference unicycle', choices=tuple(TRAJECTORIES)),
    Param('trajectory_params', '{}', "JSON object of the trajectory's parameters"),
    *limit_params(),
]


def _recorder() -> list[Param]:
    from .core.config import DEFAULT_EXCLUDE     # not from bag: a node process need not load the bag reader
    # All read-only: what is recorded where is fixed for the recording.
    return [
        Param('output', '', 'the bag directory to write; empty = rosbag2_<date>-<time> here'),
        # unset (the empty default) = record all topics
        Param('topics', [], 'topics to record; empty or unset = all', type=PARAMETER_STRING_ARRAY),
        Param('exclude', DEFAULT_EXCLUDE, "regex of topics not to record (searched in the name); '' = none"),
        Param('include_hidden', False, 'also record hidden topics'),
        Param('queue_depth', 1000, 'history depth of each subscription: the messages a topic may have waiting '
              'while the recorder is behind (10 s at 100 Hz); more are dropped, counted and reported as lost',
              min=1),
        # the run's plan (launch_plan): until it records /formation/start the recorder reports on /diagnostics
        # which of these have no publisher matched to its subscription, as every node does for its inputs
        Param('expected_topics', [], 'topics the run will publish; reported unmatched until each has a matched '
              'publisher (empty = no report)', type=PARAMETER_STRING_ARRAY),
        # `run --foxglove`: the live view served from the messages the recorder receives anyway (nmr_formation.live)
        Param('foxglove_port', 0, 'also serve the live view (Foxglove WebSocket on localhost) on this port; '
              '0 = no server', min=0, max=65535),
        Param('foxglove_topics', [], 'the recorded topics the live view serves, besides the fleet view '
              '(empty = all)', type=PARAMETER_STRING_ARRAY),
    ]


RECORDER = _recorder()

LOCKSTEP_CLOCK = [
    Param('robots', [''], 'namespaces of the sims whose cmd_vel_out acknowledges a sample', type=None),
    Param('rate', 100.0, 'sample rate [Hz]: t_k = k / rate', min=1e-3),
    Param('steps', 1, 'samples to run (k = 0 .. steps - 1)', min=1),
    Param('stall_timeout', 1.0, 'report a stall after this long [s, wall] without a completed sample', min=0.01),
    Param('resend', 0.1, 'publish the current /clock again after this long [s, wall] without progress',
          min=0.001),
    Param('recorder_lag', 0, 'hold the clock while the recorder (its /formation/recorded reports) is more than '
          'this many samples behind; 0 = do not wait for a recorder', min=0),
]

# executable -> (its own specs, declared after COMMON_PARAMS?, extra single-robot specs?)
_OWN = {'robot_sim': ROBOT_SIM, 'leader_reference': LEADER_REFERENCE, 'formation_controller': FORMATION_CONTROLLER,
        'hgo_observer': HGO_OBSERVER, 'stabilizer': STABILIZER, 'tracker': TRACKER, 'recorder': RECORDER,
        'lockstep_clock': LOCKSTEP_CLOCK}
SINGLE_ROBOT = ('stabilizer', 'tracker')
SINGLE_ROBOT_EXTRA = [POSE_TIMEOUT_PARAM, pose_rate_param(), *jump_params()]   # their common `pose` input


def specs(executable: str) -> list[Param]:
    """Every parameter `executable` declares, in order (what `<executable> --help` lists)."""
    own = _OWN[executable]
    if executable == 'recorder':
        return list(own)
    extra = SINGLE_ROBOT_EXTRA if executable in SINGLE_ROBOT else []
    return [*COMMON_PARAMS, *own, *extra]


# -- checking values against the specs (what rclpy's descriptor and nodes/params.check_value enforce) -----------

RCLPY_OWN = {'use_sim_time': PARAMETER_BOOL}     # declared by rclpy itself


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def violation(spec: Param, value) -> str | None:
    """Why a node would refuse `value` for `spec` (type, range, choices, length, finiteness), or None."""
    ptype = spec.ptype
    if ptype == PARAMETER_BOOL:
        return None if isinstance(value, bool) else 'must be true or false'
    if ptype == PARAMETER_STRING:
        if not isinstance(value, str):
            return 'must be a string'
        if spec.choices and value not in spec.choices:
            return f"must be one of {', '.join(spec.choices)}"
        return None
    if ptype in (PARAMETER_DOUBLE_ARRAY, PARAMETER_STRING_ARRAY, PARAMETER_INTEGER_ARRAY, PARAMETER_BOOL_ARRAY):
        if not isinstance(value, (list, tuple)):
            return 'must be a list'
        if spec.length is not None and len(value) != spec.length:
            return f'needs exactly {spec.length} values'
        if ptype == PARAMETER_DOUBLE_ARRAY and not all(_is_number(v) and math.isfinite(v) for v in value):
            return 'values must be finite numbers'
        return None
    if ptype == PARAMETER_INTEGER:
        if not isinstance(value, int) or isinstance(value, bool):
            return 'must be an integer'
        if not INT64_MIN <= value <= INT64_MAX:
            return 'must fit a 64-bit integer'
    elif ptype == PARAMETER_DOUBLE:
        if not _is_number(value):
            return 'must be a number'
        if not math.isfinite(float(value)):
            return 'must be finite'
    if (spec.min is not None and value < spec.min) or (spec.max is not None and value > spec.max):
        if spec.min is not None and spec.max is not None:
            return f'must be in [{_bound(spec.min)}, {_bound(spec.max)}]'
        return f'must be >= {_bound(spec.min)}' if spec.min is not None else f'must be <= {_bound(spec.max)}'
    return None


def _bound(x) -> str:
    return str(x) if isinstance(x, int) else f'{x:g}'


def check_parameters(executable: str, parameters: dict) -> list[tuple[str, str]]:
    """(name, why) for every parameter in `parameters` that the node `executable` would refuse."""
    by_name = {s.name: s for s in specs(executable)}
    problems = []
    for name, value in parameters.items():
        if name in RCLPY_OWN:
            continue
        spec = by_name.get(name)
        if spec is None:
            problems.append((name, f'is not a parameter of {executable}'))
            continue
        why = violation(spec, value)
        if why:
            problems.append((name, why))
    return problems
