"""Network namespaces as hosts: the harness test_multi_host.py and bench/bench_hosts.py share.

`Fleet(hosts)` builds one namespace per host plus one holding a bridge (veth pairs, addresses in
10.77.0.0/24, no default route: all traffic stays inside them) and removes them, and every process in them,
in `down()`.  `start_hosts` runs `nmr-formation run --host H` in each host's namespace; `until_ready`,
`wait`, `text` and `ready_s` read what they did.  `netns_reason()` says why namespaces cannot be used here
(None when they can).  Names are unique per Fleet.
"""
from __future__ import annotations

import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from nmr_formation.network import pick_domain_id

ROOT = Path(__file__).resolve().parents[1]
SUBNET = '10.77.0'                 # host i gets SUBNET.(i + 1)/24
SERVER_PORT = 11811


def ip(*args, check=True):
    return subprocess.run(['ip', *args], capture_output=True, text=True, timeout=30, check=check)


def kill_netns_pids(ns: str, sig=signal.SIGKILL) -> list[int]:
    pids = [int(p) for p in ip('netns', 'pids', ns, check=False).stdout.split()]
    for pid in pids:
        try:
            os.kill(pid, sig)
        except ProcessLookupError:
            pass
    return pids


class Fleet:
    """Namespaces `<prefix>-<host>` on a bridge in `<prefix>-br`; `addr[host]` its IPv4 address."""

    def __init__(self, hosts):
        self.prefix = f'nmr{secrets.token_hex(3)}'
        self.bridge = f'{self.prefix}-br'
        self.hosts = list(hosts)
        self.ns = {h: f'{self.prefix}-{h}' for h in self.hosts}
        self.addr = {h: f'{SUBNET}.{i + 1}' for i, h in enumerate(self.hosts)}
        self.created: list[str] = []

    def up(self) -> None:
        ip('netns', 'add', self.bridge)
        self.created.append(self.bridge)
        # no IGMP snooping: without a querier on the bridge it drops DDS's multicast to some ports
        ip('-n', self.bridge, 'link', 'add', 'br0', 'type', 'bridge', 'mcast_snooping', '0')
        ip('-n', self.bridge, 'link', 'set', 'br0', 'up')
        for i, h in enumerate(self.hosts):
            ns = self.ns[h]
            ip('netns', 'add', ns)
            self.created.append(ns)
            ip('link', 'add', 'eth0', 'netns', ns, 'type', 'veth', 'peer', 'name', f'p{i}', 'netns', self.bridge)
            ip('-n', self.bridge, 'link', 'set', f'p{i}', 'master', 'br0', 'up')
            ip('-n', ns, 'addr', 'add', f'{self.addr[h]}/24', 'dev', 'eth0')
            ip('-n', ns, 'link', 'set', 'eth0', 'up')
            ip('-n', ns, 'link', 'set', 'lo', 'up')
            ip('-n', ns, 'route', 'add', '224.0.0.0/4', 'dev', 'eth0')     # DDS multicast discovery; no default

    def tx_bytes(self, host: str) -> int:
        """Bytes the host sent onto the bridge (its eth0's tx counter)."""
        info = json.loads(ip('-n', self.ns[host], '-s', '-j', 'link', 'show', 'eth0').stdout)
        return int(info[0]['stats64']['tx']['bytes'])

    def udp_stats(self, host: str) -> dict:
        """The host's UDP counters (/proc/net/snmp of its namespace: InDatagrams, RcvbufErrors -- datagrams
        dropped because a socket's receive buffer was full --, ...)."""
        lines = [ln.split()[1:] for ln in ip('netns', 'exec', self.ns[host], 'cat', '/proc/net/snmp').stdout.splitlines()
                 if ln.startswith('Udp:')]
        return dict(zip(lines[0], map(int, lines[1]))) if len(lines) >= 2 else {}

    def down(self) -> None:
        for ns in reversed(self.created):
            kill_netns_pids(ns)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and any(ip('netns', 'pids', ns, check=False).stdout.split()
                                                 for ns in self.created):
            time.sleep(0.1)
        for ns in reversed(self.created):
            ip('netns', 'del', ns, check=False)
        self.created.clear()


def netns_reason() -> str | None:
    if os.geteuid() != 0:
        return 'needs root to create network namespaces (ip netns add)'
    if shutil.which('ip') is None:
        return 'the ip command (iproute2) is not installed'
    probe = f'nmrprobe{secrets.token_hex(3)}'
    res = ip('netns', 'add', probe, check=False)
    if res.returncode != 0:
        return f'ip netns add fails here: {res.stderr.strip()}'
    ip('netns', 'del', probe, check=False)
    return None


def start_hosts(fleet: Fleet, scenario, out: Path, extra=(), server_on: str | None = None) -> dict:
    """`run --host H` in each host's namespace; `scenario` is the file of every host, or {host: its file}."""
    domain = str(pick_domain_id())
    procs = {}
    env = dict(os.environ, PYTHONUNBUFFERED='1')
    for h in fleet.hosts:
        path = scenario[h] if isinstance(scenario, dict) else scenario
        args = ['ip', 'netns', 'exec', fleet.ns[h], sys.executable, '-m', 'nmr_formation.cli', 'run', str(path),
                '--host', h, '--out', str(out / h), '--domain-id', domain, '--no-progress', *extra]
        if server_on == h:
            args.append('--start-discovery-server')
        log = open(out / f'{h}.out', 'w')
        procs[h] = (subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=str(ROOT)), log)
    return procs


def wait(procs, timeout: float) -> dict:
    deadline = time.monotonic() + timeout
    codes = {}
    for h, (p, log) in procs.items():
        try:
            codes[h] = p.wait(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            codes[h] = p.wait()
        log.close()
    return codes


def text(out: Path, host: str) -> str:
    return (out / f'{host}.out').read_text(errors='replace')


def until_ready(fleet: Fleet, procs, out: Path, before: dict, timeout: float) -> dict:
    """Bytes each host sent onto the bridge from the start until every host logged `ready:` (start-up and
    discovery: no sample flows before the start), polled every 0.1 s; {} if a host exited first."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        sent = {h: fleet.tx_bytes(h) - before[h] for h in fleet.hosts}
        if all('ready:' in text(out, h) for h in fleet.hosts):
            return sent
        if any(p.poll() is not None for p, _ in procs.values()):
            return {}
        time.sleep(0.1)
    return {}


def ready_s(log: str) -> float:
    line = next(ln for ln in log.splitlines() if ln.startswith('ready:'))
    return float(line.split(' in ')[-1].split()[0])
