"""Tests of nmr_formation.bag (rosbag2 bag directories, MCAP storage) and the recorder node.

(a) round trips read back by our reader, rosbags (as a rosbag2 bag directory) and mcap_ros2;
(b) truncated and foreign files and directories; (c) the recorder as a process, stopped by SIGINT,
SIGTERM and SIGKILL.
"""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue  # noqa: E402
from geometry_msgs.msg import Pose2D, Twist  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rclpy.serialization import serialize_message  # noqa: E402

from nmr_formation.orchestrator import pick_domain_id  # noqa: E402
from nmr_formation.bag import (  # noqa: E402
    METADATA_FILE, METADATA_KEY, BagError, BagWriter, DEFAULT_QOS_PROFILES, bag_info, bag_status, locate_bag,
    message_definition, metadata_path, qos_profiles_yaml, read_bag, storage_path,
    type_description_hash)

T0 = 1_700_000_000_000_000_000
TOPICS = {
    '/pose': 'geometry_msgs/msg/Pose2D',
    '/cmd_vel': 'geometry_msgs/msg/Twist',
    '/odom': 'nav_msgs/msg/Odometry',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
}


# ------------------------------------------------------------------------ sample data

def sample(topic, i):
    """A message for ``topic`` whose fields encode ``i``."""
    if topic == '/pose':
        return Pose2D(x=float(i), y=-float(i), theta=0.5)
    if topic == '/cmd_vel':
        msg = Twist()
        msg.linear.x, msg.angular.z = 0.1 * i, -0.2
        return msg
    if topic == '/odom':
        msg = Odometry()
        msg.header.frame_id, msg.child_frame_id = 'odom', f'robot{i}'
        msg.header.stamp.sec = i
        msg.pose.pose.position.x = float(i)
        msg.pose.covariance[0] = 0.01 * i
        return msg
    values = [KeyValue(key='i', value=str(i))]
    return DiagnosticArray(status=[DiagnosticStatus(level=b'\x01', name='rob', values=values)])


def key_of(topic, msg):
    """The ``i`` encoded by :func:`sample`, read from an rclpy, rosbags or mcap_ros2 object."""
    if topic == '/pose':
        return round(msg.x)
    if topic == '/cmd_vel':
        return round(msg.linear.x * 10)
    if topic == '/odom':
        return round(msg.pose.pose.position.x)
    return int(msg.status[0].values[0].value)


def write_sample_bag(path, n=40, chunk_size=1024 * 1024, shuffle_times=True):
    """Write ``n`` messages per topic into the bag directory ``path``; returns the expected
    [(log_ns, topic, i)] sorted."""
    expected = []
    with BagWriter(str(path), chunk_size=chunk_size) as writer:
        for topic, type_name in TOPICS.items():
            writer.add_topic(topic, type_name)
            writer.add_topic(topic, type_name)  # idempotent
        for i in range(n):
            for k, topic in enumerate(TOPICS):
                # Topics interleave with log times slightly out of write order.
                jitter = (3 - k) * 1000 if shuffle_times else k * 1000
                log_ns = T0 + i * 10_000_000 + jitter
                writer.write(topic, serialize_message(sample(topic, i)), log_ns, log_ns - 5)
                expected.append((log_ns, topic, i))
    return sorted(expected)


@pytest.fixture(scope='module')
def sample_bag(tmp_path_factory):
    path = tmp_path_factory.mktemp('bag') / 'sample'
    # A small chunk size gives several chunks whose time ranges overlap.
    expected = write_sample_bag(path, chunk_size=2048)
    return path, expected


# --------------------------------------------------------------------- (a) round trip

def test_round_trip_with_our_reader(sample_bag):
    path, expected = sample_bag
    got = list(read_bag(path))
    assert [(m.log_time_ns, m.topic, key_of(m.topic, m.msg)) for m in got] == expected
    assert all(m.publish_time_ns == m.log_time_ns - 5 for m in got)
    assert {m.topic: m.type_name for m in got} == TOPICS
    odom = next(m.msg for m in got if m.topic == '/odom' and key_of('/odom', m.msg) == 7)
    assert odom.child_frame_id == 'robot7' and odom.header.stamp.sec == 7
    assert odom.pose.covariance[0] == pytest.approx(0.07)


def test_read_bag_topic_filter_and_raw(sample_bag):
    path, expected = sample_bag
    poses = list(read_bag(path, topics=['/pose']))
    assert [key_of('/pose', m.msg) for m in poses] == list(range(40))
    raw = list(read_bag(path, topics='/cmd_vel', raw=True))
    assert raw[3].msg == serialize_message(sample('/cmd_vel', 3))


def test_bag_info(sample_bag):
    path, expected = sample_bag
    info = bag_info(path)
    assert set(info) == set(TOPICS)
    for topic, type_name in TOPICS.items():
        times = [t for t, top, _ in expected if top == topic]
        entry = info[topic]
        assert entry['type'] == type_name and entry['count'] == 40
        assert (entry['first_ns'], entry['last_ns']) == (min(times), max(times))
        assert entry['qos'] == DEFAULT_QOS_PROFILES
        assert entry['type_hash'] == type_description_hash(type_name)


