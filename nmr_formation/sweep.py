"""`nmr-formation sweep`: Monte-Carlo and grid studies on the headless reference (README, "Sweeps").

A sweep is a list of cases, each a complete scenario document: the scenario's own with the case's
perturbation values written into it (scenario.PERTURBATIONS says which field each one sets, in the config's
units, so degrees stay at the config boundary).  Every case is validated up front (`parse_scenario`, the
sims' bounds per case) and the whole sweep is bounded before anything runs (limits: max_sweep_cases,
max_sweep_plant_steps).  The cases run in chunks, each chunk one `batch.iter_batch` (vectorised over the
cases' robots), in this process or on a Dask cluster (`--scheduler local|ADDRESS`: each chunk is one task).

Reproducibility.  Case i's draws come from its own generator, numpy.random.default_rng([seed, i]), in a fixed
order (the ranged perturbations in PERTURBATIONS order, the follower pose draws, the noise seed); a case's
result depends on nothing else, and nothing couples the robots of different cases in a batch, so a sweep's
results are the same whatever the chunking and wherever the chunks run.  In grid mode the two grid values
come from the grid; the pose draws and the noise seed are shared by every cell (common random numbers, from
default_rng([seed])), so that the grid shows the effect of its two values alone; other ranged
perturbations are still drawn per case.

A case converges when every follower's error stays within 1 cm (metrics.SETTLE_ABS) from its settle time to
the end of the run; its settle time is its slowest follower's.  A case whose error leaves DIVERGED_M (or the
doubles) diverged; the sweep records it and goes on (`nmr-formation sim` of its scenario file stops with
exit 2, as for any diverging scenario).
"""
from __future__ import annotations

import copy
import csv
import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from . import limits as bounds
from .scenario import PERTURBATIONS, SECTIONS, Scenario, ScenarioError, SweepSpec, parse_scenario

PERCENTILES = (50, 90, 99)
DEFAULT_WORKERS = 2          # the local Dask cluster's worker processes (this machine has 2 cores)


@dataclass
class Case:
    index: int
    values: dict             # perturbation name -> value (config units)
    noise_seed: int
    raw: dict                # the case's complete scenario document


# -- the cases ----------------------------------------------------------------------------------------------

def _snap_rate(rate: float, plant_dt: float) -> float:
    """The control rate with a whole number (>= 1) of plant steps per period."""
    steps = max(1, round(1.0 / (rate * plant_dt)))
    return 1.0 / (steps * plant_dt)


def case_document(base: dict, values: dict, unit: np.ndarray, noise_seed: int) -> dict:
    """The scenario document of one case: `base` (a scenario's raw document, without its sweep section)
    with the perturbation `values` applied; `unit` is (followers, 3) of U(-1, 1) draws for the pose spreads."""
    raw = copy.deepcopy(base)
    raw.pop('sweep', None)

    def section(name):
        raw[name] = dict(raw.get(name) or {})
        return raw[name]
    pos, head = values.get('position_spread', 0.0), values.get('heading_spread', 0.0)
    if 'position_spread' in values or 'heading_spread' in values:
        followers = []
        for f, u in zip(raw['followers'], unit):
            x, y, deg = f['pose']
            followers.append({**f, 'pose': [x + pos * float(u[0]), y + pos * float(u[1]), deg + head * float(u[2])]})
        raw['followers'] = followers
    for name, value in values.items():
        if name == 'k':
            section('controller')['k'] = [value, value]
        elif name in ('switching_gain', 'reaching_gain'):
            section('controller')[name] = value
        elif name == 'epsilon':
            section('observer')['epsilon'] = value
        elif name in ('noise_position_std', 'noise_heading_std'):
            section('noise')[name[len('noise_'):]] = value
        elif name == 'latency':
            section('simulation')['latency'] = value
        elif name == 'disturbance_amplitude':
            section('disturbance')['amplitude'] = value
        elif name == 'rate':
            sim = section('simulation')               # the rate: snapped to whole plant steps (make_cases)
            section('controller')['rate'] = value
            if float(sim.get('publish_rate', SECTIONS['simulation'].publish_rate)) < value:
                sim['publish_rate'] = value           # the sensors publish at least at the control rate
    section('noise')['seed'] = noise_seed
    return raw


def _draws(rng, spec: SweepSpec, followers: int, skip=()):
    values = {}
    for name, (lo, hi) in spec.perturb.items():
        if lo == hi:
            values[name] = lo
        elif name not in skip:
            values[name] = float(rng.uniform(lo, hi))
    return values


def _shape(rng, followers: int):
    """(follower pose draws, noise seed)"""
    return rng.uniform(-1.0, 1.0, size=(followers, 3)), int(rng.integers(0, 2 ** 31 - 1))


