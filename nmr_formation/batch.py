"""Batch runner: many formation scenarios simulated as one vectorised fleet (core.fleet).

`simulate_batch(scenarios)` returns what `sim.simulate` returns for each scenario, in order.  Scenarios that
share a time grid, a law and a feedback mode (`grid_key`) are stacked into one population: their robots are
rows of the same arrays, each scenario's leader driven by its own trajectory (computed once per distinct
trajectory and limits), each robot with its own gains, limits, observer, noise stream, disturbance flag and
disturbance amplitude (so a sweep over `disturbance.amplitude` is one population).
Since nothing couples robots of different scenarios, each result equals the scenario run alone
(test/test_fleet_sim.py).  A group is run in chunks of at most `max_robots` robots (one scenario is never
split), which bounds the arrays of one run; the single-robot tasks run on `sim.simulate` as they are.
"""
from __future__ import annotations

import json
from typing import Iterable, Iterator

import numpy as np

from .core.fleet import ESTIMATE_COLUMNS, FOLLOWER_COLUMNS, ROBOT_COLUMNS, FleetSpec, run_fleet
from .core.kinematics import make_disturbance
from .core.step import robot_noise
from .core.trajectories import make_trajectory
from .scenario import Scenario

MAX_ROBOTS = 4096           # robots of one vectorised run of a batch (a single scenario may have more)


def grid_key(scn: Scenario) -> tuple:
    """What the scenarios of one vectorised run must share."""
    from .sim import _time_grid
    T, n = _time_grid(scn)
    observer = scn.observer.type if scn.feedback == 'output' else None
    disturbance = scn.disturbance.type if scn.disturbance.eta is not None and scn.disturbance.robots else None
    return (T, n, scn.simulation.plant_dt, scn.simulation.latency, scn.controller.type, observer, disturbance)


def _leader_commands(scn: Scenario, T: float, n: int, cache: dict) -> np.ndarray:
    """(n, 2) the leader's (v, w) at t_k = k T, limits applied, as the per-robot loop computes them."""
    key = (json.dumps(scn.trajectory, sort_keys=True), scn.limits.v_max, scn.limits.w_max, T, n)
    if key not in cache:
        traj = make_trajectory(scn.trajectory)
        cmd = np.empty((n, 2))
        for k in range(n):
            ref = traj(k * T)
            cmd[k] = scn.limits.clip(ref.v, ref.w)[:2]
        cache[key] = cmd
    return cache[key]


def fleet_spec(scenarios: list[Scenario], cache: dict | None = None) -> FleetSpec:
    """The population of `scenarios` (all with one grid_key): the leaders first, in scenario order, then
    every scenario's followers in its robot order."""
    from .core.observer import observer_bounds
    from .sim import _time_grid
    first = scenarios[0]
    T, n = _time_grid(first)
    key = grid_key(first)
    cache = {} if cache is None else cache
    poses, disturbed, noises, leader_cmd, amplitude = [], [], [], [], []
    fpar: dict = {name: [] for name in ('parent', 'separation', 'bearing', 'offset', 'k1', 'k2', 'a',
                                        'boundary_layer', 'reaching', 'damping', 'anti_windup_tau',
                                        'desai_k1', 'desai_k2', 'v_max', 'w_max', 'observer_eps', 'v_bound',
                                        'w_bound', 's_bound')}
    S = len(scenarios)
    fposes, fdist, fnoise, famp = [], [], [], []
    row = S
    for s_index, scn in enumerate(scenarios):
        if grid_key(scn) != key:
            raise ValueError(f'{scn.path}: not on the grid of {first.path} (grid_key)')
        rows = {scn.robots[0].name: s_index}
        for r in scn.followers:
            rows[r.name] = row
            row += 1
        for i, r in enumerate(scn.robots):
            noise = robot_noise(scn.noise.position_std, scn.noise.heading_std, scn.noise.seed, i)
            dist = scn.disturbance.eta is not None and r.name in scn.disturbance.robots
            if i == 0:
                poses.append(r.pose)
                disturbed.append(dist)
                noises.append(noise)
                amplitude.append(scn.disturbance.amplitude)
                continue
            fposes.append(r.pose)
            fdist.append(dist)
            fnoise.append(noise)
            famp.append(scn.disturbance.amplitude)
            g, lim = scn.controller.gains, scn.limits
            v_b, w_b, s_b = observer_bounds(scn.observer, scn.limits)
            for name, value in (('parent', rows[r.parent]), ('separation', r.geometry.separation),
                                ('bearing', r.geometry.bearing), ('offset', r.geometry.offset),
                                ('k1', g.k[0]), ('k2', g.k[1]), ('a', g.a), ('boundary_layer', g.boundary_layer),
                                ('reaching', g.reaching), ('damping', g.damping),
                                ('anti_windup_tau', g.anti_windup_tau), ('desai_k1', g.desai_k[0]),
                                ('desai_k2', g.desai_k[1]), ('v_max', lim.v_max), ('w_max', lim.w_max),
                                ('observer_eps', scn.observer.epsilon), ('v_bound', v_b), ('w_bound', w_b),
                                ('s_bound', s_b)):
                fpar[name].append(value)
        leader_cmd.append(_leader_commands(scn, T, n, cache))
    params = {name: np.array(values, dtype=int if name == 'parent' else float) for name, values in fpar.items()}
    disturbance = make_disturbance(key[6]) if key[6] is not None else None     # at amplitude 1: `amplitude`
    return FleetSpec(T=T, n=n, plant_dt=first.simulation.plant_dt, latency=first.simulation.latency, law=first.controller.type,
                     observer=key[5], disturbance=disturbance,
                     pose=np.array(poses + fposes, dtype=float).reshape(-1, 3),
                     disturbed=np.array(disturbed + fdist, dtype=bool), noise=noises + fnoise,
                     leader_cmd=np.stack(leader_cmd, axis=1), amplitude=np.array(amplitude + famp, dtype=float),
                     **params)


