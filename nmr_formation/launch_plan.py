"""The launch description of a scenario: which node processes to start, with which parameters and remaps.

`plan(scenario, out_dir)` is a pure function of the validated Scenario (no rclpy): it returns one `NodeSpec`
per process, writes each node's parameter file to `out_dir/params/<robot>_<node>.yaml` (in the
`/<ns>/<node>: ros__parameters:` form that `--params-file` reads) and fills in the command line

    python -m nmr_formation.nodes.<exe> --ros-args -r __ns:=/<ns> -r __node:=<name>
        --params-file FILE -r parent/pose:=/<parent>/pose ...

Every node gets `wait_for_start: true`, so nothing moves before the orchestrator's `/formation/start`.
`launch_file.write_launch` writes the same processes as a ROS 2 launch file (XML) instead, for `ros2 launch`.
Each spec also lists the endpoints the orchestrator waits for before it starts the run: `pairs`, the
(topic, publisher FQN, subscriber FQN) triples in which that node is the subscriber (including the recorder
on every topic it must record, and every node on `/formation/start`), see docs/interfaces.md.

Formation: a robot_sim per robot, a leader_reference for the leader, a formation_controller per follower,
in output feedback also an hgo_observer per follower.  Stabilization / tracking: robot_sim + stabilizer /
tracker.  Plus one recorder writing the bag directory `out_dir/<scenario-stem>/` (`bag_path`; its files are
named by `nmr_formation.bag`) unless `recording.enabled: false`.
"""
from __future__ import annotations

import json
import math
import re
import sys
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from .core.config import DEFAULT_EXCLUDE
from .core.config import ros_parameters, ros_value
from .core.observer import observer_bounds
from .scenario import Scenario

from .interfaces import CLOCK_TOPIC, ORCHESTRATOR, PARAMETER_EVENTS, SCENARIO_TOPIC, START_TOPIC, STATUS_TOPIC
from .interfaces import DIAGNOSTICS_TOPIC as DIAGNOSTICS
from .interfaces import (CMD_VEL, CMD_VEL_OUT, FORMATION_ERROR, FORMATION_SLIDING, OBSERVER_DISTURBANCE,
                         OBSERVER_PARENT_VELOCITY, ODOM, POSE, REFERENCE, REFERENCE_POSE, STABILIZER_ERROR,
                         TRACKING_ERROR, TRACKING_SLIDING, parent_topic, robot_topic)
# the recorder leaves out bag.DEFAULT_EXCLUDE (/rosout, in the nodes' logs already); /parameter_events is
# recorded, so a bag shows every live parameter change (which node, which value, when)

# executable -> default node name (docs/interfaces.md)
EXECUTABLES = {
    'robot_sim': 'sim',
    'leader_reference': 'reference',
    'formation_controller': 'controller',
    'hgo_observer': 'observer',
    'stabilizer': 'stabilizer',
    'tracker': 'tracker',
    'recorder': 'recorder',
    'lockstep_clock': 'clock_source',
}
RECORDER_LAG = 50                        # samples a lockstep run may run ahead of its recorder


@dataclass(frozen=True)
class Pair:
    """An endpoint pair to wait for: `subscriber` subscribes to `topic`, on which `publisher` publishes."""
    topic: str
    publisher: str        # node FQN
    subscriber: str       # node FQN


@dataclass
class NodeSpec:
    executable: str
    name: str                                  # node name
    namespace: str                             # '/f1', or '/' for the recorder
    robot: str | None
    parameters: dict
    remaps: list = field(default_factory=list)             # [(from, to)]
    publishes: list = field(default_factory=list)          # absolute topics, /diagnostics included
    subscribes: list = field(default_factory=list)         # absolute topics (after remapping)
    pairs: list = field(default_factory=list)              # [Pair] with this node as the subscriber
    params_file: str = ''
    cmd: list = field(default_factory=list)
    members: list = field(default_factory=list)            # [NodeSpec] of a composed process (`processes`)
    required: bool = True        # the run ends if it dies; False: a warning, the run goes on (the live view)

    @property
    def module(self) -> str:
        return f'nmr_formation.nodes.{self.executable}'

    @property
    def fqn(self) -> str:
        return f'/{self.name}' if self.namespace == '/' else f'{self.namespace}/{self.name}'

    @property
    def key(self) -> str:
        """File stem of the node's params and log: '<robot>_<node>', or the node name without a robot."""
        return f'{self.robot}_{self.name}' if self.robot else self.name