def make_cases(scn: Scenario, spec: SweepSpec) -> list[Case]:
    """Every case of the sweep, in index order (the sweep's total size is checked first: check_size).
    A case's values are the ones it runs with (a rate snapped to whole plant steps)."""
    check_size(spec)
    base = scn.raw
    followers = len(base['followers'])
    out = []

    def actual(values):
        if 'rate' in values:
            values['rate'] = _snap_rate(values['rate'], scn.simulation.plant_dt)
        return values
    if spec.grid is None:
        for i in range(spec.samples):
            rng = np.random.default_rng([spec.seed, i])
            values = actual(_draws(rng, spec, followers))
            unit, noise_seed = _shape(rng, followers)
            out.append(Case(i, values, noise_seed, case_document(base, values, unit, noise_seed)))
        return out
    a, b = spec.grid
    unit, noise_seed = _shape(np.random.default_rng([spec.seed]), followers)
    axes = [np.linspace(*spec.perturb[name], n) for name, n in zip(spec.grid, spec.steps)]
    i = 0
    for va in axes[0]:
        for vb in axes[1]:
            values = _draws(np.random.default_rng([spec.seed, i]), spec, followers, skip=spec.grid)
            values[a], values[b] = float(va), float(vb)
            values = actual({name: values[name] for name in spec.perturb})    # PERTURBATIONS order
            out.append(Case(i, values, noise_seed, case_document(base, values, unit, noise_seed)))
            i += 1
    return out


def check_size(spec: SweepSpec) -> None:
    bounds.check('max_sweep_cases', spec.cases, 'the sweep')


def _culprit(values: dict, field: str) -> str:
    """The perturbation a case's invalid `field` most likely comes from ('' if none can be told): the one
    setting that field, else one setting its section, else the only one."""
    for match in (lambda p: field.startswith(p.field.split('[')[0]),
                  lambda p: field.split('.')[0].split('[')[0] == p.field.split('.')[0].split('[')[0]):
        hits = [name for name in values if match(PERTURBATIONS[name])]
        if hits:
            return hits[0]
    return next(iter(values)) if len(values) == 1 else ''


def check_cases(scn: Scenario, spec: SweepSpec, cases: list[Case]) -> list[Scenario]:
    """Each case's scenario, validated as `sim` validates a file (ScenarioError naming the sweep field at
    fault), and the sweep's total work within max_sweep_plant_steps (limits.BoundError)."""
    from .sim import check_budget, sim_budget
    scenarios, steps = [], 0
    for case in cases:
        try:
            case_scn = parse_scenario(case.raw, scn.path)
            check_budget(case_scn)
        except ScenarioError as exc:
            values = ', '.join(f'{k} = {v:.6g}' for k, v in case.values.items())
            field = f'sweep.perturb.{_culprit(case.values, exc.field)}'.rstrip('.')
            raise ScenarioError(field, f'case {case.index} ({values}) is not a valid scenario: '
                                f'{exc.field}: {exc.message}', scn.path) from None
        except bounds.BoundError as exc:
            raise bounds.BoundError(f'{scn.path}: sweep case {case.index}: {exc}') from None
        scenarios.append(case_scn)
        steps += sim_budget(case_scn)[1]
    bounds.check('max_sweep_plant_steps', steps, f'the sweep of {len(cases):,} cases')
    return scenarios


# -- running them ---------------------------------------------------------------------------------------------

def case_row(case_index: int, values: dict, noise_seed: int, result) -> dict:
    """results.csv's row of a case from its SimResult."""
    from .sim import DIVERGED_M
    row = {'case': case_index, **values, 'noise_seed': noise_seed}
    followers = result.summary['followers']
    diverged = False
    for name in followers:
        ex, ey = result.columns[f'{name}.e_x'], result.columns[f'{name}.e_y']
        if not np.all((np.abs(ex) < DIVERGED_M) & (np.abs(ey) < DIVERGED_M)):
            diverged = True
    settles = [followers[name]['settle_1cm_s'] for name in followers]
    finals = [followers[name]['final_error_m'] for name in followers]
    converged = not diverged and all(s is not None for s in settles)
    row['converged'] = converged
    row['diverged'] = diverged
    row['settle_s'] = max(settles) if converged else None
    row['final_m'] = max(finals) if all(math.isfinite(f) for f in finals) else math.inf
    for name, s, f in zip(followers, settles, finals):
        row[f'{name}.settle_s'] = s
        row[f'{name}.final_m'] = f if math.isfinite(f) else math.inf
    return row


