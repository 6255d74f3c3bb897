"""Can Fast DDS's TCP transport with TLS keep non-members out of the fleet?  (issue 14, docs/deployment.md)

Runs, inside a fresh network namespace with only loopback (nothing leaves it; root needed), one fleet
publisher (a TLS TCP server on port 5100) and subscribers that try to read its topic:

  member     a certificate signed by the fleet CA, trusts the fleet CA
  stranger   a certificate signed by another CA, trusts the fleet CA
  no-cert    no certificate at all, trusts the fleet CA
  distrust   a certificate signed by another CA, trusts only that CA (rejects the fleet's certificate)
  plain      no profile: UDP multicast + shared memory, as a default ROS 2 node

plus a stranger *publisher* on the same topic, and reports what each one received and whether the member
received the stranger's messages.  Then the latency of the same publisher -> member pair (50 Hz, 8 s,
publisher wall stamp in the message; one machine, one clock) over UDP, plain TCP and TLS TCP.

    python bench/bench_tls.py            # about 2 min

Certificates come from the `openssl` command line (RSA 2048, 1 day) in a temporary directory.
"""
from __future__ import annotations

import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

NETNS = f'nmr_tls_{os.getpid()}'
DOMAIN = 231
PORT = 5100

PROBE = textwrap.dedent('''
    import sys, time, rclpy
    from std_msgs.msg import String
    name, mode, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
    rclpy.init(); node = rclpy.create_node(name)
    end = time.time() + seconds
    if mode == 'pub':
        pub = node.create_publisher(String, '/fleet/probe', 10)
        while time.time() < end:
            pub.publish(String(data=f'{name} {time.time()!r}'))
            rclpy.spin_once(node, timeout_sec=0.02)
    else:
        got = []
        node.create_subscription(String, '/fleet/probe', lambda m: got.append((m.data, time.time())), 10)
        while time.time() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        for data, at in got:
            who, sent = data.split()
            print('got', who, at - float(sent))
''')


def openssl(*args: str) -> None:
    subprocess.run(['openssl', *args], check=True, capture_output=True)


def make_certs(d: Path) -> None:
    """fleet CA + member/publisher certificates; a stranger CA + stranger certificate."""
    for ca in ('fleet', 'other'):
        openssl('req', '-x509', '-newkey', 'rsa:2048', '-nodes', '-keyout', str(d / f'{ca}_ca.key'),
                '-out', str(d / f'{ca}_ca.pem'), '-days', '1', '-subj', f'/CN={ca}-ca')
    for name, ca in (('publisher', 'fleet'), ('member', 'fleet'), ('stranger', 'other')):
        openssl('req', '-newkey', 'rsa:2048', '-nodes', '-keyout', str(d / f'{name}.key'),
                '-out', str(d / f'{name}.csr'), '-subj', f'/CN={name}')
        openssl('x509', '-req', '-in', str(d / f'{name}.csr'), '-CA', str(d / f'{ca}_ca.pem'),
                '-CAkey', str(d / f'{ca}_ca.key'), '-CAcreateserial', '-out', str(d / f'{name}.pem'), '-days', '1')


def profile(port: int, *, tls: dict | None, peer: bool) -> str:
    """A Fast DDS profile: TCPv4 only (no UDP, no shared memory), listening on `port`, the publisher as
    initial peer when `peer`; with `tls` (cert, key, ca: file paths or None) TLS with VERIFY_PEER and
    VERIFY_FAIL_IF_NO_PEER_CERT (mutual checks, as far as the build honours them)."""
    tls_xml = ''
    if tls is not None:
        files = ''.join(f'<{tag}>{tls[key]}</{tag}>' for key, tag in (
            ('key', 'private_key_file'), ('cert', 'cert_chain_file'), ('ca', 'verify_file')) if tls.get(key))
        tls_xml = (f'<tls>{files}<verify_mode><verify>VERIFY_PEER</verify><verify>VERIFY_FAIL_IF_NO_PEER_CERT'
                   '</verify></verify_mode><options><option>DEFAULT_WORKAROUNDS</option><option>NO_SSLV2</option>'
                   '<option>NO_SSLV3</option><option>NO_COMPRESSION</option></options>'
                   '<handshake_role>DEFAULT</handshake_role></tls>')
    peers = (f'<initialPeersList><locator><tcpv4><address>127.0.0.1</address><physical_port>{PORT}'
             '</physical_port></tcpv4></locator></initialPeersList>') if peer else ''
    return ('<?xml version="1.0" encoding="UTF-8" ?>\n'
            '<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"><transport_descriptors>'
            '<transport_descriptor><transport_id>tcp</transport_id><type>TCPv4</type>'
            f'<listening_ports><port>{port}</port></listening_ports>{tls_xml}</transport_descriptor>'
            '</transport_descriptors><participant profile_name="p" is_default_profile="true"><rtps>'
            '<userTransports><transport_id>tcp</transport_id></userTransports>'
            f'<useBuiltinTransports>false</useBuiltinTransports><builtin>{peers}</builtin></rtps></participant>'
            '</profiles>\n')


