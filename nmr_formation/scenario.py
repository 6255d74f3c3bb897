"""The scenario file: one YAML says everything about a run.  Loading validates it completely.

A bad file raises `ScenarioError` with the field at fault and what to do; the CLI prints it on one line and
exits 2 before anything starts.  Degrees appear only here: poses' headings, bearings and heading noise are
written in degrees and converted to radians once, in this module.  Everything after it is SI and radians.
"""
from __future__ import annotations

import difflib
import math
import re
from dataclasses import dataclass, field

import yaml

from .core.formation import FormationGains, Geometry
from .core.graph import FormationGraph, GraphError
from .core.shapes import SHAPES, ShapeError, generate as generate_fleet
from .core.kinematics import Limits, steps_per_period
from .core.stabilization import StabilizerGains
from .core.tracking import TrackerGains
from .core.trajectories import TRAJECTORIES
from . import limits as bounds
from .limits import one_line, short

ROS_NAME = re.compile(r'^[A-Za-z][A-Za-z0-9_]*$')


class ScenarioError(ValueError):
    """A scenario that cannot run.  str() is one line: '<field>: <what is wrong>'."""

    def __init__(self, field_name: str, message: str, path: str | None = None):
        self.field, self.message, self.path = field_name, message, path
        super().__init__(self.line())

    def line(self) -> str:
        where = f'{self.path}: ' if self.path else ''
        return one_line(f'{where}{self.field}: {self.message}' if self.field else f'{where}{self.message}')


# -- the schema --------------------------------------------------------------------------------------------
# Each section lists its keys with defaults; `None` as a default means "required".  Checkers below turn raw
# YAML values into typed ones or raise ScenarioError naming the field.

TOP_KEYS = ['task', 'duration', 'feedback', 'leader', 'followers', 'fleet', 'robot', 'reference', 'controller',
            'observer', 'stabilizer', 'tracker', 'limits', 'disturbance', 'noise', 'simulation', 'watchdog',
            'recording', 'sweep', 'hosts']
TASKS = ('formation', 'stabilization', 'tracking')
FEEDBACKS = ('state', 'output')
CONTROLLERS = ('ism', 'ism_world', 'desai')
OBSERVERS = ('extended', 'parent_velocity')
DISTURBANCES = ('paper', 'none')
CLOCKS = ('wall', 'lockstep')       # simulation.clock: wall-clock time, or lockstep simulation time on /clock

SECTION_DEFAULTS = {
    'controller': {'type': 'ism', 'offset': 0.6, 'k': [8.0, 8.0], 'switching_gain': 0.11,
                   'boundary_layer': 0.05, 'reaching_gain': 20.0, 'damping': 0.05, 'anti_windup_tau': 0.05,
                   'desai_k': [8.0, 8.0], 'rate': 100.0},
    'observer': {'type': 'extended', 'epsilon': 0.01, 'estimate_bound': None},
    'stabilizer': {'k0': 5.0, 'eps0': 0.5, 'lam': 6.0, 'a': 6.0, 'phi': 0.05, 'rate': 100.0},
    'tracker': {'k1': 8.0, 'k2': 8.0, 'phi': 1.0, 'd_min': 0.5, 'rate': 100.0},
    'limits': {'v_max': None, 'w_max': None},
    'disturbance': {'type': 'paper', 'robots': 'followers'},
    'noise': {'position_std': 0.0, 'heading_std': 0.0, 'seed': 1},
    'simulation': {'plant_dt': 0.001, 'publish_rate': 100.0, 'latency': 0.0, 'clock': 'wall'},
    'watchdog': {'cmd_timeout': 0.35, 'parent_timeout': 0.35},
    'recording': {'enabled': True, 'exclude': ''},
}
ROBOT_KEYS = ['name', 'pose']
LEADER_KEYS = ['name', 'pose', 'trajectory']
FOLLOWER_KEYS = ['name', 'parent', 'separation', 'bearing', 'pose']
REFERENCE_KEYS = ['pose', 'trajectory']
# `fleet:` (instead of `followers:`): a formation by its shape (core/shapes.py), expanded into followers
FLEET_DEFAULTS = {'shape': None, 'count': None, 'spacing': 1.0, 'angle': 45.0, 'branching': 2, 'name': 'f',
                  'perturbation': None}
FLEET_ONLY = {'angle': ('V', 'wedge'), 'branching': ('tree',)}       # keys that belong to some shapes only
PERTURBATION_DEFAULTS = {'position': 0.5, 'heading': 30.0, 'seed': 1}   # m, deg: uniform +-, numpy PCG64 seed
TRAJECTORY_KEYS = {'paper_sine': ['literal', 'v_amplitude'], 'circle': ['v', 'w'], 'line': ['v'],
                   'figure_eight': ['a', 'period']}


def _did_you_mean(key: str, allowed) -> str:
    close = difflib.get_close_matches(str(key)[:100], list(allowed), n=1, cutoff=0.6)
    hint = f"; did you mean '{close[0]}'?" if close else ''
    return f"unknown key {short(key)}{hint} (allowed: {', '.join(allowed)})"


def _check_keys(mapping, allowed, where: str) -> None:
    for key in mapping:
        if key not in allowed:
            raise ScenarioError(f'{where}.{key}' if where else str(key), _did_you_mean(key, allowed))


def _mapping(value, where: str) -> dict:
    if not isinstance(value, dict):
        raise ScenarioError(where, f'must be a mapping (key: value ...), got {type(value).__name__}')
    return value