def run_chunk(path: str, chunk: list) -> list[dict]:
    """The rows of a chunk of cases [(index, values, noise_seed, raw), ...], run as one `iter_batch`, in
    index order.  What a Dask worker runs; self-contained (it parses its cases again).  The process keeps
    its freed memory for the next chunk (`allocator.keep_freed_memory`)."""
    from .allocator import keep_freed_memory
    from .batch import iter_batch
    from .sim import _time_grid
    keep_freed_memory()
    scenarios = [parse_scenario(raw, path) for _, _, _, raw in chunk]
    longest = max(_time_grid(s)[1] for s in scenarios)
    max_robots = max(max(len(s.robots) for s in scenarios), bounds.value('max_sim_samples') // longest)
    rows = [None] * len(chunk)
    with np.errstate(all='ignore'):          # a diverging case runs on to inf/nan; case_row says so
        for i, result in iter_batch(scenarios, max_robots=max_robots):
            index, values, noise_seed, _ = chunk[i]
            rows[i] = case_row(index, values, noise_seed, result)
    return rows


def cases_per_run(cases: list[Case]) -> int:
    """How many cases like the first fit one vectorised run within max_sim_samples (the memory of a run):
    the vectorised cost per sample is nearly fixed, so the fewer runs the better."""
    from .sim import sim_budget
    samples = sim_budget(parse_scenario(cases[0].raw))[0]
    return max(1, bounds.value('max_sim_samples') // max(1, samples))


def chunks_of(cases: list[Case], size: int) -> list[list]:
    items = [(c.index, c.values, c.noise_seed, c.raw) for c in cases]
    return [items[i:i + size] for i in range(0, len(items), size)]


class SchedulerError(ValueError):
    """A --scheduler that cannot be used (one line; the CLI exits 2)."""


def _client(scheduler: str, workers: int):
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        raise SchedulerError("--scheduler needs Dask's distributed package: pip install 'nmr_formation[sweep]' "
                             '(or run without --scheduler, in this process)') from None
    if scheduler == 'local':
        # worker processes are spawned with this process's sys.path: they import this nmr_formation
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=50)
        return Client(cluster), cluster
    try:
        return Client(scheduler, timeout=10), None
    except (OSError, ValueError, TimeoutError) as exc:
        raise SchedulerError(f'--scheduler {bounds.short(scheduler)}: cannot reach a Dask scheduler there '
                             f'({bounds.short(str(exc))}); give tcp://HOST:PORT of a running one, or local') from None


def run_cases(path: str, cases: list[Case], scheduler: str | None = None, workers: int = DEFAULT_WORKERS,
              chunk: int | None = None, progress=None) -> list[dict]:
    """The rows of every case, in index order: in this process (scheduler None) or on Dask."""
    if scheduler is None:
        size = chunk or max(1, len(cases))
        rows = []
        for part in chunks_of(cases, size):
            rows += run_chunk(path, part)
            if progress:
                progress(len(rows), len(cases))
        return rows
    client, cluster = _client(scheduler, workers)
    try:
        n_workers = max(1, len(client.scheduler_info().get('workers', {})) or workers)
        size = chunk or max(1, min(math.ceil(len(cases) / n_workers), cases_per_run(cases)))
        parts = chunks_of(cases, size)
        from distributed import as_completed
        futures = {client.submit(run_chunk, path, part, pure=False): k for k, part in enumerate(parts)}
        results: list = [None] * len(parts)
        done = 0
        for future in as_completed(futures):
            results[futures[future]] = future.result()
            done += len(parts[futures[future]])
            if progress:
                progress(done, len(cases))
        return [row for part in results for row in part]
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# -- what a sweep writes ------------------------------------------------------------------------------------

def rank_worst(rows: list[dict], count: int) -> list[dict]:
    """The `count` worst cases: diverged first, then not converged (within each, largest final error
    first), then the slowest to settle; ties by case index."""
    def key(r):
        if r['diverged']:
            return (0, -r['final_m'], r['case'])
        if not r['converged']:
            return (1, -r['final_m'], r['case'])
        return (2, -r['settle_s'], r['case'])
    return sorted(rows, key=key)[:count]


def summarize(scn: Scenario, spec: SweepSpec, rows: list[dict]) -> dict:
    settles = np.array([r['settle_s'] for r in rows if r['converged']], dtype=float)
    converged = int(sum(r['converged'] for r in rows))
    pct = {f'p{p}': (float(np.percentile(settles, p)) if settles.size else None) for p in PERCENTILES}
    pct['max'] = float(settles.max()) if settles.size else None
    return {
        'scenario': scn.path, 'mode': 'grid' if spec.grid else 'monte_carlo', 'cases': len(rows),
        'seed': spec.seed, 'perturb': {k: list(v) for k, v in spec.perturb.items()},
        'grid': list(spec.grid) if spec.grid else None, 'steps': list(spec.steps) if spec.grid else None,
        'criterion': 'converged: every follower within 1 cm (metrics.SETTLE_ABS) from its settle time to '
                     'the end; a case settles at its slowest follower',
        'converged': converged, 'convergence_fraction': converged / len(rows) if rows else None,
        'diverged': int(sum(r['diverged'] for r in rows)),
        'settle_time_s': pct, 'worst': [],
    }


def _csv_value(v):
    if v is None:
        return ''
    if isinstance(v, bool):
        return 'true' if v else 'false'
    return repr(v) if isinstance(v, float) else v


def write_results(out: Path, scn: Scenario, spec: SweepSpec, cases: list[Case], rows: list[dict],
                  summary: dict) -> list[Path]:
    """results.csv, summary.json, worst_K.yaml and (grid mode) region_of_attraction.png in `out`."""
    written = []
    path = out / 'results.csv'
    with open(path, 'w', newline='') as fh:
        w = csv.writer(fh)
        names = list(rows[0])
        w.writerow(names)
        for r in rows:
            w.writerow([_csv_value(r[n]) for n in names])
    written.append(path)
    for rank, row in enumerate(rank_worst(rows, spec.worst), start=1):
        case = cases[row['case']]
        name = f'worst_{rank}.yaml'
        values = ', '.join(f'{k} = {v:.6g}' for k, v in case.values.items())
        state = ('diverged' if row['diverged'] else 'not converged' if not row['converged']
                 else f"settled at {row['settle_s']:g} s")
        head = (f'# Worst case {rank} of the sweep of {scn.path} (case {case.index}: {values}; noise seed '
                f'{case.noise_seed}): {state}.\n# `nmr-formation sim {name}` reproduces its row of results.csv.\n')
        (out / name).write_text(head + yaml.safe_dump(case.raw, sort_keys=False, default_flow_style=None))
        summary['worst'].append({'rank': rank, 'file': name, **row})
        written.append(out / name)
    if spec.grid:
        written.append(region_figure(out / 'region_of_attraction.png', scn, spec, rows))
    path = out / 'summary.json'
    path.write_text(json.dumps(summary, indent=2, default=lambda x: None) + '\n')
    written.append(path)
    return written


def region_figure(path: Path, scn: Scenario, spec: SweepSpec, rows: list[dict]) -> Path:
    """Converged or not over the grid of the two perturbations (converged cells coloured by settle time)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    a, b = spec.grid
    xs = np.array([r[a] for r in rows])
    ys = np.array([r[b] for r in rows])
    ok = np.array([r['converged'] for r in rows])
    settle = np.array([r['settle_s'] if r['converged'] else np.nan for r in rows], dtype=float)
    fig = Figure(figsize=(6.4, 5.0))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    if ok.any():
        sc = ax.scatter(xs[ok], ys[ok], c=settle[ok], cmap='viridis', marker='s', s=60, label='converged')
        fig.colorbar(sc, ax=ax, label='settle time (all followers within 1 cm) [s]')
    if (~ok).any():
        ax.scatter(xs[~ok], ys[~ok], c='tab:red', marker='x', s=60, label='not converged')
    pa, pb = PERTURBATIONS[a], PERTURBATIONS[b]
    ax.set_xlabel(pa.label)
    ax.set_ylabel(pb.label)
    ax.set_title(f'Region of attraction: {Path(scn.path).name}, {sum(ok)}/{len(rows)} converged')
    ax.legend(loc='upper center', bbox_to_anchor=(0.5, -0.13), ncol=2, fontsize='small', frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    return path


def format_table(summary: dict, spec: SweepSpec) -> str:
    """The short table `nmr-formation sweep` prints."""
    frac = summary['convergence_fraction']
    pct = summary['settle_time_s']

    def fmt(x):
        return '-' if x is None else f'{x:.2f}'
    lines = [f"{summary['converged']}/{summary['cases']} converged ({100 * frac:.1f} %), "
             f"{summary['diverged']} diverged; settle time [s] p50 {fmt(pct['p50'])}  p90 {fmt(pct['p90'])}  "
             f"p99 {fmt(pct['p99'])}  max {fmt(pct['max'])}"]
    if summary['worst']:
        names = list(spec.perturb)
        head = f"{'worst':<14} {'case':>5} {'settle [s]':>10} {'final [m]':>10} " + ' '.join(
            f'{n[:16]:>16}' for n in names)
        lines += [head, '-' * len(head)]
        for w in summary['worst']:
            state = 'diverged' if w['diverged'] else fmt(w['settle_s']) if w['converged'] else 'never'
            lines.append(f"{w['file']:<14} {w['case']:>5} {state:>10} {w['final_m']:10.2e} " + ' '.join(
                f'{w[n]:16.6g}' for n in names))
    return '\n'.join(lines)
