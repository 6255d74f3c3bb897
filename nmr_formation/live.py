"""Live view of a run in Foxglove: `run --foxglove [PORT]` and `replay --foxglove [PORT]` serve it over the
Foxglove WebSocket protocol on localhost (the `foxglove-sdk` package: `pip install 'nmr_formation[live]'`).

What goes out: every ROS topic of the run as it is, as ``ros2msg``/``cdr`` channels (the schema is the
type's full ``ros2msg`` text, as in the recording; the bytes are the CDR the stack published), plus the
fleet view of `nmr_formation.view` on the same topics the recording has (``/formation/markers``,
``/formation/frames``) and Foxglove's own ``FrameTransforms`` on ``/formation/tf`` (the transform tree of
Foxglove's 3D panel).  Carrying the ROS messages unchanged rather than translating them to Foxglove's scene
schemas means one set of topic names and message paths for the live view, a replay and the MCAP file,
so the one shipped layout (`foxglove/nmr_formation_layout.json`, `layout()`) serves all three, and the
live path does no per-message conversion in Python.

In a run that records (the default) the recorder serves it: it receives every message anyway, so its sink
becomes a `LiveTee`, the bag first and then the server, and the live view costs the run no DDS delivery
(a process of its own subscribing to the same topics took the cores' share that made the control latency
31 % longer with a client connected: bench/bench_live.py).  The server's errors are caught and end only the
live view; the bag is written first and closed first.  A run that does not record, or a host other than
the coordinator, runs the server in a process of its own, the node `live_view`: a `Recorder` whose sink is
the server instead of a bag (the same discovery, raw subscriptions and view messages), started by the
orchestrator beside the run's nodes; it is in no control path and no node waits for it.  The SDK's server
runs on its own threads: `Channel.log` only queues a message per connected client (dropping the oldest
beyond `message_backlog_size`), so nothing blocks when no client is connected or a client is slow.
`replay --foxglove` logs each message it publishes to the same kind of server in its own process.

`python -m nmr_formation.live --layout SCENARIO` prints the layout for a scenario's fleet.
"""
from __future__ import annotations

import socket
import sys
from typing import Optional

from .interfaces import (CMD_VEL, DIAGNOSTICS_TOPIC, FORMATION_ERROR, FRAMES_TOPIC, MARKERS_TOPIC, ODOM, SCENARIO_TOPIC,
                         TF_TOPIC, VIEW_TOPICS, WORLD_FRAME, robot_topic, topic_type)

DEFAULT_PORT = 8765                 # Foxglove's default for a WebSocket connection
HOST = '127.0.0.1'                  # localhost only
SERVER_NAME = 'nmr_formation'
INSTALL_HINT = "pip install 'nmr_formation[live]' (or: pip install foxglove-sdk)"
LAYOUT_FILE = 'nmr_formation_layout.json'


class LiveError(Exception):
    """A --foxglove request that cannot be served (one line for the user)."""


def require_sdk():
    """The foxglove module, or LiveError saying how to install it."""
    try:
        import foxglove
    except ImportError:
        raise LiveError(f'--foxglove needs the foxglove-sdk package: {INSTALL_HINT}') from None
    return foxglove


def check_port(port: int) -> int:
    """`port` when it can be served on localhost now (LiveError otherwise); checked before a run starts."""
    if not (isinstance(port, int) and 1 <= port <= 65535):
        raise LiveError(f'--foxglove {port}: a port must be in 1..65535, e.g. --foxglove {DEFAULT_PORT}')
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((HOST, port))
        except OSError as err:
            raise LiveError(f'--foxglove {port}: cannot listen on {HOST}:{port} ({err.strerror}); choose another '
                            f'port, e.g. --foxglove {port + 1 if port < 65535 else DEFAULT_PORT}') from None
    return port


