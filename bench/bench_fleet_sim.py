"""Benchmark of the headless reference at fleet scale: the vectorised engine (core.fleet) against the
per-robot loop (`simulate(scn, engine='robot')`, the specification kept for testing).

Prints, each as best-of-N wall time, with the process CPU time of that run and the load average (other work
on the machine inflates wall time; CPU time is the engine's own cost):
  1. 30 s of a 100-robot tree (binary, line leader, |v| <= 1.5, |w| <= 3), state and output feedback
     (target <= 1.0 s), the per-robot loop on the same scenario, and the largest difference between the two;
  2. a batch of 200 random V formations (bench_core's: positions +-2 m, headings +-180 deg, 30 s, state
     feedback) in one `simulate_batch` (target <= 2.0 s); the per-robot loop timed on --robot-sample of them
     and scaled to the batch;
  3. 30 s of a 1000-robot tree (target <= 10 s); the per-robot loop on 3 s of it, scaled by 10 (the loop's
     cost is linear in time), unless --full.
Run: make bench   (or: python bench/bench_fleet_sim.py [--repeat N] [--robot-sample K] [--full]
     [--malloc keep|default])
"""
from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), '..'))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_core import batch_outcome, random_scenario  # noqa: E402
from nmr_formation.allocator import keep_freed_memory  # noqa: E402
from nmr_formation.batch import simulate_batch  # noqa: E402
from nmr_formation.core.formation import Geometry  # noqa: E402
from nmr_formation.core.graph import FormationGraph  # noqa: E402
from nmr_formation.scenario import Robot, load_scenario  # noqa: E402
from nmr_formation.sim import Diverged, simulate  # noqa: E402

FLEET = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'config', 'v_formation.yaml')


def tree(n_followers: int, duration: float = 30.0, seed: int = 1, **changes):
    """A binary tree of n followers under the fleet file's robots and limits, the leader on a line at 1 m/s
    (any tree can hold that formation under the limits): each child 1 m behind its parent, 0.4 m to either
    side, started within 0.3 m and 0.6 rad of its slot (seeded)."""
    base = load_scenario(FLEET)
    rng = np.random.default_rng(seed)
    leader, d = base.robots[0], base.robots[1].geometry.offset
    robots, parents, queue, pose = [leader], {}, [leader.name], {leader.name: leader.pose}
    while len(robots) <= n_followers:
        parent = queue.pop(0)
        for lateral in (0.4, -0.4):
            if len(robots) > n_followers:
                break
            name = f'f{len(robots)}'
            geom = Geometry(math.hypot(1.0, lateral), math.atan2(lateral, -1.0) % (2 * math.pi), d)
            px, py, pth = pose[parent]
            a = pth + geom.bearing
            pose[name] = (px + geom.separation * math.cos(a) - d * math.cos(pth) + rng.uniform(-0.3, 0.3),
                          py + geom.separation * math.sin(a) - d * math.sin(pth) + rng.uniform(-0.3, 0.3),
                          pth + rng.uniform(-0.6, 0.6))
            robots.append(Robot(name, pose[name], parent, geom))
            parents[name] = parent
            queue.append(name)
    return base.replaced(robots=robots, graph=FormationGraph(leader.name, parents),
                         trajectory={'type': 'line', 'v': 1.0}, duration=duration, **changes)


def timed(fn, repeat: int):
    """(best wall [s], CPU of that run [s], result) over `repeat` calls."""
    best = (math.inf, math.nan, None)
    for _ in range(repeat):
        c0, t0 = time.process_time(), time.perf_counter()
        result = fn()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        if wall < best[0]:
            best = (wall, cpu, result)
    return best


def robot_loop(scn):
    """The per-robot loop's run, or None where it diverges (the paper's unlimited law does from some of the
    random starts; the batch reports those cases as not converged)."""
    try:
        return simulate(scn, engine='robot')
    except Diverged:
        return None


def largest_difference(a, b) -> float:
    return max(float(np.max(np.abs(np.nan_to_num(a.columns[c] - b.columns[c])))) for c in a.columns)


