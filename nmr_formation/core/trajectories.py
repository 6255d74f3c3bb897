"""Leader reference trajectories: each gives v(t), w(t) and their time derivatives.

The leader is a unicycle driven open-loop by (v, w); its path starts at its scenario pose.  Names follow
the scenario keys: `paper_sine`, `circle`, `line`, `figure_eight`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Reference:
    v: float
    w: float
    v_dot: float
    w_dot: float


class PaperSine:
    """Section 4.4.2, Eq. 47 read with time in it: v0 = 1 + sin(0.005 pi t), w0 = 0.1 sin(0.02 pi t).

    The paper prints sin(0.005 pi) + 1 and 0.1 sin(0.02 pi), constants 1.0157 m/s and 0.00628 rad/s;
    `literal: true` gives those.  `v_amplitude` A scales the speed swing, v0 = 1 + A sin(0.005 pi t) (the
    paper's A = 1 takes the leader to 2 m/s at t = 100 s, more than a fleet with |v| <= 1.5 m/s can follow).
    """

    def __init__(self, literal: bool = False, v_amplitude: float = 1.0):
        self.literal = literal
        self.v_amplitude = v_amplitude

    def __call__(self, t: float) -> Reference:
        A = self.v_amplitude
        if self.literal:
            return Reference(1.0 + A * math.sin(0.005 * math.pi), 0.1 * math.sin(0.02 * math.pi), 0.0, 0.0)
        a, b = 0.005 * math.pi, 0.02 * math.pi
        return Reference(1.0 + A * math.sin(a * t), 0.1 * math.sin(b * t),
                         A * a * math.cos(a * t), 0.1 * b * math.cos(b * t))


class Circle:
    """Constant v [m/s] and w [rad/s]: a circle of radius v/w."""

    def __init__(self, v: float = 1.0, w: float = 0.5):
        self.v, self.w = v, w

    def __call__(self, t: float) -> Reference:
        return Reference(self.v, self.w, 0.0, 0.0)


class Line:
    """Straight line at constant v [m/s]."""

    def __init__(self, v: float = 1.0):
        self.v = v

    def __call__(self, t: float) -> Reference:
        return Reference(self.v, 0.0, 0.0, 0.0)


class FigureEight:
    """Lemniscate of Gerono in the leader's start frame: X = a sin(W t), Y = (a/2) sin(2 W t), W = 2 pi/period.

    X' = a W cos Wt and Y' = a W cos 2Wt never vanish together, so v = |(X', Y')| > 0 throughout and
    w = (X' Y'' - Y' X'')/v^2 is smooth.  The path is traced relative to the leader's start pose, rotated by
    the initial tangent angle (45 deg), so a leader started at any heading draws the same eight.
    """

    def __init__(self, a: float = 3.0, period: float = 30.0):
        self.a, self.W = a, 2.0 * math.pi / period

    def _vw(self, t: float) -> tuple[float, float]:
        a, W = self.a, self.W
        xd, yd = a * W * math.cos(W * t), a * W * math.cos(2 * W * t)
        xdd, ydd = -a * W * W * math.sin(W * t), -2 * a * W * W * math.sin(2 * W * t)
        v2 = xd * xd + yd * yd
        return math.sqrt(v2), (xd * ydd - yd * xdd) / v2

    def __call__(self, t: float) -> Reference:
        h = 1e-4
        v, w = self._vw(t)
        vp, wp = self._vw(t + h)
        vm, wm = self._vw(t - h)
        return Reference(v, w, (vp - vm) / (2 * h), (wp - wm) / (2 * h))


TRAJECTORIES = {'paper_sine': PaperSine, 'circle': Circle, 'line': Line, 'figure_eight': FigureEight}


def make_trajectory(spec: dict):
    """Build a trajectory from its scenario dict, e.g. {'type': 'circle', 'v': 1.0, 'w': 0.5}."""
    params = {k: v for k, v in spec.items() if k != 'type'}
    return TRAJECTORIES[spec['type']](**params)
