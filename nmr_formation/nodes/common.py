"""The node base classes of nmr_formation: `ShellNode` and `SingleRobotNode`.

The nodes are thin shells around `nmr_formation.core`: they declare their parameters (`nodes.params`), take
their inputs from topics (`nodes.inputs`), call the core once per timer tick or per sample and publish the
result.  What every node shares is here:

* `ShellNode`: a Node that declares the common parameters and its own (`PARAMS`), owns a `Health`
  (`nodes.health`) and a `StartGate` (`nodes.start_gate`), reports unmatched inputs, and guards its inputs
  (docs/interfaces.md, "Input guards"): `plausible` refuses a measured pose that jumps farther than the robot
  can move (`core.plausibility.JumpGuard`, parameters `jump_params`; `rejected_jump`), `accept_pose`
  refuses a misdated one (`core.alignment.misdated`), and `_check_publishers` reports an input topic with
  more publishers than the plan's one (`extra_publishers`, WARN naming them).
* `SingleRobotNode`: its `pose`-watchdog variant for the stabilizer and the tracker; the policy (stale ->
  stop -> resume -> re-initialise after a long stop) is `core.watchdog.Watchdog`, as in every node.

How a node process runs and stops (`run_node`, the executor, signals) is `nmr_formation.nodes.process`.

Every node class takes `**kwargs` through to `rclpy.node.Node`, so nodes can be composed in one process
(several nodes in one executor, each with its own context, namespace, overrides and remappings).  All
time comes from `self.get_clock()`, so `use_sim_time` works.
"""
from __future__ import annotations

import dataclasses
import inspect
import math
import time
from types import SimpleNamespace
from typing import Callable, Optional, Sequence

from geometry_msgs.msg import Pose2D, Twist
from rclpy.node import Node
from rclpy.time import Time

from nmr_formation.core.alignment import MAX_MISDATED, CommandHistory, misdated, sample_period_ns
from nmr_formation.core.plausibility import REINIT, REINIT_SAMPLES, REJECT, JumpBounds, JumpGuard
from nmr_formation.core.watchdog import STOP, WAIT, Watchdog
from nmr_formation.node_params import COMMON_PARAMS, SINGLE_ROBOT_EXTRA, Param
from nmr_formation.nodes.health import ERROR, OK, Health
from nmr_formation.nodes.inputs import (WITH_INFO_MARK, Input, is_finite_pose, measurement_time, stamp_age,
                                        steady_clock, subscribe_with_info)
from nmr_formation.nodes.params import declare_parameters, watch_parameters
from nmr_formation.nodes.start_gate import StartGate
from nmr_formation.interfaces import CMD_VEL, POSE, PUBLISHER_QOS, SENSOR_QOS, START_TOPIC
from nmr_formation.interfaces import CLOCK_TOPIC, PARAMETER_EVENTS

MATCH_CHECK_PERIOD = 0.1      # s, until every subscription has a matched publisher
MATCH_REPORT_PERIOD = 1.0     # s of steady time: the matched report is repeated this often until the start
from nmr_formation.interfaces import (EXTRA_PUBLISHERS_KEY, MATCHED_OUTPUTS_KEY, UNCOUNTED_OUTPUTS,  # noqa: E402
                                      UNMATCHED_KEY, UNMATCHED_TOPICS_KEY, format_matched)
PUBLISHER_CHECK_PERIOD = 0.5  # s: how often a node looks for more publishers on its inputs than planned
PLANNED_PUBLISHERS = 1        # every input topic of the plan has exactly one publisher (launch_plan)
UNWATCHED_TOPICS = (START_TOPIC, CLOCK_TOPIC, PARAMETER_EVENTS)   # (publishers: the orchestrator, the clock)
JUMP_COUNTER = 'rejected_jump'               # input samples refused by the jump guard
REINIT_COUNTER = 'jump_reinit'                # jump guards re-initialised after a silent input
OVER_LIMIT_COUNTER = 'over_limit_commands'    # cmd_vel clipped to the limits (robot_sim)
GUARD_COUNTERS = (JUMP_COUNTER, REINIT_COUNTER, OVER_LIMIT_COUNTER)   # what run.json collects