def test_rosbags_reads_our_bag(sample_bag):
    from rosbags.highlevel import AnyReader

    path, expected = sample_bag
    with AnyReader([Path(path)]) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == TOPICS
        got = [(t, c.topic, key_of(c.topic, reader.deserialize(raw, c.msgtype)))
               for c, t, raw in reader.messages()]
        # The type hash rosbags computes from our embedded definition is the stored one.
        for connection in reader.connections:
            assert reader.typestore.hash_rihs01(connection.msgtype) == \
                type_description_hash(connection.msgtype)
            qos = connection.ext.offered_qos_profiles[0]
            assert (qos.reliability.name, qos.durability.name) == ('RELIABLE', 'VOLATILE')
    assert got == expected


@pytest.mark.filterwarnings('ignore::DeprecationWarning')  # mcap_ros2.reader's own notice
def test_mcap_ros2_reads_our_bag(sample_bag):
    from mcap.reader import make_reader
    from mcap_ros2.reader import read_ros2_messages

    path, expected = sample_bag
    got = [(m.log_time_ns, m.channel.topic, key_of(m.channel.topic, m.ros_msg))
           for m in read_ros2_messages(storage_path(path))]
    assert got == expected
    with open(storage_path(path), 'rb') as f:
        reader = make_reader(f)
        assert reader.get_header().profile == 'ros2'
        summary = reader.get_summary()
        assert {s.encoding for s in summary.schemas.values()} == {'ros2msg'}
        for channel in summary.channels.values():
            assert channel.message_encoding == 'cdr'
            assert set(channel.metadata) == {'offered_qos_profiles', 'topic_type_hash'}
            assert channel.metadata['topic_type_hash'].startswith('RIHS01_')
            assert yaml.safe_load(channel.metadata['offered_qos_profiles'])[0]['history'] == \
                'keep_last'
        records = [m for m in reader.iter_metadata() if m.name == 'rosbag2']
    assert records and all(set(r.metadata) == {'serialized_metadata', 'ROS_DISTRO'}
                           for r in records)
    final = yaml.safe_load(records[-1].metadata['serialized_metadata'])
    assert final['version'] == 9 and final['message_count'] == len(expected)
    assert final['ros_distro'] == records[-1].metadata['ROS_DISTRO'] == 'jazzy'
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in final['topics_with_message_count']}
    assert counts == {topic: 40 for topic in TOPICS}


def final_metadata_record(file):
    """The serialized_metadata of the last ``rosbag2`` metadata record of an MCAP file, parsed."""
    from mcap.reader import make_reader

    with open(file, 'rb') as f:
        records = [m for m in make_reader(f).iter_metadata() if m.name == 'rosbag2']
    return yaml.safe_load(records[-1].metadata['serialized_metadata'])


def test_bag_directory_layout_and_metadata_yaml(sample_bag):
    """A bag is a rosbag2 directory: metadata.yaml + <name>_0.mcap; metadata.yaml is the final record."""
    path, expected = sample_bag
    assert sorted(os.listdir(path)) == [METADATA_FILE, 'sample_0.mcap']
    text = Path(metadata_path(path)).read_text()
    assert text.startswith(METADATA_KEY + ':\n  version: 9\n')
    assert '  custom_data: ~\n  ros_distro: jazzy\n' in text       # as rosbag2 (yaml-cpp) writes them
    info = yaml.safe_load(text)[METADATA_KEY]
    assert info == final_metadata_record(storage_path(path))
    assert info['relative_file_paths'] == ['sample_0.mcap'] and info['files'][0]['path'] == 'sample_0.mcap'
    assert info['storage_identifier'] == 'mcap' and info['message_count'] == len(expected)
    assert info['starting_time']['nanoseconds_since_epoch'] == expected[0][0]
    assert info['duration']['nanoseconds'] == expected[-1][0] - expected[0][0]
    assert (info['compression_format'], info['compression_mode']) == ('', '')
    assert info['custom_data'] is None and info['ros_distro'] == 'jazzy'
    qos = info['topics_with_message_count'][0]['topic_metadata']['offered_qos_profiles']
    assert isinstance(qos, list) and qos[0]['reliability'] == 'reliable'   # version 9: a YAML list
    # directory, storage file and the file inside its directory: the same bag
    for given in (path, storage_path(path), str(path) + os.sep):
        where = locate_bag(given)
        assert (where.file, where.directory, where.metadata) == (storage_path(path), str(path), info)
        assert [(m.log_time_ns, m.topic) for m in read_bag(given, raw=True)] == [e[:2] for e in expected]


def test_rosbags_rosbag2_reader_opens_the_directory(sample_bag):
    """rosbags' rosbag2 Reader (metadata.yaml first, as ros2 bag info) opens the directory."""
    from rosbags.rosbag2 import Reader

    path, expected = sample_bag
    with Reader(path) as reader:
        assert {c.topic: c.msgtype for c in reader.connections} == TOPICS
        assert {c.topic: c.msgcount for c in reader.connections} == {t: 40 for t in TOPICS}
        assert reader.message_count == len(expected)
        assert reader.start_time == expected[0][0] and reader.end_time == expected[-1][0] + 1
        assert reader.ros_distro == 'jazzy'
        assert type(reader.storage).__name__ == 'DirectoryReader'     # it went by metadata.yaml
        assert [(t, c.topic) for c, t, _ in reader.messages()] == [e[:2] for e in expected]
        for c in reader.connections:
            assert c.digest == type_description_hash(c.msgtype)
            assert c.ext.offered_qos_profiles[0].reliability.name == 'RELIABLE'