def expected_pairs(specs) -> list[Pair]:
    return [p for s in specs for p in s.pairs]


def _trajectory_params(traj: dict) -> tuple[str, str]:
    return traj['type'], json.dumps({k: v for k, v in traj.items() if k != 'type'}, sort_keys=True)


def _common(robot: str) -> dict:
    return {'wait_for_start': True, 'robot': robot}


def jump_parameters(scn: Scenario) -> dict:
    """The jump check's parameters (`node_params.jump_params`) of the nodes that take measured poses, from
    the scenario (`core.plausibility.scenario_bounds`; 0.0 = unlimited, no check)."""
    from .core.plausibility import scenario_bounds
    b = scenario_bounds(scn)
    return {'jump_speed': ros_value(b.speed), 'jump_turn_rate': ros_value(b.turn_rate),
            'jump_slack': ros_value(b.slack), 'jump_heading_slack': ros_value(b.heading_slack)}


def _limits(scn: Scenario) -> dict:
    """v_max, w_max of the nodes that clip a command (0.0 = unlimited)."""
    return {'v_max': ros_value(scn.limits.v_max), 'w_max': ros_value(scn.limits.w_max)}


def _geometry(robot) -> dict:
    geo = robot.geometry
    return {'separation': ros_value(geo.separation), 'bearing': ros_value(geo.bearing),
            'offset': ros_value(geo.offset)}


def _inputs(scn: Scenario) -> dict:
    """What every node that takes measured poses gets: the sensors' rate (its sample grid) and the jump check."""
    return {'pose_rate': ros_value(scn.simulation.publish_rate), **jump_parameters(scn)}


def _sim(scn: Scenario, index: int, robot) -> NodeSpec:
    ns = f'/{robot.name}'
    disturbed = scn.disturbance.type != 'none' and robot.name in scn.disturbance.robots
    params = {**_common(robot.name), 'initial_pose': ros_value(robot.pose), **ros_parameters(scn.simulation),
              **_limits(scn), 'disturbance': scn.disturbance.type if disturbed else 'none',
              **ros_parameters(scn.disturbance),
              **ros_parameters(scn.noise), **ros_parameters(scn.watchdog, 'cmd_timeout')}
    params['noise_seed'] = int(scn.noise.seed) + index       # independent noise per robot
    return NodeSpec('robot_sim', 'sim', ns, robot.name, params,
                    publishes=[f'{ns}/{POSE}', f'{ns}/{ODOM}', f'{ns}/{CMD_VEL_OUT}'],
                    subscribes=[f'{ns}/{CMD_VEL}'])


def _reference(scn: Scenario, robot) -> NodeSpec:
    ns = f'/{robot.name}'
    kind, tparams = _trajectory_params(scn.trajectory)
    params = {**_common(robot.name), 'trajectory': kind, 'trajectory_params': tparams,
              'rate': float(scn.control_rate), **_limits(scn)}
    return NodeSpec('leader_reference', 'reference', ns, robot.name, params,
                    publishes=[f'{ns}/{CMD_VEL}', f'{ns}/{REFERENCE}'])


def _observer_topic(scn: Scenario) -> str:
    return OBSERVER_DISTURBANCE if scn.observer.type == 'extended' else OBSERVER_PARENT_VELOCITY


def _controller(scn: Scenario, robot) -> NodeSpec:
    ns, parent = f'/{robot.name}', f'/{robot.parent}'
    params = {**_common(robot.name), 'parent': robot.parent, **_geometry(robot), **ros_parameters(scn.controller),
              'feedback': scn.feedback, **ros_parameters(scn.observer, 'type'), **_limits(scn),
              **ros_parameters(scn.watchdog, 'parent_timeout'), **_inputs(scn)}
    if scn.feedback == 'state':
        remaps = [(parent_topic(ODOM), f'{parent}/{ODOM}')]
        subs = [(f'{ns}/{ODOM}', f'{ns}/sim'), (f'{parent}/{ODOM}', f'{parent}/sim')]
    else:
        remaps = [(parent_topic(POSE), f'{parent}/{POSE}')]
        subs = [(f'{ns}/{POSE}', f'{ns}/sim'), (f'{parent}/{POSE}', f'{parent}/sim'),
                (f'{ns}/{_observer_topic(scn)}', f'{ns}/observer')]
    spec = NodeSpec('formation_controller', 'controller', ns, robot.name, params, remaps=remaps,
                    publishes=[f'{ns}/{CMD_VEL}', f'{ns}/{FORMATION_ERROR}', f'{ns}/{FORMATION_SLIDING}'],
                    subscribes=[t for t, _ in subs])
    spec.pairs = [Pair(t, pub, spec.fqn) for t, pub in subs]
    return spec


