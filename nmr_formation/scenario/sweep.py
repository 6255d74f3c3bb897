"""The `sweep:` section (`nmr-formation sweep`; nmr_formation/sweep.py runs it)."""
from __future__ import annotations

from dataclasses import dataclass

from ..limits import short
from .checks import ScenarioError, _check_keys, _did_you_mean, _integer, _mapping, _number

# Each perturbation is a number (fixed) or a range [lo, hi] (Monte-Carlo: drawn uniformly; grid mode: `steps`
# evenly spaced values).  In the config's units: headings and heading noise in degrees, converted with the
# rest of the case's document by parse_scenario.

@dataclass(frozen=True)
class Perturbation:
    name: str
    unit: str
    field: str                  # the scenario field it sets
    positive: bool              # > 0 (else >= 0)
    what: str

    @property
    def label(self) -> str:
        """`name [unit]`, or the name alone for a dimensionless one (an axis label)."""
        return f'{self.name} [{self.unit}]' if self.unit else self.name


PERTURBATIONS = {p.name: p for p in (
    Perturbation('position_spread', 'm', 'followers[*].pose[0:2]', False,
                 "each follower's initial x and y moved by spread x U(-1, 1)"),
    Perturbation('heading_spread', 'deg', 'followers[*].pose[2]', False,
                 "each follower's initial heading turned by spread x U(-1, 1)"),
    Perturbation('k', '1/s', 'controller.k', True, 'both entries of K = diag(k, k)'),
    Perturbation('switching_gain', 'm/s', 'controller.switching_gain', False, 'the switching gain a'),
    Perturbation('reaching_gain', '1/s', 'controller.reaching_gain', False, 'the reaching gain q'),
    Perturbation('epsilon', 's', 'observer.epsilon', True, "the observer's epsilon (output feedback)"),
    Perturbation('noise_position_std', 'm', 'noise.position_std', False, 'position measurement noise'),
    Perturbation('noise_heading_std', 'deg', 'noise.heading_std', False, 'heading measurement noise'),
    Perturbation('rate', 'Hz', 'controller.rate', True,
                 'the control rate, rounded to a whole number of plant steps per period'),
    Perturbation('latency', 's', 'simulation.latency', False, 'the modelled pose-to-command delay'),
    Perturbation('disturbance_amplitude', '', 'disturbance.amplitude', False,
                 'the factor on the slip disturbance eta(t) of the disturbed robots (1 = as defined)'),
)}
SWEEP_DEFAULTS = {'samples': None, 'seed': 1, 'perturb': None, 'grid': None, 'steps': 11, 'worst': 3}
SWEEP_SAMPLES = 100             # Monte-Carlo cases when neither samples nor grid is given


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep: section.  `perturb` maps names (PERTURBATIONS order) to (lo, hi); lo == hi is
    fixed.  `grid` names the two perturbations of grid mode (None: Monte-Carlo of `samples` cases)."""
    perturb: dict
    seed: int = 1
    samples: int = SWEEP_SAMPLES
    grid: tuple | None = None
    steps: tuple = (11, 11)
    worst: int = 3

    @property
    def cases(self) -> int:
        return self.steps[0] * self.steps[1] if self.grid else self.samples


def parse_sweep(value, task: str = 'formation', disturbance=None) -> SweepSpec | None:
    """The sweep: section validated (None when absent); ScenarioError naming the field.  `disturbance`: the
    scenario's disturbance section (robots typed), which an amplitude perturbation needs to act on."""
    if value is None:
        return None
    _mapping(value, 'sweep')
    _check_keys(value, list(SWEEP_DEFAULTS), 'sweep')
    if task != 'formation':
        raise ScenarioError('sweep', f'sweeps run the formation task; this scenario is task: {task}')
    s = {**SWEEP_DEFAULTS, **value}
    raw = s['perturb']
    if raw is None or raw == {}:
        raise ScenarioError('sweep.perturb', 'missing; name what to vary, e.g. perturb: {heading_spread: 30, '
                            f"k: [4, 12]}} (one of {', '.join(PERTURBATIONS)})")
    _mapping(raw, 'sweep.perturb')
    _check_keys(raw, list(PERTURBATIONS), 'sweep.perturb')
    perturb = {}
    for name, p in PERTURBATIONS.items():
        if name not in raw:
            continue
        where, v = f'sweep.perturb.{name}', raw[name]
        if isinstance(v, (list, tuple)):
            if len(v) != 2:
                raise ScenarioError(where, f"must be a number or a range [lo, hi] ({p.unit or 'dimensionless'}), "
                                    f'got {short(v)}')
            lo, hi = (_number(x, f'{where}[{i}]', positive=p.positive, nonneg=not p.positive)
                      for i, x in enumerate(v))
            if lo > hi:
                raise ScenarioError(where, f'the range [{lo:g}, {hi:g}] runs backwards; write [{hi:g}, {lo:g}]')
        else:
            lo = hi = _number(v, where, positive=p.positive, nonneg=not p.positive)
        perturb[name] = (lo, hi)
    if 'disturbance_amplitude' in perturb and disturbance is not None:
        if disturbance.type == 'none':
            raise ScenarioError('sweep.perturb.disturbance_amplitude', 'scales the slip disturbance, but '
                                'disturbance.type is none: set disturbance.type: paper, or drop this perturbation')
        if not disturbance.robots:
            raise ScenarioError('sweep.perturb.disturbance_amplitude', 'scales the slip disturbance, but no robot '
                                'is disturbed: set disturbance.robots (e.g. followers), or drop this perturbation')
    seed = _integer(s['seed'], 'sweep.seed')
    if not 0 <= seed < 2 ** 63:
        raise ScenarioError('sweep.seed', f'must be in 0 .. 2^63 - 1, got {short(seed)}')
    worst = _integer(s['worst'], 'sweep.worst')
    if worst < 0:
        raise ScenarioError('sweep.worst', f'must be >= 0 (the worst cases written back), got {worst}')
    grid = s['grid']
    if grid is None:
        if 'steps' in value:
            raise ScenarioError('sweep.steps', 'belongs to grid mode; add grid: [NAME, NAME] or drop steps')
        samples = SWEEP_SAMPLES if s['samples'] is None else _integer(s['samples'], 'sweep.samples')
        if samples < 1:
            raise ScenarioError('sweep.samples', f'must be >= 1, got {samples}')
        return SweepSpec(perturb=perturb, seed=seed, samples=samples, worst=worst)
    if s['samples'] is not None:
        raise ScenarioError('sweep.samples', 'belongs to Monte-Carlo mode; grid mode runs steps x steps '
                            'cases: drop samples or grid')
    if not isinstance(grid, (list, tuple)) or len(grid) != 2 or grid[0] == grid[1]:
        raise ScenarioError('sweep.grid', f'must name two different perturbations [NAME, NAME], got {short(grid)}')
    for i, name in enumerate(grid):
        where = f'sweep.grid[{i}]'
        if name not in PERTURBATIONS:
            raise ScenarioError(where, _did_you_mean(name, list(PERTURBATIONS)))
        if name not in perturb:
            raise ScenarioError(where, f'{name} is not in sweep.perturb; give it a range there, e.g. '
                                f'{name}: [lo, hi]')
        if perturb[name][0] == perturb[name][1]:
            raise ScenarioError(f'sweep.perturb.{name}', 'is a grid axis: give a range [lo, hi], not one value')
    steps = s['steps']
    steps = tuple(steps) if isinstance(steps, (list, tuple)) else (steps, steps)
    if len(steps) != 2:
        raise ScenarioError('sweep.steps', f'must be an integer or a pair [n1, n2], got {short(s["steps"])}')
    for i, n in enumerate(steps):
        if _integer(n, 'sweep.steps') < 2:
            raise ScenarioError('sweep.steps', f'each grid axis needs at least 2 values, got {n}')
    return SweepSpec(perturb=perturb, seed=seed, grid=tuple(grid), steps=steps, worst=worst)
