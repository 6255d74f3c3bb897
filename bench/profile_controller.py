"""Profile one follower's formation_controller inside the full distributed stack (cProfile).

    PYTHONPATH=. .venv/bin/python bench/profile_controller.py [--feedback output] [--node /f1/controller]
                                                               [--duration 10] [--top 25]

Runs config/v_formation.yaml with every node as its own process, the chosen node under
`python -m cProfile`, stops the stack in launch order (the profile is written when the node exits) and
prints the functions by cumulative time, and the time per call of rclpy's publish and executor wait.
"""
from __future__ import annotations

import argparse
import pstats
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from nmr_formation.orchestrator import Stack  # noqa: E402
from nmr_formation.scenario import load_scenario  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--feedback', choices=['state', 'output'], default='output')
    p.add_argument('--node', default='/f1/controller')
    p.add_argument('--duration', type=float, default=10.0)
    p.add_argument('--top', type=int, default=25)
    args = p.parse_args(argv)
    scn = load_scenario(ROOT / 'config' / 'v_formation.yaml').with_overrides(feedback=args.feedback,
                                                                             duration=args.duration)
    with tempfile.TemporaryDirectory() as tmp:
        prof = Path(tmp) / 'node.prof'
        stack = Stack(scn, Path(tmp) / 'run', log=lambda line: None)
        child = stack.child(args.node)
        i = child.spec.cmd.index('-m')
        child.spec.cmd[i:i + 1] = ['-m', 'cProfile', '-o', str(prof), '-m']
        try:
            stack.ros_init()
            from rclpy.executors import SingleThreadedExecutor
            executor = SingleThreadedExecutor(context=stack.context)
            executor.add_node(stack.node)             # the nodes' diagnostics reach the readiness check
            stack.launch()
            stack.wait_ready(60.0, poll=lambda s: executor.spin_once(timeout_sec=s))
            stack.start()
            end = time.monotonic() + args.duration + 1.0
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.1)
            executor.remove_node(stack.node)
        finally:
            stack.shutdown()
            stack.ros_close()
        if not prof.is_file():
            print(f'no profile written by {args.node} (exit codes {stack.exit_codes})')
            return 1
        stats = pstats.Stats(str(prof))
        print(f'{args.node}, {args.feedback} feedback, {args.duration:g} s of scenario time:')
        for (_, _, name), (cc, nc, tt, ct, _) in stats.stats.items():
            if name in ("<built-in method rclpy._rclpy_pybind11.publish>", "<built-in method rclpy._rclpy_pybind11.wait>"):
                print(f'  {name}: {nc} calls, {1e3 * ct / max(nc, 1):.3f} ms per call, {ct:.2f} s in all')
        stats.sort_stats('cumulative').print_stats(args.top)
    return 0


if __name__ == '__main__':
    sys.exit(main())
