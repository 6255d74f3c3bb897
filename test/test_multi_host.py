"""Across hosts: the `hosts:` section, `run --host`, discovery (multicast, Fast DDS discovery server), tested
with network namespaces as hosts.

The namespace tests (test/netns_harness.py, shared with bench/bench_hosts.py) build one namespace per host
plus one holding a bridge (veth pairs, addresses in 10.77.0.0/24, no default route: all traffic stays inside
them) and run the V formation with the leader, the F1 branch (f1, f3), the F2 branch (f2, f4) and the
recorder on four hosts.  Every namespace, and every process in it, is removed in a fixture's finally,
failures included; names are unique per test run.
They skip (with the reason) when not root or `ip netns` cannot create a namespace.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import pytest
import yaml

from launch_harness import starvation
from nmr_formation.cli import main
from nmr_formation.network import LAN_PROFILE, NetworkError, Transport, parse_server, server_command
from nmr_formation.network import FASTDDS_PROFILE, child_env, pick_domain_id
from nmr_formation.scenario import ScenarioError, parse_scenario
from netns_harness import (SERVER_PORT, SUBNET, Fleet, ip, kill_netns_pids, netns_reason, ready_s, start_hosts,
                           text, until_ready, wait)

ROOT = Path(__file__).resolve().parents[1]
V_FORMATION = ROOT / 'config' / 'v_formation.yaml'
HOSTS = {'base': ['leader'], 'branch1': ['f1', 'f3'], 'branch2': ['f2', 'f4'], 'station': ['recorder']}


def v_raw(**extra) -> dict:
    raw = yaml.safe_load(V_FORMATION.read_text())
    raw.update(extra)
    return raw


# -- the hosts section and the options (no ROS) ----------------------------------------------------------------

@pytest.mark.parametrize('hosts, message', [
    ({'base': ['leader'], 'b': ['f1', 'f2', 'f3', 'f4']}, 'hosts: recorder has no host'),
    ({'base': ['leader', 'f9', 'recorder'], 'b': ['f1', 'f2', 'f3', 'f4']}, "hosts.base: unknown member 'f9'"),
    ({'base': ['leader', 'f1', 'recorder'], 'b': ['f1', 'f2', 'f3', 'f4']}, 'hosts.b: f1 is on host base already'),
    ({'base': ['leader', 'recorder'], 'b': ['f1', 'f2', 'f3']}, 'hosts: f4 has no host'),
    (['base'], 'hosts: must map host names'),
    ({'9x': ['leader']}, "hosts: host name '9x'"),
    ({'a': []}, 'hosts.a: must be a non-empty list'),
])
def test_bad_hosts_refused_in_one_line(hosts, message):
    with pytest.raises(ScenarioError) as err:
        parse_scenario(v_raw(hosts=hosts), 'x.yaml')
    assert err.value.line().startswith(message), err.value.line()
    assert '\n' not in err.value.line()


def test_hosts_and_coordinator():
    scn = parse_scenario(v_raw(hosts=HOSTS), 'x.yaml')
    assert scn.host_of('f3') == 'branch1' and scn.host_of('recorder') == 'station'
    assert scn.coordinator == 'station'
    raw = v_raw(hosts={'base': ['leader'], 'rest': ['f1', 'f2', 'f3', 'f4']}, recording={'enabled': False})
    assert parse_scenario(raw, 'x.yaml').coordinator == 'base'      # no recorder: the leader's host
    assert parse_scenario(v_raw(), 'x.yaml').hosts is None


def test_run_options_refused_before_anything_starts(tmp_path, capsys):
    scn = tmp_path / 'mh.yaml'
    scn.write_text(yaml.safe_dump(v_raw(hosts=HOSTS)))
    cases = [([str(V_FORMATION), '--host', 'base'], '--host: '),
             ([str(scn), '--host', 'nope'], "--host: unknown host 'nope'"),
             ([str(scn), '--host', 'base', '--clock', 'lockstep', '--respawn'],
              '--respawn: a lockstep run resumes a node on one host only'),
             ([str(scn), '--host', 'base', '--discovery-server', 'srv'], '--discovery-server: give the IPv4'),
             ([str(scn), '--host', 'base', '--start-discovery-server'], '--start-discovery-server: needs')]
    for args, message in cases:
        out = tmp_path / f'out{len(list(tmp_path.iterdir()))}'
        assert main(['run', *args, '--out', str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert message in err and len(err.splitlines()) == 1, err
        assert not out.exists()


def test_transport_env():
    assert parse_server('10.0.0.1') == ('10.0.0.1', 11811)
    assert parse_server('10.0.0.1:12000') == ('10.0.0.1', 12000)
    with pytest.raises(NetworkError):
        parse_server('10.0.0.1:0')
    local = Transport().apply({})
    assert local['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert local['FASTRTPS_DEFAULT_PROFILES_FILE'] == FASTDDS_PROFILE
    lan = Transport(lan=True).apply({'FASTRTPS_DEFAULT_PROFILES_FILE': FASTDDS_PROFILE, 'ROS_DISCOVERY_SERVER': 'x'})
    assert lan['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SUBNET' and lan['FASTRTPS_DEFAULT_PROFILES_FILE'] == LAN_PROFILE
    assert 'ROS_DISCOVERY_SERVER' not in lan
    ds = Transport(lan=True, discovery_server='10.0.0.1:11811')
    assert ds.apply({})['ROS_DISCOVERY_SERVER'] == '10.0.0.1:11811' and 'ROS_SUPER_CLIENT' not in ds.apply({})
    assert ds.apply({}, super_client=True)['ROS_SUPER_CLIENT'] == 'TRUE'
    # the recorder reads the graph (get_topic_names_and_types): a super client, like the orchestrator
    assert child_env(7, {}, transport=ds, super_client=True)['ROS_SUPER_CLIENT'] == 'TRUE'
    assert 'ROS_SUPER_CLIENT' not in child_env(7, {'ROS_SUPER_CLIENT': 'TRUE'}, transport=ds)
    assert 'ROS_SUPER_CLIENT' not in child_env(7, {}, transport=Transport(lan=True), super_client=True)
    assert Transport(lan=True).apply({'FASTRTPS_DEFAULT_PROFILES_FILE': '/my.xml'})[
        'FASTRTPS_DEFAULT_PROFILES_FILE'] == '/my.xml'                                  # a user's profile wins


def test_server_runs_with_the_lan_profile(monkeypatch):
    """The discovery server serves other hosts: not the one-host loopback profile and range of this process."""
    monkeypatch.setenv('FASTRTPS_DEFAULT_PROFILES_FILE', FASTDDS_PROFILE)
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    try:
        cmd, env = server_command('10.0.0.1:12000')
    except NetworkError as err:
        pytest.skip(str(err))
    assert cmd[1:] == ['-i', '0', '-l', '10.0.0.1', '-p', '12000']
    assert env['FASTRTPS_DEFAULT_PROFILES_FILE'] == LAN_PROFILE and env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SUBNET'


# -- namespaces --------------------------------------------------------------------------------------------------

@pytest.fixture
def fleet():
    reason = netns_reason()
    if reason:
        pytest.skip(reason)
    f = Fleet(HOSTS)
    try:
        f.up()
        yield f
    finally:
        f.down()
        leftover = [ns for ns in ip('netns', 'list', check=False).stdout.split() if ns.startswith(f.prefix)]
        assert not leftover, leftover


def _scenario(tmp_path: Path, duration: float) -> Path:
    path = tmp_path / 'v_formation_hosts.yaml'
    path.write_text(yaml.safe_dump(v_raw(hosts=HOSTS, duration=duration, feedback='state'), sort_keys=False))
    return path


# the discovery server runs on the station host (SUBNET.4), started by its `run --start-discovery-server`
DISCOVERY = {'multicast': ((), None),
             'server': (('--discovery-server', f'{SUBNET}.4:{SERVER_PORT}'), 'station')}


@pytest.mark.parametrize('discovery', list(DISCOVERY))
def test_v_formation_across_hosts(fleet, tmp_path, discovery):
    """Four hosts, multicast discovery or a Fast DDS discovery server: the run converges like the headless
    reference (5 % settle times within 20 %, final errors under 5 cm), the recording loses nothing, every
    host exits 0.  Prints (and writes to measured.json) each host's readiness time and the bytes sent onto
    the bridge until every host was ready (discovery) and over the whole run: docs/deployment.md quotes
    them."""
    from nmr_formation.analysis import summary_from_bag
    from nmr_formation.scenario import load_scenario
    from nmr_formation.sim import simulate
    scenario = _scenario(tmp_path, 10.0)
    out = tmp_path / 'out'
    out.mkdir()
    extra, server_on = DISCOVERY[discovery]
    before = {h: fleet.tx_bytes(h) for h in fleet.hosts}
    procs = start_hosts(fleet, scenario, out, extra, server_on)
    discovery_sent = until_ready(fleet, procs, out, before, 150)
    codes = wait(procs, 240)
    after = {h: fleet.tx_bytes(h) for h in fleet.hosts}
    logs = {h: text(out, h) for h in fleet.hosts}
    assert codes == {h: 0 for h in fleet.hosts}, logs
    assert discovery_sent, logs
    assert 'coordinator' in logs['station'] and 'received from host station' in logs['base']
    if server_on:
        assert f'discovery server on {SUBNET}.4:{SERVER_PORT}' in logs['station'], logs['station']
    run = json.loads((out / 'station' / 'run.json').read_text())
    assert run['recording_lost'] == 'none', run
    summary = summary_from_bag(run['bag'])
    ref = simulate(load_scenario(scenario)).summary
    late = [(name, f['settle_5pct_s'], f['final_error_m']) for name, f in summary['followers'].items()
            if not (f['settle_5pct_s'] is not None and f['final_error_m'] < 0.05
                    and abs(f['settle_5pct_s'] - ref['followers'][name]['settle_5pct_s'])
                    <= 0.2 * ref['followers'][name]['settle_5pct_s'])]
    why = starvation(run.get('cpu_busy'), run['bag'], load_scenario(scenario))
    if late and why:
        # four hosts' nodes and two discovery layers on this 2-core machine (CI, 2026-12-17: cores 99 % busy,
        # f1 5 % settle +25 %, or never): the timing claim needs the cycles (launch_harness.starvation)
        pytest.skip(f'the machine starved the run ({why}): settle times not judged: {late}')
    for name, f in summary['followers'].items():
        # the 5 % settle time and the final error: a load spike on this 2-core machine (other tests, CI) can
        # push a wall-clock run's error above 1 cm for a moment after it settled (seen once at load 14), which
        # moves its 1 cm settle time but not these; docs/deployment.md has the 1 cm figures of a quiet run
        want = ref['followers'][name]['settle_5pct_s']
        assert f['settle_5pct_s'] is not None and abs(f['settle_5pct_s'] - want) <= 0.2 * want, (name, f, want)
        assert f['final_error_m'] < 0.05, (name, f)
    measured = {'discovery': discovery, 'ready_s': {h: ready_s(logs[h]) for h in fleet.hosts},
                'sent_until_ready': discovery_sent, 'sent_whole_run': {h: after[h] - before[h] for h in fleet.hosts},
                'settle_1cm_s': {n: f['settle_1cm_s'] for n, f in summary['followers'].items()}}
    (tmp_path / 'measured.json').write_text(json.dumps(measured))
    print('measured:', json.dumps(measured))


@pytest.mark.parametrize('feedback', ['state', 'output'])
def test_lockstep_across_hosts_equals_the_reference(fleet, tmp_path, feedback):
    """`run --host H --clock lockstep` on the four hosts: the clock runs on the coordinator (the station)
    and every robot's nodes step with it over the bridge, so the recording equals the headless reference at
    every sample (poses, commands, errors <= 1e-9), whatever the load; every host exits 0 and names the
    real-time factor of the run it took part in."""
    from nmr_formation.equality import compare_with_reference
    from nmr_formation.scenario import load_scenario
    scenario, duration = _scenario(tmp_path, 3.0), 3.0
    out = tmp_path / 'out'
    out.mkdir()
    procs = start_hosts(fleet, scenario, out, ('--clock', 'lockstep', '--feedback', feedback))
    codes = wait(procs, 300)
    logs = {h: text(out, h) for h in fleet.hosts}
    assert codes == {h: 0 for h in fleet.hosts}, logs
    run = json.loads((out / 'station' / 'run.json').read_text())
    assert run['clock'] == 'lockstep' and run['recording_lost'] == 'none', run
    for h in fleet.hosts:
        info = json.loads((out / h / 'run.json').read_text())
        assert info['ok'] and info['stop_reason'] == 'duration', (h, info)
    got = compare_with_reference(run['bag'], load_scenario(scenario).with_overrides(
        clock='lockstep', duration=duration, feedback=feedback))
    assert not got['missing'], got['missing']
    for quantity in ('pose', 'command', 'error'):
        assert got[quantity] <= 1e-9, (quantity, got)


def test_host_lost_other_branch_keeps_formation(fleet, tmp_path):
    """Multicast discovery.  The F1 branch's host dies (SIGKILL to every process in it) at t ~ 6 s: every other
    host names it within the 5 s lease (fastdds_lan.xml) and goes on, the F2 branch keeps formation to the end,
    the bag loses nothing of what was sent, and the other hosts stop at the end (exit 1: a host was lost)."""
    from nmr_formation.analysis import summary_from_bag
    scenario = _scenario(tmp_path, 14.0)
    out = tmp_path / 'out'
    out.mkdir()
    procs = start_hosts(fleet, scenario, out)
    deadline = time.monotonic() + 180
    while 'start of run' not in text(out, 'branch1') and time.monotonic() < deadline:
        assert all(p.poll() is None for p, _ in procs.values()), {h: text(out, h) for h in fleet.hosts}
        time.sleep(0.2)
    time.sleep(7.0)                             # settled (headless: all by 5.6 s)
    killed = kill_netns_pids(fleet.ns['branch1'])
    assert killed
    codes = wait(procs, 120)
    logs = {h: text(out, h) for h in fleet.hosts}
    for h in ('base', 'branch2', 'station'):       # each survivor names the lost host, runs to the end, exits 1
        assert 'host branch1 left the run' in logs[h] and codes[h] == 1, (h, codes, logs[h])
        assert json.loads((out / h / 'run.json').read_text())['stop_reason'] == 'duration'
    run = json.loads((out / 'station' / 'run.json').read_text())
    assert run['recording_lost'] == 'none', run
    assert 'branch1' in run['hosts_lost']
    summary = summary_from_bag(run['bag'])
    for name in ('f2', 'f4'):
        assert summary['followers'][name]['final_error_m'] < 0.01, summary['followers'][name]


# -- one scenario across hosts: the digests are compared before the start ------------------------------------------

def _leftover(env_entries, in_cmd) -> list[str]:
    """Processes (other than this one) with one of `env_entries` ('NAME=value') in their environment, or one
    of the strings `in_cmd` in their command line."""
    import os
    found = []
    for pid in filter(str.isdigit, os.listdir('/proc')):
        if int(pid) == os.getpid():
            continue
        try:
            cmd = Path(f'/proc/{pid}/cmdline').read_bytes().replace(b'\0', b' ').decode(errors='replace')
            env = Path(f'/proc/{pid}/environ').read_bytes().decode(errors='replace').split('\0')
        except OSError:
            continue
        if any(e in env for e in env_entries) or any(c in cmd for c in in_cmd):
            found.append(f'{pid}: {cmd[:200]}')
    return found


def _no_start_recorded(run_json: dict) -> None:
    """The coordinator's run never published the start: none in run.json, none in the bag (if one was written)."""
    from nmr_formation.bag_read import BagError, bag_info
    from nmr_formation.interfaces import START_TOPIC
    assert run_json['start_ns'] is None and not run_json['ok'], run_json
    try:
        info = bag_info(run_json['bag'])
    except BagError:
        return                              # the recorder wrote nothing readable: nothing was started either
    assert (info.get(START_TOPIC) or {}).get('count', 0) == 0, info


