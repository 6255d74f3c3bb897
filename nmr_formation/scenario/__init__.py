"""The scenario file: one YAML says everything about a run.  Loading validates it completely.

A bad file raises `ScenarioError` with the field at fault and what to do; the CLI prints it on one line and
exits 2 before anything starts.  Degrees appear only here: poses' headings, bearings and heading noise are
written in degrees and converted to radians once, while loading.  Everything after it is SI and radians.

`Scenario` is a nest of the configuration sections (`SECTIONS`: one frozen dataclass each, defined beside the
core module it configures, core/config.py): the YAML key path is the attribute path (`scn.noise.seed`,
`scn.observer.epsilon`, `scn.watchdog.parent_timeout`).  The package: `checks` (the field checkers),
`yaml_io` (reading within the bounds), `robots` (leader, followers, fleet, single robot), `sweep` (the
sweep: section), `hosts` (the hosts: section).
"""
from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field

import yaml

from .. import limits as bounds
from ..core.config import (CLOCKS, FEEDBACKS, DisturbanceConfig, NoiseConfig, RecordingConfig, SimulationConfig,
                           WatchdogConfig)
from ..core.formation import ControllerConfig
from ..core.graph import FormationGraph
from ..core.kinematics import Limits, steps_per_period
from ..core.observer import OBSERVERS, ObserverConfig
from ..core.stabilization import StabilizerConfig
from ..core.tracking import TrackerConfig
from ..limits import short
from .checks import ScenarioError, _check_keys, _choice, _mapping, _number, parse_section
from .hosts import RECORDER, check_hosts
from .robots import Robot, _disturbed, _fleet, _robots
from .sweep import PERTURBATIONS, SweepSpec, parse_sweep
from .yaml_io import FOLLOWER_YAML_NODES, load_yaml, read_bounded

__all__ = ['CLOCKS', 'FEEDBACKS', 'FOLLOWER_YAML_NODES', 'OBSERVERS', 'PERTURBATIONS', 'RECORDER', 'SECTIONS',
           'Robot', 'Scenario', 'ScenarioError', 'SweepSpec', 'TASKS', 'check_hosts', 'load_scenario', 'load_yaml',
           'parse_scenario', 'parse_sweep', '_fleet']

TOP_KEYS = ['task', 'duration', 'feedback', 'leader', 'followers', 'fleet', 'robot', 'reference', 'controller',
            'observer', 'stabilizer', 'tracker', 'limits', 'disturbance', 'noise', 'simulation', 'watchdog',
            'recording', 'sweep', 'hosts']
TASKS = ('formation', 'stabilization', 'tracking')
# the configuration sections: YAML section -> its dataclass (`limits` is parsed apart: null = unlimited)
SECTIONS = {'controller': ControllerConfig, 'observer': ObserverConfig, 'stabilizer': StabilizerConfig,
            'tracker': TrackerConfig, 'limits': Limits, 'disturbance': DisturbanceConfig, 'noise': NoiseConfig,
            'simulation': SimulationConfig, 'watchdog': WatchdogConfig, 'recording': RecordingConfig}
RATE_SECTION = {'formation': 'controller', 'stabilization': 'stabilizer', 'tracking': 'tracker'}


@dataclass
class Scenario:
    path: str
    task: str
    duration: float
    feedback: str
    robots: list[Robot]                         # leader (or the single robot) first, then followers parents-first
    trajectory: dict | None                     # leader's (formation) or reference's (tracking)
    reference_pose: tuple[float, float, float] | None
    controller: ControllerConfig
    observer: ObserverConfig
    stabilizer: StabilizerConfig
    tracker: TrackerConfig
    limits: Limits
    disturbance: DisturbanceConfig              # `robots`: the names of the disturbed robots
    noise: NoiseConfig
    simulation: SimulationConfig
    watchdog: WatchdogConfig
    recording: RecordingConfig
    graph: FormationGraph | None
    raw: dict = field(repr=False, default_factory=dict)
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
        return self.host_of(RECORDER) if self.recording.enabled else self.host_of(self.robots[0].name)

    @property
    def control_rate(self) -> float:
        """The rate of the task's law [Hz]: controller.rate, stabilizer.rate or tracker.rate."""
        return getattr(self, RATE_SECTION[self.task]).rate

    def replaced(self, **changes) -> 'Scenario':
        """The scenario with fields changed, not validated again (`with_overrides` is): top-level fields by
        name, a section's as SECTION__FIELD (`noise__seed=3`), `control_rate` as the task's section's rate."""
        top, nested = {}, {}
        for key, value in changes.items():
            if key == 'control_rate':
                key = f'{RATE_SECTION[self.task]}__rate'
            section, sep, name = key.partition('__')
            if sep:
                nested.setdefault(section, {})[name] = value
            else:
                top[key] = value
        for section, values in nested.items():
            top[section] = dataclasses.replace(top.get(section, getattr(self, section)), **values)
        return dataclasses.replace(self, **top)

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
        from ..core.feasibility import Follower, first_infeasible
        from ..core.trajectories import make_trajectory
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
        from ..core.feasibility import HORIZON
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



