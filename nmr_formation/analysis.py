"""Post-run analysis of a recording: time series, summary.json, paper figures and a report.

`load_run(bag)` reads any rosbag2 MCAP bag of this stack (written by the recorder or `ros2 bag record -s mcap`),
given as its bag directory or as its .mcap file, through `nmr_formation.bag.read_bag` (CDR bytes deserialized
by rclpy) and rebuilds the run:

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

`summary_from_bag` gives summary.json as `nmr-formation sim` writes it (`core.metrics.build_summary` on the
recorded poses) plus `recording`: how much of the run the bag holds (`recording_extent`); `analyze` adds the
claims and writes the figures (matplotlib, Agg), report.md and a self-contained report.html.

A truncated recording (a cut file: no footer, a chunk lost, zeros, metadata.yaml listing more than the file
holds; or a run stopped early) is a result, not an error: `recording` says up to which instant data exist and
how much of the expected duration (/formation/scenario's, else run.json's) is missing, and a claim the data
cannot decide is NOT JUDGED (docs/interfaces.md, "Truncated recordings").  Anything unreadable, or a bag with
nothing after the start, raises `AnalysisError` with a one-line message.
"""
from __future__ import annotations

import base64
import html
import json
import math
import os
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Sequence

import numpy as np
import yaml

from .bag import BagError, BagStatus, load_message_class, locate_bag, open_bag
from .core.formation import Geometry, offset_point_error, parent_term
from .core.kinematics import wrap
from .core.metrics import SETTLE_ABS, SETTLE_REL, build_summary

CLAIM_SF = 'SF errors converge < 2 s'
CLAIM_OF = 'OF errors converge < 1.2 s'
CLAIM_RECOVERS = 'OF recovers SF'
SF_LIMIT_S = 2.0
OF_LIMIT_S = 1.2
RECOVER_REL = 0.20          # OF settle_1cm within 20 % of SF ...
RECOVER_ABS_S = 0.20        # ... or within 0.2 s, whichever is larger
OBSERVER_SKIP_S = 1.0       # observer errors are reported after the initial transient
CLOCK_JUMP_NS = 500_000_000
STOPPED_S = 1.0             # a robot whose odom ends this long before the leader's had stopped publishing
RUN_JSON = 'run.json'       # `nmr-formation run`'s record, beside the bag directory
NOT_JUDGED = 'NOT JUDGED'   # a claim the recording holds too little data for

T_ODOM = 'nav_msgs/msg/Odometry'
T_POSE2D = 'geometry_msgs/msg/Pose2D'
T_TWIST = 'geometry_msgs/msg/Twist'
T_TWIST_ST = 'geometry_msgs/msg/TwistStamped'
T_VEC = 'geometry_msgs/msg/Vector3Stamped'
T_STRING = 'std_msgs/msg/String'
T_HEADER = 'std_msgs/msg/Header'
T_DIAG = 'diagnostic_msgs/msg/DiagnosticArray'


class AnalysisError(Exception):
    """A recording cannot be analysed (or replayed); str() is one human-readable line."""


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


# ------------------------------------------------------------------------------------------- reading

def _ns(stamp) -> int:
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _yaw(q) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _x_odom(m):
    p, tw = m.pose.pose, m.twist.twist
    return _ns(m.header.stamp), (p.position.x, p.position.y, _yaw(p.orientation), tw.linear.x, tw.angular.z)


def _x_pose2d(m):
    return None, (m.x, m.y, m.theta)


def _x_twist(m):
    return None, (m.linear.x, m.angular.z)


def _x_twist_st(m):
    return _ns(m.header.stamp), (m.twist.linear.x, m.twist.angular.z)


def _x_vec(m):
    return _ns(m.header.stamp), (m.vector.x, m.vector.y, m.vector.z)


def _level(value) -> int:
    if isinstance(value, (bytes, bytearray)):
        return value[0] if value else 0
    return int(value)


def _x_diag(m):
    statuses = [{'name': s.name, 'hardware_id': s.hardware_id, 'level': _level(s.level), 'message': s.message,
                 'values': {kv.key: kv.value for kv in s.values}} for s in m.status]
    return _ns(m.header.stamp), statuses


def _x_string(m):
    return None, m.data


def _x_header(m):
    return None, (_ns(m.stamp), m.frame_id)


EXTRACTORS = {T_ODOM: _x_odom, T_POSE2D: _x_pose2d, T_TWIST: _x_twist, T_TWIST_ST: _x_twist_st,
              T_VEC: _x_vec, T_DIAG: _x_diag, T_STRING: _x_string, T_HEADER: _x_header}


class _Topic:
    """What one pass over the bag collected for a topic."""

    def __init__(self, type_name: str):
        self.type = type_name
        self.count = 0
        self.first_log: Optional[int] = None
        self.last_log: Optional[int] = None
        self.log: List[int] = []           # log time of each extracted row
        self.stamp: List[Optional[int]] = []
        self.rows: List[Any] = []
        self.latency_ns: List[int] = []


def _short(err: Exception) -> str:
    return str(err).splitlines()[0] if str(err) else type(err).__name__


def _read_topics(path: str, notes: List[str]):
    """One pass over the bag: deserialize what the analysis uses (and every stamped type, for latency).
    Returns ({topic: _Topic}, the bag's BagStatus)."""
    from rclpy.serialization import deserialize_message
    topics: Dict[str, _Topic] = {}
    classes: Dict[str, Any] = {}
    wanted: Dict[str, bool] = {}

    def plan(topic: str, type_name: str) -> bool:
        """Load the class; deserialize when there is an extractor or a header (latency)."""
        if type_name not in classes:
            try:
                classes[type_name] = load_message_class(type_name)
            except BagError:
                classes[type_name] = None
                notes.append(f'message type {type_name} is not installed: {topic} only counted')
        cls = classes[type_name]
        if cls is None:
            return False
        if type_name == T_POSE2D:               # measured poses: odom has the ground truth
            return topic.endswith('/reference/pose')
        if type_name in EXTRACTORS:
            return True
        try:
            return 'header' in cls.get_fields_and_field_types()
        except Exception:  # noqa: BLE001 - a generated class without the usual API
            return False

    try:
        bag = open_bag(path)
        for m in bag.messages(raw=True):
            tp = topics.get(m.topic)
            if tp is None:
                tp = topics[m.topic] = _Topic(m.type_name)
                wanted[m.topic] = plan(m.topic, m.type_name)
            tp.count += 1
            tp.first_log = m.log_time_ns if tp.first_log is None else tp.first_log
            tp.last_log = m.log_time_ns
            if not wanted[m.topic]:
                continue
            try:
                msg = deserialize_message(m.msg, classes[m.type_name])
            except Exception as err:  # noqa: BLE001 - rclpy raises several types
                raise AnalysisError(f'{path}: cannot deserialize a {m.type_name} message on {m.topic} '
                                    f'({_short(err)})') from None
            extract = EXTRACTORS.get(m.type_name)
            if extract is not None:
                stamp, row = extract(msg)
            else:
                stamp, row = _ns(msg.header.stamp), None
            if stamp is not None:
                tp.latency_ns.append(m.log_time_ns - stamp)
            if extract is not None:
                tp.log.append(m.log_time_ns)
                tp.stamp.append(stamp)
                tp.rows.append(row)
    except BagError as err:
        raise AnalysisError(_short(err)) from None
    except (OSError, ValueError, struct.error, EOFError) as err:
        raise AnalysisError(f'{path}: cannot read the bag ({_short(err)})') from None
    if not topics:
        cut = '' if bag.status.intact else ': ' + '; '.join(bag.status.problems)
        raise AnalysisError(f'{path}: no messages in the bag (empty, or truncated before the first complete '
                            f'chunk){cut}')
    return topics, bag.status


