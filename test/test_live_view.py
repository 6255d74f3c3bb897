"""Live view (nmr_formation.live, nmr_formation.view): the Foxglove WebSocket server of `replay --foxglove`
and `run --foxglove`, the view messages the recorder writes, and the shipped layout."""
from __future__ import annotations

import json
import math
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import bagfactory
from nmr_formation import live, view
from nmr_formation.bag import BagWriter, read_bag

pytest.importorskip('foxglove')
websockets = pytest.importorskip('websockets.sync.client')
from websockets.exceptions import ConnectionClosed  # noqa: E402
websockets.ConnectionClosed = ConnectionClosed

REPO = Path(__file__).resolve().parents[1]
FLEET = REPO / 'config' / 'v_formation.yaml'
SUBPROTOCOL = 'foxglove.sdk.v1'         # foxglove-sdk 0.30's name of the protocol (v1 was foxglove.websocket.v1)


def free_port() -> int:
    with socket.socket() as s:
        s.bind((live.HOST, 0))
        return s.getsockname()[1]


def env(domain: int) -> dict:
    e = dict(os.environ)
    e['ROS_DOMAIN_ID'] = str(domain)
    e['PYTHONPATH'] = os.pathsep.join([str(REPO), e.get('PYTHONPATH', '')])
    return e


