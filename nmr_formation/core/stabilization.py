"""Point stabilisation of the unicycle by sliding mode on the chained form (paper section 3.1, corrected).

Chained form (paper Eq. 4, correct as printed):
    x0 = th,  x1 = x sin th - y cos th,  x2 = x cos th + y sin th,  u0 = w,  u1 = v
    x0' = u0,  x1' = x2 u0,  x2' = u1 - x1 u0
Law (docs/control.md section 1 derives it; the paper's Eq. 15-16 do not stabilise):
    u0 = -k0 clip(x0, +-eps0)             |w| <= k0 eps0 by construction
    s  = x2 + lam x1/u0                   lam > k0 so that x2 = -lam x1/u0 decays on s = 0
    u1 = x1 u0 - lam x2 - lam k0 chi x1/u0 - a sat(s/phi),   chi = 1 if |x0| <= eps0 else 0
which makes s' = -a sat(s/phi) (plus any matched disturbance, dominated by a).
Guards: an open-loop "kick" rotation when x0(0) ~ 0 with p != 0 (Brockett: w = 0 would freeze), and a
dead-band that stops the robot on arrival.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .config import rate_setting, setting
from .kinematics import wrap


def sat(x: float) -> float:
    return -1.0 if x < -1.0 else (1.0 if x > 1.0 else x)


def chained_form(x: float, y: float, th: float) -> tuple[float, float, float]:
    """(x0, x1, x2) of a pose; x1^2 + x2^2 = x^2 + y^2."""
    c, s = math.cos(th), math.sin(th)
    return wrap(th), x * s - y * c, x * c + y * s


@dataclass
class StabilizerGains:
    k0: float = 5.0          # 1/s, heading rate gain
    eps0: float = 0.5        # rad, heading saturation: |w| <= k0 eps0
    lam: float = 6.0         # 1/s, sliding-surface slope, must exceed k0
    a: float = 6.0           # m/s, switching gain
    phi: float = 0.05        # m, boundary layer
    kick_threshold: float = 1e-3   # rad: below this |x0| with p != 0, rotate open-loop first
    arrive_position: float = 1e-9  # m: dead-band
    arrive_heading: float = 1e-9   # rad


@dataclass(frozen=True)
class StabilizerConfig:
    """stabilizer: the gains a scenario sets (defaults: `StabilizerGains`) and the rate."""
    k0: float = setting(StabilizerGains.k0, 'heading rate gain k0 [1/s]', min=1e-9, dynamic=True)
    eps0: float = setting(StabilizerGains.eps0, 'heading saturation eps0 [rad]: |w| <= k0 eps0', min=1e-9,
                          dynamic=True)
    lam: float = setting(StabilizerGains.lam, 'sliding-surface slope lambda [1/s], > k0', min=1e-9, dynamic=True)
    a: float = setting(StabilizerGains.a, 'switching gain a [m/s]', min=1e-9, dynamic=True)
    phi: float = setting(StabilizerGains.phi, 'boundary layer phi [m]', min=1e-9, dynamic=True)
    rate: float = rate_setting()

    @property
    def gains(self) -> StabilizerGains:
        return StabilizerGains(k0=self.k0, eps0=self.eps0, lam=self.lam, a=self.a, phi=self.phi)


def check_gains(gains: StabilizerGains) -> None:
    """ValueError if the law cannot stabilise with these gains."""
    if gains.lam <= gains.k0:
        raise ValueError(f'lam = {gains.lam} must exceed k0 = {gains.k0} (else x2 diverges on s = 0)')


class ChainedFormSMC:
    """Sliding-mode point stabiliser to the origin (0, 0, 0).  Call with a pose, get (v, w, s)."""

    def __init__(self, gains: StabilizerGains | None = None):
        self.g = gains or StabilizerGains()
        check_gains(self.g)
        self.kicking = False
        self._started = False

    def set_gains(self, gains: StabilizerGains) -> None:
        """New gains from the next call on; the kick state stays (the law has no other state)."""
        check_gains(gains)
        self.g = gains

    def reset(self) -> None:
        self.kicking = False
        self._started = False

    def __call__(self, x: float, y: float, th: float) -> tuple[float, float, float]:
        g = self.g
        x0, x1, x2 = chained_form(x, y, th)
        p = math.hypot(x, y)
        if not self._started:
            self._started = True
            self.kicking = abs(x0) < g.kick_threshold and p > g.arrive_position
        if self.kicking:
            if abs(x0) < g.eps0:
                return 0.0, g.k0 * g.eps0, math.nan
            self.kicking = False
        if p < g.arrive_position and abs(x0) < g.arrive_heading:
            return 0.0, 0.0, 0.0                              # arrived: dead-band
        if x0 == 0.0:                                         # w = 0 would freeze x1/u0: rotate first
            self.kicking = True
            return 0.0, g.k0 * g.eps0, math.nan
        u0 = -g.k0 * min(max(x0, -g.eps0), g.eps0)
        chi = 1.0 if abs(x0) <= g.eps0 else 0.0
        ratio = x1 / u0
        s = x2 + g.lam * ratio
        u1 = x1 * u0 - g.lam * x2 - g.lam * g.k0 * chi * ratio - g.a * sat(s / g.phi)
        return u1, u0, s
