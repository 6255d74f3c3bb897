"""Compare a lockstep recording with the headless reference sample by sample, and two recordings' data.

`compare_with_reference(bag, scenario)` reads every robot's `odom` (pose at t_k), `cmd_vel_out` (the command
applied over [t_k, t_k+1]) and every follower's `formation/error` (e at t_k), matched to sample k by their
header stamps (lockstep stamps are k T exactly), and returns the largest absolute difference to
`nmr_formation.sim.simulate(scenario)` per quantity, plus the samples missing on either side.  Headings are
compared wrapped (odom carries a quaternion: that round trip costs ~1e-16 rad, the only non-identical path).

`message_digests(bag)` hashes each topic's message bytes in order: two lockstep runs of one scenario give the
same digests on every topic but the run-specific ones (`/formation/start` and `/formation/scenario` carry the
run id, `/diagnostics` and `/rosout` wall-clock-dependent states) and the recorder's view topics
(`nmr_formation.view`: written once every robot's odom of an instant is in, so there are as many in both
runs, but each robot's latest pose and trail are taken as its samples arrived, and a robot's next sample
can arrive before another's current one).
"""
from __future__ import annotations

import hashlib
import math

import numpy as np

from .bag import read_bag
from .core.alignment import yaw_of
from .lockstep import period_ns, step_of
from .interfaces import DIAGNOSTICS_TOPIC, PARAMETER_EVENTS, ROSOUT, SCENARIO_TOPIC, START_TOPIC, VIEW_TOPICS
from .interfaces import CMD_VEL_OUT, FORMATION_ERROR, ODOM, robot_topic

RUN_SPECIFIC = (START_TOPIC, SCENARIO_TOPIC, DIAGNOSTICS_TOPIC, ROSOUT, PARAMETER_EVENTS,
                *VIEW_TOPICS)


def _wrap(a):
    return (np.asarray(a) + math.pi) % (2 * math.pi) - math.pi


def read_samples(bag, scenario) -> dict:
    """column name ('f1.x', 'f1.v', 'f1.e_x', ...) -> {k: value} from a lockstep bag."""
    period = period_ns(scenario.control_rate)
    names = [r.name for r in scenario.robots]
    topics = {}
    for n in names:
        topics[robot_topic(n, ODOM)] = (n, 'odom')
        topics[robot_topic(n, CMD_VEL_OUT)] = (n, 'applied')
    for f in scenario.followers:
        topics[robot_topic(f.name, FORMATION_ERROR)] = (f.name, 'error')
    cols: dict = {}
    for m in read_bag(bag, topics=list(topics)):
        robot, kind = topics[m.topic]
        st = m.msg.header.stamp
        k = step_of(st.sec * 1_000_000_000 + st.nanosec, period)
        if k is None:
            continue
        if kind == 'odom':
            p = m.msg.pose.pose
            q = p.orientation
            vals = {'x': p.position.x, 'y': p.position.y, 'theta': yaw_of(q.x, q.y, q.z, q.w)}
        elif kind == 'applied':
            vals = {'v': m.msg.twist.linear.x, 'w': m.msg.twist.angular.z}
        else:
            vals = {'e_x': m.msg.vector.x, 'e_y': m.msg.vector.y, 'e_theta': m.msg.vector.z}
        for q, v in vals.items():
            cols.setdefault(f'{robot}.{q}', {})[k] = v
    return cols


QUANTITIES = {'pose': ('x', 'y', 'theta'), 'command': ('v', 'w'), 'error': ('e_x', 'e_y', 'e_theta')}


def compare_with_reference(bag, scenario, reference=None) -> dict:
    """{'pose': max |diff| [m, rad], 'command': [m/s, rad/s], 'error': [m, rad], 'samples': n,
    'missing': [...], 'worst': {quantity: (column, k)}} against simulate(scenario)."""
    if reference is None:
        from .sim import simulate
        reference = simulate(scenario)
    ref = reference.columns
    n = len(reference.t)
    got = read_samples(bag, scenario)
    out = {'samples': n, 'missing': []}
    worst = {}
    for quantity, fields in QUANTITIES.items():
        big, where = 0.0, None
        for col in ref:
            robot, _, q = col.partition('.')
            if q not in fields or col not in ref:
                continue
            series = got.get(col, {})
            missing = [k for k in range(n) if k not in series]
            if missing:
                out['missing'].append(f'{col}: {len(missing)} samples (first k = {missing[0]})')
                continue
            a = np.array([series[k] for k in range(n)])
            d = np.abs(_wrap(a - ref[col])) if q in ('theta', 'e_theta') else np.abs(a - ref[col])
            i = int(np.argmax(d))
            if d[i] > big or where is None:
                big, where = float(d[i]), (col, i)
        out[quantity] = big
        worst[quantity] = where
    out['worst'] = worst
    return out


def message_digests(bag, exclude=RUN_SPECIFIC) -> dict:
    """topic -> (message count, sha256 of the messages' CDR bytes in recorded order per topic)."""
    digests: dict = {}
    for m in read_bag(bag, raw=True):
        if m.topic in exclude:
            continue
        h = digests.setdefault(m.topic, [0, hashlib.sha256()])
        h[0] += 1
        h[1].update(len(m.msg).to_bytes(4, 'little'))
        h[1].update(m.msg)
    return {t: (c, h.hexdigest()) for t, (c, h) in digests.items()}
