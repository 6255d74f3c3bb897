"""One robot's share of a sample step: the computation the headless reference and the lockstep nodes share.

The headless simulator (`nmr_formation.sim`) and the ROS nodes in lockstep mode (`simulation.clock:
lockstep`, docs/interfaces.md) call exactly these functions with exactly these argument shapes, so that a
distributed lockstep run performs the same floating-point operations as the reference and its poses,
commands and errors are equal to it bit for bit:

* `robot_noise(pos_std, heading_std, seed, index)`: one measurement-noise stream per robot, seeded with
  `seed + index` (as the wall-clock sims always were), drawn once per sample and robot;
* `plant_step(state, applied, cmd, t, T, ...)`: one robot over one hold interval [t, t + T], the state a
  tuple (x, y, theta): `integrate_one`, the RK4 steps of `core.kinematics.integrate_held` for one robot,
  with the optional pose -> command latency.  Its Simpson sum is `held_sum`, in index order, which the
  vectorised engine (`core.fleet`) repeats over an array of robots bit for bit (np.dot's BLAS order
  depends on the array's shape and differs in the last bits, which the high-gain observers amplify to
  ~1e-9 m);
* `observer_step` / `controller_step`: a follower's observer and law on the samples of one instant.

numpy only, no ROS.
"""
from __future__ import annotations

import numpy as np

from .formation import FormationOutput, input_term, offset_point_error
from .kinematics import MeasurementNoise

_GRIDS: dict = {}          # (interval, dt) -> (tau, Simpson weights): the same for every call of a run
_ETA: dict = {}            # (disturbance, t0, interval, dt) -> eta at the stage times, shared by the robots
_ETA_KEEP = 64


def robot_noise(position_std: float, heading_std: float, seed: int, index: int) -> MeasurementNoise:
    """The measurement noise of robot number `index` (0 = the leader, then the followers parents-first)."""
    return MeasurementNoise(position_std, heading_std, int(seed) + int(index))


def _grid(interval: float, dt: float):
    key = (interval, dt)
    grid = _GRIDS.get(key)
    if grid is None:
        n_sub = max(1, int(round(interval / dt)))
        h = interval / n_sub
        tau = np.arange(2 * n_sub + 1) * (h / 2)
        weights = np.full(2 * n_sub + 1, 2.0)
        weights[1::2] = 4.0
        weights[0] = weights[-1] = 1.0
        weights *= h / 6
        grid = _GRIDS[key] = (tau, weights)
    return grid


def _eta(disturbance, t0: float, interval: float, dt: float, tau):
    key = (disturbance, t0, interval, dt)
    eta = _ETA.get(key)
    if eta is None:
        if len(_ETA) >= _ETA_KEEP:
            _ETA.clear()
        e = disturbance(t0 + tau)
        eta = _ETA[key] = (np.ascontiguousarray(e[:, 0]), np.ascontiguousarray(e[:, 1]))
    return eta


def held_sum(terms):
    """The sum of `terms` down its first axis, in index order: a scalar for one robot's (M,) stage terms,
    one value per robot for (M, N).  One robot: np.add.accumulate, sequential by definition (np.sum is
    pairwise along a contiguous axis, np.dot follows BLAS blocking: both differ in the last bits); N > 1
    robots: np.add.reduce down axis 0, which adds row after row, the same sequence (and ~20x faster than
    accumulating down a strided axis).  test/test_fleet_sim.py holds the two to the same bits."""
    if terms.ndim == 1 or terms.shape[1] == 1:
        return np.add.accumulate(terms, axis=0)[-1]
    return np.add.reduce(terms, axis=0)


def integrate_one(state, v: float, w: float, t0: float, interval: float, dt: float, disturbance=None,
                  disturbed: bool = False) -> tuple[float, float, float]:
    """One robot (x, y, theta) over a hold interval of (v, w): the RK4 sub-steps of about `dt` of
    `integrate_held` (Simpson's rule on the exact heading), for one robot; theta is not wrapped."""
    tau, weights = _grid(interval, dt)
    x, y, th0 = state
    th = th0 + w * tau
    c, s = np.cos(th), np.sin(th)
    fx, fy = v * c, v * s
    if disturbance is not None and disturbed:
        ex, ey = _eta(disturbance, t0, interval, dt, tau)
        fx = fx - (c * ex - s * ey)
        fy = fy - (s * ex + c * ey)
    return (float(x + held_sum(fx * weights)), float(y + held_sum(fy * weights)),
            float(th0 + w * interval))


