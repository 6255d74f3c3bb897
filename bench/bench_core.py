"""Benchmark of the headless core: speed, convergence figures, and a randomised batch.

Prints:
  1. wall time of the 30 s paper V formation at a 1 ms plant step (state and output feedback);
  2. each follower's 1 cm settle time, state and output feedback (targets <= 1.0 s and <= 1.5 s);
  3. the same under |v| <= 1.5 m/s, |w| <= 3 rad/s with anti-windup (target <= 6.5 s);
  4. the effect of a 10 ms pose -> command latency (what the distributed run has), with and without limits;
  5. a batch of 200 randomised V formations (initial positions +-2 m around the paper's, headings +-180
     deg), simulated as one batch (nmr_formation.batch): the fraction that converged to 1 cm and the worst
     settle time.
Run: make bench   (or: python bench/bench_core.py [--batch N] [--seed S])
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

from nmr_formation.scenario import load_scenario  # noqa: E402
from nmr_formation.allocator import keep_freed_memory  # noqa: E402
from nmr_formation.batch import simulate_batch  # noqa: E402
from nmr_formation.sim import Diverged, simulate  # noqa: E402

V = os.path.join(os.path.dirname(os.path.abspath(__file__)), '..', 'config', 'v_formation_paper.yaml')
LIMITED = os.path.join(os.path.dirname(V), 'v_formation.yaml')


def settle_row(summary) -> str:
    f = summary['followers']
    return ' '.join(f"{n}={f[n]['settle_1cm_s']:.2f}" if f[n]['settle_1cm_s'] is not None else f'{n}=never'
                    for n in f)


def batch_outcome(results) -> tuple[list, int]:
    """(settle times of the converged cases, number diverged) by the sweep's definition
    (`nmr_formation.sweep.case_row`: every follower within 1 cm from its settle time on, and no error
    beyond sim.DIVERGED_M on the way; the unlimited law's transient passes 10^6 m from some starts)."""
    from nmr_formation.sweep import case_row
    rows = [case_row(i, {}, 0, r) for i, r in enumerate(results)]
    return [r['settle_s'] for r in rows if r['converged']], sum(r['diverged'] for r in rows)


def worst(summary) -> float:
    vals = [f['settle_1cm_s'] for f in summary['followers'].values()]
    return math.inf if any(v is None for v in vals) else max(vals)


def timed(scn, repeat=3):
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        r = simulate(scn)
        best = min(best, time.perf_counter() - t0)
    return best, r


def random_scenario(seed: int):
    """The paper's V with the followers' initial positions +-2 m and headings +-180 deg (seeded)."""
    base = load_scenario(V)
    rng = np.random.default_rng(seed)
    robots = []
    for r in base.robots:
        if r.parent is None:
            robots.append(r)
            continue
        x, y, _ = r.pose
        robots.append(dataclasses.replace(r, pose=(x + rng.uniform(-2, 2), y + rng.uniform(-2, 2),
                                                   rng.uniform(-math.pi, math.pi))))
    return dataclasses.replace(base, robots=robots)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--batch', type=int, default=200)
    ap.add_argument('--seed', type=int, default=1)
    args = ap.parse_args()
    keep_freed_memory()             # as `nmr-formation sim` and the sweep do (nmr_formation.allocator)
    base = load_scenario(V)
    print(f'python {sys.version.split()[0]}, numpy {np.__version__}, {os.cpu_count()} cores')
    for fb in ('state', 'output'):
        wall, r = timed(dataclasses.replace(base, feedback=fb))
        print(f'[speed] 30 s V formation, {fb} feedback, plant 1 ms, control {base.control_rate:g} Hz: '
              f'{wall:.3f} s wall (target <= 0.5 s)')
        target = 1.0 if fb == 'state' else 1.5
        print(f'[settle] {fb:6} feedback t1cm [s]: {settle_row(r.summary)}  worst {worst(r.summary):.2f} '
              f'(target <= {target}; paper claims < {2.0 if fb == "state" else 1.2})')
    lim = load_scenario(LIMITED)
    for fb in ('state', 'output'):
        r = simulate(dataclasses.replace(lim, feedback=fb))
        print(f'[limits] |v|<=1.5, |w|<=3, anti-windup, {fb:6}: {settle_row(r.summary)}  worst '
              f'{worst(r.summary):.2f} (target <= 6.5)')
    for name, scn in (('unlimited', base), ('limited', lim)):
        what = f'[latency] {name} V formation with a 10 ms pose->command delay (simulation.latency), state feedback'
        try:
            r = simulate(scn.replaced(simulation__latency=0.01))
        except Diverged as e:           # the paper's unlimited case does (README "Which scenario runs ...")
            print(f'{what}: {e}')
            continue
        print(f'{what}: {settle_row(r.summary)}')
    t0 = time.perf_counter()
    batch = [random_scenario(seed) for seed in range(args.seed, args.seed + args.batch)]
    results = simulate_batch(batch)                                   # one vectorised run (nmr_formation.batch)
    wall = time.perf_counter() - t0
    ok, diverged = batch_outcome(results)
    print(f'[batch] {args.batch} randomised V formations (positions +-2 m, headings +-180 deg, 30 s, state '
          f'feedback), one batch: {wall:.1f} s wall (target <= 2 s); converged to 1 cm: {len(ok)}/{args.batch} '
          f'({100.0 * len(ok) / args.batch:.1f} %), {diverged} diverged; worst settle {max(ok) if ok else float("nan"):.2f} s; '
          f'median {np.median(ok) if ok else float("nan"):.2f} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