def _observer(scn: Scenario, robot) -> NodeSpec:
    ns, parent = f'/{robot.name}', f'/{robot.parent}'
    v_b, w_b, s_b = observer_bounds(scn.observer, scn.limits)
    params = {**_common(robot.name), 'parent': robot.parent, **ros_parameters(scn.observer),
              'rate': float(scn.control_rate), **_geometry(robot),
              'v_bound': float(v_b), 'w_bound': float(w_b), 'sigma_bound': float(s_b),
              **ros_parameters(scn.watchdog, 'parent_timeout'), **_inputs(scn)}
    subs = [(f'{ns}/{POSE}', f'{ns}/sim'), (f'{parent}/{POSE}', f'{parent}/sim')]
    if scn.observer.type == 'extended':
        subs.append((f'{ns}/{CMD_VEL}', f'{ns}/controller'))
    spec = NodeSpec('hgo_observer', 'observer', ns, robot.name, params,
                    remaps=[(parent_topic(POSE), f'{parent}/{POSE}')],
                    publishes=[f'{ns}/{_observer_topic(scn)}'], subscribes=[t for t, _ in subs])
    spec.pairs = [Pair(t, pub, spec.fqn) for t, pub in subs]
    return spec


def _single(scn: Scenario, robot) -> NodeSpec:
    """The stabilizer or tracker: its section, the limits, and the input timeout (watchdog.parent_timeout as
    its `pose_timeout`)."""
    ns = f'/{robot.name}'
    tail = {**_limits(scn), 'pose_timeout': ros_value(scn.watchdog.parent_timeout)}
    if scn.task == 'stabilization':
        params = {**_common(robot.name), **ros_parameters(scn.stabilizer), **_inputs(scn), **tail}
        return NodeSpec('stabilizer', 'stabilizer', ns, robot.name, params,
                        publishes=[f'{ns}/{CMD_VEL}', f'{ns}/{STABILIZER_ERROR}'], subscribes=[f'{ns}/{POSE}'])
    kind, tparams = _trajectory_params(scn.trajectory)
    params = {**_common(robot.name), **ros_parameters(scn.tracker), 'pose_rate': ros_value(scn.simulation.publish_rate),
              'reference_pose': ros_value(scn.reference_pose), 'trajectory': kind, 'trajectory_params': tparams,
              **jump_parameters(scn), **tail}
    return NodeSpec('tracker', 'tracker', ns, robot.name, params,
                    publishes=[f'{ns}/{CMD_VEL}', f'{ns}/{REFERENCE_POSE}', f'{ns}/{TRACKING_ERROR}',
                               f'{ns}/{TRACKING_SLIDING}'], subscribes=[f'{ns}/{POSE}'])


def steps(scn: Scenario) -> int:
    """Samples of a run, k = 0 .. steps - 1 (as `sim._time_grid`)."""
    return int(math.floor(scn.duration * scn.control_rate + 1e-9)) + 1