def test_reopened_bag_drops_the_old_metadata(tmp_path):
    """Writing a bag again over an old one removes the old metadata.yaml at once (a killed second
    recording is never described by the first one's metadata) and writes the new one at close()."""
    path = tmp_path / 'again'
    write_sample_bag(path, n=3)
    writer = BagWriter(str(path))
    assert not os.path.exists(metadata_path(path))
    writer.add_topic('/pose', TOPICS['/pose'])
    writer.write('/pose', serialize_message(sample('/pose', 1)), T0, T0)
    writer.close()
    info = yaml.safe_load(Path(metadata_path(path)).read_text())[METADATA_KEY]
    assert info['message_count'] == 1 and info == final_metadata_record(storage_path(path))


def test_message_definition_is_full_dependency_text():
    text = message_definition('nav_msgs/msg/Odometry')
    sep = '=' * 80 + '\n'
    blocks = text.split('\n' + sep)
    names = [b.split('\n', 1)[0] for b in blocks[1:]]
    assert all(n.startswith('MSG: ') for n in names)
    assert len(names) == len(set(names))  # each nested type once
    assert {'MSG: std_msgs/Header', 'MSG: builtin_interfaces/Time',
            'MSG: geometry_msgs/Vector3', 'MSG: geometry_msgs/Quaternion'} <= set(names)
    msg_file = Path(sys.prefix, 'share', 'nav_msgs', 'msg', 'Odometry.msg')
    assert text.startswith(msg_file.read_text() + '\n' + sep + 'MSG: ')
    assert message_definition('geometry_msgs/Pose2D').strip().endswith('float64 theta')
    with pytest.raises(BagError):
        message_definition('no_such_pkg/msg/Nothing')


