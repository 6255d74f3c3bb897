"""The digest of the effective scenario: what a run does, independent of how the file spells it.

Across hosts every host loads its own copy of the scenario file (docs/deployment.md); the orchestrators
compare these digests before the start, so that a host with other gains, limits, duration, feedback, clock or
fleet cannot run a different experiment in the same run.

`effective(scn, compose)` is the parsed scenario (every command-line override already applied by
`Scenario.with_overrides`, defaults filled in, degrees turned into radians) plus the run options that change
what runs (`compose`), as plain JSON data, one entry per section.  Left out: the file's path, the raw YAML
(so key order, comments, spelling `30` or `30.0`, and a value written out that equals its default do not
count), the formation graph (derived from the robots), the `fleet:` shape the followers were generated from
(the followers themselves count) and the `sweep:` section (`run` ignores it).

`scenario_digest(scn, compose)` hashes each section's canonical JSON (sorted keys, no whitespace) with
sha256, and the whole; `differing(a, b)` names the sections whose digests differ.  No ROS here.
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math

# Scenario fields that are not the experiment (see the module docstring)
NOT_COMPARED = ('path', 'raw', 'graph', 'fleet', 'sweep')
HINT = 'compare the files and the run options on both hosts'
# significant digits a float is compared to: a value that went through degrees -> radians -> degrees (a
# generated fleet written out) differs in its last bit, no experiment differs in the 12th digit
DIGITS = 12


def canonical(value):
    """`value` as JSON data with one spelling per value: dataclasses as dicts of their fields, tuples as
    lists, a float to DIGITS significant digits and an integral one as an int (30.0 and 30 agree; -0.0 is 0),
    inf and nan as strings."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: canonical(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, dict):
        return {str(k): canonical(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [canonical(v) for v in value]
    if value is None or isinstance(value, (bool, str)):
        return value
    if hasattr(value, 'tolist'):                   # a numpy scalar or array
        return canonical(value.tolist())
    if isinstance(value, int):
        return value
    if isinstance(value, float):
        if not math.isfinite(value):
            return repr(value)                     # 'inf', '-inf', 'nan'
        value = float(f'{value:.{DIGITS}g}')
        if value.is_integer() and abs(value) < 2 ** 53:
            return int(value)
        return value
    raise TypeError(f'no canonical form for {type(value).__name__}: {value!r}')


def effective(scn, compose: str = 'node') -> dict:
    """Section name -> canonical data of the effective scenario (module docstring)."""
    out = {f.name: canonical(getattr(scn, f.name)) for f in dataclasses.fields(scn) if f.name not in NOT_COMPARED}
    out['compose'] = compose
    return out


def _sha256(data) -> str:
    text = json.dumps(data, sort_keys=True, separators=(',', ':'), ensure_ascii=True, allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def scenario_digest(scn, compose: str = 'node') -> dict:
    """{'sha256': of the whole effective scenario, 'sections': {section: sha256 of it}}."""
    sections = effective(scn, compose)
    return {'sha256': _sha256(sections), 'sections': {name: _sha256(data) for name, data in sections.items()}}


def differing(a: dict, b: dict) -> list[str]:
    """The sections in which two digests differ (a section only one of them has counts), sorted; [] when
    they are equal."""
    if a.get('sha256') == b.get('sha256'):
        return []
    sa, sb = a.get('sections') or {}, b.get('sections') or {}
    names = sorted(n for n in set(sa) | set(sb) if sa.get(n) != sb.get(n))
    return names or ['the digest itself (another nmr_formation version?)']


def _differ(sections: list[str]) -> str:
    return f'{", ".join(sections)} differ' + ('s' if len(sections) == 1 else '')


def mismatch_line(differ: dict, coordinator: str, here: str | None = None) -> str:
    """One line naming the hosts whose scenario is not the coordinator's and the sections that differ.

    `differ` maps host -> its differing sections.  On the coordinator (`here` None or the coordinator):
    'host h2 runs a different scenario than the coordinator h0: controller, duration differ (...)'; on
    another host `here` it says 'this host h2 runs ...'."""
    if here is not None and here != coordinator:
        return (f'this host {here} runs a different scenario than the coordinator {coordinator}: '
                f'{_differ(differ[coordinator])} ({HINT})')
    if len(differ) == 1:
        (host, sections), = differ.items()
        return f'host {host} runs a different scenario than the coordinator {coordinator}: {_differ(sections)} ({HINT})'
    each = '; '.join(f'{host}: {_differ(sections)}' for host, sections in sorted(differ.items()))
    return (f'hosts {", ".join(sorted(differ))} run a different scenario than the coordinator {coordinator}: '
            f'{each} ({HINT.replace("both hosts", "each of them and on the coordinator")})')
