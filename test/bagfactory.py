"""Synthetic recordings for tests and benchmarks, made without running the ROS stack.

`write_bag` runs the headless reference `nmr_formation.sim.simulate` on a scenario and writes what the
distributed stack would have recorded into a rosbag2 bag directory (MCAP storage) with
`nmr_formation.bag.BagWriter`: properly
serialized (rclpy) messages on the topics of docs/interfaces.md with consistent stamps.

Timing model (per control sample t_k = k T, stamps = start_ns + t_k):
* ``/<r>/odom`` (stamp t_k): ground-truth pose at t_k and the *applied* twist, i.e. the command held over
  the last interval (cmd[k-1], zero at k = 0), as robot_sim reports it.  ``/<r>/pose`` likewise (no noise).
* ``/<r>/cmd_vel`` (logged at t_k + 1 ms): the command computed at t_k.
* ``/<f>/formation/error``, ``/<f>/formation/sliding``, observer topics (stamp t_k).
* ``/formation/scenario`` and ``/formation/start`` before the start; a few pre-start odom/pose samples at
  t < 0 (sims publish while waiting); ``/diagnostics`` at 1 Hz per node.
Log times are stamp + a small deterministic latency (0.2-0.8 ms) so latency statistics are non-trivial.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from rclpy.serialization import serialize_message

from nmr_formation.analysis import (T_DIAG, T_HEADER, T_ODOM, T_POSE2D as T_POSE, T_STRING, T_TWIST, T_TWIST_ST,
                                    T_VEC)
from nmr_formation.bag import DEFAULT_QOS_PROFILES, BagWriter, qos_profiles_yaml, storage_path
from nmr_formation.scenario import parse_scenario
from nmr_formation.sim import simulate

REPO = Path(__file__).resolve().parents[1]
DEFAULT_SCENARIO = REPO / 'config' / 'v_formation_paper.yaml'
START_NS = 1_700_000_000_000_000_000
LATCHED_QOS = qos_profiles_yaml([{'history': 'keep_last', 'depth': 1, 'reliability': 'reliable',
                                  'durability': 'transient_local'}])



@dataclass
class FactoryBag:
    path: str                 # the bag directory
    scenario: object          # the Scenario simulated
    sim: object               # its SimResult
    start_ns: int
    counts: dict              # topic -> messages written
    records: list             # (log_ns, topic, cdr bytes, publish_ns), in log order

    @property
    def file(self) -> str:
        """The bag's MCAP file."""
        return storage_path(self.path)


def _stamp(msg, ns: int) -> None:
    msg.sec, msg.nanosec = divmod(int(ns), 1_000_000_000)


