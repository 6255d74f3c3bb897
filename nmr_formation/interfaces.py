"""The stack's interfaces, each written once: topic names, message types, QoS profiles, the start protocol.

docs/interfaces.md describes them.  Everything here is plain data and needs no rclpy, so the analysis and
the bag code read it too; only `ros_qos` (and the `*_QOS` names, built by it on first use) import rclpy.

Global topics are absolute names; a robot's topics are relative names resolved in its namespace
(`robot_topic('f1', POSE)` is '/f1/pose').  `ROBOT_TOPICS` and `GLOBAL_TOPICS` give each its message type.

QoS: `QOS` maps the name of each profile to a `Qos` (history, depth, reliability, durability, with rmw's
policy names as rosbag2 writes them in offered_qos_profiles); `from nmr_formation.interfaces import
SENSOR_QOS` gives the rclpy QoSProfile of `QOS['SENSOR_QOS']`.
"""
from __future__ import annotations

from dataclasses import dataclass

# -- message types ---------------------------------------------------------------------------------------
T_ODOM = 'nav_msgs/msg/Odometry'
T_POSE2D = 'geometry_msgs/msg/Pose2D'
T_TWIST = 'geometry_msgs/msg/Twist'
T_TWIST_ST = 'geometry_msgs/msg/TwistStamped'
T_VEC = 'geometry_msgs/msg/Vector3Stamped'
T_TRANSFORM = 'geometry_msgs/msg/TransformStamped'
T_STRING = 'std_msgs/msg/String'
T_HEADER = 'std_msgs/msg/Header'
T_DIAG = 'diagnostic_msgs/msg/DiagnosticArray'
T_CLOCK = 'rosgraph_msgs/msg/Clock'
T_MARKERS = 'visualization_msgs/msg/MarkerArray'
T_PARAMETER_EVENT = 'rcl_interfaces/msg/ParameterEvent'
T_LOG = 'rcl_interfaces/msg/Log'

# -- global topics ---------------------------------------------------------------------------------------
ORCHESTRATOR = '/orchestrator'                  # FQN of the orchestrator's own node (publishes the start)
START_TOPIC = '/formation/start'                # Header: stamp = the start instant, frame_id = the run id
SCENARIO_TOPIC = '/formation/scenario'          # String: JSON of the scenario, feedback, clock, run id
HOSTS_TOPIC = '/formation/hosts'                # across hosts: String JSON, each orchestrator's host and scenario digest
DIAGNOSTICS_TOPIC = '/diagnostics'              # every node's health and counters
CLOCK_TOPIC = '/clock'                          # lockstep: simulation time; replay --clock
STATUS_TOPIC = '/formation/lockstep'            # the clock's progress / done / stalled reports (String JSON)
SNAPSHOT_TOPIC = '/formation/lockstep/snapshot'  # the nodes' per-step states (`--respawn`; String JSON)
RECORDED_TOPIC = '/formation/recorded'          # with use_sim_time: the last /clock the recorder wrote
MARKERS_TOPIC = '/formation/markers'            # the recorder's view of the fleet (nmr_formation.view)
FRAMES_TOPIC = '/formation/frames'              # one TransformStamped per robot and view instant
VIEW_TOPICS = (MARKERS_TOPIC, FRAMES_TOPIC)     # what the recorder derives for viewers
TF_TOPIC = '/formation/tf'                      # live view only (foxglove.FrameTransforms)
PARAMETER_EVENTS = '/parameter_events'          # rclpy publishes every accepted parameter set here (every node)
ROSOUT = '/rosout'
WORLD_FRAME = 'world'                           # frame id of every drawn pose

GLOBAL_TOPICS = {START_TOPIC: T_HEADER, SCENARIO_TOPIC: T_STRING, HOSTS_TOPIC: T_STRING, DIAGNOSTICS_TOPIC: T_DIAG,
                 CLOCK_TOPIC: T_CLOCK, STATUS_TOPIC: T_STRING, SNAPSHOT_TOPIC: T_STRING,
                 RECORDED_TOPIC: T_HEADER, MARKERS_TOPIC: T_MARKERS, FRAMES_TOPIC: T_TRANSFORM,
                 PARAMETER_EVENTS: T_PARAMETER_EVENT, ROSOUT: T_LOG}