def test_host_with_another_gain_is_refused_before_the_start(fleet, tmp_path):
    """branch2 runs a copy of the file with one gain changed: the coordinator refuses to start, in one line naming
    branch2 and the controller section, and exits 1 like any other ready failure; branch2 says the same of
    itself; base and branch1 stop when the coordinator's orchestrator leaves.  No start is published, nothing
    moves, and no process is left in any host."""
    scenario = _scenario(tmp_path, 10.0)
    raw = yaml.safe_load(scenario.read_text())
    raw['controller']['switching_gain'] = raw['controller']['switching_gain'] * 2
    changed = tmp_path / 'v_formation_hosts_branch2.yaml'
    changed.write_text(yaml.safe_dump(raw, sort_keys=False))
    out = tmp_path / 'out'
    out.mkdir()
    files = {h: changed if h == 'branch2' else scenario for h in fleet.hosts}
    procs = start_hosts(fleet, files, out, ('--ready-timeout', '60'))
    codes = wait(procs, 150)
    logs = {h: text(out, h) for h in fleet.hosts}
    assert codes == {h: 1 for h in fleet.hosts}, (codes, logs)
    line = ('error: host branch2 runs a different scenario than the coordinator station: controller differs '
            '(compare the files and the run options on both hosts)')
    assert line in logs['station'].splitlines(), logs['station']
    assert 'ready:' not in logs['station']
    assert ('error: this host branch2 runs a different scenario than the coordinator station: controller differs'
            in logs['branch2']), logs['branch2']
    for h in ('base', 'branch1'):
        assert 'the coordinator (host station) left before the start' in logs[h], logs[h]
    for h in fleet.hosts:
        assert 'start of run' not in logs[h], logs[h]
    run = json.loads((out / 'station' / 'run.json').read_text())
    assert line.removeprefix('error: ') in run['failures'], run['failures']
    assert run['host_digests']['branch2'] != run['scenario_digest']['sha256'], run
    assert run['host_digests']['base'] == run['scenario_digest']['sha256'], run
    _no_start_recorded(run)
    deadline = time.monotonic() + 15
    while time.monotonic() < deadline and any(ip('netns', 'pids', ns, check=False).stdout.split()
                                             for ns in fleet.ns.values()):
        time.sleep(0.2)
    assert {h: ip('netns', 'pids', ns, check=False).stdout.split() for h, ns in fleet.ns.items()} == {
        h: [] for h in fleet.hosts}


