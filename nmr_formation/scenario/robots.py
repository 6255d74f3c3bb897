"""The robots of a scenario: `leader:` and `followers:` (or `fleet:`, a formation by its shape), or the single
`robot:` (and `reference:`) of the stabilization and tracking tasks; their trajectories; who is disturbed."""
from __future__ import annotations

import math
from dataclasses import dataclass

from .. import limits as bounds
from ..core.formation import Geometry
from ..core.graph import FormationGraph, GraphError
from ..core.shapes import SHAPES, ShapeError, generate as generate_fleet
from ..core.trajectories import TRAJECTORIES
from ..limits import short
from .checks import (ROS_NAME, ScenarioError, _boolean, _check_keys, _choice, _integer, _mapping, _name, _number,
                     _pose)
from .yaml_io import FOLLOWER_YAML_NODES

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


@dataclass(frozen=True)
class Robot:
    name: str
    pose: tuple[float, float, float]            # x [m], y [m], heading [rad]
    parent: str | None = None
    geometry: Geometry | None = None            # followers only



def _entry(value, where: str, keys) -> dict:
    """A robot's (or the reference's) mapping: exactly its keys, every one given."""
    entry = _mapping(value, where)
    _check_keys(entry, keys, where)
    for key in keys:
        if key not in entry:
            raise ScenarioError(f'{where}.{key}', 'missing')
    return entry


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
        lead = _entry(raw['leader'], 'leader', LEADER_KEYS)
        leader = Robot(_name(lead['name'], 'leader.name'), _pose(lead['pose'], 'leader.pose'))
        trajectory = _trajectory(lead['trajectory'], 'leader.trajectory')
        offset = controller.offset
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
    rb = _entry(raw['robot'], 'robot', ROBOT_KEYS)
    robot = Robot(_name(rb['name'], 'robot.name'), _pose(rb['pose'], 'robot.pose'))
    if task == 'stabilization':
        if 'reference' in raw:
            raise ScenarioError('reference', 'a stabilization scenario drives the robot to the origin; '
                                'reference belongs to task: tracking')
        return [robot], None, None, None, None
    if 'reference' not in raw:
        raise ScenarioError('reference', 'missing; tracking needs reference: {pose: [x, y, deg], trajectory: '
                            '{type: circle, v: 1.0, w: 0.5}}')
    ref = _entry(raw['reference'], 'reference', REFERENCE_KEYS)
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
