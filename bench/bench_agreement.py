"""Distributed run vs headless reference, per follower: the figures of the README's agreement table.

    PYTHONPATH=. .venv/bin/python bench/bench_agreement.py [--scenario config/v_formation.yaml]
                                  [--feedback state|output|both] [--runs 1]

For each feedback mode: `nmr-formation sim` (headless lockstep reference) and `nmr-formation run` (one
process per node over DDS, recorded; summary from the recorded poses), then per follower the 1 cm settle
time of both, their relative difference (the issue's criterion: within 20 %), the final error of the
run (criterion: < 1 cm) and the peak |v| of both.  With --runs N the distributed run is repeated N times.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args) -> int:
    return subprocess.run([sys.executable, '-m', 'nmr_formation.cli', *args], cwd=ROOT, stdout=subprocess.DEVNULL,
                          stderr=subprocess.STDOUT).returncode


def _followers(path: Path) -> dict:
    return json.loads(path.read_text())['followers']


def compare(scenario: str, feedback: str, runs: int, work: Path) -> bool:
    ref_dir = work / f'sim_{feedback}'
    if _cli('sim', scenario, '--feedback', feedback, '--out', str(ref_dir)) != 0:
        print(f'{feedback}: nmr-formation sim failed')
        return False
    ref = _followers(ref_dir / 'summary.json')
    ok = True
    for i in range(runs):
        run_dir = work / f'run_{feedback}_{i}'
        rc = _cli('run', scenario, '--feedback', feedback, '--out', str(run_dir), '--no-progress')
        if not (run_dir / 'summary.json').is_file():
            print(f'{feedback} run {i + 1}: exit code {rc}, no summary')
            ok = False
            continue
        got = _followers(run_dir / 'summary.json')
        print(f'\n{Path(scenario).name}, {feedback} feedback, run {i + 1} of {runs} (exit code {rc}):')
        print(f"  {'follower':8} {'settle_1cm sim':>14} {'run':>8} {'rel':>7} {'final err run':>14} "
              f"{'peak |v| sim':>12} {'run':>10}")
        for name, r in ref.items():
            g = got[name]
            a, b = r['settle_1cm_s'], g['settle_1cm_s']
            rel = None if a is None or b is None else b / a - 1.0
            agree = rel is not None and abs(rel) <= 0.2 and g['final_error_m'] < 0.01
            ok &= agree
            print(f"  {name:8} {_s(a):>14} {_s(b):>8} {('%+.1f %%' % (100 * rel)) if rel is not None else 'n/a':>7} "
                  f"{g['final_error_m']:>12.2e} m {r['peak_v']:>10.1f}   {g['peak_v']:>10.1f}"
                  f"  {'agrees' if agree else 'DOES NOT AGREE'}")
    return ok


def _s(v) -> str:
    return 'never' if v is None else f'{v:.2f} s'


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--scenario', default='config/v_formation.yaml')
    p.add_argument('--feedback', choices=['state', 'output', 'both'], default='both')
    p.add_argument('--runs', type=int, default=1)
    p.add_argument('--out', default=None, help='keep the runs here (default: a temporary directory)')
    args = p.parse_args(argv)
    modes = ['state', 'output'] if args.feedback == 'both' else [args.feedback]
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(args.out) if args.out else Path(tmp)
        results = [compare(args.scenario, fb, args.runs, work) for fb in modes]
    print('\nall followers agree (1 cm settle within 20 %, final error < 1 cm):', 'yes' if all(results) else 'NO')
    return 0


if __name__ == '__main__':
    sys.exit(main())