def _free_udp_port() -> int:
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


def test_host_with_another_duration_is_refused_on_one_machine(tmp_path):
    """Without namespaces: two hosts as two `run --host` on this machine, found through a discovery server on
    127.0.0.1 (unicast on this machine only).  The leader and the recorder on `station`, f1 on `far`, which
    runs with `--duration` changed: both refuse before the start and name the duration, within seconds (the
    digests are compared as they come, before the graph is ready); no process is left."""
    import subprocess
    import sys
    from nmr_formation.network import pick_domain_id
    try:
        server_command('127.0.0.1:11811')
    except NetworkError as err:
        pytest.skip(str(err))
    raw = v_raw(duration=10.0, feedback='state', hosts={'station': ['leader', 'recorder'], 'far': ['f1']})
    raw['followers'] = [f for f in raw['followers'] if f['name'] == 'f1']
    scenario = tmp_path / 'two_hosts.yaml'
    scenario.write_text(yaml.safe_dump(raw, sort_keys=False))
    domain, port = str(pick_domain_id()), _free_udp_port()
    server = f'127.0.0.1:{port}'
    out = tmp_path / 'out'
    out.mkdir()
    procs = {}
    for host, extra in (('station', ['--start-discovery-server']), ('far', ['--duration', '12'])):
        args = [sys.executable, '-m', 'nmr_formation.cli', 'run', str(scenario), '--host', host, '--out',
                str(out / host), '--domain-id', domain, '--no-progress', '--ready-timeout', '60',
                '--discovery-server', server, *extra]
        log = open(out / f'{host}.out', 'w')
        procs[host] = (subprocess.Popen(args, stdout=log, stderr=subprocess.STDOUT, cwd=str(ROOT),
                                        env=dict(__import__('os').environ, PYTHONUNBUFFERED='1')), log)
    try:
        codes = wait(procs, 120)
    finally:
        for p, _ in procs.values():
            if p.poll() is None:
                p.kill()
    logs = {h: text(out, h) for h in procs}
    assert codes == {'station': 1, 'far': 1}, (codes, logs)
    assert ('error: host far runs a different scenario than the coordinator station: duration differs (compare '
            'the files and the run options on both hosts)') in logs['station'].splitlines(), logs['station']
    assert 'error: this host far runs a different scenario than the coordinator station: duration differs' in logs['far']
    run = json.loads((out / 'station' / 'run.json').read_text())
    _no_start_recorded(run)
    assert 'start of run' not in logs['far']
    deadline = time.monotonic() + 15
    marks = ([f'ROS_DOMAIN_ID={domain}', f'ROS_DISCOVERY_SERVER={server}'], [str(out), f' -p {port}'])
    while time.monotonic() < deadline and _leftover(*marks):
        time.sleep(0.2)
    assert not _leftover(*marks)


