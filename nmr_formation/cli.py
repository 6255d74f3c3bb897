"""`nmr-formation`: check, sim, run, analyze and replay scenarios.  See README.md."""
from __future__ import annotations

import argparse
import sys

from .scenario import ScenarioError, load_scenario

EXIT_BAD_INPUT = 2


def _load(args):
    scn = load_scenario(args.scenario)
    return scn.with_overrides(feedback=getattr(args, 'feedback', None), duration=getattr(args, 'duration', None))


def cmd_check(args) -> int:
    scn = _load(args)
    robots = ', '.join(r.name if r.parent is None else f'{r.parent}->{r.name}' for r in scn.robots)
    print(f'{args.scenario}: ok ({scn.task}, {len(scn.robots)} robots: {robots})')
    return 0


def cmd_sim(args) -> int:
    from .sim import format_table, simulate, write_outputs
    scn = _load(args)
    result = simulate(scn)
    out = args.out or f'out/sim_{scn.feedback}'
    summary_path, csv_path = write_outputs(result, out)
    print(f'{scn.task}, {scn.feedback} feedback, {scn.duration:g} s, controller {scn.controller_type}')
    print(format_table(result.summary))
    print(f'wrote {summary_path} and {csv_path}')
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='nmr-formation', description=__doc__)
    sub = p.add_subparsers(dest='command', required=True)
    c = sub.add_parser('check', help='validate a scenario file and exit')
    c.add_argument('scenario')
    c.set_defaults(func=cmd_check)
    s = sub.add_parser('sim', help='headless lockstep simulation (the reference)')
    s.add_argument('scenario')
    s.add_argument('--feedback', choices=['state', 'output'])
    s.add_argument('--duration', type=float)
    s.add_argument('--out', help='output directory (default out/sim_<feedback>)')
    s.set_defaults(func=cmd_sim)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ScenarioError as exc:
        print(f'error: {exc.line()}', file=sys.stderr)
        return EXIT_BAD_INPUT


if __name__ == '__main__':
    sys.exit(main())