def load_scenario(path) -> Scenario:
    """Read and validate a scenario file; raises ScenarioError (with `.path` set) on any problem."""
    path = str(path)
    try:
        text = read_bounded(path)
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

    sec = {name: parse_section(cls, raw, name) for name, cls in SECTIONS.items() if name != 'limits'}
    robots, trajectory, reference_pose, graph, fleet = _robots(raw, task, sec['controller'])
    controller, observer = sec['controller'], sec['observer']
    if feedback == 'output' and observer.type == 'extended' and controller.type != 'ism':
        raise ScenarioError('observer.type', f"the extended observer estimates the body-frame term of the "
                            f"'ism' law; with controller.type {controller.type} use observer.type: "
                            'parent_velocity')
    if feedback == 'output' and task != 'formation':
        raise ScenarioError('feedback', f'output feedback is for the formation task; {task} runs with '
                            'feedback: state')
    limits = _limits(raw)
    disturbance = dataclasses.replace(sec['disturbance'],
                                      robots=_disturbed(sec['disturbance'].robots, robots, task))
    sim = sec['simulation']
    control_rate = sec[RATE_SECTION[task]].rate
    if sim.plant_dt > 1.0 / control_rate:
        raise ScenarioError('simulation.plant_dt', f'{sim.plant_dt} s is longer than the control period '
                            f'{1.0 / control_rate:g} s; use a plant step at most the control period')
    if steps_per_period(1.0 / sim.publish_rate, sim.plant_dt) is None:
        raise ScenarioError('simulation.publish_rate', f'the sample period 1/{sim.publish_rate:g} Hz is not a '
                            f'whole number of plant steps of {sim.plant_dt:g} s; choose a rate that divides '
                            '1/plant_dt')
    if task == 'formation' and sim.publish_rate < control_rate * (1 - 1e-9):
        raise ScenarioError('simulation.publish_rate', f'{sim.publish_rate:g} Hz is below controller.rate '
                            f'{control_rate:g} Hz; a follower updates on each of its own measurements, so '
                            f'publish at least at the control rate')
    if duration * control_rate < 2:
        raise ScenarioError('duration', f'{duration} s holds fewer than two control periods; make it longer')
    stab = sec['stabilizer']
    if stab.lam <= stab.k0:
        raise ScenarioError('stabilizer.lam', f'must exceed stabilizer.k0 = {stab.k0} (else x2 diverges on '
                            'the sliding surface)')
    rec = sec['recording']
    if not isinstance(rec.exclude, str):
        raise ScenarioError('recording.exclude', f'must be a regular expression string, got {short(rec.exclude)}')
    try:
        re.compile(rec.exclude)
    except re.error as exc:
        raise ScenarioError('recording.exclude', f'is not a valid regular expression ({exc})') from None
    check_clock(sim.clock, task, sim.latency, 'simulation.clock')
    return Scenario(
        path=path, task=task, duration=duration, feedback=feedback, robots=robots, trajectory=trajectory,
        reference_pose=reference_pose, controller=controller, observer=observer, stabilizer=stab,
        tracker=sec['tracker'], limits=limits, disturbance=disturbance, noise=sec['noise'], simulation=sim,
        watchdog=sec['watchdog'], recording=rec, graph=graph, raw=raw, fleet=fleet,
        sweep=parse_sweep(raw.get('sweep'), task, disturbance), hosts=check_hosts(raw.get('hosts'), robots, rec.enabled))


def _limits(raw) -> Limits:
    """The limits: section; a limit left out or null is unlimited (inf)."""
    given = raw.get('limits')
    given = {} if given is None else _mapping(given, 'limits')
    _check_keys(given, ['v_max', 'w_max'], 'limits')
    return Limits(**{k: _number(v, f'limits.{k}', positive=True) for k, v in given.items() if v is not None})


def check_clock(clock: str, task: str, latency: float, where: str) -> str:
    """The clock mode, refused where lockstep cannot equal the headless reference."""
    if clock == 'lockstep' and task != 'formation':
        raise ScenarioError(where, f'lockstep runs the formation task; {task} runs with clock: wall')
    if clock == 'lockstep' and latency > 0:
        raise ScenarioError(where, f'simulation.latency {latency:g} s is the headless model of a wall-clock '
                            'delay; a lockstep run has none: set latency: 0.0 or clock: wall')
    return clock