def _columns(scenarios: list[Scenario], spec: FleetSpec, out: dict) -> Iterator[dict]:
    """Each scenario's columns, named and ordered as sim._simulate_formation names them (views of `out`)."""
    t = np.arange(spec.n) * spec.T
    S, row, frow = spec.leaders, spec.leaders, 0
    for s_index, scn in enumerate(scenarios):
        cols = {'t': t}
        robot_rows = [s_index] + list(range(row, row + len(scn.followers)))
        for r, robot_row in zip(scn.robots, robot_rows):
            for q in ROBOT_COLUMNS:
                cols[f'{r.name}.{q}'] = out[q][:, robot_row]
        estimates = ESTIMATE_COLUMNS.get(spec.observer, ())
        for f_index, f in enumerate(scn.followers):
            for q in FOLLOWER_COLUMNS + estimates:
                cols[f'{f.name}.{q}'] = out[q][:, frow + f_index]
        row += len(scn.followers)
        frow += len(scn.followers)
        yield cols
    assert row - S == frow


def iter_batch(scenarios: Iterable[Scenario], max_robots: int = MAX_ROBOTS,
               guard=None) -> Iterator[tuple[int, object]]:
    """(index, SimResult) for each scenario, a group's chunk at a time (not in index order), so that a
    caller can keep what it needs of each result and drop the rest.  `guard` goes to core.fleet.run_fleet
    (it sees a chunk's followers in order: one scenario's, as sim.simulate uses it)."""
    from .sim import formation_result, simulate
    scenarios = list(scenarios)
    groups: dict = {}
    for index, scn in enumerate(scenarios):
        if scn.task != 'formation':
            yield index, simulate(scn)
            continue
        groups.setdefault(grid_key(scn), []).append(index)
    cache: dict = {}
    for indices in groups.values():
        chunk, robots = [], 0
        for index in indices + [None]:
            size = len(scenarios[index].robots) if index is not None else 0
            if chunk and (index is None or robots + size > max_robots):
                members = [scenarios[i] for i in chunk]
                spec = fleet_spec(members, cache)
                out = run_fleet(spec, guard)
                for i, scn, cols in zip(chunk, members, _columns(members, spec, out)):
                    yield i, formation_result(scn, cols)
                chunk, robots = [], 0
            if index is not None:
                chunk.append(index)
                robots += size


def simulate_batch(scenarios: Iterable[Scenario], max_robots: int = MAX_ROBOTS, guard=None) -> list:
    """sim.simulate of each scenario, in order, formation scenarios vectorised together."""
    scenarios = list(scenarios)
    results: list = [None] * len(scenarios)
    for index, result in iter_batch(scenarios, max_robots, guard):
        results[index] = result
    return results
