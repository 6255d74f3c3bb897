"""How a node process runs and ends: its executor, the spin loop, the stop signals and the clean-up.

`run_node(node_cls, args)` is the `main()` of every node executable (as in ros2/examples): init, create
the node, spin, and on SIGINT or SIGTERM a clean shutdown with exit status 0; status 2 when the node
refuses its parameters (`ConfigError`), 1 on any other error.

* The arguments before `--ros-args` (and after its closing `--`) are the executable's own (`parse_args`):
  `-h` / `--help` prints what the node does and its parameters (`node_cls.parameter_specs()`, the specs
  it declares: type, default, constraints, writable or read-only) and exits 0 before anything touches
  ROS (no rclpy.init, no DDS participant); any other argument is an error (usage, exit status 2).

* The executor is rclpy's EventsExecutor where it exists (rclpy.experimental, Jazzy 7.1), else the
  SingleThreadedExecutor; `NMR_FORMATION_EXECUTOR=single` forces the latter.  bench/bench_executor.py
  measures why: the SingleThreadedExecutor costs nearly three times the CPU per received message (288
  against 103 us here), and an output-feedback V formation is 15 processes at 100 Hz on 2 cores.
* Stop signals are ours, not rclpy's (`SignalHandlerOptions.NO`): SIGINT/SIGTERM only set a flag that the
  spin loop reads between two callbacks.  rclpy's own handler shuts the context down asynchronously, in
  the middle of whatever callback runs, which then fails to publish ("context is invalid",
  ros2/rclpy#398); the loop never sees that state.
* The clean-up (`shutdown`): a node that counts what it takes (the recorder) is first spun until its
  readers are empty (`drain`), then `close()` (what the node must save, e.g. the recorder's bag), then
  destroy_node and context shutdown, guarded by a native exit timer (`nodes.exit_timer`): destroy_node can
  hang while holding the GIL, and only a timer that needs no Python ends such a process (with the status
  it should have, after a stack dump to the log).
* SIGQUIT makes faulthandler write every thread's stack to the log (the orchestrator sends it before a
  SIGKILL), whatever holds the GIL.
"""
from __future__ import annotations

import argparse
import faulthandler
import os
import signal
import sys
import threading
import time
from typing import Optional

import rclpy
import rclpy.logging
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from nmr_formation.nodes import exit_timer
from nmr_formation.nodes.params import ConfigError, parameters_help

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
SPIN_STEP = 0.1           # s: longest wait of one spin_once, i.e. the latest a stop signal is acted upon
STOP_DEADLINE = 4.0       # s from the first stop signal to the start of close(), or to the exit
CLOSE_DEADLINE = 8.0      # s for close() (the recorder finalizing its bag), inside the orchestrator's
                          # SIGINT + SIGTERM stages (2 x 5 s): on a loaded machine it took longer than the
                          # rest of STOP_DEADLINE, and the process exited 0 with the bag unfinished
CLEANUP_DEADLINE = 3.0    # s from the end of close() to the exit, clean-up finished or not
DRAIN_QUIET = 0.3         # s without a message after the stop: the node's readers are empty (`drain`)
DRAIN_MAX = 3.0           # s: the longest drain, inside CLOSE_DEADLINE with the bag's finalization
EXECUTOR_ENV = 'NMR_FORMATION_EXECUTOR'


class StopRequest:
    """Set by SIGINT / SIGTERM; read by the spin loop.  Also arms the stop deadline, once."""

    def __init__(self):
        self.signal: Optional[int] = None
        self._deadline_lock = threading.Lock()
        self._deadline_done = False          # armed already, or close() has begun (its own deadline)

    def arm_deadline(self) -> None:
        """STOP_DEADLINE from now, unless armed before or close() has begun (`close_begins`)."""
        with self._deadline_lock:
            if not self._deadline_done:
                self._deadline_done = True
                arm_exit_watchdog(0, STOP_DEADLINE)

    def close_begins(self) -> None:
        """From here close() has its own deadline: the stop deadline is disarmed and not armed again."""
        with self._deadline_lock:
            self._deadline_done = True
            exit_timer.disarm()

    @property
    def requested(self) -> bool:
        return self.signal is not None


def make_executor(context=None):
    if os.environ.get(EXECUTOR_ENV, '') != 'single':
        try:
            from rclpy.experimental import EventsExecutor
            return EventsExecutor(context=context)
        except ImportError:
            pass
    from rclpy.executors import SingleThreadedExecutor
    return SingleThreadedExecutor(context=context)


def spin(node: Node, stop: StopRequest):
    """Spin `node` until a stop signal (or until its context is shut down by someone else); its executor.

    In spin_once steps: rclpy 7.1's EventsExecutor.spin() keeps the GIL while it waits and does not return
    when the context is shut down, while its spin_once(timeout) does both right.
    """
    executor = make_executor(node.context)
    executor.add_node(node)
    while not stop.requested and node.context.ok():
        executor.spin_once(timeout_sec=SPIN_STEP)
    return executor