def _number(value, where: str, *, positive=False, nonneg=False, allow_inf=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(where, f'must be a number, got {short(value)}')
    try:
        x = float(value)
    except OverflowError:                      # an integer beyond the doubles' range (about 1.8e308)
        raise ScenarioError(where, f'must be finite, got {short(value)}') from None
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        raise ScenarioError(where, f'must be finite, got {short(value)}')
    if positive and not x > 0:
        raise ScenarioError(where, f'must be > 0, got {short(value)}')
    if nonneg and x < 0:
        raise ScenarioError(where, f'must be >= 0, got {short(value)}')
    return x


def _integer(value, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(where, f'must be an integer, got {short(value)}')
    return value


def _boolean(value, where: str) -> bool:
    if not isinstance(value, bool):
        raise ScenarioError(where, f'must be true or false, got {short(value)}')
    return value


def _choice(value, choices, where: str) -> str:
    if value not in choices:
        raise ScenarioError(where, f"must be one of {', '.join(choices)}, got {short(value)}")
    return value


def _name(value, where: str) -> str:
    if not isinstance(value, str) or not ROS_NAME.match(value) or '__' in value or value.endswith('_'):
        raise ScenarioError(where, f'{short(value)} is not a valid ROS name: use letters, digits and single '
                            'underscores, starting with a letter (e.g. f1, robot_2)')
    return value


def _pose(value, where: str) -> tuple[float, float, float]:
    """[x m, y m, heading deg] -> (x, y, heading rad)."""
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise ScenarioError(where, f'must be [x_m, y_m, heading_deg], got {short(value)}')
    x, y, deg = (_number(v, f'{where}[{i}]') for i, v in enumerate(value))
    return x, y, math.radians(deg)


def _pair(value, where: str, positive=True) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ScenarioError(where, f'must be a pair [k1, k2], got {short(value)}')
    return tuple(_number(v, f'{where}[{i}]', positive=positive) for i, v in enumerate(value))


def _section(raw: dict, name: str) -> dict:
    """A section merged over its defaults, with unknown keys refused."""
    given = raw.get(name)
    if given is None:
        given = {}
    _mapping(given, name)
    defaults = SECTION_DEFAULTS[name]
    _check_keys(given, list(defaults), name)
    return {**defaults, **given}


def _trajectory(value, where: str) -> dict:
    _mapping(value, where)
    if 'type' not in value:
        raise ScenarioError(f'{where}.type', f"missing; one of {', '.join(TRAJECTORIES)}")
    kind = _choice(value['type'], list(TRAJECTORIES), f'{where}.type')
    _check_keys(value, ['type'] + TRAJECTORY_KEYS[kind], where)
    out = {'type': kind}
    for key in TRAJECTORY_KEYS[kind]:
        if key in value:
            if key == 'literal':
                out[key] = _boolean(value[key], f'{where}.{key}')
            elif key in ('a', 'period'):
                out[key] = _number(value[key], f'{where}.{key}', positive=True)
            elif key == 'v_amplitude':
                out[key] = _number(value[key], f'{where}.{key}', nonneg=True)
            else:
                out[key] = _number(value[key], f'{where}.{key}')
    if kind == 'line' and out.get('v', 1.0) == 0.0:
        raise ScenarioError(f'{where}.v', 'must be non-zero (a line needs motion)')
    return out


# -- the typed scenario ---------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Robot:
    name: str
    pose: tuple[float, float, float]            # x [m], y [m], heading [rad]
    parent: str | None = None
    geometry: Geometry | None = None            # followers only


@dataclass
class Scenario:
    path: str
    task: str
    duration: float
    feedback: str
    robots: list[Robot]                         # leader (or the single robot) first, then followers parents-first
    trajectory: dict | None                     # leader's (formation) or reference's (tracking)
    reference_pose: tuple[float, float, float] | None
    controller_type: str
    formation_gains: FormationGains
    control_rate: float
    observer_type: str
    observer_eps: float
    observer_bound: float | None
    stabilizer_gains: StabilizerGains
    tracker_gains: TrackerGains
    limits: Limits
    disturbance: str
    disturbed: tuple[str, ...]
    noise_position_std: float
    noise_heading_std: float                    # rad
    noise_seed: int
    plant_dt: float
    publish_rate: float
    latency: float                              # s, pose -> applied command delay modelled by `sim`
    cmd_timeout: float
    parent_timeout: float
    recording: dict
    graph: FormationGraph | None
    raw: dict = field(repr=False, default_factory=dict)
    clock: str = 'wall'                         # simulation.clock (CLOCKS); `run --clock` overrides it
    fleet: dict | None = None                   # the `fleet:` shape the followers were generated from, typed
    sweep: 'SweepSpec | None' = None            # the sweep: section (parse_sweep); `sim` and `run` ignore it
    hosts: dict | None = None                   # `hosts:` host -> (members: robot names, RECORDER); None = one host

    def host_of(self, member: str) -> str | None:
        """The host a robot (or RECORDER) runs on; None without a `hosts:` section."""
        for host, members in (self.hosts or {}).items():
            if member in members:
                return host
        return None

    @property
    def coordinator(self) -> str | None:
        """The host whose `run` publishes the start and records: the recorder's (the leader's without one)."""
        if not self.hosts:
            return None
        return self.host_of(RECORDER) if self.recording.get('enabled', True) else self.host_of(self.robots[0].name)

    @property
    def leader(self) -> Robot:
        return self.robots[0]

    @property
    def followers(self) -> list[Robot]:
        return self.robots[1:]

    def robot(self, name: str) -> Robot:
        return next(r for r in self.robots if r.name == name)

    def infeasible(self):
        """`core.feasibility.Infeasible`: the first instant of the run at which the ideal formation needs more
        than the limits allow (which robot, how much), or None (always for the single-robot tasks)."""
        from .core.feasibility import Follower, first_infeasible
        from .core.trajectories import make_trajectory
        if self.task != 'formation':
            return None
        followers = [Follower(r.name, r.parent, r.geometry.separation, r.geometry.bearing, r.geometry.offset)
                     for r in self.robots if r.parent is not None]
        return first_infeasible(self.robots[0].pose, make_trajectory(self.trajectory), followers, self.limits,
                                self.duration)

    def feasibility(self) -> dict | None:
        """summary.json's `feasibility`: {'feasible': True, 'checked_until': duration} or the `Infeasible`'s
        fields; None for the single-robot tasks."""
        if self.task != 'formation':
            return None
        infeasible = self.infeasible()
        from .core.feasibility import HORIZON
        return ({'feasible': True, 'checked_until': min(self.duration, HORIZON)} if infeasible is None
                else infeasible.as_dict())

    def with_overrides(self, feedback: str | None = None, duration: float | None = None,
                       observer: str | None = None, clock: str | None = None) -> 'Scenario':
        """The scenario with command-line overrides, validated again as a whole (an override can make a valid
        file invalid: `--duration 0.001`, `--feedback output` with a desai law); errors name the option."""
        given = {}
        if clock is not None:
            given['simulation.clock'] = ('--clock', _choice(clock, CLOCKS, '--clock'))
        if feedback is not None:
            given['feedback'] = ('--feedback', _choice(feedback, FEEDBACKS, '--feedback'))
        if observer is not None:
            given['observer.type'] = ('--observer', _choice(observer, OBSERVERS, '--observer'))
        if duration is not None:
            given['duration'] = ('--duration', _number(duration, '--duration', positive=True))
        if not given:
            return self
        raw = dict(self.raw)
        for key, (_, value) in given.items():
            if '.' in key:
                section, name = key.split('.')
                raw[section] = {**(raw.get(section) or {}), name: value}
            else:
                raw[key] = value
        try:
            return parse_scenario(raw, self.path)
        except ScenarioError as exc:
            option = given.get(exc.field, (None,))[0]
            if option is None:
                options = ', '.join(opt for opt, _ in given.values())
                raise ScenarioError(exc.field, f'{exc.message} (with {options})', self.path) from None
            raise ScenarioError(option, exc.message, self.path) from None


# libyaml's parser when PyYAML has it (a 1 MB file in about 0.1 s instead of several), else PyYAML's own
_BaseLoader = getattr(yaml, 'CSafeLoader', yaml.SafeLoader)
MAX_INTEGER_DIGITS = 100        # longer YAML integers are refused before Python converts them


class _UniqueKeyLoader(_BaseLoader):
    """SafeLoader that refuses a mapping with the same key twice (PyYAML silently keeps the last) and an
    integer too long to be a number of a scenario (Python refuses to convert more than 4300 digits)."""


def _construct_mapping(loader, node, deep=False):
    seen = set()
    for key_node, _ in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            twice = key in seen
        except TypeError:                       # an unhashable key: SafeConstructor says so with its line
            break
        if twice:
            raise ScenarioError(str(key)[:100], f'appears twice in the same mapping (line {key_node.start_mark.line + 1})')
        seen.add(key)
    return yaml.SafeLoader.construct_mapping(loader, node, deep)


def _construct_int(loader, node):
    if len(node.value) > MAX_INTEGER_DIGITS:
        raise ScenarioError('', f'line {node.start_mark.line + 1}: an integer of {len(node.value):,} characters; '
                            f'a number in a scenario has at most {MAX_INTEGER_DIGITS} digits')
    return yaml.SafeLoader.construct_yaml_int(loader, node)


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)
_UniqueKeyLoader.add_constructor('tag:yaml.org,2002:int', _construct_int)


def _expanded_size(root, limit: float) -> int:
    """The number of YAML nodes of the document with every alias expanded, counted without expanding it (a
    node reached twice through an alias counts twice); ScenarioError beyond `limit` or on a recursive alias."""
    sizes: dict[int, int] = {}
    active: set[int] = set()

    def size(node) -> int:
        key = id(node)
        if key in sizes:
            return sizes[key]
        if key in active:
            raise ScenarioError('', f'line {node.start_mark.line + 1}: a recursive alias (a node that contains '
                                'itself); write the values out')
        n = 1
        if isinstance(node, (yaml.SequenceNode, yaml.MappingNode)):
            active.add(key)
            children = node.value if isinstance(node, yaml.SequenceNode) else [c for kv in node.value for c in kv]
            for child in children:
                n += size(child)
                if n > limit:
                    break
            active.discard(key)
        sizes[key] = n
        if n > limit:
            env = bounds.BOUNDS['max_yaml_nodes'].env
            raise bounds.BoundError(f'the document expands to more than {limit:,} YAML nodes (aliases expanded), '
                                    f'the bound max_yaml_nodes; raise it with the environment variable {env}=N')
        return n
    import sys
    old = sys.getrecursionlimit()
    sys.setrecursionlimit(max(old, 10000))
    try:
        return size(root)
    except RecursionError:
        raise ScenarioError('', 'the YAML nests deeper than a scenario can (thousands of levels)') from None
    finally:
        sys.setrecursionlimit(old)


# YAML nodes of one follower written out: what a `fleet:` counts against max_yaml_nodes for each it generates
FOLLOWER_YAML_NODES = _expanded_size(yaml.compose('{name: f1, parent: leader, separation: 1.0, bearing: 0.0, '
                                                  'pose: [0.0, 0.0, 0.0]}'), math.inf)


def _read_bounded(path: str) -> str:
    """The file's text, reading at most the `max_scenario_bytes` bound (+1 to see that it is exceeded)."""
    limit = bounds.value('max_scenario_bytes')
    with open(path, 'rb') as fh:
        data = fh.read(limit + 1)
    if len(data) > limit:
        raise bounds.BoundError(f'the file has more than {limit:,} bytes, the bound of a scenario file '
                                f'(max_scenario_bytes); raise it with the environment variable '
                                f'{bounds.BOUNDS["max_scenario_bytes"].env}=N')
    return data.decode('utf-8')


def load_yaml(text: str):
    """The YAML document of `text`, within the `max_yaml_nodes` bound; ScenarioError or BoundError."""
    loader = _UniqueKeyLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _expanded_size(node, bounds.value('max_yaml_nodes'))
        return loader.construct_document(node)
    finally:
        loader.dispose()


def load_scenario(path) -> Scenario:
    """Read and validate a scenario file; raises ScenarioError (with `.path` set) on any problem."""
    path = str(path)
    try:
        text = _read_bounded(path)
    except FileNotFoundError:
        raise ScenarioError('', 'no such file; give the path of a scenario YAML (e.g. config/v_formation.yaml)',
                            path) from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError, OSError) as exc:
        raise ScenarioError('', f'cannot read the file ({exc.__class__.__name__})', path) from None
    except bounds.BoundError as exc:
        raise ScenarioError('', str(exc), path) from None
    try:
        raw = load_yaml(text)
    except ScenarioError as exc:
        raise ScenarioError(exc.field, exc.message, path) from None
    except bounds.BoundError as exc:
        raise ScenarioError('', str(exc), path) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, 'problem_mark', None)
        where = f' at line {mark.line + 1}, column {mark.column + 1}' if mark else ''
        problem = getattr(exc, 'problem', None) or 'invalid YAML'
        raise ScenarioError('', f'YAML syntax error{where}: {problem}', path) from None
    except (ValueError, OverflowError, RecursionError) as exc:    # a value PyYAML cannot convert
        raise ScenarioError('', f'a value that cannot be read ({exc.__class__.__name__}: {short(str(exc))})',
                            path) from None
    try:
        return parse_scenario(raw, path)
    except ScenarioError as exc:
        raise ScenarioError(exc.field, exc.message, path) from None


