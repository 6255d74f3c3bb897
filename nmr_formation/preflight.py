"""Everything `sim` and `run` rely on, checked before anything starts (`nmr-formation check` runs all of it).

`load_scenario` validates the file on its own terms; `preflight` adds what follows from running it:
* every parameter each node of the run would get is one that node accepts (its `Param` specs in
  `node_params`, the same the node declares): e.g. `noise.seed` within the sims' `noise_seed` range for every
  robot, `watchdog.*` timeouts within the nodes' ranges;
* every name a run derives from the scenario fits its limit: ROS names (rmw: 255 - 8 characters for a topic
  or service name), file names (NAME_MAX of the output file system, and PATH_MAX for the whole path when the
  output directory is known) of the parameter files, logs and the bag;
* the bounds of `limits`: the processes a run starts, the samples and plant steps a `sim` computes;
* the numerics: without actuator limits, the headless reference over the first `NUMERIC_CHECK_S` seconds
  must stay finite and within `sim.DIVERGED_M` (the closed loop of the sampled laws diverges when the gains
  are large against the control period; the paper's case diverges from k = 30 1/s at 100 Hz).  With both
  limits set the commands are clipped and the numbers stay finite whatever the gains.

Each failure is a ScenarioError naming the scenario field (or option) and the fix.
"""
from __future__ import annotations

import dataclasses
import math
import sys
from pathlib import Path

from . import limits as bounds
from .limits import short
from .node_params import check_parameters
from .outdir import fs_limits
from .core.config import ros_name, ros_parameters
from .scenario import RATE_SECTION, SECTIONS, Scenario, ScenarioError

ROS_NAME_MAX = 255 - 8          # rmw: a fully qualified topic or service name (the DDS name adds a prefix)
NODE_SERVICES = ('describe_parameters', 'get_parameter_types', 'get_parameters', 'get_type_description',
                 'list_parameters', 'set_parameters', 'set_parameters_atomically')   # every rclpy node has
NUMERIC_CHECK_S = 2.0           # s of the headless reference run before an unlimited run starts ...
NUMERIC_CHECK_SAMPLES = 20_000  # ... at most this many robot-samples of it (0.2 s of CPU; a 100-robot fleet 2 s)

# node parameter -> the scenario field it comes from: each section's node parameters (core/config.py), plus
# those a node derives ({robot}: the robot's entry, filled in)
FIELDS = {
    **{ros_name(f): f'{name}.{f.name}' for name, cls in SECTIONS.items() if name not in ('stabilizer', 'tracker')
       for f in dataclasses.fields(cls) if ros_name(f) is not None},
    'initial_pose': '{robot}.pose', 'pose_rate': 'simulation.publish_rate', 'v_max': 'limits.v_max',
    'w_max': 'limits.w_max', 'pose_timeout': 'watchdog.parent_timeout', 'separation': '{robot}.separation',
    'bearing': '{robot}.bearing', 'offset': 'controller.offset', 'v_bound': 'observer.estimate_bound',
    'w_bound': 'observer.estimate_bound', 'sigma_bound': 'observer.estimate_bound',
    'trajectory_params': '{robot}.trajectory', 'reference_pose': 'reference.pose', 'steps': 'duration',
    'exclude': 'recording.exclude',
}
# a generated follower's field -> the `fleet:` key it comes from
FLEET_FIELDS = {'fleet.pose': 'fleet.perturbation', 'fleet.separation': 'fleet.spacing',
                'fleet.bearing': 'fleet.spacing'}


def _robot_field(scn: Scenario, robot: str | None) -> str:
    if robot is None:
        return 'leader'
    if scn.task != 'formation':
        return 'robot'
    if robot == scn.leader.name:
        return 'leader'
    if scn.fleet is not None:            # generated followers: the `fleet:` section is what the user wrote
        return 'fleet'
    names = [f.get('name') for f in scn.raw.get('followers') or [] if isinstance(f, dict)]
    return f'followers[{names.index(robot)}]' if robot in names else robot


def _field(scn: Scenario, spec, name: str) -> str:
    if name == 'rate' or (name == 'publish_rate' and scn.simulation.clock == 'lockstep'):
        return f'{RATE_SECTION[scn.task]}.rate'
    if spec.executable in ('stabilizer', 'tracker') and name in ros_parameters(getattr(scn, spec.executable)):
        return f'{spec.executable}.{name}'
    template = FIELDS.get(name)
    if template is None:
        return f'(the {spec.executable} parameter {name})'
    field = template.format(robot=_robot_field(scn, spec.robot))
    return FLEET_FIELDS.get(field, field)


def _value(v) -> str:
    if isinstance(v, float) and v.is_integer() and abs(v) < 1e15:
        return f'{v:g}'
    return short(v)


def check_node_parameters(scn: Scenario, specs) -> None:
    """ScenarioError if a node of the run would refuse a parameter the scenario gives it."""
    for spec in specs:
        for name, why in check_parameters(spec.executable, spec.parameters):
            where = f" of robot '{spec.robot}'" if spec.robot else ''
            raise ScenarioError(_field(scn, spec, name),
                                f'gives the {spec.executable} node{where} {name} = '
                                f'{_value(spec.parameters[name])}, which it refuses ({name} {why})')