def drain(node: Node, executor, quiet: float = DRAIN_QUIET, longest: float = DRAIN_MAX) -> int:
    """After the stop, spin a node that counts the messages it takes (`taken()`: the recorder) until `quiet`
    s pass without one, or `longest` s in all: what DDS had delivered to its readers and the executor had
    not taken yet (a backlog on a busy machine; the publishers stopped before it) is handled, not dropped
    with the node.  The number taken meanwhile (0 for a node without `taken`)."""
    if not hasattr(node, 'taken'):
        return 0
    first = last = node.taken()
    begun = since = time.monotonic()
    while node.context.ok() and time.monotonic() - since < quiet and time.monotonic() - begun < longest:
        executor.spin_once(timeout_sec=min(SPIN_STEP, quiet / 2))
        now = node.taken()
        if now != last:
            last, since = now, time.monotonic()
    return last - first


def install_stop_handlers() -> StopRequest:
    """SIGINT/SIGTERM set the StopRequest (and arm the exit deadline); SIGQUIT dumps every stack.

    The deadline is also armed from a watcher thread woken through `signal.set_wakeup_fd` (written by
    Python's C-level handler from the signal itself), in case the main thread is stuck in a call that
    released the GIL and so cannot run the Python handler.
    """
    stop = StopRequest()

    def on_stop(signum, frame):
        if stop.signal is None:
            stop.signal = signum
            stop.arm_deadline()
    try:
        for sig in STOP_SIGNALS:
            signal.signal(sig, on_stop)
        read_fd, write_fd = os.pipe()
        os.set_blocking(write_fd, False)
        signal.set_wakeup_fd(write_fd)
    except ValueError:                    # not the main thread (composed in someone else's process)
        return stop

    def watch():
        os.read(read_fd, 1)               # the first signal
        stop.arm_deadline()
    threading.Thread(target=watch, name='stop-watchdog', daemon=True).start()
    faulthandler.register(signal.SIGQUIT, file=sys.stderr, all_threads=True, chain=False)
    return stop


def arm_exit_watchdog(code: int, seconds: float) -> None:
    """Leave with status `code` in `seconds`, whatever the process is doing then (everything that must be
    saved is saved before this is armed).  Native where possible (`nodes.exit_timer`), else a Python
    timer, which a hang that holds the GIL defeats."""
    if exit_timer.arm(seconds, code):
        return

    def expire():
        sys.stderr.write(f'[WARN] clean-up did not finish within {seconds:g} s: exiting anyway\n')
        sys.stderr.flush()
        os._exit(code)
    timer = threading.Timer(seconds, expire)
    timer.daemon = True
    timer.start()


def shutdown(node: Optional[Node], status: int, stop: Optional[StopRequest] = None, executor=None) -> None:
    """`drain` (after a clean stop) and close() what the node must save within CLOSE_DEADLINE (the stop
    deadline no longer applies once they have begun), then destroy_node and shut the context down within
    CLEANUP_DEADLINE."""
    closes = node is not None and hasattr(node, 'close')
    try:
        if closes:
            (stop or StopRequest()).close_begins()
            arm_exit_watchdog(status, CLOSE_DEADLINE)
            if executor is not None and status == 0:
                taken = drain(node, executor)
                if taken:
                    node.get_logger().info(f'took {taken} messages that had arrived before the stop')
            node.close()
    finally:
        if closes:                        # close()'s deadline is over; a node without close() keeps the
            exit_timer.disarm()           # stop deadline, so that it is gone within STOP_DEADLINE of SIGINT
        arm_exit_watchdog(status, CLEANUP_DEADLINE)
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


def parse_args(node_cls, args=None) -> None:
    """The executable's own arguments (see the module doc): --help exits 0, anything else exits 2; the ROS
    arguments are left to rclpy.init."""
    from rclpy.utilities import remove_ros_args      # a string operation of rcl, no context needed
    argv = list(sys.argv if args is None else args)
    own = remove_ros_args(args=argv)
    prog = os.path.splitext(os.path.basename(own[0]))[0] if own else getattr(node_cls, 'DEFAULT_NAME', '')
    module = sys.modules.get(node_cls.__module__)
    doc = (getattr(module, '__doc__', None) or node_cls.__doc__ or '').strip().split('\n\n')[0]
    parser = argparse.ArgumentParser(
        prog=prog, description=doc, formatter_class=argparse.RawDescriptionHelpFormatter,
        usage=f'{prog} [-h] [--ros-args [-r __ns:=/NS] [-r __node:=NAME] [-p NAME:=VALUE ...] '
              '[--params-file FILE] ...]',
        epilog=parameters_help(node_cls.parameter_specs()))
    parser.parse_args(own[1:])


def run_node(node_cls, args=None, **kwargs) -> None:
    """The main() of a node executable (see the module doc)."""
    parse_args(node_cls, args)
    stop = install_stop_handlers()
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = executor = None
    status = 1                            # until it ends cleanly
    try:
        node = node_cls(**kwargs)
        executor = spin(node, stop)
        status = 0
    except ConfigError as exc:
        status = 2
        rclpy.logging.get_logger(getattr(node_cls, 'DEFAULT_NAME', node_cls.__name__)).fatal(
            f'cannot start: {exc}')
    finally:
        shutdown(node, status, stop, executor)
    if status:
        sys.exit(status)
