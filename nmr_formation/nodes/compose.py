"""Several nodes in one process (composition), one executor: `python -m nmr_formation.nodes.compose MEMBERS`.

MEMBERS is a JSON list of {"module": "nmr_formation.nodes.robot_sim", "args": ["--ros-args", "-r",
"__ns:=/f1", "-r", "__node:=sim", "--params-file", FILE, ...]}: each node gets its own command-line
arguments (`use_global_arguments=False`), so namespaces, names, parameter files and remappings are the
same as in one process per node.  The nodes share the process's Context, hence one DDS participant: Fast
DDS delivers between them in-process (no UDP datagram), and to other processes one datagram per
participant instead of one per node.  `nmr-formation run --compose robot|fleet` uses it (see
launch_plan.processes); the nodes' code is unchanged (every node class takes **kwargs through to rclpy's Node).

Signals, exit codes and clean-up are `nodes.process`'s: SIGINT/SIGTERM end the spin loop, every node's
close() runs, then destroy and shutdown under the exit deadline; a node that refuses its parameters exits
the process with 2.
"""
from __future__ import annotations

import importlib
import json
import os
import sys

import rclpy
import rclpy.logging
from rclpy.signals import SignalHandlerOptions

from nmr_formation.nodes import process
from nmr_formation.nodes.params import ConfigError

PROFILE_ENV = 'NMR_FORMATION_PROFILE'     # a path: cProfile the spin loop, stats to <path>.<pid>


def node_class(module_name: str):
    """The node class a node module's main() runs (the one class with DEFAULT_NAME, or Recorder)."""
    module = importlib.import_module(module_name)
    main_src = getattr(module, 'main')
    for name in dir(module):
        obj = getattr(module, name)
        if isinstance(obj, type) and obj.__module__ == module.__name__ and hasattr(obj, 'DEFAULT_NAME'):
            return obj
    raise ValueError(f'{module_name}: no node class found (main = {main_src})')


def share_time_source(nodes) -> None:
    """With use_sim_time, one /clock subscription for the process: the first such node's TimeSource drives
    every other node's clock (their own subscriptions are dropped), so a /clock message is delivered and
    handled once per process instead of once per node; jump callbacks still run on every node's clock."""
    timed = [n for n in nodes if n.get_parameter('use_sim_time').value]
    if len(timed) < 2:
        return
    source = timed[0]._time_source
    for node in timed[1:]:
        node._time_source.detach_node()
        source.attach_clock(node.get_clock())


def run(members) -> int:
    stop = process.install_stop_handlers()
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    nodes = []
    status = 1
    try:
        for m in members:
            cls = node_class(m['module'])
            nodes.append(cls(cli_args=list(m['args']), use_global_arguments=False))
        share_time_source(nodes)
        executor = process.make_executor()
        for node in nodes:
            executor.add_node(node)
        profile = os.environ.get(PROFILE_ENV)
        if profile:                       # bench_lockstep --profile: where the process's time goes
            import cProfile
            prof = cProfile.Profile()
            prof.enable()
        while not stop.requested and rclpy.ok():
            executor.spin_once(timeout_sec=process.SPIN_STEP)
        if profile:
            prof.disable()
            prof.dump_stats(f'{profile}.{os.getpid()}')
        status = 0
    except ConfigError as exc:
        status = 2
        rclpy.logging.get_logger('compose').fatal(f'cannot start: {exc}')
    finally:
        try:
            for node in nodes:
                if hasattr(node, 'close'):
                    node.close()
        finally:
            process.arm_exit_watchdog(status, process.CLEANUP_DEADLINE)
            for node in nodes:
                node.destroy_node()
            rclpy.try_shutdown()
    return status


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    status = run(json.loads(argv[0]))
    if status:
        sys.exit(status)


if __name__ == '__main__':
    main()
