"""The run rebuilt from the records of a recording: `load_run(bag)` -> RunData.

`load_run` reads any rosbag2 MCAP bag of this stack (written by the recorder or `ros2 bag record -s mcap`),
given as its bag directory or as its .mcap file (`records.read_topics`), and rebuilds the run:

* the scenario from ``/formation/scenario`` (digraph, geometry, feedback; JSON of docs/interfaces.md), when
  present; otherwise robots are the ``/<r>/odom`` topics and followers those with ``/<f>/formation/error``;
* t = 0 at the ``/formation/start`` stamp (else at the first odom stamp);
* per robot, from ``/<r>/odom`` (ground-truth pose and applied twist), columns on a common grid (the
  leader's odom stamps in [0, duration]): poses by linear interpolation (heading unwrapped), v and w by
  zero-order hold; the column names are those of `nmr_formation.sim.simulate`;
* per follower the offset-point error recomputed from the recorded poses with
  `core.formation.offset_point_error`, next to the recorded ``formation/error``, ``formation/sliding``,
  ``cmd_vel`` and observer estimates; ``/diagnostics``; message rates and latencies per topic.

Times: stamped messages are placed at their header stamp, others at their log time (shifted into the stamp
clock when the two clocks differ by more than 0.5 s, e.g. a sim-time run).  Latency = log time - header stamp.
How much of the run the bag holds is `extent.recording_extent`'s (RunData.recording).
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import yaml

from ..bag import BagError, locate_bag
from ..core.formation import Geometry, offset_point_error, parent_term
from ..core.kinematics import wrap
from ..core.watchdog import STOP_STATES
from ..interfaces import (CMD_VEL, FORMATION_ERROR, FORMATION_SLIDING, OBSERVER_DISTURBANCE, OBSERVER_PARENT_VELOCITY,
                          ODOM, POSE, REFERENCE, REFERENCE_POSE, STABILIZER_ERROR, TRACKING_ERROR, TRACKING_SLIDING,
                          robot_topic)
from .extent import common_end, describe_gaps, expected_duration, recording_extent, sample_gaps
from .records import T_DIAG, T_ODOM, AnalysisError, TopicRecord, first_line, read_topics

OBSERVER_SKIP_S = 1.0       # observer errors are reported after the initial transient
CLOCK_JUMP_NS = 500_000_000

# ------------------------------------------------------------------------------------------ data types

@dataclass
class Series:
    """A recorded signal at its own sample times: t [s, relative to the start] and named value arrays."""
    t: np.ndarray
    values: Dict[str, np.ndarray]
    topic: str = ''

    def __getitem__(self, key: str) -> np.ndarray:
        return self.values[key]

    def __len__(self) -> int:
        return int(self.t.size)


@dataclass
class RunData:
    path: str
    task: str                                  # formation | stabilization | tracking
    feedback: str                              # state | output
    observer_type: Optional[str]               # extended | parent_velocity (output feedback) or None
    controller: str
    scenario: Any                              # nmr_formation.scenario.Scenario or None
    info: dict                                 # /formation/scenario JSON without the YAML text
    start_ns: int                              # t = 0
    start_source: str                          # '/formation/start' | 'first odom message'
    duration: Optional[float]
    robots: List[str]                          # leader (or the single robot) first
    leader: str
    parents: Dict[str, str]                    # controlled robot -> parent (summary.json's 'parent')
    geometries: Dict[str, Geometry]
    t: np.ndarray                              # common grid [s]
    columns: Dict[str, np.ndarray]             # sim.simulate's column names, on the grid
    recorded: Dict[str, Series]                # '<r>.odom', '<r>.cmd_vel', '<f>.error', '<f>.sliding', ...
    observer_errors: Dict[str, dict]           # follower -> estimation error statistics
    diagnostics: List[dict]                    # one entry per DiagnosticStatus received
    rates: Dict[str, dict]                     # topic -> {type, count, span_s, rate_hz}
    latencies: Dict[str, dict]                 # topic -> {count, median_ms, p95_ms, max_ms, mean_ms}
    complete: bool                             # the MCAP file ends with its footer/magic
    notes: List[str] = field(default_factory=list)
    refused: Dict[str, int] = field(default_factory=dict)   # odom topic -> samples refused as jumps
    recording: dict = field(default_factory=dict)   # summary.json's `recording`: see recording_extent()

    @property
    def followers(self) -> List[str]:
        return list(self.parents)

    @property
    def name(self) -> str:
        return os.path.basename(os.path.normpath(self.path))


# -------------------------------------------------------------------------------------- reconstruction

def _scenario_from(tp: Optional[TopicRecord], path: str, notes: List[str]):
    """(Scenario or None, info dict) from the last /formation/scenario message."""
    if tp is None or not tp.rows:
        notes.append('no /formation/scenario in the bag: digraph inferred from the topics')
        return None, {}
    from ..scenario import ScenarioError, parse_scenario
    try:
        info = json.loads(tp.rows[-1])
        if not isinstance(info, dict):
            raise ValueError('not a JSON object')
        raw = yaml.safe_load(info.get('scenario_yaml', ''))
        scn = parse_scenario(raw, info.get('scenario_path') or path)
        scn = scn.with_overrides(feedback=info.get('feedback'), duration=info.get('duration'),
                                 observer=info.get('observer_type'))
    except (ValueError, TypeError, yaml.YAMLError, ScenarioError) as err:
        notes.append(f'/formation/scenario unusable ({first_line(err)}): digraph inferred from the topics')
        return None, {}
    return scn, {k: v for k, v in info.items() if k != 'scenario_yaml'}


def _stamped(tp: TopicRecord) -> bool:
    """Whether a topic's messages carry header stamps."""
    return bool(tp.stamp) and tp.stamp[0] is not None


