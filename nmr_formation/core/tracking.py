"""Trajectory tracking by sliding mode (paper section 3.2, corrected).

Error in the robot frame (paper Eq. 22, correct): ex = c dx + s dy, ey = -s dx + c dy, eth = wrap(th - thr),
with (dx, dy) = p - p_r and c, s = cos th, sin th.  Its dynamics (Eq. 23, correct):
    ex' = w ey + v - vr cos eth,   ey' = -w ex + vr sin eth,   eth' = w - wr
Surfaces s1 = ex, s2 = eth + atan(vr ey) (Eq. 25).  With q = 1 + (vr ey)^2, bv = ey/q, by = vr/q:
    s2' = w - wr + bv vr' + by (-w ex + vr sin eth)
Requiring s' = -K sat(s/phi) (K > 0; the paper's -8 is a sign slip):
    v = vr cos eth - w ey - K1 sat(s1/phi)                                      (exact for any w)
    w (1 - by ex) = wr - bv vr' - by vr sin eth - K2 sat(s2/phi) =: num
The factor D = 1 - by ex can vanish; the "hybrid" law divides by D only while D >= d_min and otherwise
uses num alone, treating -by ex w as a perturbation that vanishes once s1 is in its layer.
On s = 0, ey' = -vr^2 ey / sqrt(1 + vr^2 ey^2): tracking needs vr != 0.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .config import rate_setting, setting
from .kinematics import wrap
from .stabilization import sat


@dataclass
class TrackerGains:
    k1: float = 8.0
    k2: float = 8.0
    phi: float = 1.0          # boundary layer (the paper's unit saturation)
    d_min: float = 0.5        # divide by D = 1 - by ex only while D >= d_min


@dataclass(frozen=True)
class TrackerConfig:
    """tracker: the gains a scenario sets (defaults: `TrackerGains`) and the rate."""
    k1: float = setting(TrackerGains.k1, 'gain K1 of s1 = e_x', min=1e-9, dynamic=True)
    k2: float = setting(TrackerGains.k2, 'gain K2 of s2 = e_theta + atan(v_r e_y)', min=1e-9, dynamic=True)
    phi: float = setting(TrackerGains.phi, 'boundary layer phi', min=1e-9, dynamic=True)
    d_min: float = setting(TrackerGains.d_min, 'divide by D = 1 - b_y e_x only while D >= d_min', min=1e-9,
                           dynamic=True)
    rate: float = rate_setting()

    @property
    def gains(self) -> TrackerGains:
        return TrackerGains(k1=self.k1, k2=self.k2, phi=self.phi, d_min=self.d_min)


def tracking_error(pose, ref_pose) -> tuple[float, float, float]:
    x, y, th = pose
    xr, yr, thr = ref_pose
    c, s = math.cos(th), math.sin(th)
    dx, dy = x - xr, y - yr
    return c * dx + s * dy, -s * dx + c * dy, wrap(th - thr)


class SlidingModeTracker:
    """Call with the robot pose, the reference pose and (vr, vr_dot, wr); get (v, w, (s1, s2), e)."""

    def __init__(self, gains: TrackerGains | None = None):
        self.g = gains or TrackerGains()

    def __call__(self, pose, ref_pose, vr: float, vr_dot: float, wr: float):
        g = self.g
        ex, ey, eth = tracking_error(pose, ref_pose)
        q = 1.0 + (vr * ey) ** 2
        bv, by = ey / q, vr / q
        s1, s2 = ex, eth + math.atan(vr * ey)
        num = wr - bv * vr_dot - by * vr * math.sin(eth) - g.k2 * sat(s2 / g.phi)
        d = 1.0 - by * ex
        w = num / d if d >= g.d_min else num
        v = vr * math.cos(eth) - w * ey - g.k1 * sat(s1 / g.phi)
        return v, w, (s1, s2), (ex, ey, eth)