# -------------------------------------------------------------------------------------- reconstruction

def _scenario_from(tp: Optional[_Topic], path: str, notes: List[str]):
    """(Scenario or None, info dict) from the last /formation/scenario message."""
    if tp is None or not tp.rows:
        notes.append('no /formation/scenario in the bag: digraph inferred from the topics')
        return None, {}
    from .scenario import ScenarioError, parse_scenario
    try:
        info = json.loads(tp.rows[-1])
        if not isinstance(info, dict):
            raise ValueError('not a JSON object')
        raw = yaml.safe_load(info.get('scenario_yaml', ''))
        scn = parse_scenario(raw, info.get('scenario_path') or path)
        scn = scn.with_overrides(feedback=info.get('feedback'), duration=info.get('duration'),
                                 observer=info.get('observer_type'))
    except (ValueError, TypeError, yaml.YAMLError, ScenarioError) as err:
        notes.append(f'/formation/scenario unusable ({_short(err)}): digraph inferred from the topics')
        return None, {}
    return scn, {k: v for k, v in info.items() if k != 'scenario_yaml'}


def _times(tp: _Topic, clock_shift: int) -> np.ndarray:
    """Sample times [ns] of a topic: header stamps, or log times moved into the stamp clock."""
    if tp.stamp and tp.stamp[0] is not None:
        return np.array(tp.stamp, dtype=np.int64)
    return np.array(tp.log, dtype=np.int64) - clock_shift


def _series(tp: Optional[_Topic], names: Sequence[str], start_ns: int, clock_shift: int,
            topic: str) -> Optional[Series]:
    if tp is None or not tp.rows:
        return None
    t = (_times(tp, clock_shift) - start_ns) / 1e9
    data = np.array(tp.rows, dtype=float).reshape(len(tp.rows), -1)
    order = np.argsort(t, kind='stable')
    return Series(t[order], {n: data[order, i] for i, n in enumerate(names)}, topic)


def _refuse_jumps(topics: Dict[str, _Topic], odom_topics: Dict[str, str], scn, notes: List[str]) -> Dict[str, int]:
    """Drop the odometry samples that the nodes' jump check refuses (`core.plausibility`, the same bounds:
    the scenario's limits, slip and noise), in the order the recorder received them: a forged publisher's
    samples on a robot's odom are not that robot.  topic -> samples dropped (also in the notes)."""
    from .core.plausibility import refused_samples, scenario_bounds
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


def _run_json(where) -> Optional[dict]:
    """The run.json of `nmr-formation run` beside the bag directory (beside a bare .mcap file), if it
    describes this bag."""
    if where.directory is not None:
        bag_dir = where.directory
        path = os.path.join(os.path.dirname(os.path.abspath(bag_dir)), RUN_JSON)
    else:
        bag_dir = os.path.dirname(os.path.abspath(where.file))
        path = os.path.join(bag_dir, RUN_JSON)
    try:
        with open(path, encoding='utf-8') as fh:
            data = json.load(fh)
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or not isinstance(data.get('bag'), str):
        return None
    mine = {os.path.realpath(p) for p in (bag_dir, where.file)}
    return data if os.path.realpath(data['bag']) in mine else None


def _expected_duration(where, info: dict, duration: Optional[float], notes: List[str]):
    """(expected duration [s] or None, where it comes from, run.json or None): the recorded
    /formation/scenario's duration, else run.json's (a disagreement is noted)."""
    run_json = _run_json(where)
    from_json = run_json.get('duration') if run_json else None
    from_json = float(from_json) if isinstance(from_json, (int, float)) and not isinstance(from_json, bool) \
        and math.isfinite(from_json) and from_json > 0 else None
    if duration is not None:
        if from_json is not None and abs(from_json - duration) > 1e-9:
            notes.append(f'{RUN_JSON} gives the duration {from_json:g} s, /formation/scenario {duration:g} s: '
                         'the recorded one is used')
        return float(duration), '/formation/scenario', run_json
    if from_json is not None:
        return from_json, RUN_JSON, run_json
    return None, None, run_json


def recording_extent(status: BagStatus, data_until_s: float, expected_s: Optional[float],
                     source: Optional[str], step: float, stop_reason: Optional[str] = None) -> dict:
    """summary.json's `recording`: how much of the run the bag holds.

    `data_until_s` is the last scenario instant (t = 0 at the start) with data of every robot, `expected_s`
    the run's duration (from `source`: /formation/scenario or run.json; None when unknown).  `truncated`:
    the data end more than two samples before the duration, or, the duration unknown, the file was cut
    (no footer, or data known to be lost).  `file_intact`: the file is as a closed recording leaves it;
    `problems` says what is not.
    """
    missing = None if expected_s is None else max(0.0, expected_s - data_until_s)
    file_cut = not status.footer or status.lost_data
    if missing is not None:
        truncated = missing > 2 * step
    else:
        truncated = file_cut
    if not truncated:
        cause = None
    elif status.unread > 0:
        cause = (f'the file was cut: readable up to byte {status.readable} of {status.size}'
                 + ('' if status.footer else ', no MCAP footer'))
    elif not status.footer:
        cause = 'the file was cut (no MCAP footer)'
    elif file_cut:
        cause = 'the file holds fewer messages than its metadata.yaml lists'
    elif stop_reason and stop_reason != 'duration':
        cause = f'the run stopped early ({stop_reason})'
    else:
        cause = 'the data end before the run\'s duration'
    return {'truncated': bool(truncated), 'data_until_s': data_until_s, 'expected_duration_s': expected_s,
            'duration_source': source, 'missing_s': missing,
            'missing_fraction': (missing / expected_s if missing is not None and expected_s > 0 else None),
            'cause': cause, 'file_intact': status.intact, 'footer': status.footer, 'messages': status.messages,
            'file_bytes': status.size, 'readable_bytes': status.readable,
            'metadata_yaml': ('none (a bare .mcap file)' if status.directory is None and status.metadata is None
                              else 'missing' if status.metadata is None
                              else 'disagrees' if status.listed != status.messages else 'agrees'),
            'run_stop_reason': stop_reason, 'problems': list(status.problems)}


