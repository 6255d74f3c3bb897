"""How much of the run a recording holds (summary.json's `recording`), and the one line that says so.

A truncated recording (a cut file: no footer, a chunk lost, zeros, metadata.yaml listing more than the file
holds; or a run stopped early) is a result, not an error: `recording_extent` says up to which instant data
exist and how much of the expected duration (/formation/scenario's, else run.json's) is missing
(docs/interfaces.md, "Truncated recordings").  A lockstep recording has one message per sample on each
stamped topic from sample 0 on: `sample_gaps` names the samples missing from a topic's series (`recording`'s
`samples_missing`; `describe_gaps` the line).  `loop_rates` gives the rate each robot's loop ran at.  `bag_extent` computes it from an opened bag's scenario, start
and last odom stamps alone (what `replay` needs); `load_run` from all the data.
"""
from __future__ import annotations

import json
import math
import os
from typing import Dict, List, Optional, Sequence

import numpy as np

from ..bag import BagStatus, bag_info, load_message_class
from ..interfaces import CMD_VEL, ODOM
from .records import T_HEADER, T_ODOM, T_STRING, AnalysisError, first_line, stamp_ns

STOPPED_S = 1.0             # a robot whose odom ends this long before the leader's had stopped publishing
RUN_JSON = 'run.json'       # `nmr-formation run`'s record, beside the bag directory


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


def expected_duration(where, info: dict, duration: Optional[float], notes: List[str]):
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
    odom = [t for t, m in info.items() if m['type'] == T_ODOM and t.count('/') == 2 and t.endswith('/' + ODOM)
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
            stamps[t] = (stamp_ns(deserialize_message(first[t], cls).header.stamp),
                         stamp_ns(deserialize_message(last[t], cls).header.stamp))
        start_ns = (stamp_ns(deserialize_message(start, load_message_class(T_HEADER)).stamp) if start is not None
                    else min(a for a, _ in stamps.values()) if stamps else None)
    except Exception as err:  # noqa: BLE001 - rclpy raises several types
        raise AnalysisError(f'{bag.location.file}: cannot deserialize a message ({first_line(err)})') from None
    duration = None
    if scenario is not None:
        try:
            data = json.loads(deserialize_message(scenario, load_message_class(T_STRING)).data)
            value = data.get('duration') if isinstance(data, dict) else None
            if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                duration = float(value)
        except Exception:  # noqa: BLE001 - an unreadable scenario only costs the expected duration
            pass
    expected, source, run_json = expected_duration(bag.location, {}, duration, notes)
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


def sample_gaps(series: Sequence, step: float, last_k: Optional[int] = None) -> Dict[str, dict]:
    """topic -> {'count': samples missing, 'first_s': the first of them [s]} for the stamped per-sample
    series of a lockstep recording (`Series`: .t [s after the start], .topic), each on the grid k `step`:
    every stepping node publishes sample 0 (the start) and each one after, so the samples k missing from 0
    to a series' last, and, with `last_k` (the run's last sample, given when the recording is whole and
    the run ran its duration), to that one (an end that comes early otherwise is the extent's)."""
    out: Dict[str, dict] = {}
    if not step > 0:
        return out
    for s in series:
        k = np.unique(np.rint(np.asarray(s.t, dtype=float) / step).astype(np.int64))
        k = k[k >= 0]
        if not k.size:
            continue
        end = k[-1] if last_k is None else max(int(k[-1]), int(last_k))
        if k.size == end + 1:
            continue
        gone = np.setdiff1d(np.arange(0, end + 1), k)
        out[s.topic] = {'count': int(gone.size), 'first_s': float(gone[0] * step)}
    return out


def recorded_rate(info) -> float:
    """A topic's recorded rate [Hz] over the span of its messages (`bag.bag_info`'s entry; 0 without one)."""
    if not info or info['count'] < 2 or info['last_ns'] <= info['first_ns']:
        return 0.0
    return (info['count'] - 1) / ((info['last_ns'] - info['first_ns']) * 1e-9)


def loop_rates(bag, scn) -> dict:
    """topic -> (robot, recorded rate [Hz], configured rate) of each robot's loop in the recorded run `bag`
    of scenario `scn`: a sim's odometry against the publish rate, a follower's cmd_vel against the control
    rate."""
    info = bag_info(bag)
    loops = {f'/{r.name}/{ODOM}': (r.name, scn.simulation.publish_rate) for r in scn.robots}
    loops.update({f'/{f.name}/{CMD_VEL}': (f.name, scn.control_rate) for f in scn.followers})
    return {t: (robot, recorded_rate(info.get(t)), configured) for t, (robot, configured) in loops.items()}


def describe_gaps(recording: dict) -> str:
    """One line naming the topics of a lockstep recording with samples missing ('' when none are)."""
    gaps = recording.get('samples_missing') or {}
    if not gaps:
        return ''
    listed = ', '.join(f"{topic} {g['count']} (first t = {g['first_s']:.3f} s)" for topic, g in sorted(gaps.items()))
    return f'SAMPLES MISSING from the lockstep recording: {listed}'
