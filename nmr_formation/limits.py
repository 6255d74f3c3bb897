"""The bounds every tool puts on its work up front, defined once (README, "Bounds").

Each bound has a default and an environment variable that raises (or lowers) it; a refusal is one line that
names the bound, the amount asked for and how to raise it (`refusal`).  `short` makes any value safe to print
in a one-line message: its text is cut to a few dozen characters, and the work to make it is bounded too (a
YAML alias bomb's value is never expanded, a 5000-digit integer never converted to decimal).
"""
from __future__ import annotations

import os
import reprlib
from dataclasses import dataclass


@dataclass(frozen=True)
class Bound:
    name: str
    default: int
    what: str            # what is counted, for the message ("bytes", "samples", ...)

    @property
    def env(self) -> str:
        return f'NMR_FORMATION_{self.name.upper()}'


BOUNDS = {b.name: b for b in (
    # a scenario is a few KB (the fleet file 2.6 KB; 1000 followers about 90 KB)
    Bound('max_scenario_bytes', 1_000_000, 'bytes of scenario file'),
    # YAML nodes after alias expansion: 1000 followers are about 12,000
    Bound('max_yaml_nodes', 200_000, 'YAML nodes (after alias expansion)'),
    # sim: samples x robots held in memory (about 100 B each, twice while the CSV is written); the fleet file's
    # 20 s are 10,005
    Bound('max_sim_samples', 2_000_000, 'robot-samples (duration x controller.rate x robots)'),
    # sim: RK4 plant steps (samples x robots x plant steps per sample), the CPU side of the same (about 1 us each)
    Bound('max_sim_plant_steps', 1_000_000_000, 'plant steps (duration / plant_dt x robots)'),
    # run: processes started (each a DDS participant; on the 2-core machine the 42 of 20 robots one process
    # per node are not ready within 90 s: README, Lockstep)
    Bound('max_processes', 64, 'processes'),
    # sweep: cases (a results.csv row and a scenario document each, all held in memory; 100,000 V formations
    # are about 300 MB)
    Bound('max_sweep_cases', 100_000, 'sweep cases'),
    # sweep: the plant steps of all its cases (sim.sim_budget); vectorised, about 0.5 us each here (README,
    # Sweeps), so the default is about 15 minutes of one core
    Bound('max_sweep_plant_steps', 2_000_000_000, 'plant steps (all the cases of a sweep)'),
)}


class BoundError(ValueError):
    """A request beyond a bound; str() is the one-line refusal."""


def value(name: str) -> int:
    """The bound `name`: its environment variable if set (a positive integer), else the default."""
    bound = BOUNDS[name]
    raw = os.environ.get(bound.env)
    if raw is None or raw.strip() == '':
        return bound.default
    try:
        n = int(raw.strip().replace('_', ''))
    except ValueError:
        n = 0
    if n <= 0:
        raise BoundError(f'{bound.env}={short(raw)} is not a positive integer; unset it for the default '
                         f'{bound.default}')
    return n


def refusal(name: str, amount, context: str = '') -> str:
    """The one-line refusal of `amount` beyond the bound `name` (context: what asked for it)."""
    bound = BOUNDS[name]
    lead = f'{context} needs' if context else 'needs'
    return (f'{lead} {amount:,} {bound.what}, above the bound of {value(name):,} ({bound.name}); raise it '
            f'with the environment variable {bound.env}=N')


def check(name: str, amount: int, context: str = '') -> None:
    """BoundError (one line) if `amount` exceeds the bound `name`."""
    if amount > value(name):
        raise BoundError(refusal(name, amount, context))


# -- values in messages ----------------------------------------------------------------------------------------

MESSAGE_VALUE_CHARS = 60          # a value is cut to this many characters in a message
MESSAGE_CHARS = 1000              # and a whole message line to this many


class _Short(reprlib.Repr):
    def __init__(self):
        super().__init__()
        self.maxlevel, self.maxlist, self.maxtuple, self.maxdict = 3, 4, 4, 4
        self.maxset = self.maxfrozenset = self.maxdeque = self.maxarray = 4
        self.maxstring = self.maxother = MESSAGE_VALUE_CHARS
        self.maxlong = 40

    def repr_int(self, x, level):
        if x.bit_length() > 128:          # never a decimal conversion of a huge integer
            return f'<an integer of about {int(x.bit_length() * 0.30103) + 1} digits>'
        return super().repr_int(x, level)

    def repr_str(self, x, level):
        if len(x) > self.maxstring:
            return repr(x[:self.maxstring]) + f'... ({len(x):,} characters)'
        return repr(x)


_SHORT = _Short()


def short(value) -> str:
    """repr(value), bounded in length and in the work it takes."""
    try:
        text = _SHORT.repr(value)
    except Exception:                     # noqa: BLE001 - a value we cannot show is named by its type
        text = f'<{type(value).__name__}>'
    return text if len(text) <= 2 * MESSAGE_VALUE_CHARS else text[:2 * MESSAGE_VALUE_CHARS] + '...'


def one_line(message: str) -> str:
    """A message as one bounded line."""
    line = ' '.join(str(message).split())
    return line if len(line) <= MESSAGE_CHARS else line[:MESSAGE_CHARS] + f'... ({len(line):,} characters)'
