"""The run's child processes and their lifecycle, ROS-free.

Every child runs in its own process group (so a Ctrl-C in the terminal reaches only the orchestrator, which
then stops the children in launch order), with ``prctl(PR_SET_PDEATHSIG, SIGINT)``: if the orchestrator is
killed outright every child still gets SIGINT and shuts down cleanly (`die_with_parent`).  `stop_processes`
is the launch escalation: SIGINT, wait, SIGTERM, wait, SIGKILL.
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .launch_plan import NodeSpec

SHUTDOWN_TIMEOUT = 5.0        # s per stage (SIGINT, SIGTERM) of the shutdown
POLL = 0.05                   # s
PR_SET_PDEATHSIG = 1
_libc = ctypes.CDLL(None, use_errno=True)


class StackError(RuntimeError):
    """The stack cannot run: a node died or the graph never became ready.  str() is one line."""


def process_age() -> float | None:
    """Seconds since this process was started (from /proc), i.e. since the command was typed."""
    try:
        with open('/proc/self/stat') as fh:
            start_ticks = int(fh.read().rsplit(')', 1)[1].split()[19])
        return time.clock_gettime(time.CLOCK_BOOTTIME) - start_ticks / os.sysconf('SC_CLK_TCK')
    except (OSError, ValueError, IndexError):
        return None


def die_with_parent(parent_pid: int):
    """A preexec_fn: the child gets SIGINT when this process dies, and has its own process group."""
    def setup():                    # runs in the child between fork and exec: keep it to system calls
        _libc.prctl(PR_SET_PDEATHSIG, signal.SIGINT, 0, 0, 0)
        if os.getppid() != parent_pid:          # the parent died before prctl took effect
            os._exit(1)
        os.setpgid(0, 0)
    return setup


@dataclass
class Child:
    spec: NodeSpec
    log_path: Path
    popen: object = None
    restarts: int = 0
    returncode: int | None = None          # final exit code (after shutdown)
    deaths: list = field(default_factory=list)   # exit codes of unexpected deaths
    all_pids: list = field(default_factory=list)  # every pid it had (respawns)
    pending_resume: bool = False           # died in a lockstep run: restarted once the clock reports the stall
    _log: object = None

    @property
    def name(self) -> str:
        return self.spec.fqn

    def start(self, env: dict, extra=()) -> None:
        import subprocess
        if self._log is None:
            self._log = open(self.log_path, 'wb' if not self.all_pids else 'ab', buffering=0)
        self._log.write(f'--- {time.strftime("%Y-%m-%d %H:%M:%S")} start #{self.restarts}: '
                        f'{" ".join([*self.spec.cmd, *extra])}\n'.encode())
        self.pending_resume = False
        self.popen = subprocess.Popen([*self.spec.cmd, *extra], stdin=subprocess.DEVNULL, stdout=self._log,
                                      stderr=subprocess.STDOUT, env=env,
                                      preexec_fn=die_with_parent(os.getpid()), close_fds=True)
        self.all_pids.append(self.popen.pid)
        self.returncode = None

    def describe(self) -> str:
        """'node /f1/sim', or a composed process with its robots: 'worker /fleet1_nodes (robots leader,
        f1, f3: 6 nodes)'."""
        if not self.spec.members:
            return f'node {self.name}'
        from .launch_plan import composed_robots
        robots = composed_robots(self.spec)
        return (f'worker {self.name} (robot{"s" if len(robots) != 1 else ""} {", ".join(robots)}: '
                f'{len(self.spec.members)} nodes)')

    @property
    def pid(self) -> int | None:
        return self.popen.pid if self.popen is not None else None

    def poll(self) -> int | None:
        return None if self.popen is None else self.popen.poll()

    def alive(self) -> bool:
        return self.popen is not None and self.popen.poll() is None

    def signal(self, sig) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                self.popen.send_signal(sig)

    def close_log(self) -> None:
        if self._log is not None:
            self._log.close()
            self._log = None


def stop_processes(children, timeout: float = SHUTDOWN_TIMEOUT, hurry=lambda: False, log=None) -> None:
    """SIGINT, wait, SIGTERM, wait, SIGKILL, wait: the launch escalation, on one group of children."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        alive = [c for c in children if c.alive()]
        if not alive:
            return
        if sig != signal.SIGINT and log:
            log(f'sending {sig.name} to {", ".join(c.name for c in alive)}')
        if sig == signal.SIGKILL:         # first a stack dump into their logs (nodes.process.install_stop_handlers)
            for c in alive:
                c.signal(signal.SIGQUIT)
            time.sleep(0.3)
        for c in alive:
            c.signal(sig)
        deadline = time.monotonic() + (timeout if sig != signal.SIGKILL else 10.0)
        while time.monotonic() < deadline and any(c.alive() for c in alive):
            if hurry() and sig != signal.SIGKILL:
                deadline = min(deadline, time.monotonic() + 0.5)
            time.sleep(POLL)
    for c in children:
        if c.popen is not None:
            with contextlib.suppress(Exception):
                c.popen.wait(timeout=1.0)


def process_state(pid: int) -> str | None:
    """The process state letter of /proc/<pid>/stat (R, S, T = stopped, Z, ...), None if it is gone."""
    try:
        with open(f'/proc/{pid}/stat') as fh:
            return fh.read().rsplit(')', 1)[1].split()[0]
    except (OSError, IndexError):
        return None


def pid_alive(pid: int) -> bool:
    """Whether a process with that pid still exists (and is not a zombie), from /proc."""
    return process_state(pid) not in (None, 'Z', 'X')


class ServerChild:
    """The discovery server's Popen as stop_processes sees a Child."""

    def __init__(self, popen):
        self.popen, self.name = popen, 'discovery_server'

    def alive(self) -> bool:
        return self.popen.poll() is None

    def signal(self, sig) -> None:
        if self.alive():
            with contextlib.suppress(ProcessLookupError):
                self.popen.send_signal(sig)