class Client:
    """A Foxglove WebSocket client (protocol v1: advertise, subscribe, binary message data)."""

    def __init__(self, port: int, timeout: float = 30.0):
        deadline = time.monotonic() + timeout
        while True:
            try:
                self.ws = websockets.connect(f'ws://{live.HOST}:{port}', subprotocols=[SUBPROTOCOL],
                                             open_timeout=5, max_size=None)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        self.channels = {}          # topic -> channel dict
        self.subscribed = {}        # subscription id -> topic
        self.received = {}          # topic -> [(wall time, log time ns, payload)]

    def pump(self, seconds: float, want=()) -> None:
        """Read for `seconds`, subscribing to each topic of `want` as soon as it is advertised."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                msg = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except websockets.ConnectionClosed:        # the server ended (the replay is over)
                return
            if isinstance(msg, str):
                op = json.loads(msg)
                if op.get('op') == 'advertise':
                    new = []
                    for ch in op['channels']:
                        self.channels[ch['topic']] = ch
                        if ch['topic'] in want and ch['topic'] not in self.subscribed.values():
                            sid = len(self.subscribed) + 1
                            self.subscribed[sid] = ch['topic']
                            new.append({'id': sid, 'channelId': ch['id']})
                    if new:
                        self.ws.send(json.dumps({'op': 'subscribe', 'subscriptions': new}))
            elif msg[0] == 1:                  # message data: opcode, subscription id, log time, payload
                sid, log_ns = struct.unpack_from('<IQ', msg, 1)
                self.received.setdefault(self.subscribed[sid], []).append((time.monotonic(), log_ns, msg[13:]))

    def close(self):
        self.ws.close()


def test_layout_is_the_generated_one_and_names_recorded_topics(tmp_path):
    """The shipped layout is valid JSON, is what live.layout_for makes for the fleet file, and every topic
    it plots or draws exists in a recording of that fleet (the view topics: written by the recorder)."""
    from nmr_formation.scenario import load_scenario
    shipped = json.loads((REPO / 'foxglove' / live.LAYOUT_FILE).read_text())
    assert shipped == json.loads(live.layout_for(load_scenario(FLEET)))
    refs = set()

    def walk(node):
        if isinstance(node, dict):
            for k, v in node.items():
                if k == 'value' and isinstance(v, str) and v.startswith('/'):
                    refs.add(v.split('.', 1)[0])
                elif k in ('topics',) and isinstance(v, dict):
                    refs.update(v)
                elif k == 'topicToRender':
                    refs.add(v)
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)
    walk(shipped)
    made = bagfactory.write_bag(tmp_path / 'bag', scenario=FLEET, duration=1.0)
    recorded = {m.topic for m in read_bag(made.path, raw=True)} | {view.MARKERS_TOPIC, view.FRAMES_TOPIC}
    assert refs and refs <= recorded, sorted(refs - recorded)
    assert any('/formation/error' in r for r in refs) and any(r.endswith('/cmd_vel') for r in refs)


def test_odom_pose_reads_the_serialized_message_as_deserializing_does():
    """The view reads each odometry sample in place (no message built): stamp, position and heading equal,
    bit for bit, what deserializing gives, for frame ids of every length modulo the 4- and 8-byte CDR
    alignments; a buffer cut short raises instead of returning garbage."""
    from nav_msgs.msg import Odometry
    from rclpy.serialization import serialize_message
    rng = np.random.default_rng(7)
    for n in range(10):
        for m in range(10):
            msg = Odometry()
            msg.header.frame_id, msg.child_frame_id = 'w' * n, 'c' * m
            msg.header.stamp.sec, msg.header.stamp.nanosec = int(rng.integers(0, 2**31)), int(rng.integers(0, 10**9))
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            p.x, p.y, p.z = rng.normal(size=3) * 100
            yaw = float(rng.uniform(-math.pi, math.pi))
            q.z, q.w = math.sin(yaw / 2), math.cos(yaw / 2)
            msg.pose.covariance = list(rng.normal(size=36))
            msg.twist.twist.linear.x = float(rng.normal())
            cdr = serialize_message(msg)
            assert view.odom_pose(cdr) == view._odom_pose_deserialized(cdr), (n, m)
    with pytest.raises(struct.error):
        view.odom_pose(cdr[:40])


def test_view_writer_draws_every_robot_its_slot_and_frames(tmp_path):
    """The recorder's view messages from a recording's stream: 10 Hz, a triangle per robot, a slot outline
    per follower that the follower reaches as the formation settles, world -> <robot>/base_link frames."""
    from geometry_msgs.msg import TransformStamped
    from rclpy.serialization import deserialize_message
    from visualization_msgs.msg import Marker, MarkerArray
    made = bagfactory.write_bag(tmp_path / 'src', scenario=FLEET, duration=8.0, keep_records=True)
    robots = [r.name for r in made.scenario.robots]
    with BagWriter(str(tmp_path / 'out')) as out:
        writer = view.ViewWriter(out)
        for log_ns, topic, data, _ in made.records:
            writer.on_message(topic, data, log_ns)
    markers = [deserialize_message(m.msg, MarkerArray) for m in read_bag(tmp_path / 'out', raw=True)
               if m.topic == view.MARKERS_TOPIC]
    frames = [deserialize_message(m.msg, TransformStamped) for m in read_bag(tmp_path / 'out', raw=True)
              if m.topic == view.FRAMES_TOPIC]
    assert 75 <= len(markers) <= 85                      # 8 s at 10 Hz
    last = markers[-1].markers
    bodies = [m for m in last if m.ns == 'robots']
    assert len(bodies) == len(robots) and all(m.type == Marker.TRIANGLE_LIST and len(m.points) == 3
                                              for m in bodies)
    slots = {m.id: m for m in last if m.ns == 'slots'}
    assert len(slots) == len(robots) - 1
    for i, r in enumerate(robots[1:], start=1):          # settled (< 1 cm by 5.6 s): the slot is the robot
        body = next(m for m in bodies if m.id == i)
        for p, q in zip(body.points, slots[i].points):
            assert math.hypot(p.x - q.x, p.y - q.y) < 0.02, r
    edges = next(m for m in last if m.ns == 'edges')
    assert len(edges.points) == 2 * (len(robots) - 1)
    assert {f.child_frame_id for f in frames} == {view.base_frame(r) for r in robots}
    assert all(f.header.frame_id == view.WORLD_FRAME for f in frames)


def _served(args, want, seconds: float, connect_timeout: float = 30.0):
    """`nmr-formation ARGS --foxglove PORT` with a client subscribed to the topics `want` for `seconds` (until
    the server ends): (its output, the client).  The command must exit 0."""
    from nmr_formation.orchestrator import pick_domain_id
    port = free_port()
    proc = subprocess.Popen([sys.executable, '-m', 'nmr_formation.cli', *args, '--foxglove', str(port)],
                            env=env(pick_domain_id()), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        client = Client(port, timeout=connect_timeout)
        client.pump(seconds, want=want)
        client.close()
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, out
    return out, client


def test_replay_foxglove_serves_every_robot_at_the_recorded_rate(tmp_path):
    """A client connected to `replay --foxglove` receives every robot's odometry at the recorded rate."""
    made = bagfactory.write_bag(tmp_path / 'bag', scenario=FLEET, duration=4.0)
    robots = [r.name for r in made.scenario.robots]
    out, client = _served(['replay', made.path, '--delay', '3'], {f'/{r}/odom' for r in robots} | {view.FRAMES_TOPIC},
                          12.0)
    assert client.channels[f'/{robots[0]}/odom']['encoding'] == 'cdr'
    assert client.channels[f'/{robots[0]}/odom']['schemaName'] == 'nav_msgs/msg/Odometry'
    for r in robots:
        got = client.received.get(f'/{r}/odom', [])
        recorded = made.counts[f'/{r}/odom']
        assert len(got) >= 0.9 * recorded, (r, len(got), recorded)
        span = got[-1][0] - got[0][0]
        rate = (len(got) - 1) / span
        assert abs(rate - made.scenario.simulation.publish_rate) <= 0.1 * made.scenario.simulation.publish_rate, (r, rate)