def parse_scenario(raw, path: str = '<scenario>') -> Scenario:
    """Validate an already-parsed YAML document."""
    if raw is None:
        raise ScenarioError('', 'the file is empty; a scenario needs at least duration and leader/followers '
                            '(see config/v_formation.yaml)')
    _mapping(raw, '(top level)')
    _check_keys(raw, TOP_KEYS, '')
    task = _choice(raw.get('task', 'formation'), TASKS, 'task')
    if 'duration' not in raw:
        raise ScenarioError('duration', 'missing; give the run length in seconds, e.g. duration: 30.0')
    duration = _number(raw['duration'], 'duration', positive=True)
    feedback = _choice(raw.get('feedback', 'state'), FEEDBACKS, 'feedback')

    sections = {name: _section(raw, name) for name in SECTION_DEFAULTS}
    robots, trajectory, reference_pose, graph, fleet = _robots(raw, task, sections['controller'])

    c = sections['controller']
    controller_type = _choice(c['type'], CONTROLLERS, 'controller.type')
    gains = FormationGains(
        k=_pair(c['k'], 'controller.k'),
        a=_number(c['switching_gain'], 'controller.switching_gain', nonneg=True),
        boundary_layer=_number(c['boundary_layer'], 'controller.boundary_layer', positive=True),
        reaching=_number(c['reaching_gain'], 'controller.reaching_gain', nonneg=True),
        damping=_number(c['damping'], 'controller.damping', nonneg=True),
        anti_windup_tau=_number(c['anti_windup_tau'], 'controller.anti_windup_tau', positive=True),
        desai_k=_pair(c['desai_k'], 'controller.desai_k'))
    o = sections['observer']
    observer_type = _choice(o['type'], OBSERVERS, 'observer.type')
    if feedback == 'output' and observer_type == 'extended' and controller_type != 'ism':
        raise ScenarioError('observer.type', f"the extended observer estimates the body-frame term of the "
                            f"'ism' law; with controller.type {controller_type} use observer.type: "
                            'parent_velocity')
    if feedback == 'output' and task != 'formation':
        raise ScenarioError('feedback', f'output feedback is for the formation task; {task} runs with '
                            'feedback: state')
    obs_bound = None if o['estimate_bound'] is None else _number(o['estimate_bound'], 'observer.estimate_bound',
                                                                 positive=True)
    lim = sections['limits']
    limits = Limits(math.inf if lim['v_max'] is None else _number(lim['v_max'], 'limits.v_max', positive=True),
                    math.inf if lim['w_max'] is None else _number(lim['w_max'], 'limits.w_max', positive=True))
    dist = sections['disturbance']
    disturbance = _choice(dist['type'], DISTURBANCES, 'disturbance.type')
    disturbed = _disturbed(dist['robots'], robots, task)
    n = sections['noise']
    sim = sections['simulation']
    plant_dt = _number(sim['plant_dt'], 'simulation.plant_dt', positive=True)
    publish_rate = _number(sim['publish_rate'], 'simulation.publish_rate', positive=True)
    rate_key = {'formation': 'controller', 'stabilization': 'stabilizer', 'tracking': 'tracker'}[task]
    control_rate = _number(sections[rate_key]['rate'], f'{rate_key}.rate', positive=True)
    if plant_dt > 1.0 / control_rate:
        raise ScenarioError('simulation.plant_dt', f'{plant_dt} s is longer than the control period '
                            f'{1.0 / control_rate:g} s; use a plant step at most the control period')
    if steps_per_period(1.0 / publish_rate, plant_dt) is None:
        raise ScenarioError('simulation.publish_rate', f'the sample period 1/{publish_rate:g} Hz is not a whole '
                            f'number of plant steps of {plant_dt:g} s; choose a rate that divides 1/plant_dt')
    if task == 'formation' and publish_rate < control_rate * (1 - 1e-9):
        raise ScenarioError('simulation.publish_rate', f'{publish_rate:g} Hz is below controller.rate '
                            f'{control_rate:g} Hz; a follower updates on each of its own measurements, so '
                            f'publish at least at the control rate')
    if duration * control_rate < 2:
        raise ScenarioError('duration', f'{duration} s holds fewer than two control periods; make it longer')
    s = sections['stabilizer']
    stab = StabilizerGains(**{k: _number(s[k], f'stabilizer.{k}', positive=True)
                              for k in ('k0', 'eps0', 'lam', 'a', 'phi')})
    if stab.lam <= stab.k0:
        raise ScenarioError('stabilizer.lam', f'must exceed stabilizer.k0 = {stab.k0} (else x2 diverges on '
                            'the sliding surface)')
    t = sections['tracker']
    trk = TrackerGains(**{k: _number(t[k], f'tracker.{k}', positive=True) for k in ('k1', 'k2', 'phi', 'd_min')})
    w = sections['watchdog']
    rec = sections['recording']
    if not isinstance(rec['exclude'], str):
        raise ScenarioError('recording.exclude', f'must be a regular expression string, got {short(rec["exclude"])}')
    try:
        re.compile(rec['exclude'])
    except re.error as exc:
        raise ScenarioError('recording.exclude', f'is not a valid regular expression ({exc})') from None
    return Scenario(
        path=path, task=task, duration=duration, feedback=feedback, robots=robots, trajectory=trajectory,
        reference_pose=reference_pose, controller_type=controller_type, formation_gains=gains,
        control_rate=control_rate, observer_type=observer_type,
        observer_eps=_number(o['epsilon'], 'observer.epsilon', positive=True), observer_bound=obs_bound,
        stabilizer_gains=stab, tracker_gains=trk, limits=limits, disturbance=disturbance, disturbed=disturbed,
        noise_position_std=_number(n['position_std'], 'noise.position_std', nonneg=True),
        noise_heading_std=math.radians(_number(n['heading_std'], 'noise.heading_std', nonneg=True)),
        noise_seed=_integer(n['seed'], 'noise.seed'), plant_dt=plant_dt, publish_rate=publish_rate,
        latency=_number(sim['latency'], 'simulation.latency', nonneg=True),
        cmd_timeout=_number(w['cmd_timeout'], 'watchdog.cmd_timeout', positive=True),
        parent_timeout=_number(w['parent_timeout'], 'watchdog.parent_timeout', positive=True),
        recording={'enabled': _boolean(rec['enabled'], 'recording.enabled'), 'exclude': rec['exclude']},
        graph=graph, raw=raw, fleet=fleet, sweep=parse_sweep(raw.get('sweep'), task),
        hosts=check_hosts(raw.get('hosts'), robots, rec['enabled'] is not False),
        clock=check_clock(_choice(sim['clock'], CLOCKS, 'simulation.clock'), task,
                          _number(sim['latency'], 'simulation.latency', nonneg=True), 'simulation.clock'))


