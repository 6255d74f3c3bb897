"""Scale of the distributed run on this machine, per process layout (`--compose`).

    PYTHONPATH=. .venv/bin/python bench/bench_scale.py [--compose node robot fleet fleet:2] [--robots 3 5 7 10 20]
        [--duration 20] [--lockstep 10 20 50 100] [--lockstep-duration 30] [--out DIR]

Wall time: for each layout, generated binary trees (`fleet: {shape: tree, count: N - 1, branching: 2}` under
config/v_formation.yaml's leader, limits and gains; state feedback, 100 Hz) of growing size, run with
`nmr-formation run --compose MODE`.  A size passes (issue 12's criterion) when the run completes (exit 0)
with nothing lost from the recording; every loop ran at its rate (each sim's odometry and each follower's
cmd_vel recorded at >= RATE_KEPT of the configured rate, `analysis.extent.loop_rates`); every follower is
within 1 cm for the rest of the run (summary.json `settle_1cm_s`) by SETTLE_MARGIN times its own settle
time in the headless reference (`nmr-formation sim`); and no controller or sim stopped its robot on a
watchdog (/diagnostics state `stopped` / `cmd_timeout` after the start).  The first failing size ends the
layout: the largest passing one is its figure.  Each row also gives the worst settle time and ratio, the
slowest loop, the time to ready and the load average.

Lockstep: for each `--lockstep` size, `--clock lockstep --compose fleet`, recorded: the real-time factor
(run.json), the memory of the run (the largest sum over its process tree of each process's proportional set
size, /proc/PID/smaps_rollup `Pss`, so shared libraries count once; sampled every 0.5 s) and that per robot,
every follower's 1 cm settle time, and the largest difference of the recorded poses, applied commands and
errors to the headless reference (`nmr_formation.equality.compare_with_reference`, which is 0 when the run
reproduces it).

Wall-clock figures depend on the load: the load average (1 min) is printed before and after every run.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from nmr_formation.analysis import load_run, watchdog_stops  # noqa: E402
from nmr_formation.analysis.extent import loop_rates  # noqa: E402
from nmr_formation.outdir import claim_fresh  # noqa: E402
from nmr_formation.scenario import load_scenario  # noqa: E402

BASE = ROOT / 'config' / 'v_formation.yaml'
SETTLE = 0.01          # m
SETTLE_MARGIN = 1.2    # a follower's wall-time settle time against its headless one (issue 12: +20 %)
RATE_KEPT = 0.95       # a loop's recorded rate against its configured one that counts as "runs at 100 Hz"
RUN_TIMEOUT = 900.0    # s of wall time for one wall-clock run
LOCKSTEP_TIMEOUT = 3600.0   # s for one lockstep run (100 robots: ~20 min here, and its analysis)


def pss_kb(pid: int) -> int:
    try:
        for line in open(f'/proc/{pid}/smaps_rollup'):
            if line.startswith('Pss:'):
                return int(line.split()[1])
    except OSError:
        pass
    return 0


def tree_pss_kb(root: int) -> int:
    """Sum of Pss over `root` and all its descendants (read from /proc/*/stat)."""
    children: dict = {}
    for d in os.listdir('/proc'):
        if d.isdigit():
            try:
                ppid = int(open(f'/proc/{d}/stat').read().rsplit(')', 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(d))
    total, todo = 0, [root]
    while todo:
        pid = todo.pop()
        total += pss_kb(pid)
        todo.extend(children.get(pid, ()))
    return total


def loadavg() -> float:
    return float(open('/proc/loadavg').read().split()[0])


def tree_scenario(directory: Path, robots: int, line: bool = False) -> Path:
    """The binary tree of `robots` under config/v_formation.yaml's leader; `line`: the leader on a straight
    line at 1 m/s instead of the file's sine, which a 20-robot tree cannot follow under the limits beyond
    18.6 s (`nmr-formation check` says so), for the 30 s lockstep runs."""
    raw = yaml.safe_load(BASE.read_text())
    raw.pop('followers', None)
    raw['fleet'] = {'shape': 'tree', 'count': robots - 1, 'branching': 2}
    if line:
        raw['leader']['trajectory'] = {'type': 'line', 'v': 1.0}
    path = directory / f'tree{robots}.yaml'
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def _env() -> dict:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get('PYTHONPATH', '')]))
    env.pop('ROS_DOMAIN_ID', None)
    return env


def cli(*args) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'nmr_formation.cli', *map(str, args)], cwd=ROOT, env=_env(),
                          capture_output=True, text=True, timeout=RUN_TIMEOUT)


def cli_with_memory(*args, timeout: float = LOCKSTEP_TIMEOUT) -> tuple:
    """(returncode, largest Pss sum of the command's process tree [kB]) of one `nmr-formation` command."""
    with open(os.devnull, 'w') as devnull:
        proc = subprocess.Popen([sys.executable, '-m', 'nmr_formation.cli', *map(str, args)], cwd=ROOT,
                                env=_env(), stdout=devnull, stderr=subprocess.STDOUT)
        peak, deadline = 0, time.monotonic() + timeout
        while proc.poll() is None:
            if time.monotonic() > deadline:
                proc.kill()
                break
            peak = max(peak, tree_pss_kb(proc.pid))
            time.sleep(0.5)
        return proc.wait(), peak


def worst_settle(summary: dict) -> tuple:
    vals = {n: r['settle_1cm_s'] for n, r in summary['followers'].items()}
    if any(v is None for v in vals.values()):
        return None, next(n for n, v in vals.items() if v is None)
    n = max(vals, key=vals.get)
    return vals[n], n


def worst_ratio(summary: dict, ref: dict) -> tuple:
    """(the largest settle time over the headless one's of any follower, that follower); (None, name) when
    one never settles."""
    ratio = {}
    for name, r in summary['followers'].items():
        headless_s = ref['followers'][name]['settle_1cm_s']
        if r['settle_1cm_s'] is None or headless_s is None:
            return None, name
        ratio[name] = r['settle_1cm_s'] / max(headless_s, 1e-9)
    n = max(ratio, key=ratio.get)
    return ratio[n], n


def headless(scn: Path, out: Path, duration: float) -> dict:
    proc = cli('sim', scn, '--feedback', 'state', '--duration', duration, '--out', out)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return json.loads((out / 'summary.json').read_text())


def wall_row(scn: Path, out: Path, compose: str, duration: float, ref: dict) -> dict:
    load0, t0 = loadavg(), time.monotonic()
    proc = cli('run', scn, '--feedback', 'state', '--duration', duration, '--compose', compose, '--out', out,
               '--no-progress')
    row = {'compose': compose, 'rc': proc.returncode, 'wall_s': round(time.monotonic() - t0, 1),
           'load': (load0, loadavg())}
    info = json.loads((out / 'run.json').read_text()) if (out / 'run.json').exists() else {}
    row.update(ready_s=info.get('ready_s'), processes=len(info.get('exit_codes', {})),
               lost=info.get('recording_lost'), failures=info.get('failures'))
    if (out / 'summary.json').exists():
        summary = json.loads((out / 'summary.json').read_text())
        row['settle'], row['worst'] = worst_settle(summary)
        row['settle_ref'] = max(r['settle_1cm_s'] for r in ref['followers'].values())
        row['final_max_m'] = max(r['final_error_m'] for r in summary['followers'].values())
        row['watchdog'] = sorted(watchdog_stops(load_run(info['bag'])))
        ratio, who = worst_ratio(summary, ref)
        row['settle_ratio'] = None if ratio is None else round(ratio, 3)
        row['settle_ratio_worst'] = who
        rates = loop_rates(info['bag'], load_scenario(scn).with_overrides(feedback='state', duration=duration))
        topic = min(rates, key=lambda t: rates[t][1] / rates[t][2])
        row['slowest_loop'] = (topic, round(rates[topic][1], 1), rates[topic][2])
    row['pass'] = (proc.returncode == 0 and row.get('lost') == 'none' and not row.get('watchdog')
                   and row.get('settle_ratio') is not None and row['settle_ratio'] <= SETTLE_MARGIN
                   and row.get('final_max_m', 1.0) < SETTLE
                   and row['slowest_loop'][1] >= RATE_KEPT * row['slowest_loop'][2])
    if row['rc'] not in (0, 1):
        row['stderr'] = proc.stderr[-500:]
    return row


def lockstep_row(scn: Path, d: Path, robots: int, duration: float, ready_timeout: float) -> dict:
    from nmr_formation.equality import compare_with_reference
    load0, t0 = loadavg(), time.monotonic()
    rc, peak_kb = cli_with_memory('run', scn, '--feedback', 'state', '--clock', 'lockstep', '--compose', 'fleet',
                                  '--duration', duration, '--out', d / 'run', '--no-progress',
                                  '--ready-timeout', ready_timeout)
    wall = round(time.monotonic() - t0, 1)
    info = json.loads((d / 'run' / 'run.json').read_text()) if (d / 'run' / 'run.json').exists() else {}
    row = {'lockstep_robots': robots, 'rc': rc, 'rtf': info.get('real_time_factor'), 'ready_s': info.get('ready_s'),
           'wall_s': wall, 'load': (load0, loadavg()), 'memory_mb': round(peak_kb / 1024, 1),
           'memory_per_robot_mb': round(peak_kb / 1024 / robots, 2), 'lost': info.get('recording_lost')}
    if (d / 'run' / 'summary.json').exists():
        summary = json.loads((d / 'run' / 'summary.json').read_text())
        row['settle'], row['worst'] = worst_settle(summary)
        row['final_max_m'] = max(r['final_error_m'] for r in summary['followers'].values())
    if info.get('bag'):
        scenario = load_scenario(scn).with_overrides(feedback='state', duration=duration, clock='lockstep')
        got = compare_with_reference(Path(info['bag']), scenario)
        row['vs_reference'] = {q: got[q] for q in ('pose', 'command', 'error')}
        row['missing_samples'] = len(got['missing'])
    return row


def plot(rows: list, path: Path) -> Path | None:
    """scaling.png: per robot count, the lockstep real-time factor and memory per robot, and the wall-time
    runs' worst settle time against the headless one (failed sizes marked)."""
    lock = sorted((r for r in rows if 'lockstep_robots' in r and r.get('rtf')), key=lambda r: r['lockstep_robots'])
    wall = [r for r in rows if 'compose' in r]
    if not lock and not wall:
        return None
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2))
    n = [r['lockstep_robots'] for r in lock]
    axes[0].plot(n, [r['rtf'] for r in lock], 'o-')
    axes[0].set(xlabel='robots', ylabel='real-time factor', title='lockstep, --compose fleet')
    if lock:                                            # a log axis needs positive data
        axes[0].set(xscale='log', yscale='log')
    axes[1].plot(n, [r['memory_mb'] for r in lock], 'o-')
    for r in lock:
        axes[1].annotate(f" {r['memory_per_robot_mb']:.1f} MB/robot", (r['lockstep_robots'], r['memory_mb']),
                         fontsize=7, va='top')
    axes[1].set(xlabel='robots', ylabel='MB (Pss, whole run)', title='lockstep memory')
    for compose in dict.fromkeys(r['compose'] for r in wall):
        rs = [r for r in wall if r['compose'] == compose]
        ratio = [r.get('settle_ratio') for r in rs]
        axes[2].plot([r['robots'] for r, q in zip(rs, ratio) if q], [q for q in ratio if q], 'o-', label=compose)
        axes[2].plot([r['robots'] for r, q in zip(rs, ratio) if not q], [2.0 for q in ratio if not q], 'x',
                     color=axes[2].lines[-1].get_color(), ms=9)
    axes[2].axhline(1.2, color='#b00', ls=':', lw=1)
    axes[2].set(xlabel='robots', ylabel='settle / headless (worst follower)', title='wall time, 100 Hz (x: never)',
                ylim=(0.9, 2.1))
    axes[2].legend(fontsize=7)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--compose', nargs='*', default=['node', 'robot', 'fleet', 'fleet:2'])
    ap.add_argument('--robots', nargs='*', type=int, default=[3, 5, 7, 10, 20], help='wall-time sizes (none: skip)')
    ap.add_argument('--duration', type=float, default=20.0)
    ap.add_argument('--lockstep', nargs='*', type=int, default=[10, 20, 50, 100])
    ap.add_argument('--lockstep-duration', type=float, default=30.0)
    ap.add_argument('--ready-timeout', type=float, default=600.0,
                    help='run --ready-timeout of the lockstep runs [s]: 100 robots take minutes to discover')
    ap.add_argument('--out', default=None, help='a new directory (default out/bench_scale, or the first free -N)')
    args = ap.parse_args(argv)
    fresh = claim_fresh(args.out or ROOT / 'out' / 'bench_scale', 'bench', 'bench_scale.py')  # earlier ones stay
    fresh.finish()
    out = fresh.path
    print(f'runs in {out}', flush=True)
    rows = []
    largest = {}
    for compose in args.compose:
        for n in sorted(args.robots):
            d = out / f'wall_{compose.replace(":", "")}_{n}'
            d.mkdir()
            scn = tree_scenario(d, n)
            ref = headless(scn, d / 'sim', args.duration)
            row = {'robots': n, **wall_row(scn, d / 'run', compose, args.duration, ref)}
            rows.append(row)
            print(json.dumps(row), flush=True)
            if not row['pass']:
                break
            largest[compose] = n
    for n in args.lockstep:
        d = out / f'lockstep_{n}'
        d.mkdir()
        rows.append(lockstep_row(tree_scenario(d, n, line=True), d, n, args.lockstep_duration, args.ready_timeout))
        print(json.dumps(rows[-1]), flush=True)
    print('largest passing fleet (robots) per layout:', json.dumps({c: largest.get(c) for c in args.compose}))
    (out / 'bench_scale.json').write_text(json.dumps({'rows': rows, 'largest': largest}, indent=1) + '\n')
    print(f'wrote {out / "bench_scale.json"}' + (', scaling.png' if plot(rows, out / 'scaling.png') else ''))
    return 0


if __name__ == '__main__':
    sys.exit(main())
