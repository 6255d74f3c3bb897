"""A launch_testing-style harness for the nmr_formation stack, in plain pytest.

    with launched('config/v_formation.yaml', tmp_path, duration=8.0) as stack:
        # active tests: the stack is up, every pair matched, /formation/start published
        msgs = stack.wait_for_messages('/f1/formation/error', Vector3Stamped, n=50)
        assert stack.subscriptions_of('/f1/controller') == [...]
    # post-shutdown tests: launch-order shutdown done
    assert all(rc == 0 for rc in stack.exit_codes.values())
    assert not stack.leftover_pids()

`launched` builds the plan of a scenario (a path, a dict, or a Scenario), starts the processes on a unique
ROS domain, waits until the graph is ready (all nodes, all pub/sub pairs, the recorder's subscriptions) and
publishes the start.  The handle's helper node is the orchestrator's own node (`/orchestrator`, it owns
the /formation/* publishers), spun by a background executor thread, so tests can create subscriptions on
it and wait on events.  On exit the stack is shut down like `nmr-formation run` does it (SIGINT to the
nodes, then the recorder; SIGTERM / SIGKILL after timeouts) and `exit_codes` / `pids` stay available.
"""
from __future__ import annotations

import contextlib
import os
import threading
import time
from pathlib import Path

import yaml

from nmr_formation import cpu
from nmr_formation.analysis.extent import loop_rates
from nmr_formation.processes import pid_alive
from nmr_formation.scenario import Scenario, load_scenario, parse_scenario
from nmr_formation.stack import Stack

REPO = Path(__file__).resolve().parents[1]
SATURATED = cpu.SATURATED
KEEP_UP = 0.9            # fraction of its configured rate below which a sim has fallen behind
FORMATION_BAND = (0.01, 0.005)   # m: p90 and median of |e| of a follower that keeps formation (wall clock)
STARVED_BAND = (0.04, 0.015)     # m: the same, judged in a starved run (see CpuMeter)


class CpuMeter(cpu.CpuMeter):
    """nmr_formation.cpu's meter, for tests that judge rates or the errors of a wall-clock run: `starved()`
    tells a run the machine starved from a slow node, and the test says which one it judged."""

    def busy(self) -> float:
        busy = super().busy()
        return 0.0 if busy is None else busy

    def starved(self, achieved: float, configured: float) -> bool:
        """The run did not get its cycles: the cores were saturated and the sims' rate `achieved` fell
        below KEEP_UP of the `configured` one."""
        return starved(self.busy(), achieved, configured)


def starved(busy: float, achieved: float, configured: float) -> bool:
    """See CpuMeter.starved (busy: the cores' busy fraction over the same interval)."""
    return busy >= SATURATED and achieved < KEEP_UP * configured


def starvation(busy: float | None, bag, scn: Scenario) -> str | None:
    """Why the recorded wall-clock run `bag` of `scn` was starved, in words for the test's output; None if
    it got its cycles.  Starved: the cores were saturated over the run (`busy`: a CpuMeter's, or run.json's
    `cpu_busy` over the motion; None = not known, not starved) and the
    node furthest behind fell below KEEP_UP of its rate (`starved`): a sim's odometry against the publish
    rate, or a follower's cmd_vel against the control rate (with the sims on time, the controllers are
    the ones a saturated machine holds back: seen, 43 Hz of 100)."""
    if busy is None:
        return None
    rates = loop_rates(bag, scn)
    due = {t: configured for t, (_, _, configured) in rates.items()}
    slowest, ratio = lagging({t: rate for t, (_, rate, _) in rates.items()}, due, scn.control_rate)
    if not starved(busy, ratio, 1.0):
        return None
    return f'starved: cores {100 * busy:.0f} % busy, {slowest} at {ratio * due[slowest]:.0f} of {due[slowest]:g} Hz'


def held_back(bag, scn: Scenario) -> set:
    """The robots of the recorded run `bag` whose loop ran below KEEP_UP of its rate (`loop_rates`;
    `starvation` says whether the machine, not the code, held them back)."""
    return {robot for robot, rate, configured in loop_rates(bag, scn).values() if rate < KEEP_UP * configured}


