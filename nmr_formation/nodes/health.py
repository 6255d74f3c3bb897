"""A node's health: one DiagnosticStatus on `/diagnostics` at 1 Hz and on every change of level.

It carries the counters `rejected_nonfinite`, `rejected_stale`, `timeouts` (and those a node adds), further
key-values, standing alerts and the `state`.
"""
from __future__ import annotations

from typing import Optional

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.node import Node
from rclpy.time import Time

from nmr_formation.nodes.inputs import seconds
from nmr_formation.interfaces import DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC

OK = 0
WARN = 1
ERROR = 2
LEVEL_NAMES = {OK: 'OK', WARN: 'WARN', ERROR: 'ERROR'}

COUNTERS = ('rejected_nonfinite', 'rejected_stale', 'timeouts')
REPEAT_LOG = 5.0         # s: a repeated rejection (`Health.reject(..., repeat_log=True)`) is logged at most this often
PUBLISH_ON_REJECT = 0.25  # s: a rejection publishes the diagnostics at once, at most this often


class Health:
    """The node's DiagnosticStatus on /diagnostics: at 1 Hz and whenever the level changes.

    `set(level, state, message)` gives the node's main condition (logged once per change of state);
    `reject(counter, what)` counts a rejected input and raises the level to WARN for `hold` seconds.
    """

    def __init__(self, node: Node, robot: str, state: str = 'starting', hold: float = 1.0):
        self._node = node
        self.name = node.get_fully_qualified_name()
        self.robot = robot
        self.counters = {name: 0 for name in COUNTERS}
        self.hold = hold
        self._base = (OK, state, '')
        self._rejection: Optional[tuple[Time, str]] = None
        self._published_level: Optional[int] = None
        self._logged: set[str] = set()        # counters whose first rejection was logged
        self._repeats: dict[str, tuple] = {}  # counter -> (when last logged, rejections since)
        self.values: dict[str, str] = {}      # further key-values (`set_value`)
        self.alerts: dict[str, str] = {}      # standing conditions that hold the level at WARN (`alert`)
        self._published_at: Optional[Time] = None
        self._pub = node.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
        self._timer = node.create_timer(1.0, self._periodic)

    @property
    def state(self) -> str:
        return self._base[1]

    def level(self, now: Optional[Time] = None) -> int:
        return self._effective(now)[0]

    def count(self, counter: str, n: int = 1) -> None:
        self.counters[counter] = self.counters.get(counter, 0) + n

    def set(self, level: int, state: str, message: str = '') -> None:
        old_level, old_state, _ = self._base
        self._base = (level, state, message)
        if state != old_state or level != old_level:
            log = self._node.get_logger()
            text = f'{state}' + (f': {message}' if message else '')
            if level >= ERROR:
                log.error(text)
            elif level == WARN:
                log.warning(text)
            else:
                log.info(text)
        self._maybe_publish()

    def set_value(self, key: str, value) -> None:
        """A key-value of the status; a change is published at once."""
        if self.values.get(key) != str(value):
            self.values[key] = str(value)
            self.publish()

    def reject(self, counter: str, what: str, repeat_log: bool = False) -> None:
        """Count a rejected input, WARN for `hold` s.  Logged the first time; with `repeat_log` again at most
        every REPEAT_LOG s, with the number refused since.  The diagnostics go out at once (at most every
        PUBLISH_ON_REJECT s), so that a burst is reported while it lasts."""
        now = self._node.get_clock().now()
        self.counters[counter] = self.counters.get(counter, 0) + 1
        self._rejection = (now, what)
        if counter not in self._logged:
            self._logged.add(counter)
            self._repeats[counter] = (now, 0)
            further = (f'further ones are logged at most every {REPEAT_LOG:g} s' if repeat_log
                       else 'further ones are only counted')
            self._node.get_logger().warning(f'{what} ({further}; counted in /diagnostics, {counter})')
        elif repeat_log:
            when, since = self._repeats[counter]
            if seconds(now - when) >= REPEAT_LOG:
                self._repeats[counter] = (now, 0)
                self._node.get_logger().warning(f'{what} ({since + 1} refused since the last such line; '
                                                f'{self.counters[counter]} in all, {counter})')
            else:
                self._repeats[counter] = (when, since + 1)
        if self._published_at is None or abs(seconds(now - self._published_at)) >= PUBLISH_ON_REJECT:
            self.publish()
        else:
            self._maybe_publish()

    def alert(self, key: str, message: Optional[str]) -> None:
        """A standing condition (`message`; None clears it) that holds the level at WARN at least, its
        message appended to the status message; logged when it appears or changes."""
        if message is None:
            if self.alerts.pop(key, None) is not None:
                self._node.get_logger().info(f'cleared: {key}')
                self.publish()
            return
        if self.alerts.get(key) != message:
            self.alerts[key] = message
            self._node.get_logger().warning(message)
            self.publish()

    def _effective(self, now: Optional[Time] = None) -> tuple[int, str, str]:
        level, state, message = self._base
        if self._rejection is not None and level < WARN:
            now = now or self._node.get_clock().now()
            when, what = self._rejection
            if seconds(now - when) <= self.hold:
                level, message = WARN, what
        if self.alerts:
            level = max(level, WARN)
            message = '; '.join([m for m in (message, *self.alerts.values()) if m])
        return level, state, message

    def _maybe_publish(self) -> None:
        if self._effective()[0] != self._published_level:
            self.publish()

    def _periodic(self) -> None:
        self.publish()

    def status(self) -> DiagnosticStatus:
        level, state, message = self._effective()
        values = [KeyValue(key=k, value=str(v)) for k, v in self.counters.items()]
        values += [KeyValue(key=k, value=v) for k, v in self.values.items()]
        values.append(KeyValue(key='state', value=state))
        return DiagnosticStatus(level=bytes([level]), name=self.name, message=message,
                                hardware_id=self.robot, values=values)

    def publish(self) -> None:
        status = self.status()
        self._published_level = status.level[0]
        msg = DiagnosticArray()
        self._published_at = self._node.get_clock().now()
        msg.header.stamp = self._published_at.to_msg()
        msg.status = [status]
        self._pub.publish(msg)