def check_clock(clock: str, task: str, latency: float, where: str) -> str:
    """The clock mode, refused where lockstep cannot equal the headless reference."""
    if clock == 'lockstep' and task != 'formation':
        raise ScenarioError(where, f'lockstep runs the formation task; {task} runs with clock: wall')
    if clock == 'lockstep' and latency > 0:
        raise ScenarioError(where, f'simulation.latency {latency:g} s is the headless model of a wall-clock '
                            'delay; a lockstep run has none: set latency: 0.0 or clock: wall')
    return clock


# -- hosts ---------------------------------------------------------------------------------------------------
# `hosts:` maps each host (a machine of the fleet, `run --host NAME`) to the robots it runs, and one of them
# to the recorder: {base: [leader], branch1: [f1, f3], branch2: [f2, f4], station: [recorder]}.  A robot's
# nodes (sim, reference/controller/observer) run on its host.  See docs/deployment.md.

RECORDER = 'recorder'                    # the recorder's entry in `hosts:`


def check_hosts(value, robots, recording: bool) -> dict | None:
    """The `hosts:` section as {host: (members, ...)}, every robot (and the recorder) on exactly one host."""
    if value is None:
        return None
    if not isinstance(value, dict) or not value:
        raise ScenarioError('hosts', f'must map host names to lists of robots, e.g. hosts: {{base: [leader], '
                            f'station: [recorder]}}, got {short(value)}')
    names = [r.name for r in robots]
    allowed = names + ([RECORDER] if recording else [])
    where: dict[str, str] = {}
    out = {}
    for host, members in value.items():
        if not isinstance(host, str) or not ROS_NAME.match(host):
            raise ScenarioError('hosts', f'host name {short(host)}: use letters, digits and _, starting with a letter')
        if isinstance(members, str):
            members = [members]
        if not isinstance(members, list) or not members:
            raise ScenarioError(f'hosts.{host}', f'must be a non-empty list of robots (or recorder), got '
                                f'{short(members)}')
        for m in members:
            if m == RECORDER and not recording:
                raise ScenarioError(f'hosts.{host}', 'lists the recorder, but recording.enabled is false; remove it')
            if m not in allowed:
                raise ScenarioError(f'hosts.{host}', f'unknown member {short(m)} (robots: {", ".join(sorted(names))}'
                                    + ('; and recorder)' if recording else ')'))
            if m in where:
                raise ScenarioError(f'hosts.{host}', f'{m} is on host {where[m]} already; give it one host')
            where[m] = host
        out[host] = tuple(members)
    for m in allowed:
        if m not in where:
            raise ScenarioError('hosts', f'{m} has no host; add it to one of {", ".join(out)}'
                                + (' (the recorder\'s host publishes the start and records)' if m == RECORDER else ''))
    return out


