"""Kinematic unicycle x' = v cos th, y' = v sin th, th' = w, with limits, slip disturbance and noise.

The plant integrator is classical RK4 at a fixed step.  Between two control samples the inputs (v, w) are
held (zero-order hold) and the only other input is the slip disturbance, which moves the position but not
the heading.  So th(t) = th0 + w (t - t0) exactly (RK4 is exact for it), the position equations do not feed
back into th, and an RK4 step reduces to Simpson's rule on a known function of time:

    p(t+h) = p(t) + h/6 (f(t) + 4 f(t+h/2) + f(t+h)),   f(t) = v h(th(t)) + slip(t, th(t)).

`integrate_held` evaluates exactly those RK4 steps, vectorised over all robots and all sub-steps of the hold
interval, which is what makes a 30 s, 5-robot run at a 1 ms step cheap.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * math.pi


def wrap(angle):
    """Map an angle (float or numpy array) to [-pi, pi)."""
    return (angle + math.pi) % TWO_PI - math.pi


@dataclass(frozen=True)
class Limits:
    """Actuator limits |v| <= v_max [m/s], |w| <= w_max [rad/s]; inf means unlimited."""
    v_max: float = math.inf
    w_max: float = math.inf

    @property
    def active(self) -> bool:
        return math.isfinite(self.v_max) or math.isfinite(self.w_max)

    def clip(self, v: float, w: float) -> tuple[float, float, bool]:
        """Clip (v, w); also say whether anything was clipped."""
        vc = min(max(v, -self.v_max), self.v_max)
        wc = min(max(w, -self.w_max), self.w_max)
        return vc, wc, (vc != v or wc != w)


def paper_disturbance(t):
    """The paper's additive disturbance eta(t) = (0.01/(2+t), 0.01/(1 + 1/(t+1))) (section 4.4.2).

    The second component equals 0.01 (t+1)/(t+2), which tends to 0.01 and does not vanish.  Both stay
    below the switching gain a = 0.11, as the design needs.
    """
    t = np.asarray(t, dtype=float)
    return np.stack([0.01 / (2.0 + t), 0.01 * (t + 1.0) / (t + 2.0)], axis=-1)


def no_disturbance(t):
    t = np.asarray(t, dtype=float)
    return np.zeros(t.shape + (2,))


DISTURBANCES = {'paper': paper_disturbance, 'none': no_disturbance}
# sup over t >= 0 of |eta(t)| [m/s]: the speed a disturbance adds to a robot's (paper: |eta_1| <= 0.005,
# |eta_2| < 0.01) at amplitude 1; the jump check of core.plausibility allows for it (`disturbance_speed`)
DISTURBANCE_SPEED = {'paper': math.hypot(0.005, 0.01), 'none': 0.0}


def scaled(amplitude, eta):
    """The slip of a robot at `amplitude` (disturbance.amplitude, dimensionless) from eta(t) at amplitude 1:
    `amplitude * eta`, elementwise.  The one definition of the factor: `ScaledDisturbance` applies it for one
    robot, core.fleet for an array of robots (each with its own amplitude), the same product bit for bit."""
    return amplitude * eta


@dataclass(frozen=True)
class ScaledDisturbance:
    """eta(t) of DISTURBANCES[kind] times `amplitude`; compared and hashed by value (core.step caches the
    stage values of a disturbance function)."""
    kind: str
    amplitude: float

    def __call__(self, t):
        return scaled(self.amplitude, DISTURBANCES[self.kind](t))


def make_disturbance(kind: str, amplitude: float = 1.0):
    """The slip disturbance eta(t) of a robot: DISTURBANCES[kind] scaled by `amplitude` (>= 0), or None when
    it is zero (kind 'none' or amplitude 0: an undisturbed robot).  At amplitude 1 it is DISTURBANCES[kind]
    itself.  What every simulator applies: sim (both engines, batch), robot_sim, the lockstep sims."""
    amplitude = float(amplitude)
    if kind not in DISTURBANCES:
        raise ValueError(f"disturbance '{kind}' is not one of {', '.join(DISTURBANCES)}")
    if not (math.isfinite(amplitude) and amplitude >= 0.0):
        raise ValueError(f'disturbance amplitude must be finite and >= 0, got {amplitude!r}')
    if kind == 'none' or amplitude == 0.0:
        return None
    return DISTURBANCES[kind] if amplitude == 1.0 else ScaledDisturbance(kind, amplitude)


def disturbance_speed(kind: str, amplitude: float = 1.0) -> float:
    """sup over t >= 0 of |eta(t)| [m/s] of `make_disturbance(kind, amplitude)`."""
    return float(amplitude) * DISTURBANCE_SPEED[kind]


def unicycle_rhs(state, v, w, eta=(0.0, 0.0)):
    """Time derivative of [x, y, th] with body-frame slip eta entering as p' += -R(th) eta.

    The sign makes a follower's own offset-point error receive exactly +eta (see docs/control.md).
    """
    x, y, th = state
    c, s = math.cos(th), math.sin(th)
    ex, ey = eta
    return np.array([v * c - (c * ex - s * ey), v * s - (s * ex + c * ey), w])


def rk4_step(f, t: float, x: np.ndarray, h: float) -> np.ndarray:
    """One classical Runge-Kutta 4 step of x' = f(t, x)."""
    k1 = f(t, x)
    k2 = f(t + h / 2, x + h / 2 * k1)
    k3 = f(t + h / 2, x + h / 2 * k2)
    k4 = f(t + h, x + h * k3)
    return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def steps_per_period(period: float, plant_dt: float):
    """How many plant steps of `plant_dt` make one `period` [s]; None if that is not a whole number (>= 1)."""
    steps = round(period / plant_dt)
    if steps < 1 or abs(steps * plant_dt - period) > 1e-9:
        return None
    return steps