def converged(summary) -> str:
    f = summary['followers']
    settle = [v['settle_1cm_s'] for v in f.values()]
    done = [s for s in settle if s is not None]
    return (f'{len(done)}/{len(settle)} within 1 cm, last at {max(done):.2f} s' if done
            else f'0/{len(settle)} within 1 cm')


def load() -> str:
    return 'load average %.1f %.1f %.1f' % os.getloadavg()


# 30 s of the 1000-robot tree is 3.0 M robot-samples, above the default bound a simulation may allocate
# (nmr_formation.limits, max_sim_samples = 2 M): raised here as a user would, through the environment
os.environ.setdefault('NMR_FORMATION_MAX_SIM_SAMPLES', '4000000')


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--repeat', type=int, default=3, help='best of N for the vectorised runs')
    ap.add_argument('--robot-sample', type=int, default=10, help='scenarios of the batch timed per robot')
    ap.add_argument('--full', action='store_true', help='run the per-robot loop on the whole 1000-robot tree')
    ap.add_argument('--malloc', choices=('keep', 'default'), default='keep',
                    help="keep: glibc keeps freed memory, as `nmr-formation sim` and the sweep set it "
                         "(nmr_formation.allocator); default: glibc's own thresholds")
    args = ap.parse_args()
    if args.malloc == 'keep':
        keep_freed_memory()
    print(f'python {sys.version.split()[0]}, numpy {np.__version__}, {os.cpu_count()} cores; {load()}')

    for fb in ('state', 'output'):
        scn = tree(100, feedback=fb, observer__type='extended')
        wall, cpu, fleet = timed(lambda: simulate(scn), args.repeat)
        rwall, rcpu, robot = timed(lambda: simulate(scn, engine='robot'), 1)
        print(f'[tree 100] 30 s, {len(scn.robots)} robots, {fb} feedback: vectorised {wall:.2f} s wall '
              f'(cpu {cpu:.2f} s; target <= 1.0 s), per-robot loop {rwall:.2f} s (cpu {rcpu:.2f} s), '
              f'{rwall / wall:.1f}x; max |difference| {largest_difference(robot, fleet):.1e}; '
              f'{converged(fleet.summary)}')

    batch = [random_scenario(seed) for seed in range(1, 201)]
    wall, cpu, results = timed(lambda: simulate_batch(batch), args.repeat)
    ok, diverged = batch_outcome(results)
    k = max(1, min(args.robot_sample, len(batch)))
    rwall, rcpu, loop = timed(lambda: [robot_loop(s) for s in batch[:k]], 1)
    scale = len(batch) / k
    print(f'[batch 200] random V formations, 30 s each, one batch: {wall:.2f} s wall (cpu {cpu:.2f} s; target '
          f'<= 2.0 s; malloc {args.malloc}); per-robot loop {rwall * scale:.1f} s (cpu {rcpu * scale:.1f} s; {k} timed, x{scale:g}), '
          f'{rwall * scale / wall:.0f}x; converged {len(ok)}/{len(batch)}, diverged {diverged}, worst {max(ok):.2f} s, median '
          f'{np.median(ok):.2f} s; the loop diverged on {sum(r is None for r in loop)} of its {k}')

    big = tree(1000)
    wall, cpu, fleet = timed(lambda: simulate(big), max(1, args.repeat - 1))
    short = dataclasses.replace(big, duration=big.duration if args.full else 3.0)
    rwall, rcpu, _ = timed(lambda: simulate(short, engine='robot'), 1)
    scale = big.duration / short.duration
    print(f'[tree 1000] 30 s, {len(big.robots)} robots, state feedback: vectorised {wall:.2f} s wall (cpu '
          f'{cpu:.2f} s; target <= 10 s); per-robot loop {rwall * scale:.1f} s (cpu {rcpu * scale:.1f} s'
          f'{"" if args.full else f"; {short.duration:g} s timed, x{scale:g}"}), {rwall * scale / wall:.0f}x; '
          f'{converged(fleet.summary)}')
    print(load())
    return 0


if __name__ == '__main__':
    sys.exit(main())