def common_end(ends: Sequence[float]) -> float:
    """The last instant with data of every robot in a cut recording, from each robot's last odom time: the
    earliest of them, leaving out robots silent for more than STOPPED_S before the last one (they had stopped
    publishing; the cut is not theirs)."""
    latest = max(ends)
    return min(e for e in ends if e >= latest - STOPPED_S)


def bag_extent(bag, notes: Optional[List[str]] = None) -> dict:
    """`recording_extent` of an opened bag (`nmr_formation.bag.open_bag`) from its /formation/scenario,
    /formation/start and the last /<robot>/odom stamps alone (what `replay` needs; `load_run` computes the
    same from all the data)."""
    from rclpy.serialization import deserialize_message
    notes = [] if notes is None else notes
    info = bag.info()
    odom = [t for t, m in info.items() if m['type'] == T_ODOM and t.count('/') == 2 and t.endswith('/odom')
            and m['count'] > 0]
    wanted = [t for t in ('/formation/scenario', '/formation/start') if t in info] + odom
    scenario = start = None
    first: Dict[str, int] = {}
    last: Dict[str, bytes] = {}
    for m in bag.messages(topics=wanted, raw=True):
        if m.topic == '/formation/scenario':
            scenario = m.msg
        elif m.topic == '/formation/start':
            start = start if start is not None else m.msg
        else:
            first.setdefault(m.topic, m.msg)
            last[m.topic] = m.msg
    stamps = {}
    try:
        cls = load_message_class(T_ODOM)
        for t in last:
            stamps[t] = (_ns(deserialize_message(first[t], cls).header.stamp),
                         _ns(deserialize_message(last[t], cls).header.stamp))
        start_ns = (_ns(deserialize_message(start, load_message_class(T_HEADER)).stamp) if start is not None
                    else min(a for a, _ in stamps.values()) if stamps else None)
    except Exception as err:  # noqa: BLE001 - rclpy raises several types
        raise AnalysisError(f'{bag.location.file}: cannot deserialize a message ({_short(err)})') from None
    duration = None
    if scenario is not None:
        try:
            data = json.loads(deserialize_message(scenario, load_message_class(T_STRING)).data)
            value = data.get('duration') if isinstance(data, dict) else None
            if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                duration = float(value)
        except Exception:  # noqa: BLE001 - an unreadable scenario only costs the expected duration
            pass
    expected, source, run_json = _expected_duration(bag.location, {}, duration, notes)
    if start_ns is None:
        until, step = 0.0, 0.0
    else:
        until = common_end([(b - start_ns) / 1e9 for _, b in stamps.values()])   # s: common_end's unit
        counts = [(info[t]['count'], info[t]['last_ns'] - info[t]['first_ns']) for t in stamps]
        step = min((span / 1e9 / (n - 1) for n, span in counts if n > 1), default=0.0)
    if expected is not None:
        until = min(until, expected)
    return recording_extent(bag.status, until, expected, source, step,
                            stop_reason=(run_json or {}).get('stop_reason'))


def describe_extent(recording: dict) -> str:
    """One line on what a truncated recording holds ('' when it is not truncated)."""
    if not recording.get('truncated'):
        return ''
    until, expected = recording['data_until_s'], recording.get('expected_duration_s')
    if expected is None:
        held = f'data up to t = {until:.3f} s of a run of unknown duration (no /formation/scenario, no {RUN_JSON})'
    else:
        held = (f"data up to t = {until:.3f} s of the {expected:g} s run ({recording['missing_s']:.3f} s, "
                f"{100 * recording['missing_fraction']:.0f} % missing)")
    return f"TRUNCATED recording: {held}; {recording['cause']}"


def load_run(bag_path) -> RunData:
    """Read a recording of this stack into a RunData (raises AnalysisError)."""
    path = os.fspath(bag_path)
    notes: List[str] = []
    try:
        where = locate_bag(path)
    except BagError as err:
        raise AnalysisError(_short(err)) from None
    topics, status = _read_topics(path, notes)
    complete = status.footer
    notes.extend(status.problems)
    if status.problems:
        notes.append(f'analysed the {status.messages} complete messages the file holds')

    odom_topics = {t.split('/')[1]: t for t, tp in topics.items()
                   if tp.type == T_ODOM and len(t.split('/')) == 3 and t.endswith('/odom') and tp.rows}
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
        with_error = sorted(r for r in odom_topics if f'/{r}/formation/error' in topics)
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
                      if f'/{r}/stabilizer/error' in topics or f'/{r}/tracking/error' in topics]
            if not single:
                raise AnalysisError(f'{path}: no /formation/scenario and no formation/error topics: cannot '
                                    'tell the formation')
            r = single[0]
            task = 'tracking' if f'/{r}/tracking/error' in topics else 'stabilization'
            robots = [r]
            parents = {r: 'reference' if task == 'tracking' else 'origin'}
        geometries = {}
        observer = any(t.endswith('/observer/parent_velocity') or t.endswith('/observer/disturbance')
                       for t in topics)
        feedback = 'output' if observer else 'state'
        observer_type = None
        if observer:
            observer_type = ('parent_velocity' if any(t.endswith('/observer/parent_velocity') for t in topics)
                             else 'extended')
    leader = robots[0]

    # -- recorded series
    def series(topic, names):
        return _series(topics.get(topic), names, start_ns, clock_shift, topic)

    recorded: Dict[str, Series] = {}
    for r in robots:
        recorded[f'{r}.odom'] = series(f'/{r}/odom', ('x', 'y', 'theta', 'v', 'w'))
        for key, topic, names in ((f'{r}.pose', f'/{r}/pose', ('x', 'y', 'theta')),
                                  (f'{r}.cmd_vel', f'/{r}/cmd_vel', ('v', 'w')),
                                  (f'{r}.reference', f'/{r}/reference', ('v', 'w')),
                                  (f'{r}.error', f'/{r}/formation/error', ('x', 'y', 'z')),
                                  (f'{r}.sliding', f'/{r}/formation/sliding', ('x', 'y', 'z')),
                                  (f'{r}.parent_velocity', f'/{r}/observer/parent_velocity', ('a', 'b')),
                                  (f'{r}.disturbance', f'/{r}/observer/disturbance', ('a', 'b', 'c')),
                                  (f'{r}.stabilizer_error', f'/{r}/stabilizer/error', ('x', 'y', 'z')),
                                  (f'{r}.tracking_error', f'/{r}/tracking/error', ('x', 'y', 'z')),
                                  (f'{r}.tracking_sliding', f'/{r}/tracking/sliding', ('x', 'y', 'z')),
                                  (f'{r}.reference_pose', f'/{r}/reference/pose', ('x', 'y', 'theta'))):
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
    expected, source, run_json = _expected_duration(where, info, duration, notes)
    if t_grid.size < 2:
        ends = f'the data end at t = {lead.t[-1]:.3f} s' if len(lead) else 'no odom sample'
        raise AnalysisError(f'{path}: fewer than two /{leader}/odom samples after the start ({ends}'
                            + (f' of the {expected:g} s run' if expected is not None else '') + '): nothing to analyse'
                            + ('' if status.intact else ' (' + status.problems[0].split(':')[0] + ')'))
    recording = recording_extent(status, float(t_grid[-1]), expected, source, step,
                                 stop_reason=(run_json or {}).get('stop_reason'))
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
                from .core.tracking import tracking_error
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