def jump_bounds_of(p) -> JumpBounds:
    """The JumpBounds of a node's parameters (inactive without `jump_params`)."""
    if not hasattr(p, 'jump_speed'):
        return JumpBounds()
    return JumpBounds(p.jump_speed if p.jump_speed > 0.0 else math.inf,
                      p.jump_turn_rate if p.jump_turn_rate > 0.0 else math.inf, p.jump_slack, p.jump_heading_slack)


class ShellNode(Node):
    """Node with the common parameters (`wait_for_start`, `robot`), a Health and a StartGate.

    A subclass gives its default name and its own parameters in its class statement
    (`class X(ShellNode, name=..., params=...)`: `DEFAULT_NAME`, `PARAMS`); `parameter_specs()` is
    everything it declares (what its --help shows).  Its dynamic parameters take effect through `prepare_parameters`.
    """

    PARAMS: Sequence[Param] = ()
    watchdog: Optional[Watchdog] = None      # the input watchdog of a node with inputs (`watch`)

    @classmethod
    def parameter_specs(cls, params: Optional[Sequence[Param]] = None) -> list[Param]:
        return [*COMMON_PARAMS, *(cls.PARAMS if params is None else params)]

    def __init_subclass__(cls, name: Optional[str] = None, params: Optional[Sequence[Param]] = None, **kwargs):
        """`class X(ShellNode, name='controller', params=SPECS)`: the node's default name (`DEFAULT_NAME`, also
        its executable's) and its own parameter specs (`PARAMS`)."""
        super().__init_subclass__(**kwargs)
        if name is not None:
            cls.DEFAULT_NAME = name
        if params is not None:
            cls.PARAMS = params

    def __init__(self, node_name: Optional[str] = None, params: Optional[Sequence[Param]] = None, **kwargs):
        super().__init__(node_name or self.DEFAULT_NAME, **kwargs)
        robot_default = self.get_namespace().strip('/')
        self.specs = [dataclasses.replace(s, default=robot_default) if s.name == 'robot' else s
                      for s in self.parameter_specs(params)]
        self.p = declare_parameters(self, self.specs)
        self.robot = self.p.robot
        self.base_frame = f'{self.robot}/base_link' if self.robot else 'base_link'
        self.health = Health(self, self.robot, 'waiting_for_start' if self.p.wait_for_start else 'starting')
        self.gate = StartGate(self, self.p.wait_for_start, on_start=self.on_start)
        rate = getattr(self.p, 'pose_rate', 0.0)
        self.pose_period_ns = sample_period_ns(rate) if rate > 0.0 else None
        self.jump_bounds = jump_bounds_of(self.p)
        if self.jump_bounds.active:
            self.health.count(JUMP_COUNTER, 0)               # listed in the diagnostics from the start
        self._foreign: dict[str, tuple] = {}                 # topic -> publishers seen beyond the plan's
        self._publisher_timer = self.create_timer(PUBLISHER_CHECK_PERIOD, self._check_publishers,
                                                  clock=steady_clock())
        # steady: under use_sim_time a ROS-time timer would wait for the first /clock, which comes after
        # the start, which waits for this check
        self._match_reported = float('-inf')     # time.monotonic() of the last repeated matched report
        self._match_timer = self.create_timer(MATCH_CHECK_PERIOD, self._check_matched, clock=steady_clock())
        watch_parameters(self, self.specs, self.prepare_parameters)

    def prepare_parameters(self, p: SimpleNamespace, changed: set) -> Callable[[], None]:
        """Hook: dynamic parameters `changed` are to take the values in `p` (the node's parameters with the
        new values).  Build what the node then runs with, raise ValueError / ConfigError to refuse, and
        return the commit() that puts it in place (see `watch_parameters`).  A node that declares dynamic
        parameters overrides it (and calls the base class's)."""
        return lambda: None

    def create_subscription(self, msg_type, topic, callback, qos_profile, **kwargs):
        """rclpy's create_subscription for message-only callbacks; a callback that takes (msg, info) is
        refused here, under any executor: rclpy 7.1's EventsExecutor (the one node processes spin, see
        `nodes.process`) calls it with a single (msg, info) tuple, which crashed the stabilizer, the tracker
        and the extended observer at their first message.  Such callbacks go through `subscribe_with_info`."""
        if _takes_info(callback) and not getattr(callback, WITH_INFO_MARK, False):
            raise TypeError(f'{self.get_fully_qualified_name()}: the callback of {topic!r} takes (msg, info): '
                            'subscribe with nmr_formation.nodes.inputs.subscribe_with_info')
        return super().create_subscription(msg_type, topic, callback, qos_profile, **kwargs)

    def _check_matched(self) -> None:
        """`unmatched_inputs` in the diagnostics: how many of this node's subscriptions have no publisher
        matched at the DDS level (`get_publisher_count`), and `unmatched_topics` which.  The orchestrator
        starts a run only when every node reports 0: the ROS graph lists both ends of a topic before the two
        processes have discovered each other, and samples published before they have are never delivered,
        so a node could miss its first inputs after the start.

        `matched_outputs` is the other end: the readers each of its publishers has matched at the DDS level
        (`get_subscription_count`).  The two processes discover each other's endpoints separately, so a
        reader that has matched its writer may still be unknown to the writer, which then sends it nothing
        (the recorder missed a follower's first errors that way); the orchestrator compares these counts
        with the readers the plan expects (`readiness.Readiness.outputs_short`).

        The report is repeated every MATCH_REPORT_PERIOD s of steady time until the start instant is known,
        matched or not: a report published before this node's diagnostics writer has matched the
        orchestrator's reader is lost (the topic is volatile), and under lockstep the Health's own 1 Hz
        timer runs on simulation time, which stands still until the start, so it would not send the report
        again; a node still waiting for a publisher whose count does not change would otherwise say nothing
        after a lost first report, and the orchestrator could not name what it waits for."""
        if self.gate.start_time is not None:
            self._match_timer.cancel()
            return
        unmatched = [sub.topic_name for sub in self.subscriptions if sub.get_publisher_count() == 0]
        self.health.set_value(UNMATCHED_TOPICS_KEY, ' '.join(unmatched))
        self.health.set_value(UNMATCHED_KEY, len(unmatched))
        self.health.set_value(MATCHED_OUTPUTS_KEY, format_matched(
            {pub.topic_name: pub.get_subscription_count() for pub in self.publishers
             if pub.topic_name not in UNCOUNTED_OUTPUTS}))
        now = time.monotonic()
        if now - self._match_reported >= MATCH_REPORT_PERIOD:
            self._match_reported = now
            self.health.publish()

    def _check_publishers(self) -> None:
        """`extra_publishers` in the diagnostics, and WARN naming them: input topics with more publishers
        than the plan's one (a second publisher on a parent's pose is a forger, or a mistake).  rclpy 7.1
        does not say which publisher sent a sample (MessageInfo has no publisher_gid before rclpy 10), so
        their samples cannot be told apart: those that jump are refused by `plausible`."""
        found = {}
        for sub in list(self.subscriptions):
            topic = sub.topic_name
            if topic in UNWATCHED_TOPICS:
                continue
            try:
                if self.count_publishers(topic) <= PLANNED_PUBLISHERS:
                    continue
                found[topic] = tuple(sorted(info.node_namespace.rstrip('/') + '/' + info.node_name
                                            for info in self.get_publishers_info_by_topic(topic)))
            except Exception:  # noqa: BLE001 - the graph is gone at shutdown
                return
        if found == self._foreign:
            return
        self._foreign = found
        self.health.set_value(EXTRA_PUBLISHERS_KEY, sum(len(v) - PLANNED_PUBLISHERS for v in found.values()))
        self.health.alert('extra publishers', None if not found else 'more publishers than planned on ' + '; '.join(
            f"{topic} ({', '.join(names)})" for topic, names in sorted(found.items())))

    def plausible(self, inp: 'Input', pose, measured: Time, now: Optional[Time], timeout: float) -> bool:
        """The jump check (`core.plausibility.JumpGuard`) of a measured pose for `inp`: False (counted as
        rejected_jump, WARN, a log line at most every REPEAT_LOG s) when it lies farther from the last
        accepted pose than the robot can move; a new place is taken once its samples agree and the old one
        has gone silent for `timeout` (counted as jump_reinit).  `now`: the arrival (None: judge by
        `measured` alone, as in lockstep)."""
        if not self.jump_bounds.active:
            return True
        if inp.guard is None:
            # lockstep: a genuine sample is never late, so a place far from the accepted one is never the
            # robot's and is never taken (a forger whose numbering runs ahead of a slow step would stall the run)
            inp.guard = JumpGuard(self.jump_bounds, timeout, period=(self.pose_period_ns or 0) * 1e-9,
                                  reinit_samples=None if self.p.lockstep else REINIT_SAMPLES)
        guard = inp.guard
        guard.stale_after = timeout
        verdict = guard.check(pose, measured.nanoseconds * 1e-9, None if now is None else now.nanoseconds * 1e-9)
        if verdict == REJECT:
            self._check_publishers()
            names = self._foreign.get(inp.topic)
            self.health.reject(JUMP_COUNTER, f'refused a {inp.label} ({inp.topic}) {guard.reason}: faster than '
                               'the robot can move' + (f"; publishers: {', '.join(names)}" if names else ''),
                               repeat_log=True)
            return False
        if verdict == REINIT:
            self.health.count(REINIT_COUNTER)
            self.get_logger().warning(f'{inp.label} ({inp.topic}): {guard.reason}, after {guard.reinit_samples} '
                                      f'agreeing samples and {timeout:g} s without one from the old place')
        return True

    def destroy_node(self):
        """A last /diagnostics with the final counters (the recorder, stopped last, records it)."""
        try:
            self.health.publish()
        except Exception:  # noqa: BLE001 - the context may be gone already
            pass
        return super().destroy_node()

    def on_start(self) -> None:
        """Hook: the start instant became known (`self.gate.start_time`, possibly still in the future)."""

    def now(self) -> Time:
        return self.get_clock().now()

    def accept_pose(self, inp: 'Input', msg, info, timeout: float, predict=None) -> bool:
        """A Pose2D for `inp`: refused and counted when non-finite or when it jumps (`plausible`), else
        stored with its measurement time.

        With the sims' sample grid known (`pose_rate`) and `predict(t) -> (pose, speed[, slack])`, the
        robot's predicted pose at t from the previous sample, its speed and the prediction's own error
        bound, a pose that is `misdated` is refused
        and counted (`rejected_misdated`), unless MAX_MISDATED were refused in a row.
        """
        if not is_finite_pose(msg):
            self.health.reject('rejected_nonfinite', f'ignored a non-finite {inp.label} message')
            return False
        now = self.now()
        pose = (msg.x, msg.y, msg.theta)
        grid = None if self.pose_period_ns is None else (self.gate.start_time, self.pose_period_ns)
        measured = measurement_time(self, info, now, timeout, grid)
        if not self.plausible(inp, pose, measured, now, timeout):
            return False
        if (predict is not None and grid is not None and grid[0] is not None and inp.measured is not None
                and inp.measured >= grid[0] and measured > inp.measured):
            predicted = predict(measured)
            if predicted is not None and misdated(pose, predicted[0], predicted[1], self.pose_period_ns * 1e-9,
                                                  *predicted[2:]):
                inp.misdated_in_row += 1
                if inp.misdated_in_row <= MAX_MISDATED:
                    self.health.reject('rejected_misdated', f'ignored a {inp.label} published too late to '
                                       'be dated (more than a sample period)')
                    return False
            inp.misdated_in_row = 0
        inp.put(pose, now, measured)
        return True

    def accept_stamp(self, stamp, now: Time, timeout: float, what: str) -> bool:
        """False (and counted) if a header stamp is older than `timeout` by the node clock."""
        age = stamp_age(now, stamp)
        if age is not None and age > timeout:
            self.health.reject('rejected_stale', f'rejected stale {what} (stamp {age:.2f} s old)')
            return False
        return True

    # -- the input watchdog (`core.watchdog.Watchdog`, in `self.watchdog`) ------------------------------
    @property
    def timeout(self) -> float:
        """The watchdog's timeout [s]: an input older than this is stale."""
        return self.watchdog.timeout

    def watch(self, now: Time, inputs: Sequence[Input], consequence: str):
        """One look of the watchdog at `inputs`: None before the start, else its `Decision`, with the health
        set for WAIT and STOP (ERROR naming the stale inputs and `consequence`, a timeout counted once per
        stop); the node then stops its output (STOP) or runs, re-initialising on `reset`."""
        if not self.gate.started(now):
            return None
        decision = self.watchdog.check(now.nanoseconds * 1e-9, self.gate.elapsed(now),
                                       [inp.age(now) for inp in inputs])
        if decision.action == WAIT:
            self.health.set(OK, WAIT)
        elif decision.action == STOP:
            self._stopped(decision.new_stop, STOP, 'stale: ' + '; '.join(
                inputs[i].describe_stale(now, self.timeout) for i in decision.stale) + ' -> ' + consequence)
        return decision

    def halt(self, now: Time, state: str, message: str) -> None:
        """Stop for a reason of the node's own (a non-finite output): as a stale input does."""
        self._stopped(self.watchdog.stop(now.nanoseconds * 1e-9), state, message)

    def _stopped(self, new_stop: bool, state: str, message: str) -> None:
        if new_stop:
            self.health.count('timeouts')
        self.health.set(ERROR, state, message)

    def publish_cmd(self, v: float, w: float) -> None:
        """cmd_vel (v, w) on `self.cmd_pub`, recorded in `self.commands` (to move the own pose in time)."""
        cmd = Twist()
        cmd.linear.x, cmd.angular.z = float(v), float(w)
        self.commands.record(self.now().nanoseconds, v, w)
        self.cmd_pub.publish(cmd)