def _robots(raw, task, controller):
    if task == 'formation':
        for key in ('robot', 'reference'):
            if key in raw:
                raise ScenarioError(key, 'belongs to the stabilization/tracking tasks; a formation uses '
                                    'leader and followers')
        if 'leader' not in raw:
            raise ScenarioError('leader', 'missing; a formation needs exactly one leader: '
                                'leader: {name: leader, pose: [x, y, deg], trajectory: {type: paper_sine}}')
        if isinstance(raw['leader'], list):
            raise ScenarioError('leader', f"a formation has exactly one leader, got a list of "
                                f"{len(raw['leader'])}; make the others followers with a parent")
        lead = _mapping(raw['leader'], 'leader')
        _check_keys(lead, LEADER_KEYS, 'leader')
        for key in LEADER_KEYS:
            if key not in lead:
                raise ScenarioError(f'leader.{key}', 'missing')
        leader = Robot(_name(lead['name'], 'leader.name'), _pose(lead['pose'], 'leader.pose'))
        trajectory = _trajectory(lead['trajectory'], 'leader.trajectory')
        offset = _number(controller['offset'], 'controller.offset', positive=True)
        fleet = None
        if 'fleet' in raw:
            if 'followers' in raw:
                raise ScenarioError('fleet', 'give the followers either as a list (followers:) or by their shape '
                                    '(fleet:), not both')
            fleet, followers_raw = _fleet(raw['fleet'], leader, offset)
        else:
            followers_raw = raw.get('followers')
            if not isinstance(followers_raw, list) or not followers_raw:
                raise ScenarioError('followers', 'must be a non-empty list of {name, parent, separation, bearing, '
                                    'pose} (or describe the fleet by its shape: fleet: {shape: V, count: 4})')
        try:
            robots, graph = _followers(followers_raw, leader, offset)
        except ScenarioError as exc:
            if fleet is None:
                raise
            raise ScenarioError('fleet', f'the generated {exc.field}: {exc.message}') from None
        return robots, trajectory, None, graph, fleet
    return _robots_single(raw, task)


