"""The `hosts:` section: which machine of the fleet runs which robots and the recorder (docs/deployment.md)."""
from __future__ import annotations

from ..limits import short
from .checks import ROS_NAME, ScenarioError

# `hosts:` maps each host (a machine of the fleet, `run --host NAME`) to the robots it runs, and one of them
# to the recorder: {base: [leader], branch1: [f1, f3], branch2: [f2, f4], station: [recorder]}.  A robot's
# nodes (sim, reference/controller/observer) run on its host.  See docs/deployment.md.

RECORDER = 'recorder'                    # the recorder's entry in `hosts:`


def check_hosts(value, robots, recording: bool) -> dict | None:
    """The `hosts:` section as {host: (members, ...)}, every robot (and the recorder) on exactly one host."""
    if value is None:
        return None
    if not isinstance(value, dict) or not value:
        raise ScenarioError('hosts', f'must map host names to lists of robots, e.g. hosts: {{base: [leader], '
                            f'station: [recorder]}}, got {short(value)}')
    names = [r.name for r in robots]
    allowed = names + ([RECORDER] if recording else [])
    where: dict[str, str] = {}
    out = {}
    for host, members in value.items():
        if not isinstance(host, str) or not ROS_NAME.match(host):
            raise ScenarioError('hosts', f'host name {short(host)}: use letters, digits and _, starting with a letter')
        if isinstance(members, str):
            members = [members]
        if not isinstance(members, list) or not members:
            raise ScenarioError(f'hosts.{host}', f'must be a non-empty list of robots (or recorder), got '
                                f'{short(members)}')
        for m in members:
            if m == RECORDER and not recording:
                raise ScenarioError(f'hosts.{host}', 'lists the recorder, but recording.enabled is false; remove it')
            if m not in allowed:
                raise ScenarioError(f'hosts.{host}', f'unknown member {short(m)} (robots: {", ".join(sorted(names))}'
                                    + ('; and recorder)' if recording else ')'))
            if m in where:
                raise ScenarioError(f'hosts.{host}', f'{m} is on host {where[m]} already; give it one host')
            where[m] = host
        out[host] = tuple(members)
    for m in allowed:
        if m not in where:
            raise ScenarioError('hosts', f'{m} has no host; add it to one of {", ".join(out)}'
                                + (' (the recorder\'s host publishes the start and records)' if m == RECORDER else ''))
    return out

