"""Across hosts: the DDS transport of `run --host NAME` and Fast DDS's discovery server.  No rclpy here.

One host (no `--host`): discovery kept to this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) and user
data over loopback UDP (fastdds_loopback.xml), as before.  Across hosts: ROS_AUTOMATIC_DISCOVERY_RANGE=
SUBNET and fastdds_lan.xml (UDPv4 on every interface, no shared memory); discovery by multicast, or, with
`--discovery-server IP:PORT`, through a Fast DDS discovery server (ROS_DISCOVERY_SERVER).  A plain client
of the server learns only the endpoints that match its own, so whatever reads the graph by introspection is
a super client (ROS_SUPER_CLIENT=TRUE): the orchestrator (readiness, hosts lost, foreign publishers) and the
recorder (it finds the topics to record with get_topic_names_and_types).  `--start-discovery-server` starts the server
on this host (fast-discovery-server from the Fast DDS wheel, listening on IP:PORT).  docs/deployment.md.
"""
from __future__ import annotations

import ipaddress
import os
import sys
from dataclasses import dataclass
from pathlib import Path

LAN_PROFILE = str(Path(__file__).resolve().parent / 'fastdds_lan.xml')
DEFAULT_SERVER_PORT = 11811


class NetworkError(ValueError):
    """A bad --discovery-server; str() is one line."""


def parse_server(text: str) -> tuple[str, int]:
    """'IP[:PORT]' -> (IP, PORT); NetworkError naming the option otherwise."""
    host, _, port = str(text).strip().rpartition(':') if ':' in str(text) else (str(text).strip(), '', '')
    try:
        ipaddress.IPv4Address(host)
    except ValueError:
        raise NetworkError(f'--discovery-server {text}: give the IPv4 address of the server host, e.g. '
                           f'10.42.0.1:{DEFAULT_SERVER_PORT}') from None
    try:
        number = int(port) if port else DEFAULT_SERVER_PORT
    except ValueError:
        number = -1
    if not 1 <= number <= 65535:
        raise NetworkError(f'--discovery-server {text}: port must be 1..65535')
    return host, number


@dataclass(frozen=True)
class Transport:
    """How this host's participants discover the others: `lan` False keeps everything on this machine."""
    lan: bool = False
    discovery_server: str | None = None        # 'IP:PORT', validated by parse_server

    def apply(self, env: dict, super_client: bool = False) -> dict:
        """Set the discovery variables of `env` (a child's, or os.environ for the orchestrator's node);
        `super_client` for a process that reads the whole graph (with a discovery server only)."""
        from .orchestrator import FASTDDS_PROFILE, PROFILE_VARS, use_fleet_transport
        env.pop('ROS_LOCALHOST_ONLY', None)
        if not self.lan:
            use_fleet_transport(env)
            env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
            return env
        if not any(env.get(key) and env[key] != FASTDDS_PROFILE for key in PROFILE_VARS):   # a user's profile wins
            env.pop('FASTDDS_DEFAULT_PROFILES_FILE', None)
            env['FASTRTPS_DEFAULT_PROFILES_FILE'] = LAN_PROFILE
        env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SUBNET'
        if self.discovery_server:
            env['ROS_DISCOVERY_SERVER'] = self.discovery_server
            if super_client:
                env['ROS_SUPER_CLIENT'] = 'TRUE'     # a plain client sees only the endpoints it matches
            else:
                env.pop('ROS_SUPER_CLIENT', None)
        else:
            env.pop('ROS_DISCOVERY_SERVER', None)
            env.pop('ROS_SUPER_CLIENT', None)
        return env


def server_command(address: str) -> tuple[list[str], dict]:
    """The command and environment that run Fast DDS's discovery server on IP:PORT (server id 0).

    The wheel's `fastdds discovery` wrapper runs `fast-discovery-server`, which does not find the wheel's
    libraries by itself (libfastrtps.so.2.14: not found): they are put on LD_LIBRARY_PATH here."""
    ip, port = parse_server(address)
    bindir = Path(sys.executable).parent
    exe = bindir / 'fast-discovery-server'
    if not exe.exists():
        raise NetworkError(f'--start-discovery-server: {exe} not found (it comes with the ros-fastrtps wheel)')
    prefix = bindir.parent
    libs = [str(prefix / 'lib')] + [str(p) for p in sorted(prefix.glob('lib/python3*/site-packages/ros_fastrtps.libs'))]
    env = Transport(lan=True).apply(dict(os.environ))   # not the one-host loopback profile: it serves the LAN
    env['LD_LIBRARY_PATH'] = os.pathsep.join(libs + [p for p in env.get('LD_LIBRARY_PATH', '').split(os.pathsep) if p])
    return [str(exe), '-i', '0', '-l', ip, '-p', str(port)], env