# -- a host silent for longer than the lease comes back: its node names do not (graph_names) --------------------

SILENT_OBSERVER = r'''
import json, sys, time
import rclpy
from nmr_formation.graph_names import EndpointNames
from nmr_formation.interfaces import node_fqn
rclpy.init()
node = rclpy.create_node('observer')
names = EndpointNames()
deadline = time.monotonic() + float(sys.argv[1])
while time.monotonic() < deadline:
    rclpy.spin_once(node, timeout_sec=0.1)
    named = {node_fqn(ns, n) for n, ns in node.get_node_names_and_namespaces()}
    pubs = node.get_publishers_info_by_topic('/probe')
    owners = [names.fqn(e, '/probe', 'pub') for e in pubs]
    healed = names.nodes(named, lambda t, k: node.get_publishers_info_by_topic(t))
    print(json.dumps({'named': '/talker' in named, 'healed': '/talker' in healed, 'owners': owners}), flush=True)
    time.sleep(0.2)
'''
SILENT_TALKER = r'''
import rclpy
from std_msgs.msg import String
rclpy.init()
node = rclpy.create_node('talker')
pub = node.create_publisher(String, '/probe', 10)
node.create_timer(0.1, lambda: pub.publish(String(data='x')))
rclpy.spin(node)
'''