# -- a robot's topics (relative names) ---------------------------------------------------------------------
POSE = 'pose'                                   # robot_sim: the measured pose
ODOM = 'odom'                                   # robot_sim: the true state with its velocity
CMD_VEL = 'cmd_vel'                             # the command the robot_sim applies
CMD_VEL_OUT = 'cmd_vel_out'                     # robot_sim: the command applied (saturated), stamped
REFERENCE = 'reference'                         # leader_reference: the leader's reference velocity
REFERENCE_POSE = 'reference/pose'               # tracker: the reference unicycle
FORMATION_ERROR = 'formation/error'             # controller: e_x, e_y, e_theta
FORMATION_SLIDING = 'formation/sliding'         # controller: the sliding variables
OBSERVER_DISTURBANCE = 'observer/disturbance'   # extended observer's estimate
OBSERVER_PARENT_VELOCITY = 'observer/parent_velocity'   # velocity observer's estimate
STABILIZER_ERROR = 'stabilizer/error'
TRACKING_ERROR = 'tracking/error'
TRACKING_SLIDING = 'tracking/sliding'

ROBOT_TOPICS = {POSE: T_POSE2D, ODOM: T_ODOM, CMD_VEL: T_TWIST, CMD_VEL_OUT: T_TWIST_ST,
                REFERENCE: T_TWIST_ST, REFERENCE_POSE: T_POSE2D, FORMATION_ERROR: T_VEC,
                FORMATION_SLIDING: T_VEC, OBSERVER_DISTURBANCE: T_VEC, OBSERVER_PARENT_VELOCITY: T_TWIST_ST,
                STABILIZER_ERROR: T_VEC, TRACKING_ERROR: T_VEC, TRACKING_SLIDING: T_VEC}


PARENT = 'parent'                               # a follower's node: the parent's topics, remapped by the plan


def parent_topic(name: str) -> str:
    """A follower node's name of its parent's topic `name` (remapped to the parent's): 'parent/pose'."""
    return f'{PARENT}/{name}'


def robot_topic(robot: str, name: str) -> str:
    """The absolute name of a robot's topic: robot_topic('f1', POSE) -> '/f1/pose'."""
    return f'/{robot}/{name}'


def topic_type(topic: str) -> str | None:
    """The message type of one of the stack's absolute topics (GLOBAL_TOPICS, or a robot's ROBOT_TOPICS
    under its namespace: '/f1/odom' -> T_ODOM); None for a topic the stack does not define."""
    if topic in GLOBAL_TOPICS:
        return GLOBAL_TOPICS[topic]
    parts = topic.split('/', 2)
    return ROBOT_TOPICS.get(parts[2]) if len(parts) == 3 and parts[0] == '' and parts[1] else None


def node_fqn(namespace: str, name: str) -> str:
    """A node's fully qualified name, as the graph lists it: node_fqn('/f1', 'sim') -> '/f1/sim'."""
    return namespace.rstrip('/') + '/' + name


def orchestrator_fqn(host: str | None = None, coordinator: bool = True) -> str:
    """The FQN of a host's orchestrator node: the coordinator's (or a one-host run's) is ORCHESTRATOR, another
    host's ORCHESTRATOR_<host> (docs/deployment.md)."""
    return ORCHESTRATOR if coordinator or host is None else f'{ORCHESTRATOR}_{host}'


def endpoint_fqn(info) -> str:
    """The FQN of the node of an endpoint (rclpy's TopicEndpointInfo)."""
    return node_fqn(info.node_namespace, info.node_name)


# -- the start protocol and readiness ------------------------------------------------------------------------
START_LEAD = 1.0              # s: the start stamp lies this far ahead of its publication, so that every node
                              # has it (and has finished its own discovery) before the instant comes