def _followers(followers_raw: list, leader: Robot, offset: float):
    """(robots, graph) of an explicit list of followers: what a scenario writes, or a `fleet:` expands to."""
    names = {leader.name}
    followers = []
    for i, f in enumerate(followers_raw):
        where = f'followers[{i}]'
        _mapping(f, where)
        _check_keys(f, FOLLOWER_KEYS, where)
        for key in FOLLOWER_KEYS:
            if key not in f or (key == 'parent' and f[key] is None):
                hint = ('; only the leader has no parent' if key == 'parent' else '')
                raise ScenarioError(f'{where}.{key}', f'missing{hint}')
        name = _name(f['name'], f'{where}.name')
        if name in names:
            raise ScenarioError(f'{where}.name', f"duplicate robot name '{name}'; names must be unique")
        names.add(name)
        parent = _name(f['parent'], f'{where}.parent')
        geom = Geometry(_number(f['separation'], f'{where}.separation', positive=True),
                        math.radians(_number(f['bearing'], f'{where}.bearing')), offset)
        followers.append(Robot(name, _pose(f['pose'], f'{where}.pose'), parent, geom))
    try:
        graph = FormationGraph(leader.name, {f.name: f.parent for f in followers})
    except GraphError as exc:
        raise ScenarioError(exc.field, str(exc)) from None
    by_name = {f.name: f for f in followers}
    return [leader] + [by_name[n] for n in graph.order], graph


