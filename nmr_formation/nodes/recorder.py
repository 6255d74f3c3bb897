"""Recorder node: writes every topic to a rosbag2 bag (MCAP storage), like ``ros2 bag record -a -s mcap``.

Every ``DISCOVERY_PERIOD`` seconds the node looks at the ROS graph and subscribes, raw
(CDR bytes, no deserialization), to each new topic that has a publisher and passes the
filters.  The subscription asks for reliable / transient-local delivery only when every
publisher offers it (as rosbag2 does), and the publishers' offered QoS profiles and the
type hash go into the channel metadata.  A message's log time is its reception time and
its publish time the publisher's source timestamp.

Parameters:

* ``output`` (string): the bag directory to write (``OUTPUT/metadata.yaml`` and ``OUTPUT/<name>_0.mcap``,
  see ``nmr_formation.bag``); default ``rosbag2_<date>-<time>`` in the working directory, as rosbag2.
* ``topics`` (string array): record only these topics; empty (default) = all topics.
* ``exclude`` (string): regex (searched) of topics not to record; default
  ``nmr_formation.bag.DEFAULT_EXCLUDE`` (``^/rosout$``); set it to '' to record everything.
* ``include_hidden`` (bool, false): also record hidden topics (a name part starting with _).

From the odometry and ``/formation/scenario`` it records, the recorder also writes what a viewer needs to
show the fleet without configuration (``nmr_formation.view``): ``/formation/markers`` (MarkerArray) and
``/formation/frames`` (``world`` -> ``<robot>/base_link`` TransformStamped), 10 times a second of recorded
time, under the same filters as a recorded topic (``exclude`` can leave them out).  They are built here, not
published: no extra DDS traffic in the run.

Messages that DDS reports lost to a subscription (a reliable writer that had to drop a sample before this
reader acknowledged it; a best-effort gap) are counted per topic (``lost``), and so are the messages this
recorder's own subscription history dropped while it was behind (more than ``queue_depth`` waiting): on a
topic with one publisher every missing message shows as a hole in the publication sequence numbers
(``core.sequence``; the total of such a topic is its holes, which include DDS's count).  Both
are logged as a warning as they happen and totalled in the final log line, so that a recording with a hole
says so.

The bag is finalized on SIGINT / SIGTERM (both end the spin loop of ``nodes.process.run_node``, which
then spins on until no message came for 0.3 s, at most 3 s, so that what had arrived is recorded
(``nodes.process.drain``), and calls ``close()``: MCAP summary, then metadata.yaml) and its MCAP file stays readable up to the last
~0.5 s if the process is killed outright (no metadata.yaml then).
"""
import datetime
import functools
import os
import re
import time

import rclpy
import rclpy.logging
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import ParameterUninitializedException
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.topic_or_service_is_hidden import topic_or_service_is_hidden

from nmr_formation.bag import (BagError, BagWriter, load_message_class, qos_profiles_yaml,
                               storage_path)
from nmr_formation.core.sequence import SequenceGaps
from nmr_formation.nodes.inputs import steady_clock, subscribe_with_info
from nmr_formation.nodes.params import declare_parameters
from nmr_formation.interfaces import CLOCK_TOPIC, FRAMES_TOPIC, MARKERS_TOPIC, RECORDED_TOPIC
from nmr_formation.interfaces import DIAGNOSTICS_TOPIC, PARAMETER_EVENTS, ROSOUT
from nmr_formation.interfaces import DIAGNOSTICS_QOS, START_TOPIC, UNMATCHED_KEY, UNMATCHED_TOPICS_KEY
from nmr_formation.view import ViewWriter

DISCOVERY_PERIOD = 0.2  # s between looks at the graph
MATCH_PERIOD = 0.2  # s between looks at the planned topics' matches, until the start
FLUSH_PERIOD = 0.25  # s between flushes of the bag to the OS
LOST_MARK = '; lost: '  # in the final log line, before lost_summary()
PROGRESS_EVERY = 20  # /clock messages between two reports on RECORDED_TOPIC
SHARED_TOPICS = (DIAGNOSTICS_TOPIC, PARAMETER_EVENTS, ROSOUT)  # every node publishes: no sequence-hole count

