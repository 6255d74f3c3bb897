"""The digest of the effective scenario (nmr_formation/scenario/digest.py) and the comparison the orchestrators
make with it across hosts before the start (host_check.HostDigests).  No ROS."""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from nmr_formation.scenario import load_scenario, parse_scenario
from nmr_formation.scenario.digest import canonical, differing, effective, mismatch_line, scenario_digest

ROOT = Path(__file__).resolve().parents[1]
V_FORMATION = ROOT / 'config' / 'v_formation.yaml'
HOSTS = {'base': ['leader'], 'branch1': ['f1', 'f3'], 'branch2': ['f2', 'f4'], 'station': ['recorder']}


def digest_of(path, compose='node', **overrides):
    return scenario_digest(load_scenario(path).with_overrides(**overrides), compose)


def write(tmp_path, name, raw=None, text=None) -> Path:
    path = tmp_path / name
    path.write_text(text if text is not None else yaml.safe_dump(raw, sort_keys=False))
    return path


def v_raw() -> dict:
    return yaml.safe_load(V_FORMATION.read_text())


def test_same_file_loaded_twice_gives_the_same_digest():
    a, b = digest_of(V_FORMATION), digest_of(V_FORMATION)
    assert a == b and len(a['sha256']) == 64 and differing(a, b) == []
    assert {'controller', 'limits', 'duration', 'feedback', 'robots', 'simulation', 'hosts', 'compose'} <= set(a['sections'])


def test_spelling_does_not_count(tmp_path):
    """Key order, comments, flow or block style, 30 vs 30.0, a default written out: the same experiment."""
    raw = v_raw()
    reordered = dict(reversed(list(raw.items())))
    reordered['controller'] = dict(reversed(list(raw['controller'].items())))
    commented = '# a comment\n' + V_FORMATION.read_text().replace('\n', '   # here too\n', 3)
    spelled = v_raw()
    assert float(raw['duration']).is_integer()
    spelled['duration'] = float(raw['duration']) if isinstance(raw['duration'], int) else int(raw['duration'])
    spelled.setdefault('noise', {})['seed'] = 1                  # the default, written out
    want = digest_of(V_FORMATION)
    for name, kwargs in [('reordered.yaml', {'raw': reordered}), ('commented.yaml', {'text': commented}),
                         ('spelled.yaml', {'raw': spelled}), ('flow.yaml', {'text': yaml.safe_dump(raw, default_flow_style=True)})]:
        got = digest_of(write(tmp_path, name, **kwargs))
        assert got == want, (name, differing(want, got))


@pytest.mark.parametrize('change, section', [
    (lambda raw: raw['controller'].update(reaching_gain=raw['controller'].get('reaching_gain', 20.0) + 1.0),
     'controller'),
    (lambda raw: raw.update(limits={**(raw.get('limits') or {}), 'v_max': 1.25}), 'limits'),
    (lambda raw: raw['followers'][0].update(separation=1.5), 'robots'),
    (lambda raw: raw.update(hosts={'base': ['leader', 'f1', 'f2', 'f3', 'f4', 'recorder']}), 'hosts'),
    (lambda raw: raw.setdefault('simulation', {}).update(publish_rate=200.0), 'simulation'),
])
def test_a_changed_value_is_named_by_its_section(tmp_path, change, section):
    raw = v_raw()
    change(raw)
    a, b = digest_of(V_FORMATION), digest_of(write(tmp_path, 'changed.yaml', raw))
    assert a['sha256'] != b['sha256']
    assert differing(a, b) == [section]


def test_run_options_count():
    base = digest_of(V_FORMATION)
    scn = load_scenario(V_FORMATION)
    other = 'output' if scn.feedback == 'state' else 'state'
    assert differing(base, digest_of(V_FORMATION, duration=scn.duration + 1.0)) == ['duration']
    assert differing(base, digest_of(V_FORMATION, feedback=other)) == ['feedback']
    assert differing(base, digest_of(V_FORMATION, clock='lockstep')) == ['simulation']
    assert differing(base, digest_of(V_FORMATION, compose='robot')) == ['compose']
    assert differing(base, digest_of(V_FORMATION, duration=scn.duration + 1.0, compose='robot')) == ['compose', 'duration']
    # the override that restates the file's value changes nothing
    assert digest_of(V_FORMATION, duration=scn.duration, feedback=scn.feedback) == base