def lagging(rates: dict, configured: dict, control_rate: float) -> tuple[str, float]:
    """(the topic furthest below its configured rate, its rate as if configured at 1 Hz): `rates` [Hz] per
    topic against `configured` (else `control_rate`); with a busy fraction, what `starved` judges (a
    saturated machine holds back whichever node it holds back)."""
    ratio = {t: r / configured.get(t, control_rate) for t, r in rates.items()}
    slowest = min(ratio, key=ratio.get)
    return slowest, ratio[slowest]


def as_scenario(scenario, out_dir, feedback=None, duration=None) -> Scenario:
    """A Scenario from a path (relative to the repo if not found), a dict (written to out_dir), or a Scenario."""
    if isinstance(scenario, Scenario):
        scn = scenario
    elif isinstance(scenario, dict):
        path = Path(out_dir) / f"{scenario.get('name', 'scenario')}.yaml"
        raw = {k: v for k, v in scenario.items() if k != 'name'}
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(yaml.safe_dump(raw, sort_keys=False))
        scn = parse_scenario(raw, str(path))
    else:
        path = Path(scenario)
        if not path.exists() and (REPO / path).exists():
            path = REPO / path
        scn = load_scenario(path)
    return scn.with_overrides(feedback=feedback, duration=duration)


class Received:
    """Messages of one subscription, with their reception times (time.monotonic)."""

    def __init__(self):
        self.items: list = []
        self._cond = threading.Condition()

    def add(self, msg) -> None:
        with self._cond:
            self.items.append((time.monotonic(), msg))
            self._cond.notify_all()

    def wait(self, n: int, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: len(self.items) >= n, timeout)

    @property
    def messages(self) -> list:
        with self._cond:
            return [m for _, m in self.items]

    def times(self) -> list[float]:
        with self._cond:
            return [t for t, _ in self.items]


