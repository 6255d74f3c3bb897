"""Physically impossible jumps of a measured pose: the check the nodes and the analysis share.

A robot with |v| <= v_max (plus its slip disturbance) and |w| <= w_max cannot be farther than
(v_max + slip) * dt from where it was dt seconds earlier, nor turned by more than w_max * dt.  A measured pose
(Pose2D, odometry) that lies farther than that from the last accepted one, plus a stated slack for the
measurement noise and quantisation, is not the robot: a forged or foreign sample (a second publisher on the
topic), or a corrupted one.  `JumpGuard` refuses it; `jump` is the pure check.

The slack (`jump_bounds`): JUMP_FLOOR (2 cm) + NOISE_SIGMAS (8) x the position noise std; the difference of
two noisy positions is Rayleigh with scale sqrt(2) sigma, so a genuine pair exceeds 8 sigma with probability
exp(-16) ~ 1e-7.  Headings likewise (HEADING_FLOOR 0.02 rad + 8 x the heading noise std).  An unlimited
robot (v_max = inf) has no bound: the check is off for it (`JumpBounds.active`).

The interval dt: max(min(t, arrival) - t_last, 0) + period, with t the sample's measured instant (header
stamp, a Pose2D's publication time), t_last the last accepted sample's and `period` one sample period (a
sample dated a period off).  The measured instants are the tight figure for genuine samples; a forger
controls them, but a sample cannot have been measured after it arrived, so t counts only up to its arrival:
the real robot cannot be farther than speed * (arrival - t_last) from its last accepted place, whatever
the stamps say.  dt is not bounded by the *arrival* interval: a genuine sample that reaches a preempted
receiver late, then the next one on time, arrive almost together although measured far apart, and the
second must not be refused.

Re-initialisation (`JumpGuard`): a robot that is really somewhere else (a sim restarted at another pose,
a robot carried away) would be refused for ever.  Refused samples that agree with each other form a
candidate place; it replaces the accepted one once REINIT_SAMPLES (10) of them came in a row *and* no
sample consistent with the accepted place arrived for `stale_after` s (the input's timeout, by which the
node has already stopped its robot).  While the genuine publisher keeps sending, a forger's place never
gets there, however consistent its samples are.  numpy-free, no ROS.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional, Sequence

from .kinematics import wrap

JUMP_FLOOR = 0.02          # m: slack for quantisation, RK4 and prediction errors
HEADING_FLOOR = 0.02       # rad
NOISE_SIGMAS = 8.0         # measurement-noise std devs of slack
REINIT_SAMPLES = 10        # consistent samples from a new place (with the old one silent) to accept it

ACCEPT, REJECT, REINIT = 'accept', 'reject', 'reinit'


@dataclass(frozen=True)
class JumpBounds:
    """How far a robot can move: speed [m/s] and turn rate [rad/s] (inf = no bound), slacks [m, rad]."""
    speed: float = math.inf
    turn_rate: float = math.inf
    slack: float = JUMP_FLOOR
    heading_slack: float = HEADING_FLOOR

    @property
    def active(self) -> bool:
        return math.isfinite(self.speed) or math.isfinite(self.turn_rate)


def jump_bounds(v_max: float, w_max: float, slip: float = 0.0, position_std: float = 0.0,
                heading_std: float = 0.0) -> JumpBounds:
    """The bounds of a robot with limits v_max, w_max (inf or 0 = unlimited), slip disturbance speed bound
    `slip` [m/s] and measurement noise std devs (position m, heading rad)."""
    v = math.inf if not v_max or math.isinf(v_max) else float(v_max) + float(slip)
    w = math.inf if not w_max or math.isinf(w_max) else float(w_max)
    return JumpBounds(v, w, JUMP_FLOOR + NOISE_SIGMAS * float(position_std),
                      HEADING_FLOOR + NOISE_SIGMAS * float(heading_std))


def allowed_dt(t: float, t_last: float, arrival: Optional[float] = None, period: float = 0.0) -> float:
    """The interval a jump is judged over (see the module doc): from the last accepted sample's instant
    `t_last` to this sample's `t`, counted only up to its `arrival` (None: judge by t alone), plus `period`."""
    if arrival is not None:
        t = min(t, arrival)
    return max(t - t_last, 0.0) + period


def jump(previous, pose, dt: float, bounds: JumpBounds) -> Optional[str]:
    """None if `pose` (x, y, theta) is reachable from `previous` in dt seconds under `bounds`, else what is
    wrong (one phrase: the distance or turn and what was allowed)."""
    d = math.hypot(pose[0] - previous[0], pose[1] - previous[1])
    allowed = bounds.speed * dt + bounds.slack
    if d > allowed:
        return f'{d:.3f} m from the last accepted one (at most {allowed:.3f} m in {dt:.3f} s)'
    if math.isfinite(bounds.turn_rate):
        turn = abs(wrap(pose[2] - previous[2]))
        allowed = bounds.turn_rate * dt + bounds.heading_slack
        if turn > allowed:
            return f'turned {turn:.3f} rad from the last accepted one (at most {allowed:.3f} rad in {dt:.3f} s)'
    return None