def integrate_held(states: np.ndarray, v: np.ndarray, w: np.ndarray, t0: float, interval: float,
                   dt: float, disturbance=None, disturbed: np.ndarray | None = None) -> np.ndarray:
    """Advance N robots over one hold interval with RK4 sub-steps of (about) `dt`.

    states: (N, 3) [x, y, th]; v, w: (N,) held inputs; disturbance(t) -> (..., 2) body-frame slip applied to
    the robots where `disturbed` is True.  Returns the new (N, 3) states (th not wrapped).
    """
    n_sub = max(1, int(round(interval / dt)))
    h = interval / n_sub
    # times of the RK4 stages: t0 + k h/2, k = 0 .. 2 n_sub
    tau = np.arange(2 * n_sub + 1) * (h / 2)
    th = states[:, 2:3] + w[:, None] * tau[None, :]              # (N, 2n+1), exact
    c, s = np.cos(th), np.sin(th)
    fx = v[:, None] * c
    fy = v[:, None] * s
    if disturbance is not None and disturbed is not None and disturbed.any():
        eta = disturbance(t0 + tau)                              # (2n+1, 2)
        mask = disturbed[:, None].astype(float)
        fx = fx - mask * (c * eta[:, 0] - s * eta[:, 1])
        fy = fy - mask * (s * eta[:, 0] + c * eta[:, 1])
    # Simpson weights 1, 4, 2, 4, ..., 2, 4, 1 (times h/6) == n_sub RK4 steps
    weights = np.full(2 * n_sub + 1, 2.0)
    weights[1::2] = 4.0
    weights[0] = weights[-1] = 1.0
    weights *= h / 6
    out = states.copy()
    out[:, 0] += fx @ weights
    out[:, 1] += fy @ weights
    out[:, 2] += w * interval
    return out


@dataclass
class MeasurementNoise:
    """Additive Gaussian noise on measured poses (seeded, so runs repeat)."""
    position_std: float = 0.0      # m
    heading_std: float = 0.0       # rad
    seed: int = 0

    def __post_init__(self):
        self._rng = np.random.default_rng(self.seed)

    @property
    def active(self) -> bool:
        return self.position_std > 0.0 or self.heading_std > 0.0

    def draws(self, n: int) -> np.ndarray:
        """The (n, 3) standard normals the next n `apply` calls would use (the same stream, drawn at once)."""
        return self._rng.standard_normal((n, 3))

    def apply(self, pose):
        if not self.active:
            return tuple(pose)
        n = self._rng.standard_normal(3)
        return (pose[0] + self.position_std * n[0], pose[1] + self.position_std * n[1],
                pose[2] + self.heading_std * n[2])


def predict_pose(pose, v: float, w: float, dt: float) -> tuple[float, float, float]:
    """Pose after `dt` seconds of constant (v, w): the exact unicycle arc (a line when w ~ 0).

    Nodes use it to bring poses sampled at different instants to one instant before forming an error,
    so that the age of a message does not show up as a formation error.
    """
    x, y, th = pose
    if dt == 0.0:
        return x, y, th
    dth = w * dt
    if abs(dth) < 1e-9:
        return x + v * dt * math.cos(th), y + v * dt * math.sin(th), th
    r = v / w
    return x + r * (math.sin(th + dth) - math.sin(th)), y - r * (math.cos(th + dth) - math.cos(th)), th + dth