def _fleet(value, leader: Robot, offset: float) -> tuple[dict, list]:
    """The `fleet:` section, validated, and the explicit `followers:` list it expands to (written as a scenario
    writes it, in degrees; core/shapes.py generates it): (the typed section, the list)."""
    _mapping(value, 'fleet')
    _check_keys(value, list(FLEET_DEFAULTS), 'fleet')
    if 'shape' not in value:
        raise ScenarioError('fleet.shape', f"missing; one of {', '.join(SHAPES)}, e.g. fleet: {{shape: V, count: 4}}")
    shape = _choice(value['shape'], SHAPES, 'fleet.shape')
    for key, shapes in FLEET_ONLY.items():
        if key in value and shape not in shapes:
            raise ScenarioError(f'fleet.{key}', f"belongs to shape {' or '.join(shapes)}; remove it for shape {shape}")
    if 'count' not in value:
        raise ScenarioError('fleet.count', 'missing; give the number of followers, e.g. count: 4')
    f = {**FLEET_DEFAULTS, **value}
    count = _integer(f['count'], 'fleet.count')
    if count < 1:
        raise ScenarioError('fleet.count', f'must be at least 1 follower, got {count}')
    if count * FOLLOWER_YAML_NODES > bounds.value('max_yaml_nodes'):     # the bound of the list written out
        raise ScenarioError('fleet.count', bounds.refusal('max_yaml_nodes', count * FOLLOWER_YAML_NODES,
                                                          f'{count:,} followers written out '
                                                          f'({FOLLOWER_YAML_NODES} YAML nodes each)'))
    spacing = _number(f['spacing'], 'fleet.spacing', positive=True)
    typed = {'shape': shape, 'count': count, 'spacing': spacing}
    angle = _number(f['angle'], 'fleet.angle')
    if not 0.0 < angle < 180.0:
        raise ScenarioError('fleet.angle', f'must be between 0 and 180 degrees from straight back (exclusive; 90 '
                            f'is abreast), got {short(f["angle"])}')
    if shape in FLEET_ONLY['angle']:
        typed['angle'] = angle
    branching = f['branching']
    if isinstance(branching, list):
        if not branching:
            raise ScenarioError('fleet.branching', 'must be a number of children per robot, or a non-empty list '
                                'of them per depth, e.g. [2, 1]')
        branching = [_integer(b, f'fleet.branching[{i}]') for i, b in enumerate(branching)]
        where = next((f'fleet.branching[{i}]' for i, b in enumerate(branching) if b < 1), None)
    else:
        branching = _integer(branching, 'fleet.branching')
        where = 'fleet.branching' if branching < 1 else None
    if where is not None:
        raise ScenarioError(where, f'must be at least 1 child per robot, got {short(f["branching"])}')
    if shape in FLEET_ONLY['branching']:
        typed['branching'] = branching
    prefix = f['name']
    if not isinstance(prefix, str) or not ROS_NAME.match(f'{prefix}1') or '__' in prefix:
        raise ScenarioError('fleet.name', f'{short(prefix)} followed by a number is not a valid ROS name: use '
                            'letters, digits and single underscores, starting with a letter (e.g. f, robot_)')
    names = [f'{prefix}{k}' for k in range(1, count + 1)]
    suffix = leader.name[len(prefix):] if leader.name.startswith(prefix) else ''
    if suffix.isdigit() and suffix[0] != '0' and len(suffix) <= len(str(count)) and int(suffix) <= count:
        raise ScenarioError('fleet.name', f"names a follower {leader.name!r}, the leader's name; choose another "
                            'prefix (fleet.name) or leader.name')
    typed['name'] = prefix
    given = f['perturbation'] if f['perturbation'] is not None else {}
    _mapping(given, 'fleet.perturbation')
    _check_keys(given, list(PERTURBATION_DEFAULTS), 'fleet.perturbation')
    p = {**PERTURBATION_DEFAULTS, **given}
    position = _number(p['position'], 'fleet.perturbation.position', nonneg=True)
    heading = _number(p['heading'], 'fleet.perturbation.heading', nonneg=True)
    seed = _integer(p['seed'], 'fleet.perturbation.seed')
    if seed < 0:
        raise ScenarioError('fleet.perturbation.seed', f'must be >= 0, got {seed}')
    typed['perturbation'] = {'position': position, 'heading': heading, 'seed': seed}
    try:
        members = generate_fleet(shape, count, spacing, leader=leader.name, leader_pose=leader.pose,
                                 offset=offset, names=names, angle=math.radians(angle), branching=branching,
                                 position=position, heading=math.radians(heading), seed=seed)
    except ShapeError as exc:
        raise ScenarioError(f'fleet.{exc.field}', str(exc)) from None
    typed['depth'] = max(m.depth for m in members)
    return typed, [{'name': m.name, 'parent': m.parent, 'separation': m.separation,
                    'bearing': math.degrees(m.bearing), 'pose': [m.pose[0], m.pose[1], math.degrees(m.pose[2])]}
                   for m in members]


def _robots_single(raw, task):
    for key in ('leader', 'followers', 'fleet'):
        if key in raw:
            raise ScenarioError(key, f'a {task} scenario drives one robot: use robot: {{name, pose}}')
    if 'robot' not in raw:
        raise ScenarioError('robot', f'missing; a {task} scenario needs robot: {{name: robot, pose: [x, y, deg]}}')
    rb = _mapping(raw['robot'], 'robot')
    _check_keys(rb, ROBOT_KEYS, 'robot')
    for key in ROBOT_KEYS:
        if key not in rb:
            raise ScenarioError(f'robot.{key}', 'missing')
    robot = Robot(_name(rb['name'], 'robot.name'), _pose(rb['pose'], 'robot.pose'))
    if task == 'stabilization':
        if 'reference' in raw:
            raise ScenarioError('reference', 'a stabilization scenario drives the robot to the origin; '
                                'reference belongs to task: tracking')
        return [robot], None, None, None, None
    ref = _mapping(raw.get('reference'), 'reference') if 'reference' in raw else None
    if ref is None:
        raise ScenarioError('reference', 'missing; tracking needs reference: {pose: [x, y, deg], trajectory: '
                            '{type: circle, v: 1.0, w: 0.5}}')
    _check_keys(ref, REFERENCE_KEYS, 'reference')
    for key in REFERENCE_KEYS:
        if key not in ref:
            raise ScenarioError(f'reference.{key}', 'missing')
    return [robot], _trajectory(ref['trajectory'], 'reference.trajectory'), _pose(ref['pose'], 'reference.pose'), \
        None, None


def _disturbed(value, robots, task) -> tuple[str, ...]:
    names = [r.name for r in robots]
    if value == 'followers':
        return tuple(names[1:]) if task == 'formation' else tuple(names)
    if value == 'all':
        return tuple(names)
    if value == 'none':
        return ()
    if isinstance(value, list):
        for i, n in enumerate(value):
            if n not in names:
                raise ScenarioError(f'disturbance.robots[{i}]', f"unknown robot {short(n)} (robots: {', '.join(names)})")
        return tuple(value)
    raise ScenarioError('disturbance.robots', f"must be followers, all, none or a list of robot names, got {short(value)}")


# -- the sweep: section (`nmr-formation sweep`; nmr_formation/sweep.py runs it) ------------------------------
# Each perturbation is a number (fixed) or a range [lo, hi] (Monte-Carlo: drawn uniformly; grid mode: `steps`
# evenly spaced values).  In the config's units: headings and heading noise in degrees, converted with the
# rest of the case's document by parse_scenario.

@dataclass(frozen=True)
class Perturbation:
    name: str
    unit: str
    field: str                  # the scenario field it sets
    positive: bool              # > 0 (else >= 0)
    what: str