def lockstep(scn: Scenario, specs) -> NodeSpec:
    """Turn the node specs of a formation scenario into its lockstep run (docs/interfaces.md): every node on
    simulation time (`use_sim_time`, `lockstep`), the sims sampling at the control rate, the state-feedback
    controllers on the measured poses (as the reference) plus the parent's cmd_vel_out (its applied v, w); returns
    the clock node's spec, which waits for every sim's `cmd_vel_out`."""
    for s in specs:
        s.parameters['use_sim_time'] = True
        s.parameters['lockstep'] = True
        if s.executable == 'robot_sim':
            s.parameters['publish_rate'] = float(scn.control_rate)
        if s.executable == 'formation_controller' and scn.feedback == 'state':
            ns, parent = s.namespace, f"/{s.parameters['parent']}"
            s.remaps = [(parent_topic(POSE), f'{parent}/{POSE}'), (parent_topic(CMD_VEL_OUT), f'{parent}/{CMD_VEL_OUT}')]
            subs = [(f'{ns}/{POSE}', f'{ns}/sim'), (f'{parent}/{POSE}', f'{parent}/sim'),
                    (f'{parent}/{CMD_VEL_OUT}', f'{parent}/sim')]
            s.subscribes = [t for t, _ in subs]
            s.pairs = [Pair(t, pub, s.fqn) for t, pub in subs]
    sims = [s for s in specs if s.executable == 'robot_sim']
    clock = NodeSpec('lockstep_clock', 'clock_source', '/', None,
                     {'wait_for_start': True, 'robots': [s.robot for s in sims], 'rate': float(scn.control_rate),
                      'steps': steps(scn),
                      'recorder_lag': RECORDER_LAG if scn.recording.enabled else 0},
                     publishes=[CLOCK_TOPIC, STATUS_TOPIC, DIAGNOSTICS],
                     subscribes=[f'{s.namespace}/{CMD_VEL_OUT}' for s in sims])
    clock.pairs = [Pair(f'{s.namespace}/{CMD_VEL_OUT}', s.fqn, clock.fqn) for s in sims]
    clock.pairs.append(Pair(START_TOPIC, ORCHESTRATOR, clock.fqn))
    # (no /clock pairs: a node's TimeSource subscription to /clock is among those its `unmatched_inputs`
    # counts, and in a composed process one TimeSource serves every node: nodes/compose.py)
    return clock


COMPOSE_MODES = ('node', 'robot', 'fleet')        # and 'fleet:K' (`parse_compose`)
COMPOSE_HELP = ('processes: node = one per node (default), robot = one per robot, fleet = one for all robot nodes, '
                'fleet:K = the robots packed into K processes, subtrees of the formation kept together '
                '(the recorder and the lockstep clock keep their own)')


class ComposeError(ValueError):
    """A --compose value that names no layout, or a K out of range; str() is one line."""


def parse_compose(compose: str) -> tuple[str, int | None]:
    """'node' | 'robot' | 'fleet' | 'fleet:K' -> (mode, K); K is None but for fleet:K ('fleet' is fleet:1).
    ComposeError for anything else (K not checked against the robots: `check_compose`)."""
    text = str(compose).strip()
    if text in COMPOSE_MODES:
        return text, (1 if text == 'fleet' else None)
    mode, sep, k = text.partition(':')
    if mode == 'fleet' and sep:
        try:
            n = int(k)
        except ValueError:
            n = None
        if n is not None and str(n) == k.strip() and n >= 1:
            return 'fleet', n
        raise ComposeError(f'--compose {text!r}: K of fleet:K must be a whole number >= 1 (fleet:2)')
    raise ComposeError(f"--compose {text!r}: must be node, robot, fleet or fleet:K (K processes)")


def check_compose(compose: str, robots: int) -> tuple[str, int | None]:
    """`parse_compose`, and K no larger than the number of robots (each process holds at least one)."""
    mode, k = parse_compose(compose)
    if mode == 'fleet' and k > robots:
        raise ComposeError(f'--compose {compose}: {k} processes for {robots} robot{"s" if robots != 1 else ""}; '
                           f'K must be 1..{robots} (each process holds at least one robot)')
    return mode, k


def robot_groups(specs, k: int) -> list[list[str]]:
    """The robots of `specs` in k groups for `--compose fleet:k`, subtrees of the formation kept together
    where the sizes allow: the robots in depth-first (pre-)order of the digraph (each follower's parent from
    its controller's `parent` parameter; children in plan order), cut into k contiguous runs whose lengths
    differ by at most one.  A depth-first run is a few whole subtrees plus at most one partial one at each
    end, so a dead process takes a whole branch with it rather than every k-th robot of the fleet, and few
    parent-child edges cross processes."""
    robots = list(dict.fromkeys(s.robot for s in specs if s.robot is not None))
    parent = {s.robot: s.parameters.get('parent') for s in specs if s.executable == 'formation_controller'}
    children: dict = {}
    for r in robots:
        children.setdefault(parent.get(r) if parent.get(r) in robots else None, []).append(r)
    order, stack = [], list(reversed(children.get(None, [])))
    while stack:                                   # iterative: a 1000-deep column has no recursion limit
        r = stack.pop()
        order.append(r)
        stack.extend(reversed(children.get(r, [])))
    base, extra = divmod(len(order), k)
    groups, i = [], 0
    for g in range(k):
        n = base + (1 if g < extra else 0)
        groups.append(order[i:i + n])
        i += n
    return [g for g in groups if g]


