"""Can the formation be held under the actuator limits?  The ideal formation's commands along the run.

In the ideal formation every follower's offset point sits on its slot, P_j = P_j^d = p_i + L h(th_i + psi)
(core.formation), so it moves with the slot's velocity

    u_j = p_i' + L w_i h_perp(th_i + psi),   p_i' = v_i h(th_i),

and a unicycle whose offset point moves with u_j needs (P_j' = v_j h(th_j) + d w_j h_perp(th_j))

    v_j = u_j . h(th_j),   w_j = u_j . h_perp(th_j) / d,

which also drives its heading (the internal dynamics th_j' = w_j, started where it turns with its parent,
`_steady_heading`, so that no start-up transient of the ideal formation's own is judged).  The
leader follows its trajectory as commanded (clipped to the limits, as `leader_reference` clips it).  Where
some follower's |v_j| or |w_j| exceeds the limits, no controller can keep the formation from that instant
on: the run ends with errors that grow or stay large.  `ideal_commands` integrates this with explicit
Euler steps of `dt` (a warning's accuracy, not the plant's), parents before children.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .kinematics import Limits

# relative excess of a limit that counts as infeasible (the ideal commands are an O(dt) approximation)
TOLERANCE = 1e-3
DT = 0.01               # s, step of the ideal formation
HORIZON = 1000.0        # s: the longest stretch checked (about 1 s of work for the V); every shipped
                        # trajectory is periodic with a period below it (paper_sine: 400 s)


@dataclass(frozen=True)
class Follower:
    name: str
    parent: str
    separation: float     # L [m]
    bearing: float        # psi [rad]
    offset: float         # d [m]


@dataclass(frozen=True)
class Infeasible:
    """The first instant `t` [s] at which `robot` would need `v` [m/s], `w` [rad/s] beyond the limits."""
    t: float
    robot: str
    v: float
    w: float
    which: str            # 'v_max' or 'w_max'
    limit: float

    def describe(self) -> str:
        need = f'|v| = {abs(self.v):.4g} m/s' if self.which == 'v_max' else f'|w| = {abs(self.w):.4g} rad/s'
        return (f'the formation cannot be held under the limits from t = {self.t:.2f} s: {self.robot} '
                f'would need {need} > {self.which} = {self.limit:g}')

    def as_dict(self) -> dict:
        return {'feasible': False, 'infeasible_from': round(self.t, 3), 'robot': self.robot,
                'needed_v': round(self.v, 4), 'needed_w': round(self.w, 4), 'limit': self.which,
                'limit_value': self.limit}


def _steady_heading(ux: float, uy: float, w: float, d: float, fallback: float) -> float:
    """The heading at which the follower turns with its parent (w_j = u . h_perp(th) / d = w): the angle of u
    less asin(w d / |u|); `fallback` where |u| <= |w| d (no such heading)."""
    speed = math.hypot(ux, uy)
    if speed <= abs(w) * d or speed == 0.0:
        return fallback
    return math.atan2(uy, ux) - math.asin(w * d / speed)


def ideal_commands(leader_pose, trajectory, followers, limits: Limits, duration: float, dt: float = DT):
    """(times, {robot: (v, w) arrays}) of the ideal formation over [0, duration] (see the module doc).

    `followers` parents first; `trajectory(t)` has `.v`, `.w` (core.trajectories)."""
    n = int(math.ceil(duration / dt)) + 1
    times = np.arange(n) * dt
    poses = {}
    cmds = {}
    pose = np.array(leader_pose, dtype=float)
    lv, lw = np.empty(n), np.empty(n)
    lp = np.empty((n, 3))
    for k, t in enumerate(times):
        ref = trajectory(float(t))
        v, w, _ = limits.clip(ref.v, ref.w)
        lp[k], lv[k], lw[k] = pose, v, w
        pose = pose + dt * np.array([v * math.cos(pose[2]), v * math.sin(pose[2]), w])
    leader = next(iter({f.parent for f in followers} - {f.name for f in followers}), None)
    if leader is not None:
        poses[leader], cmds[leader] = lp, (lv, lw)
    # A follower needs its parent's whole path, so the followers go depth by depth (parents first), all of
    # one depth at once: columns of (n, m) arrays, each the follower's own series computed elementwise
    # (the same values as one follower at a time), and one heading loop over k per depth, not per follower.
    depth = {leader: 0}
    levels: dict = {}
    for f in followers:
        depth[f.name] = depth[f.parent] + 1
        levels.setdefault(depth[f.name], []).append(f)
    for level in levels.values():
        sep = np.array([f.separation for f in level])
        bearing = np.array([f.bearing for f in level])
        off = np.array([f.offset for f in level])
        pp = np.stack([poses[f.parent] for f in level], axis=1)           # (n, m, 3)
        pv = np.stack([cmds[f.parent][0] for f in level], axis=1)         # (n, m)
        pw = np.stack([cmds[f.parent][1] for f in level], axis=1)
        a = pp[:, :, 2] + bearing
        ux = pv * np.cos(pp[:, :, 2]) - sep * pw * np.sin(a)
        uy = pv * np.sin(pp[:, :, 2]) + sep * pw * np.cos(a)
        th = np.empty((n, len(level)))
        th[0] = [_steady_heading(ux[0, j], uy[0, j], pw[0, j], off[j], pp[0, j, 2]) for j in range(len(level))]
        for k in range(n - 1):       # the heading's internal dynamics: th' = u . h_perp(th) / d
            th[k + 1] = th[k] + dt * (-ux[k] * np.sin(th[k]) + uy[k] * np.cos(th[k])) / off
        v = ux * np.cos(th) + uy * np.sin(th)
        w = (-ux * np.sin(th) + uy * np.cos(th)) / off
        sx = pp[:, :, 0] + sep * np.cos(a) - off * np.cos(th)
        sy = pp[:, :, 1] + sep * np.sin(a) - off * np.sin(th)
        for j, f in enumerate(level):
            poses[f.name] = np.column_stack([sx[:, j], sy[:, j], th[:, j]])
            cmds[f.name] = (v[:, j], w[:, j])
    return times, {name: vw for name, vw in cmds.items() if name != leader}


def first_infeasible(leader_pose, trajectory, followers, limits: Limits, duration: float,
                     dt: float = DT) -> Infeasible | None:
    """The first instant of [0, min(duration, HORIZON)] at which a follower of the ideal formation exceeds a
    limit, or None if the formation can be held throughout (always None without limits)."""
    if not followers or (math.isinf(limits.v_max) and math.isinf(limits.w_max)):
        return None
    times, cmds = ideal_commands(leader_pose, trajectory, followers, limits, min(duration, HORIZON), dt)
    first = None
    for name, (v, w) in cmds.items():
        for which, values, limit in (('v_max', v, limits.v_max), ('w_max', w, limits.w_max)):
            over = np.flatnonzero(np.abs(values) > limit * (1.0 + TOLERANCE))
            if over.size and (first is None or times[over[0]] < first.t):
                k = int(over[0])
                first = Infeasible(float(times[k]), name, float(v[k]), float(w[k]), which, float(limit))
    return first