class FoxgloveSink:
    """A Foxglove WebSocket server with the BagWriter interface (add_topic, write, flush, close), so that
    what would be recorded is served instead."""

    def __init__(self, port: int = DEFAULT_PORT, host: str = HOST, topics=()):
        """`topics`: channels made before the server starts (those of them the stack defines a type for:
        `interfaces.topic_type`).  A client connected while a channel is added may subscribe to it and be
        told "Unknown channel ID" (foxglove-sdk 0.30, seen in 1 of 3 runs: that robot's odometry never
        came), so the live view's channels exist before any client can connect."""
        foxglove = require_sdk()
        from foxglove.channels import FrameTransformsChannel
        self._fg = foxglove
        self.context = foxglove.Context()       # its own: channels of another sink in the process stay apart
        self.channels = {}
        self._tf = FrameTransformsChannel(TF_TOPIC, context=self.context)
        for topic in topics:
            if topic_type(topic) is not None:
                self.add_topic(topic, topic_type(topic))
        self.server = foxglove.start_server(name=SERVER_NAME, host=host, port=port, context=self.context)
        self.port = self.server.port

    def add_topic(self, topic: str, type_name: str, offered_qos_profiles: str = '', type_hash: str = '',
                  definition: Optional[str] = None) -> None:
        if topic in self.channels:
            return
        if definition is None:
            from .bag import message_definition
            definition = message_definition(type_name)
        schema = self._fg.Schema(name=type_name, encoding='ros2msg', data=definition.encode('utf-8'))
        self.channels[topic] = self._fg.Channel(topic, message_encoding='cdr', schema=schema,
                                                context=self.context)

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int = 0) -> None:
        channel = self.channels.get(topic)
        if channel is not None:
            channel.log(bytes(data), log_time=int(log_time_ns))

    def frames(self, transforms) -> None:
        """world -> <robot>/base_link (geometry_msgs/TransformStamped messages) as foxglove FrameTransforms."""
        from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Timestamp, Vector3
        out = []
        for t in transforms:
            tr, q = t.transform.translation, t.transform.rotation
            out.append(FrameTransform(timestamp=Timestamp(sec=t.header.stamp.sec, nsec=t.header.stamp.nanosec),
                                      parent_frame_id=t.header.frame_id, child_frame_id=t.child_frame_id,
                                      translation=Vector3(x=tr.x, y=tr.y, z=tr.z),
                                      rotation=Quaternion(x=q.x, y=q.y, z=q.z, w=q.w)))
        if out:
            self._tf.log(FrameTransforms(transforms=out))

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self.server is not None:
            self.server.stop()
            self.server = None


class LiveTee:
    """The recorder's sink in a run with --foxglove: every message goes to the bag first, then the live
    view's topics (`topics`, empty = all; the fleet view's always) to a FoxgloveSink on `port`.  The live
    view never costs the recording a message: an error of the server (or a port taken since the check)
    is logged once (`log`, a logger's warning) and the server dropped; the bag goes on."""

    def __init__(self, bag, port: int, topics=(), log=print):
        self.bag, self._log = bag, log
        self._topics = set(topics) | set(VIEW_TOPICS) if topics else None
        self.server = None
        self._guard(lambda: setattr(self, 'server', FoxgloveSink(port, topics=sorted(self._topics or ()))), 'starting')
        self.port = self.server.port if self.server is not None else None

    def _guard(self, call, what: str) -> None:
        try:
            call()
        except Exception as err:  # noqa: BLE001 - the live view never costs the recording a message
            server, self.server = self.server, None
            self._log(f'live view: {what} the Foxglove server failed ({type(err).__name__}: {err}); '
                      f'serving nothing more, recording goes on')
            if server is not None:
                try:
                    server.close()
                except Exception:  # noqa: BLE001
                    pass

    def _served(self, topic: str) -> bool:
        return self.server is not None and (self._topics is None or topic in self._topics)

    def add_topic(self, topic: str, type_name: str, *args, **kwargs) -> None:
        self.bag.add_topic(topic, type_name, *args, **kwargs)
        if self._served(topic):
            self._guard(lambda: self.server.add_topic(topic, type_name, *args, **kwargs), f'adding {topic} to')

    def write(self, topic: str, data, log_time_ns: int, publish_time_ns: int = 0) -> None:
        self.bag.write(topic, data, log_time_ns, publish_time_ns)
        if self._served(topic):
            self._guard(lambda: self.server.write(topic, data, log_time_ns, publish_time_ns), 'logging to')

    def frames(self, transforms) -> None:
        if self.server is not None:
            self._guard(lambda: self.server.frames(transforms), 'logging the frames to')

    def flush(self) -> None:
        self.bag.flush()

    def close(self) -> None:
        """The bag first (complete whatever happens next), then the server."""
        self.bag.close()
        if self.server is not None:
            self._guard(self.server.close, 'stopping')
            self.server = None


def live_topics(scenario) -> list:
    """What the live view of a run subscribes to: what the layout shows (odometry, commands, formation
    errors, diagnostics) and the scenario; each further topic would cost the run one more DDS delivery per
    message (a second recorder's worth of CPU for all of them: bench/bench_live.py)."""
    topics = [SCENARIO_TOPIC, DIAGNOSTICS_TOPIC]
    for r in scenario.robots:
        topics += [robot_topic(r.name, ODOM), robot_topic(r.name, CMD_VEL)]
        if r.parent is not None:
            topics.append(robot_topic(r.name, FORMATION_ERROR))
    return topics


