"""The headless reference vectorised over robots: `core.step`'s sample step on arrays of a whole fleet.

`sim._simulate_formation` runs the formation task robot by robot with the functions of `core.step`, the
readable specification that the lockstep nodes share.  `run_fleet` computes the same thing for a whole
population at once: every quantity of that loop becomes an array over robots, so that one sample costs a
fixed number of numpy operations (about 100 on arrays of followers, 20 on stages x robots for the plant)
whatever the size of the fleet.  The population (`FleetSpec`) is the robots of one or more formation
scenarios that share a time grid and a law: a batch of scenarios (`nmr_formation.batch`) is one bigger
fleet, each scenario's leaders driven by their own precomputed commands.

Ordering.  At t_k a follower's observer and law use the poses measured at t_k and the commands applied
over the previous interval (its own and, in state feedback, its parent's), never an output of its parent at
the same instant, so no order over the digraph is needed: all followers are one array, at any depth.

Equality.  Each expression is the per-robot one with the same operands in the same order, elementwise
(IEEE arithmetic is the same on a float and on an array element), the RK4/Simpson sum is the same
sequential `core.step.held_sum`, the noise comes from the same per-robot generators in the same order
(`MeasurementNoise.draws`), and the observers' coefficients are `DiscreteHGO`'s own.  So the result equals
the per-robot loop to the last bit wherever numpy's elementwise cos, sin, arctan2, exp and fmod are the C
library's (as here; test/test_fleet_sim.py checks 1e-12 on every shipped formation file and more).  Two
per-robot operations are Python's own and are reproduced exactly: `math.remainder` (the parent-velocity
observer's heading unwrap, `remainder`) and `math.hypot` (the desai baseline's distance, one Python call per
follower and sample: that law is a baseline, not the one to scale).

numpy only, no ROS.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .kinematics import TWO_PI, scaled, wrap
from .observer import DiscreteHGO, hgo_step
from .step import _eta, _grid, held_sum

ROBOT_COLUMNS = ('x', 'y', 'theta', 'v', 'w')
FOLLOWER_COLUMNS = ('e_x', 'e_y', 'e_theta', 's_x', 's_y')
ESTIMATE_COLUMNS = {'extended': ('sigma_x', 'sigma_y'), 'parent_velocity': ('v_parent_hat', 'w_parent_hat')}
NOISE_BLOCK = 256           # samples of noise drawn per generator call


@dataclass
class FleetSpec:
    """A population of R robots: rows [0, S) are leaders, rows [S, R) followers (F = R - S of them).

    Per-follower parameters are (F,) arrays in follower order (follower f is row S + f)."""
    T: float                    # control period [s]
    n: int                      # samples t_k = k T, k = 0 .. n - 1
    plant_dt: float
    latency: float              # pose -> command delay [s] (core.step.plant_step)
    law: str                    # 'ism', 'ism_world' or 'desai' (core.formation.LAWS)
    observer: str | None        # None (state feedback), 'extended' or 'parent_velocity'
    disturbance: object         # eta(t) at amplitude 1 (core.kinematics.make_disturbance) or None
    pose: np.ndarray            # (R, 3) initial (x, y, theta)
    disturbed: np.ndarray       # (R,) bool
    noise: list                 # R MeasurementNoise (core.step.robot_noise)
    leader_cmd: np.ndarray      # (n, S, 2) the leaders' (v, w), limits applied
    parent: np.ndarray          # (F,) int: each follower's parent row
    separation: np.ndarray      # L [m]
    bearing: np.ndarray         # psi [rad]
    offset: np.ndarray          # d [m]
    k1: np.ndarray              # FormationGains, one entry per follower
    k2: np.ndarray
    a: np.ndarray
    boundary_layer: np.ndarray
    reaching: np.ndarray
    damping: np.ndarray
    anti_windup_tau: np.ndarray
    desai_k1: np.ndarray
    desai_k2: np.ndarray
    v_max: np.ndarray           # limits (inf = unlimited)
    w_max: np.ndarray
    observer_eps: np.ndarray    # observer epsilon [s] and estimate bounds (core.observer.observer_bounds)
    v_bound: np.ndarray
    w_bound: np.ndarray
    s_bound: np.ndarray
    amplitude: np.ndarray | None = None     # (R,) each robot's factor on eta (kinematics.scaled); None = 1

    @property
    def leaders(self) -> int:
        return self.leader_cmd.shape[1]

    def recorded_floats(self) -> int:
        """How many float64 the run records (its result arrays), known before it starts."""
        followers = len(self.parent)
        per_follower = len(FOLLOWER_COLUMNS) + (2 if self.observer else 0)
        return self.n * (len(ROBOT_COLUMNS) * len(self.pose) + per_follower * followers)


def remainder(x, y: float):
    """`math.remainder(x, y)` elementwise, as CPython computes it (m_remainder): exact, ties to even."""
    x = np.asarray(x, dtype=float)
    absx, absy = np.abs(x), abs(y)
    with np.errstate(invalid='ignore'):
        m = np.fmod(absx, absy)
        c = absy - m
        r = np.where(m < c, m, np.where(m > c, -c, m - 2.0 * np.fmod(0.5 * (absx - m), absy)))
    return np.copysign(1.0, x) * r


def _hypot(px, py):
    """math.hypot elementwise (CPython's own algorithm, not the C library's hypot that np.hypot calls)."""
    return np.array([math.hypot(a, b) for a, b in zip(px.tolist(), py.tolist())], dtype=float)


def _clip(x, bound):
    """observer._clip / stabilization.sat / Limits.clip on arrays: min(max(x, -bound), bound)."""
    return np.minimum(np.maximum(x, -bound), bound)


def _rows(mask: np.ndarray):
    """A selector of the True rows of `mask`: None if none, a slice if they are contiguous, else indices."""
    idx = np.flatnonzero(mask)
    if idx.size == 0:
        return None
    if idx[-1] - idx[0] + 1 == idx.size:
        return slice(int(idx[0]), int(idx[-1]) + 1)
    return idx


def _same(values: np.ndarray):
    """A float when every entry is the same (scalar operations are cheaper and give the same bits)."""
    values = np.asarray(values, dtype=float)
    return float(values[0]) if values.size and np.all(values == values[0]) else values


class _Measurements:
    """The measured poses of a sample: each robot's pose plus its own noise stream's next draw."""

    def __init__(self, noises, n: int):
        active = np.array([nz.active for nz in noises], dtype=bool)
        self.sel = _rows(active)
        self.noises = [nz for nz in noises if nz.active]
        self.pos = np.array([nz.position_std for nz in self.noises])
        self.head = np.array([nz.heading_std for nz in self.noises])
        self.n, self.buf, self.start = n, None, 0

    def __call__(self, state: np.ndarray, k: int) -> np.ndarray:
        if self.sel is None:
            return state
        off = k - self.start
        if self.buf is None or off >= len(self.buf):
            m = min(NOISE_BLOCK, self.n - k)
            self.buf = np.stack([nz.draws(m) for nz in self.noises], axis=1)       # (m, active, 3)
            self.start, off = k, 0
        d = self.buf[off]
        meas = state.copy()
        rows = state[self.sel]
        meas[self.sel, 0] = rows[:, 0] + self.pos * d[:, 0]
        meas[self.sel, 1] = rows[:, 1] + self.pos * d[:, 1]
        meas[self.sel, 2] = rows[:, 2] + self.head * d[:, 2]
        return meas


class _HGO:
    """DiscreteHGO.update on arrays: one channel of every follower's observer."""

    def __init__(self, coef):
        self.coef = coef

    def reset(self, y0: np.ndarray) -> None:
        self.q, self.p, self.y_prev = y0.copy(), np.zeros_like(y0), y0.copy()

    def update(self, y: np.ndarray, T: float, known_input=0.0) -> np.ndarray:
        self.q, self.p = hgo_step(self.coef, self.q, self.p, self.y_prev, y, T, known_input)
        self.y_prev = y
        return self.p