def write_bag(path, scenario=DEFAULT_SCENARIO, duration: float = 6.0, feedback: str | None = None,
              observer_type: str | None = None, start_ns: int = START_NS, seed: int = 0,
              compression: str = 'zstd', keep_records: bool = False, omit_topics=(),
              flush_period: float | None = None, stop_at: float | None = None, clock: str | None = None,
              omit_samples: dict | None = None) -> FactoryBag:
    """Simulate `scenario` (path) headless and write it as a recording, the bag directory `path`; returns a
    FactoryBag.

    `omit_topics` leaves those topics out (e.g. a bag without /formation/scenario).  `flush_period` [s of
    recorded time] closes a chunk whenever the log time passes a multiple of it, as the recorder does every
    `nodes.recorder.FLUSH_PERIOD` of wall time (so a cut file loses what a killed recorder would); the default
    closes chunks by size only (1 MB).  `stop_at` [s after the start] ends the recording there, the bag
    closed properly and /formation/scenario still giving the full duration (a run stopped early).  `clock`
    goes into /formation/scenario as the run's clock ('lockstep'); `omit_samples` (topic -> sample numbers k)
    leaves those samples of an odom or Vector3Stamped topic out (lost messages).
    """
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import Pose2D, Twist, TwistStamped, Vector3Stamped
    from nav_msgs.msg import Odometry
    from std_msgs.msg import Header, String

    text = Path(scenario).read_text()
    raw = yaml.safe_load(text)
    if observer_type is not None:
        raw.setdefault('observer', {})
        raw['observer'] = dict(raw['observer'] or {}, type=observer_type)
        text = yaml.safe_dump(raw, sort_keys=False)
    scn = parse_scenario(raw, str(scenario)).with_overrides(feedback=feedback, duration=duration)
    res = simulate(scn)
    c = res.columns
    t = res.t
    n = len(t)
    rng = np.random.default_rng(seed)
    followers = scn.followers
    output = scn.feedback == 'output'
    run_id = f'factory-{Path(scenario).stem}-{scn.feedback}'

    records = []           # (log_ns, topic, data, publish_ns)
    types = {}
    qos = {}

    def add(topic, type_name, msg, log_ns, publish_ns=None, latched=False):
        if topic not in types:
            types[topic] = type_name
            qos[topic] = LATCHED_QOS if latched else DEFAULT_QOS_PROFILES
        records.append((int(log_ns), topic, serialize_message(msg), int(publish_ns or log_ns)))

    def lat(size):
        return rng.integers(200_000, 800_000, size=size)

    # -- the run description, published before the start
    info = {'scenario_yaml': text, 'feedback': scn.feedback, 'duration': scn.duration, 'run_id': run_id,
            'start_ns': int(start_ns), **({'clock': clock} if clock else {})}
    omit = {topic: set(ks) for topic, ks in (omit_samples or {}).items()}
    add('/formation/scenario', T_STRING, String(data=json.dumps(info)), start_ns - 1_000_000_000,
        latched=True)
    hdr = Header(frame_id=run_id)
    _stamp(hdr.stamp, start_ns)
    add('/formation/start', T_HEADER, hdr, start_ns - 500_000_000, latched=True)

    stamps = start_ns + np.round(t * 1e9).astype(np.int64)
    T_ns = int(round(1e9 / scn.control_rate))
    pre = [start_ns - 2 * T_ns, start_ns - T_ns]          # two waiting samples (t < 0)

    def odom_msg(name, stamp_ns, x, y, th, v, w):
        m = Odometry()
        m.header.frame_id = 'world'
        _stamp(m.header.stamp, stamp_ns)
        m.child_frame_id = f'{name}/base_link'
        m.pose.pose.position.x, m.pose.pose.position.y = float(x), float(y)
        m.pose.pose.orientation.z, m.pose.pose.orientation.w = math.sin(th / 2), math.cos(th / 2)
        m.twist.twist.linear.x, m.twist.twist.angular.z = float(v), float(w)
        return m

    for r in scn.robots:
        name = r.name
        x, y, th = c[f'{name}.x'], c[f'{name}.y'], c[f'{name}.theta']
        v, w = c[f'{name}.v'], c[f'{name}.w']
        va = np.concatenate([[0.0], v[:-1]])        # applied: the command held over the last interval
        wa = np.concatenate([[0.0], w[:-1]])
        for s in pre:
            add(f'/{name}/odom', T_ODOM, odom_msg(name, s, x[0], y[0], th[0], 0.0, 0.0), s + 300_000, s)
            add(f'/{name}/pose', T_POSE, Pose2D(x=float(x[0]), y=float(y[0]), theta=float(th[0])),
                s + 300_000, s)
        lo, lp, lc = lat(n), lat(n), lat(n)
        for k in range(n):
            s = int(stamps[k])
            if k not in omit.get(f'/{name}/odom', ()):
                add(f'/{name}/odom', T_ODOM, odom_msg(name, s, x[k], y[k], th[k], va[k], wa[k]), s + lo[k], s)
            add(f'/{name}/pose', T_POSE, Pose2D(x=float(x[k]), y=float(y[k]), theta=float(th[k])),
                s + lp[k], s)
            tw = Twist()
            tw.linear.x, tw.angular.z = float(v[k]), float(w[k])
            add(f'/{name}/cmd_vel', T_TWIST, tw, s + 1_000_000 + lc[k], s + 1_000_000)
        if r.parent is None and scn.task == 'formation':
            lr = lat(n)
            for k in range(n):
                ts = TwistStamped()
                _stamp(ts.header.stamp, int(stamps[k]))
                ts.twist.linear.x, ts.twist.angular.z = float(v[k]), float(w[k])
                add(f'/{name}/reference', T_TWIST_ST, ts, int(stamps[k]) + lr[k], int(stamps[k]))

    def vec_series(topic, xs, ys, zs):
        lv = lat(n)
        for k in range(n):
            if k in omit.get(topic, ()):
                continue
            m = Vector3Stamped()
            _stamp(m.header.stamp, int(stamps[k]))
            m.vector.x, m.vector.y, m.vector.z = float(xs[k]), float(ys[k]), float(zs[k])
            add(topic, T_VEC, m, int(stamps[k]) + 600_000 + lv[k], int(stamps[k]) + 600_000)

    zeros = np.zeros(n)
    for f in followers:
        nm = f.name
        vec_series(f'/{nm}/formation/error', c[f'{nm}.e_x'], c[f'{nm}.e_y'], c[f'{nm}.e_theta'])
        vec_series(f'/{nm}/formation/sliding', c[f'{nm}.s_x'], c[f'{nm}.s_y'], zeros)
        if output and scn.observer.type == 'extended':
            vec_series(f'/{nm}/observer/disturbance', c[f'{nm}.sigma_x'], c[f'{nm}.sigma_y'], zeros)
        elif output:
            lv = lat(n)
            for k in range(n):
                ts = TwistStamped()
                _stamp(ts.header.stamp, int(stamps[k]))
                ts.twist.linear.x = float(c[f'{nm}.v_parent_hat'][k])
                ts.twist.angular.z = float(c[f'{nm}.w_parent_hat'][k])
                add(f'/{nm}/observer/parent_velocity', T_TWIST_ST, ts, int(stamps[k]) + 500_000 + lv[k],
                    int(stamps[k]) + 500_000)

    if scn.task != 'formation':                    # the stabilizer's / tracker's own topics
        r = scn.robots[0].name
        if scn.task == 'stabilization':
            vec_series(f'/{r}/stabilizer/error', c[f'{r}.e_x'], c[f'{r}.e_y'], c[f'{r}.e_theta'])
        else:
            vec_series(f'/{r}/tracking/error', c[f'{r}.e_x'], c[f'{r}.e_y'], c[f'{r}.e_theta'])
            vec_series(f'/{r}/tracking/sliding', c[f'{r}.s_x'], c[f'{r}.s_y'], zeros)
            lr = lat(n)
            for k in range(n):
                add(f'/{r}/reference/pose', T_POSE, Pose2D(x=float(c['reference.x'][k]),
                                                           y=float(c['reference.y'][k]),
                                                           theta=float(c['reference.theta'][k])),
                    int(stamps[k]) + lr[k], int(stamps[k]))

    # -- diagnostics: one array per node per second
    nodes = [(f'/{r.name}/sim', r.name) for r in scn.robots]
    nodes += [(f'/{f.name}/controller', f.name) for f in followers]
    if output:
        nodes += [(f'/{f.name}/observer', f.name) for f in followers]
    for sec in range(int(math.floor(scn.duration)) + 1):
        s = start_ns + sec * 1_000_000_000
        for i, (node, hw) in enumerate(nodes):
            arr = DiagnosticArray()
            _stamp(arr.header.stamp, s + i * 10_000)
            st = DiagnosticStatus(level=DiagnosticStatus.OK, name=node, hardware_id=hw, message='running')
            st.values = [KeyValue(key='rejected_nonfinite', value='0'), KeyValue(key='rejected_stale', value='0'),
                         KeyValue(key='timeouts', value='0'), KeyValue(key='state', value='running')]
            arr.status = [st]
            add('/diagnostics', T_DIAG, arr, s + i * 10_000 + 400_000, s + i * 10_000)

    records = sorted((r for r in records if r[1] not in omit_topics
                      and (stop_at is None or r[0] <= start_ns + stop_at * 1e9)), key=lambda r: r[0])
    types = {t: v for t, v in types.items() if t not in omit_topics}
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    counts = {}
    with BagWriter(os.fspath(path), compression=compression) as bag:
        for topic in types:
            bag.add_topic(topic, types[topic], qos[topic])
        period = None if flush_period is None else int(round(flush_period * 1e9))
        next_flush = None
        for log_ns, topic, data, pub_ns in records:
            if period is not None:
                if next_flush is None:
                    next_flush = log_ns + period
                elif log_ns >= next_flush:
                    bag.flush()
                    next_flush += period * ((log_ns - next_flush) // period + 1)
            bag.write(topic, data, log_ns, pub_ns)
            counts[topic] = counts.get(topic, 0) + 1
    return FactoryBag(os.fspath(path), scn, res, int(start_ns), counts, records if keep_records else [])


def write_foreign_bag(path) -> str:
    """A valid ROS 2 bag (directory `path`) with a topic that is not of this stack (/chatter std_msgs/String)."""
    from std_msgs.msg import String
    with BagWriter(os.fspath(path)) as bag:
        bag.add_topic('/chatter', T_STRING)
        for i in range(10):
            bag.write('/chatter', serialize_message(String(data=f'hello {i}')), START_NS + i * 10**8,
                      START_NS + i * 10**8)
    return os.fspath(path)


__all__ = ['FactoryBag', 'write_bag', 'write_foreign_bag', 'DEFAULT_SCENARIO', 'START_NS']