def test_path_and_fleet_spelling_do_not_count(tmp_path):
    """The same file at another path, and followers generated from `fleet:` vs written out, agree."""
    copy = write(tmp_path, 'copy.yaml', text=V_FORMATION.read_text())
    assert digest_of(copy) == digest_of(V_FORMATION)
    fleet = load_scenario(ROOT / 'config' / 'tree_fleet.yaml')
    assert fleet.fleet is not None
    raw = dict(fleet.raw)
    raw.pop('fleet')
    raw['followers'] = [{'name': r.name, 'parent': r.parent, 'separation': r.geometry.separation,
                         'bearing': math.degrees(r.geometry.bearing), 'pose': [r.pose[0], r.pose[1], math.degrees(r.pose[2])]}
                        for r in fleet.followers]
    written = parse_scenario(raw, 'written.yaml')
    # degrees -> radians -> degrees moves the last bit of some angles: compared to 12 digits, they agree
    assert differing(scenario_digest(fleet), scenario_digest(written)) == []
    moved = dict(raw, followers=[dict(raw['followers'][0], separation=raw['followers'][0]['separation'] * (1 + 1e-9)),
                                 *raw['followers'][1:]])
    assert differing(scenario_digest(fleet), scenario_digest(parse_scenario(moved, 'moved.yaml'))) == ['robots']


def test_canonical_forms():
    assert canonical(30.0) == 30 and canonical(-0.0) == 0 and canonical(0.5) == 0.5
    assert canonical(0.1 + 0.2) == 0.3 and canonical(1 / 3) == 0.333333333333
    assert canonical(math.inf) == 'inf' and canonical(-math.inf) == '-inf'
    assert canonical((1, 2.0)) == [1, 2]
    import numpy as np
    assert canonical(np.float64(2.5)) == 2.5 and canonical(np.array([1.0, 2.5])) == [1, 2.5]
    with pytest.raises(TypeError):
        canonical(object())
    json.dumps(effective(load_scenario(V_FORMATION)), allow_nan=False)      # plain JSON all through


def test_mismatch_lines():
    assert mismatch_line({'h2': ['controller', 'duration']}, 'h0') == (
        'host h2 runs a different scenario than the coordinator h0: controller, duration differ (compare the '
        'files and the run options on both hosts)')
    assert 'limits differs' in mismatch_line({'h2': ['limits']}, 'h0')
    two = mismatch_line({'h3': ['limits'], 'h1': ['duration', 'feedback']}, 'h0')
    assert two.startswith('hosts h1, h3 run a different scenario than the coordinator h0: h1: duration, feedback '
                          'differ; h3: limits differs'), two
    assert mismatch_line({'h0': ['noise']}, 'h0', here='h2').startswith(
        'this host h2 runs a different scenario than the coordinator h0: noise differs')
    assert differing({'sha256': 'a', 'sections': {}}, {'sha256': 'b', 'sections': {}})     # never an empty "differ"


# -- the orchestrator's side (stack.Stack's host_check.HostDigests, no ROS: the messages are fed to its callback) ----------------------

def hosts_scenario(tmp_path, name='mh.yaml', **change):
    raw = v_raw()
    raw['hosts'] = HOSTS
    raw.update(change)
    return load_scenario(write(tmp_path, name, raw))


def host_message(scn, host, compose='node') -> SimpleNamespace:
    return SimpleNamespace(data=json.dumps({'host': host, 'coordinator': host == scn.coordinator,
                                            **scenario_digest(scn, compose)}))