def start(d: Path, name: str, mode: str, seconds: float, xml: str | None, private_shm: bool = True) -> subprocess.Popen:
    env = dict(os.environ, ROS_DOMAIN_ID=str(DOMAIN), ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET',
               RMW_IMPLEMENTATION='rmw_fastrtps_cpp')
    env.pop('FASTRTPS_DEFAULT_PROFILES_FILE', None)
    if xml is not None:
        (d / f'{name}.xml').write_text(xml)
        env['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(d / f'{name}.xml')
    cmd = ['ip', 'netns', 'exec', NETNS]
    if private_shm:         # no shared-memory path between the probes, whatever the profile says
        cmd += ['unshare', '-m', 'sh', '-c', 'mount -t tmpfs tmpfs /dev/shm && exec "$0" "$@"']
    cmd += [sys.executable, str(d / 'probe.py'), name, mode, str(seconds)]
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def received(proc: subprocess.Popen) -> tuple[dict, str]:
    out, err = proc.communicate(timeout=120)
    per: dict[str, list[float]] = {}
    for line in out.splitlines():
        fields = line.split()
        if len(fields) == 3 and fields[0] == 'got':
            per.setdefault(fields[1], []).append(float(fields[2]))
    handshake = 'handshake failed' if 'Handshake failed' in err else ''
    return per, handshake


def membership(d: Path) -> list[tuple[str, str, str]]:
    f = lambda n: str(d / n)  # noqa: E731
    fleet_ca = f('fleet_ca.pem')
    subs = {
        'member': {'cert': f('member.pem'), 'key': f('member.key'), 'ca': fleet_ca},
        'stranger': {'cert': f('stranger.pem'), 'key': f('stranger.key'), 'ca': fleet_ca},
        'no-cert': {'ca': fleet_ca},
        'distrust': {'cert': f('stranger.pem'), 'key': f('stranger.key'), 'ca': f('other_ca.pem')},
    }
    fleet_pub = {'cert': f('publisher.pem'), 'key': f('publisher.key'), 'ca': fleet_ca}
    rows = []
    # one trial per reader, each against a fresh fleet publisher (a failed handshake makes Fast DDS's TCP
    # thread sleep 5 s, which would blur a shared trial); then a stranger publisher against a member
    for name, tls in [*subs.items(), ('plain', None)]:
        pub = start(d, 'publisher', 'pub', 12, profile(PORT, tls=fleet_pub, peer=False))
        time.sleep(1.0)
        xml = None if tls is None else profile(PORT + 1, tls=tls, peer=True)
        per, note = received(start(d, name, 'sub', 9, xml))
        pub.communicate(timeout=60)
        rows.append((name, f"read {len(per.get('publisher', []))} fleet messages", note))
    member = start(d, 'member', 'sub', 12, profile(PORT, tls=subs['member'], peer=False))
    time.sleep(1.0)
    intruder = start(d, 'intruder', 'pub', 9, profile(PORT + 1, tls=subs['stranger'], peer=True))
    intruder.communicate(timeout=60)
    per, note = received(member)
    rows.append(('stranger publishing', f"the member read {len(per.get('intruder', []))} of its messages", note))
    return rows


def latency(d: Path) -> list[tuple[str, str]]:
    f = lambda n: str(d / n)  # noqa: E731
    rows = []
    for label, tls_pub, tls_sub in (
            ('UDP (default transports)', None, None),
            ('TCP, no TLS', {}, {}),
            ('TCP with TLS', {'cert': f('publisher.pem'), 'key': f('publisher.key'), 'ca': f('fleet_ca.pem')},
             {'cert': f('member.pem'), 'key': f('member.key'), 'ca': f('fleet_ca.pem')})):
        if tls_pub is None:
            pub_xml = sub_xml = None
        else:
            pub_xml = profile(PORT, tls=tls_pub or None, peer=False)
            sub_xml = profile(PORT + 1, tls=tls_sub or None, peer=True)
        pub = start(d, 'publisher', 'pub', 12, pub_xml, private_shm=False)
        time.sleep(1.0)
        per, _ = received(start(d, 'member', 'sub', 9, sub_xml, private_shm=False))
        pub.communicate(timeout=60)
        lat = sorted(per.get('publisher', []))[len(per.get('publisher', [])) // 5:]   # after discovery settles
        if lat:
            rows.append((label, f'{len(lat)} samples: median {1e3 * statistics.median(lat):.3f} ms, '
                                f'p95 {1e3 * lat[int(0.95 * (len(lat) - 1))]:.3f} ms'))
        else:
            rows.append((label, 'nothing received'))
    return rows


def main() -> int:
    if os.geteuid() != 0 or shutil.which('openssl') is None or shutil.which('ip') is None:
        print('bench_tls: needs root (ip netns), iproute2 and openssl', file=sys.stderr)
        return 2
    subprocess.run(['ip', 'netns', 'add', NETNS], check=True)
    try:
        subprocess.run(['ip', 'netns', 'exec', NETNS, 'ip', 'link', 'set', 'lo', 'up'], check=True)
        with tempfile.TemporaryDirectory(prefix='nmr_tls_') as tmp:
            d = Path(tmp)
            (d / 'probe.py').write_text(PROBE)
            make_certs(d)
            print('Who reads the fleet publisher (TLS TCP server, VERIFY_PEER + VERIFY_FAIL_IF_NO_PEER_CERT)?')
            for name, what, note in membership(d):
                print(f'  {name:20s} {what}{"  (" + note + ")" if note else ""}')
            print('Latency publisher -> member, 50 Hz, one netns (loopback):')
            for label, what in latency(d):
                print(f'  {label:26s} {what}')
    finally:
        subprocess.run(['ip', 'netns', 'del', NETNS], check=False)
    return 0


if __name__ == '__main__':
    sys.exit(main())
