"""A process exit that does not need Python to run: a POSIX timer whose expiry calls `_exit(code)`.

Why.  A stopped node saves what it must (`close()`), then tears down its DDS entities (`destroy_node`).
That teardown can fail to return: the main thread then sits in rclpy's `Node.destroy_node` ->
`destroy_when_not_in_use()`, inside the middleware, holding the GIL.  A `threading.Timer` watchdog cannot
run either, since it needs the GIL, and only the orchestrator's SIGKILL would end the node, which counts as
a failure.

How.  `timer_create(CLOCK_MONOTONIC, SIGEV_THREAD)`: on expiry glibc starts a native thread that calls the
notify function with the timer's value, here `_exit(code)`.  No Python code, no GIL.  `faulthandler`
first writes every thread's Python stack to stderr (the node's log), the evidence of where it hung.

Why not `faulthandler.dump_traceback_later(seconds, exit=True)`, also a native thread: it always exits with
status 1 (CPython's faulthandler calls `_exit(1)`), and a node stopped by SIGINT must exit 0 (`process`
arms this with the run's status); it also keeps one deadline only, which the stack dump here already uses.

Linux / glibc only (the platform of this stack); elsewhere `arm` returns False and the caller falls back to
a Python timer.
"""
from __future__ import annotations

import ctypes
import faulthandler
import sys

CLOCK_MONOTONIC = 1
SIGEV_THREAD = 2


class _Sigevent(ctypes.Structure):
    """struct sigevent (glibc, 64-bit): sigval, signo, notify, then the SIGEV_THREAD union member."""
    _fields_ = [('sigev_value', ctypes.c_void_p),             # union sigval, handed to the function
                ('sigev_signo', ctypes.c_int),
                ('sigev_notify', ctypes.c_int),
                ('sigev_notify_function', ctypes.c_void_p),
                ('sigev_notify_attributes', ctypes.c_void_p),
                ('_pad', ctypes.c_byte * 32)]                 # the union is 48 bytes: 64 in all


class _Timespec(ctypes.Structure):
    _fields_ = [('tv_sec', ctypes.c_long), ('tv_nsec', ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [('it_interval', _Timespec), ('it_value', _Timespec)]


_armed = []                               # keep the timers (and their structs) alive while armed


def disarm() -> None:
    """Delete every timer `arm` armed (and the pending stack dump): a later `arm` sets the new deadline."""
    if _armed:
        libc = ctypes.CDLL(None, use_errno=True)
        while _armed:
            timer_id, _, _ = _armed.pop()
            libc.timer_delete(timer_id)
    faulthandler.cancel_dump_traceback_later()


def arm(seconds: float, code: int = 0, dump_stacks: bool = True) -> bool:
    """In `seconds`, end the process with status `code` from a native thread, whatever Python is doing.

    With `dump_stacks`, faulthandler writes all threads' stacks to stderr 0.1 s before.  Returns False (and
    arms nothing) where POSIX timers are not available through ctypes.
    """
    if not sys.platform.startswith('linux') or ctypes.sizeof(ctypes.c_void_p) != 8:
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        timer_create, timer_settime, exit_fn = libc.timer_create, libc.timer_settime, libc._exit
    except (OSError, AttributeError):
        return False
    event = _Sigevent()
    event.sigev_notify = SIGEV_THREAD
    event.sigev_value = code or None                          # _exit(int) reads the sigval's low 32 bits
    event.sigev_notify_function = ctypes.cast(exit_fn, ctypes.c_void_p).value
    timer_id = ctypes.c_void_p()
    if timer_create(CLOCK_MONOTONIC, ctypes.byref(event), ctypes.byref(timer_id)) != 0:
        return False
    due = _Itimerspec()
    due.it_value.tv_sec = int(seconds)
    due.it_value.tv_nsec = max(1, int((seconds - int(seconds)) * 1e9))
    if timer_settime(timer_id, 0, ctypes.byref(due), None) != 0:
        return False
    _armed.append((timer_id, event, due))
    if dump_stacks and seconds > 0.2:
        faulthandler.dump_traceback_later(seconds - 0.1, repeat=False, file=sys.stderr, exit=False)
    return True