# -------------------------------------------------------------------------------------------- summary

def summary_from_run(run: RunData) -> dict:
    """summary.json of `nmr-formation sim`, from the recorded poses."""
    summary = build_summary(run.feedback, run.parents, run.t, run.columns, task=run.task)
    summary['scenario'] = run.info.get('scenario_path') or run.path
    summary['recording'] = dict(run.recording)
    if run.refused:                                     # recorded odometry left out as jumps (_refuse_jumps)
        summary['refused_samples'] = dict(run.refused)
    if run.task == 'formation':
        summary['controller'] = run.controller
        summary['feasibility'] = run.scenario.feasibility() if run.scenario is not None else None
        if run.feedback == 'output':
            eps = run.scenario.observer.epsilon if run.scenario is not None else None
            summary['observer'] = {'type': run.observer_type, 'epsilon': eps}
    return summary


def summary_from_bag(bag_path) -> dict:
    return summary_from_run(load_run(bag_path))


# ---------------------------------------------------------------------------------------------- claims

def _max_settle(summary: dict):
    values = [r['settle_1cm_s'] for r in summary.get('followers', {}).values()]
    if not values:
        return None, None
    if any(v is None for v in values):
        worst = next(n for n, r in summary['followers'].items() if r['settle_1cm_s'] is None)
        return math.inf, worst
    worst = max(summary['followers'], key=lambda n: summary['followers'][n]['settle_1cm_s'])
    return summary['followers'][worst]['settle_1cm_s'], worst


def _fmt_s(x) -> str:
    if x is None:
        return 'n/a'
    return 'never' if x == math.inf else f'{x:.3f} s'


def _convergence_claim(claim: str, feedback: str, limit: float, runs) -> List[dict]:
    out = []
    for run, summary in runs:
        if run.task != 'formation' or run.feedback != feedback:
            continue
        value, worst = _max_settle(summary)
        met = value is not None and value < limit
        criterion = f'criterion: |e| <= 1 cm for the rest of the run, limit {limit:g} s'
        rec = run.recording
        if rec.get('truncated') and value is not None:
            # On data that end early a settle time is a lower bound of the whole run's: more data can only
            # show a later excursion above 1 cm.  So the data can prove NOT MET, never MET.
            until = rec['data_until_s']
            proven = value >= limit and (value != math.inf or until >= limit)
            if not proven:
                held = ('not settled by the end of the data' if value == math.inf
                        else f'max t1cm over followers = {_fmt_s(value)} ({worst}) on the data')
                out.append({'claim': claim, 'status': NOT_JUDGED, 'measured': value, 'run': run.name,
                            'detail': f'{run.name} holds data up to t = {until:.3f} s only ('
                                      + (f"{rec['missing_s']:.3f} s of the {rec['expected_duration_s']:g} s run "
                                         'missing' if rec.get('expected_duration_s') is not None
                                         else 'duration unknown')
                                      + f'): {held}, but whether |e| stays <= 1 cm for the rest of the run '
                                      f'needs the missing data; {criterion}'})
                continue
            shown = (f'{worst} is still above 1 cm at t = {until:.3f} s, where the data of {run.name} end '
                     '(truncated), after the limit' if value == math.inf else
                     f'max t1cm over followers >= {_fmt_s(value)} ({worst}) in {run.name}, shown by its data up '
                     f'to t = {until:.3f} s (truncated)')
            out.append({'claim': claim, 'status': 'NOT MET', 'measured': value, 'run': run.name,
                        'detail': f'{shown}; {criterion}'})
            continue
        out.append({'claim': claim, 'status': 'MET' if met else 'NOT MET', 'measured': value, 'run': run.name,
                    'detail': f'max t1cm over followers = {_fmt_s(value)} ({worst}) in {run.name}; {criterion}'})
    if not out:
        kind = 'state' if feedback == 'state' else 'output'
        out.append({'claim': claim, 'status': 'N/A', 'measured': None, 'run': None,
                    'detail': f'no {kind}-feedback formation bag given (add one with --compare)'})
    return out