def plant_step(state, applied, cmd, t: float, T: float, plant_dt: float, latency: float = 0.0,
               disturbance=None, disturbed: bool = False) -> tuple[float, float, float]:
    """The state (x, y, theta) of one robot at t + T from its state at t: the command `applied` before
    acts for min(latency, T), then `cmd` for the rest of the interval (held, RK4 at plant_dt)."""
    delay = min(latency, T)
    if delay > 0:
        state = integrate_one(state, float(applied[0]), float(applied[1]), t, delay, plant_dt, disturbance,
                              disturbed)
    if delay < T:
        state = integrate_one(state, float(cmd[0]), float(cmd[1]), t + delay, T - delay, plant_dt, disturbance,
                              disturbed)
    return state


def observer_step(observer, extended: bool, own, parent, own_applied, geometry, T: float) -> tuple[float, float]:
    """One observer update on the measured poses of one instant: HGO-B (`extended`) on the error with the
    follower's own input applied over the last interval, else HGO-A on the parent's pose."""
    if extended:
        e = offset_point_error(own, parent, geometry)
        return observer.update(e, input_term(e, own_applied[0], own_applied[1], geometry), T)
    return observer.update(parent, T)


def controller_step(controller, output: bool, extended: bool, own, parent, parent_applied, estimate,
                    T: float) -> FormationOutput:
    """One formation-law update: state feedback with the parent's applied (v, w) over the last interval,
    output feedback with the observer's estimate (sigma for HGO-B, the parent's (v, w) for HGO-A)."""
    if not output:
        return controller.update(own, parent, T, parent_velocity=(parent_applied[0], parent_applied[1]))
    if extended:
        return controller.update(own, parent, T, lumped=estimate)
    return controller.update(own, parent, T, parent_velocity=estimate)


# -- a node's state between two steps, as plain JSON-able data (the lockstep snapshots: docs/interfaces.md) --
# Floats go through JSON as repr() (Python's json), which round-trips every float64 exactly, NaN and inf
# included; the noise stream is numpy's bit-generator state (integers), so a restored stream draws the very
# numbers the lost one would have.

def noise_state(noise) -> dict | None:
    """The position of a robot's measurement-noise stream (None: no noise, nothing is drawn)."""
    return noise._rng.bit_generator.state if noise.active else None


def set_noise_state(noise, state) -> None:
    if state is not None:
        noise._rng.bit_generator.state = state


def controller_state(controller) -> dict:
    """The formation law's memory: the ISM integral z (None before the first update or after a reset)."""
    return {'z': None if controller.z is None else [float(q) for q in controller.z]}


def set_controller_state(controller, state: dict) -> None:
    z = state['z']
    controller.z = None if z is None else [float(q) for q in z]


def observer_state(observer) -> dict:
    """An HGO's memory: (q^, p^, previous measurement) per channel, whether it was initialised and, HGO-A,
    the unwrapped parent heading.  (The discretisation coefficients are a cache: recomputed bit for bit.)"""
    out = {'channels': [[ch.q_hat, ch.p_hat, ch._y_prev] for ch in observer.channels],
           'initialized': bool(observer.initialized)}
    if hasattr(observer, '_th_unwrapped'):
        out['th_unwrapped'] = observer._th_unwrapped
    return out


def set_observer_state(observer, state: dict) -> None:
    for ch, (q, p, y) in zip(observer.channels, state['channels']):
        ch.q_hat, ch.p_hat, ch._y_prev = float(q), float(p), float(y)
        ch._T = None
    observer.initialized = bool(state['initialized'])
    if 'th_unwrapped' in state:
        observer._th_unwrapped = state['th_unwrapped']
