"""Messages a subscription never delivered, from the publishers' sequence numbers.  No ROS, no numpy.

DDS numbers each writer's samples 1, 2, 3, ...; rmw hands the number to the reader with each message
(`publication_sequence_number`).  A reader whose history (KEEP_LAST, depth N) is not taken fast enough
replaces its oldest samples without telling anyone: DDS's message_lost event covers samples the *writer*
dropped, not these.  On a topic with one writer, a number that skips ahead is such a hole, of exactly the
skipped size.  A number that goes back is another writer (a respawned publisher starts at 1 again): the
count goes on from it.  A topic whose numbers go back more than MAX_SWITCHES times has several writers
interleaved (a second publisher, forged or not), where skips mean nothing: `SequenceGaps` then stops
counting and says so (`active`); what it counted before stays.
"""
from __future__ import annotations

from typing import Optional

MAX_SWITCHES = 3


class SequenceGaps:
    """The holes in one topic's publication sequence numbers: `see(seq)` returns the messages missed just
    before this one; `missed` is the total."""

    def __init__(self, max_switches: int = MAX_SWITCHES):
        self.max_switches = max_switches
        self.last: Optional[int] = None
        self.missed = 0
        self.switches = 0
        self.active = True

    def see(self, seq: Optional[int]) -> int:
        if not self.active or seq is None or seq <= 0:      # rmw without sequence numbers gives None or 0
            return 0
        if self.last is not None and seq <= self.last:
            self.switches += 1
            if self.switches > self.max_switches:
                self.active = False
                return 0
            self.last = seq
            return 0
        gap = 0 if self.last is None else seq - self.last - 1
        self.last = seq
        self.missed += gap
        return gap

    def stop(self, undo: int = 0) -> None:
        """Stop counting (the topic turned out to have several writers); `undo`: a last gap not to count."""
        self.active = False
        self.missed -= undo
