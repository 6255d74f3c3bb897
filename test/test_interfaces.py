"""nmr_formation.interfaces: one definition of each topic, message type and QoS profile, ROS-free."""
import subprocess
import sys

import pytest

from nmr_formation import interfaces


def test_importing_the_interfaces_loads_no_rclpy():
    """The names and plain QoS data need no ROS: analysis and bag import them without rclpy."""
    code = ('import sys; import nmr_formation.interfaces as i; i.QOS["SENSOR_QOS"]; i.robot_topic("f1", i.POSE); '
            'print(any(m == "rclpy" or m.startswith("rclpy.") for m in sys.modules))')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == 'False'


@pytest.mark.parametrize('name, depth, reliability, durability', [
    ('SENSOR_QOS', 10, 'RELIABLE', 'VOLATILE'),
    ('COMMAND_QOS', 10, 'RELIABLE', 'VOLATILE'),
    ('PUBLISHER_QOS', 100, 'RELIABLE', 'VOLATILE'),
    ('DIAGNOSTICS_QOS', 100, 'RELIABLE', 'VOLATILE'),
    ('LATCHED_QOS', 1, 'RELIABLE', 'TRANSIENT_LOCAL'),
    ('HOSTS_READER_QOS', 100, 'RELIABLE', 'TRANSIENT_LOCAL'),
    ('STATUS_QOS', 10, 'RELIABLE', 'TRANSIENT_LOCAL'),
    ('CLOCK_QOS', 100, 'RELIABLE', 'VOLATILE'),
    ('SNAPSHOT_QOS', 10, 'RELIABLE', 'VOLATILE'),
    ('SNAPSHOT_READER_QOS', 100, 'RELIABLE', 'VOLATILE'),
    ('LATEST_QOS', 1, 'RELIABLE', 'VOLATILE'),
])
def test_each_profile_builds_the_rclpy_profile_it_names(name, depth, reliability, durability):
    """`from nmr_formation.interfaces import SENSOR_QOS` is the rclpy profile of QOS['SENSOR_QOS'] (the
    values the nodes used before the profiles moved here), built once."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    profile = getattr(interfaces, name)
    assert profile is getattr(interfaces, name)
    assert profile == QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                                 reliability=ReliabilityPolicy[reliability], durability=DurabilityPolicy[durability])


def test_unknown_names_raise_attribute_error():
    with pytest.raises(AttributeError):
        interfaces.NO_SUCH_QOS    # noqa: B018


def test_the_other_modules_use_these_definitions():
    """The names the nodes, the plan, the recorder and the orchestrator use are these objects."""
    from nmr_formation import launch_plan, view
    from nmr_formation.nodes import common, health, recorder, start_gate
    assert common.SENSOR_QOS is interfaces.SENSOR_QOS and start_gate.LATCHED_QOS is interfaces.LATCHED_QOS
    assert common.START_TOPIC is launch_plan.START_TOPIC is interfaces.START_TOPIC == '/formation/start'
    assert launch_plan.DIAGNOSTICS is health.DIAGNOSTICS_TOPIC is interfaces.DIAGNOSTICS_TOPIC == '/diagnostics'
    assert common.UNMATCHED_KEY is interfaces.UNMATCHED_KEY
    assert view.MARKERS_TOPIC is interfaces.MARKERS_TOPIC and recorder.RECORDED_TOPIC is interfaces.RECORDED_TOPIC
    from nmr_formation import stack
    assert stack.HOSTS_TOPIC is interfaces.HOSTS_TOPIC == '/formation/hosts'
    assert interfaces.GLOBAL_TOPICS[interfaces.HOSTS_TOPIC] == interfaces.T_STRING
    assert interfaces.orchestrator_fqn('station', True) == interfaces.orchestrator_fqn() == interfaces.ORCHESTRATOR
    assert interfaces.orchestrator_fqn('branch1', False) == '/orchestrator_branch1'


def test_every_robot_topic_has_a_message_type():
    assert interfaces.robot_topic('f1', interfaces.FORMATION_ERROR) == '/f1/formation/error'
    assert set(interfaces.ROBOT_TOPICS) >= {interfaces.POSE, interfaces.ODOM, interfaces.CMD_VEL, interfaces.CMD_VEL_OUT}
    assert all(t.count('/msg/') == 1 for t in [*interfaces.ROBOT_TOPICS.values(), *interfaces.GLOBAL_TOPICS.values()])
    assert interfaces.node_fqn('/', 'recorder') == '/recorder' and interfaces.node_fqn('/f1', 'sim') == '/f1/sim'


def test_topic_type_of_global_and_robot_topics():
    assert interfaces.topic_type('/f1/odom') == interfaces.T_ODOM
    assert interfaces.topic_type('/leader/formation/error') == interfaces.T_VEC
    assert interfaces.topic_type(interfaces.DIAGNOSTICS_TOPIC) == interfaces.T_DIAG
    assert interfaces.topic_type(interfaces.MARKERS_TOPIC) == interfaces.T_MARKERS
    assert interfaces.topic_type('/f1/nothing') is None and interfaces.topic_type('odom') is None


def test_matched_outputs_round_trip():
    counts = {'/f1/pose': 3, '/f1/odom': 0}
    assert interfaces.parse_matched(interfaces.format_matched(counts)) == counts
    assert interfaces.parse_matched('/a=1 junk /b=x /c=2') == {'/a': 1, '/c': 2}


def test_readiness_waits_for_every_publisher_to_match_its_planned_readers(tmp_path):
    """A run is not ready while a publisher has matched fewer readers (its `matched_outputs`) than the plan
    gives it plus the orchestrator's own: the recorder's reader had matched f3's error writer, the writer
    not yet the reader, and the bag lacked f3's first 8 errors.  `not_ready` names the node and topic."""
    from pathlib import Path
    from types import SimpleNamespace

    from nmr_formation.scenario import load_scenario
    from nmr_formation.stack import Stack
    scn = load_scenario(Path(__file__).resolve().parents[1] / 'config/v_formation.yaml').with_overrides(
        clock='lockstep')
    stack = Stack(scn, tmp_path)
    stack.node = SimpleNamespace(subscriptions=[SimpleNamespace(topic_name='/f3/formation/error')])
    readers = stack.planned_readers()
    assert readers[('/f3/controller', '/f3/formation/error')] == 1           # the recorder
    assert readers[('/leader/sim', '/leader/cmd_vel_out')] >= 2               # the clock, the recorder, ...
    assert not any(topic in interfaces.UNCOUNTED_OUTPUTS for _, topic in readers)
    stack.unmatched = {s.fqn: 0 for s in stack.specs}
    stack.matched_outputs = {}
    for (pub, topic), n in readers.items():
        stack.matched_outputs.setdefault(pub, {})[topic] = n
    assert stack.unconnected() == ['/f3/controller']                          # the orchestrator's own reader too
    assert stack.outputs_short() == {'/f3/controller': ['/f3/formation/error 1 of 2']}
    stack.matched_outputs['/f3/controller']['/f3/formation/error'] = 2
    assert stack.unconnected() == []
    stack.matched_outputs['/f3/controller']['/f3/formation/error'] = 0
    assert stack.unconnected() == ['/f3/controller']
    line = '; '.join(stack.not_ready([], [], stack.unconnected()))
    assert ('nodes whose publishers have not matched every planned reader: /f3/controller '
            '(/f3/formation/error 0 of 2 readers matched)') in line, line
    assert 'without a matched publisher' not in line