def _recovers_claim(runs, comparing: bool) -> dict:
    base = {'claim': CLAIM_RECOVERS, 'measured': None, 'run': None}
    rule = (f"rule: every follower's OF t1cm within max({RECOVER_REL:.0%} of SF, {RECOVER_ABS_S:g} s) of its SF "
            "t1cm, and both final errors < 1 cm")
    if not comparing:
        return dict(base, status='N/A', detail='needs a state- and an output-feedback bag (analyze SF_BAG '
                                                '--compare OF_BAG); ' + rule)
    formation = [(r, s) for r, s in runs if r.task == 'formation']
    main = formation[0] if formation else None
    sf = next(((r, s) for r, s in formation if r.feedback == 'state'), None)
    of = next(((r, s) for r, s in formation if r.feedback == 'output'), None)
    if main is not None and main[0].feedback == 'output':
        of = main
    elif main is not None:
        sf = main
    if sf is None or of is None:
        return dict(base, status='N/A', detail='the bags compared are not one state- and one output-feedback '
                                                'formation run; ' + rule)
    cut = [r for r, _ in (sf, of) if r.recording.get('truncated')]
    if cut:
        held = ', '.join(f"{r.name} up to t = {r.recording['data_until_s']:.3f} s" for r in cut)
        return dict(base, status=NOT_JUDGED, run=f'{sf[0].name} vs {of[0].name}',
                    detail=f'truncated recording ({held}): final errors and settle times of the whole runs '
                           'need the missing data; ' + rule)
    worst, worst_name, failures, finals = 0.0, None, [], 0.0
    common = [f for f in sf[1]['followers'] if f in of[1]['followers']]
    if not common:
        return dict(base, status='N/A', detail='the two runs have no follower in common; ' + rule)
    for f in common:
        a, b = sf[1]['followers'][f], of[1]['followers'][f]
        finals = max(finals, a['final_error_m'], b['final_error_m'])
        if a['final_error_m'] >= SETTLE_ABS or b['final_error_m'] >= SETTLE_ABS:
            failures.append(f'{f}: final error {a["final_error_m"]:.2e}/{b["final_error_m"]:.2e} m')
        ta, tb = a['settle_1cm_s'], b['settle_1cm_s']
        if ta is None or tb is None:
            failures.append(f'{f}: t1cm SF {_fmt_s(ta)}, OF {_fmt_s(tb)}')
            worst, worst_name = math.inf, f
            continue
        diff = abs(tb - ta)
        if diff > max(RECOVER_REL * ta, RECOVER_ABS_S):
            failures.append(f'{f}: t1cm SF {ta:.3f} s, OF {tb:.3f} s')
        if diff > worst:
            worst, worst_name = diff, f
    detail = (f'{sf[0].name} (SF) vs {of[0].name} (OF): max |t1cm OF - t1cm SF| = {_fmt_s(worst)}'
              f'{f" ({worst_name})" if worst_name else ""}, max final error {finals:.2e} m; ' + rule)
    if failures:
        detail += '; fails: ' + '; '.join(failures)
    return dict(base, status='NOT MET' if failures else 'MET', measured=worst, run=f'{sf[0].name} vs {of[0].name}',
                detail=detail)


def evaluate_claims(runs, comparing: bool) -> List[dict]:
    """runs: [(RunData, summary)], the analysed bag first."""
    return (_convergence_claim(CLAIM_SF, 'state', SF_LIMIT_S, runs)
            + _convergence_claim(CLAIM_OF, 'output', OF_LIMIT_S, runs)
            + [_recovers_claim(runs, comparing)])


# --------------------------------------------------------------------------------------------- figures

def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=(width, height), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _colors(names):
    from matplotlib import colormaps
    cmap = colormaps['tab10']
    return {n: cmap(i % 10) for i, n in enumerate(names)}


def _save(fig, path: Path) -> Path:
    fig.savefig(path, format='png')
    return path


def _snapshot_times(t: np.ndarray) -> List[float]:
    span = float(t[-1] - t[0])
    step = next((s for s in (0.5, 1, 2, 2.5, 5, 10, 15, 20, 30, 60, 120, 300) if s >= span / 6), span / 6)
    times = list(np.arange(t[0], t[-1] + 1e-9, step))
    if t[-1] - times[-1] > 0.25 * step:
        times.append(float(t[-1]))
    return times


def _triangle(x, y, th, size):
    pts = np.array([[1.0, 0.0], [-0.6, 0.55], [-0.6, -0.55]]) * size
    c, s = math.cos(th), math.sin(th)
    return np.column_stack([x + c * pts[:, 0] - s * pts[:, 1], y + s * pts[:, 0] + c * pts[:, 1]])