def _coefficients(eps: np.ndarray, T: float):
    """DiscreteHGO's exact-discretisation coefficients for each follower's epsilon (floats when all equal)."""
    cache = {}
    per = [cache.setdefault(e, DiscreteHGO(e)._coefficients(T)) for e in np.asarray(eps, dtype=float).tolist()]
    if not per:
        return DiscreteHGO(1.0)._coefficients(T)
    return tuple(tuple(_same([c[g][i] for c in per]) for i in range(len(per[0][g]))) for g in range(4))


class _Plant:
    """core.step.plant_step for every robot at once: (M stages, R robots) arrays, the same sums."""

    def __init__(self, spec: FleetSpec):
        self.dt, self.latency, self.dist = spec.plant_dt, spec.latency, spec.disturbance
        self.dis = _rows(spec.disturbed) if spec.disturbance is not None else None
        self.amp = None             # (1, disturbed robots) amplitudes, None when all are 1 (eta as it is)
        if self.dis is not None and spec.amplitude is not None:
            amp = np.asarray(spec.amplitude, dtype=float)[self.dis]
            if not np.all(amp == 1.0):
                self.amp = amp[None, :]

    def _integrate(self, state, v, w, t0: float, interval: float):
        tau, weights = _grid(interval, self.dt)
        tau_c, wt = tau[:, None], weights[:, None]
        th0 = state[:, 2]
        th = th0 + w * tau_c
        c, s = np.cos(th), np.sin(th)
        fx, fy = v * c, v * s
        if self.dis is not None:
            ex, ey = _eta(self.dist, t0, interval, self.dt, tau)
            ex, ey, d = ex[:, None], ey[:, None], self.dis
            if self.amp is not None:        # ScaledDisturbance's product, one amplitude per robot
                ex, ey = scaled(self.amp, ex), scaled(self.amp, ey)
            cd, sd = c[:, d], s[:, d]
            fx[:, d] = fx[:, d] - (cd * ex - sd * ey)
            fy[:, d] = fy[:, d] - (sd * ex + cd * ey)
        out = np.empty_like(state)
        out[:, 0] = state[:, 0] + held_sum(fx * wt)
        out[:, 1] = state[:, 1] + held_sum(fy * wt)
        out[:, 2] = th0 + w * interval
        return out

    def step(self, state, applied, cmd, t: float, T: float):
        delay = min(self.latency, T)
        if delay > 0:
            state = self._integrate(state, applied[:, 0], applied[:, 1], t, delay)
        if delay < T:
            state = self._integrate(state, cmd[:, 0], cmd[:, 1], t + delay, T - delay)
        return state