def run_files(scn: Scenario, specs, procs, out) -> list[Path]:
    """Every file (relative to the output directory) whose name a run derives from the scenario."""
    from .bag import storage_path
    from .launch_plan import bag_path
    files = [Path('params') / f'{s.key}.yaml' for s in specs]
    files += [Path('logs') / f'{p.key}.log' for p in procs]
    if scn.recording.enabled:
        bag = bag_path(scn, '.')
        files += [Path(storage_path(bag)), bag / 'metadata.yaml']
    return files


def check_names(scn: Scenario, specs, procs, out=None) -> None:
    """ScenarioError if a ROS name or a file name of the run is longer than its limit."""
    for spec in specs:
        names = [*spec.publishes, *spec.subscribes, *(f'{spec.fqn}/{srv}' for srv in NODE_SERVICES)]
        longest = max(names, key=len)
        if len(longest) > ROS_NAME_MAX:
            field = f'{_robot_field(scn, spec.robot)}.name' if spec.robot else '(a name)'
            raise ScenarioError(field, f'makes a ROS name of {len(longest)} characters ({short(longest[:40])}...), '
                                f'above the {ROS_NAME_MAX} that ROS allows; use a shorter robot name')
    name_max, path_max = fs_limits('.' if out is None else out)
    files = run_files(scn, specs, procs, out)
    for f in files:
        if len(f.name.encode()) > name_max:
            robot = next((s.robot for s in specs if f.name.startswith(f'{s.key}.')), None)
            field = f'{_robot_field(scn, robot)}.name' if robot else '(the scenario file name)'
            fix = 'use a shorter robot name' if robot else 'give the scenario file a shorter name'
            raise ScenarioError(field, f'makes a file name of {len(f.name.encode())} bytes ({short(f.name[:40])}...), '
                                f'above the {name_max} the file system allows (NAME_MAX); {fix}')
    if out is not None:
        for f in files:
            full = Path(out).absolute() / f
            if len(str(full).encode()) >= path_max:
                raise ScenarioError('--out', f'makes a path of {len(str(full).encode())} bytes '
                                    f'({short(str(full)[:40])}...), above the {path_max} the file system allows '
                                    '(PATH_MAX); use a shorter output directory or robot names')


def check_numerics(scn: Scenario) -> None:
    """ScenarioError if, without both actuator limits, the headless reference diverges within its first
    NUMERIC_CHECK_S seconds (the laws' gains against the control period)."""
    from .sim import Diverged, simulate
    if math.isfinite(scn.limits.v_max) and math.isfinite(scn.limits.w_max):
        return
    robots = len(scn.robots) + (1 if scn.task == 'tracking' else 0)
    horizon = min(scn.duration, NUMERIC_CHECK_S, NUMERIC_CHECK_SAMPLES / (robots * scn.control_rate))
    probe = dataclasses.replace(scn, duration=max(horizon, 2.0 / scn.control_rate))
    try:
        simulate(probe)
    except Diverged as exc:
        raise diverged(scn, exc, 'in the headless reference without actuator limits') from None


def diverged(scn: Scenario, exc, where: str) -> ScenarioError:
    """The one-line refusal of a scenario whose closed loop diverges (`sim.Diverged` `exc`)."""
    gains = {'formation': 'controller.k, reaching_gain, switching_gain / boundary_layer',
             'stabilization': 'the stabilizer gains', 'tracking': 'the tracker gains'}[scn.task]
    rate = f'{RATE_SECTION[scn.task]}.rate'
    return ScenarioError(rate.split('.')[0], f'{exc} {where}; lower {gains} against {rate} '
                         f'({scn.control_rate:g} Hz), or set limits.v_max and limits.w_max', scn.path)


def plan_specs(scn: Scenario, out=None, compose: str = 'node'):
    """(node specs, processes) of a run of `scn`, nothing written."""
    from .launch_plan import node_specs, processes
    specs = node_specs(scn, out if out is not None else 'out')
    return specs, processes(specs, compose, python=sys.executable)


def preflight(scn: Scenario, command: str = 'check', compose: str = 'node', out=None) -> None:
    """Every check `sim` and `run` rely on (module doc); ScenarioError naming the field, or a
    limits.BoundError naming the bound.  `command`: 'sim' checks the sim's bounds, 'run' the run's, 'check'
    both."""
    try:
        _preflight(scn, command, compose, out)
    except ScenarioError as exc:
        raise ScenarioError(exc.field, exc.message, exc.path or scn.path) from None
    except bounds.BoundError as exc:
        raise bounds.BoundError(f'{scn.path}: {exc}') from None


def _preflight(scn: Scenario, command: str, compose: str, out) -> None:
    from .launch_plan import ComposeError, check_compose
    try:
        check_compose(compose, len(scn.robots))
    except ComposeError as exc:
        raise ScenarioError('', str(exc)) from None
    specs, procs = plan_specs(scn, out, compose)
    check_node_parameters(scn, specs)
    check_names(scn, specs, procs, out)
    if command in ('check', 'run'):
        where = f'{len(specs)} nodes in {len(procs)} processes (--compose {compose})'
        try:
            bounds.check('max_processes', len(procs), 'the run')
        except bounds.BoundError as exc:
            hint = '; or run them composed: --compose robot or fleet' if compose == 'node' else ''
            raise bounds.BoundError(f'{exc} [{where}]{hint}') from None
    if command in ('check', 'sim'):
        from .sim import check_budget
        check_budget(scn)
    if command != 'sim':                 # the sim guards every sample of its own run
        check_numerics(scn)
