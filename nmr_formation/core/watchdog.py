"""The input watchdog every node runs: stale input -> stop -> resume when fresh -> re-initialise after a long stop.

An input is fresh while its latest accepted message is at most `timeout` seconds old.  While any watched
input is stale the node stops its robot (a controller publishes v = w = 0, an observer publishes no
estimate) with ERROR diagnostics; right after the start it first waits up to `timeout` for the first
messages (nothing is stale that was never due).  When every input is fresh again it resumes, and after a
stop longer than `reset_after` it re-initialises the state that the stop made out of date (the ISM's
integral, the stabiliser's kick logic, an observer's estimate).

`Watchdog.check` takes plain numbers (the node clock in seconds, the time since the start, each input's
age or None for never received) and returns a `Decision`; the node does what it says.  No ROS.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

WATCHDOG_PERIOD = 0.02   # s: nodes that run on message arrival look for stale inputs this often
RESET_AFTER_STOP = 1.0   # s: a law stopped longer than this re-initialises its state (the ISM: s = 0)

WAIT = 'waiting_for_inputs'   # right after the start: the first messages are on the way
STOP = 'stopped'              # an input is stale: stop the robot
RUN = 'running'               # every input is fresh
CMD_TIMEOUT = 'cmd_timeout'   # a sim without a fresh command: it holds v = w = 0
STOP_STATES = (STOP, CMD_TIMEOUT)   # the health states (`state` in /diagnostics) of a watchdog stop


def fresh(age: Optional[float], timeout: float) -> bool:
    """Whether an input `age` seconds old (None: never received) is fresh."""
    return age is not None and age <= timeout


@dataclass(frozen=True)
class Decision:
    action: str                            # WAIT, STOP or RUN
    stale: tuple[int, ...] = ()            # WAIT, STOP: the indices of the stale inputs
    new_stop: bool = False                 # STOP: the stop begins now (count a timeout)
    resumed_after: Optional[float] = None  # RUN: a stop just ended, after this many seconds
    reset: bool = False                    # RUN: re-initialise the state (the stop was long)


class Watchdog:
    """The stale/stop/resume policy of one node's inputs (see the module doc).

    `reset_after`: a resume after a stop longer than this many seconds says `reset`; None: after every stop.
    """

    def __init__(self, timeout: float, reset_after: Optional[float] = RESET_AFTER_STOP):
        self.timeout = timeout
        self.reset_after = reset_after
        self.stopped_since: Optional[float] = None     # node clock [s] when the current stop began

    @property
    def stopped(self) -> bool:
        return self.stopped_since is not None

    def stop(self, now: float) -> bool:
        """Stop (also for a reason of the node's own, e.g. a non-finite output); True if the stop begins now."""
        if self.stopped_since is not None:
            return False
        self.stopped_since = now
        return True

    def check(self, now: float, elapsed: float, ages: Sequence[Optional[float]]) -> Decision:
        """What to do at node clock `now` [s], `elapsed` s after the start, with inputs of these `ages`."""
        stale = tuple(i for i, age in enumerate(ages) if not fresh(age, self.timeout))
        if stale:
            if (self.stopped_since is None and all(ages[i] is None for i in stale)
                    and elapsed <= self.timeout):
                return Decision(WAIT, stale)
            return Decision(STOP, stale, new_stop=self.stop(now))
        if self.stopped_since is None:
            return Decision(RUN)
        stopped_for = now - self.stopped_since
        self.stopped_since = None
        return Decision(RUN, resumed_after=stopped_for,
                        reset=self.reset_after is None or stopped_for > self.reset_after)