class StackHandle:
    """What a test sees of a launched stack."""

    def __init__(self, stack: Stack):
        self.stack = stack
        self.scenario = stack.scenario
        self.specs = stack.specs
        self.out_dir = stack.out_dir
        self.bag = stack.bag
        self.domain_id = stack.domain_id
        self.ready_s = None
        self.cpu = None                   # CpuMeter from the start of the run
        self._executor = None
        self._thread = None
        self._subs = []
        # Held by the executor thread around each spin_once: the tests' subscriptions are created and
        # destroyed only between two, never while that thread builds its wait set (rclpy is not
        # thread-safe there: "InvalidHandle: cannot use Destroyable because destruction was requested").
        self.entity_lock = threading.Lock()

    # -- ROS helpers (active tests)
    @property
    def node(self):
        return self.stack.node

    def spec(self, fqn: str):
        return next(s for s in self.specs if s.fqn == fqn)

    def subscribe(self, topic: str, msg_type, depth: int = 100, raw: bool = False) -> Received:
        """Messages of `topic` from now on (raw: serialized bytes, for counting at the least cost)."""
        from rclpy.qos import QoSProfile
        box = Received()
        with self.entity_lock:
            self._subs.append(self.node.create_subscription(msg_type, topic, box.add, QoSProfile(depth=depth),
                                                            raw=raw))
        return box

    def unsubscribe_all(self) -> None:
        for sub in self._subs:
            with self.entity_lock:
                self.node.destroy_subscription(sub)
        self._subs = []

    def wait_for_messages(self, topic: str, msg_type, n: int = 1, timeout: float = 30.0) -> list:
        """At least n messages of topic (received from now on), or AssertionError after timeout."""
        from rclpy.qos import QoSProfile
        box = Received()
        with self.entity_lock:
            sub = self.node.create_subscription(msg_type, topic, box.add, QoSProfile(depth=max(10, n)))
        try:
            if not box.wait(n, timeout):
                raise AssertionError(f'{topic}: {len(box.items)} of {n} messages within {timeout:g} s')
            return box.messages
        finally:
            with self.entity_lock:
                self.node.destroy_subscription(sub)

    def measure_rates(self, topics: dict, window: float = 2.0, timeout: float = 30.0) -> dict:
        """topic -> rate [Hz] over `window` s of reception, all topics measured at once (topics: name -> type)."""
        boxes = {t: self.subscribe(t, ty, depth=1000, raw=True) for t, ty in topics.items()}
        deadline = time.monotonic() + timeout
        for box in boxes.values():                # start the window at the first message of each
            box.wait(1, max(0.0, deadline - time.monotonic()))
        time.sleep(window)
        rates = {}
        for t, box in boxes.items():
            times = box.times()
            rates[t] = (len(times) - 1) / (times[-1] - times[0]) if len(times) > 2 else 0.0
        self.unsubscribe_all()
        return rates

    def subscriptions_of(self, fqn: str) -> list[str]:
        """Every topic the node subscribes to (graph API), sorted."""
        ns, name = fqn.rsplit('/', 1)
        return sorted(t for t, _ in self.node.get_subscriber_names_and_types_by_node(name, ns or '/'))

    def publications_of(self, fqn: str) -> list[str]:
        ns, name = fqn.rsplit('/', 1)
        return sorted(t for t, _ in self.node.get_publisher_names_and_types_by_node(name, ns or '/'))

    def elapsed(self) -> float:
        return self.stack.elapsed()

    def wait_until(self, t: float, timeout: float = 60.0) -> None:
        """Block until scenario time t (s since the start stamp); AssertionError if a node dies meanwhile."""
        deadline = time.monotonic() + timeout
        while self.elapsed() < t:
            self.check_alive()
            if time.monotonic() > deadline:
                raise AssertionError(f'scenario time {t} s not reached within {timeout} s')
            time.sleep(0.05)

    def check_alive(self) -> None:
        self.stack.check_children()
        if self.stack.failures:
            raise AssertionError('; '.join(self.stack.failures))

    # -- post-shutdown
    def shutdown(self) -> dict:
        """Launch-order shutdown (idempotent); fqn -> exit code."""
        return self.stack.shutdown()

    @property
    def exit_codes(self) -> dict:
        return self.stack.exit_codes()

    @property
    def pids(self) -> list[int]:
        """Every pid any child ever had (respawns included)."""
        return [p for c in self.stack.children for p in c.all_pids]

    def leftover_pids(self) -> list[int]:
        """Children still alive: the known pids, plus any process of ours running an nmr_formation node."""
        alive = {p for p in self.pids if pid_alive(p)}
        return sorted(alive | set(node_processes_of(os.getpid())))

    def log(self, fqn: str) -> str:
        return next(c for c in self.stack.children if c.name == fqn).log_path.read_text(errors='replace')


def node_processes_of(parent_pid: int) -> list[int]:
    """Live processes whose parent is parent_pid and whose command line runs an nmr_formation node (/proc scan)."""
    found = []
    for entry in os.listdir('/proc'):
        if not entry.isdigit():
            continue
        try:
            with open(f'/proc/{entry}/stat') as fh:
                fields = fh.read().rsplit(')', 1)[1].split()
            if int(fields[1]) != parent_pid or fields[0] in ('Z', 'X'):
                continue
            with open(f'/proc/{entry}/cmdline', 'rb') as fh:
                cmdline = fh.read().decode(errors='replace')
        except (OSError, IndexError, ValueError):
            continue
        if 'nmr_formation.nodes.' in cmdline:
            found.append(int(entry))
    return found