def test_host_silent_longer_than_the_lease_is_named_again(tmp_path):
    """Two namespace hosts, the LAN profile (5 s lease).  `talker`'s host goes off the bridge for 8 s and comes
    back: the observer finds its publisher again, but the ROS graph no longer names its node (Fast DDS drops
    the resent ros_discovery_info sample: graph_names' doc); EndpointNames names it from memory, so the
    orchestrator's readiness, hosts lost and foreign publishers see the same node as before."""
    import subprocess
    import sys
    reason = netns_reason()
    if reason:
        pytest.skip(reason)
    fleet = Fleet(['obs', 'talk'])
    procs = []
    try:
        fleet.up()
        env = child_env(pick_domain_id(), transport=Transport(lan=True))
        log = tmp_path / 'observer.jsonl'
        with open(log, 'w') as fh:
            for h, code, args in (('talk', SILENT_TALKER, []), ('obs', SILENT_OBSERVER, ['150'])):
                procs.append(subprocess.Popen(['ip', 'netns', 'exec', fleet.ns[h], sys.executable, '-c', code, *args],
                                              env=env, cwd=str(ROOT), stdout=fh if h == 'obs' else subprocess.DEVNULL,
                                              stderr=subprocess.STDOUT))

        def lines():
            return [json.loads(ln) for ln in log.read_text().splitlines() if ln.startswith('{')]

        def wait_for(pred, timeout):
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                if any(pred(r) for r in lines()[seen:]):
                    return True
                time.sleep(0.2)
            return False
        seen = 0
        assert wait_for(lambda r: r['named'] and r['owners'] == ['/talker'], 60), log.read_text()[-2000:]
        ip('-n', fleet.ns['talk'], 'link', 'set', 'eth0', 'down')
        seen = len(lines())
        assert wait_for(lambda r: not r['owners'], 30), 'the lease never expired'
        time.sleep(2.0)
        ip('-n', fleet.ns['talk'], 'link', 'set', 'eth0', 'up')
        ip('-n', fleet.ns['talk'], 'route', 'replace', '224.0.0.0/4', 'dev', 'eth0')
        seen = len(lines())
        assert wait_for(lambda r: r['owners'], 60), 'the publisher was never found again'
        time.sleep(3.0)
        last = lines()[-1]
        assert last['owners'] == ['/talker'] and last['healed'], last
        print('after the rediscovery the graph names the talker:', last['named'])
    finally:
        for p in procs:
            p.kill()
        fleet.down()
