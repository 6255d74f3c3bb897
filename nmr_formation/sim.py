"""Headless lockstep simulator: the reference every distributed ROS run is checked against.

Timing is the nodes' timing.  The plant integrates with RK4 at `simulation.plant_dt`; controllers and
observers run sampled at `controller.rate` with zero-order hold.  At each sample t_k every follower sees
the poses at t_k (with measurement noise, if any) and, in state feedback, its parent's *applied* velocity
over the last interval (what the parent's odometry reports at t_k); the new commands are then held over
[t_k, t_k + T].  The same core objects run inside the ROS nodes.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .core.formation import FormationController
from .core.kinematics import MeasurementNoise, integrate_held
from .core.step import controller_step, observer_step, plant_step, robot_noise
from .core.metrics import build_summary
from .core.observer import ExtendedErrorObserver, ParentVelocityObserver, observer_bounds
from .core.stabilization import ChainedFormSMC
from .core.tracking import SlidingModeTracker
from .core.trajectories import make_trajectory
from .scenario import Scenario


@dataclass
class SimResult:
    t: np.ndarray
    columns: dict            # name -> np.ndarray, in column order
    summary: dict


def make_controller(scn: Scenario, robot) -> FormationController:
    return FormationController(robot.geometry, scn.controller.gains, scn.controller.type, scn.limits)


def make_observer(scn: Scenario):
    v_b, w_b, s_b = observer_bounds(scn.observer, scn.limits)
    if scn.observer.type == 'extended':
        return ExtendedErrorObserver(scn.observer.epsilon, s_b)
    return ParentVelocityObserver(scn.observer.epsilon, v_b, w_b)


class _Recorder:
    """Preallocated per-sample columns."""

    def __init__(self, n: int, names):
        self.data = {name: np.full(n, np.nan) for name in names}

    def put(self, k: int, name: str, value: float) -> None:
        self.data[name][k] = value


DIVERGED_M = 1e6        # m: a formation (or tracking) error beyond this is divergence, not a transient


class Diverged(ArithmeticError):
    """The closed loop left every physical scale: an error beyond DIVERGED_M or a non-finite value."""

    def __init__(self, t: float, robot: str, what: str):
        self.t, self.robot, self.what = t, robot, what
        super().__init__(f'the closed loop diverges: {robot} {what} at t = {t:.2f} s')


def _guard(t: float, robot: str, error) -> None:
    """Diverged if a robot's error is non-finite or beyond DIVERGED_M (called at every sample)."""
    ex, ey = error[0], error[1]
    if not (abs(ex) < DIVERGED_M and abs(ey) < DIVERGED_M):
        size = math.hypot(ex, ey) if math.isfinite(ex) and math.isfinite(ey) else math.inf
        raise Diverged(t, robot, f'has an error of {size:.3g} m' if math.isfinite(size)
                       else 'has a non-finite error')


def sim_budget(scn: Scenario) -> tuple[int, int]:
    """(robot-samples, plant steps) a `simulate(scn)` allocates and integrates (limits.max_sim_*)."""
    n = _time_grid(scn)[1]
    robots = len(scn.robots) + (1 if scn.task == 'tracking' else 0)
    per_sample = max(1, round(1.0 / scn.control_rate / scn.simulation.plant_dt))
    return n * robots, n * robots * per_sample


def check_budget(scn: Scenario) -> None:
    """limits.BoundError (one line) if the simulation would hold or integrate more than its bounds."""
    from . import limits
    samples, steps = sim_budget(scn)
    what = f'a {scn.duration:g} s simulation of {len(scn.robots)} robots at {scn.control_rate:g} Hz'
    limits.check('max_sim_samples', samples, what)
    limits.check('max_sim_plant_steps', steps, f'{what} (plant step {scn.simulation.plant_dt:g} s)')


def _fleet_guard(scn: Scenario):
    """The per-sample divergence check of the vectorised engine (core.fleet.run_fleet's guard): `_guard` on
    arrays over the followers."""
    names = [r.name for r in scn.followers]

    def guard(k: int, ex, ey) -> None:
        bad = ~((np.abs(ex) < DIVERGED_M) & (np.abs(ey) < DIVERGED_M))
        if bad.any():
            i = int(np.argmax(bad))
            _guard(k / scn.control_rate, names[i], (float(ex[i]), float(ey[i])))
    return guard


ENGINES = ('fleet', 'robot')


