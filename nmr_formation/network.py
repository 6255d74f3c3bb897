"""Across hosts: the DDS transport of `run --host NAME` and Fast DDS's discovery server.  No rclpy here.

One host (no `--host`): discovery kept to this machine (ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST) and user
data over loopback UDP (fastdds_loopback.xml), as before.  Across hosts: ROS_AUTOMATIC_DISCOVERY_RANGE=
SUBNET and fastdds_lan.xml (UDPv4 on every interface, no shared memory); discovery by multicast, or, with
`--discovery-server IP:PORT`, through a Fast DDS discovery server (ROS_DISCOVERY_SERVER).  A plain client
of the server learns only the endpoints that match its own, so whatever reads the graph by introspection is
a super client (ROS_SUPER_CLIENT=TRUE): the orchestrator (readiness, hosts lost, foreign publishers) and the
recorder (it finds the topics to record with get_topic_names_and_types).  `--start-discovery-server` starts the server
on this host (fast-discovery-server from the Fast DDS wheel, listening on IP:PORT).  docs/deployment.md.

Every run has its own ROS domain (`pick_domain_id`: a free one of SAFE_DOMAIN_IDS) and each child gets
its environment from `child_env`.
"""
from __future__ import annotations

import ipaddress
import os
import sys
from dataclasses import dataclass
from pathlib import Path

from .processes import StackError, die_with_parent

PACKAGE_ROOT = str(Path(__file__).resolve().parents[1])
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


def start_discovery_server(transport, out_dir: Path, log):
    """`--start-discovery-server`: Fast DDS's discovery server on this host, as a child of the run."""
    import subprocess
    cmd, env = server_command(transport.discovery_server)
    fh = open(out_dir / 'logs' / 'discovery_server.log', 'wb', buffering=0)
    proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=fh, stderr=subprocess.STDOUT, env=env,
                            preexec_fn=die_with_parent(os.getpid()), close_fds=True)
    log(f'discovery server on {transport.discovery_server} (pid {proc.pid}, log {fh.name})')
    return proc, fh


# -- domain id --------------------------------------------------------------------------------------------

def _udp_ports() -> set[int]:
    ports = set()
    for name in ('/proc/net/udp', '/proc/net/udp6'):
        try:
            with open(name) as fh:
                next(fh)
                for line in fh:
                    ports.add(int(line.split()[1].rsplit(':', 1)[1], 16))
        except (OSError, StopIteration, ValueError, IndexError):
            pass
    return ports


def domain_in_use(domain_id: int, ports: set[int] | None = None) -> bool:
    """Whether a DDS participant on this machine holds a port of the domain (RTPS: 7400 + 250 d ... + 249)."""
    ports = _udp_ports() if ports is None else ports
    base = 7400 + 250 * domain_id
    return any(base <= p < base + 250 for p in ports)


# Domain ids whose RTPS ports (7400 + 250 d .. + 249) lie outside Linux's ephemeral range (32768-60999):
# in 102..214 a port of the domain can be taken at any moment by an outgoing socket of any program, and a
# participant then fails to open it.  0 is everybody's default, so runs never pick it.
SAFE_DOMAIN_IDS = (*range(1, 102), *range(215, 233))
SAFE_DOMAIN_TEXT = '1..101 or 215..232'


def check_domain_id(domain_id: int, what: str = 'domain id') -> int:
    """`domain_id` if it is one of SAFE_DOMAIN_IDS, else StackError naming the allowed ranges."""
    if domain_id not in SAFE_DOMAIN_IDS:
        raise StackError(f'{what} {domain_id}: must be in {SAFE_DOMAIN_TEXT} (0 is the shared default; '
                         '102..214 collide with ephemeral ports)')
    return int(domain_id)


def pick_domain_id(seed: int | None = None, exclude=()) -> int:
    """A domain id of SAFE_DOMAIN_IDS that no participant on this machine uses (nor in `exclude`), starting
    from one derived from the pid (or `seed`)."""
    ports = _udp_ports()
    n = len(SAFE_DOMAIN_IDS)
    start = (os.getpid() if seed is None else seed) % n
    for k in range(n):
        d = SAFE_DOMAIN_IDS[(start + k) % n]
        if d not in exclude and not domain_in_use(d, ports):
            return d
    raise StackError(f'no free ROS domain id in {SAFE_DOMAIN_TEXT}')


# Fast DDS: user data over UDP on loopback only, never shared memory (nmr_formation/fastdds_loopback.xml).  A
# node that is frozen (SIGSTOP, a debugger, a hung process) or killed while it holds the lock of a
# shared-memory port otherwise stalls every participant of the domain for about 1 s, i.e. the whole fleet
# (1.0-1.2 s without a single message on any topic, right at a SIGSTOP).  FASTDDS_BUILTIN_TRANSPORTS
# =UDPv4 does not do it: with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST rmw_fastrtps registers the shared-memory
# transport anyway (test_stack checks that no node maps a shared-memory port).  A user's profile wins.
FASTDDS_PROFILE = str(Path(__file__).resolve().parent / 'fastdds_loopback.xml')
PROFILE_VARS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE')


def use_fleet_transport(env) -> None:
    if not any(env.get(key) for key in PROFILE_VARS):
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = FASTDDS_PROFILE


def child_env(domain_id: int, base: dict | None = None, transport=None, super_client: bool = False) -> dict:
    """A child's environment: its domain, and discovery on this machine only unless `transport`
    (network.Transport) says across hosts; `super_client`: the process reads the whole graph."""
    env = dict(os.environ if base is None else base)
    (transport or Transport()).apply(env, super_client=super_client)
    env.update(ROS_DOMAIN_ID=str(domain_id), PYTHONUNBUFFERED='1', RCUTILS_COLORIZED_OUTPUT='0')
    paths = [p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p]
    if PACKAGE_ROOT not in paths:
        env['PYTHONPATH'] = os.pathsep.join([PACKAGE_ROOT] + paths)
    return env