UNMATCHED_KEY = 'unmatched_inputs'        # /diagnostics: subscriptions without a matched publisher (0: ready)
UNMATCHED_TOPICS_KEY = 'unmatched_topics'  # /diagnostics: their topics
EXTRA_PUBLISHERS_KEY = 'extra_publishers'  # /diagnostics: more publishers on an input than planned
MATCHED_OUTPUTS_KEY = 'matched_outputs'    # /diagnostics: 'topic=n ...', the readers each publisher has matched
UNCOUNTED_OUTPUTS = (DIAGNOSTICS_TOPIC, PARAMETER_EVENTS, ROSOUT)   # infrastructure: not in matched_outputs
EVERY_ORCHESTRATOR_READS = (STATUS_TOPIC,)      # every host's orchestrator has a reader (LockstepWatch)


def format_matched(counts: dict) -> str:
    """The `matched_outputs` value: 'topic=n' per published topic, space separated, sorted."""
    return ' '.join(f'{topic}={n}' for topic, n in sorted(counts.items()))


def parse_matched(text: str) -> dict:
    """topic -> readers matched, from a `matched_outputs` value (malformed items are left out)."""
    out = {}
    for item in text.split():
        topic, _, n = item.rpartition('=')
        if topic and n.isdigit():
            out[topic] = int(n)
    return out


# -- QoS ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Qos:
    """A QoS profile as plain data: rmw's policy names (those of rclpy's enums, lower case)."""
    depth: int
    reliability: str = 'reliable'
    durability: str = 'volatile'
    history: str = 'keep_last'


# A reliable writer can resend a sample that a reader missed (a datagram dropped on a full socket buffer
# while the reader's process was descheduled) only while the sample is still in its history; with
# KEEP_LAST 10 at 100 Hz that is 0.1 s, about one 50 ms heartbeat and the reader's answer on the loaded
# 2-core machine, and a recording then missed a message now and then.  100 samples hold 1 s.  Readers
# keep depth 10: a controller wants the latest sample, not a 1 s backlog after a hiccup.
PUBLISHER_DEPTH = 100
QOS = {
    'SENSOR_QOS': Qos(10),                      # subscriptions to sensor and command topics
    'COMMAND_QOS': Qos(10),                     # (the same)
    'PUBLISHER_QOS': Qos(PUBLISHER_DEPTH),      # their publishers: the same with a deeper history
    'DIAGNOSTICS_QOS': Qos(PUBLISHER_DEPTH),    # /diagnostics, both ends
    'LATCHED_QOS': Qos(1, durability='transient_local'),    # /formation/start, /formation/scenario, /formation/hosts
    # the orchestrators' reader of /formation/hosts: one sample from each host's writer; with depth 1 a sample
    # that came before the reader was taken would replace the one before it (one instance: a keyless topic)
    'HOSTS_READER_QOS': Qos(100, durability='transient_local'),
    'STATUS_QOS': Qos(10, durability='transient_local'),    # /formation/lockstep
    # /clock, the lockstep clock's writer: deep as the other publishers, and more so needed, since it also
    # resends the pending sample every 0.1 s of a slow step (at 0.4 s a step, 100 robots, depth 10 held 2.5
    # steps, and a recorder that fell behind lost 7 /clock samples)
    'CLOCK_QOS': Qos(PUBLISHER_DEPTH),
    'SNAPSHOT_QOS': Qos(10),                    # /formation/lockstep/snapshot, the nodes' publishers
    'SNAPSHOT_READER_QOS': Qos(100),            # ... the clock's subscription (a snapshot per node and step)
    'LATEST_QOS': Qos(1),                       # a viewer that wants the newest message only (the progress line)
}


def ros_qos(spec: Qos):
    """The rclpy QoSProfile of a `Qos`."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    return QoSProfile(history=HistoryPolicy.get_from_short_key(spec.history), depth=spec.depth,
                      reliability=ReliabilityPolicy.get_from_short_key(spec.reliability),
                      durability=DurabilityPolicy.get_from_short_key(spec.durability))


def __getattr__(name: str):
    """`SENSOR_QOS` and the other names of QOS: their rclpy QoSProfile, built (and rclpy imported) on first use."""
    if name in QOS:
        profile = globals()[name] = ros_qos(QOS[name])
        return profile
    raise AttributeError(f'module {__name__!r} has no attribute {name!r}')