def simulate(scn: Scenario, engine: str = 'fleet') -> SimResult:
    """The headless reference.  The formation task runs on `engine`: 'fleet' (core.fleet, vectorised over
    robots; the default) or 'robot' (the per-robot loop of core.step, the readable specification the
    vectorised engine is tested against); the two give the same result (test/test_fleet_sim.py).

    `Diverged` if the closed loop leaves every physical scale, and limits.BoundError, before allocating
    anything, if it is beyond the sim bounds."""
    if engine not in ENGINES:
        raise ValueError(f"engine '{engine}' is not one of {', '.join(ENGINES)}")
    check_budget(scn)
    try:
        # numpy gives inf/nan where the per-robot code's math raises: the guards see both
        with np.errstate(over='ignore', invalid='ignore', divide='ignore'):
            if scn.task == 'formation' and engine == 'fleet':
                from .batch import simulate_batch
                return simulate_batch([scn], guard=_fleet_guard(scn))[0]
            return {'formation': _simulate_formation, 'stabilization': _simulate_single,
                    'tracking': _simulate_single}[scn.task](scn)
    except (OverflowError, ZeroDivisionError, ValueError, FloatingPointError) as exc:
        # the math of a loop that left the doubles' range (e.g. cos(inf)) before an error passed DIVERGED_M
        raise Diverged(math.nan, 'a robot', f'overflows the arithmetic ({exc})') from None


def _time_grid(scn: Scenario) -> tuple[float, int]:
    T = 1.0 / scn.control_rate
    return T, int(math.floor(scn.duration * scn.control_rate + 1e-9)) + 1


def _simulate_formation(scn: Scenario) -> SimResult:
    T, n = _time_grid(scn)
    robots = scn.robots
    names = [r.name for r in robots]
    index = {name: i for i, name in enumerate(names)}
    followers = scn.followers
    output = scn.feedback == 'output'
    traj = make_trajectory(scn.trajectory)
    disturbance = scn.disturbance.eta              # amplitude x eta(t), None when zero
    disturbed = [name in scn.disturbance.robots for name in names]
    # one noise stream per robot (core.step.robot_noise), as each robot's sim draws its own
    noises = [robot_noise(scn.noise.position_std, scn.noise.heading_std, scn.noise.seed, i)
              for i in range(len(robots))]
    controllers = {f.name: make_controller(scn, f) for f in followers}
    observers = {f.name: make_observer(scn) for f in followers} if output else {}
    extended = output and scn.observer.type == 'extended'

    cols = ['t']
    for name in names:
        cols += [f'{name}.{q}' for q in ('x', 'y', 'theta', 'v', 'w')]
    for f in followers:
        cols += [f'{f.name}.{q}' for q in ('e_x', 'e_y', 'e_theta', 's_x', 's_y')]
        if output:
            cols += ([f'{f.name}.sigma_x', f'{f.name}.sigma_y'] if extended
                     else [f'{f.name}.v_parent_hat', f'{f.name}.w_parent_hat'])
    rec = _Recorder(n, cols)

    # each robot's state is its own (x, y, theta), integrated alone (core.step.plant_step), as its sim does
    states = [tuple(float(q) for q in r.pose) for r in robots]
    applied = [(0.0, 0.0)] * len(robots)          # (v, w) held over the last interval
    cmd = [(0.0, 0.0)] * len(robots)
    for k in range(n):
        t = k * T
        measured = [noises[i].apply(states[i]) for i in range(len(robots))]
        ref = traj(t)
        cmd[0] = scn.limits.clip(ref.v, ref.w)[:2]
        for f in followers:
            j, i = index[f.name], index[f.parent]
            estimate = None
            if output:
                estimate = observer_step(observers[f.name], extended, measured[j], measured[i], applied[j],
                                         f.geometry, T)
                for q, val in zip(('sigma_x', 'sigma_y') if extended else ('v_parent_hat', 'w_parent_hat'),
                                  estimate):
                    rec.put(k, f'{f.name}.{q}', val)
            out = controller_step(controllers[f.name], output, extended, measured[j], measured[i], applied[i],
                                  estimate, T)
            cmd[j] = (out.v, out.w)
            _guard(t, f.name, out.error)
            for q, val in zip(('e_x', 'e_y', 'e_theta', 's_x', 's_y'), out.error + out.sliding):
                rec.put(k, f'{f.name}.{q}', val)
        rec.put(k, 't', t)
        for i, name in enumerate(names):
            for q, val in zip(('x', 'y', 'theta', 'v', 'w'), (*states[i], *cmd[i])):
                rec.put(k, f'{name}.{q}', val)
        for i in range(len(robots)):
            states[i] = plant_step(states[i], applied[i], cmd[i], t, T, scn.simulation.plant_dt, scn.simulation.latency, disturbance,
                                   disturbed[i])
        applied = list(cmd)
    for name in names:
        rec.data[f'{name}.theta'] = (rec.data[f'{name}.theta'] + math.pi) % (2 * math.pi) - math.pi
    return formation_result(scn, rec.data)


def formation_result(scn: Scenario, columns: dict) -> SimResult:
    """The SimResult of a formation run from its columns (either engine): summary.json's content."""
    summary = build_summary(scn.feedback, {f.name: f.parent for f in scn.followers}, columns['t'], columns)
    summary['scenario'] = scn.path
    summary['controller'] = scn.controller.type
    summary['feasibility'] = scn.feasibility()
    if scn.feedback == 'output':
        summary['observer'] = {'type': scn.observer.type, 'epsilon': scn.observer.epsilon}
    return SimResult(columns['t'], columns, summary)