def _times(tp: TopicRecord, clock_shift: int) -> np.ndarray:
    """Sample times [ns] of a topic: header stamps, or log times moved into the stamp clock."""
    if _stamped(tp):
        return np.array(tp.stamp, dtype=np.int64)
    return np.array(tp.log, dtype=np.int64) - clock_shift


def _series(tp: Optional[TopicRecord], names: Sequence[str], start_ns: int, clock_shift: int,
            topic: str) -> Optional[Series]:
    if tp is None or not tp.rows:
        return None
    t = (_times(tp, clock_shift) - start_ns) / 1e9
    data = np.array(tp.rows, dtype=float).reshape(len(tp.rows), -1)
    order = np.argsort(t, kind='stable')
    return Series(t[order], {n: data[order, i] for i, n in enumerate(names)}, topic)


def _refuse_jumps(topics: Dict[str, TopicRecord], odom_topics: Dict[str, str], scn, notes: List[str]) -> Dict[str, int]:
    """Drop the odometry samples that the nodes' jump check refuses (`core.plausibility`, the same bounds:
    the scenario's limits, slip and noise), in the order the recorder received them: a forged publisher's
    samples on a robot's odom are not that robot.  topic -> samples dropped (also in the notes)."""
    from ..core.plausibility import refused_samples, scenario_bounds
    if scn is None or not scenario_bounds(scn).active:
        return {}
    bounds, period = scenario_bounds(scn), 1.0 / min(scn.simulation.publish_rate, scn.control_rate)
    out = {}
    for topic in odom_topics.values():
        tp = topics[topic]
        bad = refused_samples([row[:3] for row in tp.rows], [s * 1e-9 for s in tp.stamp],
                              [t * 1e-9 for t in tp.log], bounds, scn.watchdog.parent_timeout, period)
        if any(bad):
            keep = [not b for b in bad]
            tp.rows, tp.stamp, tp.log = ([v for v, k in zip(col, keep) if k] for col in (tp.rows, tp.stamp, tp.log))
            out[topic] = sum(bad)
            notes.append(f'{topic}: {out[topic]} samples refused, farther from the last accepted one than the '
                         'robot can move (a forged or foreign publisher?); analysed without them')
    return out


def _interp(t_grid, t, y):
    """Linear interpolation; the end values held up to 5 steps beyond the samples' span, NaN further out."""
    if t.size == 0:
        return np.full(t_grid.shape, np.nan)
    if t.size == 1:
        return np.where(np.abs(t_grid - t[0]) < 1e-6, y[0], np.nan)
    out = np.interp(t_grid, t, y)
    step = float(np.median(np.diff(t)))
    out[(t_grid < t[0] - 5 * step) | (t_grid > t[-1] + 5 * step)] = np.nan
    return out


def _hold(t_grid, t, y):
    """Zero-order hold (the last sample at or before each grid time; the first one before it)."""
    idx = np.searchsorted(t, t_grid + 1e-9, side='right') - 1
    return y[np.clip(idx, 0, t.size - 1)]