def test_run_foxglove_without_client_completes_and_records_the_view(tmp_path):
    """A short `run --foxglove` with no client connected ends normally, and its bag holds the fleet view."""
    from nmr_formation.orchestrator import pick_domain_id
    port = free_port()
    out_dir = tmp_path / 'run'
    proc = subprocess.run([sys.executable, '-m', 'nmr_formation.cli', 'run', str(FLEET), '--duration', '2',
                           '--foxglove', str(port), '--out', str(out_dir), '--no-progress'],
                          env=env(pick_domain_id()), capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f'ws://{live.HOST}:{port}' in proc.stdout
    counts = {}
    for m in read_bag(out_dir / 'v_formation', raw=True):
        counts[m.topic] = counts.get(m.topic, 0) + 1
    assert counts.get(view.MARKERS_TOPIC, 0) >= 15, counts
    assert counts.get(view.FRAMES_TOPIC, 0) >= 15 * 5
    # the recorder serves it: no process of its own
    assert 'Foxglove WebSocket server' in (out_dir / 'logs' / 'recorder.log').read_text()
    assert not (out_dir / 'logs' / 'live_view.log').exists()


def _run_with_client(tmp_path, scenario, seconds: float):
    """`run SCENARIO --foxglove` with a client subscribed to every robot's odometry and the fleet view for
    the whole run: (the completed process, the client, the out dir, the robots)."""
    from nmr_formation.scenario import load_scenario
    robots = [r.name for r in load_scenario(scenario).robots]
    out_dir = tmp_path / 'run'
    out, client = _served(['run', str(scenario), '--duration', str(seconds), '--out', str(out_dir), '--no-progress'],
                          {f'/{r}/odom' for r in robots} | {view.MARKERS_TOPIC}, seconds + 60.0, connect_timeout=120.0)
    return out, client, out_dir, robots


def test_run_foxglove_serves_every_robot_at_the_recorded_rate(tmp_path):
    """A client connected to `run --foxglove` gets every robot's odometry: every recorded sample after its
    subscription (at least 90 % of the recording), at the recorded rate (within 10 %), and the fleet view."""
    out, client, out_dir, robots = _run_with_client(tmp_path, FLEET, 6.0)
    recorded = {}
    for m in read_bag(out_dir / 'v_formation', topics=[f'/{r}/odom' for r in robots], raw=True):
        recorded.setdefault(m.topic, []).append(m.log_time_ns)
    assert client.received.get(view.MARKERS_TOPIC), sorted(client.received)
    for r in robots:
        topic = f'/{r}/odom'
        got = client.received.get(topic, [])
        assert len(got) >= 0.9 * len(recorded[topic]), (r, len(got), len(recorded[topic]), sorted(client.received))
        rate = (len(got) - 1) / ((got[-1][1] - got[0][1]) * 1e-9)
        rec = np.array(recorded[topic])
        rec_rate = (len(rec) - 1) / ((rec[-1] - rec[0]) * 1e-9)
        assert abs(rate - rec_rate) <= 0.1 * rec_rate, (r, rate, rec_rate)


def test_run_foxglove_without_recording_serves_from_a_process_of_its_own(tmp_path):
    """recording.enabled false: no recorder to serve it, so the live_view process does (and the run records
    nothing); a client still gets every robot's odometry."""
    import yaml
    raw = yaml.safe_load(FLEET.read_text())
    raw['recording'] = dict(raw.get('recording') or {}, enabled=False)
    path = tmp_path / 'v_formation.yaml'
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    out, client, out_dir, robots = _run_with_client(tmp_path, path, 4.0)
    assert 'Foxglove WebSocket server' in (out_dir / 'logs' / 'live_view.log').read_text()
    assert not (out_dir / 'v_formation').exists()
    for r in robots:
        assert len(client.received.get(f'/{r}/odom', [])) >= 100, (r, sorted(client.received))


def test_foxglove_port_in_use_is_refused_before_anything_starts(tmp_path):
    with socket.socket() as s:
        s.bind((live.HOST, 0))
        s.listen()
        port = s.getsockname()[1]
        proc = subprocess.run([sys.executable, '-m', 'nmr_formation.cli', 'run', str(FLEET), '--foxglove',
                               str(port), '--out', str(tmp_path / 'r')], capture_output=True, text=True,
                              timeout=60, env=env(0))
    assert proc.returncode == 2
    assert proc.stderr.count('\n') == 1 and f'--foxglove {port}' in proc.stderr
    assert not (tmp_path / 'r').exists()


def test_a_dead_live_view_does_not_stop_the_run(tmp_path):
    """The live view is in no control path: its spec is not `required`, so its death is a warning, not a
    failure, and no node is 'dead'; any other node's death still fails the run (stack.Stack.check_children /
    any_dead)."""
    from types import SimpleNamespace

    from nmr_formation.launch_plan import plan
    from nmr_formation.scenario import load_scenario
    from nmr_formation.stack import Stack, live_view_spec

    scn = load_scenario(FLEET)
    live_spec = live_view_spec(scn, 8765)
    assert not live_spec.required and all(s.required for s in plan(scn, tmp_path))

    def child(executable):
        spec = live_spec if executable == 'live_view' else SimpleNamespace(executable=executable, required=True)
        c = SimpleNamespace(name=f'/{executable}', spec=spec, deaths=[],
                            pending_resume=False, returncode=None, log_path=f'logs/{executable}.log',
                            restarts=0, close_log=lambda: None, describe=lambda: f'node /{executable}')
        c.popen = SimpleNamespace()
        c.poll = lambda: 1
        return c

    said, failed = [], []
    fake = SimpleNamespace(children=[child('live_view')], resume_lockstep=False, respawn=False, max_respawns=0,
                           restart_log=[], log=said.append, fail=failed.append)
    assert len(Stack.check_children(fake)) == 1
    assert not failed and 'the run goes on without it' in said[0] and not Stack.any_dead(fake)
    fake.children.append(child('robot_sim'))
    Stack.check_children(fake)
    assert failed and 'node /robot_sim died with exit code 1' in failed[0] and Stack.any_dead(fake)


def test_live_tee_records_everything_whatever_the_server_does(monkeypatch):
    """The recorder's sink with --foxglove: the bag gets every message first; the server only the live
    topics (and the fleet view); a server that fails is dropped, said once, and the bag goes on."""
    class Sink:
        def __init__(self, port=0, fail_on=None):
            self.port, self.fail_on, self.got, self.closed = port, fail_on, [], False

        def add_topic(self, topic, type_name, *args, **kwargs):
            self.got.append(('add', topic))

        def write(self, topic, data, log_ns, publish_ns=0):
            if topic == self.fail_on:
                raise RuntimeError('server gone')
            self.got.append((topic, data))

        def flush(self):
            pass

        def close(self):
            self.closed = True

    servers = []
    monkeypatch.setattr(live, 'FoxgloveSink', lambda port, topics=(): servers.append(Sink(port, '/f1/odom')) or servers[-1])
    bag, said = Sink(), []
    tee = live.LiveTee(bag, 8765, ['/f1/odom', '/leader/odom'], said.append)
    server = servers[0]
    assert tee.port == 8765
    for topic in ('/leader/odom', '/f1/pose', view.MARKERS_TOPIC, '/f1/odom', '/leader/odom'):
        tee.add_topic(topic, 'T')
        tee.write(topic, b'x', 1)
    assert [t for t, _ in bag.got if t != 'add'] == ['/leader/odom', '/f1/pose', view.MARKERS_TOPIC, '/f1/odom',
                                                     '/leader/odom']
    assert [t for t, _ in server.got if t != 'add'] == ['/leader/odom', view.MARKERS_TOPIC]   # not /f1/pose
    assert tee.server is None and server.closed and len(said) == 1 and 'server gone' in said[0]
    tee.close()
    assert bag.closed

    def refuse(port, topics=()):
        raise OSError('address in use')
    monkeypatch.setattr(live, 'FoxgloveSink', refuse)
    said.clear()
    tee = live.LiveTee(Sink(), 8765, [], said.append)
    tee.write('/f1/odom', b'x', 1)
    assert tee.server is None and tee.bag.got == [('/f1/odom', b'x')] and 'address in use' in said[0]