def processes(specs, compose: str = 'node', python: str | None = None) -> list[NodeSpec]:
    """The processes that run the nodes `specs`: one per node ('node', the default), one per robot holding its
    sim, reference, controller and observer ('robot'), one for all the robots' nodes ('fleet'), or the robots
    in K processes ('fleet:K', `robot_groups`: subtrees together; 'fleet:1' is 'fleet'); the recorder and the
    lockstep clock keep a process each.  A composed process is a NodeSpec with executable 'compose' and its
    nodes as `members` (nodes/compose.py; `composed_robots` names its robots); `python` defaults to the
    members'."""
    mode, k = parse_compose(compose)
    if mode == 'node':
        return list(specs)
    if mode == 'robot':
        key_of = {s.robot: s.robot for s in specs}
    elif k == 1:
        key_of = {s.robot: 'fleet' for s in specs}
    else:
        key_of = {r: f'fleet{g + 1}' for g, group in enumerate(robot_groups(specs, k)) for r in group}
    out, groups = [], {key: [] for key in dict.fromkeys(key_of.values())}    # groups in their order
    for s in specs:
        if s.robot is None:
            out.append(s)
        else:
            groups.setdefault(key_of[s.robot], []).append(s)
    for key, members in groups.items():
        if not members:
            continue
        py = python or members[0].cmd[0]
        spec = NodeSpec('compose', f'{key}_nodes', '/', key if mode == 'robot' else None, {}, members=members)
        spec.cmd = [py, '-m', 'nmr_formation.nodes.compose',
                    json.dumps([{'module': m.module, 'args': m.cmd[3:]} for m in members])]
        out.append(spec)
    return out


def composed_robots(spec: NodeSpec) -> list[str]:
    """The robots whose nodes a (composed) process runs, in plan order; [] for the recorder and the clock."""
    return list(dict.fromkeys(m.robot for m in spec.members if m.robot is not None)) if spec.members else \
        ([spec.robot] if spec.robot else [])


def bag_path(scenario: Scenario, out_dir) -> Path:
    """The run's bag directory: `out_dir/<scenario-stem>` (metadata.yaml and `<stem>_0.mcap` inside)."""
    return Path(out_dir) / Path(scenario.path).stem


def recorder_exclude(scenario: Scenario) -> str:
    """The recorder's exclude regex: /rosout always, plus the scenario's `recording.exclude`."""
    extra = scenario.recording.exclude
    base = DEFAULT_EXCLUDE
    if scenario.simulation.clock == 'lockstep':   # the clock's and the recorder's progress reports, the snapshots
        base = f'{base}|^/formation/(lockstep|lockstep/snapshot|recorded)$'
    return f'{base}|{extra}' if extra else base


def error_topics(scenario: Scenario) -> dict:
    """robot -> its error topic (Vector3Stamped, x/y = position error), for progress displays."""
    if scenario.task == 'formation':
        return {f.name: robot_topic(f.name, FORMATION_ERROR) for f in scenario.followers}
    sub = STABILIZER_ERROR if scenario.task == 'stabilization' else TRACKING_ERROR
    return {r.name: robot_topic(r.name, sub) for r in scenario.robots}


def _command(spec: NodeSpec, python: str) -> list[str]:
    cmd = [python, '-m', spec.module, '--ros-args', '-r', f'__ns:={spec.namespace}', '-r', f'__node:={spec.name}',
           '--params-file', spec.params_file]
    for src, dst in spec.remaps:
        cmd += ['-r', f'{src}:={dst}']
    return cmd


class _ParamsDumper(yaml.SafeDumper):
    """Block mappings, flow sequences ([1.0, 2.0]): the subset rcl_yaml_param_parser reads for sure."""