class JumpGuard:
    """The accepted track of one measured robot: `check(pose, t, arrival)` -> ACCEPT, REJECT or REINIT.

    t: the sample's measured instant [s], arrival: when it arrived [s] (None: judge by t alone); `period` as
    in `allowed_dt`; `stale_after` [s] and `reinit_samples` as in the module doc (reinit_samples=None: never
    take a new place, as in lockstep, where a genuine sample is never late).  After a REJECT, `reason`
    says why.  With inactive bounds every sample is accepted.
    """

    def __init__(self, bounds: JumpBounds, stale_after: float, period: float = 0.0,
                 reinit_samples: Optional[int] = REINIT_SAMPLES):
        self.bounds = bounds
        self.stale_after = stale_after
        self.period = period
        self.reinit_samples = reinit_samples
        self.track = None                 # (pose, t, arrival) of the last accepted sample
        self.candidate = None             # the same of the last refused one, and how many agree in a row
        self.candidate_n = 0
        self.reason = ''

    def _why(self, ref, pose, t, arrival) -> Optional[str]:
        return jump(ref[0], pose, allowed_dt(t, ref[1], arrival, self.period), self.bounds)

    def reset(self) -> None:
        self.track = self.candidate = None
        self.candidate_n = 0

    def check(self, pose, t: float, arrival: Optional[float] = None) -> str:
        if arrival is not None:
            t = min(t, arrival)                 # not measured after it arrived (module doc)
        sample = (tuple(pose), t, arrival)
        if self.track is None or not self.bounds.active:
            self.track = sample
            return ACCEPT
        why = self._why(self.track, pose, t, arrival)
        if why is None:
            self.track, self.candidate, self.candidate_n = sample, None, 0
            return ACCEPT
        if self.candidate is not None and self._why(self.candidate, pose, t, arrival) is None:
            self.candidate_n += 1
        else:
            self.candidate_n = 1
        self.candidate = sample
        now, last = (t, self.track[1]) if arrival is None or self.track[2] is None else (arrival, self.track[2])
        if (self.reinit_samples is not None and self.candidate_n >= self.reinit_samples
                and now - last > self.stale_after):
            self.track, self.candidate, self.candidate_n = sample, None, 0
            self.reason = 'accepted a new place: ' + why
            return REINIT
        self.reason = why
        return REJECT


def refused_samples(poses: Sequence, t: Sequence[float], arrival: Optional[Sequence[float]], bounds: JumpBounds,
                    stale_after: float, period: float = 0.0) -> list[bool]:
    """Which samples of one recorded topic, in arrival order, a `JumpGuard` refuses (True = refused): the
    analysis's view of what the nodes accepted."""
    guard = JumpGuard(bounds, stale_after, period=period)
    out = []
    for k, pose in enumerate(poses):
        verdict = guard.check(pose, t[k], None if arrival is None else arrival[k])
        out.append(verdict == REJECT)
    return out


OVER_LIMIT_TOLERANCE = 0.01   # relative: a command more than 1 % beyond a limit is "beyond the limits"


def over_limit(v: float, w: float, v_max: float, w_max: float,
               tolerance: float = OVER_LIMIT_TOLERANCE) -> Optional[str]:
    """None if the command (v, w) is within the limits (+ tolerance), else what exceeds them.  In the plan
    every command is clipped by its sender to the same limits, so a sim receiving one beyond them has a
    foreign or misconfigured sender; it still clips (as a real base does), and says so."""
    parts = []
    if abs(v) > v_max * (1.0 + tolerance) + 1e-9:
        parts.append(f'|v| = {abs(v):.4g} m/s > v_max = {v_max:g}')
    if abs(w) > w_max * (1.0 + tolerance) + 1e-9:
        parts.append(f'|w| = {abs(w):.4g} rad/s > w_max = {w_max:g}')
    return ', '.join(parts) or None


def scenario_bounds(scn) -> JumpBounds:
    """The JumpBounds of a validated scenario's robots (duck-typed `nmr_formation.scenario.Scenario`): its
    limits, plus the slip disturbance's speed (at its amplitude) when any robot is disturbed, and its
    measurement noise."""
    from .kinematics import disturbance_speed
    d = scn.disturbance
    slip = disturbance_speed(d.type, d.amplitude) if d.robots else 0.0
    return jump_bounds(scn.limits.v_max, scn.limits.w_max, slip, scn.noise.position_std, scn.noise.heading_std)