from nmr_formation.node_params import RECORDER as PARAMS  # ROS-free, read by nmr-formation check too



def default_output() -> str:
    """rosbag2-style bag directory name from the current local time."""
    return datetime.datetime.now().strftime('rosbag2_%Y_%m_%d-%H_%M_%S')


def request_qos(publishers, depth: int) -> QoSProfile:
    """Subscription QoS compatible with every publisher (rosbag2's adapt_request_to_offers), history `depth`."""
    offers = [p.qos_profile for p in publishers]
    reliable = bool(offers) and all(q.reliability == ReliabilityPolicy.RELIABLE for q in offers)
    latched = bool(offers) and all(
        q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offers)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def publishers_type_hash(publishers) -> str:
    """The RIHS01 type hash the publishers announce, or '' when none is valid."""
    for publisher in publishers:
        text = str(getattr(publisher, 'topic_type_hash', ''))
        if text.startswith('RIHS'):
            return text
    return ''


class Recorder(Node):
    """Subscribe to the graph's topics and write their messages to an MCAP bag."""

    DEFAULT_NAME = 'recorder'

    @classmethod
    def parameter_specs(cls) -> list:
        return list(PARAMS)

    def __init__(self, node_name: str = 'recorder', **kwargs):
        super().__init__(node_name, **kwargs)
        self._declare_parameters()
        self.output = self.get_parameter('output').value or default_output()
        self._topics = {self._absolute(t) for t in self._string_array('topics')}
        exclude = self.get_parameter('exclude').value
        self._exclude = re.compile(exclude) if exclude else None
        self._include_hidden = bool(self.get_parameter('include_hidden').value)
        self.counts = {}
        self.lost = {}  # topic -> messages DDS reported lost to its subscription
        self._gaps = {}  # topic -> core.sequence.SequenceGaps, for topics with one publisher
        self._publisher_counts = {}  # topic -> (monotonic time, publishers then)
        self._queue_depth = int(self.get_parameter('queue_depth').value)
        self._recorded = {}  # topic -> subscription
        self._skipped = set()  # topics that cannot be recorded
        self._bag = self._open_bag(self.output)
        port = int(self.get_parameter('foxglove_port').value)
        if port:                 # `run --foxglove`: the live view from what is recorded (nmr_formation.live)
            from nmr_formation.live import HOST, LiveTee
            self._bag = LiveTee(self._bag, port, self._string_array('foxglove_topics'), self.get_logger().warning)
            if self._bag.server is not None:
                self.get_logger().info(f'Foxglove WebSocket server on ws://{HOST}:{self._bag.port}')
        self._closed = False
        self._view = ViewWriter(self._bag, self._selected)
        self._view_failed = False
        # With use_sim_time (a lockstep run) a message's log time is the node clock at its reception, i.e.
        # simulation time, as rosbag2 records; the timers stay on the steady clock (/clock starts only
        # after the start, which waits for this node's subscriptions).
        self._sim_time = bool(self.get_parameter('use_sim_time').value)
        # ... and it reports how far it has recorded (the last /clock it wrote, every PROGRESS_EVERY), so
        # that a lockstep clock does not run away from a recorder that cannot keep up (nodes/lockstep_clock)
        self._clocks = 0
        self._progress_pub = None
        if self._sim_time:
            from std_msgs.msg import Header
            self._progress_pub = self.create_publisher(Header, RECORDED_TOPIC, 10)
        self._discovery_timer = self.create_timer(DISCOVERY_PERIOD, self._discover, clock=steady_clock())
        # The run starts when the graph lists this node's subscriptions, but a reader the graph lists may not
        # be matched to its writer yet, and a volatile topic's samples sent before that are lost without a
        # loss event (in lockstep the first samples follow the start at once).  So, as the other nodes do,
        # the recorder reports which planned topics have no matched publisher, until it records the start.
        self._expected = sorted({self._absolute(t) for t in self._string_array('expected_topics')})
        self._started = False
        self._match_report = None
        if self._expected:
            from diagnostic_msgs.msg import DiagnosticArray
            self._diag_pub = self.create_publisher(DiagnosticArray, DIAGNOSTICS_TOPIC, DIAGNOSTICS_QOS)
            self._match_timer = self.create_timer(MATCH_PERIOD, self._report_matched, clock=steady_clock())
        self._flush_timer = self.create_timer(FLUSH_PERIOD, self._bag.flush, clock=steady_clock())
        self.get_logger().info(f'Recording to {self.output}')

    # -- setup

    def _declare_parameters(self) -> None:
        declare_parameters(self, PARAMS)

    def _string_array(self, name: str) -> list:
        try:
            return list(self.get_parameter(name).value or [])
        except ParameterUninitializedException:
            return []

    def _open_bag(self, path: str) -> BagWriter:
        if os.path.exists(storage_path(path)):
            self.get_logger().warning(f'the bag {path} exists and will be overwritten')
        return BagWriter(path)

    def _absolute(self, topic: str) -> str:
        return topic if topic.startswith('/') else self.resolve_topic_name(topic)

    # -- discovery

    def _selected(self, topic: str) -> bool:
        if self._topics:
            return topic in self._topics
        if not self._include_hidden and topic_or_service_is_hidden(topic):
            return False
        return not (self._exclude and self._exclude.search(topic))

    def _discover(self) -> None:
        for topic, types in self.get_topic_names_and_types():
            if topic in self._recorded or topic in self._skipped or not self._selected(topic):
                continue
            publishers = self.get_publishers_info_by_topic(topic)
            if publishers:
                self._start_recording(topic, types, publishers)

    def _start_recording(self, topic: str, types, publishers) -> None:
        type_name = types[0]
        if len(types) > 1:
            self.get_logger().warning(f'{topic} has several types {types}; recording {type_name}')
        try:
            msg_class = load_message_class(type_name)
            self._bag.add_topic(topic, type_name, qos_profiles_yaml(
                [p.qos_profile for p in publishers]), publishers_type_hash(publishers))
        except BagError as err:
            self._skipped.add(topic)
            self.get_logger().warning(f'not recording {topic}: {err}')
            return
        self.counts[topic] = 0
        if len(publishers) == 1 and topic not in SHARED_TOPICS:
            self._gaps[topic] = SequenceGaps()
        events = SubscriptionEventCallbacks(message_lost=functools.partial(self._on_lost, topic))
        self._recorded[topic] = subscribe_with_info(
            self, msg_class, topic, functools.partial(self._on_message, topic),
            request_qos(publishers, self._queue_depth), raw=True, event_callbacks=events)
        self.get_logger().info(f'Subscribed to topic {topic} [{type_name}]')

    def _report_matched(self) -> None:
        """`unmatched_inputs` / `unmatched_topics` of the planned topics on /diagnostics: at once when they
        change, else once a second (a report sent before the orchestrator's reader matched is lost)."""
        if self._started:
            self._match_timer.cancel()
            return
        unmatched = [t for t in self._expected
                     if t not in self._recorded or self._recorded[t].get_publisher_count() == 0]
        now = time.monotonic()
        if self._match_report is not None and self._match_report[1] == unmatched and now - self._match_report[0] < 1.0:
            return
        self._match_report = (now, unmatched)
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
        status = DiagnosticStatus(level=DiagnosticStatus.OK, name=self.get_fully_qualified_name(),
                                  message='recording' if not unmatched else f'{len(unmatched)} topics not matched yet',
                                  values=[KeyValue(key=UNMATCHED_KEY, value=str(len(unmatched))),
                                          KeyValue(key=UNMATCHED_TOPICS_KEY, value=' '.join(unmatched))])
        msg = DiagnosticArray(status=[status])
        msg.header.stamp = self.get_clock().now().to_msg()
        self._diag_pub.publish(msg)

    # -- recording

    def _on_message(self, topic: str, data: bytes, info) -> None:
        if self._sim_time:
            log_ns = self.get_clock().now().nanoseconds
        else:
            log_ns = info.get('received_timestamp') or time.time_ns()
        publish_ns = info.get('source_timestamp') or log_ns
        self._bag.write(topic, data, log_ns, publish_ns)
        self.counts[topic] += 1
        if topic == START_TOPIC:
            self._started = True
        gaps = self._gaps.get(topic)
        if gaps is not None:
            missed = gaps.see(info.get('publication_sequence_number'))
            if missed and self._publisher_count(topic) > 1:
                gaps.stop(undo=missed)           # another writer's numbers: holes mean nothing here
                missed = 0
            if missed:
                self.get_logger().warning(
                    f'{topic}: {missed} message(s) dropped before this recorder took them (more than '
                    f'queue_depth = {self._queue_depth} waiting: the recorder fell behind)', throttle_duration_sec=5.0)
        if not self._view_failed:
            try:
                self._view.on_message(topic, data, log_ns)
            except Exception as err:  # noqa: BLE001 - the view never costs the recording a message
                self._view_failed = True
                self.get_logger().warning(f'not writing {MARKERS_TOPIC} and {FRAMES_TOPIC} any more: '
                                          f'{type(err).__name__}: {err}')
        if self._progress_pub is not None and topic == CLOCK_TOPIC:
            self._clocks += 1
            if self._clocks % PROGRESS_EVERY == 0:
                self._report_progress(data)

    def taken(self) -> int:
        """Messages recorded so far (`nodes.process.drain` spins the recorder after the stop until this
        stays still)."""
        return sum(self.counts.values())

    def _publisher_count(self, topic: str) -> int:
        """How many publishers `topic` has (the graph, looked at once a second per topic at most)."""
        now = time.monotonic()
        seen = self._publisher_counts.get(topic)
        if seen is None or now - seen[0] > 1.0:
            seen = self._publisher_counts[topic] = (now, len(self.get_publishers_info_by_topic(topic)))
        return seen[1]

    def _report_progress(self, clock_cdr: bytes) -> None:
        from std_msgs.msg import Header
        from nmr_formation.cdr import header_stamp_ns
        msg = Header(frame_id='recorded')
        msg.stamp.sec, msg.stamp.nanosec = divmod(header_stamp_ns(clock_cdr), 1_000_000_000)
        self._progress_pub.publish(msg)

    def _on_lost(self, topic: str, status) -> None:
        self.lost[topic] = status.total_count
        self.get_logger().warning(f'{topic}: {status.total_count_change} message(s) lost before they reached '
                                  f'the recorder ({status.total_count} in all)')

    def lost_summary(self) -> str:
        """'none' or 'N (topic: n, ...)' of the messages reported lost."""
        # a sequence hole covers every message missing on the topic, those DDS reported lost included
        dropped = {t: g.missed for t, g in self._gaps.items() if g.missed}
        lost = {t: max(self.lost.get(t, 0), dropped.get(t, 0)) for t in sorted(set(self.lost) | set(dropped))}
        lost = {t: n for t, n in lost.items() if n}
        if not lost:
            return 'none'
        return f"{sum(lost.values())} ({', '.join(f'{t}: {n}' for t, n in lost.items())})"

    @staticmethod
    def lost_from_log(text: str) -> str | None:
        """lost_summary() as a recorder's final log line in `text` gives it; None when there is none (the
        recorder was killed before it finalized)."""
        lines = [ln for ln in text.splitlines() if 'Finalized ' in ln and LOST_MARK in ln]
        return lines[-1].split(LOST_MARK, 1)[1].strip() if lines else None

    def close(self) -> None:
        """Stop recording and finalize the bag (summary, metadata); idempotent."""
        if self._closed:
            return
        self._closed = True
        # Finalize the bag first: whatever interrupts the clean-up after this, the file is complete.
        self._bag.close()
        for timer in (self._discovery_timer, self._flush_timer):
            self.destroy_timer(timer)
        for subscription in self._recorded.values():
            self.destroy_subscription(subscription)
        # After rclpy shutdown the node's logger can no longer publish to /rosout, so a
        # logger of another name (not forwarded to /rosout) reports the end.
        logger = self.get_logger()
        if not self.context.ok():
            logger = rclpy.logging.get_logger(f'{logger.name}.close')
        logger.info(f'Finalized {self.output}: {sum(self.counts.values())} messages '
                    f'on {len(self.counts)} topics{LOST_MARK}{self.lost_summary()}')


def main(args=None):
    """`ros2 run nmr_formation recorder`: the shared node main (clean exit 0 on SIGINT/SIGTERM); the bag is
    finalized by `close()` before the node is destroyed."""
    from nmr_formation.nodes.process import run_node
    run_node(Recorder, args)


if __name__ == '__main__':
    main()