def test_qos_yaml_matches_rosbag2_format():
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    profile = QoSProfile(depth=5, reliability=ReliabilityPolicy.BEST_EFFORT,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
    text = qos_profiles_yaml([profile, profile])
    lines = text.split('\n')
    assert lines[:4] == ['- history: keep_last', '  depth: 5', '  reliability: best_effort',
                         '  durability: transient_local']
    assert lines[4:7] == ['  deadline:', '    sec: 0', '    nsec: 0']
    assert len(yaml.safe_load(text)) == 2
    assert qos_profiles_yaml([]) == '[]'
    assert yaml.safe_load(DEFAULT_QOS_PROFILES)[0]['deadline'] == {
        'sec': 9223372036, 'nsec': 854775807}


def test_writer_misuse_raises_bag_error(tmp_path):
    writer = BagWriter(str(tmp_path / 'w'))
    writer.add_topic('/pose', 'geometry_msgs/msg/Pose2D')
    with pytest.raises(BagError):
        writer.add_topic('/pose', 'geometry_msgs/msg/Twist')
    with pytest.raises(BagError):
        writer.write('/unknown', b'', 1, 1)
    with pytest.raises(BagError):
        writer.add_topic('/x', 'no_such_pkg/msg/Nothing')
    writer.close()
    writer.close()  # idempotent
    with pytest.raises(BagError):
        writer.write('/pose', serialize_message(Pose2D()), 1, 1)
    (tmp_path / 'a_file').write_text('')
    with pytest.raises(BagError):
        BagWriter(str(tmp_path / 'a_file' / 'w'))
    assert bag_info(tmp_path / 'w')['/pose']['count'] == 0


# ------------------------------------------------------------ (b) truncated / foreign

def assert_one_line_bag_error(path):
    with pytest.raises(BagError) as err:
        read_bag(path)  # raised by the call, before any iteration
    assert str(err.value) and '\n' not in str(err.value)
    with pytest.raises(BagError):
        bag_info(path)


def chunk_ends(path):
    """[(end offset of each chunk, messages in it and all earlier chunks)], via mcap."""
    import io

    from mcap.reader import make_reader
    from mcap.records import Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    data = Path(path).read_bytes()
    with open(path, 'rb') as f:
        indexes = sorted(make_reader(f).get_summary().chunk_indexes,
                         key=lambda c: c.chunk_start_offset)
    ends, total = [], 0
    for index in indexes:
        end = index.chunk_start_offset + index.chunk_length
        chunk = next(iter(StreamReader(io.BytesIO(data[index.chunk_start_offset:end]),
                                       skip_magic=True, emit_chunks=True).records))
        total += sum(isinstance(r, Message) for r in breakup_chunk(chunk))
        ends.append((end, total))
    return ends


def test_truncated_bags_read_complete_prefix(tmp_path):
    full = Path(storage_path(tmp_path / 'full'))
    expected = write_sample_bag(full.parent, n=30, chunk_size=1024, shuffle_times=False)
    data = full.read_bytes()
    cut_path = tmp_path / 'cut.mcap'

    def read_cut(size):
        cut_path.write_bytes(data[:size])
        try:
            got = [(m.log_time_ns, m.topic, key_of(m.topic, m.msg)) for m in read_bag(cut_path)]
        except BagError as err:
            assert '\n' not in str(err)
            return None
        assert sum(e['count'] for e in bag_info(cut_path).values()) == len(got)
        return got

    previous = 0
    for size in sorted(set(range(0, len(data), max(1, len(data) // 150))) | {len(data) - 1}):
        got = read_cut(size)
        if got is None:
            assert size < 200, f'BagError for a cut at {size} of {len(data)} bytes'
            continue
        assert got == expected[:len(got)]  # always a prefix, in order
        assert len(got) >= previous
        previous = len(got)
    ends = chunk_ends(full)
    assert len(ends) > 5
    for end, count in ends:  # a cut right after a chunk keeps every message up to it
        assert len(read_cut(end)) == count
    assert read_cut(len(data)) == expected


def test_killed_writer_file_is_readable(tmp_path):
    """A writer process killed without close() leaves the flushed chunks readable, and no metadata.yaml."""
    path = tmp_path / 'killed'
    script = (
        'import sys, time\n'
        f'sys.path.insert(0, {str(REPO)!r})\n'
        'from nmr_formation.bag import BagWriter\n'
        f'w = BagWriter({str(path)!r}, flush_interval=0.1)\n'
        "w.add_topic('/pose', 'geometry_msgs/msg/Pose2D')\n"
        'i = 0\n'
        'while True:\n'
        "    w.write('/pose', bytes(28), i, i); i += 1; time.sleep(0.002)\n")
    proc = subprocess.Popen([sys.executable, '-c', script])
    try:
        assert wait_for(lambda: bag_count(path, '/pose') >= 100, timeout=20)
    finally:
        proc.kill()
        proc.wait(timeout=10)
    got = list(read_bag(path, raw=True))
    assert len(got) >= 100
    assert [m.log_time_ns for m in got] == list(range(len(got)))
    assert not os.path.exists(metadata_path(path))
    assert locate_bag(path) == (storage_path(path), os.path.normpath(path), None)



def _chunk_indexes(path):
    from mcap.reader import make_reader
    with open(path, 'rb') as f:
        return sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)


def test_corrupt_chunk_ends_the_readable_data(tmp_path):
    """A byte flipped inside a chunk of a closed bag: the chunk fails its check, the data end before it, the
    status names it; a corrupt message index (not needed to read) is skipped and every message is read."""
    full = Path(storage_path(tmp_path / 'full'))
    expected = write_sample_bag(full.parent, n=30, chunk_size=1024, shuffle_times=False)
    data = full.read_bytes()
    ends = chunk_ends(full)
    index = _chunk_indexes(full)[3]
    broken = bytearray(data)
    broken[index.chunk_start_offset + index.chunk_length - 20] ^= 0x5A      # in the compressed data
    path = tmp_path / 'flipped.mcap'
    path.write_bytes(bytes(broken))
    status = bag_status(path)
    assert status.readable == index.chunk_start_offset and status.messages == ends[2][1] and status.lost_data
    assert any(p.startswith(f'corrupt chunk record at offset {index.chunk_start_offset} (') for p in status.problems)
    got = [(m.log_time_ns, m.topic, key_of(m.topic, m.msg)) for m in read_bag(path)]
    assert got == expected[:ends[2][1]]

    from mcap.records import MessageIndex
    from mcap.stream_reader import StreamReader
    with open(full, 'rb') as f:
        offset = 8
        for record in StreamReader(f, skip_magic=False, emit_chunks=True).records:
            if isinstance(record, MessageIndex):
                break
            offset = f.tell()
    broken = bytearray(data)
    broken[offset + 9 + 2:offset + 9 + 6] = (2 ** 32 - 1).to_bytes(4, 'little')  # its array's length
    path.write_bytes(bytes(broken))
    assert [(m.log_time_ns, m.topic, key_of(m.topic, m.msg)) for m in read_bag(path)] == expected
    assert bag_status(path).intact


def test_zero_tail_stops_at_once(tmp_path):
    """A tail of zeros (64 MB here) is where the data end: named, and not read record by record."""
    full = Path(storage_path(tmp_path / 'full'))
    write_sample_bag(full.parent, n=30, chunk_size=1024, shuffle_times=False)
    end, count = chunk_ends(full)[4]
    path = tmp_path / 'zeros.mcap'
    with open(path, 'wb') as f:
        f.write(full.read_bytes()[:end])
        f.truncate(end + 64 * 2 ** 20)
    start = time.process_time()
    status = bag_status(path)
    assert time.process_time() - start < 5.0      # a record-by-record walk of 64 MB of zeros takes minutes
    assert status.readable == end and status.messages == count
    assert any('bytes of zeros after its last complete record' in p for p in status.problems)


def test_reading_raw_needs_no_rclpy(sample_bag, tmp_path):
    """The analysis reads bags where rclpy may be missing: bag_info, bag_status and raw reads, and writing
    with string QoS policies, work with rclpy blocked."""
    path, expected = sample_bag
    script = (
        'import sys\n'
        "sys.modules['rclpy'] = None\n"
        f'sys.path.insert(0, {str(REPO)!r})\n'
        'from nmr_formation.bag import BagWriter, DEFAULT_QOS_PROFILES, bag_info, bag_status, read_bag\n'
        f'info = bag_info({str(path)!r})\n'
        f'n = sum(1 for _ in read_bag({str(path)!r}, raw=True))\n'
        f'w = BagWriter({str(tmp_path / "w")!r}); w.close()\n'
        f'print(n, sum(v["count"] for v in info.values()), bag_status({str(path)!r}).intact)\n')
    proc = subprocess.run([sys.executable, '-c', script], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == [str(len(expected)), str(len(expected)), 'True']


def test_qos_policy_names_are_rclpys():
    """Every rclpy policy is written as rmw spells it (its enum name, lower case) and read back to itself;
    ints as older distributions wrote them read too; unknown names fall back as replay documents."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, ReliabilityPolicy

    from nmr_formation.qos_yaml import qos_from_yaml
    for history in (HistoryPolicy.KEEP_LAST, HistoryPolicy.KEEP_ALL):
        for reliability in (ReliabilityPolicy.RELIABLE, ReliabilityPolicy.BEST_EFFORT):
            for durability in (DurabilityPolicy.VOLATILE, DurabilityPolicy.TRANSIENT_LOCAL):
                profile = {'history': history, 'depth': 3, 'reliability': reliability, 'durability': durability,
                           'liveliness': LivelinessPolicy.MANUAL_BY_TOPIC}
                text = qos_profiles_yaml([profile])
                assert text.split('\n')[0] == f'- history: {history.name.lower()}'
                assert '  liveliness: manual_by_topic' in text
                assert qos_profiles_yaml([{k: int(v) for k, v in profile.items()}]) == text
                q = qos_from_yaml(text)
                assert (q.history, q.depth, q.reliability, q.durability) == (history, 3, reliability, durability)
    assert '  reliability: unknown' in qos_profiles_yaml([{'reliability': 3}])
    assert '  reliability: unknown' in qos_profiles_yaml([{'reliability': 99}])
    assert qos_from_yaml('- reliability: unknown\n  durability: nonsense\n').reliability == ReliabilityPolicy.RELIABLE
    assert qos_from_yaml('- reliability: best_effort\n- reliability: 2\n').reliability == \
        ReliabilityPolicy.BEST_EFFORT


@pytest.mark.parametrize('content', [b'', b'\x89MCA', os.urandom(4096),
                                     json.dumps({'not': 'a bag'}).encode()])
def test_foreign_files_raise_bag_error(tmp_path, content):
    path = tmp_path / 'foreign.mcap'
    path.write_bytes(content)
    assert_one_line_bag_error(path)


def test_missing_directory_and_non_ros2_mcap_raise_bag_error(tmp_path):
    from mcap.writer import Writer

    assert_one_line_bag_error(tmp_path / 'missing.mcap')
    assert_one_line_bag_error(tmp_path)                    # a directory without a bag
    path = tmp_path / 'other.mcap'
    with open(path, 'wb') as f:
        writer = Writer(f)
        writer.start(profile='', library='test')
        schema = writer.register_schema('foo', 'jsonschema', b'{}')
        channel = writer.register_channel('/foo', 'json', schema)
        writer.add_message(channel, 1, b'{}', 1)
        writer.finish()
    assert_one_line_bag_error(path)


@pytest.mark.parametrize('metadata', [None, 'not: [yaml', 'other: 1\n',
                                      METADATA_KEY + ':\n  storage_identifier: sqlite3\n'
                                      '  relative_file_paths: [x_0.db3]\n',
                                      METADATA_KEY + ':\n  storage_identifier: mcap\n'
                                      '  relative_file_paths: [gone_0.mcap]\n'])
def test_directories_that_are_not_bags_raise_bag_error(tmp_path, metadata):
    bag = tmp_path / 'x'
    bag.mkdir()
    if metadata is not None:
        (bag / METADATA_FILE).write_text(metadata)
    assert_one_line_bag_error(bag)


# --------------------------------------------------------------------- (c) live tests

PUBLISHER = '''
import sys
import rclpy
from rclpy.executors import ExternalShutdownException
from geometry_msgs.msg import Pose2D

rclpy.init()
node = rclpy.create_node('pose_publisher')
pub = node.create_publisher(Pose2D, '/pose', 10)
count = [0]


def tick():
    count[0] += 1
    pub.publish(Pose2D(x=float(count[0])))


node.create_timer(0.02, tick)
try:
    rclpy.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
finally:
    node.destroy_node()
    rclpy.try_shutdown()
'''

DOMAIN_ID = pick_domain_id()
MIN_MESSAGES = 25


def ros_env():
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(DOMAIN_ID)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONPATH'] = os.pathsep.join(
        p for p in [str(REPO), env.get('PYTHONPATH', '')] if p)
    return env


def wait_for(predicate, timeout, period=0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period)
    return predicate()


def bag_count(path, topic):
    """Messages on ``topic`` in a bag being written (0 while it does not exist yet)."""
    try:
        return bag_info(path).get(topic, {}).get('count', 0)
    except BagError:
        return 0


def child_pids():
    """PIDs of the live (not zombie) children of this process."""
    me, pids = str(os.getpid()), []
    for entry in os.listdir('/proc'):
        if not entry.isdigit():
            continue
        try:
            with open(f'/proc/{entry}/stat') as f:
                fields = f.read().rsplit(')', 1)[1].split()
        except OSError:
            continue
        if fields[1] == me and fields[0] != 'Z':
            pids.append(int(entry))
    return pids


@pytest.fixture
def processes():
    """Start ROS processes; at the end make sure none is left behind."""
    started = []

    def start(*argv):
        proc = subprocess.Popen([sys.executable, *argv], cwd=str(REPO), env=ros_env(),
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        started.append(proc)
        return proc

    yield start
    leftovers = [p.args for p in started if p.poll() is None]
    for proc in started:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)
    assert not leftovers, f'processes left running: {leftovers}'
    assert child_pids() == []


def start_recording(processes, tmp_path):
    """Start publisher and recorder; return (recorder, bag path) once the bag holds data."""
    script = tmp_path / 'pose_publisher.py'
    script.write_text(PUBLISHER)
    bag = tmp_path / 'live'
    publisher = processes(str(script))
    recorder = processes('-m', 'nmr_formation.nodes.recorder',
                         '--ros-args', '-p', f'output:={bag}')
    if not wait_for(lambda: bag_count(bag, '/pose') >= MIN_MESSAGES, timeout=30):
        recorder.kill()
        pytest.fail(f'no {MIN_MESSAGES} messages recorded: {recorder.communicate()[0]}')
    return publisher, recorder, bag


def stop(proc, sig, timeout=20):
    proc.send_signal(sig)
    output, _ = proc.communicate(timeout=timeout)
    return proc.returncode, output


def check_recording(bag, minimum):
    messages = list(read_bag(bag))
    poses = [m for m in messages if m.topic == '/pose']
    assert len(poses) >= minimum
    xs = [m.msg.x for m in poses]
    assert xs == sorted(xs) and len(set(xs)) == len(xs)
    times = [m.log_time_ns for m in messages]
    assert times == sorted(times)
    assert {m.topic for m in messages} == {'/pose'}  # /rosout, /parameter_events excluded
    return poses


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_recorder_finalizes_on_signal(processes, tmp_path, sig):
    from rosbags.highlevel import AnyReader

    publisher, recorder, bag = start_recording(processes, tmp_path)
    code, output = stop(recorder, sig)
    assert code == 0, output
    assert 'Subscribed to topic /pose [geometry_msgs/msg/Pose2D]' in output
    assert 'Finalized' in output
    poses = check_recording(bag, MIN_MESSAGES)
    info = bag_info(bag)['/pose']
    assert info['count'] == len(poses)
    assert 'reliability: reliable' in info['qos'] and 'durability: volatile' in info['qos']
    assert info['type_hash'] == type_description_hash('geometry_msgs/msg/Pose2D')
    with AnyReader([bag]) as reader:  # rosbags needs a finalized bag (metadata.yaml, summary, footer)
        assert reader.message_count == len(poses)
    assert sorted(os.listdir(bag)) == sorted([METADATA_FILE, os.path.basename(storage_path(bag))])
    assert stop(publisher, signal.SIGINT)[0] == 0


def test_recorder_killed_keeps_all_but_last_second(processes, tmp_path):
    publisher, recorder, bag = start_recording(processes, tmp_path)
    time.sleep(0.5)
    killed_ns = time.time_ns()
    code, _ = stop(recorder, signal.SIGKILL)
    assert code == -signal.SIGKILL
    poses = check_recording(bag, MIN_MESSAGES)
    assert poses[-1].log_time_ns >= killed_ns - 1_000_000_000
    assert not os.path.exists(metadata_path(bag))          # written at close() only
    assert stop(publisher, signal.SIGINT)[0] == 0


def publisher_script(topic: str, depth: int, payload: int, warm_up: int, linger: float) -> str:
    """A reliable publisher on `topic` with history `depth`: waits for a subscriber, publishes `warm_up`
    messages (the recorder takes these), prints 'matched', waits for a line on stdin (the test froze the
    recorder), publishes argv[1] messages of `payload` bytes, prints 'published' and lingers `linger` s
    (heartbeats: the reader learns what it missed, or gets what the writer kept)."""
    return f'''
import sys, time
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_msgs.msg import String

rclpy.init()
node = rclpy.create_node('frozen_test_publisher')
pub = node.create_publisher(String, '{topic}', QoSProfile(depth={depth}, reliability=ReliabilityPolicy.RELIABLE))
deadline = time.monotonic() + 60.0
while pub.get_subscription_count() == 0:
    if time.monotonic() > deadline:
        print('no subscriber', flush=True)
        sys.exit(1)
    time.sleep(0.05)
for _ in range({warm_up}):
    pub.publish(String(data='warm-up'))
    time.sleep(0.05)
print('matched', flush=True)
sys.stdin.readline()
for _ in range(int(sys.argv[1])):
    pub.publish(String(data='x' * {payload}))
    time.sleep(0.0005 if {payload} > 1000 else 0.0)
print('published', flush=True)
time.sleep({linger})
node.destroy_node()
rclpy.try_shutdown()
'''


# reliable with a one-sample history: a sample the reader has not acknowledged when the next one is written
# is gone for good (DDS tells the reader with a GAP)
BURST_PUBLISHER = publisher_script('/burst', depth=1, payload=4000, warm_up=0, linger=2.0)
# reliable and deep enough to keep every sample: nothing is dropped on the writer's side, so what the
# recording lacks was dropped by the reader's own history (depth queue_depth)
DEEP_PUBLISHER = publisher_script('/deep', depth=5000, payload=200, warm_up=10, linger=3.0)


def frozen_recorder_run(tmp_path, name: str, publisher_text: str, burst: int, settle: float = 0.0,
                        recorder_args=()) -> tuple[str, int, str]:
    """Run `publisher_text` (a script: prints 'matched', waits for a line, publishes `burst` messages on
    /<name>, prints 'published') against a recorder that is SIGSTOPped for the burst (`settle` s after
    'matched'); (the recorder's output, messages of /<name> in the bag, its lost summary); it exits 0."""
    from nmr_formation.nodes.recorder import Recorder
    script = tmp_path / f'{name}_publisher.py'
    script.write_text(publisher_text)
    bag = tmp_path / name
    recorder = subprocess.Popen([sys.executable, '-m', 'nmr_formation.nodes.recorder', '--ros-args',
                                 '-p', f'output:={bag}', *recorder_args], cwd=str(REPO), env=ros_env(),
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    publisher = subprocess.Popen([sys.executable, str(script), str(burst)], cwd=str(REPO), env=ros_env(),
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert publisher.stdout.readline().strip() == 'matched'
        time.sleep(settle)
        recorder.send_signal(signal.SIGSTOP)
        publisher.stdin.write('go\n')
        publisher.stdin.flush()
        assert publisher.stdout.readline().strip() == 'published'
        recorder.send_signal(signal.SIGCONT)
        assert publisher.wait(timeout=30) == 0
        code, output = stop(recorder, signal.SIGINT)
    finally:
        for proc in (recorder, publisher):
            if proc.poll() is None:
                proc.send_signal(signal.SIGCONT)
                proc.kill()
                proc.communicate(timeout=10)
    assert code == 0, output
    lost_text = Recorder.lost_from_log(output)
    assert lost_text is not None and lost_text != 'none' and f'/{name}: ' in lost_text, output
    return output, bag_count(bag, f'/{name}'), lost_text


def test_recorder_reports_lost_messages(tmp_path):
    """A recorder frozen (SIGSTOP) while a reliable depth-1 writer sends 8 MB misses messages; DDS reports
    them (message_lost) and the recorder logs each loss and totals them per topic in its final line."""
    burst = 2000
    output, recorded, lost_text = frozen_recorder_run(tmp_path, 'burst', BURST_PUBLISHER, burst)
    lost = int(lost_text.split()[0])
    assert 'message(s) lost before they reached the recorder' in output
    assert lost > 0 and recorded + lost <= burst, (recorded, lost)
    print(f'[lost] recorded {recorded}, reported lost {lost}, of {burst}')





def test_recorder_reports_what_its_own_queue_dropped(tmp_path):
    """A recorder frozen (SIGSTOP) while a writer that keeps every sample sends 1000 more than its
    subscription history holds (queue_depth:=50): DDS reports nothing lost (the writer dropped nothing), the
    recorder's history drops the oldest; the recorder finds the holes in the publication sequence numbers,
    logs them and totals them, and what it recorded plus what it reports lost is exactly what was sent."""
    burst = 1000
    output, recorded, lost_text = frozen_recorder_run(tmp_path, 'deep', DEEP_PUBLISHER, burst, settle=1.0,
                                                       recorder_args=('-p', 'queue_depth:=50'))
    lost = int(lost_text.split()[0])
    assert 'dropped before this recorder took them' in output, output
    assert lost > 0 and recorded + lost == burst + 10, (recorded, lost)
    print(f'[dropped] recorded {recorded}, reported lost {lost}, of {burst + 10}')


def test_recorder_topic_selection(tmp_path):
    """In one process: the topics list, the default exclude and include_hidden."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from std_msgs.msg import String

    from nmr_formation.nodes.recorder import Recorder

    context = Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    recorders = {}
    try:
        node = rclpy.create_node('selection_publisher', context=context)
        publishers = [node.create_publisher(String, t, 10) for t in ('/a', '/b', '/ns/_hidden')]
        options = {
            'all': [],
            'only_b': [Parameter('topics', value=['b'])],
            'hidden': [Parameter('include_hidden', value=True),
                       Parameter('exclude', value='^/a$')],
        }
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        for name, params in options.items():
            output = Parameter('output', value=str(tmp_path / name))
            recorders[name] = Recorder(f'rec_{name}', context=context,
                                       parameter_overrides=[output, *params])
            executor.add_node(recorders[name])
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and not (
                recorders['hidden'].counts.get('/ns/_hidden')
                and recorders['all'].counts.get('/b') and recorders['only_b'].counts.get('/b')):
            for publisher in publishers:
                publisher.publish(String(data='x'))
            executor.spin_once(timeout_sec=0.05)
    finally:
        for recorder in recorders.values():
            recorder.close()
        rclpy.try_shutdown(context=context)
    assert set(recorders['all'].counts) == {'/a', '/b', '/parameter_events'}   # bag.DEFAULT_EXCLUDE: /rosout
    assert set(recorders['only_b'].counts) == {'/b'}
    hidden = set(recorders['hidden'].counts)
    assert {'/b', '/ns/_hidden', '/rosout'} <= hidden and '/a' not in hidden
    info = bag_info(tmp_path / 'hidden')
    assert info['/rosout']['type'] == 'rcl_interfaces/msg/Log'
    assert info['/b']['count'] == recorders['hidden'].counts['/b'] > 0


def test_recorder_reports_its_planned_topics_until_the_start(tmp_path):
    """With expected_topics, the recorder says on /diagnostics which of them have no publisher matched to its
    subscription (unmatched_inputs, unmatched_topics), 0 once a publisher is matched, and stops reporting
    once it has recorded /formation/start."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from std_msgs.msg import Header, String

    from nmr_formation.interfaces import (DIAGNOSTICS_QOS, DIAGNOSTICS_TOPIC, LATCHED_QOS, START_TOPIC,
                                          UNMATCHED_KEY, UNMATCHED_TOPICS_KEY)
    from nmr_formation.nodes.recorder import Recorder

    context = Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    reports = []
    recorder = None
    try:
        node = rclpy.create_node('planned_publisher', context=context)

        def on_diag(msg):
            for st in msg.status:
                if st.name == '/rec_planned':
                    reports.append({kv.key: kv.value for kv in st.values})
        node.create_subscription(DiagnosticArray, DIAGNOSTICS_TOPIC, on_diag, DIAGNOSTICS_QOS)
        recorder = Recorder('rec_planned', context=context, parameter_overrides=[
            Parameter('output', value=str(tmp_path / 'planned')),
            Parameter('expected_topics', value=['/planned', START_TOPIC])])
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        executor.add_node(recorder)

        def spin_until(predicate, timeout=20.0):
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline and not predicate():
                executor.spin_once(timeout_sec=0.05)
            return predicate()
        start_pub = node.create_publisher(Header, START_TOPIC, LATCHED_QOS)
        assert spin_until(lambda: any(r[UNMATCHED_TOPICS_KEY] == '/planned' for r in reports)), reports
        planned = node.create_publisher(String, '/planned', 10)
        assert spin_until(lambda: reports and reports[-1][UNMATCHED_KEY] == '0'), reports[-3:]
        assert planned.get_subscription_count() >= 1
        start_pub.publish(Header(frame_id='run'))
        assert spin_until(lambda: recorder.counts.get(START_TOPIC))
        spin_until(lambda: False, timeout=1.5)                # no report once the start is recorded
        n = len(reports)
        spin_until(lambda: False, timeout=1.5)
        assert len(reports) == n
    finally:
        if recorder is not None:
            recorder.close()
        rclpy.try_shutdown(context=context)


def test_recorder_records_what_arrived_before_the_stop(tmp_path):
    """Messages that DDS delivered to the recorder's reader before the stop but its executor had not taken
    yet (the backlog of a busy machine, whose publishers the orchestrator stopped first) are recorded: after
    the stop the recorder is spun until its readers are empty (`nodes.process.drain`), then the bag is
    closed.  Without the drain the bag held none of the backlog."""
    import rclpy
    from rclpy.context import Context
    from rclpy.duration import Duration
    from rclpy.parameter import Parameter
    from std_msgs.msg import String

    from nmr_formation.interfaces import PUBLISHER_QOS
    from nmr_formation.nodes.process import drain, make_executor
    from nmr_formation.nodes.recorder import Recorder

    backlog = 400
    context = Context()
    rclpy.init(context=context, domain_id=pick_domain_id())
    recorder = None
    try:
        node = rclpy.create_node('backlog_publisher', context=context)
        pub = node.create_publisher(String, '/backlog', PUBLISHER_QOS)
        recorder = Recorder('rec_backlog', context=context,
                            parameter_overrides=[Parameter('output', value=str(tmp_path / 'backlog'))])
        executor = make_executor(context)                   # the recorder's own (nodes.process)
        executor.add_node(recorder)
        deadline = time.monotonic() + 30.0
        while not recorder.counts.get('/backlog') and time.monotonic() < deadline:
            pub.publish(String(data='first'))
            executor.spin_once(timeout_sec=0.1)
        first = recorder.counts.get('/backlog', 0)
        assert first > 0
        for i in range(backlog):                            # the recorder is not spun meanwhile
            pub.publish(String(data=f'm{i}'))
        assert pub.wait_for_all_acked(Duration(seconds=30))  # every one is in the recorder's reader
        node.destroy_publisher(pub)                         # the publishers stop first (Stack.shutdown)
        taken = drain(recorder, executor)
        assert taken == backlog, taken
    finally:
        if recorder is not None:
            recorder.close()
        rclpy.try_shutdown(context=context)
    assert bag_info(tmp_path / 'backlog')['/backlog']['count'] == first + backlog