def run_fleet(spec: FleetSpec, guard=None) -> dict:
    """Simulate the population: {'x', 'y', 'theta' (wrapped), 'v', 'w': (n, R); 'e_x', 'e_y', 'e_theta',
    's_x', 's_y' and the observer's two estimate columns (output feedback): (n, F)}, column r of an array
    being robot row r (or follower f): a robot's series is a column view, no copy.  `guard(k, ex, ey)`, if
    given, sees every sample's errors (followers in order) before they are recorded and may raise to stop."""
    S, R, n, T = spec.leaders, len(spec.pose), spec.n, spec.T
    F = R - S
    if spec.observer == 'extended' and spec.law != 'ism':
        raise ValueError("the extended observer's estimate is in the body frame: use law 'ism'")
    fol, par = slice(S, R), np.asarray(spec.parent, dtype=int)
    L, psi, d = spec.separation, spec.bearing, spec.offset
    k1, k2, a, eps, q = (_same(x) for x in (spec.k1, spec.k2, spec.a, spec.boundary_layer, spec.reaching))
    dd = _same(spec.damping * spec.damping)
    aw1, aw2 = _same(spec.k1 * spec.anti_windup_tau), _same(spec.k2 * spec.anti_windup_tau)
    kL, kpsi = _same(spec.desai_k1), _same(spec.desai_k2)
    v_max, w_max = _same(spec.v_max), _same(spec.w_max)
    law, observer = spec.law, spec.observer

    measure, plant = _Measurements(spec.noise, n), _Plant(spec)
    if observer is not None:
        coef = _coefficients(spec.observer_eps, T)
        channels = [_HGO(coef) for _ in range(3 if observer == 'parent_velocity' else 2)]
        v_b, w_b, s_b = _same(spec.v_bound), _same(spec.w_bound), _same(spec.s_bound)
        th_unwrapped = None
    rec = {name: np.empty((n, R)) for name in ROBOT_COLUMNS}
    frec = {name: np.empty((n, F)) for name in FOLLOWER_COLUMNS + ESTIMATE_COLUMNS.get(observer, ())}
    est_names = ESTIMATE_COLUMNS.get(observer, ())
    if law == 'desai':
        frec['s_x'][:] = 0.0
        frec['s_y'][:] = 0.0

    state = np.array(spec.pose, dtype=float).reshape(R, 3)
    applied = np.zeros((R, 2))
    z1 = z2 = None
    for k in range(n):
        t = k * T
        meas = measure(state, k)
        own, parent = meas[fol], meas[par]
        xj, yj, thj = own[:, 0], own[:, 1], own[:, 2]
        xi, yi, thi = parent[:, 0], parent[:, 1], parent[:, 2]
        # core.formation.offset_point_error
        ang = thi + psi
        ca, sa = np.cos(ang), np.sin(ang)
        cj, sj = np.cos(thj), np.sin(thj)
        rx = xi + L * ca - xj - d * cj
        ry = yi + L * sa - yj - d * sj
        ex = cj * rx + sj * ry
        ey = -sj * rx + cj * ry
        eth = wrap(thi - thj)

        # core.step.observer_step
        lumped = pv = None
        if observer == 'extended':
            if k == 0:
                channels[0].reset(ex)
                channels[1].reset(ey)
                lumped = (np.zeros(F), np.zeros(F))
            else:
                own_v, own_w = applied[fol, 0], applied[fol, 1]
                known0, known1 = -own_v + ey * own_w, -(ex + d) * own_w        # formation.input_term
                lumped = (_clip(channels[0].update(ex, T, known0), s_b),
                          _clip(channels[1].update(ey, T, known1), s_b))
            est = lumped
        elif observer == 'parent_velocity':
            if k == 0:
                th_unwrapped = thi.copy()
                for ch, y0 in zip(channels, (xi, yi, th_unwrapped)):
                    ch.reset(y0)
                pv = (np.zeros(F), np.zeros(F))
            else:
                th_unwrapped = th_unwrapped + remainder(thi - th_unwrapped, TWO_PI)
                px = channels[0].update(xi, T)
                py = channels[1].update(yi, T)
                pth = channels[2].update(th_unwrapped, T)
                pv = (_clip(px * np.cos(thi) + py * np.sin(thi), v_b), _clip(pth, w_b))
            est = pv
        else:
            pv = (applied[par, 0], applied[par, 1])

        # core.step.controller_step -> FormationController.update
        if law == 'desai':
            vi, wi = pv
            px_ = xj + d * cj - xi
            py_ = yj + d * sj - yi
            Lm = _hypot(px_, py_)
            psi_m = wrap(np.arctan2(py_, px_) - thi)
            gamma = thi + psi_m - thj
            rho1 = kL * (L - Lm) + vi * np.cos(psi_m)
            rho2 = kpsi * wrap(psi - psi_m) + wi - vi * np.sin(psi_m) / np.maximum(Lm, 1e-6)
            cg, sg = np.cos(gamma), np.sin(gamma)
            v = cg * rho1 - Lm * sg * rho2
            w = (sg * rho1 + Lm * cg * rho2) / d
            vc, wc = _clip(v, v_max), _clip(w, w_max)
        else:
            if law == 'ism':
                if lumped is not None:
                    F0, F1 = lumped
                else:
                    vi, wi = pv
                    F0 = vi * np.cos(eth) - L * wi * np.sin(psi + eth)
                    F1 = vi * np.sin(eth) + L * wi * np.cos(psi + eth)
                err0, err1 = ex, ey
            else:                                                   # ism_world: r in the world frame
                vi, wi = pv
                F0 = vi * np.cos(thi) - L * wi * sa
                F1 = vi * np.sin(thi) + L * wi * ca
                err0, err1 = rx, ry
            if z1 is None:                                          # ISM initialisation: s(0) = 0
                z1, z2 = -err0 / k1, -err1 / k2
            s0, s1 = err0 + k1 * z1, err1 + k2 * z2
            rho0 = F0 + k1 * err0 + a * _clip(s0 / eps, 1.0) + q * s0
            rho1 = F1 + k2 * err1 + a * _clip(s1 / eps, 1.0) + q * s1
            if law == 'ism':
                D = ex + d
                w = rho1 * D / (D * D + dd)
                v = rho0 + ey * w
            else:
                v = cj * rho0 + sj * rho1
                w = (-sj * rho0 + cj * rho1) / d
            vc, wc = _clip(v, v_max), _clip(w, w_max)
            clipped = (vc != v) | (wc != w)
            inc1, inc2 = T * err0, T * err1
            if clipped.any():                                       # anti-windup: pull s back to 0
                inc1 = np.where(clipped, T * (-s0 / aw1), inc1)
                inc2 = np.where(clipped, T * (-s1 / aw2), inc2)
            z1, z2 = z1 + inc1, z2 + inc2
            frec['s_x'][k] = s0
            frec['s_y'][k] = s1

        if guard is not None:
            guard(k, ex, ey)
        cmd = np.empty((R, 2))
        cmd[:S] = spec.leader_cmd[k]
        cmd[fol, 0] = vc
        cmd[fol, 1] = wc
        rec['x'][k] = state[:, 0]
        rec['y'][k] = state[:, 1]
        rec['theta'][k] = state[:, 2]
        rec['v'][k] = cmd[:, 0]
        rec['w'][k] = cmd[:, 1]
        frec['e_x'][k] = ex
        frec['e_y'][k] = ey
        frec['e_theta'][k] = eth
        for name, value in zip(est_names, est if observer else ()):
            frec[name][k] = value
        state = plant.step(state, applied, cmd, t, T)
        applied = cmd

    out = {**rec, **frec}
    out['theta'] = wrap(out['theta'])
    return out