def plot_paths(run: RunData, path: Path) -> Path:
    from matplotlib.patches import Polygon
    fig = _figure(8, 7)
    ax = fig.add_subplot(1, 1, 1)
    c = run.columns
    names = list(run.robots) + (['reference'] if 'reference.x' in c else [])
    colors = _colors(names)
    xs = np.concatenate([c[f'{r}.x'][np.isfinite(c[f'{r}.x'])] for r in names])
    ys = np.concatenate([c[f'{r}.y'][np.isfinite(c[f'{r}.y'])] for r in names])
    size = max(0.025 * max(np.ptp(xs), np.ptp(ys), 1e-3), 0.08)
    for r in names:
        ax.plot(c[f'{r}.x'], c[f'{r}.y'], color=colors[r], lw=1.2, label=r)
    snaps = _snapshot_times(run.t)
    for ts in snaps:
        k = int(np.argmin(np.abs(run.t - ts)))
        for child, parent in run.parents.items():
            if parent in run.robots:
                ax.annotate('', xy=(c[f'{child}.x'][k], c[f'{child}.y'][k]),
                            xytext=(c[f'{parent}.x'][k], c[f'{parent}.y'][k]),
                            arrowprops=dict(arrowstyle='->', color='0.45', lw=0.8, ls='--', shrinkA=2, shrinkB=2))
        for r in names:
            x, y, th = c[f'{r}.x'][k], c[f'{r}.y'][k], c[f'{r}.theta'][k]
            if np.isfinite(x) and np.isfinite(y) and np.isfinite(th):
                ax.add_patch(Polygon(_triangle(x, y, th, size), closed=True, facecolor=colors[r],
                                     edgecolor='k', lw=0.5, alpha=0.9))
        ax.text(c[f'{run.leader}.x'][k], c[f'{run.leader}.y'][k] + 1.8 * size, f't={ts:.3g}s', fontsize=7,
                ha='center', color='0.3')
    ax.set_aspect('equal', adjustable='datalim')
    ax.set_xlabel('X [m]')
    ax.set_ylabel('Y [m]')
    ax.set_title(f'{run.name}: X-Y paths ({run.feedback} feedback); snapshots and digraph edges parent->child')
    ax.grid(True, alpha=0.3)
    ax.legend(loc='best', fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def plot_errors(run: RunData, follower: str, summary_row: dict, path: Path) -> Path:
    fig = _figure(8, 6.5)
    ax1, ax2 = fig.add_subplot(2, 1, 1), fig.add_subplot(2, 1, 2)
    c, t = run.columns, run.t
    rec = run.recorded.get(f'{follower}.error')
    for q, k, col in (('e_x', 'x', 'C0'), ('e_y', 'y', 'C1'), ('e_theta', 'z', 'C2')):
        unit = 'rad' if q == 'e_theta' else 'm'
        ax1.plot(t, c[f'{follower}.{q}'], color=col, lw=1.3, label=f'{q} [{unit}] (from poses)')
        if rec is not None:
            ax1.plot(rec.t, rec[k], color=col, lw=0.8, ls=':', alpha=0.9, label=f'{q} (controller)')
    ax1.axhline(0.0, color='k', lw=0.5)
    ax1.set_ylabel('error')
    ax1.set_title(f'{follower} (parent {run.parents[follower]}): offset-point error, {run.feedback} feedback')
    ax1.legend(fontsize=7, ncol=2)
    ax1.grid(True, alpha=0.3)
    err = np.hypot(c[f'{follower}.e_x'], c[f'{follower}.e_y'])
    ax2.semilogy(t, np.maximum(err, 1e-12), color='k', lw=1.2, label='|e|')
    ax2.axhline(SETTLE_ABS, color='C3', ls='--', lw=0.9, label='1 cm')
    e0 = summary_row['initial_error_m']
    if np.isfinite(e0) and e0 > 0:
        ax2.axhline(SETTLE_REL * e0, color='C4', ls='--', lw=0.9, label='5 % of |e(0)|')
    for key, col in (('settle_1cm_s', 'C3'), ('settle_5pct_s', 'C4')):
        if summary_row[key] is not None:
            ax2.axvline(summary_row[key], color=col, lw=0.8, alpha=0.7)
    ax2.set_xlabel('t [s]')
    ax2.set_ylabel('|e| [m]')
    ax2.set_title(f"t5% = {_fmt_s(summary_row['settle_5pct_s'])}, t1cm = {_fmt_s(summary_row['settle_1cm_s'])}",
                  fontsize=9)
    ax2.legend(fontsize=7)
    ax2.grid(True, which='both', alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def plot_inputs(run: RunData, path: Path) -> Path:
    fig = _figure(10, 7)
    colors = _colors(run.robots)
    c, t = run.columns, run.t
    late = t >= t[0] + OBSERVER_SKIP_S
    for col, (q, label) in enumerate((('v', 'v [m/s]'), ('w', 'w [rad/s]'))):
        top, bottom = fig.add_subplot(2, 2, 1 + col), fig.add_subplot(2, 2, 3 + col)
        for r in run.robots:
            top.plot(t, c[f'{r}.{q}'], color=colors[r], lw=1.0, label=r)
            if late.any():
                bottom.plot(t[late], c[f'{r}.{q}'][late], color=colors[r], lw=1.0, label=r)
        top.set_title(f'{label} (applied, from odom)')
        bottom.set_title(f'{label} after t = {OBSERVER_SKIP_S:g} s')
        for ax in (top, bottom):
            ax.set_xlabel('t [s]')
            ax.set_ylabel(label)
            ax.grid(True, alpha=0.3)
        top.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def plot_sliding(run: RunData, path: Path) -> Optional[Path]:
    followers = [f for f in run.parents if np.isfinite(run.columns[f'{f}.s_x']).any()]
    if not followers:
        return None
    fig = _figure(9, 6)
    colors = _colors(run.robots)
    for i, q in enumerate(('s_x', 's_y')):
        ax = fig.add_subplot(2, 1, i + 1)
        for f in followers:
            s = run.recorded.get(f'{f}.sliding') or run.recorded.get(f'{f}.tracking_sliding')
            ax.plot(s.t, s['x' if q == 's_x' else 'y'], color=colors[f], lw=1.0, label=f)
        ax.axhline(0.0, color='k', lw=0.5)
        ax.set_ylabel(f'{q} [m]')
        ax.set_xlabel('t [s]')
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.axes[0].set_title(f'{run.name}: sliding surfaces (recorded formation/sliding)')
    fig.tight_layout()
    return _save(fig, path)


def plot_compare(runs: List[RunData], path: Path) -> Path:
    followers = [f for f in runs[0].parents if all(f in r.parents for r in runs)]
    n = max(len(followers), 1)
    fig = _figure(11, 2.6 * n + 0.6)
    horizon = min(float(runs[0].t[-1]), 3.0)
    for i, f in enumerate(followers):
        left, right = fig.add_subplot(n, 2, 2 * i + 1), fig.add_subplot(n, 2, 2 * i + 2)
        for j, run in enumerate(runs):
            col = f'C{j}'
            label = f'{run.feedback[:1].upper()}F {run.name}'
            keep = run.t <= horizon
            left.plot(run.t[keep], run.columns[f'{f}.e_x'][keep], color=col, lw=1.2, label=f'e_x {label}')
            left.plot(run.t[keep], run.columns[f'{f}.e_y'][keep], color=col, lw=1.0, ls='--', label=f'e_y {label}')
            err = np.hypot(run.columns[f'{f}.e_x'], run.columns[f'{f}.e_y'])
            right.semilogy(run.t, np.maximum(err, 1e-12), color=col, lw=1.0, label=label)
        right.axhline(SETTLE_ABS, color='k', ls=':', lw=0.8)
        left.set_ylabel(f'{f} [m]')
        left.grid(True, alpha=0.3)
        right.grid(True, which='both', alpha=0.3)
        if i == 0:
            left.set_title(f'e_x (solid), e_y (dashed), first {horizon:g} s')
            right.set_title('|e| (dotted: 1 cm)')
            left.legend(fontsize=6)
            right.legend(fontsize=6)
        if i == n - 1:
            left.set_xlabel('t [s]')
            right.set_xlabel('t [s]')
    fig.suptitle('state vs output feedback: offset-point errors')
    fig.tight_layout()
    return _save(fig, path)


# ---------------------------------------------------------------------------------------------- report

def _f(x, fmt='.3f', none='never') -> str:
    if x is None:
        return none
    if isinstance(x, float) and not math.isfinite(x):
        return '—' if math.isnan(x) else 'never'
    return format(x, fmt)


def _level_name(level: int) -> str:
    return {0: 'OK', 1: 'WARN', 2: 'ERROR', 3: 'STALE'}.get(level, str(level))


def _follower_table(run: RunData, summary: dict):
    key = 'followers' if 'followers' in summary else 'robots'
    headers = ['robot', 'parent', 'e0 [m]', 't5% [s]', 't1cm [s]', 'final [m]', 'rms [m]', 'peak |v| [m/s]',
               'peak |w| [rad/s]', f'peak |v|, |w| after {OBSERVER_SKIP_S:g} s']
    rows = []
    late = run.t >= run.t[0] + OBSERVER_SKIP_S
    for name, r in summary[key].items():
        v, w = run.columns[f'{name}.v'], run.columns[f'{name}.w']
        after = (f'{np.max(np.abs(v[late])):.2f}, {np.max(np.abs(w[late])):.2f}' if late.any() else '—')
        rows.append([name, r['parent'], _f(r['initial_error_m']), _f(r['settle_5pct_s']), _f(r['settle_1cm_s']),
                     _f(r['final_error_m'], '.2e'), _f(r['rms_error_m'], '.3e'), _f(r['peak_v'], '.2f'),
                     _f(r['peak_w'], '.2f'), after])
    return headers, rows


def _observer_table(run: RunData):
    headers = ['follower', 'observer', 'quantity', f'max after {OBSERVER_SKIP_S:g} s',
               f'rms after {OBSERVER_SKIP_S:g} s',
               'max (whole run)']
    rows = []
    for f in run.parents:
        e = run.observer_errors.get(f)
        if e is None:
            rows.append([f, '— (state feedback)' if run.feedback == 'state' else 'not recorded', '', '', '', ''])
            continue
        if e['type'] == 'parent_velocity':
            for q, unit in (('v', 'm/s'), ('w', 'rad/s')):
                s = e[q]
                rows.append([f, 'parent_velocity', f'|{q}^ - {q}_parent| [{unit}]', _f(s['max_after_1s'], '.3e'),
                             _f(s['rms_after_1s'], '.3e'), _f(s['max'], '.3e')])
        else:
            s = e['sigma']
            rows.append([f, 'extended', '|sigma^ - F(v_i, w_i, e_theta)| [m/s] (includes eta)',
                         _f(s['max_after_1s'], '.3e'), _f(s['rms_after_1s'], '.3e'), _f(s['max'], '.3e')])
    return headers, rows


def _topic_table(run: RunData):
    headers = ['topic', 'type', 'messages', 'rate [Hz]', 'latency median [ms]', 'p95 [ms]', 'max [ms]']
    rows = []
    for topic, r in run.rates.items():
        lat = run.latencies.get(topic)
        rows.append([topic, r['type'], str(r['count']), _f(r['rate_hz'], '.2f', '—'),
                     _f(lat['median_ms'], '.3f') if lat else '—', _f(lat['p95_ms'], '.3f') if lat else '—',
                     _f(lat['max_ms'], '.3f') if lat else '—'])
    return headers, rows


def _diagnostics_table(run: RunData):
    by_name: Dict[str, dict] = {}
    for d in run.diagnostics:
        e = by_name.setdefault(d['name'], {'hw': d['hardware_id'], 'n': 0, 'worst': 0, 'last': d})
        e['n'] += 1
        e['worst'] = max(e['worst'], d['level'])
        e['last'] = d
    headers = ['status', 'hardware_id', 'messages', 'worst level', 'last level', 'last message', 'last values']
    rows = [[name, e['hw'], str(e['n']), _level_name(e['worst']), _level_name(e['last']['level']),
             e['last']['message'], ', '.join(f'{k}={v}' for k, v in e['last']['values'].items())]
            for name, e in sorted(by_name.items())]
    return headers, rows


def clock_mode(run: RunData) -> str:
    """How the run kept time: 'lockstep (simulation time on /clock)' or 'wall (wall-clock time)', from
    /formation/scenario (`clock`, the orchestrator's), else the scenario's simulation.clock."""
    mode = run.info.get('clock') or (run.scenario.simulation.clock if run.scenario is not None else 'wall')
    return 'lockstep (simulation time on /clock)' if mode == 'lockstep' else 'wall (wall-clock time)'


def _run_blocks(run: RunData, summary: dict, title: str) -> list:
    blocks = [('h2', title),
              ('p', f'{run.path}: {run.task}, {run.feedback} feedback'
                    + (f' ({run.observer_type} observer)' if run.observer_type else '')
                    + f', controller {run.controller}, {len(run.robots)} robots, '
                    f'{run.t.size} samples over {run.t[-1] - run.t[0]:.2f} s; t = 0 at {run.start_source}'
                    + (f"; run id {run.info['run_id']}" if run.info.get('run_id') else '')
                    + f"; clock {clock_mode(run)}" + '.'),
              ('table',) + _follower_table(run, summary)]
    if run.task == 'formation' and run.scenario is not None:
        infeasible = run.scenario.infeasible()
        blocks.append(('p', f'Feasibility under the limits: {infeasible.describe()}; errors after that instant '
                       'are the limits\', not the controller\'s.' if infeasible is not None else
                       f'Feasibility under the limits: the formation can be held for the whole run '
                       f'({run.scenario.duration:g} s; core.feasibility).'))
    if run.task == 'formation':
        blocks += [('h3', 'Observer estimation error'),
                   ('p', 'parent_velocity: estimates against the parent\'s recorded odom twist; extended: '
                         'sigma^ against F(v_i, w_i, e_theta) (core.formation.parent_term) from the recorded '
                         'poses and parent twist, so the difference includes the disturbance eta. rms over '
                         f't >= {OBSERVER_SKIP_S:g} s.'),
                   ('table',) + _observer_table(run)]
    if run.recording.get('truncated'):
        blocks.insert(2, ('p', describe_extent(run.recording) + '.'))
    if run.notes:
        blocks += [('h3', 'Notes'), ('ul', run.notes)]
    return blocks


def _render_md(blocks) -> str:
    out = []
    for b in blocks:
        kind = b[0]
        if kind in ('h1', 'h2', 'h3'):
            out.append('#' * int(kind[1]) + ' ' + b[1] + '\n')
        elif kind == 'p':
            out.append(b[1] + '\n')
        elif kind == 'ul':
            out.append('\n'.join(f'- {item}' for item in b[1]) + '\n')
        elif kind == 'table':
            headers, rows = b[1], b[2]
            esc = lambda s: str(s).replace('|', '\\|')  # noqa: E731
            lines = ['| ' + ' | '.join(esc(h) for h in headers) + ' |', '|' + '---|' * len(headers)]
            lines += ['| ' + ' | '.join(esc(c) for c in row) + ' |' for row in rows]
            out.append('\n'.join(lines) + '\n')
        elif kind == 'img':
            out.append(f'![{b[2]}]({b[1].name})\n')
    return '\n'.join(out)


def _render_html(blocks, title: str) -> str:
    e = html.escape
    out = ['<!DOCTYPE html>', '<html><head><meta charset="utf-8">', f'<title>{e(title)}</title>',
           '<style>body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}'
           'table{border-collapse:collapse;margin:0.5em 0 1.5em;font-size:0.85em}'
           'th,td{border:1px solid #bbb;padding:3px 7px;text-align:left}th{background:#eee}'
           'img{max-width:100%;border:1px solid #ddd;margin:0.5em 0}'
           '.MET{color:#070;font-weight:bold}.NOT{color:#b00;font-weight:bold}.NA{color:#777}</style>',
           '</head><body>']
    for b in blocks:
        kind = b[0]
        if kind in ('h1', 'h2', 'h3'):
            out.append(f'<{kind}>{e(b[1])}</{kind}>')
        elif kind == 'p':
            out.append(f'<p>{e(b[1])}</p>')
        elif kind == 'ul':
            items = []
            for item in b[1]:
                text = e(item)
                for status, cls in (('NOT MET', 'NOT'), (NOT_JUDGED, 'NA'), ('MET', 'MET'), ('N/A', 'NA')):
                    marker = f': {status}'
                    if marker in item:
                        text = text.replace(e(marker), f': <span class="{cls}">{e(status)}</span>', 1)
                        break
                items.append('<li>' + re.sub(r'\*\*(.+?)\*\*', r'<b>\1</b>', text) + '</li>')
            out.append('<ul>' + ''.join(items) + '</ul>')
        elif kind == 'table':
            headers, rows = b[1], b[2]
            out.append('<table><tr>' + ''.join(f'<th>{e(str(h))}</th>' for h in headers) + '</tr>'
                       + ''.join('<tr>' + ''.join(f'<td>{e(str(c))}</td>' for c in row) + '</tr>' for row in rows)
                       + '</table>')
        elif kind == 'img':
            data = base64.b64encode(b[1].read_bytes()).decode('ascii')
            mime = 'image/gif' if b[1].suffix == '.gif' else 'image/png'
            out.append(f'<figure><img alt="{e(b[2])}" src="data:{mime};base64,{data}">'
                       f'<figcaption>{e(b[2])}</figcaption></figure>')
    out.append('</body></html>')
    return '\n'.join(out) + '\n'


def _claim_line(c: dict) -> str:
    return f"**{c['claim']}**: {c['status']} — {c['detail']}"


def default_out_dir(bag_path) -> Path:
    """Where `analyze` writes by default: the directory that holds the bag directory (the run's directory
    of `nmr-formation run`), or a bare .mcap file's directory.  Never inside a bag directory."""
    where = locate_bag(bag_path)
    return Path(os.path.dirname(os.path.abspath(where.directory or where.file)))


def analyze(bag_path, out_dir=None, compare: Sequence = ()) -> dict:
    """Analyse a recording (and optional comparison recordings) into out_dir; returns what was written.

    Each recording is a bag directory or an .mcap file; out_dir defaults to `default_out_dir(bag_path)`."""
    bag_path = os.fspath(bag_path)
    run = load_run(bag_path)
    summary = summary_from_run(run)
    others = [load_run(os.fspath(p)) for p in compare]
    runs = [(run, summary)] + [(r, summary_from_run(r)) for r in others]
    out = Path(out_dir) if out_dir else default_out_dir(bag_path)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / '.nmr_formation_write_test'
        probe.write_text('')
        probe.unlink()
    except OSError as err:
        raise AnalysisError(f'{out}: cannot write the analysis there ({err.strerror or err})') from None

    claims = evaluate_claims(runs, comparing=bool(others))
    summary['claims'] = claims
    figures: Dict[str, Path] = {}
    figures['paths'] = plot_paths(run, out / 'paths.png')
    key = 'followers' if 'followers' in summary else 'robots'
    for f in run.parents:
        figures[f'errors_{f}'] = plot_errors(run, f, summary[key][f], out / f'errors_{f}.png')
    figures['inputs'] = plot_inputs(run, out / 'inputs.png')
    sliding = plot_sliding(run, out / 'sliding.png')
    if sliding is not None:
        figures['sliding'] = sliding
    if others and run.task == 'formation':
        figures['compare'] = plot_compare([r for r, _ in runs], out / 'compare.png')

    summary_path = out / 'summary.json'
    summary_path.write_text(json.dumps(summary, indent=2) + '\n')
    csv_path = write_timeseries(run, out / 'timeseries.csv')

    title = f'nmr_formation run report: {run.name}'
    truncation = [f'{r.name}: {describe_extent(r.recording)}' for r, _ in runs if r.recording.get('truncated')]
    from .animation import report_head            # the animation and the one-screen summary come first
    head, head_files = report_head(run, summary, claims, out)
    blocks: list = [('h1', title)] + head
    if truncation:
        blocks += [('h2', 'Truncated recording'), ('ul', truncation),
                   ('p', 'Settle times, final and rms errors below are those of the data that exist; a claim whose '
                         f'verdict needs the missing data is {NOT_JUDGED}.')]
    blocks += [('h2', 'Paper claims'), ('ul', [_claim_line(c) for c in claims]),
                    ('p', f"Settle times: t1cm is the time after which |e| <= {SETTLE_ABS * 100:g} cm for the rest "
                          f"of the run, t5% the same for {SETTLE_REL:.0%} of |e(0)| (core.metrics.settle_time), on "
                          "the offset-point error recomputed from the recorded ground-truth poses (odom).")]
    blocks += _run_blocks(run, summary, f'Run: {run.name}')
    for r, s in runs[1:]:
        blocks += _run_blocks(r, s, f'Compared run: {r.name}')
    blocks += [('h2', 'Figures')]
    captions = {'paths': 'X-Y paths with formation snapshots and digraph edges (Figs. 13/19)',
                'inputs': 'Applied inputs v, w per robot (Fig. 18)',
                'sliding': 'Sliding surfaces s_x, s_y (Fig. 20)',
                'compare': 'State vs output feedback errors (Fig. 28)'}
    for name, p in figures.items():
        cap = captions.get(name) or f'{name[7:]}: e_x, e_y, e_theta vs t (Figs. 14-17 / 22-25)'
        blocks.append(('img', p, cap))
    for i, (r, _) in enumerate(runs):
        blocks += [('h2', f'Messages: {r.name}'),
                   ('p', 'rate = (messages - 1) / (last - first log time) of the topic; '
                         'latency = log time - header stamp (stamped types only).'),
                   ('table',) + _topic_table(r)]
        if r.diagnostics:
            blocks += [('h3', f'Diagnostics: {r.name}'), ('table',) + _diagnostics_table(r)]
    md_path, html_path = out / 'report.md', out / 'report.html'
    md_path.write_text(_render_md(blocks))
    html_path.write_text(_render_html(blocks, title))
    return {'summary': summary, 'claims': claims, 'figures': {k: str(v) for k, v in figures.items()},
            'summary_json': str(summary_path), 'timeseries_csv': str(csv_path), 'report_md': str(md_path),
            'report_html': str(html_path), 'report_files': {k: str(v) for k, v in head_files.items()},
            'runs': [{'path': r.path, 'feedback': r.feedback, 'summary': s, 'notes': list(r.notes),
                      'recording': dict(r.recording), 'truncation': describe_extent(r.recording)}
                     for r, s in runs]}


def write_timeseries(run: RunData, path) -> Path:
    """The run's grid columns as CSV (the layout of `nmr-formation sim`'s timeseries.csv)."""
    path = Path(path)
    names = list(run.columns)
    table = np.column_stack([run.columns[c] for c in names])
    with open(path, 'w', newline='') as fh:
        fh.write(','.join(names) + '\n')
        np.savetxt(fh, table, delimiter=',', fmt='%.9g')
    return path


__all__ = ['AnalysisError', 'RunData', 'Series', 'analyze', 'evaluate_claims', 'load_run', 'summary_from_bag',
           'summary_from_run', 'write_timeseries', 'CLAIM_SF', 'CLAIM_OF', 'CLAIM_RECOVERS']