_ParamsDumper.add_representer(list, lambda d, v: d.represent_sequence('tag:yaml.org,2002:seq', v, flow_style=True))


def params_yaml(spec: NodeSpec) -> str:
    return yaml.dump({spec.fqn: {'ros__parameters': spec.parameters}}, Dumper=_ParamsDumper, sort_keys=False,
                     default_flow_style=False)


def _write_params(spec: NodeSpec, directory: Path) -> str:
    path = directory / f'{spec.key}.yaml'
    path.write_text(params_yaml(spec))
    return str(path)


def node_specs(scenario: Scenario, out_dir) -> list[NodeSpec]:
    """The node processes of a scenario (nothing written: no params_file, no cmd).  See module doc."""
    scn = scenario
    specs: list[NodeSpec] = []
    if scn.task == 'formation':
        for i, robot in enumerate(scn.robots):
            specs.append(_sim(scn, i, robot))
        specs.append(_reference(scn, scn.leader))
        for f in scn.followers:
            specs.append(_controller(scn, f))
            if scn.feedback == 'output':
                specs.append(_observer(scn, f))
    else:
        robot = scn.robots[0]
        specs += [_sim(scn, 0, robot), _single(scn, robot)]

    # cmd_vel of every sim comes from the node that drives it
    drivers = {s.namespace: s.fqn for s in specs if f'{s.namespace}/{CMD_VEL}' in s.publishes}
    for s in specs:
        if s.executable == 'robot_sim':
            s.pairs.append(Pair(f'{s.namespace}/{CMD_VEL}', drivers[s.namespace], s.fqn))
        elif s.executable in ('stabilizer', 'tracker'):
            s.pairs.append(Pair(f'{s.namespace}/{POSE}', f'{s.namespace}/sim', s.fqn))
    for s in specs:
        s.publishes.append(DIAGNOSTICS)
        s.pairs.append(Pair(START_TOPIC, ORCHESTRATOR, s.fqn))

    if scn.simulation.clock == 'lockstep':
        specs.append(lockstep(scn, specs))

    if scn.recording.enabled:
        exclude = recorder_exclude(scn)
        rec = NodeSpec('recorder', 'recorder', '/', None,
                       {'output': str(bag_path(scn, out_dir)), 'exclude': exclude})
        if scn.simulation.clock == 'lockstep':
            rec.parameters['use_sim_time'] = True
        pattern = re.compile(exclude)
        published = [(t, s.fqn) for s in specs for t in s.publishes]
        published += [(START_TOPIC, ORCHESTRATOR), (SCENARIO_TOPIC, ORCHESTRATOR)]
        rec.pairs = [Pair(t, pub, rec.fqn) for t, pub in published if not pattern.search(t)]
        rec.subscribes = sorted({p.topic for p in rec.pairs})
        rec.parameters['expected_topics'] = rec.subscribes   # it reports their DDS matches (nodes/recorder)
        # Every node has a /parameter_events publisher from its creation on (rclpy's), so waiting for the
        # recorder's subscription to each costs nothing and a parameter set from the start on is recorded.
        # Not in `subscribes`: that topic carries messages only when a parameter is set.
        if not pattern.search(PARAMETER_EVENTS):
            rec.pairs += [Pair(PARAMETER_EVENTS, s.fqn, rec.fqn) for s in specs]
        specs.append(rec)
    return specs


def plan(scenario: Scenario, out_dir, python: str | None = None, foxglove: int | None = None) -> list[NodeSpec]:
    """The node processes of a scenario, parameter files written under out_dir/params.  See module doc.
    `foxglove`: the port on which the recorder also serves the live view (`run --foxglove`, nmr_formation.live)."""
    specs = node_specs(scenario, out_dir)
    if foxglove is not None:
        from .live import live_topics
        for s in specs:
            if s.executable == 'recorder':
                s.parameters.update(foxglove_port=int(foxglove), foxglove_topics=live_topics(scenario))
    directory = Path(out_dir) / 'params'
    directory.mkdir(parents=True, exist_ok=True)
    python = python or sys.executable
    for s in specs:
        s.params_file = _write_params(s, directory)
        s.cmd = _command(s, python)
    return specs