class SingleRobotNode(ShellNode):
    """Base of the section 3 nodes (stabilizer, tracker): one `pose` input with a freshness watchdog.

    `control_tick(now)` returns the pose to control with (the latest measured pose moved from the instant
    it was published to `now` with the commands sent since), or None after doing the right thing: nothing
    before the start or while the first pose is on its way, v = w = 0 (ERROR, logged once) while the pose
    is stale.  `on_reset()` is called when a fresh pose comes back after a stop longer than RESET_AFTER_STOP.
    """

    @classmethod
    def parameter_specs(cls, params: Optional[Sequence[Param]] = None) -> list[Param]:
        return [*super().parameter_specs(params), *SINGLE_ROBOT_EXTRA]

    def __init__(self, node_name: Optional[str] = None, params: Optional[Sequence[Param]] = None, **kwargs):
        super().__init__(node_name, params, **kwargs)
        self.watchdog = Watchdog(self.p.pose_timeout)
        self.pose = Input('pose', self.resolve_topic_name(POSE))
        subscribe_with_info(self, Pose2D, POSE, self._on_pose, SENSOR_QOS)
        self.cmd_pub = self.create_publisher(Twist, CMD_VEL, PUBLISHER_QOS)
        self.commands = CommandHistory()

    @property
    def pose_timeout(self) -> float:
        return self.timeout

    def prepare_parameters(self, p, changed):
        base = super().prepare_parameters(p, changed)

        def commit():
            base()
            self.watchdog.timeout = p.pose_timeout
        return commit

    def _on_pose(self, msg, info) -> None:
        self.accept_pose(self.pose, msg, info, self.timeout)

    def stop(self, now: Time, state: str, message: str) -> None:
        self.halt(now, state, message)
        self.publish_cmd(0.0, 0.0)

    def on_reset(self) -> None:
        """Hook: a fresh pose is back after a stop longer than RESET_AFTER_STOP: re-initialise the law."""

    def control_tick(self, now: Time):
        decision = self.watch(now, [self.pose], 'v = w = 0')
        if decision is None or decision.action == WAIT:
            return None
        if decision.action == STOP:
            self.publish_cmd(0.0, 0.0)
            return None
        if decision.reset:
            self.on_reset()
        self.health.set(OK, 'running')
        # the pose now: moved from its publication with the commands sent since (see CommandHistory)
        return self.commands.advance(self.pose.value, self.pose.measured.nanoseconds, now.nanoseconds)


def _takes_info(callback) -> bool:
    """Whether rclpy would call `callback` with (msg, info): it binds two arguments but not one (the rule
    of `rclpy.subscription.Subscription.callback`)."""
    def binds(*args) -> bool:
        try:
            inspect.signature(callback).bind(*args)
            return True
        except TypeError:
            return False
        except ValueError:               # no signature: rclpy decides (and refuses it)
            return False
    return not binds(object()) and binds(object(), object())