PERTURBATIONS = {p.name: p for p in (
    Perturbation('position_spread', 'm', 'followers[*].pose[0:2]', False,
                 "each follower's initial x and y moved by spread x U(-1, 1)"),
    Perturbation('heading_spread', 'deg', 'followers[*].pose[2]', False,
                 "each follower's initial heading turned by spread x U(-1, 1)"),
    Perturbation('k', '1/s', 'controller.k', True, 'both entries of K = diag(k, k)'),
    Perturbation('switching_gain', 'm/s', 'controller.switching_gain', False, 'the switching gain a'),
    Perturbation('reaching_gain', '1/s', 'controller.reaching_gain', False, 'the reaching gain q'),
    Perturbation('epsilon', 's', 'observer.epsilon', True, "the observer's epsilon (output feedback)"),
    Perturbation('noise_position_std', 'm', 'noise.position_std', False, 'position measurement noise'),
    Perturbation('noise_heading_std', 'deg', 'noise.heading_std', False, 'heading measurement noise'),
    Perturbation('rate', 'Hz', 'controller.rate', True,
                 'the control rate, rounded to a whole number of plant steps per period'),
    Perturbation('latency', 's', 'simulation.latency', False, 'the modelled pose-to-command delay'),
)}
SWEEP_DEFAULTS = {'samples': None, 'seed': 1, 'perturb': None, 'grid': None, 'steps': 11, 'worst': 3}
SWEEP_SAMPLES = 100             # Monte-Carlo cases when neither samples nor grid is given


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep: section.  `perturb` maps names (PERTURBATIONS order) to (lo, hi); lo == hi is
    fixed.  `grid` names the two perturbations of grid mode (None: Monte-Carlo of `samples` cases)."""
    perturb: dict
    seed: int = 1
    samples: int = SWEEP_SAMPLES
    grid: tuple | None = None
    steps: tuple = (11, 11)
    worst: int = 3

    @property
    def cases(self) -> int:
        return self.steps[0] * self.steps[1] if self.grid else self.samples


def parse_sweep(value, task: str = 'formation') -> SweepSpec | None:
    """The sweep: section validated (None when absent); ScenarioError naming the field."""
    if value is None:
        return None
    _mapping(value, 'sweep')
    _check_keys(value, list(SWEEP_DEFAULTS), 'sweep')
    if task != 'formation':
        raise ScenarioError('sweep', f'sweeps run the formation task; this scenario is task: {task}')
    s = {**SWEEP_DEFAULTS, **value}
    raw = s['perturb']
    if raw is None or raw == {}:
        raise ScenarioError('sweep.perturb', 'missing; name what to vary, e.g. perturb: {heading_spread: 30, '
                            f"k: [4, 12]}} (one of {', '.join(PERTURBATIONS)})")
    _mapping(raw, 'sweep.perturb')
    _check_keys(raw, list(PERTURBATIONS), 'sweep.perturb')
    perturb = {}
    for name, p in PERTURBATIONS.items():
        if name not in raw:
            continue
        where, v = f'sweep.perturb.{name}', raw[name]
        if isinstance(v, (list, tuple)):
            if len(v) != 2:
                raise ScenarioError(where, f'must be a number or a range [lo, hi] ({p.unit}), got {short(v)}')
            lo, hi = (_number(x, f'{where}[{i}]', positive=p.positive, nonneg=not p.positive)
                      for i, x in enumerate(v))
            if lo > hi:
                raise ScenarioError(where, f'the range [{lo:g}, {hi:g}] runs backwards; write [{hi:g}, {lo:g}]')
        else:
            lo = hi = _number(v, where, positive=p.positive, nonneg=not p.positive)
        perturb[name] = (lo, hi)
    seed = _integer(s['seed'], 'sweep.seed')
    if not 0 <= seed < 2 ** 63:
        raise ScenarioError('sweep.seed', f'must be in 0 .. 2^63 - 1, got {short(seed)}')
    worst = _integer(s['worst'], 'sweep.worst')
    if worst < 0:
        raise ScenarioError('sweep.worst', f'must be >= 0 (the worst cases written back), got {worst}')
    grid = s['grid']
    if grid is None:
        if 'steps' in value:
            raise ScenarioError('sweep.steps', 'belongs to grid mode; add grid: [NAME, NAME] or drop steps')
        samples = SWEEP_SAMPLES if s['samples'] is None else _integer(s['samples'], 'sweep.samples')
        if samples < 1:
            raise ScenarioError('sweep.samples', f'must be >= 1, got {samples}')
        return SweepSpec(perturb=perturb, seed=seed, samples=samples, worst=worst)
    if s['samples'] is not None:
        raise ScenarioError('sweep.samples', 'belongs to Monte-Carlo mode; grid mode runs steps x steps '
                            'cases: drop samples or grid')
    if not isinstance(grid, (list, tuple)) or len(grid) != 2 or grid[0] == grid[1]:
        raise ScenarioError('sweep.grid', f'must name two different perturbations [NAME, NAME], got {short(grid)}')
    for i, name in enumerate(grid):
        where = f'sweep.grid[{i}]'
        if name not in PERTURBATIONS:
            raise ScenarioError(where, _did_you_mean(name, list(PERTURBATIONS)))
        if name not in perturb:
            raise ScenarioError(where, f'{name} is not in sweep.perturb; give it a range there, e.g. '
                                f'{name}: [lo, hi]')
        if perturb[name][0] == perturb[name][1]:
            raise ScenarioError(f'sweep.perturb.{name}', 'is a grid axis: give a range [lo, hi], not one value')
    steps = s['steps']
    steps = tuple(steps) if isinstance(steps, (list, tuple)) else (steps, steps)
    if len(steps) != 2:
        raise ScenarioError('sweep.steps', f'must be an integer or a pair [n1, n2], got {short(s["steps"])}')
    for i, n in enumerate(steps):
        if _integer(n, 'sweep.steps') < 2:
            raise ScenarioError('sweep.steps', f'each grid axis needs at least 2 values, got {n}')
    return SweepSpec(perturb=perturb, seed=seed, grid=tuple(grid), steps=steps, worst=worst)