def _pose_series(pose: Series) -> Series:
    """A Pose2D series shaped like an odom series (zero twist) for _robot_columns."""
    zeros = np.zeros(len(pose))
    return Series(pose.t, {'x': pose['x'], 'y': pose['y'], 'theta': pose['theta'], 'v': zeros, 'w': zeros},
                  pose.topic)


def _robot_columns(odom: Series, t_grid: np.ndarray) -> Dict[str, np.ndarray]:
    t = odom.t
    keep = np.concatenate([[True], np.diff(t) > 0])       # drop repeated stamps
    t = t[keep]
    theta = np.unwrap(odom['theta'][keep])
    x = np.interp(t_grid, t, odom['x'][keep])
    y = np.interp(t_grid, t, odom['y'][keep])
    th = np.interp(t_grid, t, theta)
    return {'x': x, 'y': y, 'theta_unwrapped': th, 'theta': wrap(th),
            'v': _hold(t_grid, t, odom['v'][keep]), 'w': _hold(t_grid, t, odom['w'][keep])}


def _errors(own: Dict[str, np.ndarray], parent: Dict[str, np.ndarray], geom: Geometry):
    n = own['x'].size
    e = np.empty((n, 3))
    for k in range(n):
        e[k] = offset_point_error((own['x'][k], own['y'][k], own['theta_unwrapped'][k]),
                                  (parent['x'][k], parent['y'][k], parent['theta_unwrapped'][k]), geom)
    return e


def _stats_after(t, err, skip: float = OBSERVER_SKIP_S) -> dict:
    err = np.abs(np.asarray(err, dtype=float))
    mask = (t >= skip) & np.isfinite(err)
    if not mask.any():
        return {'max_after_1s': math.nan, 'rms_after_1s': math.nan, 'max': float(np.nanmax(err))
                if np.isfinite(err).any() else math.nan, 'samples': 0}
    return {'max_after_1s': float(np.max(err[mask])), 'rms_after_1s': float(np.sqrt(np.mean(err[mask] ** 2))),
            'max': float(np.nanmax(err)), 'samples': int(mask.sum())}


def _observer_error(kind: str, est: Series, own_odom: Series, parent_odom: Series, geom: Geometry) -> dict:
    """Estimation error of one follower's observer against the recorded ground truth."""
    t = est.t
    p_t, p_keep = parent_odom.t, np.concatenate([[True], np.diff(parent_odom.t) > 0])
    pt = p_t[p_keep]
    v_p = _hold(t, pt, parent_odom['v'][p_keep])
    w_p = _hold(t, pt, parent_odom['w'][p_keep])
    if kind == 'parent_velocity':
        ev = est['a'] - v_p
        ew = est['b'] - w_p
        return {'type': kind, 'v': _stats_after(t, ev), 'w': _stats_after(t, ew)}
    own = _robot_columns(own_odom, t)
    par = _robot_columns(parent_odom, t)
    e = _errors(own, par, geom)
    F = np.array([parent_term(v, w, eth, geom) for v, w, eth in zip(v_p, w_p, e[:, 2])]).reshape(-1, 2)
    diff = np.hypot(est['a'] - F[:, 0], est['b'] - F[:, 1])
    return {'type': kind, 'sigma': _stats_after(t, diff)}