def test_readiness_waits_for_the_clock_to_match_every_hosts_orchestrator(tmp_path):
    """In lockstep every host's orchestrator reads the clock's reports (/formation/lockstep, LockstepWatch)
    and ends on its `done`: the run is not ready until the clock's writer has matched one reader per host
    (seen in CI: a host whose reader it never matched did not hear `done` and waited until killed).  On
    one host, the orchestrator's own reader."""
    from nmr_formation.interfaces import STATUS_TOPIC
    from nmr_formation.stack import Stack
    for host, hosts_want in ((None, 1), ('station', 4), ('base', 4)):
        scn = (hosts_scenario(tmp_path) if host else load_scenario(V_FORMATION)).with_overrides(clock='lockstep')
        stack = Stack(scn, tmp_path / f'{host}', host=host)
        clock = next(s.fqn for s in stack.specs if STATUS_TOPIC in s.publishes)
        stack.node = SimpleNamespace(subscriptions=[SimpleNamespace(topic_name=STATUS_TOPIC)])
        stack.unmatched = {s.fqn: 0 for s in stack.specs}
        stack.matched_outputs = {}
        for (pub, topic), n in stack.planned_readers().items():
            stack.matched_outputs.setdefault(pub, {})[topic] = n
        stack.matched_outputs.setdefault(clock, {})[STATUS_TOPIC] = hosts_want - 1
        assert stack.outputs_short() == {clock: [f'{STATUS_TOPIC} {hosts_want - 1} of {hosts_want}']}, host
        assert clock in stack.unconnected()
        stack.matched_outputs[clock][STATUS_TOPIC] = hosts_want
        assert stack.outputs_short() == {} and stack.unconnected() == [], host


def test_stack_compares_every_host_with_the_coordinator(tmp_path):
    from nmr_formation.stack import Stack
    scn = hosts_scenario(tmp_path)
    changed = hosts_scenario(tmp_path, 'changed.yaml', duration=scn.duration + 5.0)
    stack = Stack(scn, tmp_path / 'station', host='station')
    assert stack.coordinator and stack.digests.hosts() == ['base', 'branch1', 'branch2']
    assert stack.digests.missing() == ['base', 'branch1', 'branch2'] and stack.digests.mismatch() is None
    # the bag holds every orchestrator's digest: the recorder's pairs wait for them
    assert {(p.topic, p.publisher) for p in stack.pairs if p.topic == '/formation/hosts'} == {
        ('/formation/hosts', '/orchestrator'), ('/formation/hosts', '/orchestrator_base'),
        ('/formation/hosts', '/orchestrator_branch1'), ('/formation/hosts', '/orchestrator_branch2')}
    stack.digests.on_message(host_message(scn, 'base'))
    stack.digests.on_message(host_message(changed, 'branch2'))
    for junk in ('not json', '[]', '{"host": "branch1"}', json.dumps({'host': 'elsewhere', **scenario_digest(changed)})):
        stack.digests.on_message(SimpleNamespace(data=junk))          # ignored
    assert stack.digests.missing() == ['branch1']
    line = stack.digests.mismatch()
    assert line.startswith('host branch2 runs a different scenario than the coordinator station: duration differs'), line
    stack.digests.check_before_start(None)            # branch1 not heard from yet: no verdict before the timeout
    stack.digests.on_message(host_message(scn, 'branch1'))
    from nmr_formation.processes import StackError
    with pytest.raises(StackError, match='host branch2 runs a different scenario'):
        stack.digests.check_before_start(None)


def test_stack_on_another_host_compares_with_the_coordinator_only(tmp_path):
    from nmr_formation.stack import Stack
    scn = hosts_scenario(tmp_path)
    stack = Stack(scn, tmp_path / 'branch1', host='branch1', compose='robot')
    assert not stack.coordinator and stack.digests.hosts() == ['station']
    stack.digests.on_message(host_message(scn, 'branch2'))               # another host's: not this one's business
    assert stack.digests.missing() == ['station'] and stack.digests.mismatch() is None
    stack.digests.on_message(host_message(scn, 'station'))               # compose node there, robot here
    assert stack.digests.mismatch().startswith('this host branch1 runs a different scenario than the coordinator '
                                              'station: compose differs')
    assert not [p for p in stack.pairs if p.topic == '/formation/hosts']   # only the coordinator records
    # it refuses MISMATCH_LINGER s after the coordinator's digest came: time for its own to reach the coordinator
    from nmr_formation.processes import StackError
    from nmr_formation.host_check import MISMATCH_LINGER
    stack.digests.check_before_start(None)
    stack.digests.coordinator_heard -= MISMATCH_LINGER
    with pytest.raises(StackError, match='this host branch1 runs a different scenario'):
        stack.digests.check_before_start(None)