def _simulate_single(scn: Scenario) -> SimResult:
    """Section 3: one robot stabilised to the origin, or tracking a reference unicycle."""
    T, n = _time_grid(scn)
    robot = scn.robots[0]
    tracking = scn.task == 'tracking'
    disturbance = scn.disturbance.eta
    noise = MeasurementNoise(scn.noise.position_std, scn.noise.heading_std, scn.noise.seed)
    names = [robot.name] + (['reference'] if tracking else [])
    cols = ['t'] + [f'{nm}.{q}' for nm in names for q in ('x', 'y', 'theta', 'v', 'w')]
    cols += [f'{robot.name}.{q}' for q in ('e_x', 'e_y', 'e_theta', 's_x', 's_y')]
    rec = _Recorder(n, cols)
    state = np.array([robot.pose] + ([scn.reference_pose] if tracking else []), dtype=float)
    disturbed = np.array([robot.name in scn.disturbance.robots] + ([False] if tracking else []))
    law = SlidingModeTracker(scn.tracker.gains) if tracking else ChainedFormSMC(scn.stabilizer.gains)
    traj = make_trajectory(scn.trajectory) if tracking else None
    cmd = np.zeros((len(names), 2))
    for k in range(n):
        t = k * T
        pose = noise.apply(state[0])
        if tracking:
            ref = traj(t)
            v, w, s, e = law(pose, state[1], ref.v, ref.v_dot, ref.w)
            cmd[1] = (ref.v, ref.w)
        else:
            v, w, s1 = law(*pose)
            x0 = (pose[2] + math.pi) % (2 * math.pi) - math.pi
            e, s = (pose[0], pose[1], x0), (s1, 0.0)
        cmd[0] = scn.limits.clip(v, w)[:2]
        _guard(t, robot.name, e)
        rec.put(k, 't', t)
        for i, nm in enumerate(names):
            for q, val in zip(('x', 'y', 'theta', 'v', 'w'), (*state[i], *cmd[i])):
                rec.put(k, f'{nm}.{q}', val)
        for q, val in zip(('e_x', 'e_y', 'e_theta', 's_x', 's_y'), (*e, *s)):
            rec.put(k, f'{robot.name}.{q}', val)
        state = integrate_held(state, cmd[:, 0], cmd[:, 1], t, T, scn.simulation.plant_dt, disturbance, disturbed)
    for nm in names:
        rec.data[f'{nm}.theta'] = (rec.data[f'{nm}.theta'] + math.pi) % (2 * math.pi) - math.pi
    parent = 'reference' if tracking else 'origin'
    summary = build_summary(scn.feedback, {robot.name: parent}, rec.data['t'], rec.data, task=scn.task)
    summary['scenario'] = scn.path
    return SimResult(rec.data['t'], rec.data, summary)


def write_outputs(result: SimResult, out_dir, claimed: bool = False) -> tuple[Path, Path]:
    """summary.json and timeseries.csv in out_dir, which is claimed (nmr_formation.outdir: new or empty,
    else OutDirError) unless the caller holds its claim (`claimed`)."""
    if not claimed:
        from .outdir import claim
        with claim(out_dir, 'sim', result.summary.get('scenario')):
            return write_outputs(result, out_dir, claimed=True)
    out = Path(out_dir)
    summary_path, csv_path = out / 'summary.json', out / 'timeseries.csv'
    summary_path.write_text(json.dumps(result.summary, indent=2) + '\n')
    names = list(result.columns)
    table = np.column_stack([result.columns[c] for c in names])
    with open(csv_path, 'w', newline='') as fh:
        fh.write(','.join(names) + '\n')
        np.savetxt(fh, table, delimiter=',', fmt='%.9g')
    return summary_path, csv_path


def format_table(summary: dict) -> str:
    """The short per-robot table printed by `nmr-formation sim` and `run`."""
    key = 'followers' if 'followers' in summary else 'robots'
    head = f"{'robot':<10} {'parent':<10} {'e0 [m]':>8} {'t5% [s]':>8} {'t1cm [s]':>9} {'final [m]':>10} " \
           f"{'peak v':>8} {'peak w':>8}"
    lines = [head, '-' * len(head)]

    def fmt(x):
        return '   never' if x is None else f'{x:8.3f}'
    for name, r in summary[key].items():
        lines.append(f"{name:<10} {r['parent']:<10} {r['initial_error_m']:8.3f} {fmt(r['settle_5pct_s'])} "
                     f"{fmt(r['settle_1cm_s']):>9} {r['final_error_m']:10.2e} {r['peak_v']:8.2f} "
                     f"{r['peak_w']:8.2f}")
    return '\n'.join(lines)