@contextlib.contextmanager
def launched(scenario, out_dir, feedback=None, duration=None, domain_id=None, start=True,
             ready_timeout: float = 90.0, respawn=False, compose: str = 'node'):
    """Start the stack of a scenario and yield a StackHandle; launch-order shutdown on exit (see module doc)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    scn = as_scenario(scenario, out_dir, feedback, duration)
    lines = []
    stack = Stack(scn, out_dir, domain_id=domain_id, respawn=respawn, log=lines.append, compose=compose)
    handle = StackHandle(stack)
    handle.log_lines = lines
    stop = threading.Event()
    try:
        t0 = time.monotonic()
        stack.launch()
        stack.ros_init()
        from rclpy.executors import SingleThreadedExecutor
        handle._executor = SingleThreadedExecutor(context=stack.context)
        handle._executor.add_node(stack.node)
        handle._thread = threading.Thread(target=_spin, args=(handle._executor, stack.context, stop, handle.entity_lock),
                                          name='harness-executor', daemon=True)
        handle._thread.start()
        stack.wait_ready(ready_timeout)
        handle.ready_s = time.monotonic() - t0
        if start:
            stack.start()
            handle.cpu = CpuMeter()
        yield handle
    finally:
        try:
            stack.check_children()
            stack.shutdown()
        finally:
            stop.set()
            if handle._thread is not None:
                handle._thread.join(timeout=5.0)
            if handle._executor is not None:
                handle._executor.shutdown(timeout_sec=2.0)
            stack.ros_close()


def _spin(executor, context, stop: threading.Event, lock: threading.Lock) -> None:
    while not stop.is_set() and context.ok():
        try:
            with lock:
                executor.spin_once(timeout_sec=0.05)
        except Exception:             # noqa: BLE001 - context shut down under us
            if not context.ok():
                return
            raise
        time.sleep(0.0005)            # let a thread waiting for the lock have it


# -- summaries from a bag -------------------------------------------------------------------------------------

def start_ns_of(bag) -> int:
    """The start instant of a recorded run (/formation/start stamp)."""
    from nmr_formation.bag import read_bag
    for m in read_bag(bag, topics=['/formation/start']):
        return m.msg.stamp.sec * 1_000_000_000 + m.msg.stamp.nanosec
    raise AssertionError(f'{bag}: no /formation/start recorded')


def summary_from_odom(bag, scenario: Scenario) -> dict:
    """summary.json-like dict computed in the test from the bag's /<robot>/odom (ground truth) poses.

    TODO: drop once nmr_formation.analysis.summary_from_bag is available everywhere; it is the fallback of
    the agreement test.  The error of follower j at each of its odom stamps t is offset_point_error(own
    pose, parent pose linearly interpolated at t), for t in [0, duration].
    """
    import numpy as np

    from nmr_formation.bag import read_bag
    from nmr_formation.core.formation import offset_point_error
    from nmr_formation.core.metrics import follower_summary
    from nmr_formation.nodes.inputs import pose_from_odom

    t0 = start_ns_of(bag)
    names = [r.name for r in scenario.robots]
    series = {n: [] for n in names}
    for m in read_bag(bag, topics=[f'/{n}/odom' for n in names]):
        st = m.msg.header.stamp
        t = (st.sec * 1_000_000_000 + st.nanosec - t0) * 1e-9
        if 0.0 <= t <= scenario.duration + 1e-6:
            series[m.topic.split('/')[1]].append((t, *pose_from_odom(m.msg), m.msg.twist.twist.linear.x,
                                                  m.msg.twist.twist.angular.z))
    arrays = {n: np.array(sorted(v)) for n, v in series.items()}
    out = {'feedback': scenario.feedback, 'task': 'formation', 'followers': {}}
    for f in scenario.followers:
        own, par = arrays[f.name], arrays[f.parent]
        assert len(own) > 10 and len(par) > 10, f'too few odom messages of {f.name} / {f.parent}'
        t = own[:, 0]
        keep = (t >= par[0, 0]) & (t <= par[-1, 0])
        own, t = own[keep], t[keep]
        px = np.interp(t, par[:, 0], par[:, 1])
        py = np.interp(t, par[:, 0], par[:, 2])
        pth = np.interp(t, par[:, 0], np.unwrap(par[:, 3]))
        err = np.array([offset_point_error(tuple(o[1:4]), (x, y, th), f.geometry)
                        for o, x, y, th in zip(own, px, py, pth)])
        out['followers'][f.name] = follower_summary(t, err[:, 0], err[:, 1], own[:, 4], own[:, 5], f.parent)
    return out


def summary_of_run(bag, scenario: Scenario) -> tuple[dict, str]:
    """(summary, source): analysis.summary_from_bag when it exists, else summary_from_odom."""
    try:
        from nmr_formation.analysis import summary_from_bag
    except ImportError:
        return summary_from_odom(bag, scenario), 'odom (test fallback)'
    return summary_from_bag(str(bag)), 'analysis.summary_from_bag'