def load_run(bag_path) -> RunData:
    """Read a recording of this stack into a RunData (raises AnalysisError)."""
    path = os.fspath(bag_path)
    notes: List[str] = []
    try:
        where = locate_bag(path)
    except BagError as err:
        raise AnalysisError(first_line(err)) from None
    topics, status = read_topics(path, notes)
    complete = status.footer
    notes.extend(status.problems)
    if status.problems:
        notes.append(f'analysed the {status.messages} complete messages the file holds')

    odom_topics = {t.split('/')[1]: t for t, tp in topics.items()
                   if tp.type == T_ODOM and len(t.split('/')) == 3 and t.endswith('/' + ODOM) and tp.rows}
    if not odom_topics:
        shown = ', '.join(sorted(topics)[:5]) + (' ...' if len(topics) > 5 else '')
        raise AnalysisError(f'{path}: no /<robot>/odom topics of nmr_formation in this bag (topics: {shown})')

    # clock domains: log times are wall clock; stamps are node clock (sim time under use_sim_time)
    lat_all = np.concatenate([np.array(topics[t].latency_ns, dtype=np.int64) for t in odom_topics.values()])
    clock_shift = int(np.median(lat_all)) if lat_all.size else 0
    if abs(clock_shift) > CLOCK_JUMP_NS:
        notes.append(f'header stamps and log times differ by {clock_shift / 1e9:.3f} s (sim time?): '
                     'unstamped topics were moved into the stamp clock')
    else:
        clock_shift = 0

    scn, info = _scenario_from(topics.get('/formation/scenario'), path, notes)
    refused = _refuse_jumps(topics, odom_topics, scn, notes)
    start_tp = topics.get('/formation/start')
    if start_tp is not None and start_tp.rows:
        start_ns, start_source = int(start_tp.rows[0][0]), '/formation/start'
    else:
        start_ns = min(int(min(s for s in topics[t].stamp)) for t in odom_topics.values())
        start_source = 'first odom message'
        notes.append('no /formation/start in the bag: t = 0 at the first odom stamp')

    # -- who is who
    if scn is not None:
        task, feedback, controller = scn.task, scn.feedback, scn.controller.type
        observer_type = scn.observer.type if feedback == 'output' else None
        duration = scn.duration
        robots = [r.name for r in scn.robots]
        parents_all = {r.name: r.parent for r in scn.robots if r.parent is not None}
        geometries = {r.name: r.geometry for r in scn.robots if r.geometry is not None}
        missing = [r for r in robots if r not in odom_topics]
        if robots[0] in missing:
            raise AnalysisError(f'{path}: the bag has no /{robots[0]}/odom (the leader of its scenario)')
        if missing:
            notes.append(f'no odom recorded for {", ".join(missing)}: left out (with their descendants)')
        present = {robots[0]}
        for r in robots[1:]:                         # parents come first in scn.robots
            if r in odom_topics and parents_all.get(r) in present:
                present.add(r)
        robots = [r for r in robots if r in present]
        parents = {r: parents_all[r] for r in robots if r in parents_all}
        if task == 'stabilization':
            parents = {robots[0]: 'origin'}
        elif task == 'tracking':
            parents = {robots[0]: 'reference'}
        duration = float(info['duration']) if isinstance(info.get('duration'), (int, float)) else duration
    else:
        controller = 'unknown'
        duration = None
        with_error = sorted(r for r in odom_topics if robot_topic(r, FORMATION_ERROR) in topics)
        if with_error:
            task = 'formation'
            leaders = [r for r in sorted(odom_topics) if r not in with_error]
            if not leaders:
                raise AnalysisError(f'{path}: cannot tell the leader (every robot has formation/error) and '
                                    'there is no /formation/scenario')
            robots = leaders[:1] + with_error
            parents = {r: '?' for r in with_error}
        else:
            single = [r for r in sorted(odom_topics)
                      if robot_topic(r, STABILIZER_ERROR) in topics or robot_topic(r, TRACKING_ERROR) in topics]
            if not single:
                raise AnalysisError(f'{path}: no /formation/scenario and no formation/error topics: cannot '
                                    'tell the formation')
            r = single[0]
            task = 'tracking' if robot_topic(r, TRACKING_ERROR) in topics else 'stabilization'
            robots = [r]
            parents = {r: 'reference' if task == 'tracking' else 'origin'}
        geometries = {}
        observer = any(t.endswith('/' + OBSERVER_PARENT_VELOCITY) or t.endswith('/' + OBSERVER_DISTURBANCE)
                       for t in topics)
        feedback = 'output' if observer else 'state'
        observer_type = None
        if observer:
            observer_type = ('parent_velocity' if any(t.endswith('/' + OBSERVER_PARENT_VELOCITY) for t in topics)
                             else 'extended')
    leader = robots[0]

    # -- recorded series
    def series(topic, names):
        return _series(topics.get(topic), names, start_ns, clock_shift, topic)

    recorded: Dict[str, Series] = {}
    for r in robots:
        recorded[f'{r}.odom'] = series(robot_topic(r, ODOM), ('x', 'y', 'theta', 'v', 'w'))
        for key, topic, names in ((f'{r}.pose', robot_topic(r, POSE), ('x', 'y', 'theta')),
                                  (f'{r}.cmd_vel', robot_topic(r, CMD_VEL), ('v', 'w')),
                                  (f'{r}.reference', robot_topic(r, REFERENCE), ('v', 'w')),
                                  (f'{r}.error', robot_topic(r, FORMATION_ERROR), ('x', 'y', 'z')),
                                  (f'{r}.sliding', robot_topic(r, FORMATION_SLIDING), ('x', 'y', 'z')),
                                  (f'{r}.parent_velocity', robot_topic(r, OBSERVER_PARENT_VELOCITY), ('a', 'b')),
                                  (f'{r}.disturbance', robot_topic(r, OBSERVER_DISTURBANCE), ('a', 'b', 'c')),
                                  (f'{r}.stabilizer_error', robot_topic(r, STABILIZER_ERROR), ('x', 'y', 'z')),
                                  (f'{r}.tracking_error', robot_topic(r, TRACKING_ERROR), ('x', 'y', 'z')),
                                  (f'{r}.tracking_sliding', robot_topic(r, TRACKING_SLIDING), ('x', 'y', 'z')),
                                  (f'{r}.reference_pose', robot_topic(r, REFERENCE_POSE), ('x', 'y', 'theta'))):
            s = series(topic, names)
            if s is not None:
                recorded[key] = s

    # -- the common grid: the leader's odom stamps within [0, duration]
    lead = recorded[f'{leader}.odom']
    step = float(np.median(np.diff(lead.t))) if len(lead) > 1 else 0.0
    tol = 0.25 * step
    mask = lead.t >= -tol
    if duration is not None:
        mask &= lead.t <= duration + tol
    t_grid = np.unique(lead.t[mask])
    cut = not status.footer or status.lost_data
    if cut and t_grid.size:
        # A cut file lost everything logged after some instant, for every robot: end the grid where every
        # robot that was publishing towards the end still has odom (a robot silent for more than
        # STOPPED_S before the leader's last sample stopped publishing; it is not the cut's).
        t_grid = t_grid[t_grid <= common_end([recorded[f'{r}.odom'].t[-1] for r in robots]) + tol]
    expected, source, run_json = expected_duration(where, info, duration, notes)
    if t_grid.size < 2:
        ends = f'the data end at t = {lead.t[-1]:.3f} s' if len(lead) else 'no odom sample'
        raise AnalysisError(f'{path}: fewer than two /{leader}/odom samples after the start ({ends}'
                            + (f' of the {expected:g} s run' if expected is not None else '') + '): nothing to analyse'
                            + ('' if status.intact else ' (' + status.problems[0].split(':')[0] + ')'))
    recording = recording_extent(status, float(t_grid[-1]), expected, source, step,
                                 stop_reason=(run_json or {}).get('stop_reason'))
    if info.get('clock') == 'lockstep':           # one message per sample on every stamped topic
        whole = (not recording['truncated'] and recording['file_intact']
                 and recording['run_stop_reason'] in (None, 'duration'))
        recording['samples_missing'] = sample_gaps(
            [s for s in recorded.values() if _stamped(topics[s.topic])], step,
            last_k=int(round(t_grid[-1] / step)) if whole else None)
        if recording['samples_missing']:
            notes.append(describe_gaps(recording))
    columns: Dict[str, np.ndarray] = {'t': t_grid}
    per_robot = {}
    for r in robots:
        cols = _robot_columns(recorded[f'{r}.odom'], t_grid)
        per_robot[r] = cols
        for q in ('x', 'y', 'theta', 'v', 'w'):
            columns[f'{r}.{q}'] = cols[q]

    observer_errors: Dict[str, dict] = {}
    for f in parents:
        err = None
        if task == 'formation' and f in geometries:
            err = _errors(per_robot[f], per_robot[parents[f]], geometries[f])
        else:
            src = {'formation': 'error', 'tracking': 'tracking_error'}.get(task)
            if task == 'stabilization':
                pr = per_robot[f]
                err = np.column_stack([pr['x'], pr['y'], pr['theta']])
            elif task == 'tracking' and f'{f}.{src}' not in recorded and f'{f}.reference_pose' in recorded:
                from ..core.tracking import tracking_error
                ref = _robot_columns(_pose_series(recorded[f'{f}.reference_pose']), t_grid)
                pr = per_robot[f]
                err = np.array([tracking_error((pr['x'][k], pr['y'][k], pr['theta_unwrapped'][k]),
                                               (ref['x'][k], ref['y'][k], ref['theta_unwrapped'][k]))
                                for k in range(t_grid.size)]).reshape(-1, 3)
            elif src and f'{f}.{src}' in recorded:
                s = recorded[f'{f}.{src}']
                err = np.column_stack([_interp(t_grid, s.t, s[k]) for k in ('x', 'y', 'z')])
                if task == 'formation':
                    notes.append(f'{f}: error taken from the recorded {s.topic} (no geometry to recompute it)')
            else:
                err = np.full((t_grid.size, 3), np.nan)
                notes.append(f'{f}: no error available')
        for i, q in enumerate(('e_x', 'e_y', 'e_theta')):
            columns[f'{f}.{q}'] = err[:, i]
        sl = recorded.get(f'{f}.sliding') or recorded.get(f'{f}.tracking_sliding')
        for q, k in (('s_x', 'x'), ('s_y', 'y')):
            columns[f'{f}.{q}'] = _interp(t_grid, sl.t, sl[k]) if sl is not None else np.full(t_grid.size, np.nan)
        if f'{f}.disturbance' in recorded:
            s = recorded[f'{f}.disturbance']
            columns[f'{f}.sigma_x'] = _interp(t_grid, s.t, s['a'])
            columns[f'{f}.sigma_y'] = _interp(t_grid, s.t, s['b'])
            if f in geometries:
                observer_errors[f] = _observer_error('extended', s, recorded[f'{f}.odom'],
                                                     recorded[f'{parents[f]}.odom'], geometries[f])
        if f'{f}.parent_velocity' in recorded:
            s = recorded[f'{f}.parent_velocity']
            columns[f'{f}.v_parent_hat'] = _interp(t_grid, s.t, s['a'])
            columns[f'{f}.w_parent_hat'] = _interp(t_grid, s.t, s['b'])
            if parents[f] in per_robot:
                observer_errors[f] = _observer_error('parent_velocity', s, recorded[f'{f}.odom'],
                                                     recorded[f'{parents[f]}.odom'], geometries.get(f))
    if task == 'tracking' and f'{leader}.reference_pose' in recorded:
        s = recorded[f'{leader}.reference_pose']
        for q in ('x', 'y', 'theta'):
            columns[f'reference.{q}'] = _interp(t_grid, s.t, s[q])

    # -- diagnostics, rates, latencies
    diagnostics = []
    dtp = topics.get('/diagnostics')
    if dtp is not None and dtp.type == T_DIAG:
        for stamp, statuses in zip(dtp.stamp, dtp.rows):
            for st in statuses:
                diagnostics.append(dict(st, t=(stamp - start_ns) / 1e9))
    rates, latencies = {}, {}
    for topic, tp in sorted(topics.items()):
        span = (tp.last_log - tp.first_log) / 1e9 if tp.count > 1 else 0.0
        rates[topic] = {'type': tp.type, 'count': tp.count, 'span_s': span,
                        'rate_hz': (tp.count - 1) / span if span > 0 else math.nan}
        if tp.latency_ns:
            lat = np.array(tp.latency_ns, dtype=float) / 1e6
            latencies[topic] = {'count': int(lat.size), 'median_ms': float(np.median(lat)),
                                'p95_ms': float(np.percentile(lat, 95)), 'max_ms': float(np.max(lat)),
                                'mean_ms': float(np.mean(lat))}
    return RunData(path=path, task=task, feedback=feedback, observer_type=observer_type, controller=controller,
                   scenario=scn, info=info, start_ns=start_ns, start_source=start_source, duration=duration,
                   robots=robots, leader=leader, parents=parents, geometries=geometries, t=t_grid,
                   columns=columns, recorded=recorded, observer_errors=observer_errors,
                   diagnostics=diagnostics, rates=rates, latencies=latencies, complete=complete, notes=notes,
                   refused=refused, recording=recording)


def watchdog_stops(run: RunData) -> Dict[str, tuple]:
    """Node -> (its robot, the first instant [s after the start] at which it reported a watchdog stop in
    /diagnostics): `core.watchdog.STOP_STATES`, a controller or observer on a stale input, a sim without a
    command."""
    stops: Dict[str, tuple] = {}
    for d in run.diagnostics:
        if d['t'] >= 0 and d['values'].get('state') in STOP_STATES:
            stops.setdefault(d['name'], (d['hardware_id'], d['t']))
    return stops