def test_one_host_run_has_no_digest(tmp_path):
    from nmr_formation.stack import Stack
    stack = Stack(load_scenario(V_FORMATION), tmp_path / 'one')
    assert stack.digests is None and stack.digests_missing() == []
    assert not [p for p in stack.pairs if p.topic == '/formation/hosts']


def test_check_prints_the_digest_of_a_hosts_scenario(tmp_path, capsys):
    """`check` of a file with hosts: shows the digest `run --host` compares, with the options given."""
    from nmr_formation.cli import main
    scn = hosts_scenario(tmp_path)
    assert main(['check', scn.path]) == 0
    assert f'scenario digest {scenario_digest(scn)["sha256"][:12]} with these options' in capsys.readouterr().out
    assert main(['check', scn.path, '--duration', '7']) == 0
    assert f'digest {scenario_digest(scn.with_overrides(duration=7.0))["sha256"][:12]} ' in capsys.readouterr().out
    assert main(['check', str(V_FORMATION)]) == 0
    assert 'scenario digest' not in capsys.readouterr().out     # one host: nothing to compare


def test_another_host_follows_the_coordinators_start_when_its_own_view_is_behind(tmp_path):
    """A host's orchestrator that has the coordinator's /formation/start goes on even though its own graph
    still lacks nodes (the coordinator saw them all ready; this host's nodes have the start too), and keeps
    what it lacked (the run logs it as a warning); without the start it waits, and times out naming them."""
    from nmr_formation.processes import StackError
    from nmr_formation.stack import Stack
    scn = hosts_scenario(tmp_path)
    stack = Stack(scn, tmp_path / 'branch1', host='branch1')
    stack.graph_status = lambda: (['/f2/sim'], [])           # a node of another host this host has not seen
    stack.unconnected = lambda: []
    stack.digests.check_before_start = lambda node: None
    stack.start_msg = None
    with pytest.raises(StackError, match='nodes not in the graph: /f2/sim'):
        stack.wait_ready(0.3)
    assert stack.ready_behind == []
    stack.start_msg = object()
    assert stack.wait_ready(30.0) < 5.0
    assert any('nodes not in the graph: /f2/sim' in line for line in stack.ready_behind), stack.ready_behind
    coordinator = Stack(scn, tmp_path / 'station', host='station')   # the coordinator never follows anyone
    coordinator.graph_status, coordinator.unconnected = stack.graph_status, stack.unconnected
    coordinator.digests.check_before_start = lambda node: None
    coordinator.start_msg = object()
    with pytest.raises(StackError, match='nodes not in the graph: /f2/sim'):
        coordinator.wait_ready(0.3)


def test_a_host_never_seen_is_not_reported_as_left(tmp_path):
    """After following the start with its view behind, a host does not name as lost a host whose nodes it
    never saw; a host it saw and whose nodes all left the graph it names once."""
    from nmr_formation.stack import Stack
    scn = hosts_scenario(tmp_path)
    stack = Stack(scn, tmp_path / 'branch1', host='branch1')
    base = {fqn for fqn, on in stack.host_of.items() if on == 'base'}
    others = {fqn for fqn, on in stack.host_of.items() if on not in ('base', 'branch1')}
    views = iter([others, others | base, others])       # base: never seen, then seen, then gone
    stack.graph_nodes = lambda: next(views)
    lines = []
    for _ in range(3):
        stack._hosts_checked = 0.0
        stack.watch_hosts(lines.append)
        assert ('base' in stack.hosts_lost) == (_ == 2), (_, stack.hosts_lost, lines)
    assert len(lines) == 1 and lines[0].startswith('error: host base left the run'), lines