def _live_view_class():
    from .nodes.recorder import Recorder

    class LiveView(Recorder):
        """The recorder's discovery and raw subscriptions, feeding a Foxglove server instead of a bag."""

        DEFAULT_NAME = 'live_view'

        def __init__(self, node_name: str = 'live_view', port: int = DEFAULT_PORT, **kwargs):
            self._port = port
            super().__init__(node_name, **kwargs)
            self.get_logger().info(f'Foxglove WebSocket server on ws://{HOST}:{self._bag.port}')

        def _open_bag(self, path):
            return FoxgloveSink(self._port, topics=[*sorted(self._topics), *VIEW_TOPICS])

    return LiveView


def layout(robots, followers, markers_topic: str = MARKERS_TOPIC) -> str:
    """The Foxglove layout (JSON, `foxglove.layouts`) for a fleet: the 3D panel's top view of the fleet
    (markers in `world`), one plot of the formation errors per follower, the commands of every robot and
    the diagnostics.  `followers`: [(name, parent)]."""
    import foxglove.layouts as fl
    three_d = fl.ThreeDeePanel(title='fleet (top view)', config=fl.ThreeDeeConfig(
        follow_tf=WORLD_FRAME, fixed_frame=WORLD_FRAME, follow_mode='follow-none',
        camera_state=fl.ThreeDeeCameraState(perspective=False, distance=25.0, phi=0.0, theta_offset=0.0,
                                            target_offset=(6.0, 0.0, 0.0)),
        topics={markers_topic: fl.BaseRendererRosMarkerTopicSettings(visible=True)}))
    errors = [fl.SplitItem(content=fl.PlotPanel(title=f'{f} error (parent {p})', config=fl.PlotConfig(paths=[
        fl.PlotSeries(value=f'{robot_topic(f, FORMATION_ERROR)}.vector.{axis}', label=f'{f} e_{name}')
        for axis, name in (('x', 'x [m]'), ('y', 'y [m]'), ('z', 'theta [rad]'))], show_legend=True)))
        for f, p in followers]
    commands = [fl.SplitItem(content=fl.PlotPanel(title=title, config=fl.PlotConfig(paths=[
        fl.PlotSeries(value=f'{robot_topic(r, CMD_VEL)}.{path}', label=r) for r in robots], show_legend=True)))
        for title, path in (('v [m/s] commanded', 'linear.x'), ('omega [rad/s] commanded', 'angular.z'))]
    diagnostics = fl.DiagnosticsSummaryPanel(title='diagnostics', config=fl.DiagnosticsSummaryConfig(
        topic_to_render=DIAGNOSTICS_TOPIC, sort_by_level=True))
    content = fl.SplitContainer(direction='row', items=[
        fl.SplitItem(proportion=1.3, content=fl.SplitContainer(direction='column', items=[
            fl.SplitItem(proportion=2.5, content=three_d), fl.SplitItem(proportion=1, content=diagnostics)])),
        fl.SplitItem(proportion=1, content=fl.TabContainer(tabs=[
            fl.TabItem(title='errors', content=fl.SplitContainer(direction='column', items=errors)),
            fl.TabItem(title='commands', content=fl.SplitContainer(direction='column', items=commands))]))])
    return fl.Layout(content=content).to_json()


def layout_for(scenario) -> str:
    return layout([r.name for r in scenario.robots], [(r.name, r.parent) for r in scenario.followers])


def main(argv=None) -> int:
    """`python -m nmr_formation.live [--port N] [--ros-args ...]`: the live_view node (what `run --foxglove`
    starts); `--layout SCENARIO`: print the layout for that scenario's fleet."""
    argv = list(sys.argv if argv is None else argv)
    if '--layout' in argv:
        import json
        from .scenario import load_scenario
        text = layout_for(load_scenario(argv[argv.index('--layout') + 1]))
        print(json.dumps(json.loads(text), indent=1))
        return 0
    port = DEFAULT_PORT
    if '--port' in argv:
        i = argv.index('--port')
        port = int(argv[i + 1])
        del argv[i:i + 2]
    from .nodes.process import run_node
    run_node(_live_view_class(), argv, port=port)
    return 0


__all__ = ['FoxgloveSink', 'LiveError', 'LiveTee', 'check_port', 'require_sdk', 'layout', 'layout_for', 'DEFAULT_PORT',
           'TF_TOPIC', 'FRAMES_TOPIC']

if __name__ == '__main__':
    sys.exit(main())
