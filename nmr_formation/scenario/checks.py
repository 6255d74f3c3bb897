"""The scenario's checkers: each turns a raw YAML value into a typed one or raises `ScenarioError` naming the
field and the fix; `parse_section` checks a whole section against its dataclass (`core.config.setting`)."""
from __future__ import annotations

import difflib
import math
import re
from dataclasses import fields

from ..limits import one_line, short

ROS_NAME = re.compile(r'^[A-Za-z][A-Za-z0-9_]*$')


class ScenarioError(ValueError):
    """A scenario that cannot run.  str() is one line: '<field>: <what is wrong>'."""

    def __init__(self, field_name: str, message: str, path: str | None = None):
        self.field, self.message, self.path = field_name, message, path
        super().__init__(self.line())

    def line(self) -> str:
        where = f'{self.path}: ' if self.path else ''
        return one_line(f'{where}{self.field}: {self.message}' if self.field else f'{where}{self.message}')



def _did_you_mean(key: str, allowed) -> str:
    close = difflib.get_close_matches(str(key)[:100], list(allowed), n=1, cutoff=0.6)
    hint = f"; did you mean '{close[0]}'?" if close else ''
    return f"unknown key {short(key)}{hint} (allowed: {', '.join(allowed)})"


def _check_keys(mapping, allowed, where: str) -> None:
    for key in mapping:
        if key not in allowed:
            raise ScenarioError(f'{where}.{key}' if where else str(key), _did_you_mean(key, allowed))


def _mapping(value, where: str) -> dict:
    if not isinstance(value, dict):
        raise ScenarioError(where, f'must be a mapping (key: value ...), got {type(value).__name__}')
    return value


def _number(value, where: str, *, positive=False, nonneg=False, allow_inf=False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ScenarioError(where, f'must be a number, got {short(value)}')
    try:
        x = float(value)
    except OverflowError:                      # an integer beyond the doubles' range (about 1.8e308)
        raise ScenarioError(where, f'must be finite, got {short(value)}') from None
    if math.isnan(x) or (math.isinf(x) and not allow_inf):
        raise ScenarioError(where, f'must be finite, got {short(value)}')
    if positive and not x > 0:
        raise ScenarioError(where, f'must be > 0, got {short(value)}')
    if nonneg and x < 0:
        raise ScenarioError(where, f'must be >= 0, got {short(value)}')
    return x


def _integer(value, where: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ScenarioError(where, f'must be an integer, got {short(value)}')
    return value


def _boolean(value, where: str) -> bool:
    if not isinstance(value, bool):
        raise ScenarioError(where, f'must be true or false, got {short(value)}')
    return value


def _choice(value, choices, where: str) -> str:
    if value not in choices:
        raise ScenarioError(where, f"must be one of {', '.join(choices)}, got {short(value)}")
    return value


def _name(value, where: str) -> str:
    if not isinstance(value, str) or not ROS_NAME.match(value) or '__' in value or value.endswith('_'):
        raise ScenarioError(where, f'{short(value)} is not a valid ROS name: use letters, digits and single '
                            'underscores, starting with a letter (e.g. f1, robot_2)')
    return value


def _pose(value, where: str) -> tuple[float, float, float]:
    """[x m, y m, heading deg] -> (x, y, heading rad)."""
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise ScenarioError(where, f'must be [x_m, y_m, heading_deg], got {short(value)}')
    x, y, deg = (_number(v, f'{where}[{i}]') for i, v in enumerate(value))
    return x, y, math.radians(deg)


def _pair(value, where: str, positive=True) -> tuple[float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 2:
        raise ScenarioError(where, f'must be a pair [k1, k2], got {short(value)}')
    return tuple(_number(v, f'{where}[{i}]', positive=positive) for i, v in enumerate(value))



def _check_field(f, value, where: str):
    """One section field's value, checked as its default's type and its metadata say (core/config.py)."""
    meta, default = f.metadata, f.default
    if isinstance(default, bool):
        return _boolean(value, where)
    if isinstance(default, int):
        return _integer(value, where)
    if isinstance(default, str):
        if meta['choices']:
            return _choice(value, meta['choices'], where)
        return value                                   # checked by its section (recording.exclude, robots)
    if default is None and value is None:              # an optional number left unset
        return None
    low = meta['min']
    positive = meta['check'] == 'positive' or (low is not None and low > 0)
    nonneg = meta['check'] == 'nonneg' or low == 0
    if isinstance(default, tuple):
        return _pair(value, where, positive=positive)
    x = _number(value, where, positive=positive, nonneg=nonneg and not positive)
    return math.radians(x) if meta['degrees'] else x


def parse_section(cls, raw: dict, name: str):
    """The section `name` of the document as its dataclass `cls`: unknown keys refused, each given value
    checked (`_check_field`), the rest the dataclass's defaults."""
    given = raw.get(name)
    if given is None:
        given = {}
    _mapping(given, name)
    known = [f.name for f in fields(cls)]
    _check_keys(given, known, name)
    return cls(**{f.name: _check_field(f, given[f.name], f'{name}.{f.name}') for f in fields(cls)
                  if f.name in given})
