"""The use-case matrix: every scenario file shipped in config/, run as a user runs it.

One cell per (file, feedback, observer type, clock): a formation file gives a state-feedback cell and one
output-feedback cell per observer type, in each clock mode (wall, lockstep); a single-robot file
(stabilization, tracking) one wall-clock cell.  Adding a file to config/ adds its cells.  Each cell is
`nmr-formation run FILE --feedback F [--observer O] --clock C --duration D` in a process of its own,
followed by `nmr-formation analyze` on its recording, and asserts:
no node died (every exit code 0, no traceback in any node's log), the orchestrator exited 0, the
recording is complete (MCAP footer, no message DDS reported lost to the recorder) and `analyze` reads it,
and the cell's outcome, from the recording:
* stabilization / tracking: the robot's error falls below a fifth of its initial value;
* a formation with actuator limits (feasible for the run: `Scenario.infeasible()`): every follower's
  formation error falls below a fifth of its initial value; in a run the machine starved
  (`launch_harness.starvation`: cores saturated, a sim or a controller below 90 % of its rate) a follower
  may instead have been stopped by its watchdog on a stale input, or one of its ancestors, which must
  have said so in /diagnostics, or its loop or an ancestor's have run below 90 % of its rate
  (`launch_harness.held_back`: another sampled system than the designed one);
* a formation without limits (the paper's case: its transient commands hundreds of m/s, so in wall-clock
  time latency dominates it): every recorded command and odometry sample is finite;
* lockstep: the recorded poses, applied commands and formation errors equal the headless reference's at
  every sample (<= 1e-9), whatever the file.

The lockstep cells run two at a time (CELL_WORKERS), then the wall-clock cells one at a time, alone on
the machine (module-scoped pools); each test waits for its own cell.
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from concurrent.futures import ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from launch_harness import held_back, starvation
from nmr_formation.scenario import CLOCKS, OBSERVERS, load_scenario

ROOT = Path(__file__).resolve().parents[1]
CONFIGS = sorted((ROOT / 'config').glob('*.yaml'))
CELL_WORKERS = 2
DURATION = {'formation': 8.0, 'stabilization': 4.0, 'tracking': 4.0}   # s of motion per cell
UNLIMITED_DURATION = 3.0       # s: the paper's unlimited case (only finiteness is asserted)
LOCKSTEP_DURATION = 3.0        # s of simulation time (equality with the reference is asserted)
EQUAL_TO = 1e-9                # m, rad: lockstep against the headless reference
SHRINK = 0.2                   # final error below this fraction of the initial one
CELL_TIMEOUT = 300.0           # s of wall time for one `run` (ready ~4 s, the motion, shutdown, analysis)


@dataclass(frozen=True)
class Cell:
    config: Path
    feedback: str
    observer: str | None
    clock: str = 'wall'

    @property
    def id(self) -> str:
        return '-'.join([self.config.stem, self.clock, self.feedback] + ([self.observer] if self.observer else []))


def cells() -> list[Cell]:
    found = []
    for path in CONFIGS:
        scn = load_scenario(path)
        if scn.task != 'formation':
            found.append(Cell(path, scn.feedback, None))
            continue
        for clock in CLOCKS:
            found.append(Cell(path, 'state', None, clock))
            found += [Cell(path, 'output', obs, clock) for obs in OBSERVERS]
    return found


CELLS = cells()


def _cli(args, timeout):
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get('PYTHONPATH', '')]))
    env.pop('ROS_DOMAIN_ID', None)           # the orchestrator picks a free one
    return subprocess.run([sys.executable, '-m', 'nmr_formation.cli', *args], cwd=ROOT, env=env,
                          stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=timeout)


def _duration(cell: Cell) -> float:
    scn = load_scenario(cell.config)
    if cell.clock == 'lockstep':
        return LOCKSTEP_DURATION
    if scn.task == 'formation' and not scn.limits.active:
        return UNLIMITED_DURATION
    return DURATION[scn.task]


def _run_cell(cell: Cell, out: Path) -> dict:
    args = ['run', str(cell.config), '--feedback', cell.feedback, '--clock', cell.clock,
            '--duration', str(_duration(cell)), '--out', str(out / 'run'), '--no-progress']
    if cell.observer:
        args += ['--observer', cell.observer]
    run = _cli(args, CELL_TIMEOUT)
    info_path = out / 'run' / 'run.json'
    info = json.loads(info_path.read_text()) if info_path.exists() else {}
    analyze = None
    if info.get('bag'):
        analyze = _cli(['analyze', info['bag'], '--out', str(out / 'analysis')], 120)
    return {'run': run, 'info': info, 'analyze': analyze, 'out': out}


@pytest.fixture(scope='module')
def matrix(request, tmp_path_factory):
    # only the cells this session runs (`-k tree_fleet` runs that file's cells, not the whole matrix)
    selected = {item.callspec.params['cell'].id for item in request.session.items
                if getattr(item, 'originalname', None) == 'test_cell' and hasattr(item, 'callspec')}
    # lockstep cells CELL_WORKERS at a time, then the wall-clock cells one at a time on a machine no other
    # cell shares: a lockstep run takes every core it can get, and a wall cell beside one measures the load
    # instead of the stack (CI: a tree_fleet wall cell next to a lockstep one stalled, f1 never settled)
    lockstep_pool, wall_pool = ThreadPoolExecutor(max_workers=CELL_WORKERS), ThreadPoolExecutor(max_workers=1)
    chosen = [cell for cell in CELLS if cell.id in selected]
    futures = {cell.id: lockstep_pool.submit(_run_cell, cell, tmp_path_factory.mktemp(cell.id))
               for cell in chosen if cell.clock == 'lockstep'}
    lockstep = list(futures.values())

    def after_lockstep(cell, out):
        wait(lockstep)
        return _run_cell(cell, out)
    futures.update({cell.id: wall_pool.submit(after_lockstep, cell, tmp_path_factory.mktemp(cell.id))
                    for cell in chosen if cell.clock != 'lockstep'})
    yield futures
    for pool in (lockstep_pool, wall_pool):
        pool.shutdown(wait=True, cancel_futures=True)


def test_every_config_file_has_cells():
    assert {c.config for c in CELLS} == set(CONFIGS) and len(CONFIGS) >= 4
    formation = [c for c in CELLS if load_scenario(c.config).task == 'formation']
    assert {(c.feedback, c.observer, c.clock) for c in formation} >= \
        {('state', None, k) for k in CLOCKS} | {('output', o, k) for o in OBSERVERS for k in CLOCKS}


@pytest.mark.parametrize('cell', CELLS, ids=[c.id for c in CELLS])
def test_cell(cell, matrix):
    res = matrix[cell.id].result(timeout=CELL_TIMEOUT * len(CELLS))
    run, info, out = res['run'], res['info'], res['out']
    print(f'{cell.id}: {run.stdout.strip().splitlines()[-1] if run.stdout.strip() else "(no output)"}')
    # no node died, the orchestrator exited 0
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert info.get('ok') is True and not info.get('failures'), info
    assert info['exit_codes'] and all(code == 0 for code in info['exit_codes'].values()), info['exit_codes']
    logs = sorted((out / 'run' / 'logs').glob('*.log'))
    assert logs
    for log in logs:
        assert 'Traceback' not in log.read_text(errors='replace'), f'{log.name}:\n{log.read_text()[-3000:]}'
    # the recording is complete, and analyze reads it
    recorder_log = out / 'run' / 'logs' / 'recorder.log'
    assert info.get('recording_lost') == 'none', \
        (info.get('recording_lost'), recorder_log.read_text()[-3000:] if recorder_log.exists() else 'no log')
    assert res['analyze'] is not None and res['analyze'].returncode == 0, \
        res['analyze'] and res['analyze'].stdout + res['analyze'].stderr
    from nmr_formation.analysis import load_run, summary_from_run
    data = load_run(info['bag'])
    assert data.complete, data.notes
    assert data.feedback == cell.feedback and data.observer_type == cell.observer
    summary = summary_from_run(data)
    scn = load_scenario(cell.config)
    # the cell's outcome
    if cell.clock == 'lockstep':
        from nmr_formation.equality import compare_with_reference
        scn = scn.with_overrides(feedback=cell.feedback, observer=cell.observer, duration=_duration(cell),
                                 clock='lockstep')
        got = compare_with_reference(info['bag'], scn)
        assert not got['missing'], got['missing']
        assert all(got[q] <= EQUAL_TO for q in ('pose', 'command', 'error')), got
        return
    if scn.task == 'formation' and not scn.limits.active:
        for key, series in data.recorded.items():
            if key.endswith(('.cmd_vel', '.odom')):
                assert len(series) > 0 and all(np.all(np.isfinite(v)) for v in series.values.values()), key
        return
    rows = summary['followers' if scn.task == 'formation' else 'robots']
    assert set(rows) == {r.name for r in scn.robots if scn.task != 'formation' or r.parent}
    for name, row in rows.items():
        assert math.isfinite(row['final_error_m'])
    late = {name: row for name, row in rows.items() if not row['final_error_m'] < SHRINK * row['initial_error_m']}
    why = starvation(info.get('cpu_busy'), info['bag'], scn.with_overrides(duration=_duration(cell))) if late else None
    if why:
        # a run the machine starved: a follower that did not converge was stopped by its watchdog, or one of
        # its ancestors was (its slot moved with the stopped robot), which said so in /diagnostics (the
        # designed behaviour on stale inputs, module doc); or its loop, or an ancestor's, ran below 90 % of
        # its rate: another sampled system than the one designed (CI, 2026-12-17: cores 99 % busy, the
        # controllers at 32-41 Hz of 100, f2 with the extended HGO never converged, no input stale)
        from nmr_formation.analysis import watchdog_stops
        stopped = {robot for robot, _ in watchdog_stops(data).values()}
        slow = held_back(info['bag'], scn)
        parent = {r.name: r.parent for r in scn.robots}

        def chain(name):
            while name is not None:
                yield name
                name = parent.get(name)
        print(f'{cell.id}: {why}; not converged {sorted(late)}, watchdog stops on {sorted(stopped)}, '
              f'below 90 % of their rates {sorted(slow)}')
        late = {name: row for name, row in late.items() if not (stopped | slow) & set(chain(name))}
    assert not late, (why or 'not starved', late)
    if scn.task == 'formation':
        assert summary['feasibility']['feasible'] is True
